"""The Voronoi-escape evader rule against an independent scipy.spatial.Voronoi oracle.

The oracle follows the original environment (ma_envs evader_agent.py): the Voronoi diagram of the
evader, its candidates and their mirror images across the walls (square; on the torus the box of
half side ``size`` centred on the evader), or a far ring of points and an explicit clip of the
ridge to the circle (disk); the e-p ridge is read from scipy and l, L, alpha_h, alpha_v are
computed from its two vertices in scipy's order.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import Voronoi

from hepn_jax.envs.pursuit import evader_direction

SIZE, SENSE, K = 50.0, 20.0, 10


# ------------------------------------------------------------------------------------------ oracle
def _min_image(d, size):
    return d - 2 * size * np.round(d / (2 * size))


def _clip_to_disk(a, b, radius):
    """The part of segment a-b inside the disk |x| <= radius (end points in a, b order)."""
    d = b - a
    qa, qb, qc = d @ d, 2 * a @ d, a @ a - radius ** 2
    root = np.sqrt(max(qb * qb - 4 * qa * qc, 0.0))
    s0, s1 = max((-qb - root) / (2 * qa), 0.0), min((-qb + root) / (2 * qa), 1.0)
    return a + s0 * d, a + s1 * d


def oracle(e, pursuers, arena, size=SIZE, sense=SENSE, k=K):
    e = np.asarray(e, np.float64)
    rel = np.asarray(pursuers, np.float64) - e
    if arena == "torus":
        rel = _min_image(rel, size)
    dist = np.linalg.norm(rel, axis=1)
    order = np.argsort(dist, kind="stable")
    cand = [i for i in order if dist[i] < sense][:k]
    if not cand:
        return np.zeros(2)
    if arena == "torus":      # evader-centred frame; its periodic images bound the cell
        pts = np.vstack([np.zeros(2), rel[cand]])
    else:
        pts = np.vstack([e, e + rel[cand]])
    if arena == "disk":
        ang = np.arange(8) * np.pi / 4        # far ring: bounds every cell, trims nothing inside
        ring = 1e4 * np.stack([np.cos(ang), np.sin(ang)], 1)
        gens = np.vstack([pts, ring])
    else:
        lo, hi = -size, size
        mirrors = []
        for axis in (0, 1):
            for wall in (lo, hi):
                m = pts.copy()
                m[:, axis] = 2 * wall - m[:, axis]
                mirrors.append(m)
        gens = np.vstack([pts] + mirrors)
    vor = Voronoi(gens)
    ridge = [r for r, pq in zip(vor.ridge_vertices, vor.ridge_points) if set(pq) == {0, 1}]
    assert len(ridge) == 1 and -1 not in ridge[0], "e-p ridge must exist and be finite"
    a, b = vor.vertices[ridge[0][0]], vor.vertices[ridge[0][1]]
    if arena == "disk":
        a, b = _clip_to_disk(a, b, size)
    p = pts[1]
    xi = p - pts[0]
    eta_h = xi / np.linalg.norm(xi)
    eta_v = np.array([-eta_h[1], eta_h[0]])
    big_l = np.linalg.norm(b - a)
    mid = 0.5 * (pts[0] + p)
    on_edge = abs(np.linalg.norm(a - mid) + np.linalg.norm(b - mid) - big_l) < 1e-7
    if on_edge:
        l = np.linalg.norm(a - mid) if (b - a) @ eta_v > 0 else np.linalg.norm(b - mid)
    else:
        l = 0.0 if (b - a) @ eta_v > 0 else big_l
    alpha_h = -big_l / 2
    alpha_v = (l ** 2 - (big_l - l) ** 2) / (2 * np.linalg.norm(xi))
    d = alpha_h * eta_h - alpha_v * eta_v
    return d / np.hypot(alpha_h, alpha_v)


# ------------------------------------------------------------------------------- configurations
def _inside(x, arena):
    if arena == "disk":
        return np.linalg.norm(x) < SIZE
    return bool(np.all(np.abs(x) < SIZE))


def _around(rng, e, arena, radii):
    """One pursuer at each distance in ``radii`` from e, random bearing, inside the arena."""
    out = []
    for r in radii:
        while True:
            ang = rng.uniform(0, 2 * np.pi)
            x = e + r * np.array([np.cos(ang), np.sin(ang)])
            if arena == "torus":
                out.append(_min_image(x, SIZE))
                break
            if _inside(x, arena):
                out.append(x)
                break
    return np.array(out)


def _evader(rng, arena, kind):
    if kind == "wall" and arena == "disk":
        ang, r = rng.uniform(0, 2 * np.pi), rng.uniform(SIZE - 5, SIZE - 0.05)
        return r * np.array([np.cos(ang), np.sin(ang)])
    if kind == "wall":
        e = rng.uniform(-SIZE + 1, SIZE - 1, 2)
        e[rng.integers(2)] = rng.choice([-1, 1]) * rng.uniform(SIZE - 5, SIZE - 0.05)
        return e
    if kind == "corner":
        return rng.choice([-1, 1], 2) * rng.uniform(SIZE - 5, SIZE - 0.05, 2)
    while True:
        e = rng.uniform(-SIZE, SIZE, 2)
        if arena != "disk" or np.linalg.norm(e) < SIZE:
            return e


def family(seed, count, arena, kind, n_in, n_out):
    """``count`` configs: ``n_in`` pursuers within the sensing radius, ``n_out`` beyond it."""
    rng = np.random.default_rng(seed)
    es, ps = [], []
    for _ in range(count):
        e = _evader(rng, arena, kind)
        radii = np.concatenate([SENSE * np.sqrt(rng.uniform(0.003, 0.999, n_in)),
                                rng.uniform(SENSE + 0.5, SENSE + 25, n_out)])
        es.append(e)
        ps.append(_around(rng, e, arena, radii))
    return np.array(es, np.float32), np.array(ps, np.float32)


FAMILIES = {  # name: (arena, kind, pursuers in range, out of range, count)
    "disk_open": ("disk", "open", 8, 4, 120),
    "disk_wall": ("disk", "wall", 6, 3, 80),
    "disk_many": ("disk", "open", 16, 2, 40),        # more than K = 10 in range
    "square_open": ("square", "open", 8, 4, 100),
    "square_wall": ("square", "wall", 6, 3, 80),
    "square_corner": ("square", "corner", 5, 3, 80),
    "torus": ("torus", "open", 8, 4, 60),
    "single_disk": ("disk", "wall", 1, 5, 30),
    "single_square": ("square", "corner", 1, 5, 30),
    "none": ("square", "wall", 0, 6, 30),
}


@functools.lru_cache(maxsize=None)
def batched(arena):
    return jax.jit(jax.vmap(functools.partial(evader_direction, sense_radius=SENSE, arena=arena,
                                              size=SIZE, max_candidates=K)))


@functools.lru_cache(maxsize=None)
def data(name):
    arena, kind, n_in, n_out, count = FAMILIES[name]
    seed = sorted(FAMILIES).index(name)
    es, ps = family(seed, count, arena, kind, n_in, n_out)
    got = np.asarray(batched(arena)(jnp.asarray(es), jnp.asarray(ps)))
    want = np.array([oracle(e, p, arena) for e, p in zip(es.astype(np.float64),
                                                          ps.astype(np.float64))])
    return es, ps, got, want


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_matches_scipy_voronoi_oracle(name):
    _, _, got, want = data(name)
    np.testing.assert_allclose(got, want, atol=1e-4)
    norms = np.linalg.norm(got, axis=1)
    if FAMILIES[name][2] == 0:
        assert np.all(got == 0.0)
    else:
        np.testing.assert_allclose(norms, 1.0, atol=1e-5)


@pytest.mark.parametrize("name", ["square_corner", "disk_wall"])
def test_walls_matter_in_wall_families(name):
    """Non-vacuity: ignoring the arena boundary changes the answer in many wall configurations."""
    es, ps, _, want = data(name)
    free = np.array([oracle(e, p, "square", size=1e4) for e, p in zip(es, ps)])
    assert np.mean(np.abs(free - want).max(axis=1) > 1e-2) > 0.2


def test_cap_of_ten_candidates_is_used():
    """With >10 pursuers in range, using all of them differs from the rule in some configs."""
    es, ps, _, want = data("disk_many")
    all_cand = np.array([oracle(e, p, "disk", k=100) for e, p in zip(es, ps)])
    assert np.mean(np.abs(all_cand - want).max(axis=1) > 1e-3) > 0.0


def test_equivariant_under_random_orthogonal_maps_on_disk():
    es, ps, got, _ = data("disk_open")
    rng = np.random.default_rng(7)
    qs = []
    for i in range(len(es)):
        q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
        if i % 2:
            q = q @ np.diag([1.0, -1.0])
        qs.append(q)
    qs = np.array(qs, np.float32)
    dets = np.linalg.det(qs)
    assert (dets < 0).any() and (dets > 0).any()
    moved = np.asarray(batched("disk")(jnp.asarray(np.einsum("bij,bj->bi", qs, es)),
                                       jnp.asarray(np.einsum("bij,bnj->bni", qs, ps))))
    np.testing.assert_allclose(moved, np.einsum("bij,bj->bi", qs, got), atol=1e-4)


single = jax.jit(evader_direction, static_argnames=("arena", "max_candidates"))


def test_single_pursuer_flees_straight_away_in_open_space():
    d = single(jnp.zeros(2), jnp.array([[3.0, 4.0], [40.0, 0.0]]), arena="disk", size=SIZE)
    np.testing.assert_allclose(np.asarray(d), [-0.6, -0.8], atol=1e-6)


def test_still_when_no_pursuer_strictly_inside_the_sensing_radius():
    d = single(jnp.zeros(2), jnp.array([[20.0, 0.0], [0.0, -25.0]]), arena="disk", size=SIZE)
    np.testing.assert_array_equal(np.asarray(d), [0.0, 0.0])
