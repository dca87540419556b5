"""Deterministic evaluation protocol shared by trained actors and fixed reference policies.

:func:`evaluate_policy` runs ``num_envs`` fresh envs for ``length`` steps under a batched
``act(obs) -> actions`` and reports ``eval_return`` (team reward summed over the first
``horizon`` steps, up to a termination), ``eval_terminated`` (fraction of envs that terminated)
and every task metric at ``metric_steps`` and as its episode mean (steps after a termination are
not counted). ``Trainer.evaluate`` calls it with the policy's mean action; the reference policies
of the experiments call it with scripted ones, so both are measured the same way.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def evaluate_policy(env, act: Callable, key: jax.Array, *, num_envs: int, length: int,
                    horizon: int, metric_steps: tuple[int, ...] = (),
                    sample_key: jax.Array | None = None) -> dict:
    """``act(obs batch) -> actions (num_envs, N, n)``; pure and jit-able (sizes static).

    With ``sample_key``, ``act(obs, key)`` is called with a fresh key each step (a stochastic
    policy). ``eval_end_step_median`` is the median step at which the terminated envs ended
    (Pursuit: the time to capture), NaN when none did.
    """
    env_state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    horizon = min(horizon, length)
    step_keys = (jax.random.split(sample_key, length) if sample_key is not None
                 else jnp.zeros((length, 2), jnp.uint32))

    def step(carry, inp):
        env_state, alive = carry
        t, k = inp
        action = act(env_state.obs) if sample_key is None else act(env_state.obs, k)
        env_state = jax.vmap(env.step)(env_state, action)
        counted = alive * (t < horizon)
        out = (env_state.reward * counted, env_state.metrics, alive)
        return (env_state, alive * (1.0 - env_state.done)), out

    alive0 = jnp.ones((num_envs,), jnp.float32)
    (_, alive_end), (rew, mets, alive) = jax.lax.scan(step, (env_state, alive0),
                                                      (jnp.arange(length), step_keys))
    ended = alive_end < 1
    end_step = jnp.sum(alive, axis=0)                    # the step an env terminated on (1-based)
    out = {"eval_return": jnp.mean(jnp.sum(rew, axis=0)),
           "eval_terminated": jnp.mean(1.0 - alive_end),
           "eval_end_step_median": jnp.nanmedian(jnp.where(ended, end_step, jnp.nan))}
    for name, v in mets.items():             # v: (T, E); step s is index s - 1
        for s in metric_steps:
            out[f"eval/{name}@{s}"] = jnp.mean(v[s - 1])
        out[f"eval/{name}_mean"] = jnp.sum(v * alive) / jnp.maximum(jnp.sum(alive), 1.0)
    return out
