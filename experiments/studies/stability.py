"""PPO stability of every training run: how often one update moved the policy far.

PPO's approximate KL of an update (``approx_kl`` in ``metrics.jsonl``: the mean over the last
minibatch of (r - 1) - log r, r the new/old probability ratio) stays near 0.001-0.01 for a healthy
run. An update with KL > ``SPIKE`` (1) means some observations' action means moved by many
standard deviations in one update; following such updates found the faults recorded in
``results/diverged/`` (a jit-only glitch at the disk wall, a world-unit observation scalar, an
ablation that summed where HEPN averages). ``write(root, scale)`` counts them per run and seed for every run of the
queue that has trained, into ``<root>/stability/table.md`` and ``stability.csv``; it never trains.
"""
from __future__ import annotations

import os

import numpy as np

from studies import analysis as an
from studies import pipeline, plan

SPIKE = 1.0


def run_stability(spec, root) -> list[dict]:
    """One row per member of ``spec``'s run: updates, updates with KL > SPIKE, max and median KL."""
    rows = an.read_jsonl(os.path.join(spec.directory(root), "metrics.jsonl"))
    out = []
    for _, (_x, kl, seed, coef) in an.member_series(rows, "approx_kl").items():
        kl = kl[np.isfinite(kl)]
        if not kl.size:
            continue
        out.append({"run": spec.run_id, "task": spec.task, "method": spec.method,
                    "variant": spec.variant, "seed": seed, "coef": coef, "updates": int(kl.size),
                    "spikes": int(np.sum(kl > SPIKE)), "max_kl": float(np.max(kl)),
                    "median_kl": float(np.median(kl))})
    return out


def write(root: str, scale: str = "paper") -> str:
    base = os.path.join(root, "stability")
    os.makedirs(base, exist_ok=True)
    seen, rows = set(), []
    for it in pipeline.items(pipeline.stages_for("all", plan.TASKS), scale):
        if it.kind != "train" or it.spec.run_id in seen:
            continue
        seen.add(it.spec.run_id)
        rows += run_stability(it.spec, root)
    an.write_csv(os.path.join(base, "stability.csv"), rows)
    table = []
    for run in dict.fromkeys(r["run"] for r in rows):
        mine = [r for r in rows if r["run"] == run]
        table.append([f"`{run}`", sum(r["updates"] for r in mine),
                      " / ".join(str(r["spikes"]) for r in mine),
                      f"{max(r['max_kl'] for r in mine):.3g}",
                      f"{np.median([r['median_kl'] for r in mine]):.2g}"])
    path = os.path.join(base, "table.md")
    with open(path, "w") as f:
        f.write(f"# PPO stability: updates with approximate KL > {SPIKE:g}\n\nPer run (every "
                "member-update so far): the count per seed/member, the largest approximate KL "
                "of any update and the median over members of each member's median. Healthy "
                "updates are ~0.001-0.01; see `results/diverged/` for the runs stopped because "
                "of such updates, the faults they led to and their fixes.\n\n")
        f.write(an.markdown(["run", "member-updates", f"updates with KL > {SPIKE:g} per member",
                             "max KL", "median KL"], table))
    return path
