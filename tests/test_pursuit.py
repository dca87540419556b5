"""Pursuit: dynamics, reward, metrics and observations against plain NumPy re-computations."""
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.envs.pursuit import Pursuit, PursuitConfig, PursuitWorld, evader_direction
from test_evader import oracle

ORIGINAL = dict(reward="nearest", evader_visibility="local", distance_unit="world")
CONFIGS = {  # name: overrides; small N, the rank path (N > 10) and the top_k path (N > 16);
    # the defaults (distance reward, global sighting) and the original rules
    "disk": dict(num_agents=6),
    "disk-original": dict(num_agents=6, **ORIGINAL),
    "torus": dict(num_agents=12, arena="torus", reward_norm="global", **ORIGINAL),
    "square": dict(num_agents=20, arena="square", comm_radius=30.0, evader_visibility="local",
                   observe_ring=True),
    "disk-cell": dict(num_agents=6, cell_coef=2.0, surround_coef=0.5, ring_coef=1.5,
                      observe_ring=True, comm_radius=30.0, push_coef=2.0),
    "torus-cell": dict(num_agents=12, arena="torus", cell_coef=1.0, cell_rays=16, ring_coef=0.5,
                       push_coef=1.0),
    # each episode's evader speed drawn from [0.5, 2]
    "disk-speeds": dict(num_agents=6, evader_speed_min=0.5, push_coef=1.0),
}


def np_arena_area(c):
    return math.pi * c.arena_size ** 2 if c.arena == "disk" else 4 * c.arena_size ** 2


def np_cell(rel, evader, c):
    """The evader's cell along c.cell_rays rays (docs/tasks.md), one ray and one pursuer at a
    time."""
    g = -rel
    start = g[np.argmin(np.linalg.norm(g, axis=-1))]
    start = start / np.linalg.norm(start)
    area = 0.0
    for k in range(c.cell_rays):
        th = 2 * math.pi * k / c.cell_rays
        u = math.cos(th) * start + math.sin(th) * np.array([-start[1], start[0]])
        if c.arena == "disk":        # |evader + t u| = R
            b = evader @ u
            wall = -b + math.sqrt(b * b - evader @ evader + c.arena_size ** 2)
        else:                        # square walls, or the torus box around the evader
            centre = evader if c.arena == "square" else np.zeros(2)
            wall = min((c.arena_size - np.sign(u[a]) * centre[a]) / abs(u[a])
                       for a in range(2) if abs(u[a]) > 1e-12)
        best = min([gi @ gi / (2 * (u @ gi)) for gi in g if u @ gi > 0] + [wall])
        area += best ** 2 * math.pi / c.cell_rays
    return area


def np_one_sided(rel):
    away = -rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    return np.linalg.norm(away.mean(0))


def np_ring(rel):
    """|g_ccw - g_cw| / (2 pi) per pursuer: the bearings around the evader sorted, each
    pursuer's gaps to the next one along the sorted circle on either side."""
    bearing = np.arctan2(-rel[:, 1], -rel[:, 0])
    order = np.argsort(bearing)
    s = bearing[order]
    ahead = np.diff(np.append(s, s[0] + 2 * math.pi))      # sorted k -> k + 1 (ccw)
    behind = np.roll(ahead, 1)                              # k - 1 -> k
    out = np.empty(len(rel))
    out[order] = np.abs(ahead - behind) / (2 * math.pi)
    return out


def np_push(old, new, c):
    """Each pursuer's difference to the others' distance term: the evader's move recomputed
    with that pursuer left out of the pursuer list (the evader oracle of test_evader)."""
    n = c.num_agents
    others = lambda e, i: sum(np.linalg.norm(np_wrap(e - new["pos"][j], c)) for j in range(n)
                              if j != i)
    out = np.zeros(n)
    for i in range(n):
        rest = np.delete(old["pos"], i, axis=0)
        d = oracle(old["evader"], rest, c.arena, c.arena_size, c.evader_sense_radius,
                   c.max_candidates)
        e_cf, _ = np_boundary(old["evader"] + old["speed"] * d, np.zeros(2), c)
        out[i] = (others(e_cf, i) - others(new["evader"], i)) / (n * c.arena_size)
    return out


