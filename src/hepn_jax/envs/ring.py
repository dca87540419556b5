"""Pursuit's ring geometry: how evenly the pursuers stand around the evader (the ``ring_coef``
reward term) and a pursuer's move to halfway between its angular neighbours (the
``observe_ring`` observation and the decentralised ``ring`` reference of ``scripted.py``).
Pure, fixed-shape functions of one env's world-frame vectors; docs/tasks.md, "Pursuit"."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def ring_imbalance(rel: jax.Array) -> jax.Array:
    """|g_ccw - g_cw| / (2 pi) per pursuer (N,) from ``rel`` (N, 2) = e - x_i.

    g_ccw and g_cw are the angles, seen from the evader, from pursuer i to the next pursuer
    counter-clockwise and clockwise (they sum to 2 pi). It is 0 when i stands halfway between
    its two angular neighbours, so 0 for every pursuer exactly when they are evenly spaced around
    the evader at any distances. O(2)-invariant: a reflection swaps the two gaps.
    """
    away = -rel
    bearing = jnp.arctan2(away[:, 1], away[:, 0])
    ccw = jnp.mod(bearing[None, :] - bearing[:, None], 2.0 * jnp.pi)   # (i, j): i -> j ccw
    other = ~jnp.eye(rel.shape[0], dtype=bool)
    g_ccw = jnp.min(jnp.where(other, ccw, 2.0 * jnp.pi), axis=1)
    g_cw = 2.0 * jnp.pi - jnp.max(jnp.where(other, ccw, 0.0), axis=1)
    return jnp.abs(g_ccw - g_cw) / (2.0 * jnp.pi)


def ring_midpoint(to_e: jax.Array, rel_pos: jax.Array, valid: jax.Array) -> jax.Array:
    """The displacement (N, 2) from pursuer i to the point of its circle around the evader
    halfway between its two angular neighbours, from what i observes: ``to_e`` (N, 2) = e - x_i
    and its neighbour table ``rel_pos`` (N, k, 2) = x_j - x_i with ``valid`` (N, k).

    With a = the bearing of x_i - e and g_ccw, g_cw the angles to the nearest valid neighbour
    counter-clockwise and clockwise, the point is e + |x_i - e| (cos, sin)(a + (g_ccw - g_cw)/2)
    (zero with no valid neighbour). O(2)-equivariant: a reflection swaps the gaps and the sense.
    """
    away = -to_e                                                        # x_i - e
    others = away[:, None, :] + rel_pos                                 # x_j - e
    a = jnp.arctan2(away[:, 1], away[:, 0])
    ccw = jnp.mod(jnp.arctan2(others[..., 1], others[..., 0]) - a[:, None], 2.0 * jnp.pi)
    seen = valid > 0
    g_ccw = jnp.min(jnp.where(seen, ccw, 2.0 * jnp.pi), axis=1)
    g_cw = 2.0 * jnp.pi - jnp.max(jnp.where(seen, ccw, 0.0), axis=1)
    turn = jnp.where(jnp.any(seen, axis=1), 0.5 * (g_ccw - g_cw), 0.0)
    c, s = jnp.cos(turn)[:, None], jnp.sin(turn)[:, None]
    rotated = c * away + s * jnp.stack([-away[:, 1], away[:, 0]], axis=-1)
    return rotated - away
