"""The soft partition loss (paper Eq. 10-11) against a brute-force hard-partition computation."""
from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.nets.partition import edge_weights, partition_loss

loss_fn = jax.jit(partition_loss)


def brute_force(labels, h, adj, num_clusters):
    """Eq. 10-11 literally, with Python loops over the hard partition (0/0 := 0)."""
    n = len(labels)
    h = np.asarray(h, np.float64)
    adj = np.asarray(adj, np.float64)
    w = np.zeros((n, n))
    for i, j in itertools.product(range(n), range(n)):
        if i != j and adj[i, j] != 0:
            cos = h[i] @ h[j] / (np.linalg.norm(h[i]) * np.linalg.norm(h[j]))
            w[i, j] = (cos + 1.0) * adj[i, j]
    vol_g = sum(w[i, j] for i in range(n) for j in range(n) if i != j)
    loss = 0.0
    for c in range(num_clusters):
        inside = [i for i in range(n) if labels[i] == c]
        outside = [j for j in range(n) if labels[j] != c]
        vol = sum(w[i, j] for i in inside for j in inside if i != j)
        edges = sum(adj[i, j] for i in inside for j in inside if i != j)
        cut = sum(w[i, j] for i in inside for j in outside)
        if edges > 0:
            loss -= vol / edges
        if cut > 0:
            loss -= cut / vol_g * math.log2((vol + cut) / vol_g)
    return loss


def random_graph(seed, n, p_edge=0.45):
    rng = np.random.default_rng(seed)
    upper = np.triu(rng.random((n, n)) < p_edge, 1).astype(np.float32)
    adj = upper + upper.T
    adj[0, :] = adj[:, 0] = 0.0                                   # an isolated agent
    return rng.normal(size=(n, 5)).astype(np.float32), adj


@pytest.mark.parametrize("seed", range(4))
def test_one_hot_matches_brute_force(seed):
    n, k = 9, 3 + seed % 2
    h, adj = random_graph(seed, n)
    labels = np.random.default_rng(100 + seed).integers(0, k, n)
    if seed == 3:
        labels = np.where(labels == k - 1, 0, labels)             # cluster k-1 left empty
    p = np.eye(k, dtype=np.float32)[labels]
    want = brute_force(labels, h, adj, k)
    got = float(loss_fn(jnp.asarray(p), jnp.asarray(h), jnp.asarray(adj)))
    assert want != 0.0
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)


def test_loss_separates_good_and_bad_partitions():
    """Two dense communities joined by one edge: the community split beats a mixed split."""
    n = 8
    adj = np.zeros((n, n), np.float32)
    for block in (range(0, 4), range(4, 8)):
        for i in block:
            for j in block:
                adj[i, j] = float(i != j)
    adj[3, 4] = adj[4, 3] = 1.0
    h = np.concatenate([np.tile([1.0, 0.0], (4, 1)), np.tile([0.0, 1.0], (4, 1))]).astype(np.float32)
    good = np.eye(2, dtype=np.float32)[[0, 0, 0, 0, 1, 1, 1, 1]]
    bad = np.eye(2, dtype=np.float32)[[0, 1, 0, 1, 0, 1, 0, 1]]
    assert float(loss_fn(good, h, adj)) < float(loss_fn(bad, h, adj))


def test_soft_loss_permutation_invariant_and_grads_finite():
    n, k = 10, 3
    h, adj = random_graph(7, n)
    logits = np.random.default_rng(8).normal(size=(n, k)).astype(np.float32)
    p = jax.nn.softmax(jnp.asarray(logits), axis=-1)
    pi = np.random.default_rng(9).permutation(n)
    base = float(loss_fn(p, h, adj))
    np.testing.assert_allclose(float(loss_fn(p[pi], h[pi], adj[pi][:, pi])), base, rtol=1e-5)

    grad = jax.jit(jax.grad(lambda lg, hh, a: partition_loss(jax.nn.softmax(lg, -1), hh, a), (0, 1)))
    cases = {
        "random": (logits, h, adj),
        "isolated": (logits, h, np.zeros_like(adj)),
        "identical": (logits, np.tile(h[:1], (n, 1)), adj),
        "zero_features": (logits, np.zeros_like(h), adj),
        "uniform_p": (np.zeros_like(logits), h, adj),
    }
    for name, (lg, hh, a) in cases.items():
        g_logits, g_h = grad(jnp.asarray(lg), jnp.asarray(hh), jnp.asarray(a))
        assert np.all(np.isfinite(np.asarray(g_logits))) and np.all(np.isfinite(np.asarray(g_h))), name
        assert np.isfinite(float(loss_fn(jax.nn.softmax(jnp.asarray(lg), -1), hh, a))), name
    g_logits, _ = grad(jnp.asarray(logits), jnp.asarray(h), jnp.asarray(adj))
    assert float(jnp.sum(jnp.abs(g_logits))) > 0


def test_edge_weights_eq10():
    h, adj = random_graph(3, 6)
    w = np.asarray(edge_weights(jnp.asarray(h), jnp.asarray(adj)))
    assert np.all(w[adj == 0] == 0) and np.all(np.diag(w) == 0)
    i, j = np.argwhere(adj > 0)[0]
    cos = h[i] @ h[j] / (np.linalg.norm(h[i]) * np.linalg.norm(h[j]))
    np.testing.assert_allclose(w[i, j], cos + 1.0, rtol=1e-5)
    assert np.all((w >= 0) & (w <= 2.0 + 1e-6))
