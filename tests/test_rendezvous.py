"""Rendezvous against a plain NumPy re-implementation of the spec; edge cases and determinism."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import envs
from hepn_jax.envs import geometry as geo

from fastjit import optimized_jit


def np_step(pos, vel, u, c):
    """The spec's dynamics, one agent at a time, written independently of the library."""
    pos, vel = pos.astype(np.float64).copy(), vel.astype(np.float64).copy()
    for i in range(len(pos)):
        a = u[i] / max(1.0, np.linalg.norm(u[i]))
        for _ in range(c.substeps):
            vel[i] = (1 - c.damping) * vel[i] + c.accel * a * c.dt
            speed = np.linalg.norm(vel[i])
            if speed > c.max_speed:
                vel[i] *= c.max_speed / speed
            pos[i] = pos[i] + vel[i] * c.dt
            r = np.linalg.norm(pos[i])
            if c.arena == "disk" and r > c.arena_size:
                normal = pos[i] / r
                pos[i] = normal * c.arena_size
                out = vel[i] @ normal
                if out > 0:
                    vel[i] -= out * normal
            if c.arena == "square":
                for d in range(len(pos[i])):
                    if abs(pos[i][d]) > c.arena_size:
                        if pos[i][d] * vel[i][d] > 0:
                            vel[i][d] = 0.0
                        pos[i][d] = np.clip(pos[i][d], -c.arena_size, c.arena_size)
    return pos, vel


def np_reward_metrics_obs(pos, vel, u, c):
    n = len(pos)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    iu = np.triu_indices(n, 1)
    sq = np.array([min(1.0, 1.0 / max(np.linalg.norm(x), 1e-12)) ** 2 * (x @ x) for x in u])
    reward = -np.mean(np.minimum(d[iu], c.comm_radius) / c.comm_radius) \
        - c.action_penalty * np.sum(sq) / u.size
    adj = ((d < c.comm_radius) & ~np.eye(n, dtype=bool)).astype(float)
    k = min(n - 1, c.max_neighbours)
    rows = []
    for i in range(n):
        others = [j for j in np.argsort(d[i], kind="stable") if j != i and adj[i, j]]
        rows.append((others + [None] * k)[:k])
    h = np.stack([np.linalg.norm(vel, axis=-1), adj.sum(1) / (n - 1)], -1)
    metrics = {"pairwise_distance_sum": d[iu].sum(), "mean_pairwise_distance": d[iu].mean(),
               "max_pairwise_distance": d.max(),
               "mean_neighbour_fraction": adj.sum() / (n * (n - 1)),
               "mean_speed": np.linalg.norm(vel, axis=-1).mean()}
    return reward, metrics, adj, h, rows


@pytest.mark.parametrize("n_agents, dim, arena, size", [
    (7, 2, "disk", 6.0), (13, 2, "square", 30.0), (5, 3, "disk", 10.0)])
