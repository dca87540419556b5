"""The work queue behind ``reproduce.py``: training runs and evaluations in priority order.

A stage is (study, task). ``items(stages)`` expands stages into queue items: one ``train`` item
per distinct run (a run that several stages need appears once, at its first stage) and one
``eval`` item per behaviour/transfer stage, which waits until its runs are finished. Any number
of workers (processes, for example one pinned to each core) can work one queue: each takes the
first item that is not finished, not held by another worker (lock files) and whose inputs are
ready; when only blocked items are left it waits for the other workers, and it stops when
everything is finished. A worker with ``report=True`` refreshes the tables and figures of the
studies it touches every ``refresh_s`` seconds while it trains and after every item.
"""
from __future__ import annotations

import dataclasses
import os
import time

from studies import evalreport, execute, plan, report

STUDIES = ("main", "ablation", "sensitivity", "agents", "behaviour", "transfer", "variants",
           "fullbudget")

# Priority: every task's main comparison and ablation (with their evaluations) before the
# sensitivity sweeps (the HEPN variants on Rendezvous just before them); then the agent-count
# study at N = 5, 15, 20 (paper Table 2 tests a claim of the paper, "HEPN stable as N grows", the
# Pursuit and Collection sweeps do not), the Pursuit and Collection
# sweeps, the agent-count runs at N = 30 at the very end (``plan.LAST_AGENT_COUNTS``, deferred by
# :func:`items`), then the runs beyond the studies' budgets (fullbudget)
PRIORITY = [("main", "rendezvous"), ("ablation", "rendezvous"),
            ("behaviour", "rendezvous"), ("transfer", "rendezvous"),
            ("main", "pursuit"), ("main", "collection"),
            ("behaviour", "pursuit"), ("behaviour", "collection"),
            ("transfer", "pursuit"), ("transfer", "collection"),
            ("ablation", "pursuit"), ("ablation", "collection"),
            ("variants", "rendezvous"), ("sensitivity", "rendezvous"),
            ("agents", "rendezvous"), ("agents", "pursuit"), ("agents", "collection"),
            ("sensitivity", "pursuit"), ("sensitivity", "collection"),
            ("fullbudget", "pursuit"), ("fullbudget", "collection")]


@dataclasses.dataclass
class Item:
    kind: str                 # 'train' | 'eval'
    study: str
    task: str
    spec: object = None       # RunSpec of a train item
    needs: tuple = ()         # RunSpecs an eval item waits for

    @property
    def name(self) -> str:
        return self.spec.run_id if self.kind == "train" else f"{self.study}:{self.task}"


def default_tasks(study: str) -> list[str]:
    """The tasks ``study`` covers in :data:`PRIORITY` (all three for 'all' and the commands that
    are not studies), in plan order."""
    listed = {t for s, t in PRIORITY if s == study}
    return [t for t in plan.TASKS if t in listed] or list(plan.TASKS)


def stages_for(study: str, tasks) -> list[tuple[str, str]]:
    if study == "all":
        return [s for s in PRIORITY if s[1] in tasks]
    if study not in STUDIES:
        raise ValueError(f"invalid config: study={study!r}; allowed: {' | '.join(STUDIES)} | all")
    return [(study, t) for t in tasks]


def items(stages, scale: str) -> list[Item]:
    """Queue items of ``stages``; the agent-count stages are expanded together, N by N over
    their tasks, and the runs at ``plan.LAST_AGENT_COUNTS`` (N = 30) wait until every other
    stage of the paper's studies is queued: they come last, before only ``fullbudget``."""
    out, seen, deferred = [], set(), []
    agent_tasks = [t for s, t in stages if s == "agents"]
    last = {plan._n(n, scale) for n in plan.LAST_AGENT_COUNTS}

    def add(study, spec):
        if spec.run_id not in seen:
            seen.add(spec.run_id)
            out.append(Item("train", study, spec.task, spec=spec))

    for study, task in stages:
        if study == "fullbudget":
            for spec in deferred:
                add("agents", spec)
            deferred = []
        if study == "agents":
            if task != agent_tasks[0]:
                continue
            specs = [s for _, s in plan.runs_for("agents", agent_tasks, scale)]
            deferred += [s for s in specs if s.num_agents in last]
            specs = [s for s in specs if s.num_agents not in last]
        else:
            specs = [s for _, s in plan.runs_for(study, [task], scale)]
        for spec in specs:
            add(study, spec)
        if study in ("behaviour", "transfer"):
            out.append(Item("eval", study, task, needs=tuple(specs)))
    for spec in deferred:
        add("agents", spec)
    return out


