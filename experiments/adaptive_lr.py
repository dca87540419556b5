"""The KL-adaptive learning rate against the constant one, at the budget of ``make train``.

HEPN's policy can move far in one optimiser step late in a run: on Pursuit the approximate KL
of single updates reaches 1-2 (healthy: ~0.01) while the KL early stop already limits every
update to its first minibatch step, and the return falls back. ``lr_schedule="adaptive"``
(``train.ppo.adapt_lr_scale``) scales both learning rates by 1/1.5 after an update whose KL
passed twice ``target_kl`` and by 1.5 after one below half of it. This runs ``make train``'s
configuration (the task's ``config.TASK_STEPS``, one seed) with each schedule for the methods
and tasks named, and writes one row per run: the final deterministic evaluation, the largest
per-update KL, the updates above 1 and above 0.1, the final multiplier, and the wall time.

    .venv/bin/python experiments/adaptive_lr.py                      # hepn and mlp on pursuit
    .venv/bin/python experiments/adaptive_lr.py --tasks pursuit collection --methods hepn

Rows -> results/learning/adaptive-lr/<task>-<method>-<schedule>-s<seed>.json, table -> README.md.
"""
import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "learning", "adaptive-lr")
SCHEDULES = ("constant", "adaptive")
sys.path.insert(0, HERE)


def run(task, method, schedule, seed):
    """One run of ``make train``'s configuration with ``schedule``; returns its row."""
    import jax
    from hepn_jax.train.config import TASK_STEPS, HParams, TrainConfig
    from hepn_jax.train.outcome import write_outcome
    from hepn_jax.train.runner import Runner, read_rows
    from machine import cpu_model
    path = os.path.join(OUT, f"{task}-{method}-{schedule}-s{seed}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    folder = path[:-len(".json")]
    shutil.rmtree(folder, ignore_errors=True)          # an unfinished run starts again
    config = TrainConfig(task=task, method=method, num_agents=10, total_steps=TASK_STEPS[task],
                         lr_schedule=schedule)
    start = time.time()
    runner = Runner(config, [(seed, HParams())], folder, progress=False)
    runner.run()
    wall = time.time() - start
    write_outcome(runner)
    with open(os.path.join(folder, "outcome.json")) as f:
        out = json.load(f)
    rows = read_rows(os.path.join(folder, "metrics.jsonl"))
    kl = np.array([r["approx_kl"] for r in rows])
    returns = [r["episode_return"] for r in rows if r["episode_return"] == r["episode_return"]]
    row = {"task": task, "method": method, "schedule": schedule, "seed": seed,
           "env_steps": TASK_STEPS[task], "eval_return": out["policy_eval_return"],
           "captures": out["members"][0].get("eval_terminated"),
           "no_action_return": out["references"]["zero"]["eval_return"],
           "max_kl": float(kl.max()), "updates_kl_above_1": int((kl > 1).sum()),
           "updates_kl_above_0.1": int((kl > 0.1).sum()), "updates": len(rows),
           "best_training_return": float(max(returns)) if returns else None,
           "last_training_return": returns[-1] if returns else None,
           "lr_scale_end": rows[-1].get("lr_scale", 1.0),
           "wall_s": round(wall, 1), "machine": cpu_model()}
    shutil.rmtree(os.path.join(folder, "checkpoints"), ignore_errors=True)
    with open(path, "w") as f:
        json.dump(row, f, indent=2)
    jax.clear_caches()
    return row


def table(rows):
    lines = ["| task | method | schedule | eval return (no action) | captures | largest KL | "
             "updates with KL > 1 / > 0.1 (of all) | training return: best / last | "
             "final lr multiplier | wall s |", "|---" * 10 + "|"]
    for r in rows:
        caps = "-" if r["captures"] is None or r["task"] != "pursuit" else f"{r['captures']:.0%}"
        lines.append(
            f"| {r['task']} | {r['method']} | {r['schedule']} | {r['eval_return']:.1f} "
            f"({r['no_action_return']:.1f}) | {caps} | {r['max_kl']:.3g} | "
            f"{r['updates_kl_above_1']} / {r['updates_kl_above_0.1']} ({r['updates']}) | "
            f"{r['best_training_return']:.1f} / {r['last_training_return']:.1f} | "
            f"{r['lr_scale_end']:.3g} | {r['wall_s']:.0f} |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pursuit"])
    ap.add_argument("--methods", nargs="+", default=["hepn", "mlp"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    a = ap.parse_args()
    os.makedirs(OUT, exist_ok=True)
    for task in a.tasks:
        for method in a.methods:
            for seed in a.seeds:
                for schedule in SCHEDULES:
                    run(task, method, schedule, seed)
    rows = []
    for name in sorted(os.listdir(OUT)):
        if name.endswith(".json"):
            with open(os.path.join(OUT, name)) as f:
                rows.append(json.load(f))
    with open(os.path.join(OUT, "README.md"), "w") as f:
        f.write("# The KL-adaptive learning rate at the budget of `make train`\n\n"
                "`experiments/adaptive_lr.py`: one seed per row, N = 10, every other setting "
                "the defaults; the evaluation is the final policy's mean actions on the task's "
                "32 evaluation starts.\n\n" + "\n".join(table(rows)) + "\n")


if __name__ == "__main__":
    main()
