"""HEPN / EPN / HPN: O(n)- and permutation-equivariance, robustness, shapes, transfer across N.

Observations are built directly as ``Obs`` (random x, h, adj), independent of the envs. Params
depend only on M (vector columns) and D (scalars), so one init per method serves every n and N;
each check vmaps over a batch of graphs and transforms so one compile covers it.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hepn_jax.envs.base import Obs
from hepn_jax.nets.api import Policy
from hepn_jax.nets.egn import EGNLayer
from hepn_jax.nets.hepn import EPN, HEPN, HEPNConfig, build
from hepn_jax.nets.hpn import HPNConfig

M, D, TOL = 2, 3, 1e-4
METHODS = ("hepn", "epn", "hpn")


def random_obs(key, num_agents: int, dim: int, p_edge: float = 0.35, isolated: int = 1) -> Obs:
    """Random structured obs of one env; the first ``isolated`` agents have no neighbours."""
    kx, kh, ka = jax.random.split(key, 3)
    x = jax.random.normal(kx, (num_agents, dim, M))
    h = jax.random.normal(kh, (num_agents, D))
    upper = jnp.triu((jax.random.uniform(ka, (num_agents, num_agents)) < p_edge).astype(jnp.float32), 1)
    adj = upper + upper.T
    keep = (jnp.arange(num_agents) >= isolated).astype(jnp.float32)
    adj = adj * keep[:, None] * keep[None, :]
    return Obs(x=x, h=h, adj=adj, flat_vec=x[:, None, :, 0], flat_scalar=h,
               state_vec=x[:, :, 0], state_scalar=h.reshape(-1))


def batch_obs(key, batch: int, num_agents: int, dim: int, **kw) -> Obs:
    return jax.vmap(lambda k: random_obs(k, num_agents, dim, **kw))(jax.random.split(key, batch))


def random_orthogonal(key, dim: int, det: float) -> jax.Array:
    q, r = jnp.linalg.qr(jax.random.normal(key, (dim, dim)))
    q = q * jnp.sign(jnp.diag(r))[None, :]
    flip = jnp.where(jnp.linalg.det(q) * det < 0, -1.0, 1.0)
    return q.at[:, 0].multiply(flip)


def orthogonal_batch(key, batch: int, dim: int) -> jax.Array:
    dets = jnp.where(jnp.arange(batch) % 2 == 0, 1.0, -1.0)
    return jax.vmap(lambda k, d: random_orthogonal(k, dim, d))(jax.random.split(key, batch), dets)


@functools.lru_cache(maxsize=None)
def module(method: str, **config):
    return build(method, **config)


@functools.lru_cache(maxsize=None)
def params(method: str, dim: int = 2):
    """HEPN / EPN params depend on M and D only; HPN's also on n (raw coordinates enter MLPs)."""
    return jax.jit(module(method).init)(jax.random.PRNGKey(0), random_obs(jax.random.PRNGKey(1), 6, dim))


@functools.lru_cache(maxsize=None)
def batched_apply(method: str):
    return jax.jit(jax.vmap(module(method).apply, in_axes=(None, 0)))


def rel_err(a, b):
    return jnp.linalg.norm((a - b).reshape(a.shape[0], -1), axis=-1) / (
        jnp.linalg.norm(b.reshape(b.shape[0], -1), axis=-1) + 1e-12)


