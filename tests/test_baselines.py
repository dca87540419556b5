"""Baselines and the network registry: MLP, GraphSAGE/GPN, ESP, GCS, the critic and nets.make."""
from __future__ import annotations

import functools
import itertools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import nets
from fastjit import fast_jit
from hepn_jax.envs.base import Obs
from hepn_jax.nets import esp, gcs
from hepn_jax.nets.api import Policy

NS = (2, 5, 10, 30, 100)
GRAPH_METHODS = ("graphsage", "gpn", "hepn", "epn", "hpn")
# esp / gpn build exactly the mlp / graphsage networks (test_aliases_share_their_networks).
NON_EQUIVARIANT = ("mlp", "graphsage", "gcs", "hpn")
CORE = ("hepn", "epn", "hpn")


# --- observations ------------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("num", "dim", "m", "d", "p_edge", "zero"))
def make_obs(key, num, dim=2, m=3, d=4, p_edge=0.4, zero=False) -> Obs:
    """A random structured observation; flat sizes depend on N like the tasks' (k = min(N-1, 10)).
    Jitted: one compile per shape instead of one per random draw."""
    k = min(num - 1, 10)
    ks = jax.random.split(key, 8)
    adj = jnp.triu((jax.random.uniform(ks[0], (num, num)) < p_edge).astype(jnp.float32), 1)
    adj = adj + adj.T
    if num > 2:                                           # agent 0 isolated
        adj = adj.at[0].set(0.0).at[:, 0].set(0.0)
    obs = Obs(x=10 * jax.random.normal(ks[1], (num, dim, m)), h=jax.random.normal(ks[2], (num, d)),
              adj=adj, flat_vec=10 * jax.random.normal(ks[3], (num, 2 * k + 2, dim)),
              flat_scalar=jax.random.normal(ks[4], (num, k + 3)),
              state_vec=10 * jax.random.normal(ks[5], (num + 1, dim)),
              state_scalar=jax.random.normal(ks[6], (3,)))
    return jax.tree.map(jnp.zeros_like, obs) if zero else obs


def orthogonal(key, dim, det):
    q, r = jnp.linalg.qr(jax.random.normal(key, (dim, dim)))
    q = q * jnp.sign(jnp.diagonal(r))
    return q if jnp.sign(jnp.linalg.det(q)) == det else q.at[:, 0].multiply(-1.0)


def permute(obs: Obs, perm) -> Obs:
    return obs.replace(x=obs.x[perm], h=obs.h[perm], adj=obs.adj[perm][:, perm],
                       flat_vec=obs.flat_vec[perm], flat_scalar=obs.flat_scalar[perm])


def method_config(method, num):
    return {"num_clusters": min(3, num - 1)} if method in ("hepn", "hpn") else {}


@functools.lru_cache(maxsize=None)
def policy_of(method, num=10):
    return nets.make(method, **method_config(method, num))


@functools.lru_cache(maxsize=None)
def batched_mean(method, num=10):
    """jit(vmap(mean)) over a batch of envs; tests share it by always passing batches of 3."""
    policy = policy_of(method, num)
    return fast_jit(jax.vmap(lambda params, obs: policy.mean(params, obs)[0], (None, 0)))


def stack(*obs):
    return jax.tree.map(lambda *a: jnp.stack(a), *obs)


@functools.lru_cache(maxsize=None)
def jitted(method, fn, num=10):
    """A shared compiled ``policy.<fn>`` of ``method`` (cache per agent count)."""
    return fast_jit(getattr(policy_of(method, num), fn))


@functools.lru_cache(maxsize=None)
def params_of(method, num=10, dim=2):
    return fast_jit(policy_of(method, num).init)(jax.random.PRNGKey(1), make_obs(jax.random.PRNGKey(0), num, dim))


