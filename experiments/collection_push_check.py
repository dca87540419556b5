"""Why does the MLP that imitates Collection's controller still collide? A check of the push-off.

The scripted controller (``envs.scripted.collection``) pushes every agent away from each
neighbour closer than 3 with a unit push (agents touch at 2); ``"ramp"``
(``scripted.collection_ramp``) grows that push linearly from 0 at 4 to 1 at contact. This
script takes the MLP trained with the imitation of the scripted controller (``teacher``,
``teacher_coef`` 1, seed 1, 320k env steps, the defaults of ``learning_study.py teacher``; it
trains it once into ``results/push_check/actor/``) and, on ``EPISODES`` fresh episodes of its
own mean actions:

1. bins every agent-step by its distance d to the nearest agent and reports, per bin, the share
   of agent-steps, the squared error of the learner's applied action to the controller's, and
   both actions' component towards that neighbour (negative: away from it);
2. fits a fresh MLP actor of the same shape offline to each controller's actions on the first
   80% of those states (behaviour cloning, ``BC_STEPS`` Adam steps of 256 states) and reports
   its squared error on the held-out 20% per bin. If the offline fit also misses the push-off,
   the network, not PPO, is what misses it;
3. fits the same MLP with the radial pair term (``pair_term="radial"``, ``nets.mlp``) the same
   way, to see whether a term along each neighbour's direction represents the push-off.

    .venv/bin/python experiments/collection_push_check.py    # -> results/push_check/check.json
"""
from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hepn_jax.envs import geometry as geo
from hepn_jax.envs import scripted
from hepn_jax.train import export
from hepn_jax.train import imitation
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.runner import Runner

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "push_check")
EPISODES, LENGTH, BC_STEPS = 64, 200, 4000
BINS = (0.0, 2.0, 2.5, 3.0, 4.0, 6.0, np.inf)


def trained_actor():
    folder = os.path.join(OUT, "actor")
    if not os.path.exists(os.path.join(folder, "actor.json")):
        config = TrainConfig(task="collection", method="mlp", num_agents=10, total_steps=320_000,
                             eval_every=40, checkpoint_every=10_000, eval_envs=32,
                             teacher="scripted", env={"collision_penalty": 1.0, "collision_margin": 0.0},
                             net={"mean_bound": "none", "pair_term": "none"})
        runner = Runner(config, [(1, HParams(teacher_coef=1.0))], os.path.join(OUT, "run"),
                        resume=False, progress=False)
        runner.run()
        export.export_actor(folder, runner.config,
                            jax.tree.map(lambda x: x[0], runner.state.actor_params))
    return export.load_actor(folder)


def states(actor, key):
    """Every step of EPISODES episodes of the actor's mean actions: (obs, the learner's and both
    controllers' applied actions, the unit vector to the nearest agent, its distance)."""
    env = actor.make_env()
    k = env.config.k_neighbours
    teachers = {name: scripted.make("collection", name) for name in ("scripted", "ramp")}

    def episode(key):
        def body(state, _):
            obs, pos = state.obs, state.pipeline_state.pos
            mean = actor.policy.mean(actor.params, obs)[0]
            d = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1) + 1e9 * jnp.eye(pos.shape[0])
            to_nearest = pos[jnp.argmin(d, 1)] - pos
            out = {"obs": obs, "learner": geo.squash_action(mean), "d": jnp.min(d, 1),
                   "u": to_nearest / jnp.linalg.norm(to_nearest, axis=-1, keepdims=True),
                   **{n: geo.squash_action(t(obs, k)) for n, t in teachers.items()}}
            return env.step(state, mean), out
        return jax.lax.scan(body, env.reset(key), None, LENGTH)[1]

    out = jax.jit(jax.vmap(episode))(jax.random.split(key, EPISODES))
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)   # (EPISODES * LENGTH, ...)


def by_bin(d, **columns):
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (d >= lo) & (d < hi)
        rows.append({"d": f"[{lo:g}, {hi:g})", "share": float(m.mean()),
                     **{k: float(v[m].mean()) if m.any() else None for k, v in columns.items()}})
    return rows


def clone(policy, data, target, key):
    """Held-out squared error per agent-step of ``policy``'s network fitted offline to
    ``target`` from fresh parameters."""
    split = int(0.8 * target.shape[0])
    all_obs = jax.tree.map(jnp.asarray, data["obs"])
    one = jax.tree.map(lambda x: x[0], all_obs)
    params = policy.init(key, one)
    opt = optax.adam(1e-3)
    mean = jax.vmap(lambda p_obs, p: policy.mean(p, p_obs)[0], in_axes=(0, None))

    def loss(p, idx):
        obs = jax.tree.map(lambda x: x[idx], all_obs)
        return imitation.imitation_loss(mean(obs, p), target[idx])

    @jax.jit
    def step(carry, key):
        p, s = carry
        grads = jax.grad(loss)(p, jax.random.randint(key, (256,), 0, split))
        updates, s = opt.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)),
                                  jax.random.split(key, BC_STEPS))
    held = jax.tree.map(lambda x: x[split:], all_obs)
    return np.asarray(jnp.sum((jax.jit(mean)(held, params) - target[split:]) ** 2, -1)), split


def main():
    actor = trained_actor()
    data = jax.device_get(states(actor, jax.random.PRNGKey(11)))
    d = np.asarray(data["d"])
    towards = lambda a: np.sum(np.asarray(a) * data["u"], -1)
    result = {"episodes": EPISODES, "learner_vs_scripted": by_bin(
        d, squared_error=np.sum((data["learner"] - data["scripted"]) ** 2, -1),
        learner_towards_nearest=towards(data["learner"]),
        scripted_towards_nearest=towards(data["scripted"]))}
    paired = dataclasses.replace(actor.policy, module=dataclasses.replace(
        actor.policy.module, pair_term="radial"))
    for name, policy, target in (("scripted", actor.policy, "scripted"),
                                 ("ramp", actor.policy, "ramp"),
                                 ("scripted_with_the_pair_term", paired, "scripted")):
        err, split = clone(policy, data, jnp.asarray(data[target]), jax.random.PRNGKey(1))
        result[f"offline_clone_of_{name}"] = by_bin(d[split:], held_out_squared_error=err)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "check.json"), "w") as f:
        json.dump(result, f, indent=1)
    for name, rows in result.items():
        if isinstance(rows, list):
            print(name)
            for r in rows:
                print("  " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                       for k, v in r.items()))


if __name__ == "__main__":
    main()
