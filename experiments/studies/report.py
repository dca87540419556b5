"""Tables, CSVs and figures of the training studies (main, ablation, sensitivity, agents).

Each ``report_<study>(root, tasks, scale)`` reads whatever the run store holds right now (complete
or partial runs) and rewrites ``<root>/<study>/``; it never trains. Behaviour and transfer, which
evaluate policies, are in :mod:`studies.evalreport`.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np

from studies import analysis as an
from studies import execute, paper, plan


def _run_rows(spec, root):
    d = spec.directory(root)
    return (an.read_jsonl(os.path.join(d, "metrics.jsonl")),
            an.read_jsonl(os.path.join(d, "eval.jsonl")))


def run_summary(spec, root) -> dict:
    """Per-member converged/AUC/final-eval numbers of one run, plus its status."""
    rows, evals = _run_rows(spec, root)
    st = execute.status(spec, root)
    cfg = spec.config()
    total_updates = cfg.num_updates
    out = {"status": st, "members": {}}
    series = an.member_series(rows)
    ev = an.member_series(evals, "eval_return")
    caps = an.member_series(rows, "env/captures")        # Pursuit only: captures per env step
    episodes = an.member_series(rows, "episodes_done")
    for m, (x, y, seed, coef) in series.items():
        e = ev.get(m)
        rate = (an.tail_ratio(caps[m][1] * cfg.batch_steps, episodes[m][1], total_updates)
                if m in caps and m in episodes else float("nan"))
        out["members"][m] = {
            "seed": seed, "coef": coef, "env_steps": float(x[-1]) if x.size else 0.0,
            "converged": an.converged(y, total_updates),
            "auc": float(np.nanmean(y)) if np.isfinite(y).any() else float("nan"),
            "final_eval": float(e[1][-1]) if e is not None and e[1].size else float("nan"),
            "capture_rate": rate,
            "x": x, "y": y}
    return out


def _flag(st: dict) -> str:
    if st["state"] == "done":
        return ""
    if st["state"] == "failed":
        return f" (FAILED: {st.get('reason', '')[:80]})"
    if "seeds_done" in st:
        return f" (partial: {st['seeds_done']} of {st['seeds']} seeds done)"
    if st["env_steps"] == 0:
        return " (not run)"
    return f" (partial: {st['env_steps'] / 1000:.0f}k of {st['target'] / 1000:.0f}k)"


def merge_status(states: list[dict]) -> dict:
    """One status for a table cell that merges one-seed runs (the N = 30 runs)."""
    failed = next((s for s in states if s["state"] == "failed"), None)
    if failed is not None:
        return failed
    done = sum(s["state"] == "done" for s in states)
    started = any(s["state"] == "done" or s["env_steps"] > 0 for s in states)
    if len(states) == 1 or done == len(states) or not started:
        return states[0]
    return {"state": "partial", "seeds_done": done, "seeds": len(states),
            "env_steps": sum(s["env_steps"] for s in states),
            "target": sum(s["target"] for s in states)}


def merged_members(runs: list[tuple[dict, dict]]) -> dict:
    """Members of a cell that merges one-seed runs, given as (status, members) pairs.

    Once any seed is done, the cell averages the done seeds only: a run stopped half-way has a
    lower return than a converged one, and mixing the two would move the mean with the queue.
    Until then it shows the progress of the unfinished runs.
    """
    done = [mems for st, mems in runs if st["state"] == "done"]
    chosen = done if done else [mems for _, mems in runs]
    return {i: m for i, m in enumerate(m for mems in chosen for m in mems.values())}


def _group_cell(runs: list[tuple[dict, dict]], key: str = "converged", scale: float = 1.0):
    """:func:`_cell` of a cell merged from (status, members) pairs of one-seed runs."""
    members = {i: {key: scale * m[key]} for i, m in merged_members(runs).items()}
    return _cell({"members": members, "status": merge_status([st for st, _ in runs])}, key)


def _cell(summary: dict, key: str = "converged", digits: int = 1) -> tuple[str, float, float, int]:
    vals = [m[key] for m in summary["members"].values()]
    mean, std, n = an.mean_std(vals)
    if n == 0:
        return ("FAILED" if summary["status"]["state"] == "failed" else "not run"), mean, std, 0
    return f"{an.fmt(mean, std, digits)} (n={n}){_flag(summary['status'])}", mean, std, n


def _curves(summaries: dict, key: str = "y", label_by_coef: bool = False) -> dict:
    curves = {}
    for label, s in summaries.items():
        for m in s["members"].values():
            name = f"beta={m['coef']:g}" if label_by_coef else label
            y = an.smooth(m[key]) if key == "y" else m[key]
            curves.setdefault(name, {})[m["seed"]] = (m["x"], y)
    return curves


def _plot(curves, path, title, ylabel="training return (5-update moving average)",
          references=None):
    from hepn_jax.train import plots
    if curves:
        plots.plot_curves(curves, path, title=title, ylabel=ylabel, references=references)


def reference_returns(root, task) -> dict:
    """{label: eval return} of the references study's policies on ``task`` (empty if not run)."""
    path = os.path.join(root, "references", "references.csv")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return {f"{r['policy']} policy (references)": float(r["eval_return"])
                for r in csv.DictReader(f) if r["task"] == task}


