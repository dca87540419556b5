"""World geometry shared by every task: arenas, holonomic dynamics, graphs and neighbours.

All vectors are world-frame and centred on the arena centre (the origin). Nothing here clips,
normalises or perturbs a vector per axis unless the arena itself is axis-aligned (``square`` and
``torus``), so on the ``disk`` arena every function commutes with any orthogonal transform.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from hepn_jax.errors import ConfigError

ARENAS = ("disk", "square", "torus")
_EPS = 1e-12


def sum_sq(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Sum of squares along ``axis``. A short last axis (n <= 4) is summed by explicit slices,
    which XLA fuses with the surrounding element-wise code; a reduce op splits the fusion (on
    CPU each such reduce became its own kernel)."""
    if axis in (-1, v.ndim - 1) and v.shape[-1] <= 4:
        sq = v[..., 0] * v[..., 0]
        for i in range(1, v.shape[-1]):
            sq = sq + v[..., i] * v[..., i]
        return sq[..., None] if keepdims else sq
    return jnp.sum(v * v, axis=axis, keepdims=keepdims)


def dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """Inner product over the last axis (broadcasting), fused like :func:`sum_sq`."""
    a, b = jnp.broadcast_arrays(a, b)
    if a.shape[-1] <= 4:
        out = a[..., 0] * b[..., 0]
        for i in range(1, a.shape[-1]):
            out = out + a[..., i] * b[..., i]
        return out
    return jnp.sum(a * b, axis=-1)


