"""Every table and figure of the old-setup studies, and their part of ``RESULTS.md``.

:func:`write` reads what the run store holds now (finished or partial runs, cached evaluations),
rewrites ``<root>/<study>/`` for every study and splices the generated text into RESULTS.md below
``HEADING``; everything above it is left as it is. It trains nothing; it evaluates (once, cached)
the finished main runs that the behaviour and transfer studies have no cached evaluation of.

Measures: training return at an update = the mean over the 16 envs of the return of the last
finished 200-step episode; converged return of a seed = the mean training return over the last
10% of its updates (the paper's "average convergence reward"); return at a checkpoint of S env
steps = the mean over the 5 updates ending at the last update with env_steps <= S; final eval =
the trainer's last deterministic (mean-action) ``eval_return``; curves = a per-seed 5-update
moving average, then mean +- one std over seeds. Std is over seeds (ddof 0). Runs short of their
budget are used as they are and flagged partial.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pandas as pd

from studies import evaluate as ev
from studies import execute, paper, plan

HEADING = "# The old setup: the studies below"
FINAL_FRACTION, SMOOTH, WINDOW, SPIKE = 0.1, 5, 5, 1.0
NAMES, TASK = paper.METHOD_NAMES, paper.TASK_NAMES


# ----- measures and formatting ----------------------------------------------------------------
def _window(total_updates: int) -> int:
    return max(1, int(math.ceil(FINAL_FRACTION * total_updates)))


def _finite_mean(v: np.ndarray) -> float:
    return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")


def converged(y: np.ndarray, total_updates: int) -> float:
    """Mean over the last FINAL_FRACTION of the budget's updates (NaN-aware)."""
    return _finite_mean(y[-_window(total_updates):])


def tail_ratio(num: np.ndarray, den: np.ndarray, total_updates: int) -> float:
    """sum(num) / sum(den) over the window of :func:`converged`; NaN when nothing counted."""
    k = _window(total_updates)
    n, d = num[-k:], den[-k:]
    ok = np.isfinite(n) & np.isfinite(d)
    return float(np.sum(n[ok]) / np.sum(d[ok])) if np.sum(d[ok]) > 0 else float("nan")


def at_steps(x: np.ndarray, y: np.ndarray, steps: float) -> float:
    """Mean of the WINDOW updates up to ``steps`` env steps; NaN until the run reaches it."""
    idx = np.nonzero(x <= steps)[0]
    if not idx.size or x[-1] < steps:
        return float("nan")
    return _finite_mean(y[max(0, idx[-1] - WINDOW + 1): idx[-1] + 1])


def smooth(y: np.ndarray, k: int = SMOOTH) -> np.ndarray:
    return pd.Series(y, dtype=float).rolling(k, min_periods=1).mean().to_numpy()


def mean_std(values) -> tuple[float, float, int]:
    v = pd.Series(values, dtype=float).dropna()
    return (float(v.mean()), float(v.std(ddof=0)), len(v)) if len(v) else (np.nan, np.nan, 0)


def fmt(mean: float, std: float | None = None, digits: int = 1) -> str:
    if mean != mean:
        return "n/a"
    return f"{mean:.{digits}f}" + ("" if std is None or std != std else f" ± {std:.{digits}f}")


def _ms(values) -> str:
    """'mean ± std' over seeds, without the count."""
    return fmt(*mean_std(values)[:2])


def markdown(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows]) + "\n"


def _write(base: str, name: str, title: str, intro: str, body) -> None:
    """``body`` a DataFrame: a CSV; text: a markdown page under ``# title`` and ``intro``."""
    os.makedirs(base, exist_ok=True)
    if isinstance(body, pd.DataFrame):
        return body.to_csv(os.path.join(base, name), index=False)
    with open(os.path.join(base, name), "w") as f:
        f.write(f"# {title}\n\n" + (f"{intro}\n\n" if intro else "") + body)


def _csv(base: str, name: str, df: pd.DataFrame) -> None:
    _write(base, name, "", "", df)


# ----- runs -> members ------------------------------------------------------------------------
def _rows(run_dir: str, name: str) -> pd.DataFrame:
    path = os.path.join(run_dir, name)
    if os.path.exists(path + ".csv"):
        return pd.read_csv(path + ".csv")
    if os.path.exists(path + ".jsonl") and os.path.getsize(path + ".jsonl"):
        return pd.read_json(path + ".jsonl", lines=True)
    return pd.DataFrame(columns=["member", "update", "env_steps", "seed"])