class LinearEquivariant(nn.Module):
    """a_i = x_i w + (x_i - mean of neighbours' x) v: exactly O(n)-equivariant (harness check)."""

    @nn.compact
    def __call__(self, obs):
        m = obs.x.shape[-1]
        w = self.param("w", nn.initializers.normal(1.0), (m,))
        v = self.param("v", nn.initializers.normal(1.0), (m,))
        deg = jnp.maximum(jnp.sum(obs.adj, -1), 1.0)[:, None, None]
        rel = obs.x - jnp.einsum("ij,jam->iam", obs.adj, obs.x) / deg
        return obs.x @ w + rel @ v, {}


def rotation_error(a, a_q, q):
    return float(jnp.linalg.norm(a_q - a @ q.T) / jnp.linalg.norm(a))


# --- equivariance ------------------------------------------------------------------------------
@pytest.mark.parametrize("dim,det", [(2, 1), (2, -1), (3, 1), (3, -1)])
def test_harness_accepts_an_equivariant_network(dim, det):
    policy = Policy("lin", LinearEquivariant())
    obs = make_obs(jax.random.PRNGKey(3), 7, dim)
    params = policy.init(jax.random.PRNGKey(4), obs)
    q = orthogonal(jax.random.PRNGKey(5), dim, det)
    a, a_q = (policy.mean(params, o)[0] for o in (obs, obs.transform(q)))
    assert rotation_error(a, a_q, q) < 1e-5


@pytest.mark.parametrize("method", NON_EQUIVARIANT)
def test_baselines_are_not_rotation_equivariant(method):
    obs = make_obs(jax.random.PRNGKey(6), 10)
    qs = [orthogonal(jax.random.PRNGKey(7 + det), 2, det) for det in (1, -1)]
    a = batched_mean(method)(params_of(method), stack(obs, *(obs.transform(q) for q in qs)))
    for q, a_q in zip(qs, a[1:]):
        err = rotation_error(a[0], a_q, q)
        assert err > 1e-2, (method, err)                # tolerance of the equivariant nets: 1e-4


@pytest.mark.parametrize("method", ("mlp", "graphsage", "hepn", "epn", "hpn"))
def test_permutation_equivariance(method):
    obs = make_obs(jax.random.PRNGKey(8), 10)
    perms = [jax.random.permutation(jax.random.PRNGKey(9 + i), 10) for i in range(2)]
    a = batched_mean(method)(params_of(method), stack(obs, *(permute(obs, p) for p in perms)))
    for perm, a_p in zip(perms, a[1:]):
        np.testing.assert_allclose(a_p, a[0][perm], rtol=1e-4, atol=1e-6)
        assert not np.allclose(a_p, a[0], atol=1e-6)    # the permutation really moved agents


def test_flat_feature_sage_is_tied_to_the_neighbour_table_size():
    policy = nets.make("graphsage", features="flat")
    params = fast_jit(policy.init)(jax.random.PRNGKey(0), make_obs(jax.random.PRNGKey(0), 10))
    with pytest.raises(Exception, match="shape"):        # fails while tracing, before compiling
        fast_jit(policy.mean)(params, make_obs(jax.random.PRNGKey(1), 30))


