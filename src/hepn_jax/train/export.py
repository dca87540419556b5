"""Export a trained actor so it runs without the training code, and roll it out into a GIF.

``export_actor(folder, config, actor_params)`` writes ``actor.json`` (method, network config,
task, N, env config) and ``actor.msgpack`` (the parameters, flax msgpack). ``load_actor(folder)``
rebuilds the network with ``hepn_jax.nets.make`` and returns an :class:`Actor` whose
``act(obs)`` gives the deterministic (mean) world-frame actions (N, n) for one env's ``Obs`` (or
(B, N, n) for a batch); the environment squashes them by norm as in training. The msgpack holds
plain nested dicts, which Linen's ``apply`` takes directly, so no parameter template is needed.
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from hepn_jax import nets


def export_actor(folder: str, config, actor_params) -> str:
    os.makedirs(folder, exist_ok=True)
    params = jax.tree.map(np.asarray, jax.device_get(actor_params))
    with open(os.path.join(folder, "actor.msgpack"), "wb") as f:
        f.write(serialization.msgpack_serialize(params))
    # the actor's task is the env its run was scored on (TrainConfig.eval_env over env)
    spec = {"method": config.method, "net": config.net, "task": config.task,
            "num_agents": config.num_agents, "env": {**config.env, **config.eval_env},
            "format": nets.NET_FORMAT}
    with open(os.path.join(folder, "actor.json"), "w") as f:
        json.dump(spec, f, indent=2, sort_keys=True)
    return folder


class Actor:
    """A loaded policy: ``act(obs)`` -> mean actions; ``make_env()`` builds its task."""

    def __init__(self, spec: dict, params):
        from hepn_jax.train.config import legacy_task_defaults
        legacy = legacy_task_defaults(spec["task"], spec["method"], spec.get("format", 1))
        self.spec = {**spec, "env": {**legacy["env"], **spec["env"]}}
        self.params = jax.tree.map(jnp.asarray, params)
        net = {**legacy["net"], **nets.with_legacy_defaults(spec["method"], spec["net"],
                                                            spec.get("format", 1))}
        self.policy = nets.make(spec["method"], **net)
        one = lambda p, o: self.policy.mean(p, o)[0]
        self._one = jax.jit(one)
        self._batch = jax.jit(jax.vmap(one, in_axes=(None, 0)))

    def act(self, obs):
        """(N, n) mean actions for one env's Obs, (B, N, n) for a batched Obs."""
        return self._batch(self.params, obs) if obs.adj.ndim == 3 else self._one(self.params, obs)

    def make_env(self, **overrides):
        from hepn_jax import envs
        kw = {**self.spec["env"], **overrides}
        n = kw.pop("num_agents", self.spec["num_agents"])
        return envs.make(self.spec["task"], num_agents=n, **kw)


def load_actor(folder: str) -> Actor:
    with open(os.path.join(folder, "actor.json")) as f:
        spec = json.load(f)
    with open(os.path.join(folder, "actor.msgpack"), "rb") as f:
        params = serialization.msgpack_restore(f.read())
    return Actor(spec, params)


def rollout(actor: Actor, env, key, steps: int):
    """Deterministic (mean-action) episode of ``steps`` steps: an ``envs.Rollout`` (host arrays)."""
    from hepn_jax import envs
    policy = lambda obs, _key: actor.policy.mean(actor.params, obs)[0]
    run = jax.jit(lambda k: envs.rollout(env, policy, k, steps))
    return jax.device_get(run(key))


def render_gif(actor: Actor, path: str, steps: int = 200, seed: int = 0, env=None,
               stride: int = 2) -> str:
    """Roll ``actor`` out deterministically and write an animated GIF (and a last-frame PNG) of
    its first ``steps`` steps, ending at the task's termination (a capture, every pool empty)."""
    from hepn_jax.envs import render
    env = env or actor.make_env()
    traj = rollout(actor, env, jax.random.PRNGKey(seed), steps)
    title = f"{actor.spec['method']} on {actor.spec['task']}, N={env.config.num_agents}"
    out = render.render_rollout(traj.episode_worlds(), env, gif_path=path,
                                png_path=os.path.splitext(path)[0] + ".png", title=title,
                                stride=stride)
    return str(out["gif"])