def np_reward(dist, c, rel=None, evader=None):
    """The team reward of docs/tasks.md from the pursuer-to-evader vectors e - x_i."""
    if c.reward == "distance":
        out = -dist.mean() / c.arena_size + c.capture_reward * float(dist.min() < c.capture_radius)
        if c.surround_coef:
            out -= c.surround_coef * np_one_sided(rel)
        if c.cell_coef:
            out -= c.cell_coef * np_cell(rel, evader, c) / np_arena_area(c)
        if c.ring_coef:
            out -= c.ring_coef * np_ring(rel).mean()
        return out
    big_r = c.evader_sense_radius if c.reward_norm == "sense" else {
        "disk": 2 * c.arena_size, "square": 2 * math.sqrt(2) * c.arena_size,
        "torus": math.sqrt(2) * c.arena_size}[c.arena]
    return -min(dist.min(), big_r) / big_r


@functools.lru_cache(maxsize=None)
def env_fns(name):
    env = Pursuit(**CONFIGS[name])
    return env, jax.jit(env.reset), jax.jit(env.step)


# ----------------------------------------------------------------------------- numpy reference
def np_wrap(d, c):
    return d - 2 * c.arena_size * np.round(d / (2 * c.arena_size)) if c.arena == "torus" else d


def np_boundary(x, v, c):
    x, v = x.copy(), v.copy()
    if c.arena == "disk":
        r = np.linalg.norm(x, axis=-1, keepdims=True)
        out = r > c.arena_size
        nrm = x / np.maximum(r, 1e-12)
        x = np.where(out, nrm * c.arena_size, x)
        vo = np.sum(v * nrm, -1, keepdims=True)
        v = np.where(out & (vo > 0), v - vo * nrm, v)
    elif c.arena == "square":
        hi, lo = x > c.arena_size, x < -c.arena_size
        x = np.clip(x, -c.arena_size, c.arena_size)
        v = np.where((hi & (v > 0)) | (lo & (v < 0)), 0.0, v)
    else:
        x = np.mod(x + c.arena_size, 2 * c.arena_size) - c.arena_size
    return x, v


def np_integrate(x, v, a, c):
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    u = a * np.minimum(1.0, 1.0 / np.maximum(na, 1e-12))
    for _ in range(c.substeps):
        v = (1 - c.damping) * v + c.accel * u * c.dt
        s = np.linalg.norm(v, axis=-1, keepdims=True)
        v = v * np.minimum(1.0, c.max_speed / np.maximum(s, 1e-12))
        x, v = np_boundary(x + v * c.dt, v, c)
    return x, v


def np_world(state, c):
    """The world as NumPy arrays, with this episode's evader speed under "speed"."""
    w = state.pipeline_state
    out = {k: np.asarray(getattr(w, k), np.float64) for k in ("pos", "vel", "evader")}
    out["speed"] = c.evader_speed if w.evader_speed is None else float(w.evader_speed)
    return out