def run_summary(spec, root: str) -> dict:
    """{'status': execute.status, 'members': {member: seed, coef, converged, auc, final_eval,
    capture_rate, env_steps, x, y}} of one run folder."""
    d, cfg = spec.directory(root), spec.config()
    rows, evals = _rows(d, "metrics"), _rows(d, "eval")
    out = {"status": execute.status(spec, root), "members": {}}
    for m, g in rows.sort_values("update").groupby("member"):
        x, y = g["env_steps"].to_numpy(float), g["episode_return"].to_numpy(float)
        e = evals[evals["member"] == m].sort_values("update")["eval_return"] \
            if "eval_return" in evals else pd.Series(dtype=float)
        rate = (tail_ratio(g["env/captures"].to_numpy(float) * cfg.batch_steps,
                           g["episodes_done"].to_numpy(float), cfg.num_updates)
                if "env/captures" in g and "episodes_done" in g else float("nan"))
        coef = g["partition_coef"].iloc[0] if "partition_coef" in g else None
        out["members"][m] = {"seed": int(g["seed"].iloc[0]), "coef": coef, "x": x, "y": y,
                             "env_steps": float(x[-1]), "converged": converged(y, cfg.num_updates),
                             "auc": float(np.nanmean(y)) if np.isfinite(y).any() else np.nan,
                             "final_eval": float(e.iloc[-1]) if len(e) else np.nan,
                             "capture_rate": rate}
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
    """Members of a cell of (status, members) runs: once any is done, the done ones only (a run
    stopped half-way would move the mean with the queue); until then every run's progress."""
    done = [mems for st, mems in runs if st["state"] == "done"]
    chosen = done if done else [mems for _, mems in runs]
    return {i: m for i, m in enumerate(m for mems in chosen for m in mems.values())}


def _cell(summary: dict, key: str = "converged", scale: float = 1.0):
    """(text, mean, std, n) of ``key`` over the members, flagged with the run's status."""
    mean, std, n = mean_std([scale * m[key] for m in summary["members"].values()])
    if n == 0:
        return ("FAILED" if summary["status"]["state"] == "failed" else "not run"), mean, std, 0
    return f"{fmt(mean, std)} (n={n}){_flag(summary['status'])}", mean, std, n


def member_frame(cells: dict, names=("task", "method")) -> pd.DataFrame:
    """One row per member of {key tuple: summary}; the key's parts become the ``names`` columns."""
    return pd.DataFrame([{**dict(zip(names, k)), **{c: v for c, v in m.items() if c not in "xy"},
                          "state": s["status"]["state"]}
                         for k, s in cells.items() for m in s["members"].values()])


# ----- figures --------------------------------------------------------------------------------
def _curves(summaries: dict, by_coef: bool = False) -> dict:
    out = {}
    for label, s in summaries.items():
        for m in s["members"].values():
            out.setdefault(f"beta={m['coef']:g}" if by_coef else label, {})[m["seed"]] = \
                (m["x"], smooth(m["y"]))
    return out


def _plot(curves, path, title, ylabel="training return (5-update moving average)", refs=None):
    from hepn_jax.train import plots
    if curves:
        plots.plot_curves(curves, path, title=title, ylabel=ylabel, references=refs)


