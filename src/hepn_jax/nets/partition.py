"""The soft partition loss of paper Eq. 10-11 (structural-entropy inspired), on ONE graph.

Edge weights (Eq. 10): w_ij = cos_sim(h_i, h_j) + 1 where A_ij != 0 (times A_ij, so a weighted
adjacency scales them), 0 elsewhere and on the diagonal. With the soft membership column p_c of
cluster c (Eq. 11, soft form of the hard partition sums):

    vol(V_c) = p_c^T W p_c     m_c = p_c^T A p_c     g_c = p_c^T W (1 - p_c)     vol(G) = 1^T W 1
    loss = - sum_c vol(V_c) / m_c  -  sum_c (g_c / vol(G)) log2((vol(V_c) + g_c) / vol(G))

All sums run over ordered pairs i != j (so an undirected edge inside V_c counts twice in both
vol(V_c) and m_c, and the ratio is the mean intra-cluster edge weight). ``eps`` is added to every
denominator and inside the log; with a one-hot P and eps -> 0 this is exactly the hard-partition
formula (an empty cluster, or one without internal edges, contributes 0, the 0/0 := 0
convention). Cosine similarity uses norms floored at ``eps`` so identical or all-zero features
give finite values and gradients.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def edge_weights(h: jax.Array, adj: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Eq. 10: (N, N) weights cos_sim(h_i, h_j) + 1 on the edges of ``adj``, 0 on the diagonal."""
    sq = jnp.sum(h * h, axis=-1, keepdims=True)
    unit = h * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))
    cos = unit @ unit.T
    off_diag = 1.0 - jnp.eye(h.shape[0], dtype=h.dtype)
    return (cos + 1.0) * adj.astype(h.dtype) * off_diag


def partition_loss_from_weights(p: jax.Array, w: jax.Array, adj: jax.Array,
                                eps: float = 1e-8) -> jax.Array:
    """Eq. 11 in soft form for memberships ``p`` (N, K), weights ``w`` and adjacency ``adj``."""
    adj = adj.astype(p.dtype) * (1.0 - jnp.eye(p.shape[0], dtype=p.dtype))
    wp = w @ p                                           # (N, K)
    vol_c = jnp.sum(p * wp, axis=0)                      # p_c^T W p_c
    m_c = jnp.sum(p * (adj @ p), axis=0)                 # p_c^T A p_c
    g_c = jnp.sum(p * jnp.sum(w, axis=1, keepdims=True), axis=0) - vol_c   # p_c^T W (1 - p_c)
    vol_g = jnp.sum(w)
    cohesion = jnp.sum(vol_c / (m_c + eps))
    boundary = jnp.sum(g_c / (vol_g + eps) * jnp.log2((vol_c + g_c + eps) / (vol_g + eps)))
    return -cohesion - boundary


def partition_loss(p: jax.Array, h: jax.Array, adj: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Scalar soft partition loss of one graph: memberships p (N, K), features h (N, D), adj (N, N)."""
    return partition_loss_from_weights(p, edge_weights(h, adj, eps), adj, eps)
