"""The smallest Pursuit rungs: can PPO's pursuers learn to close in where a plain chase captures?

    .venv/bin/python experiments/pursuit_rungs.py          # every rung not yet done, then the table

Each rung trains the MLP (seed 0, N = 10, the defaults apart from the fields named) through
:class:`hepn_jax.train.runner.Runner` in a temporary folder and keeps only its numbers, in
``results/learning/rungs/<name>.json`` (a finished rung is skipped; a rung takes 1-5 minutes on 2
CPU cores, so an interrupted one restarts). Two measures:

* the run's last deterministic evaluation (32 episodes of 300 steps on the rung's own starts);
* the mean actions on 64 fresh starts for 200 steps: captures, the applied action's norm (the
  env squashes it to at most 1, the top speed) and its cosine with the vector to the evader,
  over the first 20 steps and the rest; the chase (``scripted.pursuit``) on the same starts.

The rungs: a static evader (``evader_speed=0.01``), every episode starting on a ring around the
evader (``ring_start=1``), each with the per-agent credit, the team reward, the two mixed
(``team_share``), the difference reward for driving the evader (``push_coef``), and the team
reward with each agent's advantage cleared of the other agents' action noise
(``credit="counterfactual"``). The first eight rungs ran under the defaults of 2026-12-21, which
``OLD`` pins (no mean bound, no KL early stop); the rest under today's. Table ->
``results/learning/rungs/README.md``.
"""
from __future__ import annotations

import json
import os
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "learning", "rungs")
STATIC = {"evader_speed": 0.01}
RING = {"ring_start": 1.0}
OLD, OLD_HP = {"net": {"mean_bound": "none"}}, {"target_kl": 0.0}   # the defaults of 2026-12-21
TEAM, CF = {"credit": "team"}, {"credit": "counterfactual"}
SET = {"critic": {"inputs": "agents"}}
# (name, env steps, Pursuit fields, TrainConfig fields, HParams fields)
RUNGS = [
    ("static-own", 48_000, STATIC, OLD, OLD_HP),
    ("static-team", 48_000, STATIC, {**OLD, **TEAM}, OLD_HP),
    ("static-share1", 48_000, STATIC, {**OLD, "team_share": 1.0}, OLD_HP),
    ("ring-own", 192_000, RING, OLD, OLD_HP),
    ("ring-team", 192_000, RING, {**OLD, **TEAM}, OLD_HP),
    ("ring-team-envs64", 192_000, RING, {**OLD, **TEAM, "num_envs": 64}, OLD_HP),
    ("ring-share0.5", 96_000, RING, {**OLD, "team_share": 0.5}, OLD_HP),
    ("ring-push1", 96_000, {**RING, "push_coef": 1.0}, OLD, OLD_HP),
    # today's defaults: the own share and the team reward again, then the counterfactual credit
    ("static-own-now", 48_000, STATIC, {}, {}),
    ("static-team-now", 48_000, STATIC, TEAM, {}),
    ("static-counterfactual", 48_000, STATIC, CF, {}),
    ("ring-own-now", 192_000, RING, {}, {}),
    ("ring-team-now", 192_000, RING, TEAM, {}),
    ("ring-counterfactual", 192_000, RING, CF, {}),
    # the critic as Deep Sets over the agents' own observations
    ("static-team-set", 48_000, STATIC, {**TEAM, **SET}, {}),
    ("static-own-set", 48_000, STATIC, SET, {}),
    ("ring-team-set", 192_000, RING, {**TEAM, **SET}, {}),
    ("ring-own-set", 192_000, RING, SET, {}),
]


# training diagnostics averaged over the last 10 updates (gain_loss: counterfactual credit only)
TAIL_KEYS = ("gain_loss", "value_loss", "approx_kl", "clip_frac")


def probe(env, act, key, steps=200, envs=64):
    """Captures and the action statistics of ``act`` (batched obs -> actions) on fresh starts."""
    import jax
    import jax.numpy as jnp

    def step(carry, _):
        state, alive = carry
        a = act(state.obs)
        to_e = state.obs.x[..., 2]
        norm = jnp.linalg.norm(a, axis=-1)
        cos = jnp.sum(a * to_e, -1) / (norm * jnp.linalg.norm(to_e, axis=-1) + 1e-6)
        state = jax.vmap(env.step)(state, a)
        caught = state.done * alive
        return (state, alive * (1 - state.done)), (jnp.mean(jnp.minimum(norm, 1.0)),
                                                   jnp.mean(cos), jnp.sum(caught))

    state = jax.vmap(env.reset)(jax.random.split(key, envs))
    _, (norm, cos, caught) = jax.lax.scan(step, (state, jnp.ones(envs)), None, length=steps)
    return {"captures": jnp.sum(caught) / envs,
            "norm_early": jnp.mean(norm[:20]), "norm_late": jnp.mean(norm[20:]),
            "cos_early": jnp.mean(cos[:20]), "cos_late": jnp.mean(cos[20:])}