def _chart(path, means: pd.DataFrame, stds: pd.DataFrame, title, ylabel, kind="bar"):
    """Grouped bars (or lines) of ``means`` (index = x, columns = series) with std error bars."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from hepn_jax.train.plots import save_figure
    if means.isna().all().all():
        return
    fig, ax = plt.subplots(figsize=(max(4.8, 0.5 * means.size), 3.6), dpi=120)
    means.plot(kind=kind, yerr=stds.fillna(0.0), ax=ax, capsize=2, rot=0,
               **({"marker": "o"} if kind == "line" else {}))
    save_figure(fig, ax, path, title=title, xlabel=means.index.name, ylabel=ylabel,
                grid_axis="y", legend_size=7)


def _cell_chart(path, cells: dict, rows: dict, series, title: str, name=None) -> None:
    """Bars of the converged return of ``cells[rows[x] + (s,)]``: x = the keys of ``rows``."""
    stats = {i: pd.DataFrame({x: [_cell(cells[k + (m,)])[i] for m in series]
                              for x, k in rows.items()},
                             index=pd.Index([NAMES[m] for m in series], name=name)).T
             for i in (1, 2)}
    _chart(path, stats[1], stats[2], title, "converged return")


def _refs(root, task) -> dict:
    path = os.path.join(root, "references", "references.csv")
    df = pd.read_csv(path) if os.path.exists(path) else pd.DataFrame(columns=["task"])
    return {f"{r.policy} policy (references)": r.eval_return
            for r in df[df.task == task].itertuples()}


# ----- the studies ----------------------------------------------------------------------------
def report_training(root: str, tasks, scale: str) -> None:
    """main (Fig. 3), ablation (Table 1), sensitivity (Fig. 5), agents (Table 2), variants and
    fullbudget, from one summary per run."""
    runs = {s.run_id: run_summary(s, root) for _, s in plan.queue("all", tasks, scale)}

    def cells(study, key=lambda label, s: (s.task, label)):
        out = {}
        for label, s in plan.runs_for(study, tasks, scale):
            out.setdefault(key(label, s), []).append(runs[s.run_id])
        return {k: v[0] if len(v) == 1 else   # a cell merged from one-seed runs
                {"status": merge_status([s["status"] for s in v]),
                 "members": merged_members([(s["status"], s["members"]) for s in v])}
                for k, v in out.items()}

    main, base = cells("main"), os.path.join(root, "main")
    keys = {"converged": "converged", "auc": "mean over run"}
    _write(base, "table.md", "Main comparison (paper Fig. 3), N = 10", "converged = mean "
           "training return over the last 10% of updates; mean over run = area under the "
           "learning curve divided by its length (higher = faster). Mean ± std over seeds.",
           markdown(["method"] + [f"{TASK[t]} {c}" for c in keys.values() for t in tasks],
                    [[NAMES[m]] + [_cell(main[t, m], k)[0] for k in keys for t in tasks]
                     for m in plan.MAIN_METHODS]))
    _csv(base, "final_returns.csv", member_frame(main))
    for t in tasks:
        _plot(_curves({NAMES[m]: main[t, m] for m in plan.MAIN_METHODS}),
              os.path.join(base, f"fig3_{t}.png"), f"{TASK[t]}, N = 10 (Fig. 3)")
        evals = {NAMES[m]: {seed: (g.env_steps.to_numpy(float), g.eval_return.to_numpy(float))
                            for seed, g in df.groupby("seed")}
                 for m, s in plan.runs_for("main", [t], scale)
                 if "eval_return" in (df := _rows(s.directory(root), "eval")) and len(df)}
        _plot(evals, os.path.join(base, f"fig3_{t}_eval.png"),
              f"{TASK[t]}: deterministic evaluation", "eval return (mean action)", _refs(root, t))

    abl, base = cells("ablation"), os.path.join(root, "ablation")
    _write(base, "table1.md", "Ablation (paper Table 1): converged return, ours / paper",
           "GPN is the GraphSAGE run of the main study (as in the paper).",
           markdown(["model"] + [TASK[t] for t in tasks],
                    [[NAMES[m]] + [f"{_cell(abl[t, m])[0]} / paper "
                                   f"{paper.TABLE1[m][paper.TASK_INDEX[t]]}" for t in tasks]
                     for m in plan.ABLATION_METHODS]))
    _csv(base, "table1.csv", member_frame(abl))
    for t in tasks:
        _cell_chart(os.path.join(base, f"table1_{t}.png"), abl, {TASK[t]: (t,)},
                    plan.ABLATION_METHODS, f"Ablation: {TASK[t]}", "model")

    base, table, frames = os.path.join(root, "sensitivity"), [], []
    for _, spec in plan.runs_for("sensitivity", tasks, scale):
        s, early = runs[spec.run_id], plan.budget("sensitivity", spec.task, scale).early_steps
        frames.append(df := pd.DataFrame(
            [(spec.task, m["coef"], m["seed"], early, at_steps(m["x"], m["y"], early),
              int(m["env_steps"]), m["converged"], s["status"]["state"]) for m in s["members"].values()],
            columns=["task", "partition_coef", "seed", "early_steps", "early_return", "final_steps",
                     "converged_return", "state"]))
        by = df.groupby("partition_coef")[["early_return", "converged_return"]]
        stats, spread = by.mean(), by.std(ddof=0)
        stats.columns = spread.columns = [f"early ({early / 1000:.0f}k)",
                                          f"final ({spec.total_steps / 1000:.0f}k)"]
        stats.index = spread.index = pd.Index([f"{c:g}" for c in stats.index],
                                              name="partition-loss coefficient")
        _chart(os.path.join(base, f"fig5_{spec.task}.png"), stats, spread,
               f"{TASK[spec.task]}: partition-loss coefficient (Fig. 5)", "training return", "line")
        _plot(_curves({"hepn": s}, by_coef=True), os.path.join(base, f"curves_{spec.task}.png"),
              f"{TASK[spec.task]}: HEPN sweep")
        done = s["status"]["env_steps"]
        table += [[TASK[spec.task], f"{c:g}", _ms(g.early_return) if done >= early
                   else f"not reached yet ({done / 1000:.0f}k)",
                   _ms(g.converged_return) + _flag(s["status"])]
                  for c in spec.coefs for g in [df[df.partition_coef == c]]]
    _csv(base, "sensitivity.csv", pd.concat(frames) if frames else pd.DataFrame())
    _write(base, "fig5.md", "Partition-loss sensitivity (paper Fig. 5)", "One vmapped HEPN "
           "sweep per task (coefficients x seeds in one program). Early = mean training return "
           "over the 5 updates up to the early checkpoint; final = converged return.",
           markdown(["task", "coefficient", "early", "final"], table))

    agents = cells("agents", lambda label, s: (s.task, s.num_agents, label))
    base, rows, caps = os.path.join(root, "agents"), [], []
    counts = list(zip(sorted({k[1] for k in agents}), plan.AGENT_COUNTS))
    for t in tasks:
        rows += [[TASK[t], n] + [f"{_cell(agents[t, n, m])[0]} / paper {r}"
                                 for m, r in zip(plan.MAIN_METHODS, paper.TABLE2[(t, p)])]
                 for n, p in counts]
        if t == "pursuit":
            caps = [[n] + [_cell(agents[t, n, m], "capture_rate", 100.0)[0]
                           for m in plan.MAIN_METHODS] for n, _ in counts]
        _cell_chart(os.path.join(base, f"table2_{t}.png"), agents,
                    {f"N={n}": (t, n) for n, _ in counts}, plan.MAIN_METHODS,
                    f"{TASK[t]}: number of agents (Table 2)")
    _write(base, "table2.md", "Number of agents (paper Table 2): converged return, ours / paper",
           "", markdown(["task", "N"] + [NAMES[m] for m in plan.MAIN_METHODS], rows))
    _csv(base, "table2.csv", member_frame(agents, ("task", "num_agents", "method")))
    if caps:
        _write(base, "captures_pursuit.md", "Pursuit: % of finished episodes that end in a "
               "capture (last 10% of updates)", "Training episodes of the agent-count runs; mean "
               "± std over seeds. The paper reports no capture rate.",
               markdown(["N"] + [NAMES[m] for m in plan.MAIN_METHODS], caps))

    base, rows, curves = os.path.join(root, "variants"), [], {}
    for t in [t for t in tasks if t in plan.default_tasks("variants")]:
        hepn, seeds = main[t, "hepn"], set(plan.budget("variants", t, scale).seeds)
        at = {"HEPN (main run)": ({**hepn, "members": {k: m for k, m in hepn["members"].items()
                                                       if m["seed"] in seeds}}, "defaults")}
        at.update({f"HEPN {name}": (runs[spec.run_id], ", ".join(f"{k}={v}" for k, v in spec.net))
                   for name, spec in plan.runs_for("variants", [t], scale)})
        rows += [[TASK[t], label, net] + [_cell(s, k)[0] for k in ("converged", "auc", "final_eval")]
                 for label, (s, net) in at.items()]
        _plot(_curves({k: s for k, (s, _) in at.items()}), os.path.join(base, f"curves_{t}.png"),
              f"{TASK[t]}: HEPN variants (seeds {sorted(seeds)})")
        curves.update({(t, k): s for k, (s, _) in at.items()})
    _csv(base, "variants.csv", member_frame(curves, ("task", "variant")))
    _write(base, "table.md", "HEPN variants (beyond the paper)", "Each variant changes only the "
           "network settings shown, with the main study's budget, schedule and hyper-parameters, "
           "on the seeds listed; 'HEPN (main run)' is the same seeds of the main comparison's "
           "HEPN run.", markdown(["task", "variant", "net overrides", "converged",
                                  "mean over run", "final eval"], rows))

    full, base, rows = cells("fullbudget"), os.path.join(root, "fullbudget"), []
    for t in [t for t in tasks if t in plan.FULLBUDGET_TASKS]:
        at = {}
        for m, spec in plan.runs_for("fullbudget", [t], scale):
            timing = execute._read(os.path.join(spec.directory(root), "timing.json"),
                                   {"sessions": []})["sessions"]
            value = paper.TABLE1.get(m)
            rows.append([TASK[t], NAMES[m]] + [_cell(s, k)[0] for s in (full[t, m], main[t, m])
                                               for k in ("converged", "final_eval")]
                        + [f"{value[paper.TASK_INDEX[t]]:g}" if value else "Fig. 3 only",
                           ", ".join(sorted({s.get("device", "?") for s in timing})) or "not run"])
            at[f"{NAMES[m]}, {spec.total_steps / 1e6:.1f}M"] = full[t, m]
            at[f"{NAMES[m]}, main run"] = main[t, m]
        _plot(_curves(at), os.path.join(base, f"curves_{t}.png"),
              f"{TASK[t]}, N = 10: the paper's full budget")
    _csv(base, "fullbudget.csv", member_frame(full))
    _write(base, "table.md", "The paper's full budget (beyond the studies' CPU budgets)", "HEPN "
           "and the MLP trained to the paper's 2.1M env steps with the main study's schedule, "
           "hyper-parameters, network settings and seeds; the main runs (600k) of the same methods "
           "beside them. final eval = deterministic evaluation at the last checkpoint; device = "
           "where each run trained.", markdown(["task", "method", "converged (full)",
                                                "final eval (full)", "converged (main, 600k)",
                                                "final eval (main, 600k)",
                                                "paper (Table 1, converged)", "device"], rows))


def _columns(task: str, scale: str) -> list[tuple[str, str]]:
    cols = ev.BEHAVIOUR_COLUMNS[task]
    if scale == "paper" or task == "pursuit":
        return cols
    return [(name, key.replace("@100", "@10").replace("@200", "@20").replace("@50", "@5"))
            for name, key in cols]


def evaluations(study: str, root: str, tasks, scale: str, counts=(None,)):
    """(one row per member and N evaluated, {(task, method): why missing}, evaluation seconds)
    of the main runs that ``study`` evaluates; each evaluation is cached in ``<study>/evals/``."""
    length, steps, episodes = ev.protocol(scale)
    rows, missing, spent = [], {}, 0.0
    for m, spec in plan.runs_for(study, tasks, scale):
        state, d = execute.status(spec, root)["state"], spec.directory(root)
        fp = ev.actors_fingerprint(d)
        for n in counts:
            path = os.path.join(root, study, "evals", spec.run_id + (f"-N{n}.json" if n else ".json"))
            if state != "done" or (fp is None and not os.path.exists(path)):
                missing[spec.task, m] = "FAILED" if state == "failed" else "not run"
                continue
            got, dt, new = ev.cached(path, lambda n=n: ev.evaluate_run(d, n, episodes, length,
                                                                       steps), fp)
            if new:
                execute.log(None, f"{study}: evaluated {spec.run_id} at N={n} in {dt:.0f}s")
            spent += dt
            rows += [{"task": spec.task, "method": m, "trained_n": spec.num_agents,
                      "eval_n": r["num_agents"], "seed": r["seed"], "eval_return": r["eval_return"],
                      **{name: r.get(key, np.nan) for name, key in _columns(spec.task, scale)},
                      **({"captured": r.get(ev.CAPTURE_KEY, np.nan)} if spec.task == "pursuit"
                         else {})} for r in got]
    return pd.DataFrame(rows), missing, spent


def _of(df: pd.DataFrame, task: str, method: str | None = None) -> pd.DataFrame:
    """The rows of one task (and method) of an :func:`evaluations` frame, which may be empty."""
    return df[(df.task == task) & ((df.method == method) if method else True)] if len(df) else df


def _captures(g: pd.DataFrame) -> list[str]:
    mean, std, n = mean_std(100.0 * g.captured)
    return [f"{fmt(mean, std)} (n={n})", ", ".join(fmt(p) for p in 100.0 * g.captured)]


def behaviour(root: str, tasks, scale: str) -> float:
    """Table 3 and Pursuit's capture share; returns the seconds of every cached evaluation."""
    base, (length, _, episodes) = os.path.join(root, "behaviour"), ev.protocol(scale)
    df, missing, spent = evaluations("behaviour", root, tasks, scale)
    _csv(base, "table3.csv", df.drop(columns=["trained_n", "eval_n"], errors="ignore"))
    table, caps = [], []
    for m in plan.MAIN_METHODS:
        table.append([NAMES[m]])
        for t in tasks:
            g = _of(df, t, m)
            table[-1] += [f"{_ms(g[name]) if len(g) else missing.get((t, m), 'not run')} / paper "
                          f"{paper.TABLE3[m][t][i]}" for i, (name, _) in enumerate(_columns(t, scale))]
            if t == "pursuit":
                caps.append([NAMES[m]] + (_captures(g) if len(g) else [missing[t, m], ""]))
    _write(base, "table3.md", "Behaviour analysis (paper Table 3), ours / paper", "Deterministic "
           f"(mean-action) policies of the main study, {episodes} episodes of {length} steps per "
           "seed, mean ± std over seeds. Rendezvous: sum of pairwise distances at the step; "
           "Pursuit: time averages of the nearest / farthest / mean pursuer-to-evader distance; "
           "Collection: mean agent-to-nearest-pool distance at the step.",
           markdown(["model"] + [f"{TASK[t]} {n}" for t in tasks for n, _ in _columns(t, scale)],
                    table))
    if caps:
        _write(base, "captures_pursuit.md", f"Pursuit: % of the {length}-step evaluation episodes "
               f"that end in a capture", f"The episodes of Table 3 ({episodes} per seed, mean "
               "action); mean ± std over seeds, then each seed. The paper reports no capture rate.",
               markdown(["model", "captured", "per seed"], caps))
    for t in tasks:
        if len(g := _of(df, t)):
            by = g.groupby("method", sort=False)[[n for n, _ in _columns(t, scale)]]
            _chart(os.path.join(base, f"table3_{t}.png"), by.mean().rename(index=NAMES).T,
                   by.std(ddof=0).rename(index=NAMES).T, f"{TASK[t]}: behaviour (Table 3)",
                   "distance")
    return spent


