"""Does one PPO update from the cloned ring policy raise the objective it estimates?

``experiments/pursuit_warmstart.py`` found that PPO, started from a policy that captures, lowers
its own training return over hundreds of updates. This check asks it of single updates. From
the cloned actor (team credit, the critic fitted first for 40 updates) it takes ``MEMBERS``
independent PPO updates (one per member, each on its own rollout), and measures the stochastic
objective J (the policy's sampled actions, team reward summed over the 200-step training
episode, ``EVAL_ENVS`` fresh envs with the same keys for every parameter vector, so the
differences are paired) at

* theta_0 (the start), and theta_0 + a * d_m for each member's step d_m (a = 1 and 4);
* theta_0 + a * mean_m d_m (a = 1, 4, 16): the average step, whose noise is MEMBERS times
  smaller.

If single steps lower J but the average step raises it, the updates are unbiased but noisy
(their noise, at a sharp optimum, outweighs their signal); if the average step lowers J too,
the update direction itself is wrong (a bias in the estimate or a bug). The same is repeated
from the actor after ``LATER`` further updates of member 0, where the drift is under way.

Beside PPO's steps, the plain policy gradient g = mean(grad log pi(a_i | o_i) * A) of
``PG_ROLLOUTS`` rollouts per member (no ratio, no clipping, no Adam, one gradient) is measured
the same way, as theta_0 + a * |mean d| * g / |g|, with GAE's lambda 0.95 (PPO's advantages) and
1 (Monte-Carlo returns: only the truncation at the rollout's end uses the critic). If g rises
where PPO's average step falls, PPO's machinery (epochs, clipping, Adam) bends the direction.

``scratch`` asks the same of the policy PPO reaches from scratch (the default own share,
``SCRATCH_STEPS``: the pursuers trail the evader as one pack), in place of the cloned ring:
is the pack a local optimum of the team objective, or does the gradient point away from it?

    .venv/bin/python experiments/pursuit_update_check.py          # -> warmstart/update_check.json
    .venv/bin/python experiments/pursuit_update_check.py scratch  # -> update_check_scratch.json
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from pursuit_warmstart import OUT, _config, behaviour_clone  # noqa: E402

from hepn_jax.train import ppo  # noqa: E402
from hepn_jax.train.config import HParams  # noqa: E402
from hepn_jax.train.evaluation import evaluate_policy  # noqa: E402
from hepn_jax.train.runner import Runner  # noqa: E402

MEMBERS = 8
EVAL_ENVS = 512
WARMUP = 40          # critic-only updates before the check (the actor is put back after them)
LATER = (0, 100, 200)  # updates of member 0 after which the check is taken
SCALES = (1.0, 4.0, 16.0)
PG_ROLLOUTS = 4
SCRATCH_STEPS = 320_000


def scratch_actor():
    """The actor of a default (own share) run of SCRATCH_STEPS from scratch, seed 0."""
    config = _config({"total_steps": SCRATCH_STEPS})
    runner = Runner(config, [(0, HParams())], os.path.join("/tmp", "pursuit_update_check_scratch"),
                    progress=False)
    runner.run()
    return jax.tree.map(lambda x: x[0], runner.state.actor_params), runner.evaluate(False)


def main(start: str = "ring") -> None:
    t0 = time.time()
    config = dataclasses.replace(_config({"credit": "team", "chunk_updates": 1}),
                                 total_steps=10_000_000)
    hp = HParams(target_kl=0.0)
    runner = Runner(config, [(s, hp) for s in range(MEMBERS)],
                    os.path.join("/tmp", "pursuit_update_check"), progress=False)
    tr = runner.trainer
    env, policy = tr.env, tr.policy
    if start == "scratch":
        params, history = scratch_actor()
    else:
        params, history = behaviour_clone(runner, 0)
    cloned = jax.tree.map(lambda x: jnp.broadcast_to(x, (MEMBERS,) + x.shape), params)
    fresh_opt = runner.state.actor_opt
    runner.state = runner.state.replace(actor_params=cloned)
    runner.run(max_chunks=WARMUP)
    runner.state = runner.state.replace(actor_params=cloned, actor_opt=fresh_opt)

    eval_key, sample_key = jax.random.split(jax.random.PRNGKey(12345))
    length = config.episode_length

    @jax.jit
    def objective(p):
        def act(obs, k):
            keys = jax.random.split(k, obs.x.shape[0])
            return jax.vmap(lambda o, kk: policy.sample(p, o, kk)[0])(obs, keys)
        out = evaluate_policy(env, act, eval_key, num_envs=EVAL_ENVS, length=length,
                              horizon=length, sample_key=sample_key)
        return out["eval_return"], out["eval_terminated"]

    def j(p):
        r, c = objective(p)
        return float(r), float(c)

    def pg(state, hp, lam):
        """One member's plain policy gradient over PG_ROLLOUTS rollouts (team credit)."""
        def one(st, _):
            st, traj, _ = tr._rollout(st)
            vn = st.value_norm
            denorm = lambda v: ppo.value_norm_denormalize(vn, v)  # noqa: E731
            adv, _ = ppo.gae(traj.reward, denorm(traj.value), denorm(traj.next_value),
                             traj.done, traj.truncation, hp["gamma"], lam)
            adv = ppo.normalize_advantages(adv)

            def surrogate(p):
                lp = jax.vmap(jax.vmap(lambda o, a, e: policy.evaluate(p, o, a, e)[0],
                                       (0, 0, 0)), (0, 0, 0))(traj.obs, traj.action, traj.extras)
                return jnp.mean(lp * adv[..., None])
            return st, jax.grad(surrogate)(st.actor_params)
        _, grads = jax.lax.scan(one, state, None, length=PG_ROLLOUTS)
        return jax.tree.map(lambda g: jnp.mean(g, 0), grads)

    pg_members = jax.jit(jax.vmap(pg, (0, 0, None)))
    norm = lambda d: float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(d))))  # noqa: E731
    dot = lambda a, b: float(sum(jnp.sum(x * y) for x, y in zip(jax.tree.leaves(a),  # noqa: E731
                                                                 jax.tree.leaves(b))))
    member = lambda tree, m: jax.tree.map(lambda x: x[m], tree)  # noqa: E731
    rows, done = [], 0
    for later in LATER if start == "ring" else (0,):
        while done < later:                     # member 0 walks on; the others follow it
            runner.run(max_chunks=1)
            keys = runner.state.key             # each member keeps its own rollout keys
            runner.state = jax.tree.map(lambda x: jnp.broadcast_to(x[0], x.shape),
                                        runner.state).replace(key=keys)
            done += 1
        origin = runner.state
        theta0 = member(origin.actor_params, 0)
        runner.run(max_chunks=1)                # one update per member, each its own rollout
        steps = [jax.tree.map(lambda a, b: a - b, member(runner.state.actor_params, m), theta0)
                 for m in range(MEMBERS)]
        runner.state = origin
        mean_step = jax.tree.map(lambda *d: sum(d) / MEMBERS, *steps)
        shift = lambda d, a: jax.tree.map(lambda x, y: x + a * y, theta0, d)  # noqa: E731
        j0 = j(theta0)
        single = {a: [j(shift(d, a)) for d in steps] for a in SCALES[:2]}
        avg = {a: j(shift(mean_step, a)) for a in SCALES}
        pg_rows = {}
        for lam in (0.95, 1.0):
            g = jax.tree.map(lambda x: jnp.mean(x, 0), pg_members(origin, runner.hparams, lam))
            unit = jax.tree.map(lambda x: x * norm(mean_step) / norm(g), g)
            pg_rows[str(lam)] = {
                "dJ": {str(a): j(shift(unit, a))[0] - j0[0] for a in SCALES},
                "cos_with_ppo_average": dot(g, mean_step) / (norm(g) * norm(mean_step)),
                "log_std_component": float(unit["log_std"])}
        row = {"after_updates": later, "J0": j0, "plain_pg": pg_rows,
               "ppo_average_log_std_step": float(mean_step["log_std"]),
               "single": {str(a): v for a, v in single.items()},
               "single_mean_dJ": {str(a): float(np.mean([v[0] for v in single[a]]) - j0[0])
                                  for a in single},
               "single_frac_up": {str(a): float(np.mean([v[0] > j0[0] for v in single[a]]))
                                  for a in single},
               "average": {str(a): v for a, v in avg.items()},
               "average_dJ": {str(a): avg[a][0] - j0[0] for a in avg},
               "log_std": float(theta0["log_std"]),
               "step_norm_single": float(np.mean([np.sqrt(sum(
                   float(jnp.sum(x ** 2)) for x in jax.tree.leaves(d))) for d in steps])),
               "step_norm_average": float(np.sqrt(sum(float(jnp.sum(x ** 2))
                                                      for x in jax.tree.leaves(mean_step))))}
        rows.append(row)
        print(json.dumps(row), flush=True)
        name = "update_check.json" if start == "ring" else f"update_check_{start}.json"
        with open(os.path.join(OUT, name), "w") as f:
            json.dump({"bc": history, "members": MEMBERS, "eval_envs": EVAL_ENVS,
                       "rows": rows, "wall_s": time.time() - t0}, f, indent=2)


if __name__ == "__main__":
    main(*sys.argv[1:])
