"""Orthogonal initialisation without LAPACK.

``flax.linen.initializers.orthogonal`` calls LAPACK's QR. Under ``vmap`` (a sweep initialising
several members at once) that becomes a batched QR, which jaxlib's CPU kernel spreads over XLA's
intra-op thread pool and then waits for; two such kernels running at once (actor and critic
initialisers) can occupy every worker and deadlock the process (seen on the 2-core machine: every
thread in futex wait, no CPU use). Here the same distribution (Haar, i.e. QR with the sign of
R's diagonal folded in) comes from classical Gram-Schmidt applied twice, in plain matmuls.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def orthonormal_columns(a: jax.Array) -> jax.Array:
    """Q of the QR decomposition of ``a`` (..., rows, cols), rows >= cols, with R's diagonal > 0."""
    cols = a.shape[-1]

    def body(k, q):
        v = a[..., :, k]
        for _ in range(2):  # "twice is enough" (Giraud et al. 2005): CGS2 is stable
            v = v - jnp.einsum("...ij,...j->...i", q, jnp.einsum("...ij,...i->...j", q, v))
        v = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
        return q.at[..., :, k].set(v)

    return jax.lax.fori_loop(0, cols, body, jnp.zeros_like(a))


def haar_orthogonal(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
    """Matrices of ``shape`` (..., n, n) drawn uniformly from O(n) (Haar measure)."""
    return orthonormal_columns(jax.random.normal(key, shape, dtype))


def orthogonal(scale: float = 1.0):
    """Drop-in for ``nn.initializers.orthogonal(scale)`` on 2-D kernels (in, out)."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) != 2:
            raise ValueError(f"invalid kernel shape {shape}; allowed: 2-D (in, out)")
        rows, cols = shape
        tall = (max(rows, cols), min(rows, cols))
        q = orthonormal_columns(jax.random.normal(key, tall, jnp.float32))
        q = q if rows >= cols else q.T
        return (scale * q).astype(dtype)

    return init