def _eval_marker(root, item) -> str:
    return os.path.join(root, item.study, "evals", f".done-{item.task}")


def finished(item: Item, root: str) -> bool:
    """Nothing left to do now: done, or failed (a failed run waits for a person)."""
    if item.kind == "train":
        return execute.status(item.spec, root)["state"] in ("done", "failed")
    return os.path.exists(_eval_marker(root, item)) and ready(item, root)


def ready(item: Item, root: str) -> bool:
    """An evaluation can run once none of its runs is still to be trained (failed ones are
    reported as such)."""
    return all(execute.status(s, root)["state"] in ("done", "failed") for s in item.needs)


def refresh(study: str, root: str, tasks, scale: str, log_path=None) -> None:
    """Rewrite every table/figure of ``study`` from what exists now (evaluations included)."""
    report.write_protocol(study, root, tasks, scale)
    extra = {}
    if study == "main":
        report.report_main(root, tasks, scale)
        evalreport.episode_gifs(root, tasks, scale, log_path)
    elif study == "ablation":
        report.report_ablation(root, tasks, scale)
    elif study == "sensitivity":
        report.report_sensitivity(root, tasks, scale)
    elif study == "agents":
        report.report_agents(root, tasks, scale)
    elif study == "variants":
        report.report_variants(root, tasks, scale)
    elif study == "fullbudget":
        report.report_fullbudget(root, tasks, scale)
    elif study == "behaviour":
        extra["evaluation wall-clock (s, all cached evaluations)"] = \
            round(evalreport.behaviour(root, tasks, scale, log_path), 1)
    elif study == "transfer":
        extra["evaluation wall-clock (s, all cached evaluations)"] = \
            round(evalreport.transfer(root, tasks, scale, log_path), 1)
    report.write_timing(study, root, tasks, scale, extra)


def work(queue: list[Item], root: str, scale: str, tasks_of: dict, report_studies: bool = True,
         refresh_s: float = 600.0, poll_s: float = 60.0, deadline: float | None = None,
         name: str = "worker", results_path: str | None = None) -> dict:
    """Process ``queue`` until it is finished (or ``deadline``, a time.time()); returns counts."""
    counts = {"trained": 0, "evaluated": 0, "skipped": 0, "failed": 0}
    last = {"t": 0.0}

    def log_for(study):
        return os.path.join(root, study, "log.txt")

    def touch_reports(studies, force=False):
        if not report_studies or (not force and time.time() - last["t"] < refresh_s):
            return
        for s in studies:
            try:
                refresh(s, root, tasks_of[s], scale, log_for(s))
            except Exception as e:  # noqa: BLE001 - a report must never stop the training
                execute.log(log_for(s), f"{name}: report refresh of {s} failed: "
                                        f"{type(e).__name__}: {e}")
        if results_path:
            from studies import results_md
            try:
                results_md.write(root, results_path, scale)
            except Exception as e:  # noqa: BLE001
                execute.log(None, f"{name}: RESULTS.md refresh failed: {type(e).__name__}: {e}")
        last["t"] = time.time()

    while True:
        pending = [it for it in queue if not finished(it, root)]
        if not pending:
            break
        if deadline is not None and time.time() > deadline:
            execute.log(None, f"{name}: deadline reached with {len(pending)} item(s) left")
            break
        took = False
        # evaluations first: they are cheap, and once their runs are finished they must not wait
        # behind a long training item further down the priority list
        for it in sorted(pending, key=lambda item: item.kind != "eval"):
            if it.kind == "eval":
                if not ready(it, root) or not execute.acquire(os.path.dirname(_eval_marker(root, it))):
                    continue
                try:
                    refresh(it.study, root, tasks_of[it.study], scale, log_for(it.study))
                    with open(_eval_marker(root, it), "w") as f:
                        f.write(time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
                    counts["evaluated"] += 1
                finally:
                    execute.release(os.path.dirname(_eval_marker(root, it)))
                took = True
                break
            studies = sorted({s for s in tasks_of if any(
                sp.run_id == it.spec.run_id for _, sp in plan.runs_for(s, tasks_of[s], scale))})
            remaining = None if deadline is None else max(60.0, deadline - time.time())
            result = execute.train_isolated(it.spec, root, log_for(it.study),
                                            on_poll=lambda st=studies: touch_reports(st),
                                            max_seconds=remaining)
            if result == "busy":
                continue
            counts[{"done": "trained", "failed": "failed"}.get(result, "skipped")] += 1
            touch_reports(studies, force=True)
            took = True
            break
        if not took:
            time.sleep(poll_s)
    return counts
