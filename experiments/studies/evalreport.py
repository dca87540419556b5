"""The evaluation studies: behaviour (paper Table 3) and zero-shot transfer across team size.

Both evaluate finished runs of the main comparison (N = 10) with :mod:`studies.evaluate` and cache
every evaluation as ``<root>/<study>/evals/<run id>[-N<n>].json`` with a fingerprint of the run's
exported actors (an evaluation is skipped when its cache exists for the same actors, so the studies
resume, and redone when the run was retrained), then rewrite their CSV, markdown table and figures.
Runs that are not finished yet are listed as "not run" rather than evaluated half-trained.
"""
from __future__ import annotations

import hashlib
import json
import os
import time

from studies import analysis as an
from studies import evaluate as ev
from studies import execute, paper, plan


def actors_fingerprint(run_dir: str) -> str:
    """sha256 over the run's exported actor files (what an evaluation evaluates)."""
    digest = hashlib.sha256()
    root = os.path.join(run_dir, "actors")
    for dirpath, _, files in sorted(os.walk(root)):
        for name in sorted(files):
            digest.update(os.path.relpath(os.path.join(dirpath, name), root).encode())
            with open(os.path.join(dirpath, name), "rb") as f:
                digest.update(f.read())
    return digest.hexdigest()


def _cached(path: str, compute, fingerprint: str):
    """(rows, seconds the evaluation took, whether it ran now); computed once per fingerprint."""
    if os.path.exists(path):
        with open(path) as f:
            payload = json.load(f)
        if payload.get("fingerprint") == fingerprint:
            return payload["rows"], payload["wall_s"], False
    t0 = time.time()
    rows = compute()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"rows": rows, "wall_s": time.time() - t0, "fingerprint": fingerprint}, f,
                  indent=1)
    os.replace(tmp, path)
    return rows, time.time() - t0, True


def _length(scale):
    return (300, (50, 100, 200), 32) if scale == "paper" else (30, (5, 10, 20), 4)


def behaviour(root, tasks, scale, log_path=None) -> float:
    """Table 3 (evaluate what is finished, then write the table); returns the evaluation
    seconds of every cached evaluation (this process's and earlier ones)."""
    base = os.path.join(root, "behaviour")
    length, steps, episodes = _length(scale)
    spent, csv_rows, table = 0.0, [], []
    values, missing, captures = {}, {}, {}
    for task in tasks:
        for m, spec in plan.runs_for("behaviour", [task], scale):
            state = execute.status(spec, root)["state"]
            if state != "done":
                missing[(task, m)] = "FAILED" if state == "failed" else "not run"
                continue
            d = spec.directory(root)
            rows, dt, new = _cached(os.path.join(base, "evals", f"{spec.run_id}.json"),
                                    lambda: ev.evaluate_run(d, episodes=episodes, length=length,
                                                            metric_steps=steps),
                                    actors_fingerprint(d))
            if new:
                execute.log(log_path, f"behaviour: evaluated {spec.run_id} in {dt:.0f}s")
            spent += dt
            cols = _columns(task, scale)
            for r in rows:
                csv_rows.append({"task": task, "method": m, "seed": r["seed"],
                                 "eval_return": r["eval_return"],
                                 **{name: r.get(key, float("nan")) for name, key in cols},
                                 **_captured(task, r)})
            values[(task, m)] = [an.mean_std([r.get(key, float("nan")) for r in rows])
                                 for _, key in cols]
            if task == "pursuit":
                captures[m] = rows
    an.write_csv(os.path.join(base, "table3.csv"), csv_rows)
    for m in plan.MAIN_METHODS:
        row = [paper.METHOD_NAMES[m]]
        for task in tasks:
            got = values.get((task, m))
            ref = paper.TABLE3[m][task]
            for i in range(3):
                ours = an.fmt(got[i][0], got[i][1], 1) if got else missing.get((task, m),
                                                                                 "not run")
                row.append(f"{ours} / paper {ref[i]}")
        table.append(row)
    header = ["model"] + [f"{paper.TASK_NAMES[t]} {name}" for t in tasks
                          for name, _ in _columns(t, scale)]
    with open(os.path.join(base, "table3.md"), "w") as f:
        f.write(f"# Behaviour analysis (paper Table 3), ours / paper\n\nDeterministic "
                f"(mean-action) policies of the main study, {episodes} episodes of {length} steps "
                "per seed, mean ± std over seeds. Rendezvous: sum of pairwise distances at the "
                "step; Pursuit: time averages of the nearest / farthest / mean pursuer-to-evader "
                "distance; Collection: mean agent-to-nearest-pool distance at the step.\n\n")
        f.write(an.markdown(header, table))
    if "pursuit" in tasks:
        with open(os.path.join(base, "captures_pursuit.md"), "w") as f:
            f.write(f"# Pursuit: % of the {length}-step evaluation episodes that end in a capture"
                    f"\n\nThe episodes of Table 3 ({episodes} per seed, mean action); mean ± std "
                    "over seeds, then each seed. The paper reports no capture rate.\n\n")
            f.write(an.markdown(["model", "captured", "per seed"], [
                [paper.METHOD_NAMES[m]] + (_capture_cell(captures[m]) if m in captures else
                                           [missing.get(("pursuit", m), "not run"), ""])
                for m in plan.MAIN_METHODS]))
    for task in tasks:
        cols = _columns(task, scale)
        series = {paper.METHOD_NAMES[m]: values[(task, m)] for m in plan.MAIN_METHODS
                  if (task, m) in values}
        if series:
            an.bar_chart(os.path.join(base, f"table3_{task}.png"), [c for c, _ in cols],
                         {k: [x[:2] for x in v] for k, v in series.items()},
                         f"{paper.TASK_NAMES[task]}: behaviour (Table 3)", "distance")
    return spent


