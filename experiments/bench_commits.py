"""Training throughput of the same configuration at two commits, timed in alternation.

    .venv/bin/python experiments/bench_commits.py 9b20627 HEAD --task pursuit
    .venv/bin/python experiments/bench_commits.py 9b20627 HEAD --methods mlp hepn --rounds 3
    .venv/bin/python experiments/bench_commits.py 9b20627 HEAD \
        --variant 'linear={"net": {"obs_transform": "linear"}, "critic": {"obs_transform": "linear"}}'

Each commit is checked out into a temporary git worktree; every (method, commit) pair is timed in
its own fresh Python process that imports that tree's ``src`` and runs this file's
:func:`time_update` (one jitted chunk of ``--updates`` PPO updates including the rollouts; compile
and one warm-up call apart; best of ``--repeats`` calls). The commits alternate within every
round (A B, then B A), so both see the same machine load; the table keeps each pair's best round.
A ``--variant NAME=JSON`` is one more column: the second commit with those TrainConfig fields
merged in (e.g. a default that changed between the commits put back).
The configuration is written out field by field (the same for both commits, whatever their
defaults): N = 10, 64 envs x 50 steps per update, 5 epochs x 4 minibatches, HEPN with K = 3.
Adds its table at the top of experiments/results/bench_commits.md.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile

from machine import cpu_model

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
METHODS = ("mlp", "hepn", "esp", "graphsage", "gcs")
FIELDS = dict(num_agents=10, num_envs=64, rollout_length=50, num_epochs=5, num_minibatches=4)


def time_update(task: str, method: str, updates: int, repeats: int, extra=None) -> dict:
    """Env steps/s of one jitted chunk of ``updates`` updates (run in the commit's process)."""
    import time

    import jax
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.trainer import make_train
    extra = dict(extra or {})
    net = {**({"num_clusters": 3} if method == "hepn" else {}), **extra.pop("net", {})}
    cfg = TrainConfig(task=task, method=method, net=net, chunk_updates=updates,
                      total_steps=updates * 64 * 50 * 100, **FIELDS, **extra)
    tr = make_train(cfg)
    hp = HParams().as_arrays()
    state = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    chunk = jax.jit(tr.update_chunk)
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(chunk(state, hp))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, hp))
        best = min(best, time.perf_counter() - t0)
    return {"compile_s": compile_s, "steps_per_s": updates * tr.config.batch_steps / best}


def _measure(tree: str, task: str, method: str, updates: int, repeats: int, extra=None) -> dict:
    code = (f"import sys, json; sys.path.insert(0, {os.path.join(tree, 'src')!r}); "
            f"sys.path.insert(0, {HERE!r}); import bench_commits as b; "
            f"import hepn_jax; assert hepn_jax.__file__.startswith({tree!r}), hepn_jax.__file__; print(json.dumps(b.time_update({task!r}, {method!r}, {updates}, {repeats}, {extra!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def _rev(commit: str) -> str:
    return subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", commit], capture_output=True,
                          text=True, check=True).stdout.strip()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--task", default="pursuit")
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                    help="one more column: the second commit with these TrainConfig fields")
    a = ap.parse_args(argv)
    revs = [_rev(a.before), _rev(a.after)]
    variants = [(name, json.loads(js)) for name, js in (v.split("=", 1) for v in a.variant)]
    columns = [(revs[0], 0, None), (revs[1], 1, None)] + [
        (f"{revs[1]} {name}", 1, extra) for name, extra in variants]
    with tempfile.TemporaryDirectory() as tmp:
        trees = []
        for rev in revs:
            tree = os.path.join(tmp, rev)
            subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", tree, rev],
                           capture_output=True, check=True)
            trees.append(tree)
        try:
            best = {}
            for method in a.methods:
                for r in range(a.rounds):
                    order = range(len(columns)) if r % 2 == 0 else reversed(range(len(columns)))
                    for i in order:
                        label, tree, extra = columns[i]
                        m = _measure(trees[tree], a.task, method, a.updates, a.repeats, extra)
                        key = (method, i)
                        if key not in best or m["steps_per_s"] > best[key]["steps_per_s"]:
                            best[key] = m
                        print(method, label, f"{m['steps_per_s']:,.0f} env-steps/s", flush=True)
        finally:
            for tree in trees:
                subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", tree],
                               capture_output=True)
    lines = [f"## {a.task}, {revs[0]} -> {revs[1]} ({datetime.date.today()}, "
             f"{cpu_model()}, {os.cpu_count()} cores)", "",
             f"N = 10, 64 envs x 50 steps, 5 epochs x 4 minibatches; env steps/s of {a.updates} "
             f"updates per call, best of {a.repeats} calls and {a.rounds} alternating rounds."
             + "".join(f" {n}: {revs[1]} with {json.dumps(e)}." for n, e in variants), "",
             "| method | " + " | ".join(c[0] for c in columns) + " | "
             + " | ".join(f"{c[0]} / {revs[0]}" for c in columns[1:]) + " |",
             "|---|" + "---|" * (2 * len(columns) - 1)]
    for method in a.methods:
        rates = [best[(method, i)]["steps_per_s"] for i in range(len(columns))]
        lines.append(f"| {method} | " + " | ".join(f"{v:,.0f}" for v in rates) + " | "
                     + " | ".join(f"{v / rates[0]:.2f}" for v in rates[1:]) + " |")
    table = "\n".join(lines) + "\n"
    print(table)
    path = os.path.join(HERE, "results", "bench_commits.md")
    old = open(path).read() if os.path.exists(path) else ""
    with open(path, "w") as f:
        f.write(table + ("\n" + old if old else ""))


if __name__ == "__main__":
    main()
