"""Batched training wrapper with fresh-state auto-reset, and a fixed-length evaluation rollout.

:class:`TrainingWrapper` is the batched env the trainer uses:

* ``reset(keys)`` takes legacy ``jax.random.PRNGKey`` keys of shape (B, 2);
  ``step(state, actions)`` takes actions (B, N, n).
* An episode ends when the task terminates or after ``episode_length`` steps. Each finished env
  then restarts from a FRESH random initial state drawn with a new key from its own key chain
  (brax's ``AutoResetWrapper`` replays one cached first state, which this avoids).
* ``state.done`` (B,) is 1.0 at the step an episode ended; ``state.obs`` is then already the new
  episode's first observation and ``state.info['final_obs']`` is the last observation of the
  ended episode (equal to ``state.obs`` where not done), for bootstrapping.
  ``info['truncation']`` (B,) is 1.0 when the time limit ended the episode without the task
  terminating; ``info['steps']`` (B,) int32 counts steps in the current episode;
  ``info['rng']`` (B, 2) is each env's key chain: every reset of env b splits ``rng[b]``.
* ``reward``, ``info['agent_reward']`` (B, N) and ``metrics`` are those of the step just taken
  (the ended episode's last step).

Choice made where the contract is silent: the reset draw sits inside a ``lax.cond`` on "any env
finished", a scalar predicate, so the (RNG-heavy) reset costs nothing on steps where no env
ends. Under an outer ``vmap`` (e.g. over seeds) the cond becomes a select; results are unchanged.

:func:`rollout` runs one env for a fixed number of steps without any reset (behaviour
evaluation uses 300-step episodes) and returns the stacked worlds for metrics and rendering.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from hepn_jax.errors import ConfigError


def _where(mask: jax.Array, a, b):
    """Per-env select over two pytrees with a leading batch axis."""
    def pick(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)
    return jax.tree.map(pick, a, b)


def _split_keys(keys: jax.Array):
    pairs = jax.vmap(jax.random.split)(keys)          # (B, 2, 2)
    return pairs[:, 0], pairs[:, 1]


class TrainingWrapper(Wrapper):
    """Vectorised env over B envs with time limit and fresh-state auto-reset (see module doc)."""

    def __init__(self, env: Env, episode_length: int = 200):
        if not isinstance(episode_length, int) or isinstance(episode_length, bool) \
                or episode_length < 1:
            raise ConfigError(f"invalid config: episode_length={episode_length!r}; "
                             "allowed: an integer >= 1")
        super().__init__(env)
        self.episode_length = episode_length

    @property
    def num_agents(self) -> int:
        return self.env.config.num_agents

    @property
    def dim(self) -> int:
        return self.env.config.dim

    def _check_keys(self, keys) -> None:
        if keys.ndim != 2 or keys.shape[-1] != 2 or keys.dtype != jnp.uint32:
            raise ValueError(f"keys of shape {tuple(keys.shape)} and dtype {keys.dtype} are "
                             "invalid; expected legacy uint32 PRNG keys of shape (B, 2)")

    def _fresh(self, keys: jax.Array):
        rng, sub = _split_keys(keys)
        return jax.vmap(self.env.reset)(sub), rng

    def reset(self, keys: jax.Array) -> State:
        self._check_keys(keys)
        first, rng = self._fresh(keys)
        b = keys.shape[0]
        info = {"rng": rng, "steps": jnp.zeros((b,), jnp.int32),
                "truncation": jnp.zeros((b,), jnp.float32), "final_obs": first.obs,
                "agent_reward": first.info["agent_reward"]}
        return first.replace(info=info)

    def step(self, state: State, actions: jax.Array) -> State:
        want = (state.reward.shape[0], self.num_agents, self.dim)
        if tuple(actions.shape) != want:
            raise ValueError(f"actions of shape {tuple(actions.shape)} are invalid; expected "
                             f"{want} (num_envs, num_agents, dim)")
        info = state.info
        inner = state.replace(info={"agent_reward": info["agent_reward"]})
        nxt = jax.vmap(self.env.step)(inner, actions)
        steps = info["steps"] + 1
        terminated = nxt.done > 0
        timeout = steps >= self.episode_length
        done = terminated | timeout

        def with_reset(args):
            pipeline_state, obs, rng = args
            fresh, new_rng = self._fresh(rng)
            return (_where(done, fresh.pipeline_state, pipeline_state),
                    _where(done, fresh.obs, obs), _where(done, new_rng, rng))

        current = (nxt.pipeline_state, nxt.obs, info["rng"])
        pipeline_state, obs, rng = jax.lax.cond(jnp.any(done), with_reset, lambda a: a, current)
        new_info = {"rng": rng, "steps": jnp.where(done, 0, steps).astype(jnp.int32),
                    "truncation": (timeout & ~terminated).astype(jnp.float32),
                    "final_obs": nxt.obs, "agent_reward": nxt.info["agent_reward"]}
        return nxt.replace(pipeline_state=pipeline_state, obs=obs,
                           done=done.astype(jnp.float32), info=new_info)


class Rollout(NamedTuple):
    """A fixed-length trajectory of ONE env (add leading axes with vmap).

    worlds  world pytree stacked over T + 1 states (the initial one first)
    reward  (T,) team reward of each step;  done (T,) the task's termination flag per step
    alive   (T,) 1.0 up to and including the first terminating step, 0.0 after it
    metrics dict of (T,) per-step task metrics
    """

    worlds: object
    reward: jax.Array
    done: jax.Array
    alive: jax.Array
    metrics: dict

    def episode_worlds(self):
        """The worlds up to and including the first termination (every world if none): the
        states a viewer of the episode should see, without the steps simulated after it."""
        count = int(np.sum(np.asarray(self.alive))) + 1
        return jax.tree.map(lambda w: w[:count], self.worlds)


def rollout(env: Env, policy: Callable[[object, jax.Array], jax.Array], key: jax.Array,
            num_steps: int = 300) -> Rollout:
    """Reset ``env`` with ``key`` and step it ``num_steps`` times under ``policy``, no reset.

    ``policy(obs, key) -> action (N, n)`` acts on one env's :class:`Obs`. Pure and jit-able
    (``num_steps`` static); vmap over keys for several episodes. Steps after a termination are
    still simulated; ``alive`` masks them out.
    """
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ConfigError(f"invalid config: num_steps={num_steps!r}; allowed: an integer >= 1")
    key, reset_key = jax.random.split(key)
    first = env.reset(reset_key)

    def body(carry, step_key):
        state, ended = carry
        state = env.step(state, policy(state.obs, step_key))
        alive = 1.0 - ended
        ended = jnp.maximum(ended, state.done)
        return (state, ended), (state.pipeline_state, state.reward, state.done, alive,
                                state.metrics)

    keys = jax.random.split(key, num_steps)
    _, (worlds, reward, done, alive, metrics) = jax.lax.scan(
        body, (first, jnp.zeros((), jnp.float32)), keys)
    worlds = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first.pipeline_state,
                          worlds)
    return Rollout(worlds=worlds, reward=reward, done=done, alive=alive, metrics=metrics)
