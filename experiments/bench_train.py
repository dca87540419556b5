"""Training throughput of every method (env steps/s including env and updates), compile time apart.

    .venv/bin/python experiments/bench_train.py                 # all methods, N = 10, + sweep modes
    .venv/bin/python experiments/bench_train.py --methods mlp hepn --updates 2 --no-sweep

Per method: the default schedule of ``TrainConfig`` (16 envs x 50-step rollouts = 800 env steps
per update, 5 epochs x 4 minibatches) on Rendezvous with N agents; one jitted chunk of ``--updates``
updates is compiled (timed apart), run once to warm up, then timed over ``--repeats`` calls.
Sweep modes (MLP and HEPN, ``--sweep-seeds`` seeds): one process with the members vmapped on one
device, one process with the member axis sharded over 2 forced host devices, and one process per
member pinned to its own core, started together behind a barrier; each reports aggregate
env steps/s. Adds its table at the top of experiments/results/bench_train.md (earlier runs kept
below it).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
METHODS = ("mlp", "hepn", "epn", "hpn", "gpn", "graphsage", "esp", "gcs")


def _ready(tree):
    """Block on every leaf (``jax.block_until_ready`` on the whole runner-state pytree hung
    here with jax 0.10.2 on CPU; per-leaf blocking does not)."""
    for leaf in __import__("jax").tree.leaves(tree):
        leaf.block_until_ready()
    return tree


def _config(method, n, updates, task):
    from hepn_jax.train.config import TrainConfig
    net = {"num_clusters": 3} if method in ("hepn", "hpn") else {}
    return TrainConfig(task=task, method=method, num_agents=n, net=net, chunk_updates=updates,
                       total_steps=updates * 3200 * 1000)


def bench_method(method, n, updates, repeats, task, members=0):
    """Time one chunk; members > 0 vmaps that many seeds (the sweep program)."""
    import jax
    import jax.numpy as jnp
    from hepn_jax.train.config import HParams
    from hepn_jax.train.runner import stack_hparams
    from hepn_jax.train.trainer import make_train
    cfg = _config(method, n, updates, task)
    tr = make_train(cfg)
    if members:
        keys = jnp.stack([jax.random.PRNGKey(s) for s in range(members)])
        hp = stack_hparams([HParams()] * members)
        init, chunk = tr.members_init, jax.jit(jax.vmap(tr.update_chunk))
        state = init(keys, hp)
        if len(jax.devices()) > 1:
            import numpy as np
            mesh = jax.sharding.Mesh(np.array(jax.devices()), ("m",))
            spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("m"))
            state, hp = jax.device_put(state, spec), jax.device_put(hp, spec)
    else:
        hp = HParams().as_arrays()
        init, chunk = jax.jit(tr.init), jax.jit(tr.update_chunk)
        state = init(jax.random.PRNGKey(0), hp)
    _ready(state)
    t0 = time.perf_counter()
    compiled = chunk.lower(state, hp).compile()
    t_compile = time.perf_counter() - t0
    state, m = compiled(state, hp)          # warm-up
    _ready(m)
    return compiled, state, hp, cfg, t_compile


def timed(compiled, state, hp, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, m = compiled(state, hp)
        _ready(m)
        times.append(time.perf_counter() - t0)
    return min(times), sorted(times)[len(times) // 2]


def worker(a):
    if a.core is not None:
        os.sched_setaffinity(0, {a.core})
    compiled, state, hp, cfg, t_compile = bench_method(a.method, a.num_agents, a.updates,
                                                       a.repeats, a.task, members=a.members)
    if a.barrier:
        open(f"{a.barrier}.{a.core}", "w").close()
        while len([f for f in os.listdir(os.path.dirname(a.barrier))
                   if f.startswith(os.path.basename(a.barrier) + ".")]) < a.barrier_n:
            time.sleep(0.05)
    best, median = timed(compiled, state, hp, a.repeats)
    steps = max(a.members, 1) * a.updates * cfg.batch_steps
    print(json.dumps({"compile_s": t_compile, "best_s": best, "median_s": median,
                      "env_steps": steps, "rate": steps / median}))


def _spawn(args, env=None):
    return subprocess.Popen([sys.executable, __file__, "--worker"] + args, env=env,
                            stdout=subprocess.PIPE, text=True)


def _result(proc):
    out, _ = proc.communicate()
    if proc.returncode:
        raise RuntimeError(f"worker failed ({proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def sweep_modes(method, a):
    import tempfile
    base = ["--method", method, "--num-agents", str(a.num_agents), "--updates", str(a.updates),
            "--repeats", str(a.repeats), "--task", a.task]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    rows = {}
    rows["1 process, 1 device, seeds vmapped"] = _result(
        _spawn(base + ["--members", str(a.sweep_seeds)], env))
    shard_env = {**env, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    rows["1 process, 2 devices, member axis sharded"] = _result(
        _spawn(base + ["--members", str(a.sweep_seeds)], shard_env))
    barrier = os.path.join(tempfile.mkdtemp(), "ready")
    per = a.sweep_seeds // 2
    procs = [_spawn(base + ["--members", str(per), "--core", str(i), "--barrier", barrier,
                            "--barrier-n", "2"], env) for i in range(2)]
    res = [_result(p) for p in procs]
    rows["2 processes, 1 core each, seeds split"] = {
        "compile_s": max(r["compile_s"] for r in res), "median_s": max(r["median_s"] for r in res),
        "rate": sum(r["rate"] for r in res), "env_steps": sum(r["env_steps"] for r in res)}
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--num-agents", type=int, default=10)
    ap.add_argument("--task", default="rendezvous")
    ap.add_argument("--updates", type=int, default=2, help="updates per timed chunk")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sweep-seeds", type=int, default=2)
    ap.add_argument("--sweep-methods", nargs="+", default=["mlp", "hepn"])
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_train.md"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--members", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--core", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--barrier-n", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="mlp", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        return worker(a)
    import jax
    from machine import cpu_model
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    c = _config("mlp", a.num_agents, a.updates, a.task)
    lines = [f"# Training throughput, {a.task}, N = {a.num_agents} ({stamp})",
             "",
             f"Default schedule: {c.num_envs} envs x {c.rollout_length} steps = "
             f"{c.batch_steps:,} env steps per update, {c.num_epochs} epochs x "
             f"{c.num_minibatches} minibatches; {a.updates} updates per timed chunk, median of "
             f"{a.repeats}; "
             f"device: {jax.devices()[0].device_kind} ({cpu_model()}), {os.cpu_count()} CPU cores "
             f"visible; load average at start {os.getloadavg()[0]:.1f}.",
             "",
             "| method | compile (s) | env-steps/s | agent-steps/s | vs MLP |",
             "|---|---|---|---|---|"]
    rates = {}
    for method in a.methods:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        r = _result(_spawn(["--method", method, "--num-agents", str(a.num_agents), "--updates",
                            str(a.updates), "--repeats", str(a.repeats), "--task", a.task], env))
        rates[method] = r["rate"]
        ratio = r["rate"] / rates["mlp"] if "mlp" in rates else float("nan")
        lines.append(f"| {method} | {r['compile_s']:.1f} | {r['rate']:,.0f} | "
                     f"{r['rate'] * a.num_agents:,.0f} | {ratio:.2f} |")
        print(lines[-1], flush=True)
    if not a.no_sweep:
        lines += ["", f"## Sweep over {a.sweep_seeds} seeds: one process vs sharded vs processes",
                  "", "| method | mode | compile (s) | aggregate env-steps/s | vs 1 process |",
                  "|---|---|---|---|---|"]
        for method in a.sweep_methods:
            rows = sweep_modes(method, a)
            ref = next(iter(rows.values()))["rate"]
            for mode, r in rows.items():
                lines.append(f"| {method} | {mode} | {r['compile_s']:.1f} | {r['rate']:,.0f} | "
                             f"{r['rate'] / ref:.2f} |")
                print(lines[-1], flush=True)
    lines += ["", f"Load average at the end: {os.getloadavg()[0]:.1f} (other work on the machine "
              "slows every row alike; compare ratios)."]
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    earlier = open(a.out).read() if os.path.exists(a.out) else ""   # newest run first
    with open(a.out, "w") as f:
        f.write("\n".join(lines) + "\n" + (f"\n{earlier}" if earlier else ""))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