def transfer(root: str, tasks, scale: str) -> float:
    """HEPN and GraphSAGE trained at N = 10, evaluated zero-shot at every TRANSFER_COUNTS N."""
    base, (length, _, episodes) = os.path.join(root, "transfer"), ev.protocol(scale)
    counts = plan.transfer_counts(scale)
    df, missing, spent = evaluations("transfer", root, tasks, scale, counts)
    _csv(base, "transfer.csv", df)
    table, caps = [], []
    for t in tasks:
        means, stds = {}, {}
        for m in plan.TRANSFER_METHODS:
            if not len(g := _of(df, t, m)):
                table.append([TASK[t], NAMES[m]] + [missing.get((t, m), "not run")] * len(counts))
                continue
            by = g.groupby("eval_n").eval_return
            mean, std = means[NAMES[m]], stds[NAMES[m]] = by.mean(), by.std(ddof=0)
            table.append([TASK[t], NAMES[m]] + [fmt(mean[n], std[n]) for n in counts])
            if t == "pursuit":
                caps.append([NAMES[m]] + [_captures(g[g.eval_n == n])[0] for n in counts])
        if means:
            mean, std = pd.DataFrame(means), pd.DataFrame(stds)
            mean.index.name = "agents at evaluation"
            _chart(os.path.join(base, f"transfer_{t}.png"), mean, std, f"{TASK[t]}: trained at "
                   f"N={counts[1]}, zero-shot", "eval return (200 steps, mean action)", "line")
    extra = (f"\nPursuit: % of the same episodes that end in a capture within {length} steps, "
             "mean ± std over seeds.\n\n" + markdown(["method"] + [f"N={n}" for n in counts], caps)
             if caps else "")
    _write(base, "transfer.md", "Zero-shot transfer across team size (beyond the paper)",
           f"Policies trained at N = {counts[1]} (main study), evaluated deterministically at other "
           f"N without retraining: return of the first 200 steps of {episodes} episodes per seed, "
           "mean ± std over seeds.",
           markdown(["task", "method"] + [f"N={n}" for n in counts], table) + extra)
    return spent