# --- GraphSAGE ---------------------------------------------------------------------------------
def test_sage_mean_aggregator_and_isolated_agents():
    from hepn_jax.nets.graphsage import l2_normalise, neighbour_mean
    adj = jnp.array([[0, 1, 1], [1, 0, 0], [1, 0, 0]], jnp.float32)
    adj4 = jnp.pad(adj, ((0, 1), (0, 1)))                 # agent 3 isolated
    z = jnp.arange(8.0).reshape(4, 2)
    got = neighbour_mean(adj4, z)
    np.testing.assert_allclose(got, [[3.0, 4.0], [0.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    unit = l2_normalise(jnp.array([[3.0, 4.0], [0.0, 0.0]]))
    np.testing.assert_allclose(unit, [[0.6, 0.8], [0.0, 0.0]], atol=1e-6)
    g = jax.grad(lambda v: jnp.sum(l2_normalise(v)))(jnp.zeros((2, 3)))
    assert bool(jnp.all(jnp.isfinite(g)))


# --- ESP ---------------------------------------------------------------------------------------
def test_group_elements():
    c4 = np.asarray(esp.group_elements(2))
    assert c4.shape == (4, 2, 2)
    np.testing.assert_allclose(c4[0], np.eye(2))
    np.testing.assert_allclose(c4[1] @ np.array([1.0, 0.0]), [0.0, 1.0], atol=1e-7)
    d4 = np.asarray(esp.group_elements(2, "d4"))
    for g in (c4, d4):                                  # orthogonal and closed under products
        np.testing.assert_allclose(np.einsum("gab,gcb->gac", g, g), np.broadcast_to(np.eye(2), g.shape), atol=1e-6)
        flat = {tuple(np.round(m, 5).ravel()) for m in g}
        assert len(flat) == len(g)
        assert all(tuple(np.round(a @ b, 5).ravel()) in flat for a in g for b in g)
    assert sorted(np.round(np.linalg.det(d4)).tolist()) == [-1.0] * 4 + [1.0] * 4
    c4_3 = np.asarray(esp.group_elements(3))
    np.testing.assert_allclose(c4_3[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (4, 3)))
    for dim in (2, 3):
        r = np.asarray(esp.group_elements(dim, "random", key=jax.random.PRNGKey(0), size=6))
        assert r.shape == (6, dim, dim)
        np.testing.assert_allclose(np.einsum("gab,gcb->gac", r, r), np.broadcast_to(np.eye(dim), r.shape), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(r), np.ones(6), atol=1e-5)
    with pytest.raises(ValueError, match="kind"):
        esp.group_elements(2, "c8")
    with pytest.raises(ValueError, match="key"):
        esp.group_elements(2, "random")
    with pytest.raises(ValueError, match="dim"):
        esp.group_elements(4)


def test_apply_group_rotates_vectors_and_keeps_scalars():
    obs = make_obs(jax.random.PRNGKey(0), 5)
    action = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    q = esp.group_elements(2)[1]                          # +90 degrees: (u, v) -> (-v, u)
    rot = lambda v: jnp.stack([-v[..., 1], v[..., 0]], -1)
    obs_q, act_q = esp.apply_group(q, obs, action)
    np.testing.assert_allclose(act_q, rot(action), atol=1e-6)
    np.testing.assert_allclose(obs_q.flat_vec, rot(obs.flat_vec), atol=1e-5)
    np.testing.assert_allclose(obs_q.state_vec, rot(obs.state_vec), atol=1e-5)
    np.testing.assert_allclose(jnp.swapaxes(obs_q.x, 1, 2), rot(jnp.swapaxes(obs.x, 1, 2)), atol=1e-5)
    for field in ("h", "adj", "flat_scalar", "state_scalar"):
        np.testing.assert_array_equal(getattr(obs_q, field), getattr(obs, field))


class NormCritic:
    """An invariant critic: V = sum of |state vectors|^2 + sum of state scalars."""

    def apply(self, params, obs):
        return params * jnp.sum(jnp.square(obs.state_vec)) + jnp.sum(obs.state_scalar)


def test_consistency_loss_zero_for_equivariant_positive_for_mlp():
    obs = make_obs(jax.random.PRNGKey(2), 10)
    group = esp.group_elements(2, "d4")
    lin = Policy("lin", LinearEquivariant())
    lin_params = lin.init(jax.random.PRNGKey(3), obs)
    actor, critic = esp.consistency_loss(lin, lin_params, obs, group, NormCritic(), 0.5)
    assert float(actor) < 1e-8 and float(critic) < 1e-6
    mlp, critic_net = policy_of("esp"), nets.make_critic()

    @fast_jit
    def losses(params):
        cp = critic_net.init(jax.random.PRNGKey(4), obs)
        return (esp.consistency_loss(mlp, params, obs, group, critic_net, cp),
                esp.consistency_loss(mlp, params, obs, group[0]))

    (actor, critic), (a1, c1) = losses(params_of("mlp"))
    assert float(actor) > 1e-6 and float(critic) > 1e-6
    assert float(a1) < 1e-12 and float(c1) == 0.0         # identity element, no critic
    with pytest.raises(ValueError, match="critic_params"):
        esp.consistency_loss(mlp, params_of("mlp"), obs, group, critic_net)


# --- GCS ---------------------------------------------------------------------------------------
def is_acyclic(edges: np.ndarray) -> bool:
    """Kahn's algorithm."""
    indeg, alive = edges.sum(0).astype(int), np.ones(len(edges), bool)
    for _ in range(len(edges)):
        roots = np.flatnonzero(alive & (indeg == 0))
        if roots.size == 0:
            return not alive.any()
        alive[roots] = False
        indeg = indeg - edges[roots].sum(0).astype(int)
    return not alive.any()


@pytest.mark.parametrize("num", (8, 30))
def test_gcs_graphs_are_acyclic_and_sampling_matches_evaluation(num):
    policy = policy_of("gcs", num)
    params = params_of("gcs", num)
    obs = make_obs(jax.random.PRNGKey(11), num)
    keys = jax.random.split(jax.random.PRNGKey(12), 64)

    @fast_jit
    def draws(params, keys):
        act, lp, ex = jax.vmap(policy.sample, (None, None, 0))(params, obs, keys)
        lp2, _, _ = jax.vmap(policy.evaluate, (None, None, 0, 0))(params, obs, act, ex)
        return ex, lp, lp2

    ex, lp, lp2 = draws(params, keys)
    edges, order = np.asarray(ex["edges"]), np.asarray(ex["order"])
    assert edges.dtype == bool and order.dtype == np.int32
    density = edges.sum((1, 2)) / (num * (num - 1) / 2)
    assert 0.2 < density.mean() < 0.8                     # nontrivial graphs
    assert len({o.tobytes() for o in order}) > 32         # the order is sampled
    for e, o in zip(edges, order):
        assert is_acyclic(e) and not e.diagonal().any()
        rank = np.argsort(o)
        assert np.all(rank[:, None] < rank[None, :], where=e)   # order is topological
    np.testing.assert_allclose(lp, lp2, rtol=1e-5, atol=1e-4)   # teacher forcing reproduces sampling


def test_gcs_pair_term_adds_to_every_agents_mean_in_sampling_and_evaluation():
    """With ``pair_term="radial"``, sequential sampling and teacher-forced evaluation still agree
    (log-probs equal), and each agent's mean given its parents' actions is the plain GCS mean
    plus the radial term."""
    from hepn_jax import envs
    from hepn_jax.nets.mlp import RadialPairs
    obs = jax.jit(envs.make("collection", num_agents=6).reset)(jax.random.PRNGKey(0)).obs
    plain = nets.make("gcs", mean_bound="none")
    paired = nets.make("gcs", mean_bound="none", pair_term="radial")
    params = fast_jit(paired.init)(jax.random.PRNGKey(1), obs)
    params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(8), p.shape),
                          params)
    base = {**params, "net": {"params": {**params["net"]["params"], "actor": {
        k: v for k, v in params["net"]["params"]["actor"].items() if k != "pairs"}}}}

    @fast_jit
    def run(params, base, obs, key):
        action, log_prob, extras = paired.sample(params, obs, key)
        again, _, _ = paired.evaluate(params, obs, action, extras)
        term = RadialPairs().apply({"params": params["net"]["params"]["actor"]["pairs"]},
                                   *paired.scaled(obs).neighbours())
        scaled = paired.scaled(obs)
        return (log_prob, again, paired.conditional_mean(params, scaled, action, extras["edges"]),
                plain.conditional_mean(base, scaled, action, extras["edges"]), term)

    log_prob, again, mean, plain_mean, term = run(params, base, obs, jax.random.PRNGKey(2))
    np.testing.assert_allclose(again, log_prob, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(term).max()) > 1e-2
    np.testing.assert_allclose(mean, plain_mean + term, rtol=1e-5, atol=1e-5)


def test_gcs_action_depends_only_on_parents():
    num = 8
    policy, params = policy_of("gcs", num), params_of("gcs", num)
    obs = make_obs(jax.random.PRNGKey(13), num)
    action, _, ex = jitted("gcs", "sample", num)(params, obs, jax.random.PRNGKey(14))
    edges = ex["edges"]

    def change(k):                                        # |mean_i(a + perturbation of agent k) - mean_i(a)|
        base = policy.conditional_mean(params, obs, action, edges)
        moved = policy.conditional_mean(params, obs, action.at[k].add(3.0), edges)
        return jnp.max(jnp.abs(moved - base), axis=-1)

    delta = np.asarray(fast_jit(jax.vmap(change))(jnp.arange(num)))  # delta[k, i]
    parent = np.asarray(edges)
    assert parent.any() and (~parent).any()
    assert np.all(delta[~parent] < 1e-7)                  # exactly masked (up to matmul order)
    assert np.all(delta[parent] > 1e-5)


def test_gcs_generator_gets_gradients_from_extra_loss():
    num = 8
    policy, params = policy_of("gcs", num), params_of("gcs", num)
    obs = make_obs(jax.random.PRNGKey(15), num)
    action, _, ex = jitted("gcs", "sample", num)(params, obs, jax.random.PRNGKey(16))
    adv = jnp.linspace(-1.0, 2.0, num)

    @fast_jit
    def grad_fn(p, adv):
        loss = lambda q: policy.extra_loss(policy.evaluate(q, obs, action, ex)[2], adv, {"gcs_coef": 0.5})[0]
        return jax.grad(loss)(p)

    grads = grad_fn(params, adv)["net"]["params"]
    gen = {"/".join(str(k.key) for k in path): float(jnp.sum(jnp.abs(g)))
           for path, g in jax.tree_util.tree_leaves_with_path(grads["generator"])}
    assert gen["score/kernel"] > 0 and gen["edge_out/kernel"] > 0 and gen["enc_0/kernel"] > 0
    assert all(float(jnp.sum(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(grads["actor"]))
    zero = grad_fn(params, adv * 0)                      # no advantage, no generator signal
    assert all(float(jnp.sum(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(zero))


def test_plackett_luce_is_a_distribution():
    scores = jnp.array([0.3, -1.0, 2.0, 0.5])
    total = sum(float(jnp.exp(gcs.plackett_luce_log_prob(scores, jnp.array(p))))
                for p in itertools.permutations(range(4)))
    assert abs(total - 1.0) < 1e-5


@pytest.mark.parametrize("kind", ("notears", "poly"))
def test_acyclicity_penalty(kind):
    tri = jnp.where(jnp.triu(jnp.ones((5, 5)), 1) > 0, 30.0, -30.0)    # W ~ strictly upper
    assert abs(float(gcs.acyclicity_penalty(tri, kind))) < 1e-4
    assert float(gcs.acyclicity_penalty(jnp.zeros((5, 5)), kind)) > 0.1
    policy = nets.make("gcs", acyclicity=kind, acyclic_coef=2.0)
    params = params_of("gcs", 8)                          # same network as the default GCS
    obs = make_obs(jax.random.PRNGKey(17), 8)
    action, _, ex = jitted("gcs", "sample", 8)(params, obs, jax.random.PRNGKey(1))
    aux = fast_jit(policy.evaluate)(params, obs, action, ex)[2]
    loss, metrics = policy.extra_loss(aux, jnp.zeros(8), {})
    np.testing.assert_allclose(loss, 2.0 * metrics["gcs_acyclicity"], rtol=1e-6)


# --- make(): shapes, NaN, configs -------------------------------------------------------------
def want_shapes(method, num):
    want = {"action": (2, num, 2), "log_prob": (2, num), "eval": (2, num), "entropy": (2, num),
            "extra": (2,)}
    return {**want, "mean": (2, num, 2)} if method == "gcs" else want


def random_and_zero_envs(num):
    """A batch of 2 envs: random, and every input exactly zero."""
    return stack(make_obs(jax.random.PRNGKey(num), num), make_obs(jax.random.PRNGKey(0), num, zero=True))


def _rollout_eval(policy, params, obs_batch, key):
    """vmapped sample / evaluate / extra_loss (GCS: also mean) for a batch of envs (one program)."""
    b = obs_batch.adj.shape[0]
    one = jax.tree.map(lambda v: v[0], obs_batch)
    params = policy.init(key, one) if params is None else params
    act, lp, ex = jax.vmap(policy.sample, (None, 0, 0))(params, obs_batch, jax.random.split(key, b))
    lp2, ent, aux = jax.vmap(policy.evaluate, (None, 0, 0, 0))(params, obs_batch, act, ex)
    extra, _ = jax.vmap(policy.extra_loss, (0, 0, None))(aux, jnp.ones_like(lp2), {"partition_coef": 0.1})
    out = {"action": act, "log_prob": lp, "eval": lp2, "entropy": ent, "extra": extra}
    if isinstance(policy, gcs.GCSPolicy):                 # its own sequential mean (others: in sample)
        out["mean"] = jax.vmap(policy.mean, (None, 0))(params, obs_batch)[0]
    return out, jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(out)]))


def test_aliases_share_their_networks():
    """esp builds the MLP actor and gpn the GraphSAGE network (so the sweep below runs those once)."""
    assert nets.make("esp").module == nets.make("mlp").module
    assert nets.make("gpn").module == nets.make("graphsage").module
    assert nets.make("esp").module != nets.make("gcs").module


@pytest.mark.parametrize("method", [m for m in nets.METHODS if m not in ("esp", "gpn")])
def test_make_every_method_all_agent_counts(method):
    """Shapes and finiteness for N in NS, with an all-zero env in each batch. The graph networks
    run every N on the parameters initialised at N = 10 (same params for any agent count).
    HEPN/EPN/HPN run N = 2 (K = 1) and 30 here: tests/test_hepn.py sweeps their other N."""
    for num in (2, 30) if method in CORE else NS:
        policy = policy_of(method, num)
        transfer = method in GRAPH_METHODS and method_config(method, num) == method_config(method, 10)
        params = params_of(method, 10) if transfer else None
        run = fast_jit(functools.partial(_rollout_eval, policy))
        out, finite = run(params, random_and_zero_envs(num), jax.random.PRNGKey(1))
        assert bool(finite), (method, num)
        assert {k: tuple(v.shape) for k, v in out.items()} == want_shapes(method, num), (method, num)
        assert transfer or method not in GRAPH_METHODS or num == 2


def test_critic_one_value_per_env():
    critic = nets.make_critic()

    def values(key, small, large):
        out = []
        for obs in (small, large):
            params = critic.init(key, jax.tree.map(lambda v: v[0], obs))
            v, g = jax.vmap(jax.value_and_grad(critic.apply), (None, 0))(params, obs)
            out.append((v, jax.tree.leaves(g)))
        return out

    for v, g in fast_jit(values)(jax.random.PRNGKey(0), random_and_zero_envs(2), random_and_zero_envs(100)):
        assert v.shape == (2,) and v.dtype == jnp.float32
        assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in [v] + g)
        assert float(jnp.abs(v[0] - v[1])) > 0           # the value depends on the state


@pytest.mark.parametrize("per_agent", (False, True))
def test_set_critic_is_permutation_invariant(per_agent):
    """``inputs="agents"``: relabelling the agents leaves V(s) unchanged and permutes V_i(s),
    and the value still depends on the observations."""
    critic = nets.make_critic(inputs="agents", per_agent=per_agent)
    obs = jax.tree.map(lambda v: v[0], random_and_zero_envs(2))
    perm = jnp.asarray(np.random.default_rng(0).permutation(obs.flat.shape[0]))
    shuffled = obs.replace(flat_vec=obs.flat_vec[perm], flat_scalar=obs.flat_scalar[perm])
    other = obs.replace(flat_vec=obs.flat_vec * 2.0)

    def values(key):
        params = critic.init(key, obs)
        return critic.apply(params, obs), critic.apply(params, shuffled), critic.apply(params, other)

    v, v_perm, v_other = fast_jit(values)(jax.random.PRNGKey(1))
    want = v[perm] if per_agent else v
    assert v.shape == ((obs.flat.shape[0],) if per_agent else ())
    np.testing.assert_allclose(np.asarray(v_perm), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(v_other - v))) > 1e-4


