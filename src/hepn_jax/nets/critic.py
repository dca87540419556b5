"""The centralised MAPPO critic shared by every method: an MLP over the global state.

``V(s)`` is evaluated once per env (the team reward makes one value per env sufficient), on
``obs.state`` = concatenated world-frame state vectors and state scalars. Architecture as the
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
from hepn_jax.nets.mlp import core


class CriticNet(nn.Module):
    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    fast_backward: bool = True            # same function, faster gradient (nets.mlp)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        v = core(out=1, hidden=self.hidden, layers=self.layers, activation=self.activation,
                 out_gain=1.0, fast_backward=self.fast_backward, name="mlp")(obs.state)
        return v[..., 0]


@dataclasses.dataclass(frozen=True)
class Critic:
    """``init(key, obs) -> params``; ``apply(params, obs) -> scalar`` for ONE env (vmap for more)."""

    module: CriticNet

    def init(self, key: jax.Array, obs: Obs) -> Any:
        return self.module.init(key, obs)

    def apply(self, params: Any, obs: Obs) -> jax.Array:
        return jnp.asarray(self.module.apply(params, obs), jnp.float32)
