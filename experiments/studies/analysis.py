"""Numbers and pictures from run folders: converged/early returns, curves, tables, bar charts.

Definitions used by every study (recorded in each study's ``protocol.md``):

* training return at update u: the mean over the 16 envs of the return of the last finished
  200-step episode (the trainer's ``episode_return``; one episode per env and update);
* converged return of a seed: the mean training return over the last 10% of its updates
  (at least one update), the paper's "average convergence reward";
* return at a checkpoint of S env steps (sensitivity study): the mean training return over the
  5 updates ending at the last update with ``env_steps <= S``;
* deterministic evaluation: the trainer's mean-action ``eval_return`` on 16 fresh envs;
* learning curves: per-seed moving average over 5 updates, then mean and +- one standard
  deviation over seeds (the trainer's ``plots.plot_curves``).
Runs that have not reached their budget are used as they are and flagged ``partial``.
"""
from __future__ import annotations

import csv
import json
import math
import os
from collections import defaultdict

import numpy as np

from hepn_jax.train.plots import save_figure

SMOOTH = 5
FINAL_FRACTION = 0.1
CHECKPOINT_WINDOW = 5


def read_jsonl(path: str) -> list[dict]:
    """Rows of a Runner metrics file: the CSV twin of ``path`` when it exists (the CSVs are
    what the repository keeps), else the JSONL itself; numbers come back as floats/ints."""
    csv_path = os.path.splitext(path)[0] + ".csv"
    if os.path.exists(csv_path):
        with open(csv_path, newline="") as f:
            return [{k: _number(k, v) for k, v in r.items()} for r in csv.DictReader(f)]
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _number(key: str, value: str):
    if key in ("member", "seed"):
        return int(float(value))
    try:
        return float(value)
    except (TypeError, ValueError):
        return value


def member_series(rows: list[dict], y: str = "episode_return") -> dict:
    """{member: (env_steps array, y array, seed, coef)} sorted by update."""
    by = defaultdict(list)
    for r in rows:
        if y in r:
            by[r["member"]].append(r)
    out = {}
    for m, rs in by.items():
        rs.sort(key=lambda r: r["update"])
        out[m] = (np.array([r["env_steps"] for r in rs], float),
                  np.array([r[y] for r in rs], float), rs[0]["seed"], rs[0].get("partition_coef"))
    return out


def _final_window(total_updates: int) -> int:
    """How many updates the last FINAL_FRACTION of the budget spans (at least one)."""
    return max(1, int(math.ceil(FINAL_FRACTION * total_updates)))


def converged(y: np.ndarray, total_updates: int) -> float:
    """Mean over the last FINAL_FRACTION of the budget's updates (NaN-aware)."""
    tail = y[-_final_window(total_updates):]
    tail = tail[np.isfinite(tail)]
    return float(np.mean(tail)) if tail.size else float("nan")


def tail_ratio(num: np.ndarray, den: np.ndarray, total_updates: int) -> float:
    """sum(num) / sum(den) over the last FINAL_FRACTION of the budget's updates, the window of
    :func:`converged` (e.g. captures per finished episode); NaN when nothing was counted."""
    k = _final_window(total_updates)
    n, d = num[-k:], den[-k:]
    ok = np.isfinite(n) & np.isfinite(d)
    total = float(np.sum(d[ok]))
    return float(np.sum(n[ok])) / total if total > 0 else float("nan")


def at_steps(x: np.ndarray, y: np.ndarray, steps: float) -> float:
    """Mean of the CHECKPOINT_WINDOW updates up to ``steps`` env steps; NaN when the curve has
    not reached ``steps`` yet (a partial run), so an early checkpoint is never read too soon."""
    idx = np.nonzero(x <= steps)[0]
    if not idx.size or x[-1] < steps:
        return float("nan")
    i = idx[-1]
    window = y[max(0, i - CHECKPOINT_WINDOW + 1): i + 1]
    window = window[np.isfinite(window)]
    return float(np.mean(window)) if window.size else float("nan")


def smooth(y: np.ndarray, k: int = SMOOTH) -> np.ndarray:
    out = np.full_like(y, np.nan)
    for i in range(len(y)):
        w = y[max(0, i - k + 1): i + 1]
        w = w[np.isfinite(w)]
        if w.size:
            out[i] = np.mean(w)
    return out


def mean_std(values) -> tuple[float, float, int]:
    v = np.asarray([x for x in values if x == x], float)
    if not v.size:
        return float("nan"), float("nan"), 0
    return float(np.mean(v)), float(np.std(v)), int(v.size)


def fmt(mean: float, std: float | None = None, digits: int = 2) -> str:
    if mean != mean:
        return "n/a"
    if std is None or std != std:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def write_csv(path: str, rows: list[dict]) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    cols = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    return path


def markdown(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def bar_chart(path: str, groups: list[str], series: dict, title: str, ylabel: str) -> str:
    """Grouped bars: ``series`` = {name: [(mean, std) per group]}; error bars = std over seeds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(4.8, 1.2 * len(groups) * max(1, len(series)) / 2), 3.6),
                           dpi=120)
    width = 0.8 / max(1, len(series))
    for i, (name, vals) in enumerate(series.items()):
        means = [v[0] for v in vals]
        stds = [0.0 if v[1] != v[1] else v[1] for v in vals]
        pos = np.arange(len(groups)) + (i - (len(series) - 1) / 2) * width
        ax.bar(pos, means, width, yerr=stds, capsize=2, label=name)
    ax.set_xticks(np.arange(len(groups)))
    ax.set_xticklabels(groups)
    return save_figure(fig, ax, path, title=title, xlabel=None, ylabel=ylabel, grid_axis="y",
                       legend_size=7)


def line_chart(path: str, xs, series: dict, title: str, xlabel: str, ylabel: str,
               xticklabels=None) -> str:
    """Lines with a +- std band: ``series`` = {name: [(mean, std) per x]}."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=120)
    xs = np.asarray(xs, float)
    for name, vals in series.items():
        m = np.array([v[0] for v in vals], float)
        s = np.nan_to_num(np.array([v[1] for v in vals], float))
        ok = np.isfinite(m)
        line, = ax.plot(xs[ok], m[ok], marker="o", label=name)
        ax.fill_between(xs[ok], (m - s)[ok], (m + s)[ok], color=line.get_color(), alpha=0.2,
                        linewidth=0)
    if xticklabels is not None:
        ax.set_xticks(xs)
        ax.set_xticklabels(xticklabels)
    return save_figure(fig, ax, path, title=title, xlabel=xlabel, ylabel=ylabel, legend_size=7)