def total(x: jax.Array, axis: int | tuple[int, ...] | None = None) -> jax.Array:
    """``jnp.sum(x, axis)`` of a float array, computed as a dot with a vector of ones.

    XLA:CPU runs a reduce over a vmapped env's small axes as a slow kernel: in the scanned
    Rendezvous step (N = 10, 4096 envs) the (4096, 10, 10) pair sum of the reward took 3.7 of
    ~26 ms. As a matrix-vector product it is a BLAS call. ``precision=HIGHEST`` keeps it a
    float32 sum on accelerators (whose default may round the operands to bf16/tf32); only the
    summation order, i.e. the last bits, differs from ``jnp.sum``.
    """
    axes = tuple(range(x.ndim)) if axis is None else (axis,) if isinstance(axis, int) else axis
    axes = tuple(sorted(a % x.ndim for a in axes))
    keep = [a for a in range(x.ndim) if a not in axes]
    size = math.prod(x.shape[a] for a in axes)
    rows = jnp.transpose(x, keep + list(axes)).reshape([x.shape[a] for a in keep] + [size])
    return jnp.dot(rows, jnp.ones((size,), x.dtype), precision=jax.lax.Precision.HIGHEST)


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm with a finite gradient at zero (coincident agents must not give NaN)."""
    sq = sum_sq(v, axis=axis, keepdims=keepdims)
    return jnp.where(sq > _EPS, jnp.sqrt(jnp.maximum(sq, _EPS)), 0.0)


def _cap_scale(v: jax.Array, cap: float) -> jax.Array:
    """min(1, cap / |v|) per vector (keepdims), via rsqrt and without dividing by zero.

    No ``where(c, f(where(c, x, 1)), 1)`` guard: XLA:CPU may recompute ``c`` in two fusions with
    different rounding (e.g. FMA contraction), and where the copies disagree the guarded form
    returns ``cap * rsqrt(1) = cap`` (a 10x velocity at the speed limit). ``max`` keeps the
    rsqrt finite and always equal to ~cap / |v| (see :func:`_boundary_components`)."""
    sq = sum_sq(v, keepdims=True)
    return jnp.where(sq > cap * cap, cap * jax.lax.rsqrt(jnp.maximum(sq, _EPS)), 1.0)


def materialize(x: jax.Array) -> jax.Array:
    """``x``, computed once. An exact identity (x / 1 == x, NaN / 2 is NaN; a subnormal may
    flush to zero, as it does in the action squash anyway) whose divide XLA rates as expensive,
    so XLA does not duplicate it, or what produced ``x``, into each consumer.

    Without it XLA:CPU fuses whatever produced the action (a benchmark's dynamic slice of its
    action pool, a policy's Gaussian sample from raw random bits) into the integrator's 21
    velocity-update kernels and recomputes it in each: the integrator alone ran 1.46x slower.
    """
    return x / jnp.where(jnp.isnan(x), 2.0, 1.0).astype(x.dtype)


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
        # The normal is a unit vector everywhere (rsqrt of max(sq, eps), not of
        # where(outside, sq, 1)): XLA:CPU recomputes ``outside`` in several fusions, and for an
        # agent exactly on the wall the copies can disagree by one rounding; the guarded form then
        # used rsqrt(1) = 1, i.e. "normal" = p, and projected an agent at |p| = 50 to 1,858
        # (found in a Collection training rollout: one agent-step in 32,000, jit only; the jitted
        # 10-sub-step integrate held 92 such comparisons in 52 fusions for ~25 distinct ones).
        sq = _sq(p)
        outside = sq > size * size
        inv = jax.lax.rsqrt(jnp.maximum(sq, _EPS))
        normal = [pi * inv for pi in p]                                 # unit normal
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

    Runs on per-axis component arrays so every operation is element-wise on one shape: XLA then
    needs about 5 element-wise fusions per sub-step instead of ~10 with reduce kernels on (..., n)
    arrays (measured ~4x faster on CPU at N = 10, 4096 envs). Mathematically identical to
    applying, per sub-step, ``clip_speed((1 - damping) v + accel u dt)``, ``x + v dt`` and
    :func:`apply_boundary`.
    """
    u = _split(squash_action(action))
    # If accel * dt <= damping * max_speed, |v| <= max_speed is invariant under the update
    # (|(1 - d) v + a dt u| <= (1 - d) M + a dt <= M, and the boundary only removes components),
    # so once the first sub-step has clipped, later clips are provably inactive and are skipped
    # (the defaults sit exactly at equality: terminal speed = max speed = 10).
    clip_each = accel * dt > damping * max_speed
    p, v = _split(pos), _split(vel)
    cap = max_speed * max_speed
    for sub in range(substeps):  # static, small: unrolled so XLA fuses the whole step
        v = [(1.0 - damping) * vi + (accel * dt) * ui for vi, ui in zip(v, u)]
        if clip_each or sub == 0:
            sq = _sq(v)
            over = sq > cap
            scale = jnp.where(over, max_speed * jax.lax.rsqrt(jnp.maximum(sq, _EPS)), 1.0)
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
RANK_LANES = 8                # the rank comparisons' minor axis is padded to a multiple of this


def _pad_inf(key: jax.Array, width: int) -> jax.Array:
    """key (N, N) with columns of +inf appended up to ``width``."""
    return jnp.pad(key, ((0, 0), (0, width - key.shape[-1])), constant_values=jnp.inf)


def _rank_search(key: jax.Array, k: int) -> jax.Array:
    """Column indices (N, k) of each row's k smallest keys, ties by index: ``top_k``'s order.

    rank[i, j] counts the l that precede j in row i, (N, N, N) comparisons reduced over l;
    slot r then holds the j of rank r, one (N, k, N) reduction. Each is one fused XLA kernel,
    where ``lax.top_k`` on CPU is a single-threaded custom call (2.5x slower on the whole table
    at N = 10, 4096 envs). The work is O(N^3), so "auto" stops at RANK_SEARCH_MAX_AGENTS.
    Up to N = RANK_MIDDLE_AXIS_MAX both reductions run over the middle axis of their
    (vmapped) arrays, above it over the minor one: the same numbers, laid out for XLA:CPU
    (whole env step 1.11-1.45x faster at N = 10-20 with the middle axis, 0.85x at N = 30).
    The comparisons' minor axis is padded with +inf keys of index >= N up to a multiple of
    RANK_LANES: such a key never precedes a real one, so the ranks are unchanged, and the
    kernel runs on whole vector registers (whole step 1.15-1.24x faster at N = 10, 1.5x at
    N = 15, 1.03x at N = 20, 1.16x at N = 30, on a 2-core AVX2 CPU, 2026-12).
    """
    n = key.shape[-1]
    width = -(-n // RANK_LANES) * RANK_LANES
    order = jnp.arange(n, dtype=jnp.int32)
    wide = jnp.arange(width, dtype=jnp.int32)
    slots = jnp.arange(k, dtype=jnp.int32)
    if n <= RANK_MIDDLE_AXIS_MAX:
        kl, kj = key[:, :, None], _pad_inf(key, width)[:, None, :]          # [i, l, j]
        before = (kl < kj) | ((kl == kj) & (order[None, :, None] < wide[None, None, :]))
        rank = jnp.sum(before.astype(jnp.int32), axis=1)[:, :n]            # (N, N) [i, j]
        hit = rank[:, :, None] == slots[None, None, :]                      # [i, j, r]
        return jnp.sum(jnp.where(hit, order[None, :, None], 0), axis=1)
    kj, kl = key[:, :, None], _pad_inf(key, width)[:, None, :]              # [i, j, l]
    before = (kl < kj) | ((kl == kj) & (wide[None, None, :] < order[None, :, None]))
    rank = jnp.sum(before.astype(jnp.int32), axis=-1)                       # (N, N) [i, j]
    hit = rank[:, None, :] == slots[None, :, None]                          # [i, r, j]
    return jnp.sum(jnp.where(hit, order, 0), axis=-1)


def neighbour_key(dist: jax.Array, radius: float, fully_connected: bool = False) -> jax.Array:
    """The search key of :func:`nearest_neighbours` straight from the distances: ``dist`` where
    ``comm_graph(dist, radius, fully_connected)`` has an edge, +inf elsewhere (the diagonal too).

    Equal to the key built from ``adj``, but one compare from ``dist`` instead of the float
    adjacency's compare, multiply and compare: the whole scanned env step (N = 10, 4096 envs)
    ran 1.11-1.14x faster on every task, 1.03x at N = 30 (2026-12, interleaved A/B).
    """
    off_diag = ~jnp.eye(dist.shape[0], dtype=bool)
    edge = off_diag if fully_connected else (dist < radius) & off_diag
    return jnp.where(edge, dist, jnp.inf)


def _table_from_key(diff: jax.Array, key: jax.Array, k: int, search: str):
    n = key.shape[0]
    if search not in NEIGHBOUR_SEARCHES:
        raise ConfigError(f"invalid config: neighbour_search={search!r}; allowed: "
                         + " | ".join(NEIGHBOUR_SEARCHES))
    if k == 0:
        return (jnp.zeros((n, 0), jnp.int32), jnp.zeros((n, 0) + diff.shape[-1:], diff.dtype),
                jnp.zeros((n, 0), key.dtype))
    if search == "rank" or (search == "auto" and n <= RANK_SEARCH_MAX_AGENTS):
        idx = _rank_search(key, k)
        valid = jnp.isfinite(jnp.take_along_axis(key, idx, axis=1, mode=_IN_BOUNDS))
    else:
        neg, idx = jax.lax.top_k(-key, k)
        valid = jnp.isfinite(neg)
    rel = jnp.take_along_axis(diff, idx[:, :, None], axis=1, mode=_IN_BOUNDS) * valid[..., None]
    return idx, rel, valid.astype(key.dtype)


def nearest_neighbours(diff: jax.Array, dist: jax.Array, adj: jax.Array, k: int,
                       search: str = "auto"):
    """The k nearest other agents of each agent among its graph neighbours.

    Returns idx (N, k), rel (N, k, n) relative positions (zero where invalid) and valid (N, k).
    Rows are sorted by distance, ties by index; slots past the agent's degree are invalid.
    ``search`` picks the algorithm, not the result: "rank" (comparison ranks), "top_k"
    (``lax.top_k``) or "auto" (rank for N <= RANK_SEARCH_MAX_AGENTS); all give identical tables.
    ``k = 0`` gives empty tables and no search.
    """
    key = jnp.where((adj > 0) & ~jnp.eye(dist.shape[0], dtype=bool), dist, jnp.inf)
    return _table_from_key(diff, key, k, search)


def neighbour_table(pos: jax.Array, vel: jax.Array, *, arena: str, size: float,
                    comm_radius: float, comm_global: bool, k: int, search: str = "auto"):
    """The communication graph and the k-nearest-neighbour block of every task's flat obs.

    Returns dist (N, N), adj (N, N), rel_pos (N, k, n), rel_vel (N, k, n) (neighbour minus own,
    zero where invalid) and valid (N, k).
    """
    diff, dist = pairwise(pos, arena, size)
    adj = comm_graph(dist, comm_radius, comm_global)
    key = neighbour_key(dist, comm_radius, comm_global)   # = nearest_neighbours' key from adj
    idx, rel_pos, valid = _table_from_key(diff, key, k, search)
    rel_vel = (vel.at[idx].get(mode=_IN_BOUNDS) - vel[:, None, :]) * valid[..., None]
    return dist, adj, rel_pos, rel_vel, valid