# ----------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_rollout_matches_numpy(name):
    env, reset, step = env_fns(name)
    c = env.config
    rng = np.random.default_rng(0)
    state = reset(jax.random.PRNGKey(3))
    # start close so the evader is in range and moves
    w = state.pipeline_state
    state = state.replace(pipeline_state=w.replace(evader=w.pos[0] + jnp.array([6.0, -3.0])))
    moved = 0
    for _ in range(12):
        old = np_world(state, c)
        action = rng.normal(size=(c.num_agents, 2)).astype(np.float32) * 1.5
        state = step(state, jnp.asarray(action))
        new = np_world(state, c)
        d = oracle(old["evader"], old["pos"], c.arena, c.arena_size, c.evader_sense_radius,
                   c.max_candidates)
        moved += np.any(d != 0)
        want_e, _ = np_boundary(old["evader"] + old["speed"] * d, np.zeros(2), c)
        np.testing.assert_allclose(new["evader"], want_e, atol=1e-3)
        want_x, want_v = np_integrate(old["pos"], old["vel"], action.astype(np.float64), c)
        np.testing.assert_allclose(new["pos"], want_x, atol=1e-3)
        np.testing.assert_allclose(new["vel"], want_v, atol=1e-3)
        rel = np_wrap(new["evader"] - new["pos"], c)
        dist = np.linalg.norm(rel, axis=-1)
        np.testing.assert_allclose(float(state.reward), np_reward(dist, c, rel, new["evader"]),
                                   rtol=1e-4, atol=1e-6)
        if c.reward == "distance":
            area = np_cell(rel, new["evader"], c)
            shared = (c.capture_reward * float(dist.min() < c.capture_radius)
                      - c.surround_coef * np_one_sided(rel) - c.cell_coef * area / np_arena_area(c))
            own = -dist / c.arena_size - c.ring_coef * np_ring(rel)
            share = (own + shared) / c.num_agents + c.push_coef * np_push(old, new, c)
            np.testing.assert_allclose(float(state.metrics["cell_area"]),
                                       area / np_arena_area(c), rtol=1e-3, atol=1e-6)
        else:
            share = np.full(c.num_agents, np_reward(dist, c) / c.num_agents)
        np.testing.assert_allclose(np.asarray(state.info["agent_reward"]), share, rtol=1e-4,
                                   atol=1e-6)
        m = state.metrics
        np.testing.assert_allclose([m["d_min"], m["d_max"], m["d_mean"]],
                                   [dist.min(), dist.max(), dist.mean()], rtol=1e-4)
        assert float(m["captures"]) == float(dist.min() < 1.0) == float(state.done)
    assert moved >= 3
    check_obs(state, c)


def check_obs(state, c):
    w, o = np_world(state, c), state.obs
    pos, vel = w["pos"], w["vel"]
    to_e = np_wrap(w["evader"] - pos, c)
    d_e = np.linalg.norm(to_e, axis=-1)
    if c.evader_visibility == "global":
        seen, d_obs = np.ones_like(d_e, bool), d_e
    else:
        seen, d_obs = d_e < c.pursuer_sense_radius, np.minimum(d_e, c.pursuer_sense_radius)
    if c.distance_unit == "arena":
        d_obs = d_obs / c.arena_size
    np.testing.assert_allclose(o.x[..., 0], pos, atol=1e-5)
    np.testing.assert_allclose(o.x[..., 1], vel, atol=1e-5)
    np.testing.assert_allclose(o.x[..., 2], to_e * seen[:, None], atol=1e-4)
    np.testing.assert_allclose(o.h, np.stack([seen, d_obs], 1), atol=1e-4)
    diff = np_wrap(pos[None, :, :] - pos[:, None, :], c)
    dist = np.linalg.norm(diff, axis=-1)
    adj = (dist < c.comm_radius) & ~np.eye(c.num_agents, dtype=bool)
    np.testing.assert_array_equal(np.asarray(o.adj), adj.astype(np.float32))
    k = c.k_neighbours
    for i in range(c.num_agents):
        nbrs = [j for j in np.argsort(np.where(adj[i], dist[i], np.inf), kind="stable")
                if adj[i, j]][:k]
        rel = np.zeros((k, 2))
        rel[:len(nbrs)] = diff[i, nbrs]
        np.testing.assert_allclose(o.flat_vec[i, 2:2 + k], rel, atol=1e-4)
        np.testing.assert_allclose(o.flat_scalar[i, 2:], np.arange(k) < len(nbrs))
        if c.observe_ring:
            np.testing.assert_allclose(o.x[i, :, 3], np_ring_midpoint(to_e[i], diff[i, nbrs])
                                       * seen[i], atol=1e-3)
    np.testing.assert_allclose(o.flat_vec[:, 2 * k + 2:], np.swapaxes(o.x[..., 2:], 1, 2),
                               atol=1e-6)
    assert o.state.shape == ((2 * c.num_agents + 1) * 2 + 2 * c.num_agents,)


def np_ring_midpoint(to_e, rel):
    """Pursuer i's move to halfway between its angular neighbours on its circle around the
    evader: the gaps from the sorted bearings of the neighbours it sees (rel = x_j - x_i)."""
    if len(rel) == 0:
        return np.zeros(2)
    away = -to_e
    a = math.atan2(away[1], away[0])
    ccw = sorted((math.atan2(*(away + r)[::-1]) - a) % (2 * math.pi) for r in rel)
    turn = 0.5 * (ccw[0] - (2 * math.pi - ccw[-1]))
    radius = np.linalg.norm(away)
    return radius * np.array([math.cos(a + turn), math.sin(a + turn)]) - away