def _curve_rows(task, label, spec, summary, rows_eval):
    out = []
    for m in summary["members"].values():
        for x, y in zip(m["x"], m["y"]):
            out.append({"task": task, "method": label, "num_agents": spec.num_agents,
                        "seed": m["seed"], "partition_coef": m["coef"], "env_steps": int(x),
                        "episode_return": y})
    return out


def write_protocol(study: str, root: str, tasks, scale: str) -> str:
    """protocol.md: budget, seeds, schedule and hyper-parameters shared by every method."""
    lines = [f"# Protocol of study `{study}` (scale `{scale}`)\n",
             "Every method of this study gets the identical TrainConfig schedule and HParams "
             "below (only `method`, `num_agents` and `net` differ: `net` is shown for the "
             "first method listed, and the others keep their defaults except where "
             "`plan.STUDY_NET` pins a setting); no method was tuned.\n"]
    seen = set()
    for _label, spec in plan.runs_for(study, tasks, scale):
        key = (spec.task, spec.num_agents, spec.total_steps, spec.seeds, spec.coefs, spec.net)
        if key in seen:
            continue
        seen.add(key)
        cfg = spec.config().to_dict()
        cfg.pop("method")
        lines.append(f"## {spec.task}, N = {spec.num_agents}: {spec.total_steps:,} env steps, "
                     f"seeds {list(spec.seeds)}" + (f", coefficients {list(spec.coefs)}"
                                                    if spec.coefs else "")
                     + (f", variant {spec.variant}" if spec.variant else ""))
        lines.append("\n```json\n" + json.dumps({"config": cfg,
                                                  "hparams": spec.members()[0][1].to_dict()},
                                                 indent=1, sort_keys=True) + "\n```\n")
    lines.append("Measures: " + an.__doc__.split("Definitions used by every study")[1]
                 .split("Runs that")[0].strip() + "\n")
    path = os.path.join(root, study, "protocol.md")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def write_timing(study: str, root: str, tasks, scale: str, extra: dict | None = None) -> dict:
    """timing.json / timing.md: wall-clock of every run of the study (shared runs included)."""
    rows, total = [], 0.0
    for label, spec in plan.runs_for(study, tasks, scale):
        d = spec.directory(root)
        wall = execute.wall_seconds(d) if os.path.isdir(d) else 0.0
        sessions = []
        if os.path.exists(os.path.join(d, "timing.json")):
            with open(os.path.join(d, "timing.json")) as f:
                sessions = json.load(f)["sessions"]
        rate = next((s["member_env_steps_per_s"] for s in reversed(sessions)
                     if s.get("member_env_steps_per_s")), None)
        st = execute.status(spec, root)
        rows.append({"run": spec.run_id, "label": label, "state": st["state"],
                     "env_steps": st["env_steps"], "target": st["target"], "wall_s": wall,
                     "member_env_steps_per_s": rate,
                     "device": sessions[-1]["device"] if sessions else ""})
        total += wall
    out = {"study": study, "train_wall_s": total, "runs": rows, **(extra or {})}
    base = os.path.join(root, study)
    os.makedirs(base, exist_ok=True)
    with open(os.path.join(base, "timing.json"), "w") as f:
        json.dump(out, f, indent=2)
    md = an.markdown(["run", "state", "env steps", "wall (min)", "member-env-steps/s", "device"],
                     [[r["run"], r["state"], f"{r['env_steps']:,}/{r['target']:,}",
                       f"{r['wall_s'] / 60:.1f}",
                       f"{r['member_env_steps_per_s']:,.0f}" if r["member_env_steps_per_s"] else "",
                       r["device"]] for r in rows])
    extra_lines = "".join(f"- {k}: {v}\n" for k, v in (extra or {}).items())
    with open(os.path.join(base, "timing.md"), "w") as f:
        f.write(f"# Wall-clock of study `{study}`\n\nTraining wall-clock summed over its runs: "
                f"{total / 3600:.2f} h (runs shared with other studies are counted in each).\n"
                f"{extra_lines}\n{md}")
    return out