def test_step_reward_metrics_obs_match_numpy(n_agents, dim, arena, size):
    env = envs.make("rendezvous", num_agents=n_agents, dim=dim, arena=arena, arena_size=size,
                    max_neighbours=8)
    c = env.config
    rng = np.random.default_rng(n_agents)
    state = jax.jit(env.reset)(jax.random.PRNGKey(n_agents))
    vel0 = rng.normal(size=(n_agents, dim)).astype(np.float32) * 4
    state = state.replace(pipeline_state=state.pipeline_state.replace(vel=jnp.asarray(vel0)))
    u = (rng.normal(size=(n_agents, dim)) * 1.5).astype(np.float32)
    nxt = jax.jit(env.step)(state, jnp.asarray(u))
    pos, vel = np_step(np.asarray(state.pipeline_state.pos), vel0, u, c)
    np.testing.assert_allclose(nxt.pipeline_state.pos, pos, atol=2e-4)
    np.testing.assert_allclose(nxt.pipeline_state.vel, vel, atol=2e-4)
    assert int(nxt.pipeline_state.t) == 1
    reward, metrics, adj, h, rows = np_reward_metrics_obs(pos, vel, u, c)
    np.testing.assert_allclose(nxt.reward, reward, rtol=1e-5, atol=1e-6)
    # each agent's share: half of the capped terms of its pairs, its own action penalty
    capped = np.minimum(np.linalg.norm(pos[:, None] - pos[None], axis=-1), c.comm_radius)
    sq = np.array([min(1.0, 1.0 / max(np.linalg.norm(x), 1e-12)) ** 2 * (x @ x) for x in u])
    pairs = n_agents * (n_agents - 1) / 2
    share = -0.5 * capped.sum(1) / c.comm_radius / pairs - c.action_penalty * sq / u.size
    np.testing.assert_allclose(nxt.info["agent_reward"], share, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(share.sum(), reward, rtol=1e-9)
    assert float(nxt.done) == 0.0
    for name, value in metrics.items():
        np.testing.assert_allclose(nxt.metrics[name], value, rtol=1e-4, err_msg=name)
    obs = nxt.obs
    np.testing.assert_array_equal(obs.adj, adj)
    np.testing.assert_allclose(obs.h, h, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(obs.x[..., 0], pos, atol=2e-4)
    np.testing.assert_allclose(obs.x[..., 1], vel, atol=2e-4)
    k = min(n_agents - 1, 8)
    assert obs.flat_vec.shape == (n_agents, 2 + 2 * k, dim)
    assert obs.flat_scalar.shape == (n_agents, 2 + k)
    for i, row in enumerate(rows):
        for slot, j in enumerate(row):
            rel_p, rel_v = obs.flat_vec[i, 2 + slot], obs.flat_vec[i, 2 + k + slot]
            if j is None:
                assert obs.flat_scalar[i, 2 + slot] == 0.0
                np.testing.assert_array_equal(rel_p, 0.0)
                np.testing.assert_array_equal(rel_v, 0.0)
            else:
                assert obs.flat_scalar[i, 2 + slot] == 1.0
                np.testing.assert_allclose(rel_p, pos[j] - pos[i], atol=3e-4)
                np.testing.assert_allclose(rel_v, vel[j] - vel[i], atol=3e-4)
    np.testing.assert_allclose(obs.state, np.concatenate([pos.ravel(), vel.ravel(), h.ravel()]),
                               atol=3e-4)


def test_coincident_agents_no_nan():
    env = envs.make("rendezvous", num_agents=4)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    world = state.pipeline_state.replace(pos=jnp.zeros((4, 2)))
    state = state.replace(pipeline_state=world)
    nxt = jax.jit(env.step)(state, jnp.zeros((4, 2)))
    for leaf in jax.tree.leaves(nxt):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(leaf))
    np.testing.assert_allclose(nxt.reward, 0.0, atol=1e-7)           # all gathered, no action
    assert float(nxt.metrics["pairwise_distance_sum"]) == 0.0

    def reward_of(pos, action):
        return env.step(state.replace(pipeline_state=world.replace(pos=pos)), action).reward

    zeros = jnp.zeros((4, 2))
    g_pos, g_act = optimized_jit(jax.grad(reward_of, argnums=(0, 1)))(zeros, zeros)
    assert np.all(np.isfinite(g_pos)) and np.all(np.isfinite(g_act))


def test_same_key_bit_identical_trajectories():
    env = envs.make("rendezvous", num_agents=6)

    def policy(obs, key):
        return jax.random.normal(key, (6, 2)) - 0.1 * obs.x[..., 0]

    run = jax.jit(lambda k: envs.rollout(env, policy, k, num_steps=40))
    a, b, other = run(jax.random.PRNGKey(5)), run(jax.random.PRNGKey(5)), run(jax.random.PRNGKey(6))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.worlds.pos, other.worlds.pos)
    assert a.worlds.pos.shape == (41, 6, 2) and a.reward.shape == (40,)
    np.testing.assert_array_equal(a.worlds.t, np.arange(41))
    np.testing.assert_array_equal(a.alive, 1.0)                      # no termination
    # A policy pulling every agent to the centroid gathers the swarm.
    gather = jax.jit(lambda k: envs.rollout(
        env, lambda o, _: jnp.mean(o.x[..., 0], 0) - o.x[..., 0], k, num_steps=120))(
        jax.random.PRNGKey(5))
    assert gather.metrics["pairwise_distance_sum"][-1] < 0.2 * gather.metrics[
        "pairwise_distance_sum"][0]
    assert gather.reward[-1] > gather.reward[0]