def _custom_state(env, reset, pos, evader):
    state = reset(jax.random.PRNGKey(0))
    pos = jnp.asarray(pos, jnp.float32)
    world = PursuitWorld(pos=pos, vel=jnp.zeros_like(pos), evader=jnp.asarray(evader, jnp.float32),
                         evader_vel=jnp.zeros(2), t=jnp.zeros((), jnp.int32))
    return state.replace(pipeline_state=world)


def test_capture_terminates_and_is_counted():
    env, reset, step = env_fns("disk")
    # evader between a pursuer at 0.6 and one at -2.2: it flees 2 units into the second one
    pos = [[0.6, 0.0], [-2.2, 0.0], [30.0, 30.0], [-30.0, 30.0], [30.0, -30.0], [-30.0, -30.0]]
    state = step(_custom_state(env, reset, pos, [0.0, 0.0]), jnp.zeros((6, 2)))
    np.testing.assert_allclose(np.asarray(state.pipeline_state.evader), [-2.0, 0.0], atol=1e-5)
    assert float(state.done) == 1.0 and float(state.metrics["captures"]) == 1.0
    np.testing.assert_allclose(float(state.metrics["d_min"]), 0.2, atol=1e-5)
    dist = np.linalg.norm(np.asarray(pos) - [-2.0, 0.0], axis=-1)
    np.testing.assert_allclose(float(state.reward), 10.0 - dist.mean() / 50.0, atol=1e-5)
    env_o, reset_o, step_o = env_fns("disk-original")
    state = step_o(_custom_state(env_o, reset_o, pos, [0.0, 0.0]), jnp.zeros((6, 2)))
    np.testing.assert_allclose(float(state.reward), -0.2 / 20.0, atol=1e-6)
    far = step(_custom_state(env, reset, pos[2:] + [[40.0, 0.0], [-40.0, 0.0]], [0.0, 0.0]),
               jnp.zeros((6, 2)))
    assert float(far.done) == 0.0 and float(far.metrics["captures"]) == 0.0


def test_coincident_pursuers_give_no_nan():
    env, reset, step = env_fns("disk")
    on_evader = step(_custom_state(env, reset, [[1.0, 2.0]] * 6, [1.0, 2.0]), jnp.zeros((6, 2)))
    assert float(on_evader.done) == 1.0
    np.testing.assert_allclose(np.asarray(on_evader.pipeline_state.evader), [1.0, 2.0])
    stacked = step(_custom_state(env, reset, [[4.0, 0.0]] * 6, [0.0, 0.0]), jnp.ones((6, 2)))
    np.testing.assert_allclose(np.asarray(stacked.pipeline_state.evader), [-2.0, 0.0], atol=1e-5)
    for s in (on_evader, stacked):
        for leaf in jax.tree.leaves((s.obs, s.reward, s.metrics, s.pipeline_state)):
            assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.parametrize("field,value", [
    ("dim", 3), ("arena", "hex"), ("reward_norm", "diameter"), ("evader_speed", 0.0),
    ("evader_sense_radius", -1.0), ("pursuer_sense_radius", 0.0), ("capture_radius", 0.0),
    ("max_candidates", 0), ("num_agents", 1), ("reward", "capped"), ("capture_reward", -1.0),
    ("evader_visibility", "radius"), ("distance_unit", "metre"), ("cell_coef", -1.0),
    ("ring_coef", -0.5), ("ring_start", 1.5), ("ring_start_radius", 0.0),
    ("push_coef", -1.0), ("cell_rays", 5), ("cell_rays", 2), ("evader_speed_min", 0.0),
    ("evader_speed_min", 2.5)])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Pursuit(**{field: value})