def report_main(root, tasks, scale):
    """Fig. 3: learning curves per task; converged return, AUC and final deterministic eval."""
    base = os.path.join(root, "main")
    curve_rows, final_rows, table = [], [], []
    by_task = {}
    for task in tasks:
        specs = [(m, s) for m, s in plan.runs_for("main", [task], scale)]
        sums = {paper.METHOD_NAMES[m]: run_summary(s, root) for m, s in specs}
        by_task[task] = sums
        for (m, s), summ in zip(specs, sums.values()):
            curve_rows += _curve_rows(task, m, s, summ, None)
            for mem in summ["members"].values():
                final_rows.append({"task": task, "method": m, "seed": mem["seed"],
                                   "env_steps": int(mem["env_steps"]),
                                   "converged_return": mem["converged"],
                                   "capture_rate": mem["capture_rate"],
                                   "mean_return_over_run": mem["auc"],
                                   "final_eval_return": mem["final_eval"],
                                   "state": summ["status"]["state"]})
        _plot(_curves(sums), os.path.join(base, f"fig3_{task}.png"),
              f"{paper.TASK_NAMES[task]}, N = {specs[0][1].num_agents} (Fig. 3)")
        ev_curves = {}
        for name in sums:
            rows, evals = _run_rows(dict(specs)[_key(name)], root)
            for x, y, seed, _ in an.member_series(evals, "eval_return").values():
                ev_curves.setdefault(name, {})[seed] = (x, y)
        _plot(ev_curves, os.path.join(base, f"fig3_{task}_eval.png"),
              f"{paper.TASK_NAMES[task]}: deterministic evaluation", "eval return (mean action)",
              references=reference_returns(root, task))
    an.write_csv(os.path.join(base, "curves.csv"), curve_rows)
    an.write_csv(os.path.join(base, "final_returns.csv"), final_rows)
    header = ["method"] + [f"{paper.TASK_NAMES[t]} converged" for t in tasks] + \
             [f"{paper.TASK_NAMES[t]} mean over run" for t in tasks]
    for m in plan.MAIN_METHODS:
        name = paper.METHOD_NAMES[m]
        table.append([name] + [_cell(by_task[t][name])[0] for t in tasks]
                     + [_cell(by_task[t][name], "auc")[0] for t in tasks])
    with open(os.path.join(base, "table.md"), "w") as f:
        f.write("# Main comparison (paper Fig. 3), N = 10\n\nconverged = mean training return "
                "over the last 10% of updates; mean over run = area under the learning curve "
                "divided by its length (higher = faster). Mean ± std over seeds.\n\n")
        f.write(an.markdown(header, table))
    return by_task


def _key(name):
    return {v: k for k, v in paper.METHOD_NAMES.items()}[name]


