"""Node Feature Cluster and Node Feature Remap (paper Eq. 6-9, 14-15) with soft assignments.

Shared by HEPN (equivariant features) and HPN (plain features): every function is linear in the
features with weights from P, so it commutes with any orthogonal map acting on the vector axis
and with any permutation of the agents.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from hepn_jax.errors import ConfigError

POOLINGS = ("mean", "sum")


def check_clusters(num_clusters: int, num_agents: int) -> None:
    """K must satisfy 1 <= K < N (the paper's high-level system is strictly smaller)."""
    if not isinstance(num_clusters, int) or not 1 <= num_clusters < num_agents:
        raise ConfigError(f"invalid config: num_clusters={num_clusters!r}; allowed: an integer "
                         f"1 <= num_clusters < num_agents = {num_agents}")


def pooling_weights(p: jax.Array, pooling: str, eps: float = 1e-6) -> jax.Array:
    """(N, K) weights of the high-level nodes: P itself ('sum', Eq. 7-8 as written) or P with
    each column divided by its mass ('mean', default: a cluster node sits at its centroid)."""
    if pooling == "sum":
        return p
    if pooling == "mean":
        return p / jnp.maximum(jnp.sum(p, axis=0, keepdims=True), eps)
    raise ConfigError(f"invalid config: pooling={pooling!r}; allowed: {' | '.join(POOLINGS)}")


def coarsen(p: jax.Array, h: jax.Array, adj: jax.Array, x: jax.Array | None = None,
            pooling: str = "mean"):
    """High-level system: (x_high (K, n, M) or None, h_high (K, D), A_high = P^T A P (K, K))."""
    w = pooling_weights(p, pooling)
    h_high = w.T @ h
    x_high = None if x is None else jnp.einsum("ik,iam->kam", w, x)
    adj_high = p.T @ (adj.astype(p.dtype) @ p)
    return x_high, h_high, adj_high


def remap(p: jax.Array, feats: jax.Array) -> jax.Array:
    """Eq. 14-15: feature_i,map = sum_k p_ik feature_k, for any trailing feature shape."""
    return jnp.tensordot(p, feats, axes=1)


def neighbour_offset(x: jax.Array, adj: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x_i - mean_{j in N(i)} x_j, for x of shape (N, ...); 0 for an agent without neighbours."""
    adj = adj.astype(x.dtype)
    deg = jnp.sum(adj, axis=-1)
    flat = x.reshape(x.shape[0], -1)
    off = (flat * deg[:, None] - adj @ flat) / jnp.maximum(deg, eps)[:, None]
    return off.reshape(x.shape)