@pytest.mark.parametrize("method", ("mlp", "graphsage", "gcs"))
def test_gradients_finite_on_zero_inputs(method):
    """d(log-prob + extra loss)/d params is finite on random and all-zero inputs (the baselines'
    own networks; esp and gpn share these modules, HEPN/EPN/HPN are tested by their module)."""
    policy, obs = policy_of(method), random_and_zero_envs(10)

    def loss(params, obs_batch, key):
        act, _, ex = jax.vmap(policy.sample, (None, 0, 0))(params, obs_batch, jax.random.split(key, 2))
        lp, _, aux = jax.vmap(policy.evaluate, (None, 0, 0, 0))(params, obs_batch, act, ex)
        extra, _ = jax.vmap(policy.extra_loss, (0, 0, None))(aux, jnp.ones_like(lp), {})
        return jnp.sum(lp) + jnp.sum(extra)

    grads = fast_jit(jax.grad(loss))(params_of(method), obs, jax.random.PRNGKey(2))
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0


def test_make_rejects_bad_methods_and_configs():
    with pytest.raises(ValueError, match="method.*hepn.*gcs"):
        nets.make("transformer")
    cases = [("mlp", {"widht": 3}, "widht"), ("mlp", {"hidden": 0}, "hidden"),
             ("mlp", {"layers": 1.5}, "layers"), ("graphsage", {"features": "edges"}, "features"),
             ("gpn", {"normalise": 1}, "normalise"), ("esp", {"group": "c8"}, "group"),
             ("esp", {"consistency_coef": -0.1}, "consistency_coef"),
             ("gcs", {"acyclicity": "dagma"}, "acyclicity"), ("gcs", {"gcs_coef": float("nan")}, "gcs_coef"),
             ("mlp", {"init_log_std": "x"}, "init_log_std"), ("hepn", {"bogus": 1}, "bogus"),
             ("hepn", {"num_clusters": 0}, "num_clusters"), ("hpn", {"pooling": "max"}, "pooling"),
             ("epn", {"hierarchical": True}, "hierarchical")]
    for method, config, field in cases:
        with pytest.raises(ValueError, match=field):
            nets.make(method, **config)
    with pytest.raises(ValueError, match="acyclicity"):
        gcs.GCSPolicy("gcs", gcs.GCSNet(), acyclicity="cycles")
    with pytest.raises(ValueError, match="group"):
        esp.ESPPolicy("esp", nets.make("mlp").module, group="so2")
    with pytest.raises(ValueError, match="hidden"):
        nets.make_critic(hidden=-1)
    with pytest.raises(ValueError, match="depth"):
        nets.make_critic(depth=2)
    assert nets.defaults("gcs")["gcs_coef"] == nets.make("gcs").gcs_coef
    assert nets.defaults("esp")["group"] == nets.make("esp").group == "c4"
    assert nets.make("mlp", init_log_std=0.0).init_log_std == 0.0