def test_ring_imbalance_is_zero_on_any_even_ring_and_grows_when_one_sided():
    from hepn_jax.envs.pursuit import ring_imbalance
    rng = np.random.default_rng(0)
    angles = 2 * np.pi * np.arange(7) / 7 + 0.3
    radii = rng.uniform(2, 30, 7)                            # any distances
    even = -np.stack([np.cos(angles), np.sin(angles)], -1) * radii[:, None]   # e - x_i
    np.testing.assert_allclose(ring_imbalance(jnp.asarray(even, jnp.float32)), 0, atol=1e-5)
    side = -np.stack([np.cos(angles / 4), np.sin(angles / 4)], -1) * radii[:, None]
    got = np.asarray(ring_imbalance(jnp.asarray(side, jnp.float32)))
    np.testing.assert_allclose(got, np_ring(side), atol=1e-5)
    assert got.max() > 0.5                                   # the two ends face the open side
    rel = rng.normal(size=(9, 2)) * 10
    np.testing.assert_allclose(ring_imbalance(jnp.asarray(rel, jnp.float32)), np_ring(rel),
                               atol=1e-5)


def test_ring_start_places_the_pursuers_evenly_around_the_evader():
    from hepn_jax.envs.pursuit import ring_imbalance
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    uniform = jax.vmap(Pursuit(num_agents=8).reset)(keys)
    never = jax.vmap(Pursuit(num_agents=8, ring_start=0.0, ring_start_radius=12.0).reset)(keys)
    np.testing.assert_array_equal(uniform.obs.x, never.obs.x)       # 0: the uniform starts
    half = jax.vmap(Pursuit(num_agents=8, ring_start=0.5, ring_start_radius=12.0).reset)(keys)
    d = np.linalg.norm(np.asarray(half.obs.x[..., 2]), axis=-1)     # (64, 8)
    ring = np.ptp(d, axis=1) < 1e-3
    assert 16 <= ring.sum() <= 48                                   # about half of the starts
    assert np.all((d[ring] >= 3.0 - 1e-4) & (d[ring] <= 12.0 + 1e-4))
    imbalance = jax.vmap(ring_imbalance)(half.obs.x[..., 2])
    assert float(np.max(np.asarray(imbalance)[ring])) <= 0.8 / 8 + 1e-4    # jitter <= 0.2 slot
    centre = np.asarray(half.pipeline_state.evader)[ring]
    assert np.all(np.linalg.norm(centre, axis=-1) <= 50.0 - 12.0 + 1e-4)
    np.testing.assert_array_equal(np.asarray(half.obs.x)[~ring], np.asarray(uniform.obs.x)[~ring])
    with pytest.raises(ValueError, match="ring_start_radius"):
        Pursuit(ring_start=0.5, ring_start_radius=50.0)


def test_reward_normalisers():
    assert PursuitConfig().reward_radius == 20.0
    assert PursuitConfig(reward_norm="global").reward_radius == 100.0
    assert PursuitConfig(reward_norm="global", arena="square").reward_radius == pytest.approx(
        100 * math.sqrt(2))
    with pytest.raises(ValueError, match="evader_direction|arena"):
        evader_direction(jnp.zeros(2), jnp.ones((3, 2)), arena="hex")


def square_group():
    """The 8 symmetries of the square: signed permutation matrices."""
    mats = []
    for perm in ([0, 1], [1, 0]):
        for signs in itertools.product([1.0, -1.0], repeat=2):
            mats.append(np.eye(2)[perm] * np.array(signs)[:, None])
    return [jnp.asarray(m, jnp.float32) for m in mats]


def random_orthogonal(seed):
    rng = np.random.default_rng(seed)
    out = []
    for det in (1, -1):
        q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
        if np.sign(np.linalg.det(q)) != det:
            q = q @ np.diag([1.0, -1.0])
        out.append(jnp.asarray(q, jnp.float32))
    return out


