"""Reproduce the paper's studies (Section 5) and go past them: one command per study.

    python experiments/reproduce.py main          # Fig. 3: five methods, three tasks, N = 10
    python experiments/reproduce.py ablation      # Table 1: HEPN, EPN, HPN, GPN
    python experiments/reproduce.py sensitivity   # Fig. 5: partition coefficients, one sweep/task
    python experiments/reproduce.py agents        # Table 2: N = 5, 15, 20, 30
    python experiments/reproduce.py behaviour     # Table 3: trained policies, 300-step episodes
    python experiments/reproduce.py transfer      # zero-shot N = 10 -> 5, 20, 30, 50
    python experiments/reproduce.py variants      # HEPN settings (edge width 16, the paper's EGN)
    python experiments/reproduce.py references    # no action and scripted controllers, same eval
    python experiments/reproduce.py fullbudget    # HEPN, MLP at the paper's 2.1M (Pursuit, Collection)
    python experiments/reproduce.py all           # everything, in the studies' priority order
                                                  # (and the references first, if missing)
    python experiments/reproduce.py park          # copy unfinished runs' checkpoints to git
    make reproduce STUDY=main ARGS="--tasks rendezvous"

Without ``--tasks`` a study covers the tasks it is planned for (``pipeline.PRIORITY``: variants
Rendezvous only, fullbudget Pursuit and Collection, every other study all three). Every study is
resumable: finished runs are skipped, interrupted ones continue from their last
checkpoint, evaluations are cached. Results go to ``experiments/results/<study>/`` (CSV, markdown
tables, PNG figures, ``log.txt``, ``timing.md``, ``protocol.md``); the trained runs themselves
(metrics, config, exported actors, git-ignored checkpoints) to ``experiments/results/runs/``.
Before committing from a machine that will not carry on training, ``park`` copies the latest
checkpoint of each unfinished run to its ``parked/`` folder, which git keeps, so a later fresh
checkout resumes those runs instead of restarting them.
``--workers 2`` runs two worker processes, each pinned to one core, on one shared queue. In
the sweep measurements of 2026-12 (experiments/results/bench_train.md), two pinned processes beat
one process using both cores for every method: HEPN 1.09-1.10x, EPN 1.24x, HPN 1.18x, MLP
1.11-1.15x. An earlier measurement had found one process faster for HEPN (726 env-steps/s against 452 for two
pinned processes), at edge width 32 and before ``nets/kernels.py``. For this queue the two were
level in 2026-12 (1,007 member-env-steps/s for two runs on two workers, 953-1,102 for one run on
both cores), and two 18-member sensitivity sweeps do not fit in the 24 GB together (~11.6 GB each;
the second was OOM-killed), so runs of 12 or more members train one at a time across workers.
``--scale tiny`` shrinks every budget to a smoke test (results under ``--root``).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

DEFAULT_ROOT = os.path.join(HERE, "results")


def parse(argv=None):
    from studies import pipeline, plan
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study", choices=list(pipeline.STUDIES) + ["all", "results", "throughput", "references", "park"],
                    help="a study, 'all' (priority order), 'results' (rewrite RESULTS.md), "
                         "'park' (unfinished runs' latest checkpoints to git-kept parked/), "
                         "'throughput' (short measured rate of every method) or 'references' "
                         "(scripted reference policies under the evaluation protocol)")
    ap.add_argument("--tasks", nargs="+", default=None, choices=list(plan.TASKS),
                    help="default: the tasks the study covers (pipeline.PRIORITY; variants: "
                         "rendezvous, fullbudget: pursuit and collection), else all three")
    ap.add_argument("--scale", default="paper", choices=list(plan.SCALES))
    ap.add_argument("--root", default=DEFAULT_ROOT, help="results folder")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (one per core)")
    ap.add_argument("--report-only", action="store_true", help="rewrite tables/figures, no training")
    ap.add_argument("--hours", type=float, default=None,
                    help="stop (checkpointed) after this many hours; rerun to resume")
    ap.add_argument("--refresh-min", type=float, default=10.0,
                    help="minutes between table/figure refreshes while training")
    ap.add_argument("--plan", action="store_true", help="list the queue and its state, no work")
    ap.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.tasks is None:
        a.tasks = pipeline.default_tasks(a.study)
    return a


THROUGHPUT_SPLIT = (("hepn", "mlp", "graphsage"), ("epn", "hpn", "esp", "gcs"))


def results_path(root: str) -> str:
    """experiments/RESULTS.md for the default root, <root>/RESULTS.md otherwise."""
    same = os.path.abspath(root) == os.path.abspath(DEFAULT_ROOT)
    return os.path.join(HERE, "RESULTS.md") if same else os.path.join(root, "RESULTS.md")


def _throughput(a) -> int:
    """Measure every method's rate, split over ``--workers`` pinned processes."""
    from studies import execute, throughput
    log = lambda msg: execute.log(os.path.join(a.root, "throughput", "log.txt"), msg)
    if a.worker_index is not None:
        throughput.run(a.root, THROUGHPUT_SPLIT[a.worker_index % len(THROUGHPUT_SPLIT)], log=log)
        return 0
    if a.workers > 1:
        cmd = [sys.executable, os.path.abspath(__file__), "throughput", "--root", a.root]
        procs = [subprocess.Popen(cmd + ["--worker-index", str(i)]) for i in range(2)]
        return int(any(p.wait() for p in procs))
    throughput.run(a.root, [m for g in THROUGHPUT_SPLIT for m in g], log=log)
    return 0