def report_ablation(root, tasks, scale):
    """Table 1: converged return of HEPN, EPN, HPN, GPN (= GraphSAGE run) next to the paper."""
    base = os.path.join(root, "ablation")
    rows, csv_rows, bars = [], [], {}
    for m in plan.ABLATION_METHODS:
        cells = []
        for task in tasks:
            spec = dict(plan.runs_for("ablation", [task], scale))[m]
            summ = run_summary(spec, root)
            text, mean, std, n = _cell(summ)
            cells.append(f"{text} / paper {paper.TABLE1[m][paper.TASK_INDEX[task]]}")
            bars.setdefault(task, {})[paper.METHOD_NAMES[m]] = (mean, std)
            for mem in summ["members"].values():
                csv_rows.append({"task": task, "method": m, "run": spec.run_id,
                                 "seed": mem["seed"], "converged_return": mem["converged"],
                                 "env_steps": int(mem["env_steps"]),
                                 "state": summ["status"]["state"]})
        rows.append([paper.METHOD_NAMES[m]] + cells)
    an.write_csv(os.path.join(base, "table1.csv"), csv_rows)
    with open(os.path.join(base, "table1.md"), "w") as f:
        f.write("# Ablation (paper Table 1): converged return, ours / paper\n\nGPN is the "
                "GraphSAGE run of the main study (as in the paper).\n\n")
        f.write(an.markdown(["model"] + [paper.TASK_NAMES[t] for t in tasks], rows))
    for task, series in bars.items():
        an.bar_chart(os.path.join(base, f"table1_{task}.png"), [paper.TASK_NAMES[task]],
                     {k: [v] for k, v in series.items()}, f"Ablation: {paper.TASK_NAMES[task]}",
                     "converged return")


def report_sensitivity(root, tasks, scale):
    """Fig. 5: return at the early checkpoint and at the end, per partition coefficient."""
    base = os.path.join(root, "sensitivity")
    csv_rows, table = [], []
    for task in tasks:
        spec = plan.runs_for("sensitivity", [task], scale)[0][1]
        early = plan.budget("sensitivity", task, scale).early_steps
        summ = run_summary(spec, root)
        per = {c: {"early": [], "final": []} for c in spec.coefs}
        for mem in summ["members"].values():
            e = an.at_steps(mem["x"], mem["y"], early)
            per[mem["coef"]]["early"].append(e)
            per[mem["coef"]]["final"].append(mem["converged"])
            csv_rows.append({"task": task, "partition_coef": mem["coef"], "seed": mem["seed"],
                             "early_steps": early, "early_return": e,
                             "final_steps": int(mem["env_steps"]),
                             "converged_return": mem["converged"],
                             "state": summ["status"]["state"]})
        stats = {k: [an.mean_std(per[c][k])[:2] for c in spec.coefs] for k in ("early", "final")}
        an.line_chart(os.path.join(base, f"fig5_{task}.png"), range(len(spec.coefs)),
                      {f"early ({early / 1000:.0f}k)": stats["early"],
                       f"final ({spec.total_steps / 1000:.0f}k)": stats["final"]},
                      f"{paper.TASK_NAMES[task]}: partition-loss coefficient (Fig. 5)",
                      "partition-loss coefficient", "training return",
                      [f"{c:g}" for c in spec.coefs])
        _plot(_curves({"hepn": summ}, label_by_coef=True),
              os.path.join(base, f"curves_{task}.png"), f"{paper.TASK_NAMES[task]}: HEPN sweep")
        done_steps = summ["status"]["env_steps"]
        for i, c in enumerate(spec.coefs):
            early_cell = (an.fmt(*stats["early"][i], 1) if done_steps >= early
                          else f"not reached yet ({done_steps / 1000:.0f}k)")
            table.append([paper.TASK_NAMES[task], f"{c:g}", early_cell,
                          an.fmt(*stats["final"][i], 1) + _flag(summ["status"])])
    an.write_csv(os.path.join(base, "sensitivity.csv"), csv_rows)
    with open(os.path.join(base, "fig5.md"), "w") as f:
        f.write("# Partition-loss sensitivity (paper Fig. 5)\n\nOne vmapped HEPN sweep per "
                "task (coefficients x seeds in one program). Early = mean training return over "
                "the 5 updates up to the early checkpoint; final = converged return.\n\n")
        f.write(an.markdown(["task", "coefficient", "early", "final"], table))