def assert_step_equivariant(env, reset, step, qs, atol):
    rng = np.random.default_rng(4)
    state = reset(jax.random.PRNGKey(9))
    w = state.pipeline_state
    state = state.replace(pipeline_state=w.replace(evader=w.pos[1] + jnp.array([-5.0, 4.0])))
    for _ in range(3):
        state = step(state, jnp.asarray(rng.normal(size=(env.config.num_agents, 2)), jnp.float32))
    action = jnp.asarray(rng.normal(size=(env.config.num_agents, 2)), jnp.float32)
    base = step(state, action)
    assert np.any(np.asarray(base.pipeline_state.evader_vel) != 0)     # the evader moved
    for q in qs:
        moved = state.replace(pipeline_state=state.pipeline_state.transform(q))
        out = step(moved, action @ q.T)
        want = base.pipeline_state.transform(q)
        for a, b in zip(jax.tree.leaves(out.pipeline_state), jax.tree.leaves(want)):
            np.testing.assert_allclose(a, b, atol=atol)
        for a, b in zip(jax.tree.leaves(out.obs), jax.tree.leaves(base.obs.transform(q))):
            np.testing.assert_allclose(a, b, atol=10 * atol)
        np.testing.assert_allclose(out.reward, base.reward, atol=atol)
        assert float(out.done) == float(base.done)


def test_step_is_o2_equivariant_on_disk():
    assert_step_equivariant(*env_fns("disk"), random_orthogonal(0), atol=1e-4)


def test_step_with_cell_reward_is_o2_equivariant_on_disk():
    assert_step_equivariant(*env_fns("disk-cell"), random_orthogonal(1), atol=1e-4)


def np_clipped_cell_area(rel, evader, size):
    """The exact area of the evader's Voronoi cell in the square arena: the square clipped by
    every half-plane "closer to the evader than to pursuer i" (Sutherland-Hodgman)."""
    poly = [np.array(p, float) for p in ((-size, -size), (size, -size), (size, size), (-size, size))]
    for gi in evader - rel:              # pursuer positions
        normal, offset = gi - evader, (gi @ gi - evader @ evader) / 2   # x . normal <= offset
        out = []
        for a, b in zip(poly, poly[1:] + poly[:1]):
            fa, fb = a @ normal - offset, b @ normal - offset
            if fa <= 0:
                out.append(a)
            if fa * fb < 0:
                out.append(a + (b - a) * fa / (fa - fb))
        poly = out
    x, y = np.array(poly).T
    return 0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def test_cell_area_converges_to_the_exact_voronoi_cell():
    from hepn_jax.envs.pursuit import evader_cell
    rng = np.random.default_rng(5)
    c = PursuitConfig(arena="square", num_agents=7, cell_rays=4096)
    cell = jax.jit(evader_cell, static_argnums=2)
    for _ in range(3):
        evader = rng.uniform(-40, 40, size=2)
        rel = evader - rng.uniform(-50, 50, size=(7, 2))
        area = cell(jnp.asarray(rel, jnp.float32), jnp.asarray(evader, jnp.float32), c)
        assert float(area) == pytest.approx(np_clipped_cell_area(rel, evader, 50.0), rel=2e-3)


def test_step_is_equivariant_under_square_symmetries():
    assert_step_equivariant(*env_fns("square"), square_group(), atol=1e-5)


def test_each_episode_draws_its_evader_speed_from_the_range():
    env = Pursuit(num_agents=4, evader_speed_min=0.5)
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
    speed = np.asarray(starts.pipeline_state.evader_speed)
    assert speed.min() >= 0.5 and speed.max() <= 2.0
    assert speed.std() > 0.3                      # uniform on [0.5, 2]: std 0.43
    w = starts.pipeline_state                     # the evader next to pursuer 0: it moves
    starts = starts.replace(pipeline_state=w.replace(evader=w.pos[:, 0] + jnp.array([3.0, 0.0])))
    after = jax.vmap(env.step)(starts, jnp.zeros((256, 4, 2)))
    moved = np.linalg.norm(np.asarray(after.pipeline_state.evader_vel), axis=-1)
    inside = np.linalg.norm(np.asarray(after.pipeline_state.evader), axis=-1) < 49.0
    np.testing.assert_allclose(moved[inside], speed[inside], rtol=1e-4)
    assert np.all(np.asarray(after.pipeline_state.evader_speed) == speed)   # kept all episode
    assert Pursuit(num_agents=4).reset(jax.random.PRNGKey(0)).pipeline_state.evader_speed is None


def test_step_with_episode_speeds_is_o2_equivariant_on_disk():
    assert_step_equivariant(*env_fns("disk-speeds"), random_orthogonal(2), atol=1e-4)
