"""Write ``experiments/RESULTS.md`` from what the result folders hold right now.

Everything in it is generated from files (the study tables, timing and throughput files, run
states), except the discussion, which is the hand-written ``results/discussion.md`` included
verbatim. So RESULTS.md never claims a number that is not in a result file; rerun
``python experiments/reproduce.py results`` (the pipeline also does it after every refresh).

The compute plan simulates the queue: the studies' priority order, ``workers`` workers (default
one, as ``reproduce.py`` runs) taking the next unfinished run when free, each run's time = its
remaining member-env-steps / its rate. A rate is the run's own measured rate when it has one,
else the median measured rate of the same method's trained runs (any task) at the nearest N on
this machine's CPU (``timing.json`` names it: the 2-core VMs change, and HEPN
trains ~2.4x faster on one than on the other), else the median over the same method's runs on any CPU, else the short
pinned-core throughput of its method (``results/throughput/``); the last three are scaled to the
run's N by (N0 / N) ** a, with a = 1.75 for the EGN-based methods and 1.2 for the others (the CPU
calibration's N = 10 -> 30 cost ratios). Rates are per member and ignore how many members a
program vmaps: on one CPU an 18-member sweep measured 1.2-1.6x the member-env-steps/s of HEPN's
3-5-member runs, so a small run estimated from a sweep's rate is optimistic by about that much.
"""
from __future__ import annotations

import json
import math
import os
import time
from statistics import median_high

from studies import execute, paper, pipeline, plan, stability, throughput
from studies.machine import cpu_model

EGN = ("hepn", "epn", "hpn")
STUDY_FILES = {
    "main": ("table.md", ["fig3_{t}.png", "fig3_{t}_eval.png", "episode_{t}_hepn.gif"]),
    "ablation": ("table1.md", ["table1_{t}.png"]),
    "sensitivity": ("fig5.md", ["fig5_{t}.png", "curves_{t}.png"]),
    "agents": (("table2.md", "captures_pursuit.md"), ["table2_{t}.png"]),
    "behaviour": (("table3.md", "captures_pursuit.md"), ["table3_{t}.png"]),
    "transfer": ("transfer.md", ["transfer_{t}.png"]),
    "references": ("table.md", []),
    "variants": ("table.md", ["curves_{t}.png"]),
    "fullbudget": ("table.md", ["curves_{t}.png"]),
    "stability": ("table.md", []),
}


