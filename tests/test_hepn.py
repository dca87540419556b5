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

from fastjit import fast_jit
from hepn_jax.envs.base import Obs
from hepn_jax.nets.api import Policy
from hepn_jax.nets.egn import FORMS, EGNLayer
from hepn_jax.nets.hepn import EPN, HEPN, HEPNConfig, build
from hepn_jax.nets.hpn import HPNConfig

M, D, TOL = 2, 3, 1e-4
METHODS = ("hepn", "epn", "hpn")


# The input makers are jitted (sizes static): one compile per shape, not one per eager op.
@functools.partial(jax.jit, static_argnames=("num_agents", "dim", "p_edge", "isolated"))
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


@functools.partial(jax.jit, static_argnames=("batch", "num_agents", "dim", "p_edge", "isolated"))
def batch_obs(key, batch: int, num_agents: int, dim: int, p_edge: float = 0.35,
              isolated: int = 1) -> Obs:
    one = lambda k: random_obs(k, num_agents, dim, p_edge, isolated)
    return jax.vmap(one)(jax.random.split(key, batch))


def random_orthogonal(key, dim: int, det: float) -> jax.Array:
    q, r = jnp.linalg.qr(jax.random.normal(key, (dim, dim)))
    q = q * jnp.sign(jnp.diag(r))[None, :]
    flip = jnp.where(jnp.linalg.det(q) * det < 0, -1.0, 1.0)
    return q.at[:, 0].multiply(flip)


@functools.partial(jax.jit, static_argnames=("batch", "dim"))
def orthogonal_batch(key, batch: int, dim: int) -> jax.Array:
    dets = jnp.where(jnp.arange(batch) % 2 == 0, 1.0, -1.0)
    return jax.vmap(lambda k, d: random_orthogonal(k, dim, d))(jax.random.split(key, batch), dets)


@functools.lru_cache(maxsize=None)
def module(method: str, **config):
    return build(method, **config)


@functools.lru_cache(maxsize=None)
def params(method: str, dim: int = 2, **config):
    """Random parameters of every shape ``init`` makes (nonzero biases too: equivariance must hold
    for any parameters). Filled with NumPy from ``eval_shape``: no init compile.
    HEPN / EPN params depend on M and D only; HPN's also on n (raw coordinates enter MLPs)."""
    return random_params(module(method, **config).init, random_obs(jax.random.PRNGKey(1), 6, dim))


def random_params(init, *args, gain: float = 1.0):
    rng = np.random.default_rng(0)

    def fill(s):
        scale = gain * (0.3 if len(s.shape) < 2 else 1.0 / np.sqrt(s.shape[0]))
        return jnp.asarray(rng.normal(size=s.shape) * scale, s.dtype)

    return jax.tree.map(fill, jax.eval_shape(init, jax.random.PRNGKey(0), *args))


@functools.lru_cache(maxsize=None)
def batched_apply(method: str, **config):
    """jit(vmap) of (mean, aux, log pi(action | obs)) through :class:`Policy`, one compile per shape."""
    policy = Policy(method, module(method, **config))

    def run(p, obs, action):
        pp = {"net": p, "log_std": jnp.asarray(-0.3)}
        mean, aux = policy.mean(pp, obs)
        logp, _, _ = policy.evaluate(pp, obs, action, {})
        return mean, aux, logp

    return fast_jit(jax.vmap(run, in_axes=(None, 0, 0)))


def apply_batch(method: str, p, obs: Obs, action=None, **config):
    action = jnp.zeros(obs.x.shape[:-1]) if action is None else action
    return batched_apply(method, **config)(p, obs, action)


def rel_err(a, b):
    return jnp.linalg.norm((a - b).reshape(a.shape[0], -1), axis=-1) / (
        jnp.linalg.norm(b.reshape(b.shape[0], -1), axis=-1) + 1e-12)


# Shared shapes (one compile each per method): (graphs, agents, n).
SHAPE_2D, SHAPE_3D = (8, 10, 2), (8, 7, 3)