def report_agents(root, tasks, scale):
    """Table 2: converged return of the five methods at N = 5, 15, 20, 30, next to the paper."""
    base = os.path.join(root, "agents")
    specs = plan.runs_for("agents", tasks, scale)
    groups, csv_rows = {}, []
    for m, spec in specs:          # N = 30 runs are one run per seed: merge them per cell
        summ = run_summary(spec, root)
        g = groups.setdefault((spec.task, spec.num_agents, m), [])
        for mem in summ["members"].values():
            csv_rows.append({"task": spec.task, "num_agents": spec.num_agents, "method": m,
                             "run": spec.run_id, "seed": mem["seed"],
                             "converged_return": mem["converged"],
                             "capture_rate": mem["capture_rate"],
                             "env_steps": int(mem["env_steps"]),
                             "state": summ["status"]["state"]})
        g.append((summ["status"], summ["members"]))
    cells = {key: _group_cell(g) for key, g in groups.items()}
    an.write_csv(os.path.join(base, "table2.csv"), csv_rows)
    counts = sorted({s.num_agents for _, s in specs})
    rows = []
    for task in tasks:
        for n, paper_n in zip(counts, plan.AGENT_COUNTS):
            ours = [cells.get((task, n, m), ("not run",))[0] for m in plan.MAIN_METHODS]
            ref = paper.TABLE2.get((task, paper_n))
            rows.append([paper.TASK_NAMES[task], n] + [f"{o} / paper {r}" for o, r in
                                                       zip(ours, ref)])
        series = {paper.METHOD_NAMES[m]: [cells.get((task, n, m), (None, np.nan, np.nan))[1:3]
                                          for n in counts] for m in plan.MAIN_METHODS}
        an.bar_chart(os.path.join(base, f"table2_{task}.png"), [f"N={n}" for n in counts],
                     series, f"{paper.TASK_NAMES[task]}: number of agents (Table 2)",
                     "converged return")
    with open(os.path.join(base, "table2.md"), "w") as f:
        f.write("# Number of agents (paper Table 2): converged return, ours / paper\n\n")
        f.write(an.markdown(["task", "N"] + [paper.METHOD_NAMES[m] for m in plan.MAIN_METHODS],
                            rows))
    if "pursuit" in tasks:
        _write_captures(base, groups, counts)


def _write_captures(base, groups, counts):
    """Pursuit's captures per finished episode in the converged window, next to Table 2: the
    return (nearest pursuer's capped distance) rises with N for everyone, captures do not."""
    rows = []
    for n in counts:
        cells = []
        for m in plan.MAIN_METHODS:
            g = groups.get(("pursuit", n, m))
            cells.append(_group_cell(g, "capture_rate", scale=100.0)[0] if g else "not run")
        rows.append([n] + cells)
    with open(os.path.join(base, "captures_pursuit.md"), "w") as f:
        f.write("# Pursuit: % of finished episodes that end in a capture (last 10% of updates)\n\n"
                "Training episodes of the agent-count runs; mean ± std over seeds. The paper "
                "reports no capture rate.\n\n")
        f.write(an.markdown(["N"] + [paper.METHOD_NAMES[m] for m in plan.MAIN_METHODS], rows))