# --- the MLP's radial pair term ------------------------------------------------------------------
@pytest.mark.parametrize("task", ("rendezvous", "pursuit", "collection"))
def test_obs_neighbours_is_the_k_nearest_visible_agents(task):
    """``Obs.neighbours`` finds every task's neighbour block: the valid rows are the relative
    positions of the k nearest agents in the communication graph (NumPy), nearest first."""
    from hepn_jax import envs
    env = envs.make(task, num_agents=7, comm_radius=40.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    rel, valid = (np.asarray(a) for a in state.obs.neighbours())
    pos, adj = np.asarray(state.pipeline_state.pos), np.asarray(state.obs.adj)
    k = env.config.k_neighbours
    assert rel.shape == (7, k, 2) and valid.shape == (7, k)
    for i in range(7):
        others = [j for j in np.argsort(np.linalg.norm(pos - pos[i], axis=1)) if adj[i, j]][:k]
        assert valid[i].sum() == len(others)
        np.testing.assert_allclose(rel[i, :len(others)], pos[others] - pos[i], atol=1e-4)


def _pairs(key, dim, det):
    from hepn_jax.nets.mlp import RadialPairs
    ks = jax.random.split(key, 3)
    rel = 3.0 * jax.random.normal(ks[0], (5, 4, dim))
    valid = (jax.random.uniform(ks[1], (5, 4)) < 0.7).astype(jnp.float32)
    module = RadialPairs()
    return module, module.init(ks[2], rel, valid), rel, valid


@pytest.mark.parametrize("dim,det", [(2, 1), (2, -1), (3, 1), (3, -1)])
def test_radial_pair_term_is_equivariant_and_ignores_invalid_rows(dim, det):
    module, params, rel, valid = _pairs(jax.random.PRNGKey(dim + det), dim, det)
    params = jax.tree.map(lambda p: p + jax.random.normal(jax.random.PRNGKey(8), p.shape),
                          params)                                       # away from the 0 init
    q = orthogonal(jax.random.PRNGKey(9), dim, det)
    out, out_q = module.apply(params, rel, valid), module.apply(params, rel @ q.T, valid)
    assert float(jnp.linalg.norm(out)) > 1e-2
    assert rotation_error(out, out_q, q) < 1e-5
    junk = jnp.where(valid[..., None] > 0, rel, 100.0)                 # invalid rows changed
    np.testing.assert_allclose(module.apply(params, junk, valid), out, rtol=1e-6)


def test_radial_pair_term_is_the_weighted_sum_of_unit_vectors():
    """sum_j w(|r_j|) valid_j r_j / |r_j| with w = tanh-MLP(|r_j|), all in NumPy; the term
    starts at exactly 0."""
    module, params, rel, valid = _pairs(jax.random.PRNGKey(4), 2, 1)
    assert float(jnp.abs(module.apply(params, rel, valid)).max()) == 0.0
    params = jax.tree.map(lambda p: p + jax.random.normal(jax.random.PRNGKey(8), p.shape), params)
    p = jax.tree.map(np.asarray, params["params"])
    dist = np.linalg.norm(np.asarray(rel), axis=-1, keepdims=True)
    z = np.tanh(dist @ p["dense_0"]["kernel"] + p["dense_0"]["bias"])
    z = np.tanh(z @ p["dense_1"]["kernel"] + p["dense_1"]["bias"])
    w = z @ p["out"]["kernel"] + p["out"]["bias"]
    expected = np.sum(w * np.asarray(valid)[..., None] * np.asarray(rel) / dist, axis=-2)
    np.testing.assert_allclose(module.apply(params, rel, valid), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", ("mlp", "graphsage"))
def test_pair_term_adds_to_the_mean_and_is_validated(method):
    """The mean with ``pair_term="radial"`` is the plain network's (same weights) plus the
    radial term on the scaled observation's neighbour block."""
    from hepn_jax import envs
    from hepn_jax.nets.mlp import RadialPairs
    obs = jax.jit(envs.make("collection").reset)(jax.random.PRNGKey(0)).obs
    plain, paired = nets.make(method), nets.make(method, pair_term="radial")
    params = fast_jit(paired.init)(jax.random.PRNGKey(1), obs)["net"]
    params = jax.tree.map(lambda p: p + jax.random.normal(jax.random.PRNGKey(8), p.shape), params)

    @fast_jit
    def parts(params, obs):
        scaled = paired.scaled(obs)
        return (paired.module.apply(params, scaled)[0],
                plain.module.apply({"params": {k: v for k, v in params["params"].items()
                                               if k != "pairs"}}, scaled)[0],
                RadialPairs().apply({"params": params["params"]["pairs"]}, *scaled.neighbours()))

    both, mlp, term = parts(params, obs)
    assert float(jnp.abs(term).max()) > 1e-2
    np.testing.assert_allclose(both, mlp + term, rtol=1e-5, atol=1e-6)
    assert nets.make("esp", pair_term="radial").module.pair_term == "radial"
    with pytest.raises(ValueError, match="pair_term.*none.*radial"):
        nets.make("mlp", pair_term="message")
    assert nets.make("graphsage", pair_term="radial").module.pair_term == "radial"
    assert nets.make("gcs", pair_term="radial").module.pair_term == "radial"
    with pytest.raises(ValueError, match="pair_term"):
        nets.make("hpn", pair_term="radial")
