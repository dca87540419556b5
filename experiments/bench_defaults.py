"""Training throughput of the current defaults against the earlier ones, in one process.

    .venv/bin/python experiments/bench_defaults.py [--methods mlp hepn] [--tasks pursuit]

"old" is ``config.REFERENCE_SCHEDULE`` (16 envs x 200 steps, 10 epochs, 1 minibatch, team
credit) on ``envs.ORIGINAL_RULES`` with the format-2 log-std; "new" is today's ``TrainConfig``
and ``HParams``. Both train N = 10 for one jitted chunk of ``--updates`` updates (3,200 env steps
each), compiled and run once first, then timed over ``--repeats`` calls, interleaved old/new.
Prints a markdown table (env steps/s, compile apart).
"""
from __future__ import annotations

import argparse
import platform
import time


def _ready(tree):
    import jax
    for leaf in jax.tree.leaves(tree):
        leaf.block_until_ready()
    return tree


def configs(task, method, updates):
    from hepn_jax.envs import ORIGINAL_RULES
    from hepn_jax.nets import LEGACY_DEFAULTS
    from hepn_jax.train.config import REFERENCE_SCHEDULE, HParams, TrainConfig
    net = {"num_clusters": 3} if method in ("hepn", "hpn") else {}
    steps = updates * 3200 * 100
    new = (TrainConfig(task=task, method=method, net=net, total_steps=steps,
                       chunk_updates=updates), HParams())
    old_net = {**LEGACY_DEFAULTS[2]["*"], **net,
               **({"x_scale": 0.02} if method in ("hepn", "epn", "hpn") else {})}
    old = (TrainConfig(task=task, method=method, net=old_net, total_steps=steps,
                       chunk_updates=updates, env=dict(ORIGINAL_RULES[task]),
                       critic={"obs_scale": 1.0}, **REFERENCE_SCHEDULE["config"]),
           HParams(**REFERENCE_SCHEDULE["hparams"]))
    return {"old": old, "new": new}


def main():
    import jax
    from hepn_jax.train.trainer import make_train
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="+", default=["mlp", "hepn"])
    ap.add_argument("--tasks", nargs="+", default=["pursuit", "collection"])
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    print(f"{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
          f"jax {jax.__version__}, {jax.devices()[0].device_kind}")
    print("| task | method | old env-steps/s | new env-steps/s | new / old | compile s old, new |")
    print("|---|---|---|---|---|---|")
    for task in a.tasks:
        for method in a.methods:
            runs = {}
            for label, (cfg, hp) in configs(task, method, a.updates).items():
                tr = make_train(cfg)
                hpa = hp.as_arrays()
                state = jax.jit(tr.init)(jax.random.PRNGKey(0), hpa)
                chunk = jax.jit(tr.update_chunk)
                t0 = time.perf_counter()
                state = _ready(chunk(state, hpa))[0]
                runs[label] = {"fn": chunk, "state": state, "hp": hpa, "times": [],
                               "compile": time.perf_counter() - t0, "steps": cfg.chunk * 3200}
            for _ in range(a.repeats):
                for r in runs.values():
                    t0 = time.perf_counter()
                    r["state"] = _ready(r["fn"](r["state"], r["hp"]))[0]
                    r["times"].append(time.perf_counter() - t0)
            rate = {k: r["steps"] / min(r["times"]) for k, r in runs.items()}
            print(f"| {task} | {method} | {rate['old']:,.0f} | {rate['new']:,.0f} | "
                  f"{rate['new'] / rate['old']:.2f} | {runs['old']['compile']:.0f}, "
                  f"{runs['new']['compile']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