def _last_rate(spec, root):
    """The member-env-steps/s of the run's latest training session (timing.json), or None."""
    path = os.path.join(spec.directory(root), "timing.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        sessions = json.load(f).get("sessions", [])
    rates = [s.get("member_env_steps_per_s") for s in sessions if s.get("member_env_steps_per_s")]
    return rates[-1] if rates else None


def report_variants(root, tasks, scale):
    """HEPN variants (plan.VARIANTS) against the same seeds of the main HEPN run."""
    base = os.path.join(root, "variants")
    rows, csv_rows = [], []
    for task in tasks:
        main_spec = dict(plan.runs_for("main", [task], scale))["hepn"]
        seeds = set(plan.budget("variants", task, scale).seeds)
        main = run_summary(main_spec, root)
        main = {**main, "members": {k: m for k, m in main["members"].items()
                                    if m["seed"] in seeds}}
        sums = {"HEPN (main run)": (main, main_spec, "defaults")}
        for name, spec in plan.runs_for("variants", [task], scale):
            sums[f"HEPN {name}"] = (run_summary(spec, root), spec,
                                    ", ".join(f"{k}={v}" for k, v in spec.net))
        for label, (summ, spec, net) in sums.items():
            rate = _last_rate(spec, root)
            rows.append([paper.TASK_NAMES[task], label, net,
                         _cell(summ)[0], _cell(summ, "auc")[0],
                         _cell(summ, "final_eval")[0],
                         f"{rate:,.0f}" if rate else "not measured"])
            for mem in summ["members"].values():
                csv_rows.append({"task": task, "variant": label, "net": net, "seed": mem["seed"],
                                 "converged_return": mem["converged"],
                                 "mean_return_over_run": mem["auc"],
                                 "final_eval_return": mem["final_eval"],
                                 "env_steps": int(mem["env_steps"])})
        curves = {label: summ for label, (summ, _, _) in sums.items()}
        _plot(_curves(curves), os.path.join(base, f"curves_{task}.png"),
              f"{paper.TASK_NAMES[task]}: HEPN variants (seeds {sorted(seeds)})")
    an.write_csv(os.path.join(base, "variants.csv"), csv_rows)
    with open(os.path.join(base, "table.md"), "w") as f:
        f.write("# HEPN variants (beyond the paper)\n\nEach variant changes only the network "
                "settings shown, with the main study's budget, schedule and hyper-parameters, on "
                "the seeds listed; 'HEPN (main run)' is the same seeds of the main comparison's "
                "HEPN run. Training rate = member-env-steps/s of the run's last training process "
                "(runs with different member counts and machine load: see "
                "experiments/bench_train.py for controlled ratios).\n\n")
        f.write(an.markdown(["task", "variant", "net overrides", "converged", "mean over run",
                             "final eval", "training rate"], rows))


def _devices(spec, root) -> str:
    """The devices a run trained on (from its timing.json sessions), or '' before it trains."""
    path = os.path.join(spec.directory(root), "timing.json")
    if not os.path.exists(path):
        return ""
    with open(path) as f:
        sessions = json.load(f).get("sessions", [])
    return ", ".join(sorted({s.get("device", "?") for s in sessions}))


def report_fullbudget(root, tasks, scale):
    """HEPN and the MLP at the paper's full budget (Pursuit, Collection) next to the same
    methods' main-study runs (600k, same seeds and schedule) and the paper's Table 1 HEPN value."""
    base = os.path.join(root, "fullbudget")
    rows, csv_rows = [], []
    for task in tasks:
        specs = plan.runs_for("fullbudget", [task], scale)
        if not specs:
            continue
        main = dict(plan.runs_for("main", [task], scale))
        curves = {}
        for method, spec in specs:
            full, short = run_summary(spec, root), run_summary(main[method], root)
            paper_value = paper.TABLE1.get(method)
            rows.append([paper.TASK_NAMES[task], paper.METHOD_NAMES[method],
                         _cell(full)[0], _cell(full, "final_eval")[0],
                         _cell(short)[0], _cell(short, "final_eval")[0],
                         f"{paper_value[paper.TASK_INDEX[task]]:g}" if paper_value else "Fig. 3 only",
                         _devices(spec, root) or "not run"])
            curves[f"{paper.METHOD_NAMES[method]}, {spec.total_steps / 1e6:.1f}M"] = full
            curves[f"{paper.METHOD_NAMES[method]}, main run"] = short
            for mem in full["members"].values():
                csv_rows.append({"task": task, "method": method, "seed": mem["seed"],
                                 "env_steps": int(mem["env_steps"]),
                                 "converged_return": mem["converged"],
                                 "final_eval_return": mem["final_eval"],
                                 "state": full["status"]["state"]})
        _plot(_curves(curves), os.path.join(base, f"curves_{task}.png"),
              f"{paper.TASK_NAMES[task]}, N = {specs[0][1].num_agents}: the paper's full budget")
    an.write_csv(os.path.join(base, "fullbudget.csv"), csv_rows)
    with open(os.path.join(base, "table.md"), "w") as f:
        f.write("# The paper's full budget (beyond the studies' CPU budgets)\n\nHEPN and the MLP "
                "trained to the paper's 2.1M env steps with the main study's schedule, "
                "hyper-parameters, network settings and seeds; the main runs (600k) of the same "
                "methods beside them. converged = mean training return over the last 10% of "
                "updates; final eval = deterministic evaluation at the last checkpoint. The "
                "device column names where each run trained (the GPU script, "
                "`experiments/device_runs.py`, writes the same runs).\n\n")
        f.write(an.markdown(["task", "method", "converged (full)", "final eval (full)",
                             "converged (main, 600k)", "final eval (main, 600k)",
                             "paper (Table 1, converged)", "device"], rows))
    return rows
