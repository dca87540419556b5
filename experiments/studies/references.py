"""Reference policies: what no action and a scripted controller score under the evaluation
protocol of the trained policies (``hepn_jax.envs.scripted``).

Each task at N = 10 is evaluated with :func:`hepn_jax.train.evaluation.evaluate_policy` exactly as
the behaviour study evaluates trained actors: the same 32 initial states (key ``EVAL_SEED``),
300-step episodes, return over the first 200 steps (the training episode length), the behaviour
metrics at steps 50/100/200. Writes ``<root>/references/references.csv`` and ``table.md``.
Takes about a minute (three compilations), so it is rerun on request, not with every refresh.
"""
from __future__ import annotations

import os

from studies import analysis as an
from studies import evaluate as ev

POLICIES = ("zero", "scripted")
EPISODES, LENGTH, HORIZON, STEPS = 32, 300, 200, (50, 100, 200)


def evaluate(task: str, policy: str, num_agents: int = 10) -> dict:
    import jax
    from hepn_jax import envs
    from hepn_jax.envs import scripted
    from hepn_jax.train.evaluation import evaluate_policy
    env = envs.make(task, num_agents=num_agents)
    act_one = scripted.make(task, policy)
    k = env.config.k_neighbours
    act = jax.vmap(lambda obs: act_one(obs, k))
    run = jax.jit(lambda key: evaluate_policy(env, act, key, num_envs=EPISODES, length=LENGTH,
                                              horizon=HORIZON, metric_steps=STEPS))
    out = jax.device_get(run(jax.random.PRNGKey(ev.EVAL_SEED)))
    return {"task": task, "policy": policy, "num_agents": num_agents, "episodes": EPISODES,
            "length": LENGTH, **{key: float(v) for key, v in out.items()}}


def run(root: str, tasks, log=print) -> str:
    rows = []
    for task in tasks:
        for policy in POLICIES:
            rows.append(evaluate(task, policy))
            log(f"references: {task} {policy}: eval_return {rows[-1]['eval_return']:.1f}")
    folder = os.path.join(root, "references")
    an.write_csv(os.path.join(folder, "references.csv"), rows)
    table = []
    for r in rows:
        cols = ", ".join(f"{name} {r[key]:.1f}" for name, key in ev.BEHAVIOUR_COLUMNS[r["task"]])
        extra = f", captures {r['eval_terminated']:.2f}" if r["task"] == "pursuit" else ""
        table.append([r["task"], r["policy"], f"{r['eval_return']:.1f}", cols + extra])
    lines = ["# Reference policies (N = 10, the behaviour study's evaluation protocol)\n",
             an.markdown(["task", "policy", "eval return", "behaviour metrics"], table)]
    lines.append("\nzero: no action (what an untrained MAPPO actor does in a deterministic "
                 "evaluation). scripted: `hepn_jax.envs.scripted` (Rendezvous PD consensus on "
                 "the visible neighbours; Pursuit chase when the evader is seen, else go to the "
                 "centre; Collection PD towards the nearest non-empty pool with a push away from "
                 "neighbours closer than 3). Behaviour metrics as in Table 3 (Pursuit: time-mean "
                 "nearest / farthest / mean distance; captures = fraction of episodes ended by a "
                 "capture).\n")
    path = os.path.join(folder, "table.md")
    with open(path + ".tmp", "w") as f:
        f.write("\n".join(lines))
    os.replace(path + ".tmp", path)
    return path