# --------------------------------------------------------------------------- O(n) equivariance
@pytest.mark.parametrize("shape", [SHAPE_2D, SHAPE_3D])
@pytest.mark.parametrize("method", METHODS)
def test_orthogonal_equivariance_and_log_prob_invariance(method, shape):
    batch, num_agents, dim = shape
    obs = batch_obs(jax.random.PRNGKey(dim * 100 + num_agents), batch, num_agents, dim)
    q = orthogonal_batch(jax.random.PRNGKey(7), batch, dim)          # det +1 and -1 alternate
    p = params(method, dim if method == "hpn" else 2)
    action = jax.random.normal(jax.random.PRNGKey(8), (batch, num_agents, dim))
    a, aux, logp = apply_batch(method, p, obs, action)
    a_q, aux_q, logp_q = apply_batch(method, p, jax.vmap(Obs.transform)(obs, q),
                                     jnp.einsum("bij,bnj->bni", q, action))
    err = rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a))
    assert np.all(np.isfinite(np.asarray(a))) and float(jnp.min(jnp.linalg.norm(a, axis=(1, 2)))) > 0
    if method == "hpn":                       # the ablation without equivariance: must fail
        assert float(jnp.min(err)) > 100 * TOL, err
        assert float(jnp.max(jnp.abs(logp_q - logp))) > 1e-2
        return
    assert float(jnp.max(err)) < TOL, err
    np.testing.assert_allclose(logp_q, logp, rtol=TOL, atol=1e-4)
    if method == "hepn":
        np.testing.assert_allclose(aux_q["P"], aux["P"], atol=1e-5)
        np.testing.assert_allclose(aux_q["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux_q["adj_high"], aux["adj_high"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("mixing,out_channels", [("scalar", None), ("matrix", 3)])
def test_egn_layer_weighted_graph_equivariance(mixing, out_channels, form):
    """One EGN layer with a weighted adjacency (as on the high-level graph), both mixings."""
    layer = EGNLayer(width=16, edge_width=8, message_width=12, coord_hidden=6, mixing=mixing,
                     out_channels=out_channels, form=form)
    obs = random_obs(jax.random.PRNGKey(11), 8, 3)
    adj = obs.adj * jax.random.uniform(jax.random.PRNGKey(12), obs.adj.shape)
    h = jax.random.normal(jax.random.PRNGKey(13), (8, 16))
    variables = random_params(layer.init, obs.x, h, adj)
    q = random_orthogonal(jax.random.PRNGKey(15), 3, -1.0)
    x_in = jnp.stack([obs.x, jnp.einsum("ab,nbm->nam", q, obs.x), obs.x.at[1:].multiply(2.0)])
    xs, hs = fast_jit(jax.vmap(layer.apply, in_axes=(None, 0, None, None)))(variables, x_in, h, adj)
    assert xs.shape == (3, 8, 3, out_channels or M)
    np.testing.assert_allclose(xs[1], jnp.einsum("ab,nbm->nam", q, xs[0]), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(hs[1], hs[0], rtol=1e-5, atol=1e-5)
    # agent 0 is isolated: its x update is x_0 phi_x(h_0) alone, independent of every other agent
    np.testing.assert_allclose(xs[2, 0], xs[0, 0], rtol=1e-6)
    assert float(jnp.max(jnp.abs(xs[2, 1:] - xs[0, 1:]))) > 1e-3


# --------------------------------------------------------------------------- permutations
@pytest.mark.parametrize("method", METHODS)
def test_permutation_equivariance(method):
    batch, num_agents, dim = SHAPE_2D
    obs = batch_obs(jax.random.PRNGKey(21), batch, num_agents, dim)
    perms = jax.vmap(lambda k: jax.random.permutation(k, num_agents))(
        jax.random.split(jax.random.PRNGKey(22), batch))

    def permute(o: Obs, pi):
        return o.replace(x=o.x[pi], h=o.h[pi], adj=o.adj[pi][:, pi])

    a, aux, _ = apply_batch(method, params(method), obs)
    a_p, aux_p, _ = apply_batch(method, params(method), jax.vmap(permute)(obs, perms))
    take = jax.vmap(lambda v, pi: v[pi])
    assert float(jnp.max(rel_err(a_p, take(a, perms)))) < TOL
    assert float(jnp.max(jnp.abs(a_p - a))) > 1e-3            # the permutation did change things
    if method != "epn":
        np.testing.assert_allclose(aux_p["P"], take(aux["P"], perms), atol=1e-5)
        np.testing.assert_allclose(aux_p["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- robustness
@functools.lru_cache(maxsize=None)
def grad_fn(method):
    apply = module(method).apply

    def loss(p, obs):
        mean, aux = apply(p, obs)
        return jnp.mean(jnp.square(mean)) + 0.1 * aux.get("partition_loss", 0.0)

    return fast_jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1)), in_axes=(None, 0)))


def robustness_batch(key) -> Obs:
    """16 graphs of 10 agents: random, all isolated, all coincident/identical, all-zero features."""
    rnd = batch_obs(key, 4, 10, 2)
    isolated = rnd.replace(adj=jnp.zeros_like(rnd.adj))
    same = rnd.replace(x=jnp.broadcast_to(rnd.x[:, :1], rnd.x.shape),
                       h=jnp.broadcast_to(rnd.h[:, :1], rnd.h.shape),
                       adj=jnp.broadcast_to(1.0 - jnp.eye(10), rnd.adj.shape))
    zero = rnd.replace(x=jnp.zeros_like(rnd.x), h=jnp.zeros_like(rnd.h))
    return jax.tree.map(lambda *v: jnp.concatenate(v), rnd, isolated, same, zero)


@pytest.mark.parametrize("method", METHODS)
def test_gradients_finite_isolated_coincident_zero(method):
    _, (g_params, g_obs) = grad_fn(method)(params(method), robustness_batch(jax.random.PRNGKey(31)))
    for leaf in jax.tree.leaves((g_params, g_obs.x, g_obs.h)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(sum(jnp.sum(jnp.abs(v)) for v in jax.tree.leaves(g_params))) > 0


@pytest.mark.parametrize("method", METHODS)
def test_shapes_and_no_nan_over_agent_counts(method):
    sizes = (2, 5, 10, 30, 100) if method == "hepn" else (2, 100)
    for num_agents in sizes:
        config = {"num_clusters": 1} if num_agents == 2 and method != "epn" else {}
        obs = batch_obs(jax.random.PRNGKey(num_agents), 8, num_agents, 2, p_edge=0.5)
        obs = obs.replace(x=obs.x.at[1].set(0.0))          # graph 1: every vector zero
        mean, aux, logp = apply_batch(method, params(method, 2, **config), obs, **config)
        assert mean.shape == (8, num_agents, 2) and logp.shape == (8, num_agents)
        assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.isfinite(np.asarray(logp)))
        if method != "epn":
            k = config.get("num_clusters", 3)
            assert aux["P"].shape == (8, num_agents, k) and aux["adj_high"].shape == (8, k, k)
            np.testing.assert_allclose(jnp.sum(aux["P"], -1), 1.0, rtol=1e-5)
            assert np.all(np.isfinite(np.asarray(aux["partition_loss"])))


def test_params_trained_at_10_apply_at_30():
    """Adam steps on N = 10 graphs lower the loss; the same params then run, equivariantly, at 30."""
    train = robustness_batch(jax.random.PRNGKey(41))
    p = random_params(module("hepn").init, random_obs(jax.random.PRNGKey(1), 6, 2), gain=0.3)
    opt = optax.adam(3e-3)          # 1e-2 overshot on step 6 at edge width 16
    state = opt.init(p)

    @jax.jit                                                 # the Adam step as one program
    def adam_step(g, state, p):
        updates, state = opt.update(jax.tree.map(lambda v: jnp.mean(v, 0), g), state)
        return optax.apply_updates(p, updates), state

    losses = []
    for _ in range(6):
        values, (g, _) = grad_fn("hepn")(p, train)
        p, state = adam_step(g, state, p)
        losses.append(float(jnp.mean(values)))
    assert losses[-1] < losses[0]
    big = batch_obs(jax.random.PRNGKey(42), 8, 30, 2, p_edge=0.5)
    q = orthogonal_batch(jax.random.PRNGKey(43), 8, 2)
    a, _, _ = apply_batch("hepn", p, big)
    a_q, _, _ = apply_batch("hepn", p, jax.vmap(Obs.transform)(big, q))
    assert a.shape == (8, 30, 2) and np.all(np.isfinite(np.asarray(a)))
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < TOL


# --------------------------------------------------------------------------- configuration
def test_invalid_config_raises_before_compile():
    obs5, obs4 = random_obs(jax.random.PRNGKey(0), 5, 2), random_obs(jax.random.PRNGKey(0), 4, 2)
    with pytest.raises(ValueError, match="num_clusters"):
        jax.eval_shape(module("hepn", num_clusters=5).init, jax.random.PRNGKey(0), obs5)
    with pytest.raises(ValueError, match="num_clusters"):
        jax.eval_shape(module("hpn", num_clusters=4).init, jax.random.PRNGKey(0), obs4)
    jax.eval_shape(module("epn", num_clusters=5).init, jax.random.PRNGKey(0), obs5)  # EPN: no K
    with pytest.raises(ValueError, match="pooling"):
        build("hepn", pooling="max")
    with pytest.raises(ValueError, match="activation"):
        build("hpn", activation="swish")
    with pytest.raises(ValueError, match="mixing"):
        HEPNConfig(mixing="full").validate()
    with pytest.raises(ValueError, match="width"):
        build("epn", width=0)
    with pytest.raises(ValueError, match="coord_gate=.*tanh | none"):
        build("hepn", coord_gate="sigmoid")
    with pytest.raises(ValueError, match="aggregation=.*mean | sum"):
        build("epn", aggregation="max")
    with pytest.raises(ValueError, match="aggregation=.*mean | sum"):
        build("hpn", aggregation="max")
    with pytest.raises(ValueError, match="head_init_gain"):
        build("hepn", head_init_gain=-1.0)
    with pytest.raises(ValueError, match="method"):
        build("egnn")
    assert EPN().config.hierarchical is False and isinstance(build("epn"), HEPN)
    assert isinstance(HPNConfig().validate(), HPNConfig)


def test_hpn_message_passing_averages_like_hepn():
    """HPN's default aggregation is HEPN's degree-normalised mean: scaling every edge weight
    leaves a layer unchanged; the 'sum' option scales the messages with the degree instead."""
    from hepn_jax.nets.hpn import MessagePassing
    obs = random_obs(jax.random.PRNGKey(4), 7, 2, p_edge=0.6)
    f = jax.random.normal(jax.random.PRNGKey(5), (7, 16))
    for aggregation, same in (("mean", True), ("sum", False)):
        layer = MessagePassing(width=16, edge_width=8, aggregation=aggregation)
        p = jax.jit(layer.init)(jax.random.PRNGKey(6), f, obs.adj)
        one, five, zero = jax.jit(jax.vmap(layer.apply, (None, None, 0)))(
            p, f, jnp.stack([1.0, 5.0, 0.0])[:, None, None] * obs.adj)
        assert bool(np.allclose(one, five, rtol=1e-5, atol=1e-5)) is same, aggregation
        np.testing.assert_allclose(one[0], zero[0], atol=1e-6)


def test_options_sum_pooling_matrix_mixing_equivariant():
    config = dict(pooling="sum", mixing="matrix", coord_hidden=8, x_scale=0.5,
                  log_invariants=False, remat_edges=False)
    batch, num_agents, dim = SHAPE_3D
    obs = batch_obs(jax.random.PRNGKey(51), batch, num_agents, dim)
    q = orthogonal_batch(jax.random.PRNGKey(52), batch, dim)
    p = random_params(module("hepn", **config).init, random_obs(jax.random.PRNGKey(1), 6, 2), gain=0.5)
    a, aux, _ = apply_batch("hepn", p, obs, **config)
    a_q, aux_q, _ = apply_batch("hepn", p, jax.vmap(Obs.transform)(obs, q), **config)
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < TOL
    np.testing.assert_allclose(aux_q["partition_loss"], aux["partition_loss"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("method", ("hepn", "epn"))
def test_pair_term_keeps_hepn_equivariant_and_moves_the_mean(method):
    """``pair_term="radial"`` on observations with a 3-row neighbour block (relative positions,
    valid flags): still O(n)-equivariant, and the term changes the mean."""
    batch, num_agents, dim = SHAPE_2D
    obs = batch_obs(jax.random.PRNGKey(61), batch, num_agents, dim)
    rel = 2.0 * jax.random.normal(jax.random.PRNGKey(62), (batch, num_agents, 3, dim))
    valid = (jax.random.uniform(jax.random.PRNGKey(63), (batch, num_agents, 3)) < 0.7)
    obs = obs.replace(flat_vec=jnp.concatenate([obs.x[..., None, :, 0], obs.x[..., None, :, 1], rel], -2),
                      flat_scalar=jnp.concatenate([obs.h, valid.astype(jnp.float32)], -1))
    q = orthogonal_batch(jax.random.PRNGKey(64), batch, dim)
    one = jax.tree.map(lambda v: v[0], obs)
    p = random_params(module(method, pair_term="radial").init, one)
    a, _, _ = apply_batch(method, p, obs, pair_term="radial")
    a_q, _, _ = apply_batch(method, p, jax.vmap(Obs.transform)(obs, q), pair_term="radial")
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < TOL
    off = {"params": {**p["params"], "pairs": jax.tree.map(jnp.zeros_like, p["params"]["pairs"])}}
    a_off, _, _ = apply_batch(method, off, obs, pair_term="radial")
    assert float(jnp.min(jnp.linalg.norm(a - a_off, axis=(1, 2)))) > 1e-3


# --------------------------------------------------------------------------- trainability
def test_gated_coordinates_are_bounded_and_ungated_grow():
    """coord_gate='tanh': |x_i'| <= 2 |x_i| + mean_j |x_i - x_j| for ANY parameters (here
    large random ones); the paper's linear form has no such bound (what blew up PPO's KL)."""
    obs = random_obs(jax.random.PRNGKey(31), 8, 2, isolated=0)
    h = jax.random.normal(jax.random.PRNGKey(32), (8, 16))
    adj = obs.adj
    deg = jnp.maximum(jnp.sum(adj, -1), 1e-6)
    diff = jnp.linalg.norm(obs.x[:, None] - obs.x[None, :], axis=2)          # (N, N, M)
    bound = 2 * jnp.abs(jnp.linalg.norm(obs.x, axis=1)) + jnp.einsum("ij,ijm->im", adj, diff) / deg[:, None]
    growth = {}
    for gate in ("tanh", "none"):
        layer = EGNLayer(width=16, edge_width=8, message_width=16, coord_gate=gate)
        variables = random_params(layer.init, obs.x, h, adj, gain=10.0)
        x_new, _ = jax.jit(layer.apply)(variables, obs.x, h, adj)
        norms = jnp.linalg.norm(x_new, axis=1)                                # (N, M)
        growth[gate] = float(jnp.max(norms / bound))
    assert growth["tanh"] <= 1.0 + 1e-5, growth
    assert growth["none"] > 3.0, growth


def test_fresh_hepn_acts_near_zero_like_the_mlp_head():
    """Small-gain read-outs: a freshly initialised HEPN's action means are ~1e-2, not ~1e4."""
    obs = batch_obs(jax.random.PRNGKey(41), 16, 10, 2)
    obs = obs.replace(x=obs.x * 20.0)                        # world-unit magnitudes, x_scale 1/20
    policy = Policy("hepn", module("hepn", x_scale=1 / 20))
    init = fast_jit(lambda key: policy.init(key, jax.tree.map(lambda a: a[0], obs)))
    means = fast_jit(jax.vmap(lambda p, o: policy.mean(p, o)[0], in_axes=(None, 0)))
    for seed in range(3):                                    # one compile each, three inits
        mean = means(init(jax.random.PRNGKey(seed)), obs)
        assert float(jnp.max(jnp.linalg.norm(mean, axis=-1))) < 0.1, seed
