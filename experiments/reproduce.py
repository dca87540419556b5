"""Reproduce the paper's studies (Section 5) in the old setup, and go past them.

    python experiments/reproduce.py main          # Fig. 3: five methods, three tasks, N = 10
    python experiments/reproduce.py ablation      # Table 1: HEPN, EPN, HPN, GPN
    python experiments/reproduce.py sensitivity   # Fig. 5: partition coefficients, one sweep/task
    python experiments/reproduce.py agents        # Table 2: N = 5, 15, 20, 30
    python experiments/reproduce.py behaviour     # Table 3: the main runs, 300-step episodes
    python experiments/reproduce.py transfer      # zero-shot N = 10 -> 5, 20, 30, 50
    python experiments/reproduce.py variants      # HEPN settings (edge width 16, the paper's EGN)
    python experiments/reproduce.py fullbudget    # HEPN, MLP at the paper's 2.1M (Pursuit, Collection)
    python experiments/reproduce.py references    # no action and scripted controllers, same eval
    python experiments/reproduce.py all           # every run, in plan.ORDER
    python experiments/reproduce.py report        # tables, figures, RESULTS.md (also: results)
    python experiments/reproduce.py park          # copy unfinished runs' checkpoints to git
    make reproduce STUDY=main ARGS="--tasks rendezvous"

A study trains its missing runs (``studies.plan``, through ``studies.execute``), then rewrites
every table and figure and the old-setup part of ``experiments/RESULTS.md`` (``studies.report``).
Without ``--tasks`` a study covers the tasks it is planned for (variants: Rendezvous, fullbudget:
Pursuit and Collection, the others all three). ``--scale tiny`` shrinks every budget to a smoke
test (use it with ``--root``).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

DEFAULT_ROOT = os.path.join(HERE, "results")
COMMANDS = ("all", "report", "results", "references", "park")


def parse(argv=None):
    from studies import plan
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study", choices=list(plan.STUDIES) + list(COMMANDS))
    ap.add_argument("--tasks", nargs="+", default=None, choices=list(plan.TASKS),
                    help="default: the tasks the study covers")
    ap.add_argument("--scale", default="paper", choices=list(plan.SCALES))
    ap.add_argument("--root", default=DEFAULT_ROOT, help="results folder")
    ap.add_argument("--report-only", action="store_true", help="no training")
    ap.add_argument("--hours", type=float, default=None,
                    help="pause (checkpointed) after this many hours; rerun to resume")
    ap.add_argument("--plan", action="store_true", help="list the runs and their state only")
    a = ap.parse_args(argv)
    if a.tasks is None:
        a.tasks = plan.default_tasks(a.study)
    return a


def results_path(root: str) -> str:
    """experiments/RESULTS.md for the default root, <root>/RESULTS.md otherwise."""
    same = os.path.abspath(root) == os.path.abspath(DEFAULT_ROOT)
    return os.path.join(HERE, "RESULTS.md") if same else os.path.join(root, "RESULTS.md")


def main(argv=None) -> int:
    a = parse(argv)
    from studies import execute, plan, report
    if a.study == "park":
        for run_id, step in execute.park_all(a.root).items():
            print(f"parked {run_id} at update {step}")
        return 0
    from hepn_jax.train import compile_cache
    compile_cache.enable()          # a resumed run loads its programs instead of compiling
    specs = [] if a.study in ("report", "results", "references") else \
        [s for _, s in plan.queue(a.study, a.tasks, a.scale)]
    if a.plan:
        for spec in specs:
            st = execute.status(spec, a.root)
            print(f"{spec.run_id:60s} {st['state']:8s} {st['env_steps']:>9,}/{st['target']:,}")
        return 0
    t0 = time.time()
    if a.study == "references" or (a.study == "all" and not os.path.exists(
            os.path.join(a.root, "references", "references.csv"))):
        report.references(a.root, a.tasks)
    if specs and not a.report_only:
        deadline = time.time() + 3600 * a.hours if a.hours else None
        print(execute.train_all(specs, a.root, os.path.join(a.root, "runs", "log.txt"), deadline))
    report.write(a.root, results_path(a.root), plan.TASKS, a.scale)   # every study's tables
    print(f"reproduce {a.study}: {(time.time() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
