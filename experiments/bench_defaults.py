"""Training throughput of the current defaults against the earlier ones, in one process.

    .venv/bin/python experiments/bench_defaults.py [--methods mlp hepn] [--tasks pursuit]

"old" is ``config.REFERENCE_SCHEDULE`` (16 envs x 200 steps, 10 epochs, 1 minibatch, team
credit) on ``envs.ORIGINAL_RULES`` with the format-2 log-std; "previous" the defaults of format 3
(64 envs x 50 steps, vectors / arena size), both with the task defaults of their format (on
Collection no pair term, a collision penalty of 1 and no margin); "new" is today's ``TrainConfig`` and ``HParams``,
and "new, no pair term" the same without the task's network defaults (on Collection the radial
pair term, ``train.config.TASK_NET_DEFAULTS``; "-" where a task has none).
Each trains N = 10 for one jitted chunk of ``--steps`` env steps (as many updates as that takes),
compiled and run once first, then timed over ``--repeats`` calls, interleaved. Prints a
markdown table (env steps/s, compile apart).
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import time


def _ready(tree):
    import jax
    for leaf in jax.tree.leaves(tree):
        leaf.block_until_ready()
    return tree


def configs(task, method, chunk_steps):
    from hepn_jax.envs import ORIGINAL_RULES
    from hepn_jax.nets import LEGACY_DEFAULTS
    from hepn_jax.train.config import (REFERENCE_SCHEDULE, HParams, TrainConfig,
                                       legacy_task_defaults, task_net_defaults)
    net = {"num_clusters": 3} if method in ("hepn", "hpn") else {}
    then = legacy_task_defaults(task, method, 3)     # the task defaults of formats 2 and 3
    steps = chunk_steps * 100
    new = (TrainConfig(task=task, method=method, net=net, total_steps=steps,
                       chunk_updates=max(1, chunk_steps // TrainConfig().batch_steps)), HParams())
    linear = {"obs_transform": "linear"}
    previous = (TrainConfig(task=task, method=method, net={**net, **linear, **then["net"]},
                            critic=linear, env=then["env"], num_envs=64, total_steps=steps,
                            chunk_updates=max(1, chunk_steps // 3200)), HParams())
    old_net = {**LEGACY_DEFAULTS[2]["*"], **LEGACY_DEFAULTS[3]["*"], **net, **then["net"],
               **({"x_scale": 0.02} if method in ("hepn", "epn", "hpn") else {})}
    old = (TrainConfig(task=task, method=method, net=old_net, total_steps=steps,
                       chunk_updates=max(1, chunk_steps // 3200), env=dict(ORIGINAL_RULES[task]),
                       critic={"obs_scale": 1.0, **linear}, **REFERENCE_SCHEDULE["config"]),
           HParams(**REFERENCE_SCHEDULE["hparams"]))
    out = {"old": old, "previous": previous, "new": new}
    if task_net_defaults(task, method):
        out["unpaired"] = (dataclasses.replace(new[0], net={**net, "pair_term": "none"}), HParams())
    return out


def main():
    import jax
    from hepn_jax.train.trainer import make_train
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="+", default=["mlp", "hepn"])
    ap.add_argument("--tasks", nargs="+", default=["pursuit", "collection"])
    ap.add_argument("--steps", type=int, default=6400, help="env steps per timed chunk")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    print(f"{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
          f"jax {jax.__version__}, {jax.devices()[0].device_kind}")
    print("| task | method | old env-steps/s | previous | new | new / old | new / previous | "
          "new, no pair term | new / no pair term |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task in a.tasks:
        for method in a.methods:
            runs = {}
            for label, (cfg, hp) in configs(task, method, a.steps).items():
                tr = make_train(cfg)
                hpa = hp.as_arrays()
                state = jax.jit(tr.init)(jax.random.PRNGKey(0), hpa)
                chunk = jax.jit(tr.update_chunk)
                t0 = time.perf_counter()
                state = _ready(chunk(state, hpa))[0]
                runs[label] = {"fn": chunk, "state": state, "hp": hpa, "times": [],
                               "compile": time.perf_counter() - t0,
                               "steps": cfg.chunk * cfg.batch_steps}
            for _ in range(a.repeats):
                for r in runs.values():
                    t0 = time.perf_counter()
                    r["state"] = _ready(r["fn"](r["state"], r["hp"]))[0]
                    r["times"].append(time.perf_counter() - t0)
            rate = {k: r["steps"] / min(r["times"]) for k, r in runs.items()}
            print(f"| {task} | {method} | {rate['old']:,.0f} | {rate['previous']:,.0f} | "
                  f"{rate['new']:,.0f} | {rate['new'] / rate['old']:.2f} | "
                  f"{rate['new'] / rate['previous']:.2f} | "
                  + (f"{rate['unpaired']:,.0f} | {rate['new'] / rate['unpaired']:.2f} |"
                     if "unpaired" in rate else "- | - |"), flush=True)


if __name__ == "__main__":
    main()
