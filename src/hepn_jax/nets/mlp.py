"""The MAPPO MLP actor: one shared MLP applied to each agent's flat observation.

Follows the on-policy reference implementation (marlbenchmark/on-policy, ``MLPBase`` and
``DiagGaussian``): LayerNorm on the input, ``layers`` blocks of [Dense(hidden), ReLU, LayerNorm],
then a Dense read-out of the action mean. Weights are orthogonal (gain sqrt(2) for the ReLU
blocks, 0.01 for the action read-out as in the reference Gaussian head), biases zero. Parameters
are shared by all agents (one MLP applied row-wise), so the module is permutation-equivariant over
agents but, acting on raw world-frame coordinates, not rotation-equivariant.

The LayerNorms are flax's, differentiated by plain autodiff (a hand-written LayerNorm VJP with
saved forward values measured 1.1x or less on the whole MAPPO update: docs/benchmarks.md).

``pair_term="radial"`` adds, to the MLP's mean, a term along each neighbour's direction:
sum_j w(|r_j|) r_j / |r_j| over the k nearest valid neighbours' relative positions r_j, with w a
small MLP of the (transformed) distance, the form of the EGN layer's coordinate update. A plain
MLP cannot fit the push-off from close neighbours that avoids collisions on Collection, fed the
neighbours as flat coordinates (docs/hepn.md, "Collection's push-off"); ``"none"`` (the network
default) is the reference MLP. The trainer turns the term on for Collection unless the config
sets it (``train.config.TASK_NET_DEFAULTS``).

The flat observation's length depends on the neighbour table size k = min(N - 1, 10), so an MLP
trained at one N applies at another only when k is the same (N >= 11 everywhere).
"""
from __future__ import annotations

import math
from typing import Callable

import flax.linen as nn
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.envs.geometry import safe_norm
from hepn_jax.nets.init import orthogonal

ACTIVATIONS: dict[str, Callable] = {"relu": nn.relu, "tanh": jnp.tanh, "silu": nn.silu}

# Orthogonal-init gains of the reference code: calculate_gain('relu') for hidden layers, 0.01
# for the Gaussian mean read-out, 1 for the critic's value read-out.
HIDDEN_GAIN = math.sqrt(2.0)
ACTION_GAIN = 0.01


def dense(features: int, gain: float, name: str | None = None) -> nn.Dense:
    """Dense layer with orthogonal kernel (given gain) and zero bias."""
    return nn.Dense(features, kernel_init=orthogonal(gain),
                    bias_init=nn.initializers.zeros, name=name)


class MLPCore(nn.Module):
    """Row-wise MLP: LayerNorm(input) -> [Dense, act, LayerNorm] x layers -> Dense(out).

    Acts on the last axis, so any leading axes (agents, envs) share the parameters.
    """

    out: int
    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    out_gain: float = ACTION_GAIN
    input_norm: bool = True

    @nn.compact
    def __call__(self, z):
        act = ACTIVATIONS[self.activation]
        if self.input_norm:
            z = nn.LayerNorm(name="input_norm")(z)
        for i in range(self.layers):
            z = dense(self.hidden, HIDDEN_GAIN, name=f"dense_{i}")(z)
            z = nn.LayerNorm(name=f"norm_{i}")(act(z))
        return dense(self.out, self.out_gain, name="out")(z)


PAIR_TERMS = ("none", "radial")


class RadialPairs(nn.Module):
    """sum_j w(|r_j|) r_j / |r_j| for relative positions r (..., k, n) and valid flags (..., k):
    one weight per neighbour from its distance alone, so the term rotates with the world.

    w is [Dense(hidden), tanh] x 2 -> Dense(1) on the distance, flax's default (LeCun) kernels,
    so the first layer's slopes vary across units (no LayerNorm: on a one-number input it would
    divide the distance out), and a zero read-out, so the term starts at exactly 0.
    """

    hidden: int = 32

    @nn.compact
    def __call__(self, rel, valid):
        dist = safe_norm(rel, keepdims=True)
        z = jnp.tanh(nn.Dense(self.hidden, name="dense_0")(dist))
        z = jnp.tanh(nn.Dense(self.hidden, name="dense_1")(z))
        w = nn.Dense(1, kernel_init=nn.initializers.zeros, name="out")(z)
        return jnp.sum(w * valid[..., None] * rel / jnp.maximum(dist, 1e-6), axis=-2)


class MLPActor(nn.Module):
    """MAPPO actor on ``obs.flat`` (N, F) -> mean (N, n); no auxiliary losses."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    pair_term: str = "none"          # PAIR_TERMS (module docstring)

    @nn.compact
    def __call__(self, obs: Obs):
        n = obs.flat_vec.shape[-1]
        mean = MLPCore(out=n, hidden=self.hidden, layers=self.layers, activation=self.activation,
                       name="mlp")(obs.flat)
        if self.pair_term == "radial":
            mean = mean + RadialPairs(name="pairs")(*obs.neighbours())
        return mean, {}
