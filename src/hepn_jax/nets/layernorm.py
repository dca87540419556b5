"""LayerNorm with a hand-written backward pass, for the MLP-based networks' speed on XLA:CPU.

:class:`LayerNorm` has flax's ``nn.LayerNorm`` parameters (``scale``, ``bias``) and forward
pass, operation for operation (epsilon 1e-6, variance as E[x^2] - E[x]^2 clipped at 0,
``(x - mean) * (rsqrt(var + eps) * scale) + bias``), so a network's outputs are bit-identical
to flax's. Its derivative is the closed form, one row-wise expression:

    xhat = (x - mean) * r,   r = rsqrt(var + eps),   g = dy * scale
    dx = r * (g - mean(g) - xhat * mean(g * xhat)),   dscale = sum(dy * xhat),   dbias = sum(dy)

where autodiff differentiates the mean, the variance and the rsqrt one by one. It is exact, so
it agrees with autodiff to float32 rounding (tests/test_baselines.py). The parameter
cotangents are sums over the leading axes, cheap under ``vmap`` too (a custom VJP batched over
envs adds one (batch, width) array per parameter before summing it).

Alone it is 1.05-1.09x on the MAPPO MLP actor's fwd+bwd; with the MLP saved under
``jax.checkpoint(policy=everything_saveable)`` (:func:`hepn_jax.nets.mlp.core`) 1.44x
(32,000 agents, N = 10 Rendezvous flat observations, 2-core CPU, 2026-12).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

EPSILON = 1e-6          # flax's default


def _stats(x: jax.Array):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, axis=-1, keepdims=True) - mean * mean, 0.0)
    return mean, jax.lax.rsqrt(var + EPSILON)


@jax.custom_vjp
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """Normalise the last axis of ``x``, then scale and shift (flax's order of operations)."""
    return _forward(x, scale, bias)[0]


def _forward(x, scale, bias):
    mean, r = _stats(x)
    return (x - mean) * (r * scale) + bias, (x, mean, r, scale)


def _backward(res, dy):
    x, mean, r, scale = res
    xhat = (x - mean) * r
    g = dy * scale
    dx = r * (g - jnp.mean(g, axis=-1, keepdims=True)
              - xhat * jnp.mean(g * xhat, axis=-1, keepdims=True))
    lead = tuple(range(dy.ndim - 1))
    return dx, jnp.sum(dy * xhat, axis=lead), jnp.sum(dy, axis=lead)


layer_norm.defvjp(_forward, _backward)


class LayerNorm(nn.Module):
    """Drop-in for ``flax.linen.LayerNorm()`` (defaults only): same parameters, same outputs."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        width = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (width,))
        bias = self.param("bias", nn.initializers.zeros, (width,))
        return layer_norm(x, scale, bias)