def episode_gifs(root: str, tasks, scale: str) -> None:
    """One GIF of HEPN (seed 0, deterministic) per task, once its main run is finished."""
    for t in tasks:
        spec = dict(plan.runs_for("main", [t], scale))["hepn"]
        path = os.path.join(root, "main", f"episode_{t}_hepn.gif")
        if not os.path.exists(path) and execute.status(spec, root)["state"] == "done" \
                and ev.actors_fingerprint(spec.directory(root)):
            ev.render_episode(spec.directory(root), path, steps=ev.protocol(scale)[0])


def references(root: str, tasks) -> None:
    """No action and the scripted controllers under the evaluation protocol (a minute)."""
    _csv(os.path.join(root, "references"), "references.csv",
         pd.DataFrame([ev.reference(t, p) for t in tasks for p in ("zero", "scripted")]))


def _references_md(root: str) -> None:
    path = os.path.join(root, "references", "references.csv")
    if not os.path.exists(path):
        return
    rows = []
    for r in pd.read_csv(path).to_dict("records"):
        cols = ", ".join(f"{n} {r[k]:.1f}" for n, k in ev.BEHAVIOUR_COLUMNS[r["task"]])
        extra = f", captures {r[ev.CAPTURE_KEY]:.2f}" if r["task"] == "pursuit" else ""
        rows.append([r["task"], r["policy"], f"{r['eval_return']:.1f}", cols + extra])
    _write(os.path.dirname(path), "table.md", "Reference policies (N = 10, the behaviour study's "
           "evaluation protocol)", markdown(["task", "policy", "eval return", "behaviour metrics"],
                                            rows), "zero: no action (what an untrained MAPPO actor "
           "does in a deterministic evaluation). scripted: `hepn_jax.envs.scripted` (Rendezvous PD "
           "consensus on the visible neighbours; Pursuit chase when the evader is seen, else go to "
           "the centre; Collection PD towards the nearest non-empty pool with a push away from "
           "neighbours closer than 3). Pursuit: captures = fraction of episodes ended by a capture.\n")


