"""Learning curves from run folders: mean and spread over seeds against env steps, as PNG.

Each curve is one label (a method, or a partition coefficient inside a sweep); its seeds are the
members sharing that label. The line is the mean over seeds and the band the mean +- one standard
deviation (min-max is an option). NaN values (no finished episode yet) are skipped per seed.
"""
from __future__ import annotations

import json
import os
from collections import defaultdict

import numpy as np


def _rows(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _method(run_dir: str) -> str:
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            return json.load(f)["config"]["method"]
    except (OSError, KeyError, ValueError):
        return os.path.basename(os.path.normpath(run_dir))


def curves_from_run(run_dir: str, y: str = "episode_return", file: str = "metrics.jsonl",
                    label: str | None = None, by_coef: bool = True) -> dict:
    """{label: {seed: (x array, y array)}} for one run folder (a sweep gives one label per coef)."""
    rows = _rows(os.path.join(run_dir, file))
    coefs = sorted({r.get("partition_coef", 0.0) for r in rows})
    base = label or _method(run_dir)
    out: dict = defaultdict(lambda: defaultdict(lambda: ([], [])))
    for r in rows:
        if y not in r:
            continue
        name = f"{base} beta={r['partition_coef']:g}" if by_coef and len(coefs) > 1 else base
        xs, ys = out[name][r["seed"]]
        xs.append(r["env_steps"])
        ys.append(r[y])
    return {k: {s: (np.asarray(a, float), np.asarray(b, float)) for s, (a, b) in v.items()}
            for k, v in out.items()}


def aggregate(seeds: dict, spread: str = "std"):
    """(x, mean, low, high) over seeds on the common x grid (NaN-aware)."""
    grid = sorted(set().union(*[set(x.tolist()) for x, _ in seeds.values()]))
    table = np.full((len(seeds), len(grid)), np.nan)
    index = {v: i for i, v in enumerate(grid)}
    for j, (x, yv) in enumerate(seeds.values()):
        for a, b in zip(x, yv):
            table[j, index[a]] = b
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(table, axis=0)
            if spread == "minmax":
                low, high = np.nanmin(table, axis=0), np.nanmax(table, axis=0)
            else:
                sd = np.nan_to_num(np.nanstd(table, axis=0))
                low, high = mean - sd, mean + sd
    return np.asarray(grid), mean, low, high


def plot_curves(curves: dict, out_png: str, title: str = "", ylabel: str = "episode return",
                spread: str = "std", references: dict | None = None) -> str:
    """One figure with one mean line and spread band per label; returns the PNG path.
    ``references`` ({label: y}) adds dashed horizontal lines (for example scripted policies)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, seeds in sorted(curves.items()):
        x, mean, low, high = aggregate(seeds, spread)
        ok = np.isfinite(mean)
        line, = ax.plot(x[ok], mean[ok], label=f"{name} ({len(seeds)} seed{'s' * (len(seeds) > 1)})")
        ax.fill_between(x[ok], low[ok], high[ok], color=line.get_color(), alpha=0.2, linewidth=0)
    for i, (name, y) in enumerate(sorted((references or {}).items())):
        ax.axhline(y, color=f"{0.25 + 0.3 * i:.2f}", linestyle="--", linewidth=1, label=name)
    return save_figure(fig, ax, out_png, title=title, xlabel="env steps", ylabel=ylabel,
                       legend=bool(curves))


def save_figure(fig, ax, path: str, *, title: str, xlabel: str | None, ylabel: str,
                grid_axis: str = "both", legend: bool = True, legend_size: int = 8) -> str:
    """Label, grid and legend ``ax``, then write ``fig`` to ``path`` (folders made) and close it."""
    import matplotlib.pyplot as plt
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis=grid_axis, alpha=0.3)
    if legend:
        ax.legend(fontsize=legend_size)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_runs(run_dirs, out_png: str, y: str = "episode_return", file: str = "metrics.jsonl",
              labels=None, title: str = "", spread: str = "std") -> str:
    """Several runs (for example one per method) on one figure."""
    curves = {}
    for i, d in enumerate(run_dirs):
        curves.update(curves_from_run(d, y=y, file=file, label=labels[i] if labels else None))
    return plot_curves(curves, out_png, title=title, ylabel=y.replace("_", " "), spread=spread)


def plot_run(run_dir: str) -> list[str]:
    """learning_curve.png (training return) and eval_curve.png (deterministic evaluation)."""
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)["config"]
    title = f"{cfg['task']} N={cfg['num_agents']}"
    out = [plot_runs([run_dir], os.path.join(run_dir, "learning_curve.png"), title=title)]
    if os.path.exists(os.path.join(run_dir, "eval.jsonl")):
        out.append(plot_runs([run_dir], os.path.join(run_dir, "eval_curve.png"), y="eval_return",
                             file="eval.jsonl", title=title + " (deterministic evaluation)"))
    return out
