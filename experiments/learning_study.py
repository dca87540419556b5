"""Does every method learn every task with the library's defaults? Tuning grid, comparison, targets.

    .venv/bin/python experiments/learning_study.py tune      # the learning-rate grid, held-out seed
    .venv/bin/python experiments/learning_study.py compare   # methods x tasks x seeds
    .venv/bin/python experiments/learning_study.py report    # tables -> results/learning/README.md

Every run trains with ``TrainConfig`` / ``HParams`` defaults (N = 10) apart from the fields a
stage sets, through ``hepn-train``'s own code (:class:`hepn_jax.train.runner.Runner`), and is
evaluated with :func:`hepn_jax.train.outcome.write_outcome`: mean actions and training noise on
the same episodes as no action, the scripted controller and (Pursuit) the privileged encirclement.
Each run writes its folder under ``experiments/results/learning/<stage>/`` as it goes; a stage
skips the runs whose ``outcome.json`` exists, so an interrupted stage resumes where it stopped.

* ``tune``: every method in ``--methods`` gets the same grid (``--lrs``, actor and critic alike)
  on the held-out seed ``TUNE_SEED`` (never reported in ``compare``), at ``--steps`` per run on
  Collection and Pursuit. The chosen rate is the one with the best mean rank of the
  deterministic evaluation return over the two tasks.
* ``compare``: seeds 0..S-1 at ``--steps`` per run (default: the task's
  ``config.TASK_STEPS``, the budget of ``make train``) with the defaults.
* ``budget``: the same at the paper's budget per task (``PAPER_STEPS``: Rendezvous 400k,
  Pursuit and Collection 2.1M env steps), or ``--steps``, into ``results/learning/budget/``.
"""
from __future__ import annotations

import argparse
import json
import os
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "learning")
TUNE_SEED = 100
TASKS = ("rendezvous", "pursuit", "collection")
PAPER_STEPS = {"rendezvous": 400_000, "pursuit": 2_112_000, "collection": 2_112_000}


def _net(method):
    return {"num_clusters": 3} if method in ("hepn", "hpn") else {}


def run_one(stage, task, method, seed, steps, hparams=None, tag=""):
    """Train one run (or read its finished outcome); returns its outcome dict."""
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.outcome import write_outcome
    from hepn_jax.train.runner import Runner
    name = f"{task}-{method}-s{seed}{tag}"
    folder = os.path.join(OUT, stage, name)
    done = os.path.join(folder, "outcome.json")
    if os.path.exists(done):
        with open(done) as f:
            return json.load(f)
    config = TrainConfig(task=task, method=method, num_agents=10, net=_net(method),
                         total_steps=steps, checkpoint_every=10_000, eval_every=10, eval_envs=32)
    hp = HParams(**(hparams or {}))
    t0 = time.time()
    runner = Runner(config, [(seed, hp)], folder, progress=False)
    summary = runner.run()
    wall = time.time() - t0
    write_outcome(runner)
    with open(done) as f:
        out = json.load(f)
    out.update({"wall_s": wall, "steps_per_s": summary["steps_per_s"], "hparams": hp.to_dict()})
    with open(done, "w") as f:
        json.dump(out, f, indent=2)
    import shutil
    shutil.rmtree(os.path.join(folder, "checkpoints"), ignore_errors=True)   # finished: no state
    print(f"{stage} {name}: eval {out['policy_eval_return']:.1f} (noisy "
          f"{out['policy_noisy_eval_return']:.1f}, no action {out['no_action_eval_return']:.1f}) "
          f"in {wall:.0f} s", flush=True)
    return out


def tune(methods, lrs, steps):
    for method in methods:
        for task in ("pursuit", "collection"):
            for lr in lrs:
                run_one("tune", task, method, TUNE_SEED, steps, {"lr": lr, "critic_lr": lr},
                        tag=f"-lr{lr:g}")


def compare(methods, tasks, seeds, steps, stage="compare"):
    from hepn_jax.train.config import TASK_STEPS
    default = PAPER_STEPS if stage == "budget" else TASK_STEPS
    for seed in range(seeds):
        for task in tasks:
            for method in methods:
                run_one(stage, task, method, seed, steps or default[task])