def _captured(task, row) -> dict:
    """The CSV field of Pursuit's capture share (evaluate.CAPTURE_KEY); nothing for the others."""
    return {"captured": row.get(ev.CAPTURE_KEY, float("nan"))} if task == "pursuit" else {}


def _capture_cell(rows) -> list[str]:
    """[mean ± std over the members, per member] of the capture share, in %."""
    pct = [100.0 * r.get(ev.CAPTURE_KEY, float("nan")) for r in rows]
    mean, std, n = an.mean_std(pct)
    return [f"{an.fmt(mean, std, 1)} (n={n})", ", ".join(an.fmt(p, digits=1) for p in pct)]


def _columns(task, scale):
    cols = ev.BEHAVIOUR_COLUMNS[task]
    if scale == "paper" or task == "pursuit":
        return cols
    tiny = {"50": "5", "100": "10", "200": "20"}
    return [(name, key.split("@")[0] + "@" + tiny[key.split("@")[1]]) for name, key in cols]


def transfer(root, tasks, scale, log_path=None) -> float:
    """HEPN and GraphSAGE trained at N = 10, evaluated at every N of TRANSFER_COUNTS; returns
    the evaluation seconds of every cached evaluation."""
    base = os.path.join(root, "transfer")
    length, steps, episodes = _length(scale)
    counts = plan.transfer_counts(scale)
    spent, csv_rows, table, captures = 0.0, [], [], []
    for task in tasks:
        series = {}
        for m, spec in plan.runs_for("transfer", [task], scale):
            state = execute.status(spec, root)["state"]
            if state != "done":
                series[paper.METHOD_NAMES[m]] = [(float("nan"), float("nan"))] * len(counts)
                cells = ["FAILED" if state == "failed" else "not run"] * len(counts)
                table.append([paper.TASK_NAMES[task], paper.METHOD_NAMES[m]] + cells)
                if task == "pursuit":
                    captures.append([paper.METHOD_NAMES[m]] + cells)
                continue
            d = spec.directory(root)
            fingerprint = actors_fingerprint(d)
            cells, points, captured = [], [], []
            for n in counts:
                rows, dt, new = _cached(
                    os.path.join(base, "evals", f"{spec.run_id}-N{n}.json"),
                    lambda n=n: ev.evaluate_run(d, num_agents=n, episodes=episodes,
                                                length=length, metric_steps=steps),
                    fingerprint)
                if new:
                    execute.log(log_path, f"transfer: {spec.run_id} at N={n} in {dt:.0f}s")
                spent += dt
                for r in rows:
                    csv_rows.append({"task": task, "method": m, "trained_n": spec.num_agents,
                                     "eval_n": n, "seed": r["seed"], "eval_return": r["eval_return"],
                                     **{f"{name}": r.get(key, float("nan"))
                                        for name, key in _columns(task, scale)},
                                     **_captured(task, r)})
                captured.append(_capture_cell(rows)[0])
                mean, std, _ = an.mean_std([r["eval_return"] for r in rows])
                points.append((mean, std))
                cells.append(an.fmt(mean, std, 1))
            series[paper.METHOD_NAMES[m]] = points
            table.append([paper.TASK_NAMES[task], paper.METHOD_NAMES[m]] + cells)
            if task == "pursuit":
                captures.append([paper.METHOD_NAMES[m]] + captured)
        an.line_chart(os.path.join(base, f"transfer_{task}.png"), counts, series,
                      f"{paper.TASK_NAMES[task]}: trained at N={counts[1]}, zero-shot",
                      "agents at evaluation", "eval return (200 steps, mean action)")
    an.write_csv(os.path.join(base, "transfer.csv"), csv_rows)
    with open(os.path.join(base, "transfer.md"), "w") as f:
        f.write("# Zero-shot transfer across team size (beyond the paper)\n\nPolicies trained "
                f"at N = {counts[1]} (main study), evaluated deterministically at other N without "
                f"retraining: return of the first 200 steps of {episodes} episodes per seed, "
                "mean ± std over seeds.\n\n")
        f.write(an.markdown(["task", "method"] + [f"N={n}" for n in counts], table))
        if captures:
            f.write(f"\nPursuit: % of the same episodes that end in a capture within {length} "
                    "steps, mean ± std over seeds.\n\n")
            f.write(an.markdown(["method"] + [f"N={n}" for n in counts], captures))
    return spent


def episode_gifs(root, tasks, scale, log_path=None) -> list[str]:
    """One GIF of HEPN (seed 0, deterministic) per task into ``<root>/main/``, once its main
    run is finished."""
    out = []
    length = _length(scale)[0]
    for task in tasks:
        spec = dict(plan.runs_for("main", [task], scale))["hepn"]
        path = os.path.join(root, "main", f"episode_{task}_hepn.gif")
        if os.path.exists(path) or execute.status(spec, root)["state"] != "done":
            continue
        t0 = time.time()
        try:
            got = ev.render_episode(spec.directory(root), path, steps=length)
        except Exception as e:  # noqa: BLE001 - a missing GIF must not stop the tables
            execute.log(log_path, f"main: GIF of {spec.run_id} failed: {type(e).__name__}: "
                                  f"{str(e)[:300]}")
            continue
        execute.log(log_path, f"main: rendered {got} in {time.time() - t0:.0f}s")
        out.append(got)
    return out