def stability(root: str, tasks, scale: str) -> pd.DataFrame:
    """Per member of every run: updates, updates with PPO approximate KL > SPIKE, max and median
    KL (healthy updates are ~0.001-0.01; such spikes found the faults in ``results/diverged/``)."""
    rows = []
    for _, spec in plan.queue("all", tasks, scale):
        df = _rows(spec.directory(root), "metrics")
        for _, g in (df.groupby("member") if "approx_kl" in df else []):
            kl = g.approx_kl.dropna()
            if len(kl):
                rows.append({"run": spec.run_id, "seed": int(g.seed.iloc[0]), "updates": len(kl),
                             "spikes": int((kl > SPIKE).sum()), "max_kl": kl.max(),
                             "median_kl": kl.median()})
    df = pd.DataFrame(rows, columns=["run", "seed", "updates", "spikes", "max_kl", "median_kl"])
    _csv(os.path.join(root, "stability"), "stability.csv", df)
    table = [[f"`{run}`", g.updates.sum(), " / ".join(map(str, g.spikes)), f"{g.max_kl.max():.3g}",
              f"{g.median_kl.median():.2g}"] for run, g in df.groupby("run", sort=False)]
    _write(os.path.join(root, "stability"), "table.md", f"PPO stability: updates with approximate "
           f"KL > {SPIKE:g}", "Per run: member-updates, the count per member, the largest "
           "approximate KL of any update and the median of the members' medians. Healthy updates "
           "are ~0.001-0.01; see `results/diverged/` for the runs stopped because of such updates.",
           markdown(["run", "member-updates", f"updates with KL > {SPIKE:g} per member",
                     "max KL", "median KL"], table))
    return df