KEYS = {"pursuit": [("captures", "eval_terminated"), ("median steps", "eval_end_step_median"),
                    ("mean distance", "eval/d_mean_mean")],
        "collection": [("mined/step", "eval/mined_mean"),
                       ("pairs/step", "eval/agent_collisions_mean")],
        "rendezvous": [("pair-dist sum @200", "eval/pairwise_distance_sum@200")]}


def _load(stage):
    rows = []
    folder = os.path.join(OUT, stage)
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        path = os.path.join(folder, name, "outcome.json")
        if os.path.exists(path):
            with open(path) as f:
                rows.append({"name": name, **json.load(f)})
    return rows


def _fmt(v):
    return "-" if v is None or v != v else f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def report():
    lines = ["# Learning with the defaults", "",
             "Written by `experiments/learning_study.py report` from the run folders beside it.",
             "Deterministic = mean actions; noisy = the training noise; the references run on",
             "the same episodes (seed 0's starts for the mean of a method).", ""]
    notes = os.path.join(OUT, "notes.md")       # the measured ladder and findings, by hand
    if os.path.exists(notes):
        with open(notes) as f:
            lines += [f.read().strip(), ""]
    tune_rows = _load("tune")
    if tune_rows:
        lines += ["## Tuning grid (held-out seed %d, 64k env steps)" % TUNE_SEED, "",
                  "Run with the log-std at init -1.0, max -0.5 (today's default) and lr the "
                  "grid value for actor and critic; every method the same grid.", "",
                  "| task | method | lr | deterministic | noisy | no action | wall s |",
                  "|---|---|---|---|---|---|---|"]
        for r in tune_rows:
            lines.append(f"| {r['task']} | {r['method']} | {r['hparams']['lr']:g} | "
                         f"{_fmt(r['policy_eval_return'])} | {_fmt(r['policy_noisy_eval_return'])}"
                         f" | {_fmt(r['no_action_eval_return'])} | {r['wall_s']:.0f} |")
        lines.append("")
    for stage in ("compare", "budget"):
        lines += _stage_tables(stage)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def _stage_tables(stage):
    import numpy as np
    lines = []
    rows = _load(stage)
    for task in TASKS:
        sub = [r for r in rows if r["task"] == task]
        if not sub:
            continue
        keys = KEYS[task]
        lines += [f"## {task} (N = 10, {sub[0]['env_steps']:,} env steps per seed; `{stage}`)", "",
                  "| policy | seeds | deterministic return | noisy return | "
                  + " | ".join(k for k, _ in keys) + " | env-steps/s | wall s |",
                  "|---|---|---|---|" + "---|" * len(keys) + "---|---|"]
        for method in sorted({r["method"] for r in sub}):
            rs = [r for r in sub if r["method"] == method]
            det = [r["policy_eval_return"] for r in rs]
            noisy = [r["policy_noisy_eval_return"] for r in rs]
            cells = [f"{np.mean(det):.1f} ± {np.std(det):.1f}", f"{np.mean(noisy):.1f}"]
            for _, k in keys:
                vals = [r["members"][0].get(k, float("nan")) for r in rs]
                cells.append(_fmt(float(np.nanmean(vals)) if np.isfinite(vals).any() else None))
            rate = np.mean([r["steps_per_s"] for r in rs])
            lines.append(f"| {method} | {len(rs)} | " + " | ".join(cells)
                         + f" | {rate:.0f} | {np.mean([r['wall_s'] for r in rs]):.0f} |")
        refs = sub[0]["references"]
        for name, ev in refs.items():
            cells = [f"{ev['eval_return']:.1f}", "-"] + [_fmt(ev.get(k)) for _, k in keys]
            lines.append(f"| {name} (reference) | - | " + " | ".join(cells) + " | - | - |")
        lines.append("")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("stage", choices=["tune", "compare", "budget", "report"])
    ap.add_argument("--methods", nargs="+", default=["mlp", "hepn"])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--lrs", type=float, nargs="+", default=[5e-4, 1e-3])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=None,
                    help="env steps per run (tune: 64k; compare: the task's TASK_STEPS; "
                         "budget: PAPER_STEPS)")
    a = ap.parse_args()
    if a.stage == "tune":
        tune(a.methods, a.lrs, a.steps or 64_000)
    elif a.stage in ("compare", "budget"):
        compare(a.methods, a.tasks, a.seeds, a.steps, a.stage)
    report()


if __name__ == "__main__":
    main()
