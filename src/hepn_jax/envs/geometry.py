"""World geometry shared by every task: arenas, holonomic dynamics, graphs and neighbours.

All vectors are world-frame and centred on the arena centre (the origin). Nothing here clips,
normalises or perturbs a vector per axis unless the arena itself is axis-aligned (``square`` and
``torus``), so on the ``disk`` arena every function commutes with any orthogonal transform.

Plain ``jnp`` except two measured layouts (``experiments/bench_geometry.py``, the vmapped and
scanned env step of the three tasks; table in ``docs/benchmarks.md``): the integrator and arena
boundary on per-axis components (:func:`integrate`) and the k-nearest search by comparison ranks
(:func:`_rank_search`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from hepn_jax.errors import ConfigError

ARENAS = ("disk", "square", "torus")
_EPS = 1e-12


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm with a finite gradient at zero (coincident agents must not give NaN)."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    return jnp.where(sq > _EPS, jnp.sqrt(jnp.maximum(sq, _EPS)), 0.0)


def _cap_factor(sq: jax.Array, cap: float) -> jax.Array:
    """min(1, cap / |v|) from |v|^2: finite, with a finite gradient at |v| = 0, and unguarded.

    Never ``where(c, f(where(c, x, 1)), 1)``: XLA:CPU may recompute ``c`` in two fusions with
    different rounding (e.g. FMA contraction), and where the copies disagreed the guarded form
    returned ``cap * rsqrt(1) = cap`` (a 10x velocity at the speed limit). Here ``max`` keeps
    the quotient finite and always ~cap / |v|, whichever way a comparison falls (see
    :func:`_boundary_components`)."""
    return jnp.minimum(1.0, cap / jnp.sqrt(jnp.maximum(sq, _EPS)))


def _cap_scale(v: jax.Array, cap: float) -> jax.Array:
    """min(1, cap / |v|) per vector (keepdims)."""
    return _cap_factor(jnp.sum(v * v, axis=-1, keepdims=True), cap)


def squash_action(u: jax.Array) -> jax.Array:
    """Scale each action vector by min(1, 1/|u|): norm <= 1, direction kept (never per axis)."""
    return u * _cap_scale(u, 1.0)


def clip_speed(v: jax.Array, max_speed: float) -> jax.Array:
    """Scale each velocity by min(1, max_speed/|v|) (by norm, never per axis)."""
    return v * _cap_scale(v, max_speed)


def sample_in_arena(key: jax.Array, shape: tuple[int, ...], n: int, arena: str, size: float,
                    margin: float = 0.0) -> jax.Array:
    """Uniform positions of shape ``shape + (n,)``; rotation invariant in law for the disk.

    ``size`` is the arena's extent: the disk radius, or half the side of the square/torus.
    ``margin`` keeps points that far inside the boundary.
    """
    kd, kr = jax.random.split(key)
    if arena == "disk":
        direction = jax.random.normal(kd, shape + (n,))
        direction = direction / jnp.maximum(safe_norm(direction, keepdims=True), 1e-12)
        radius = (size - margin) * jax.random.uniform(kr, shape + (1,)) ** (1.0 / n)
        return direction * radius
    half = size - margin
    return jax.random.uniform(kd, shape + (n,), minval=-half, maxval=half)


def _split(v: jax.Array) -> list[jax.Array]:
    return [v[..., i] for i in range(v.shape[-1])]


def _sq(c: list[jax.Array]) -> jax.Array:
    out = c[0] * c[0]
    for ci in c[1:]:
        out = out + ci * ci
    return out


def _boundary_components(p: list, v: list, arena: str, size: float):
    """:func:`apply_boundary` on per-axis component arrays (all ops element-wise, one fusion)."""
    if arena == "disk":
        # The normal is a unit vector everywhere (p / sqrt(max(sq, eps)), not a quotient guarded by
        # where(outside, ..., 1)): XLA:CPU recomputes ``outside`` in several fusions, and for an
        # agent exactly on the wall the copies can disagree by one rounding; the guarded form then
        # used "normal" = p, and projected an agent at |p| = 50 to 1,858 (found in a Collection
        # training rollout: one agent-step in 32,000, jit only; the jitted 10-sub-step integrate
        # held 92 such comparisons in 52 fusions for ~25 distinct ones).
        sq = _sq(p)
        outside = sq > size * size
        norm = jnp.sqrt(jnp.maximum(sq, _EPS))
        normal = [pi / norm for pi in p]                                # unit normal
        p = [jnp.where(outside, ni * size, pi) for ni, pi in zip(normal, p)]
        v_out = sum(vi * ni for vi, ni in zip(v, normal))
        hit = outside & (v_out > 0)
        v = [jnp.where(hit, vi - v_out * ni, vi) for vi, ni in zip(v, normal)]
        return p, v
    half = size
    if arena == "square":
        v = [jnp.where(((pi > half) & (vi > 0)) | ((pi < -half) & (vi < 0)), 0.0, vi)
             for pi, vi in zip(p, v)]
        return [jnp.clip(pi, -half, half) for pi in p], v
    if arena == "torus":
        return [jnp.mod(pi + half, 2.0 * half) - half for pi in p], v
    raise ConfigError(f"arena must be one of {ARENAS}, got {arena!r}")


def apply_boundary(pos: jax.Array, vel: jax.Array, arena: str, size: float):
    """Project positions back into the arena and remove the outward velocity component.

    ``size``: disk radius or half side. The torus wraps positions instead.
    """
    p, v = _boundary_components(_split(pos), _split(vel), arena, size)
    return jnp.stack(p, axis=-1), jnp.stack(v, axis=-1)


def integrate(pos, vel, action, *, arena: str, size: float, dt: float, substeps: int,
              damping: float, accel: float, max_speed: float):
    """Holonomic double integrator: ``substeps`` Euler steps of length ``dt`` (unrolled).

    Runs on per-axis component arrays (``_split``, ``_sq``, :func:`_boundary_components`) so
    every operation is element-wise on one shape, where (..., n) arrays put a reduce kernel in
    each norm. Mathematically identical to applying, per sub-step,
    ``clip_speed((1 - damping) v + accel u dt)``, ``x + v dt`` and an (..., n)-array boundary.
    Measured 2026-12-21 on a 2-core AMD EPYC VM, CPU only, jax 0.10.2, commit a77d7a6
    (``experiments/bench_geometry.py``: the whole scanned env step, N = 10, 2048 envs x 100
    steps, 7 interleaved rounds, against that array form): 2.03x faster on Rendezvous, 1.84x on
    Pursuit, 1.61x on Collection (medians).
    """
    u = _split(squash_action(action))
    # If accel * dt <= damping * max_speed, |v| <= max_speed is invariant under the update
    # (|(1 - d) v + a dt u| <= (1 - d) M + a dt <= M, and the boundary only removes components),
    # so once the first sub-step has clipped, later clips are provably inactive and are skipped
    # (the defaults sit exactly at equality: terminal speed = max speed = 10).
    clip_each = accel * dt > damping * max_speed
    p, v = _split(pos), _split(vel)
    for sub in range(substeps):  # static, small: unrolled so XLA fuses the whole step
        v = [(1.0 - damping) * vi + (accel * dt) * ui for vi, ui in zip(v, u)]
        if clip_each or sub == 0:
            scale = _cap_factor(_sq(v), max_speed)
            v = [vi * scale for vi in v]
        p = [pi + vi * dt for pi, vi in zip(p, v)]
        p, v = _boundary_components(p, v, arena, size)
    return jnp.stack(p, axis=-1), jnp.stack(v, axis=-1)


def displacement(src: jax.Array, dst: jax.Array, arena: str, size: float) -> jax.Array:
    """dst - src, with the minimum-image convention on the torus (side 2 * size). Broadcasts."""
    d = dst - src
    if arena == "torus":
        d = d - 2.0 * size * jnp.round(d / (2.0 * size))
    return d


def pairwise(pos: jax.Array, arena: str, size: float):
    """diff[i, j] = pos[j] - pos[i] (N, N, n) and dist (N, N), zero on the diagonal."""
    diff = displacement(pos[:, None, :], pos[None, :, :], arena, size)
    return diff, safe_norm(diff)


def comm_graph(dist: jax.Array, radius: float, fully_connected: bool = False) -> jax.Array:
    """0/1 float adjacency: i != j and dist < radius (or all pairs). No self-loops."""
    n = dist.shape[0]
    off_diag = 1.0 - jnp.eye(n, dtype=dist.dtype)
    if fully_connected:
        return off_diag
    return (dist < radius).astype(dist.dtype) * off_diag


NEIGHBOUR_SEARCHES = ("auto", "rank", "top_k")
# every neighbour index is in [0, N) by construction: no bounds checks or NaN fill in the gathers
_IN_BOUNDS = "promise_in_bounds"
RANK_SEARCH_MAX_AGENTS = 32   # "auto" ranks up to this N, then top_k (measured crossover, README)
RANK_MIDDLE_AXIS_MAX = 20     # the rank reductions' layout switch (see _rank_search)


def _rank_search(key: jax.Array, k: int) -> jax.Array:
    """Column indices (N, k) of each row's k smallest keys, ties by index: ``top_k``'s order.

    rank[i, j] counts the l that precede j in row i, (N, N, N) comparisons reduced over l;
    slot r then holds the j of rank r, one (N, k, N) reduction. Each is one fused XLA kernel,
    where ``lax.top_k`` on CPU is a single-threaded custom call. The work is O(N^3), so "auto"
    stops at RANK_SEARCH_MAX_AGENTS. Up to N = RANK_MIDDLE_AXIS_MAX both reductions run over
    the middle axis of their (vmapped) arrays, above it over the minor one: the same numbers,
    laid out for XLA:CPU (0.85x at N = 30 with the middle axis, hence the switch).

    Measured 2026-12-21 on a 2-core AMD EPYC VM, CPU only, jax 0.10.2, commits a77d7a6 and
    2c779ee (``experiments/bench_geometry.py``: the whole scanned env step, N = 10, 2048 envs x
    100 steps, medians of 7 interleaved rounds, two runs): against ``lax.top_k`` 1.33x / 1.37x
    on Rendezvous, 1.26x / 1.14x on Pursuit, 1.00x / 1.33x on Collection; the middle-axis
    layout against the minor one 1.31x, 1.20x, 1.20x.
    """
    n = key.shape[-1]
    order = jnp.arange(n, dtype=jnp.int32)
    slots = jnp.arange(k, dtype=jnp.int32)
    if n <= RANK_MIDDLE_AXIS_MAX:
        kl, kj = key[:, :, None], key[:, None, :]                            # [i, l, j]
        before = (kl < kj) | ((kl == kj) & (order[None, :, None] < order[None, None, :]))
        rank = jnp.sum(before.astype(jnp.int32), axis=1)                    # (N, N) [i, j]
        hit = rank[:, :, None] == slots[None, None, :]                      # [i, j, r]
        return jnp.sum(jnp.where(hit, order[None, :, None], 0), axis=1)
    kj, kl = key[:, :, None], key[:, None, :]                                # [i, j, l]
    before = (kl < kj) | ((kl == kj) & (order[None, None, :] < order[None, :, None]))
    rank = jnp.sum(before.astype(jnp.int32), axis=-1)                       # (N, N) [i, j]
    hit = rank[:, None, :] == slots[None, :, None]                          # [i, r, j]
    return jnp.sum(jnp.where(hit, order, 0), axis=-1)


def nearest_neighbours(diff: jax.Array, dist: jax.Array, adj: jax.Array, k: int,
                       search: str = "auto"):
    """The k nearest other agents of each agent among its graph neighbours.

    Returns idx (N, k), rel (N, k, n) relative positions (zero where invalid) and valid (N, k).
    Rows are sorted by distance, ties by index; slots past the agent's degree are invalid.
    ``search`` picks the algorithm, not the result: "rank" (comparison ranks), "top_k"
    (``lax.top_k``) or "auto" (rank for N <= RANK_SEARCH_MAX_AGENTS); all give identical tables.
    ``k = 0`` gives empty tables and no search.
    """
    n = dist.shape[0]
    if search not in NEIGHBOUR_SEARCHES:
        raise ConfigError(f"invalid config: neighbour_search={search!r}; allowed: "
                         + " | ".join(NEIGHBOUR_SEARCHES))
    if k == 0:
        return (jnp.zeros((n, 0), jnp.int32), jnp.zeros((n, 0) + diff.shape[-1:], diff.dtype),
                jnp.zeros((n, 0), dist.dtype))
    key = jnp.where((adj > 0) & ~jnp.eye(n, dtype=bool), dist, jnp.inf)
    if search == "rank" or (search == "auto" and n <= RANK_SEARCH_MAX_AGENTS):
        idx = _rank_search(key, k)
        valid = jnp.isfinite(jnp.take_along_axis(key, idx, axis=1, mode=_IN_BOUNDS))
    else:
        neg, idx = jax.lax.top_k(-key, k)
        valid = jnp.isfinite(neg)
    rel = jnp.take_along_axis(diff, idx[:, :, None], axis=1, mode=_IN_BOUNDS) * valid[..., None]
    return idx, rel, valid.astype(dist.dtype)


def neighbour_table(pos: jax.Array, vel: jax.Array, *, arena: str, size: float,
                    comm_radius: float, comm_global: bool, k: int, search: str = "auto"):
    """The communication graph and the k-nearest-neighbour block of every task's flat obs.

    Returns dist (N, N), adj (N, N), rel_pos (N, k, n), rel_vel (N, k, n) (neighbour minus own,
    zero where invalid) and valid (N, k).
    """
    diff, dist = pairwise(pos, arena, size)
    adj = comm_graph(dist, comm_radius, comm_global)
    idx, rel_pos, valid = nearest_neighbours(diff, dist, adj, k, search)
    rel_vel = (vel.at[idx].get(mode=_IN_BOUNDS) - vel[:, None, :]) * valid[..., None]
    return dist, adj, rel_pos, rel_vel, valid