@pytest.mark.parametrize("n_agents", [2, 100])
def test_extreme_swarm_sizes(n_agents):
    env = envs.make("rendezvous", num_agents=n_agents)
    wrapped = envs.TrainingWrapper(env, episode_length=2)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    state = jax.jit(wrapped.reset)(keys)
    state = jax.jit(wrapped.step)(state, jnp.ones((3, n_agents, 2)))
    k = min(n_agents - 1, 10)
    assert state.obs.flat_vec.shape == (3, n_agents, 2 + 2 * k, 2)
    assert state.obs.flat_scalar.shape == (3, n_agents, 2 + k)
    assert np.all(np.isfinite(state.obs.flat)) and np.all(np.isfinite(state.reward))
    # The valid flags count min(degree, k) neighbours and rows are sorted by distance.
    valid = np.asarray(state.obs.flat_scalar[..., 2:])
    degree = np.asarray(state.obs.adj).sum(-1)
    np.testing.assert_array_equal(valid.sum(-1), np.minimum(degree, k))
    dist = np.linalg.norm(np.asarray(state.obs.flat_vec[:, :, 2:2 + k]), axis=-1)
    dist = np.where(valid > 0, dist, np.inf)
    assert np.all(np.diff(dist, axis=-1)[np.isfinite(np.diff(dist, axis=-1))] >= -1e-4)


@pytest.mark.parametrize("arena", ["disk", "torus"])
def test_rank_search_gives_top_k_tables(arena):
    """Comparison ranks and lax.top_k give identical idx, rel and valid, ties included, with
    both layouts of the rank reductions (N <= RANK_MIDDLE_AXIS_MAX and above)."""
    rng = np.random.default_rng(0)
    for n, k in [(2, 1), (10, 9), (16, 10), (17, 10), (25, 10), (33, 10)]:
        pos = rng.uniform(-50, 50, (64, n, 2)).astype(np.float32)
        pos[:8, 1] = pos[:8, 0]                                       # coincident agents
        pos[8:16] = np.round(pos[8:16] / 20) * 20                     # lattice: exact ties

        @jax.jit                                          # one program per size, not per op
        @jax.vmap
        def search(p):
            diff, dist = geo.pairwise(p, arena, 50.0)
            adj = geo.comm_graph(dist, 40.0)
            return [geo.nearest_neighbours(diff, dist, adj, k, s)
                    for s in ("rank", "top_k", "auto")]

        tables = search(jnp.asarray(pos))
        for got in tables[::2]:
            for x, y in zip(got, tables[1]):
                np.testing.assert_array_equal(x, y)
        assert 0 < float(tables[0][2].mean()) < 1                    # some slots padded
    diff, dist = geo.pairwise(jnp.asarray(pos[0]), arena, 50.0)
    with pytest.raises(ValueError, match="neighbour_search"):
        geo.nearest_neighbours(diff, dist, geo.comm_graph(dist, 40.0), 2, "sort")


@pytest.mark.parametrize("comm_global", [False, True])
def test_neighbour_table_is_the_nearest_neighbours_of_the_graph(comm_global):
    """neighbour_table's rows are nearest_neighbours' of the comm graph, and both are NumPy's
    stable sort of the distances over the graph's edges (ties to the lower index), with
    coincident agents, exact ties and agents on the radius."""
    rng = np.random.default_rng(1)
    pos = rng.uniform(-50, 50, (64, 10, 2)).astype(np.float32)
    pos[:8, 1] = pos[:8, 0]
    pos[8:16] = np.round(pos[8:16] / 20) * 20          # lattice: distances 20, 40 = the radius
    vel = rng.normal(size=pos.shape).astype(np.float32)

    @jax.jit
    @jax.vmap
    def tables(p, v):
        diff, dist = geo.pairwise(p, "disk", 50.0)
        adj = geo.comm_graph(dist, 40.0, comm_global)
        idx, rel, valid = geo.nearest_neighbours(diff, dist, adj, 9)
        table = geo.neighbour_table(p, v, arena="disk", size=50.0, comm_radius=40.0,
                                    comm_global=comm_global, k=9)
        return dist, idx, (adj, rel, valid), table

    dist, idx, ref, table = tables(jnp.asarray(pos), jnp.asarray(vel))
    for want, got in zip(ref, (table[1], table[2], table[4])):
        np.testing.assert_array_equal(want, got)
    key = np.where((np.asarray(ref[0]) > 0) & ~np.eye(10, dtype=bool), np.asarray(dist), np.inf)
    order = np.argsort(key, axis=-1, kind="stable")[..., :9]
    valid = np.take_along_axis(np.isfinite(key), order, axis=-1)
    np.testing.assert_array_equal(np.asarray(ref[2]), valid.astype(np.float32))
    np.testing.assert_array_equal(np.where(valid, np.asarray(idx), -1), np.where(valid, order, -1))
    assert 0 < float(ref[2].mean()) <= 1 and (comm_global or float(ref[2].mean()) < 1)


def test_invalid_rendezvous_fields():
    with pytest.raises(ValueError, match="action_penalty"):
        envs.make("rendezvous", action_penalty=-1.0)
    with pytest.raises(ValueError, match="dim"):
        envs.make("rendezvous", dim=4)
