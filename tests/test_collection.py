"""Resource Collection: mining, collisions, shaping, placement and termination against NumPy."""
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.envs.collection import Collection
from test_pursuit import random_orthogonal, square_group

CONFIGS = {
    "disk": dict(num_agents=6),
    "disk-original": dict(num_agents=6, shaping="distance", shaping_coef=0.01),
    "no-obstacles": dict(num_agents=5, num_obstacles=0),
    # tiny pools empty within the rollout; N > 16 takes the top_k neighbour path
    "square": dict(num_agents=18, arena="square", pool_capacity=6.0, comm_radius=30.0,
                   collision_penalty=0.5, collision_depth=1.5),
    # the penalty asks for a clearance of 1.5 beyond contact
    "margin": dict(num_agents=8, collision_margin=1.5, comm_radius=30.0),
}


@functools.lru_cache(maxsize=None)
def env_fns(name):
    env = Collection(**CONFIGS[name])
    return env, jax.jit(env.reset), jax.jit(env.step)


def np_reward(old, new, c):
    """Independent re-computation of one step's reward terms from the worlds before and after."""
    pos = np.asarray(new.pos, np.float64)
    pools, rem = np.asarray(new.pools, np.float64), np.asarray(old.remaining, np.float64)
    obstacles = np.asarray(new.obstacles, np.float64)
    mined, rem_new = 0.0, rem.copy()
    for k in range(c.num_pools):
        inside = [i for i in range(c.num_agents)
                  if np.linalg.norm(pos[i] - pools[k]) < c.pool_radius]
        take = min(len(inside) * c.mine_rate, rem[k])
        mined += take
        rem_new[k] -= take
    pairs = sum(np.linalg.norm(pos[i] - pos[j]) < 2 * c.agent_radius
                for i, j in itertools.combinations(range(c.num_agents), 2))
    hits = sum(any(np.linalg.norm(p - o) < c.agent_radius + c.obstacle_radius for o in obstacles)
               for p in pos)
    full = [k for k in range(c.num_pools) if rem_new[k] > 0] or list(range(c.num_pools))
    nearest = lambda ps: np.array([min(np.linalg.norm(p - pools[k]) for k in full) for p in ps])
    near = np.mean(nearest(pos))
    if c.shaping == "progress":       # distance closed towards the nearest pool's edge
        edge = lambda d: np.maximum(d - c.pool_radius, 0.0)
        own_shaping = edge(nearest(np.asarray(old.pos, np.float64))) - edge(nearest(pos))
    else:
        own_shaping = -nearest(pos) / c.num_agents
    cost = lambda d: (c.collision_penalty
                      + c.collision_depth * max(0.0, 1 - d / (2 * c.agent_radius)))
    penalised = lambda d: d < 2 * c.agent_radius + c.collision_margin
    paid = sum(cost(np.linalg.norm(pos[i] - pos[j]))
               for i, j in itertools.combinations(range(c.num_agents), 2)
               if penalised(np.linalg.norm(pos[i] - pos[j])))
    reward = mined - paid - hits + c.shaping_coef * own_shaping.sum()
    # each agent's share: what it mined, half of each of its collisions, its own obstacle hit
    # and its own shaping term
    agent = c.shaping_coef * own_shaping
    for k in range(c.num_pools):
        inside = [i for i in range(c.num_agents)
                  if np.linalg.norm(pos[i] - pools[k]) < c.pool_radius]
        for i in inside:
            agent[i] += min(len(inside) * c.mine_rate, rem[k]) / len(inside)
    for i, j in itertools.combinations(range(c.num_agents), 2):
        if penalised(np.linalg.norm(pos[i] - pos[j])):
            agent[i] -= 0.5 * cost(np.linalg.norm(pos[i] - pos[j]))
            agent[j] -= 0.5 * cost(np.linalg.norm(pos[i] - pos[j]))
    for i, p in enumerate(pos):
        agent[i] -= any(np.linalg.norm(p - o) < c.agent_radius + c.obstacle_radius
                        for o in obstacles)
    np.testing.assert_allclose(agent.sum(), reward, rtol=1e-9, atol=1e-9)
    return dict(reward=reward, agent_reward=agent, mined=mined, remaining=rem_new,
                agent_collisions=pairs, obstacle_collisions=hits, pool_dist=near)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_rollout_matches_numpy_and_conserves_units(name):
    env, reset, step = env_fns(name)
    c = env.config
    state = reset(jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    total_mined, seen = 0.0, {"mined": 0.0, "agent_collisions": 0.0, "obstacle_collisions": 0.0}
    for t in range(40):
        old = state.pipeline_state
        x = np.asarray(state.obs.x)
        near = x[:, :, 2:2 + c.num_pools]              # vectors to every pool
        target = near[np.arange(c.num_agents), :, np.argmin(np.linalg.norm(near, axis=1), 1)]
        action = target + rng.normal(size=target.shape) * (2.0 if t % 3 else 0.2)
        state = step(state, jnp.asarray(action, jnp.float32))
        want = np_reward(old, state.pipeline_state, c)
        np.testing.assert_allclose(float(state.reward), want["reward"], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(state.info["agent_reward"]), want["agent_reward"],
                                   rtol=1e-4, atol=1e-4)
        for key in ("mined", "agent_collisions", "obstacle_collisions", "pool_dist"):
            np.testing.assert_allclose(float(state.metrics[key]), want[key], rtol=1e-4, atol=1e-5)
            seen[key] = seen.get(key, 0.0) + float(state.metrics[key])
        rem = np.asarray(state.pipeline_state.remaining)
        np.testing.assert_allclose(rem, want["remaining"], atol=1e-4)
        assert np.all(rem >= 0) and np.all(rem <= c.pool_capacity)
        total_mined += float(state.metrics["mined"])
        np.testing.assert_allclose(total_mined + rem.sum(), c.num_pools * c.pool_capacity,
                                   rtol=1e-5)
        assert float(state.done) == float(np.all(rem <= 0))
        if state.done:
            break
    assert seen["mined"] > 0
    assert seen["agent_collisions"] + seen["obstacle_collisions"] > 0 or name == "no-obstacles"
    assert bool(state.done) == (name == "square")        # the tiny pools were all mined out
    check_obs(state, c)


def check_obs(state, c):
    w, o = state.pipeline_state, state.obs
    pos, pools = np.asarray(w.pos), np.asarray(w.pools)
    obst, rem = np.asarray(w.obstacles), np.asarray(w.remaining)
    if c.num_obstacles:
        to_obs = obst[None] - pos[:, None]
        d_obs = np.linalg.norm(to_obs, axis=-1)
        nearest, d_near = to_obs[np.arange(c.num_agents), d_obs.argmin(1)], d_obs.min(1)
    else:                       # no obstacle: zero vector, the arena's diameter
        nearest, d_near = np.zeros_like(pos), np.full(c.num_agents, 2.0 * c.arena_size)
    to_pool = pools[None] - pos[:, None]                                   # (N, K, 2)
    frac = np.tile(rem / c.pool_capacity, (c.num_agents, 1))
    if c.pool_order == "nearest":       # per agent: nearest first, empty pools last
        key = np.linalg.norm(to_pool, axis=-1) + np.where(rem > 0, 0.0, 1e6)[None]
        order = np.argsort(key, axis=1, kind="stable")
        to_pool = np.take_along_axis(to_pool, order[:, :, None], 1)
        frac = np.take_along_axis(frac, order, 1)
    want_x = np.concatenate([pos[..., None], np.asarray(w.vel)[..., None],
                             np.swapaxes(to_pool, 1, 2), nearest[..., None]], -1)
    np.testing.assert_allclose(o.x, want_x, atol=1e-4)
    inside = np.linalg.norm(pools[None] - pos[:, None], axis=-1) < c.pool_radius
    in_pool = np.any(inside & (rem > 0)[None], axis=1)
    unit = c.arena_size if c.obstacle_distance_unit == "arena" else 1.0
    want_h = np.concatenate([frac, in_pool[:, None], d_near[:, None] / unit], 1)
    np.testing.assert_allclose(o.h, want_h, atol=1e-4)
    np.testing.assert_allclose(o.state_scalar[c.num_pools + c.num_agents:], want_h[:, -1],
                               atol=1e-4)
    k = c.k_neighbours
    assert o.flat_vec.shape == (c.num_agents, 2 + 2 * k + c.num_pools + 1, 2)
    assert o.state_vec.shape == (2 * c.num_agents + c.num_pools + c.num_obstacles, 2)


def _crowd_state(env, reset, where, remaining):
    state = reset(jax.random.PRNGKey(2))
    w = state.pipeline_state
    pos = jnp.broadcast_to(where, w.pos.shape)
    return state.replace(pipeline_state=w.replace(
        pos=pos, vel=jnp.zeros_like(pos), remaining=jnp.asarray(remaining, jnp.float32)))


def test_crowded_pool_shares_what_remains_and_counts_pairs_once():
    env, reset, step = env_fns("disk")
    s0 = _crowd_state(env, reset, reset(jax.random.PRNGKey(2)).pipeline_state.pools[0],
                      [2.5, 800.0, 800.0])
    s1 = step(s0, jnp.zeros((6, 2)))
    assert float(s1.metrics["mined"]) == pytest.approx(2.5)
    np.testing.assert_array_equal(np.asarray(s1.pipeline_state.remaining), [0.0, 800.0, 800.0])
    assert float(s1.metrics["agent_collisions"]) == 15.0            # C(6, 2), coincident agents
    want = np_reward(s0.pipeline_state, s1.pipeline_state, env.config)
    np.testing.assert_allclose(float(s1.reward), want["reward"], rtol=1e-5)
    assert float(s1.done) == 0.0
    s2 = step(s1, jnp.zeros((6, 2)))                                # the pool is now empty
    assert float(s2.metrics["mined"]) == 0.0
    assert np.all(np.asarray(s2.pipeline_state.remaining) >= 0)
    for leaf in jax.tree.leaves((s1.obs, s2.obs, s1.metrics)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(s2.obs.h)[:, 3] == 0.0)                # not mining: pool empty


def test_emptying_the_last_pool_terminates():
    env, reset, step = env_fns("disk")
    s0 = _crowd_state(env, reset, reset(jax.random.PRNGKey(2)).pipeline_state.pools[1],
                      [0.0, 4.0, 0.0])
    s1 = step(s0, jnp.zeros((6, 2)))
    assert float(s1.metrics["mined"]) == 4.0 and float(s1.done) == 1.0


def test_lone_agent_mines_min_of_rate_and_remaining():
    env, reset, step = env_fns("disk")
    w = reset(jax.random.PRNGKey(2)).pipeline_state
    pos = jnp.broadcast_to(w.obstacles[0], w.pos.shape).at[0].set(w.pools[2])
    for remaining, mined, done in [(0.4, 0.4, 1.0), (800.0, 1.0, 0.0)]:
        s0 = _crowd_state(env, reset, w.pools[2], [0.0, 0.0, remaining])
        s0 = s0.replace(pipeline_state=s0.pipeline_state.replace(pos=pos))
        s1 = step(s0, jnp.zeros((6, 2)))
        assert float(s1.metrics["mined"]) == pytest.approx(mined)
        assert float(s1.done) == done
        assert float(s1.metrics["obstacle_collisions"]) == 5.0
        assert float(s1.metrics["agent_collisions"]) == 10.0
        want = np_reward(s0.pipeline_state, s1.pipeline_state, env.config)
        np.testing.assert_allclose(float(s1.reward), want["reward"], rtol=1e-5)


def test_margin_charges_a_close_pair_that_does_not_touch():
    """Two agents 2 r_a + 1 apart in a pool, the others far apart: a margin of 1.5 charges that
    pair once, which the contact metric does not count; without the margin nothing is charged."""
    rewards = {}
    for margin in (0.0, 1.5):
        env = Collection(num_agents=4, num_obstacles=0, collision_margin=margin)
        c = env.config
        state = jax.jit(env.reset)(jax.random.PRNGKey(2))
        w = state.pipeline_state
        pos = jnp.stack([w.pools[0], w.pools[0] + jnp.array([3.0, 0.0]), w.pools[1], w.pools[2]])
        s0 = state.replace(pipeline_state=w.replace(pos=pos, vel=jnp.zeros_like(pos)))
        s1 = jax.jit(env.step)(s0, jnp.zeros((c.num_agents, 2)))
        want = np_reward(s0.pipeline_state, s1.pipeline_state, c)
        np.testing.assert_allclose(float(s1.reward), want["reward"], rtol=1e-5)
        assert float(s1.metrics["agent_collisions"]) == 0.0
        rewards[margin] = float(s1.reward)
    assert rewards[0.0] - rewards[1.5] == pytest.approx(c.collision_penalty, rel=1e-5)


@pytest.mark.parametrize("arena", ["disk", "square"])
def test_placement_inside_and_without_overlap(arena):
    env = Collection(num_agents=4, arena=arena)
    c = env.config
    worlds = jax.jit(jax.vmap(env._init_world))(jax.random.split(jax.random.PRNGKey(5), 256))
    discs = np.concatenate([np.asarray(worlds.pools), np.asarray(worlds.obstacles)], axis=1)
    radii = np.asarray(c.disc_radii)
    gaps = np.linalg.norm(discs[:, :, None] - discs[:, None, :], axis=-1) - radii[:, None] - radii
    off = ~np.eye(len(radii), dtype=bool)
    assert gaps[:, off].min() >= c.placement_gap - 1e-4
    reach = (np.linalg.norm(discs, axis=-1) if arena == "disk" else np.abs(discs).max(-1)) + radii
    assert reach.max() <= c.arena_size + 1e-4
    assert np.unique(discs[:, 0, 0]).size == 256                      # fresh layouts per key


def test_invalid_config_names_the_field():
    with pytest.raises(ValueError, match="num_pools"):
        Collection(num_pools=40)
    with pytest.raises(ValueError, match="pool_radius"):
        Collection(pool_radius=60.0)
    with pytest.raises(ValueError, match="arena"):
        Collection(arena="torus")
    for field, value in [("num_obstacles", -1), ("pool_capacity", 0.0), ("agent_radius", 0.0),
                         ("shaping_coef", -0.1), ("shaping", "potential"), ("placement_candidates", 0),
                         ("placement_max_fill", 1.0), ("obstacle_distance_unit", "km"),
                         ("collision_margin", -0.5)]:
        with pytest.raises(ValueError, match=field):
            Collection(**{field: value})
    Collection(num_pools=6, num_obstacles=0)                           # dense but feasible


def test_obstacle_distance_unit_only_rescales_that_scalar():
    key, world_env = jax.random.PRNGKey(3), Collection(num_agents=4, obstacle_distance_unit="world")
    arena, world = jax.jit(Collection(num_agents=4).reset)(key), jax.jit(world_env.reset)(key)
    check_obs(world, world_env.config)
    arena, world = jax.device_get((arena, world))                   # compared in NumPy
    np.testing.assert_allclose(world.obs.h[:, -1], arena.obs.h[:, -1] * 50.0, rtol=1e-6)
    np.testing.assert_array_equal(world.obs.h[:, :-1], arena.obs.h[:, :-1])
    np.testing.assert_array_equal(world.obs.x, arena.obs.x)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_step_is_equivariant(name):
    """Disk: random rotation and reflection; square: its 8 symmetries (spec symmetry contract)."""
    env, reset, step = env_fns(name)
    qs = random_orthogonal(1) if name == "disk" else square_group()
    rng = np.random.default_rng(6)
    state = reset(jax.random.PRNGKey(4))
    w = state.pipeline_state      # agents scattered around pool 0 so that some mine
    pos = w.pools[0] + jnp.asarray(rng.normal(size=w.pos.shape) * 4.0, jnp.float32)
    state = state.replace(pipeline_state=w.replace(pos=pos))
    action = jnp.asarray(rng.normal(size=w.pos.shape), jnp.float32)
    base = step(state, action)
    assert float(base.metrics["mined"]) > 0
    for q in qs:
        out = step(state.replace(pipeline_state=state.pipeline_state.transform(q)), action @ q.T)
        for a, b in zip(jax.tree.leaves(out.pipeline_state),
                        jax.tree.leaves(base.pipeline_state.transform(q))):
            np.testing.assert_allclose(a, b, atol=1e-4)
        for a, b in zip(jax.tree.leaves(out.obs), jax.tree.leaves(base.obs.transform(q))):
            np.testing.assert_allclose(a, b, atol=1e-4)
        np.testing.assert_allclose(out.reward, base.reward, atol=1e-4)
        for key in env.metric_names:
            np.testing.assert_allclose(out.metrics[key], base.metrics[key], atol=1e-4)