def write_protocol(study: str, root: str, tasks, scale: str) -> None:
    """protocol.md: the exact config and hyper-parameters of every distinct run setting."""
    seen, parts = set(), []
    for _, spec in plan.runs_for(study, tasks, scale):
        key = (spec.task, spec.num_agents, spec.total_steps, spec.seeds, spec.coefs, spec.net)
        if key not in seen:
            seen.add(key)
            cfg = {k: v for k, v in spec.config().to_dict().items() if k != "method"}
            parts.append(f"## {spec.task}, N = {spec.num_agents}: {spec.total_steps:,} env steps, "
                         f"seeds {list(spec.seeds)}" + (f", coefficients {list(spec.coefs)}"
                                                        if spec.coefs else "")
                         + (f", variant {spec.variant}" if spec.variant else "") + "\n\n```json\n"
                         + json.dumps({"config": cfg, "hparams": spec.members()[0][1].to_dict()},
                                      indent=1, sort_keys=True) + "\n```\n")
    _write(os.path.join(root, study), "protocol.md", f"Protocol of study `{study}` (scale `{scale}`)",
           "Every method of this study gets the identical schedule and hyper-parameters below (only "
           "`method`, `num_agents` and `net` differ: `net` is the first method's; the others keep "
           "their defaults except what `plan.STUDY_NET` pins); no method was tuned.",
           "\n".join(parts))


