"""The centralised MAPPO critic shared by every method: an MLP over the global state.

With ``per_agent=False``, ``V(s)`` is evaluated once per env (a team reward needs one value per
env), on ``obs.state`` = concatenated world-frame state vectors and state scalars. With
``per_agent=True`` (per-agent credit, ``TrainConfig.credit="agent"``) the same MLP gives every
agent its own value ``V_i(s, o_i)`` from the global state concatenated with the agent's flat
observation (MAPPO's agent-specific global state), shape (N,). Architecture as the
on-policy reference critic: LayerNorm on the input, ``layers`` x [Dense(hidden), ReLU,
LayerNorm], a scalar Dense read-out with orthogonal gain 1. The spec makes this critic the
default for all methods so comparisons are about the actor; it is not rotation-invariant (ESP's
consistency loss penalises that, the others ignore it).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets.api import scale_obs
from hepn_jax.nets.mlp import MLPCore


class CriticNet(nn.Module):
    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    per_agent: bool = False               # one value per agent from (state, own observation)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        inputs = obs.state
        if self.per_agent:
            flat = obs.flat
            state = jnp.broadcast_to(inputs, flat.shape[:-1] + inputs.shape[-1:])
            inputs = jnp.concatenate([state, flat], axis=-1)
        v = MLPCore(out=1, hidden=self.hidden, layers=self.layers, activation=self.activation,
                    out_gain=1.0, name="mlp")(inputs)
        return v[..., 0]


@dataclasses.dataclass(frozen=True)
class Critic:
    """``init(key, obs) -> params``; ``apply(params, obs) -> value`` for ONE env (vmap for more):
    a scalar, or (N,) with ``per_agent``."""

    module: CriticNet
    obs_scale: float = 1.0          # multiplies the state's vectors (see nets.api.scale_obs)
    obs_transform: str = "linear"   # then "linear" | "log" (nets.api.scale_obs)

    def init(self, key: jax.Array, obs: Obs) -> Any:
        return self.module.init(key, scale_obs(obs, self.obs_scale, self.obs_transform))

    def apply(self, params: Any, obs: Obs) -> jax.Array:
        return jnp.asarray(self.module.apply(params, scale_obs(obs, self.obs_scale, self.obs_transform)), jnp.float32)