def _tasks_of(stages):
    out = {}
    for study, task in stages:
        out.setdefault(study, [])
        if task not in out[study]:
            out[study].append(task)
    return out


def _pin(argv) -> None:
    """Pin a worker to one core before anything imports jax (its threads inherit the mask)."""
    if "--worker-index" in argv and hasattr(os, "sched_setaffinity"):
        index = int(argv[argv.index("--worker-index") + 1])
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[index % len(cores)]})


def _compile_cache() -> None:
    """JAX's persistent compilation cache (``HEPN_XLA_CACHE``): a run resumed by a later
    process loads its programs instead of compiling them again."""
    from hepn_jax.train import compile_cache
    compile_cache.enable()


def _child(argv) -> int:
    """``reproduce.py _run --root R --spec JSON [--log L] [--max-seconds S]``: one training run."""
    _compile_cache()
    ap = argparse.ArgumentParser(prog="reproduce.py _run")
    ap.add_argument("--root", required=True)
    ap.add_argument("--spec", required=True)
    ap.add_argument("--log", default=None)
    ap.add_argument("--max-seconds", type=float, default=None)
    a = ap.parse_args(argv)
    from studies import execute
    return execute.child_main(a.root, a.spec, a.log, a.max_seconds)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_run"]:
        return _child(argv[1:])
    _pin(argv)                     # before anything imports jax
    _compile_cache()
    a = parse(argv)
    from studies import execute, pipeline, results_md
    if a.study == "results":
        print(results_md.write(a.root, results_path(a.root), a.scale))
        return 0
    if a.study == "park":
        for run_id, step in execute.park_all(a.root).items():
            print(f"parked {run_id} at update {step}")
        return 0
    if a.study == "throughput":
        return _throughput(a)
    if a.study == "references":
        from studies import references
        print(references.run(a.root, a.tasks))
        results_md.write(a.root, results_path(a.root), a.scale)
        return 0
    stages = pipeline.stages_for(a.study, a.tasks)
    tasks_of = _tasks_of(stages)
    queue = pipeline.items(stages, a.scale)
    if a.plan:
        for it in queue:
            if it.kind == "train":
                st = execute.status(it.spec, a.root)
                print(f"train  {it.name:60s} {st['state']:8s} {st['env_steps']:>9,}/{st['target']:,}")
            else:
                print(f"eval   {it.name:60s} {'done' if pipeline.finished(it, a.root) else 'todo'}")
        return 0
    if a.report_only:
        for study, tasks in tasks_of.items():
            pipeline.refresh(study, a.root, tasks, a.scale, os.path.join(a.root, study, "log.txt"))
        return 0
    deadline = a.deadline or (time.time() + 3600 * a.hours if a.hours else None)
    t0 = time.time()
    if a.study == "all" and a.worker_index is None and not os.path.exists(
            os.path.join(a.root, "references", "references.csv")):
        from studies import references       # a minute: what the returns mean, before training
        references.run(a.root, a.tasks, log=lambda m: execute.log(None, m))
    if a.workers > 1 and a.worker_index is None:
        cmd = [sys.executable, os.path.abspath(__file__), a.study, "--tasks", *a.tasks,
               "--scale", a.scale, "--root", a.root, "--refresh-min", str(a.refresh_min)]
        if deadline:
            cmd += ["--deadline", str(deadline)]
        procs = [subprocess.Popen(cmd + ["--worker-index", str(i)]) for i in range(a.workers)]
        codes = [p.wait() for p in procs]
        if any(codes):
            print(f"reproduce: worker exit codes {codes}", file=sys.stderr)
    else:
        counts = pipeline.work(queue, a.root, a.scale, tasks_of,
                               report_studies=(a.worker_index or 0) == 0,
                               refresh_s=60 * a.refresh_min, deadline=deadline,
                               name=f"worker{a.worker_index or 0}",
                               results_path=results_path(a.root))
        execute.log(None, f"worker{a.worker_index or 0}: {counts}")
        if a.worker_index is not None:
            return 0
    for study, tasks in tasks_of.items():
        pipeline.refresh(study, a.root, tasks, a.scale, os.path.join(a.root, study, "log.txt"))
    results_md.write(a.root, results_path(a.root), a.scale)
    execute.log(os.path.join(a.root, stages[0][0], "log.txt"),
                f"reproduce {a.study} ({', '.join(a.tasks)}, scale {a.scale}): "
                f"{(time.time() - t0) / 60:.1f} min wall-clock this call")
    return 0


if __name__ == "__main__":
    sys.exit(main())