FILES = {   # study -> (its tables, its figures per task)
    "main": (("table.md",), ("fig3_{t}.png", "fig3_{t}_eval.png", "episode_{t}_hepn.gif")),
    "ablation": (("table1.md",), ("table1_{t}.png",)),
    "sensitivity": (("fig5.md",), ("fig5_{t}.png", "curves_{t}.png")),
    "agents": (("table2.md", "captures_pursuit.md"), ("table2_{t}.png",)),
    "behaviour": (("table3.md", "captures_pursuit.md"), ("table3_{t}.png",)),
    "transfer": (("transfer.md",), ("transfer_{t}.png",)),
    "variants": (("table.md",), ("curves_{t}.png",)),
    "fullbudget": (("table.md",), ("curves_{t}.png",)),
    "references": (("table.md",), ()),
    "stability": (("table.md",), ()),
}
BEYOND = "beyond the paper"
REPRODUCE = os.path.join(os.path.dirname(__file__), "old_setup.md")   # the prose on top


def _budget_md() -> str:
    rows = []
    for study in ("main", "ablation", "sensitivity", "agents", "variants", "fullbudget"):
        for t in plan.STUDIES[study].get("on", plan.default_tasks(study)):
            b = plan.budget(study, t)
            rows.append([study, t, ", ".join(map(str, plan.STUDIES[study]["counts"])),
                         f"{b.total_steps:,}" + (f"; early checkpoint {b.early_steps:,}"
                                                 if study == "sensitivity" else ""),
                         f"{len(b.seeds)} ({', '.join(map(str, b.seeds))})",
                         f"~{plan.PAPER_CHECKPOINTS[t][1]:,}, 5"])
    return (markdown(["study", "task", "N", "env steps per seed (ours)", "seeds (ours)",
                      "paper: env steps, seeds"], rows) + "\nBehaviour and transfer evaluate the "
            "main study's policies. Every method of a study has the same budget, seeds, schedule "
            f"and hyper-parameters (partition-loss coefficient {plan.PARTITION_COEF} for all); "
            "nothing was tuned. Each study folder's `protocol.md` holds the exact configs.\n")


def _section(study: str, root: str, rel: str) -> str:
    tables, figs = FILES[study]
    out = [f"### {study}\n", f"Paper: {paper.CLAIMS.get(study, BEYOND)}\n"]
    for i, name in enumerate(tables):
        path = os.path.join(root, study, name)
        if os.path.exists(path):
            with open(path) as f:
                title, body = f.read().split("\n", 1)
            out.append((f"**{title.lstrip('# ')}**\n\n" if i else "") + body.strip() + "\n")
        elif not i:
            out.append("*Not run yet: no table.*\n")
    shown = [f"![{n}]({rel}/{study}/{n})" for t in plan.TASKS for n in (p.format(t=t) for p in figs)
             if os.path.exists(os.path.join(root, study, n))]
    return "\n".join(out + ([" ".join(shown) + "\n"] if shown else []))


def results_md(root: str, path: str) -> str:
    """Splice the old-setup part (``HEADING`` to the end) into ``path``; above it stays as is."""
    above = ""
    if os.path.exists(path):
        with open(path) as f:
            above = f.read().split(HEADING, 1)[0]
    specs = [s for _, s in plan.queue()]
    done = sum(execute.status(s, root)["state"] == "done" for s in specs)
    with open(REPRODUCE) as f:
        parts = [f"{HEADING}\n\n{f.read()}", "## Budgets, seeds, protocol\n", _budget_md(),
             "## Results per study (ours next to the paper)\n",
             f"{done} of {len(specs)} training runs finished.\n"]
    rel = os.path.relpath(root, os.path.dirname(os.path.abspath(path)))
    parts += [_section(s, root, rel) for s in FILES]
    parts.append("## Discussion: where we agree with the paper and where not\n")
    disc = os.path.join(root, "discussion.md")
    parts.append(open(disc).read() if os.path.exists(disc) else "*No discussion written yet.*\n")
    with open(path + ".tmp", "w") as f:
        f.write(above + "\n".join(parts))
    os.replace(path + ".tmp", path)
    return path


def write(root: str, results_path: str | None, tasks=plan.TASKS, scale: str = "paper") -> None:
    """Every table, figure and protocol of the studies, then the old-setup part of RESULTS.md."""
    report_training(root, tasks, scale)
    behaviour(root, tasks, scale)
    transfer(root, tasks, scale)
    episode_gifs(root, tasks, scale)
    _references_md(root)
    stability(root, tasks, scale)
    for study in plan.STUDIES:
        write_protocol(study, root, [t for t in tasks if t in plan.default_tasks(study)], scale)
    if results_path:
        results_md(root, results_path)