def run_rung(name, steps, env, fields, hparams):
    path = os.path.join(OUT, f"{name}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    import jax
    from hepn_jax.envs import scripted
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.runner import Runner
    config = TrainConfig(task="pursuit", method="mlp", num_agents=10, total_steps=steps,
                         eval_every=40, eval_envs=32, env=env, **fields)
    with tempfile.TemporaryDirectory() as tmp:
        runner = Runner(config, [(0, HParams(**hparams))], tmp, progress=False)
        runner.run()
        with open(os.path.join(tmp, "eval.jsonl")) as f:
            last = [json.loads(line) for line in f][-1]
        with open(os.path.join(tmp, "metrics.jsonl")) as f:
            tail = [json.loads(line) for line in f][-10:]
    trainer = runner.trainer
    params = jax.tree.map(lambda x: x[0], runner.state.actor_params)
    k = trainer.env.config.k_neighbours
    key = jax.random.PRNGKey(5)
    policy = jax.jit(lambda k_: probe(trainer.env, jax.vmap(
        lambda o: trainer.policy.mean(params, o)[0]), k_))
    chase = jax.jit(lambda k_: probe(trainer.env, jax.vmap(lambda o: scripted.pursuit(o, k)), k_))
    zero = jax.jit(lambda k_: probe(trainer.env, jax.vmap(scripted.zero), k_))
    floats = lambda d: {k_: float(v) for k_, v in jax.device_get(d).items()}
    out = {"name": name, "env_steps": steps, "env": env, "fields": fields, "hparams": hparams,
           "eval_return": last["eval_return"], "eval_captures": last["eval_terminated"],
           "eval_distance": last["eval/d_mean_mean"],
           "log_std": float(params["log_std"]), "policy": floats(policy(key)),
           "train_tail": {k: sum(r[k] for r in tail) / len(tail) for k in TAIL_KEYS if k in tail[0]},
           "chase": floats(chase(key)), "no_action": floats(zero(key))}
    os.makedirs(OUT, exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=2)
    jax.clear_caches()
    return out


def table(rows) -> str:
    lines = ["# The smallest Pursuit rungs (MLP, seed 0, N = 10)", "",
             "Written by `experiments/pursuit_rungs.py`. Evaluation: the run's last deterministic "
             "evaluation (32 episodes of 300 steps on the rung's starts); probe: the mean actions "
             "on 64 fresh starts for 200 steps (applied action norm, at most 1, and its cosine with "
             "the vector to the evader, in the first 20 steps / the rest).", "",
             "| rung | changes | env steps | eval captures | eval mean distance | probe captures "
             "(chase, no action) | action norm | cos(action, to evader) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, c, z = r["policy"], r["chase"], r["no_action"]
        change = ", ".join(f"{k}={v}" for d in (r["env"], r["fields"], r["hparams"])
                           for k, v in d.items())
        lines.append(
            f"| {r['name']} | `{change}` | {r['env_steps'] // 1000}k | {r['eval_captures']:.0%} | "
            f"{r['eval_distance']:.1f} | {p['captures']:.0%} ({c['captures']:.0%}, "
            f"{z['captures']:.0%}) | {p['norm_early']:.2f} / {p['norm_late']:.2f} | "
            f"{p['cos_early']:.2f} / {p['cos_late']:.2f} |")
    fits = [f"{r['name']} {r['train_tail']['gain_loss']:.3f}" for r in rows
            if "gain_loss" in r.get("train_tail", {})]
    if fits:
        lines += ["", "Counterfactual credit: the part of the (normalised, unit-variance) team "
                  "advantage that the critic's noise gains leave unexplained, mean of the last 10 "
                  "updates (1: they explain nothing): " + ", ".join(fits) + "."]
    return "\n".join(lines) + "\n"


def main():
    # the fields as declared here (the first rungs' files predate the pins of OLD)
    rows = [{**run_rung(*rung), "fields": rung[3], "hparams": rung[4]} for rung in RUNGS]
    with open(os.path.join(OUT, "README.md"), "w") as f:
        f.write(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()
