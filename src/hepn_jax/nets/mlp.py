"""The MAPPO MLP actor: one shared MLP applied to each agent's flat observation.

Follows the on-policy reference implementation (marlbenchmark/on-policy, ``MLPBase`` and
``DiagGaussian``): LayerNorm on the input, ``layers`` blocks of [Dense(hidden), ReLU, LayerNorm],
then a Dense read-out of the action mean. Weights are orthogonal (gain sqrt(2) for the ReLU
blocks, 0.01 for the action read-out as in the reference Gaussian head), biases zero. Parameters
are shared by all agents (one MLP applied row-wise), so the module is permutation-equivariant over
agents but, acting on raw world-frame coordinates, not rotation-equivariant.

``fast_backward=True`` (default) changes how the gradient is computed, not the function: the
LayerNorms are :class:`hepn_jax.nets.layernorm.LayerNorm` (flax's forward, bit for bit, with a
hand-written backward pass) and :func:`core` builds the MLP under
``jax.checkpoint(policy=everything_saveable)``, which saves every forward value for the backward
pass instead of letting it recompute some. Together: the actor's fwd+bwd 1.44x faster on CPU
(32,000 agents, 2026-12), MAPPO training 1.08x for the MLP and 1.17x for ESP (interleaved A/B,
``experiments/results/bench_train.md``); gradients agree with plain autodiff to float32 rounding.
``fast_backward=False`` is flax's LayerNorm under plain autodiff.

The flat observation's length depends on the neighbour table size k = min(N - 1, 10), so an MLP
trained at one N applies at another only when k is the same (N >= 11 everywhere).
"""
from __future__ import annotations

import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets.init import orthogonal
from hepn_jax.nets.layernorm import LayerNorm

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
    fast_backward: bool = True

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        norm = layer_norm_class(self.fast_backward)
        if self.input_norm:
            z = norm(name="input_norm")(z)
        for i in range(self.layers):
            z = dense(self.hidden, HIDDEN_GAIN, name=f"dense_{i}")(z)
            z = norm(name=f"norm_{i}")(act(z))
        return dense(self.out, self.out_gain, name="out")(z)


def layer_norm_class(fast_backward: bool):
    """:class:`~hepn_jax.nets.layernorm.LayerNorm` or flax's (the same function)."""
    return LayerNorm if fast_backward else nn.LayerNorm


# MLPCore with every forward value saved for the backward pass (same parameters and names).
_SAVED_CORE = nn.remat(MLPCore, policy=jax.checkpoint_policies.everything_saveable)


def core(*, fast_backward: bool = True, **fields) -> MLPCore:
    """An :class:`MLPCore`; with ``fast_backward`` it runs under ``jax.checkpoint`` with the
    ``everything_saveable`` policy and uses the hand-written LayerNorm backward (module doc)."""
    cls = _SAVED_CORE if fast_backward else MLPCore
    return cls(fast_backward=fast_backward, **fields)


class MLPActor(nn.Module):
    """MAPPO actor on ``obs.flat`` (N, F) -> mean (N, n); no auxiliary losses."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    fast_backward: bool = True

    @nn.compact
    def __call__(self, obs: Obs):
        n = obs.flat_vec.shape[-1]
        mean = core(out=n, hidden=self.hidden, layers=self.layers, activation=self.activation,
                    fast_backward=self.fast_backward, name="mlp")(obs.flat)
        return mean, {}
