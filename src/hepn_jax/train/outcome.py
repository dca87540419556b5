"""What a finished run achieved, next to what no action and the scripted controllers score.

:func:`write_outcome` evaluates the run's latest policies (every member, with mean actions and
with the training noise) and the task's reference policies (``envs.scripted``: no action, the
scripted controller, privileged ones) on the same evaluation episodes, and writes
``outcome.json`` and a one-screen ``outcome.md`` into the run folder: the return and the task's
outcome metrics (captures and time to capture, units mined and collisions, pairwise distance),
and by how much the policy beats doing nothing.
"""
from __future__ import annotations

import json
import os

import jax
import numpy as np

from hepn_jax.envs import scripted
from hepn_jax.train.evaluation import evaluate_policy
from hepn_jax.train.runner import EVAL_KEY

OUTCOME_KEYS = {   # task -> (label, evaluation key) of the outcome metrics reported
    "rendezvous": [("pairwise distance @200", "eval/pairwise_distance_sum@200")],
    "pursuit": [("capture rate", "eval_terminated"), ("median steps to capture",
                                                      "eval_end_step_median"),
                ("mean pursuer distance", "eval/d_mean_mean")],
    "collection": [("mined per step", "eval/mined_mean"),
                   ("colliding pairs per step", "eval/agent_collisions_mean"),
                   ("agents on obstacles per step", "eval/obstacle_collisions_mean")],
}


def reference_scores(trainer, key) -> dict:
    """{name: evaluation dict} of the task's reference policies under ``trainer``'s protocol."""
    c, env = trainer.config, trainer.task_env
    k = env.config.k_neighbours
    out = {}
    for name in scripted.names(c.task):
        fn = scripted.make(c.task, name)
        act = jax.vmap(lambda obs, fn=fn: fn(obs, k))
        run = jax.jit(lambda key, act=act: evaluate_policy(
            env, act, key, num_envs=c.eval_envs, length=c.eval_length, horizon=c.episode_length,
            metric_steps=c.eval_metric_steps))
        out[name] = {kk: float(v) for kk, v in jax.device_get(run(key)).items()}
    return out


def _row(label, ev, keys, prefix=""):
    cells = [f"{ev[prefix + 'eval_return']:.1f}"]
    for _, k in keys:
        v = ev.get(prefix + k, float("nan"))
        cells.append("-" if v != v else f"{v:.3g}")
    return f"| {label} | " + " | ".join(cells) + " |"


def write_outcome(runner) -> str:
    """Evaluate the run and the references; write outcome.json / outcome.md; return the .md path."""
    rows = runner.evaluate(write=False)
    seed = runner.members[0][0]
    # the episodes' starts of the first member's evaluation (Runner.evaluate, Trainer.evaluate)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_KEY)
    refs = reference_scores(runner.trainer, jax.random.split(key)[0])
    c = runner.config
    keys = [(lab, k) for lab, k in OUTCOME_KEYS[c.task]
            if any(k == kk or kk.endswith(k) for kk in rows[0])]
    policy = float(np.mean([r["eval_return"] for r in rows]))
    gain = policy - refs["zero"]["eval_return"]
    noisy = [r["noisy/eval_return"] for r in rows if "noisy/eval_return" in r]
    summary = {"task": c.task, "method": c.method, "num_agents": c.num_agents,
               "env_steps": runner.update * c.batch_steps, "policy_eval_return": policy,
               "policy_noisy_eval_return": float(np.mean(noisy)) if noisy else None,
               "no_action_eval_return": refs["zero"]["eval_return"],
               "gain_over_no_action": gain, "teacher": c.teacher, "members": rows,
               "references": refs}
    with open(os.path.join(runner.run_dir, "outcome.json"), "w") as f:
        json.dump(summary, f, indent=2)
    head = "| policy | return | " + " | ".join(lab for lab, _ in keys) + " |"
    lines = [f"# Outcome: {c.method} on {c.task}, N = {c.num_agents}, "
             f"{summary['env_steps']:,} env steps", "",
             f"Evaluation: {c.eval_envs} episodes of {c.eval_length} steps (return summed over "
             f"the first {c.episode_length}); the references start where seed {seed} does.", "",
             *([f"Trained with the imitation of the `{c.teacher}` reference "
                f"(`teacher`, {c.teacher_schedule} coefficient "
                f"{runner.members[0][1].teacher_coef:g}): learnt from demonstrations as well as "
                "from the reward.", ""] if c.teacher != "none" else []),
             f"**The policy beats no action by {gain:+.1f}** "
             f"({policy:.1f} against {refs['zero']['eval_return']:.1f}).", "", head,
             "|" + "---|" * (len(keys) + 2)]
    for r in rows:
        lines.append(_row(f"{c.method} (seed {r['seed']}), mean action", r, keys))
        if "noisy/eval_return" in r:
            lines.append(_row(f"{c.method} (seed {r['seed']}), with training noise", r, keys,
                              "noisy/"))
    for name, ev in refs.items():
        label = {"zero": "no action", "scripted": "scripted controller"}.get(
            name, f"{name} (privileged)" if name in scripted.PRIVILEGED.get(c.task, {}) else name)
        lines.append(_row(label, ev, keys))
    path = os.path.join(runner.run_dir, "outcome.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path
