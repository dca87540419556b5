"""Short measured training throughput of every method, for the compute plan in RESULTS.md.

For each method: the study's own TrainConfig (Rendezvous, N = 10, 16 envs x 200 steps, 10
epochs) with ``chunk_updates=1`` and ``members`` vmapped seeds; one call of the trainer's
``members_chunk`` compiles and runs one update, the next ``repeats`` calls are timed (median).
Reported in member-env-steps/s (env steps summed over the vmapped members). The measurement runs
in the calling process as it is (pin it to one core to mirror one worker of ``--workers 2``).
Results go to ``<root>/throughput/`` (one JSON per method, with the time and the device).
"""
from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time


def measure(method: str, members: int = 1, repeats: int = 2, task: str = "rendezvous",
            num_agents: int = 10) -> dict:
    import jax
    from hepn_jax.train.runner import member_keys, stack_hparams
    from hepn_jax.train.trainer import make_train
    from studies import plan
    cfg = dataclasses.replace(plan.base_config(task, method, num_agents, 3200), chunk_updates=1)
    trainer = make_train(cfg)
    hp = stack_hparams([plan.base_hparams()] * members)
    t0 = time.perf_counter()
    state = trainer.members_init(member_keys(list(range(members))), hp)
    state, m = trainer.members_chunk(state, hp)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = trainer.members_chunk(state, hp)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    return {"method": method, "task": task, "num_agents": num_agents, "members": members,
            "compile_and_first_update_s": first, "update_s": dt,
            "member_env_steps_per_s": members * cfg.batch_steps / dt,
            "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "device": str(jax.devices()[0]), "measured": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                       time.gmtime())}


def record(root: str, rows: list[dict]) -> None:
    """One JSON file per measurement (``<root>/throughput/<task>-<method>-N<n>.json``), so
    concurrent workers never write the same file."""
    folder = os.path.join(root, "throughput")
    os.makedirs(folder, exist_ok=True)
    for r in rows:
        with open(os.path.join(folder, f"{r['task']}-{r['method']}-N{r['num_agents']}.json"),
                  "w") as f:
            json.dump(r, f, indent=1, sort_keys=True)


def load(root: str) -> dict:
    """{method: measurement} of every recorded measurement (Rendezvous, N = 10)."""
    folder = os.path.join(root, "throughput")
    out = {}
    if os.path.isdir(folder):
        for name in sorted(os.listdir(folder)):
            if name.endswith(".json"):
                with open(os.path.join(folder, name)) as f:
                    r = json.load(f)
                out[r["method"]] = r
    return out


def run(root: str, methods, members: int = 1, log=print) -> list[dict]:
    rows = []
    for m in methods:
        r = measure(m, members)
        log(f"throughput {m}: {r['member_env_steps_per_s']:,.0f} member-env-steps/s "
            f"(update {r['update_s']:.1f}s, compile+first {r['compile_and_first_update_s']:.0f}s)")
        rows.append(r)
        record(root, [r])
    return rows