# --------------------------------------------------------------------------- O(n) equivariance
@pytest.mark.parametrize("dim,num_agents", [(2, 7), (3, 12)])
@pytest.mark.parametrize("method", METHODS)
def test_orthogonal_equivariance(method, dim, num_agents):
    obs = batch_obs(jax.random.PRNGKey(dim * 100 + num_agents), 8, num_agents, dim)
    q = orthogonal_batch(jax.random.PRNGKey(7), 8, dim)
    apply = batched_apply(method)
    a, aux = apply(params(method, dim if method == "hpn" else 2), obs)
    a_q, aux_q = apply(params(method, dim if method == "hpn" else 2), jax.vmap(Obs.transform)(obs, q))
    err = rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a))
    assert np.all(np.isfinite(np.asarray(a))) and float(jnp.min(jnp.linalg.norm(a, axis=(1, 2)))) > 0
    if method == "hpn":                       # the ablation without equivariance: must fail
        assert float(jnp.min(err)) > 100 * TOL
        return
    assert float(jnp.max(err)) < TOL, err
    if method == "hepn":
        np.testing.assert_allclose(aux_q["P"], aux["P"], atol=1e-5)
        np.testing.assert_allclose(aux_q["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)


def test_log_prob_invariance_through_policy():
    dim, num_agents, batch = 3, 9, 6
    obs = batch_obs(jax.random.PRNGKey(3), batch, num_agents, dim)
    q = orthogonal_batch(jax.random.PRNGKey(4), batch, dim)
    for method in ("hepn", "epn"):
        policy = Policy(method, module(method))
        pp = {"net": params(method), "log_std": jnp.asarray(-0.3)}
        keys = jax.random.split(jax.random.PRNGKey(5), batch)
        act, logp, extras = jax.vmap(policy.sample, in_axes=(None, 0, 0))(pp, obs, keys)
        logp_q, _, _ = jax.vmap(policy.evaluate, in_axes=(None, 0, 0, None))(
            pp, jax.vmap(Obs.transform)(obs, q), jnp.einsum("bij,bnj->bni", q, act), extras)
        np.testing.assert_allclose(logp_q, logp, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("mixing,out_channels", [("scalar", None), ("matrix", 3)])
def test_egn_layer_weighted_graph_equivariance(mixing, out_channels):
    """One EGN layer with a weighted adjacency (as on the high-level graph), both mixings."""
    layer = EGNLayer(width=16, edge_width=8, message_width=12, coord_hidden=6, mixing=mixing,
                     out_channels=out_channels)
    obs = random_obs(jax.random.PRNGKey(11), 8, 3)
    adj = obs.adj * jax.random.uniform(jax.random.PRNGKey(12), obs.adj.shape)
    h = jax.random.normal(jax.random.PRNGKey(13), (8, 16))
    variables = jax.jit(layer.init)(jax.random.PRNGKey(14), obs.x, h, adj)
    q = random_orthogonal(jax.random.PRNGKey(15), 3, -1.0)
    apply = jax.jit(layer.apply)
    x1, h1 = apply(variables, obs.x, h, adj)
    x2, h2 = apply(variables, jnp.einsum("ab,nbm->nam", q, obs.x), h, adj)
    assert x1.shape == (8, 3, out_channels or M)
    np.testing.assert_allclose(x2, jnp.einsum("ab,nbm->nam", q, x1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(h2, h1, rtol=1e-5, atol=1e-5)
    # agent 0 is isolated: its x update is x_0 phi_x(h_0) alone, independent of every other agent
    x3, _ = apply(variables, obs.x.at[1:].multiply(2.0), h, adj)
    np.testing.assert_allclose(x3[0], x1[0], rtol=1e-6)


# --------------------------------------------------------------------------- permutations
@pytest.mark.parametrize("method", METHODS)
def test_permutation_equivariance(method):
    num_agents, batch = 11, 6
    obs = batch_obs(jax.random.PRNGKey(21), batch, num_agents, 2)
    perms = jax.vmap(lambda k: jax.random.permutation(k, num_agents))(
        jax.random.split(jax.random.PRNGKey(22), batch))

    def permute(o: Obs, pi):
        return o.replace(x=o.x[pi], h=o.h[pi], adj=o.adj[pi][:, pi])

    apply = batched_apply(method)
    a, aux = apply(params(method), obs)
    a_p, aux_p = apply(params(method), jax.vmap(permute)(obs, perms))
    take = jax.vmap(lambda v, pi: v[pi])
    np.testing.assert_allclose(a_p, take(a, perms), rtol=1e-4, atol=1e-5)
    if method != "epn":
        np.testing.assert_allclose(aux_p["P"], take(aux["P"], perms), atol=1e-5)
        np.testing.assert_allclose(aux_p["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- robustness
def _loss(method):
    apply = module(method).apply

    def loss(p, obs):
        mean, aux = apply(p, obs)
        return jnp.mean(jnp.square(mean)) + 0.1 * aux.get("partition_loss", 0.0)

    return jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1)), in_axes=(None, 0)))


@pytest.mark.parametrize("method", METHODS)
def test_gradients_finite_isolated_coincident_zero(method):
    num_agents = 6
    rnd = batch_obs(jax.random.PRNGKey(31), 4, num_agents, 2)
    isolated = rnd.replace(adj=jnp.zeros_like(rnd.adj))
    same = rnd.replace(x=jnp.broadcast_to(rnd.x[:, :1], rnd.x.shape),
                       h=jnp.broadcast_to(rnd.h[:, :1], rnd.h.shape),
                       adj=jnp.ones_like(rnd.adj) - jnp.eye(num_agents))
    zero = rnd.replace(x=jnp.zeros_like(rnd.x), h=jnp.zeros_like(rnd.h))
    obs = jax.tree.map(lambda *v: jnp.concatenate(v), rnd, isolated, same, zero)
    g_params, g_obs = _loss(method)(params(method), obs)
    for leaf in jax.tree.leaves((g_params, g_obs.x, g_obs.h)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(sum(jnp.sum(jnp.abs(v)) for v in jax.tree.leaves(g_params))) > 0


@pytest.mark.parametrize("method", METHODS)
def test_shapes_and_no_nan_over_agent_counts(method):
    for num_agents in (2, 5, 10, 30, 100):
        config = {"num_clusters": 1} if num_agents == 2 and method != "epn" else {}
        net = module(method, **config)
        obs = batch_obs(jax.random.PRNGKey(num_agents), 2, num_agents, 2, p_edge=0.5)
        obs = obs.replace(x=obs.x.at[1].set(0.0))          # graph 1: every vector zero
        mean, aux = jax.jit(jax.vmap(net.apply, in_axes=(None, 0)))(params(method), obs)
        assert mean.shape == (2, num_agents, 2)
        assert np.all(np.isfinite(np.asarray(mean)))
        if method != "epn":
            k = config.get("num_clusters", 3)
            assert aux["P"].shape == (2, num_agents, k) and aux["adj_high"].shape == (2, k, k)
            np.testing.assert_allclose(jnp.sum(aux["P"], -1), 1.0, rtol=1e-5)
            assert np.all(np.isfinite(np.asarray(aux["partition_loss"])))


def test_params_trained_at_10_apply_at_30():
    net = module("hepn")
    train = batch_obs(jax.random.PRNGKey(41), 8, 10, 2)
    p = params("hepn")
    opt = optax.adam(1e-2)
    state = opt.init(p)

    @jax.jit
    def step(p, state):
        def loss(p):
            mean, aux = jax.vmap(net.apply, in_axes=(None, 0))(p, train)
            target = -jnp.mean(train.x, axis=-1)            # move towards the origin
            return jnp.mean(jnp.square(mean - target)) + 0.1 * jnp.mean(aux["partition_loss"])
        value, g = jax.value_and_grad(loss)(p)
        updates, state = opt.update(g, state)
        return optax.apply_updates(p, updates), state, value

    losses = []
    for _ in range(5):
        p, state, value = step(p, state)
        losses.append(float(value))
    assert losses[-1] < losses[0]
    big = batch_obs(jax.random.PRNGKey(42), 2, 30, 2)
    q = orthogonal_batch(jax.random.PRNGKey(43), 2, 2)
    apply = batched_apply("hepn")
    a, _ = apply(p, big)
    a_q, _ = apply(p, jax.vmap(Obs.transform)(big, q))
    assert a.shape == (2, 30, 2) and np.all(np.isfinite(np.asarray(a)))
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < TOL


# --------------------------------------------------------------------------- configuration
def test_invalid_config_raises_before_compile():
    with pytest.raises(ValueError, match="num_clusters"):
        jax.jit(module("hepn", num_clusters=5).init)(jax.random.PRNGKey(0), random_obs(jax.random.PRNGKey(0), 5, 2))
    with pytest.raises(ValueError, match="num_clusters"):
        jax.jit(module("hpn", num_clusters=4).init)(jax.random.PRNGKey(0), random_obs(jax.random.PRNGKey(0), 4, 2))
    with pytest.raises(ValueError, match="pooling"):
        build("hepn", pooling="max")
    with pytest.raises(ValueError, match="activation"):
        build("hpn", activation="swish")
    with pytest.raises(ValueError, match="mixing"):
        HEPNConfig(mixing="full").validate()
    with pytest.raises(ValueError, match="method"):
        build("egnn")
    assert EPN().config.hierarchical is False and isinstance(build("epn"), HEPN)
    assert isinstance(HPNConfig().validate(), HPNConfig)


def test_options_sum_pooling_matrix_mixing_equivariant():
    net = HEPN(HEPNConfig(pooling="sum", mixing="matrix", coord_hidden=8, x_scale=0.5,
                          log_invariants=False, remat_edges=False, high_layers=2).validate())
    obs = batch_obs(jax.random.PRNGKey(51), 4, 8, 3)
    q = orthogonal_batch(jax.random.PRNGKey(52), 4, 3)
    variables = jax.jit(net.init)(jax.random.PRNGKey(53), jax.tree.map(lambda v: v[0], obs))
    apply = jax.jit(jax.vmap(net.apply, in_axes=(None, 0)))
    a, aux = apply(variables, obs)
    a_q, aux_q = apply(variables, jax.vmap(Obs.transform)(obs, q))
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < TOL
    np.testing.assert_allclose(aux_q["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)
