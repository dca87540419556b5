"""World geometry shared by every task: arenas, holonomic dynamics, graphs and neighbours.

All vectors are world-frame and centred on the arena centre (the origin). Nothing here clips,
normalises or perturbs a vector per axis unless the arena itself is axis-aligned (``square`` and
``torus``), so on the ``disk`` arena every function commutes with any orthogonal transform.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

ARENAS = ("disk", "square", "torus")
_EPS = 1e-12


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm with a finite gradient at zero (coincident agents must not give NaN)."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    safe = jnp.where(sq > _EPS, sq, 1.0)
    return jnp.where(sq > _EPS, jnp.sqrt(safe), 0.0)


def squash_action(u: jax.Array) -> jax.Array:
    """Scale each action vector by min(1, 1/|u|): norm <= 1, direction kept (never per axis)."""
    norm = safe_norm(u, keepdims=True)
    return u * jnp.minimum(1.0, 1.0 / jnp.maximum(norm, 1e-12))


def clip_speed(v: jax.Array, max_speed: float) -> jax.Array:
    norm = safe_norm(v, keepdims=True)
    return v * jnp.minimum(1.0, max_speed / jnp.maximum(norm, 1e-12))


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


def apply_boundary(pos: jax.Array, vel: jax.Array, arena: str, size: float):
    """Project positions back into the arena and remove the outward velocity component.

    ``size``: disk radius or half side. The torus wraps positions instead.
    """
    if arena == "disk":
        r = safe_norm(pos, keepdims=True)
        outside = r > size
        normal = pos / jnp.maximum(r, 1e-12)
        pos = jnp.where(outside, normal * size, pos)
        v_out = jnp.sum(vel * normal, axis=-1, keepdims=True)
        vel = jnp.where(outside & (v_out > 0), vel - v_out * normal, vel)
        return pos, vel
    half = size
    if arena == "square":
        hit_hi, hit_lo = pos > half, pos < -half
        pos = jnp.clip(pos, -half, half)
        vel = jnp.where((hit_hi & (vel > 0)) | (hit_lo & (vel < 0)), 0.0, vel)
        return pos, vel
    if arena == "torus":
        return jnp.mod(pos + half, 2.0 * half) - half, vel
    raise ValueError(f"arena must be one of {ARENAS}, got {arena!r}")


def integrate(pos, vel, action, *, arena: str, size: float, dt: float, substeps: int,
              damping: float, accel: float, max_speed: float):
    """Holonomic double integrator: ``substeps`` Euler steps of length ``dt`` (unrolled)."""
    u = squash_action(action)
    for _ in range(substeps):  # static, small: unrolled so XLA fuses the whole step
        vel = clip_speed((1.0 - damping) * vel + accel * u * dt, max_speed)
        pos = pos + vel * dt
        pos, vel = apply_boundary(pos, vel, arena, size)
    return pos, vel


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


def nearest_neighbours(diff: jax.Array, dist: jax.Array, adj: jax.Array, k: int):
    """The k nearest other agents of each agent among its graph neighbours.

    Returns idx (N, k), rel (N, k, n) relative positions (zero where invalid) and valid (N, k).
    """
    n = dist.shape[0]
    masked = jnp.where(adj > 0, dist, jnp.inf)
    masked = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, masked)
    neg, idx = jax.lax.top_k(-masked, k)
    valid = jnp.isfinite(neg)
    rel = jnp.take_along_axis(diff, idx[:, :, None], axis=1) * valid[..., None]
    return idx, rel, valid.astype(dist.dtype)