def _own_rate(spec, root) -> tuple[float, str] | None:
    """The run's latest measured training rate (member-env-steps/s) and the device string it
    was measured on, if it has trained."""
    path = os.path.join(spec.directory(root), "timing.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        sessions = json.load(f)["sessions"]
    rates = [(s["member_env_steps_per_s"], s.get("device", ""))
             for s in sessions if s.get("member_env_steps_per_s")]
    return rates[-1] if rates else None


def _scale(method: str, rate: float, from_n: int, to_n: int) -> float:
    alpha = 1.75 if method in EGN else 1.2
    return rate * (from_n / to_n) ** alpha


def _rate(spec, own, measured: dict, trained: dict, cpu: str) -> tuple[float | None, str]:
    """Its own rate (``own``, from ``_own_rate``); else the median rate of the same method's
    trained runs (any task) at the N nearest its N, scaled to it, measured on this CPU, else on
    any CPU; else the short pinned-core throughput (pessimistic: one core), scaled to its N."""
    if own:
        return own[0], "run"
    runs = trained.get(spec.method, [])
    here = [run for run in runs if f"({cpu})" in run[2]]
    for pool, source in ((here, "method's runs, this CPU"), (runs, "method's runs")):
        if pool:       # the runs nearest its N: the N-scaling is only a rough calibration
            gap = {n: abs(math.log(n / spec.num_agents)) for n, _, _ in pool}
            pool = [run for run in pool if gap[run[0]] == min(gap.values())]
            scaled = [_scale(spec.method, r, n, spec.num_agents) for n, r, _ in pool]
            return median_high(scaled), source
    m = measured.get(spec.method)
    if m is None:
        return None, ""
    return _scale(spec.method, m["member_env_steps_per_s"], 10, spec.num_agents), "throughput"


def plan_rows(root: str, scale: str = "paper", workers: int = 1,
              cpu: str | None = None) -> list[dict]:
    """``cpu``: the CPU whose measured rates are preferred (default: this machine's)."""
    cpu = cpu_model() if cpu is None else cpu
    measured = throughput.load(root)
    queue = [it for it in pipeline.items(pipeline.stages_for("all", plan.TASKS), scale)
             if it.kind == "train"]
    own = {it.spec.run_id: _own_rate(it.spec, root) for it in queue}
    trained = {}
    for it in queue:
        if own[it.spec.run_id]:
            rate, device = own[it.spec.run_id]
            trained.setdefault(it.spec.method, []).append((it.spec.num_agents, rate, device))
    free = [0.0] * workers
    rows = []
    for it in queue:
        spec = it.spec
        st = execute.status(spec, root)
        members = len(spec.members())
        rate, source = _rate(spec, own[spec.run_id], measured, trained, cpu)
        left = max(0, st["target"] - st["env_steps"]) * members
        hours = left / rate / 3600 if rate else None
        start = None
        if st["state"] not in ("done", "failed") and hours is not None:
            w = min(range(workers), key=lambda i: free[i])
            start = free[w]
            free[w] += hours
        rows.append({"stage": it.study, "run": spec.run_id, "state": st["state"],
                     "done_steps": st["env_steps"], "target": st["target"], "members": members,
                     "rate": rate, "rate_source": source, "hours_left": hours,
                     "eta_h": (start + hours) if start is not None else None,
                     "wall_h_so_far": execute.wall_seconds(spec.directory(root)) / 3600})
    return rows


def _plan_md(rows) -> str:
    lines = ["| # | first needed by | run | members | progress (env steps / member) | rate "
             "(member-env-steps/s) | est. hours left | est. finish (h from now, 1 worker) |",
             "|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        rate = f"{r['rate']:,.0f} ({r['rate_source']})" if r["rate"] else "not measured"
        left = r["state"] if r["state"] in ("done", "failed") else (
            f"{r['hours_left']:.2f}" if r["hours_left"] is not None else "?")
        eta = f"{r['eta_h']:.1f}" if r["eta_h"] is not None else ""
        lines.append(f"| {i} | {r['stage']} | `{r['run']}` | {r['members']} | "
                     f"{r['done_steps']:,} / {r['target']:,} ({r['state']}) | {rate} | {left} | "
                     f"{eta} |")
    todo = [r for r in rows if r["state"] not in ("done", "failed")]
    known = [r["hours_left"] for r in todo if r["hours_left"] is not None]
    finish = max([r["eta_h"] for r in todo if r["eta_h"] is not None], default=0.0)
    lines.append(f"\nRemaining: {len(todo)} runs, {sum(known):.1f} worker-hours for the "
                 f"{len(known)} with a rate; about {finish:.1f} h of wall-clock with one worker"
                 + (f" ({len(todo) - len(known)} runs without a rate not counted)"
                    if len(known) < len(todo) else "") + ".")
    return "\n".join(lines) + "\n"


BEYOND = {"transfer": "beyond the paper (zero-shot transfer across N).",
          "references": "beyond the paper (no action and scripted controllers, evaluated like the "
                        "trained policies: what the returns above mean on our tasks).",
          "variants": "beyond the paper (HEPN settings: a narrower edge MLP, the paper's own EGN "
                      "form; same seeds and budget as the main run).",
          "fullbudget": "beyond the studies' CPU budgets (HEPN and the MLP at the paper's full "
                        "2.1M env steps on Pursuit and Collection, queued after every other study; "
                        "the GPU script trains the same runs).",
          "stability": "beyond the paper (how often a PPO update moved a policy far: the check "
                       "that found the three faults in `results/diverged/`)."}


def _study_section(study: str, root: str, rel: str) -> str:
    table, figs = STUDY_FILES[study]
    base = os.path.join(root, study)
    claim = paper.CLAIMS.get(study, BEYOND.get(study, ""))
    out = [f"### {study}\n", f"Paper: {claim}\n"]
    tables = (table,) if isinstance(table, str) else table
    for i, name in enumerate(tables):     # the study's table, then any companion tables
        path = os.path.join(base, name)
        if os.path.exists(path):
            with open(path) as f:
                title, body = f.read().split("\n", 1)
            out.append((f"**{title.lstrip('# ')}**\n\n" if i else "") + body.strip() + "\n")
        elif not i:
            out.append("*Not run yet: no table.*\n")
    shown = []
    for t in plan.TASKS:
        for pattern in figs:
            name = pattern.format(t=t)
            if os.path.exists(os.path.join(base, name)):
                shown.append(f"![{name}]({rel}/{study}/{name})")
    if shown:
        out.append(" ".join(shown) + "\n")
    timing = os.path.join(base, "timing.json")
    if os.path.exists(timing):
        with open(timing) as f:
            t = json.load(f)
        out.append(f"Wall-clock so far: {t['train_wall_s'] / 3600:.2f} h of training "
                   "(runs shared between studies counted in each)"
                   + "".join(f"; {k}: {v}" for k, v in t.items()
                             if k not in ("study", "train_wall_s", "runs")) + ".\n")
    return "\n".join(out)


def _current_md(root: str) -> str:
    """The current setup's results (``experiments/learning_study.py report``), if written."""
    path = os.path.join(root, "learning", "README.md")
    if not os.path.exists(path):
        return "*The current defaults' study (`experiments/learning_study.py`) has not run.*\n"
    with open(path) as f:
        body = f.read()
    return ("# The current setup\n\n" + body.split("\n", 1)[1].lstrip("\n")
            .replace("\n## ", "\n### "))


KEPT_MD = (
    "## What is kept here and how to regenerate the rest\n\n"
    "Kept in git under `experiments/results/`: each run's `config.json`, `metrics.csv`, "
    "`eval.csv`, `timing.json` and `summary.json` (`outcome.json`/`outcome.md` for the current "
    "setup's runs); the exported actors of finished study runs (`runs/*/actors/`, parameters "
    "only: the evaluations and `experiments/probe_placement.py` load them, and a run counts as "
    "finished only with them); the study tables, summary CSVs, figures, cached evaluations, logs "
    "and markdown reports; one episode GIF per task (`main/episode_<task>_hepn.gif`). Not kept: "
    "training checkpoints (`checkpoints/` is git-ignored and a finished run's parked copy is "
    "deleted; an unfinished run keeps only its latest one, under `parked/`) and the JSONL twins "
    "of the metric CSVs.\n\n"
    "```\nmake reproduce STUDY=main                 # a study's runs, evaluations, tables and "
    "figures (main | ablation | sensitivity | agents | behaviour | transfer | variants | "
    "references | fullbudget | all)\n"
    "python experiments/reproduce.py results   # this file, from the result folders\n"
    ".venv/bin/python experiments/learning_study.py compare   # the current setup's runs\n"
    ".venv/bin/python experiments/learning_study.py report    # their tables "
    "(results/learning/README.md)\n```\n\n"
    "Finished runs are skipped, so a finished study run's checkpoints come back only by "
    "training it again: move its folder out of `results/runs/` and rerun its study (`make "
    "reproduce STUDY=<study> ARGS=\"--tasks <task>\"`), which trains it with the same config, "
    "seeds and schedule and leaves its checkpoints in the (git-ignored) `checkpoints/` folder. "
    "The current setup's runs delete theirs when they finish; `make train TASK=<task> "
    "METHOD=<method>` trains one run with the library's defaults and keeps its checkpoints "
    "under `runs/`.\n")


def write(root: str, path: str, scale: str = "paper") -> str:
    rel = os.path.relpath(root, os.path.dirname(os.path.abspath(path)))
    rows = plan_rows(root, scale)
    done = sum(r["state"] == "done" for r in rows)
    partial = [r["run"] for r in rows if r["state"] == "partial"]
    measured = throughput.load(root)
    parts = [
        "# Results: HEPN reproduction (paper Section 5) and beyond\n",
        f"*Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by "
        "`python experiments/reproduce.py results` from the files under "
        f"`experiments/results/`. {done} of {len(rows)} training runs finished"
        + (f"; in progress: {', '.join('`' + p + '`' for p in partial)}" if partial else "")
        + ". Everything marked *not run* or *partial* has not been (fully) run yet.*\n",
        KEPT_MD,
        _current_md(root),
        "# The old setup: the studies below\n",
        "Every study from here on trained with the earlier defaults: the MAPPO reference "
        "schedule (16 envs x 200 steps, 10 epochs, 1 minibatch, lr 7e-4, entropy 0.01, team "
        "credit, unbounded log-std), on the original task rules (`envs.ORIGINAL_RULES`: Pursuit's "
        "capped nearest-pursuer reward and local sighting, Collection's 0.01 distance shaping and "
        "fixed pool order). Under it no method did better than standing still on Pursuit or "
        "Collection. The runs stay as they were trained and evaluated.\n",
        "## How to reproduce\n",
        "```\nmake reproduce STUDY=main          # or ablation | sensitivity | agents | "
        "behaviour | transfer | all\nmake reproduce STUDY=all   # the whole queue: one worker on "
        "both cores (as fast as two pinned workers for this queue, 2026-12)\n"
        "python experiments/reproduce.py all --plan   "
        "# the queue and the state of every run\n```\n",
        "Every command resumes: finished runs are skipped, interrupted runs continue from their "
        "last checkpoint, evaluations are cached. Checkpoints stay on the machine that trained "
        "(`checkpoints/` is git-ignored); `python experiments/reproduce.py park` copies the "
        "latest one of every unfinished run to its git-kept `parked/` folder, from which a fresh "
        "checkout resumes (a run with neither restarts from scratch).\n",
        "On a GPU, `experiments/device_runs.py` is the prepared script: "
        "HEPN and the MLP on Pursuit and Collection at the paper's full 2.1M env steps with this "
        "schedule (the `fullbudget` study's runs, which the CPU queue trains last), plus a device "
        "throughput table (its docstring has the exact command). No number here comes from a "
        "GPU.\n",
        "## Budgets, seeds, protocol\n",
        _budget_md(),
        "## Compute plan and estimates\n",
        ("Short measured throughput (1 member, one pinned core, Rendezvous N = 10, one "
         "update of 16 x 200 env steps after compilation): "
         + ", ".join(f"{plan_name(m)} {r['member_env_steps_per_s']:,.0f}"
                     for m, r in sorted(measured.items()))
         + f" member-env-steps/s (device: {next(iter(measured.values()))['device']}, "
           f"measured {next(iter(measured.values()))['measured']}).\n") if measured else
        "Throughput not measured yet.\n",
        f"A run's rate is its own last measured one (*run*); for a run not started, the median of "
        f"its method's runs on this CPU ({cpu_model()}), else on any CPU, scaled to its N; else "
        "the short throughput above (module docstring of `experiments/studies/results_md.py`).\n",
        _plan_md(rows),
        "## Results per study (ours next to the paper)\n",
    ]
    stability.write(root, scale)
    for study in ("main", "ablation", "sensitivity", "agents", "behaviour", "transfer",
                  "variants", "fullbudget", "references", "stability"):
        parts.append(_study_section(study, root, rel))
    disc = os.path.join(root, "discussion.md")
    parts.append("## Discussion: where we agree with the paper and where not\n")
    if os.path.exists(disc):
        with open(disc) as f:
            parts.append(f.read())
    else:
        parts.append("*No discussion written yet.*\n")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(parts))
    os.replace(tmp, path)
    return path


def plan_name(method: str) -> str:
    return paper.METHOD_NAMES.get(method, method)


def _budget_md() -> str:
    rows = []
    for study in ("main", "ablation", "sensitivity", "agents"):
        for task in plan.TASKS:
            b = plan.budget(study, task)
            ns = "5, 15, 20, 30" if study == "agents" else "10"
            paper_steps = plan.PAPER_CHECKPOINTS[task][1]
            extra = f"; early checkpoint {b.early_steps:,}" if study == "sensitivity" else ""
            rows.append(f"| {study} | {task} | {ns} | {b.total_steps:,}{extra} | "
                        f"{len(b.seeds)} ({', '.join(map(str, b.seeds))}) | ~{paper_steps:,}, 5 |")
    for task in plan.FULLBUDGET_TASKS:
        b = plan.budget("fullbudget", task)
        rows.append(f"| fullbudget (HEPN, MLP) | {task} | 10 | {b.total_steps:,} | "
                    f"{len(b.seeds)} ({', '.join(map(str, b.seeds))}) | "
                    f"~{plan.PAPER_CHECKPOINTS[task][1]:,}, 5 |")
    head = ("| study | task | N | env steps per seed (ours) | seeds (ours) | paper: env steps, "
            "seeds |\n|---|---|---|---|---|---|\n")
    return (head + "\n".join(rows) + "\n\nBehaviour and transfer evaluate the main study's "
            "policies (no training of their own). Every method in a study has the same budget, "
            "seeds, schedule and hyper-parameters: the trainer's defaults (MAPPO reference: 16 "
            "envs x 200-step rollouts per update, 10 epochs, 1 minibatch, lr 7e-4, clip 0.2, "
            "entropy 0.01, gamma 0.99, GAE 0.95, value normalisation), network defaults, "
            f"partition-loss coefficient {plan.PARTITION_COEF} fixed before any run (no effect on "
            "methods without a partition); nothing was tuned for any method. Each study folder's "
            "`protocol.md` holds the exact configs.\n")
