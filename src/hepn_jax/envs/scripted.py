"""Scripted reference policies: what a simple hand-written controller scores on each task.

Each ``policy(obs, **gains) -> actions (N, n)`` acts on ONE env's :class:`~hepn_jax.envs.Obs`
using only what the agents observe, in world-frame vectors (so every policy is O(n)-equivariant
on the disk arena), and is pure and vmap-able. They put the learnt returns in context (a return
a controller of a few lines reaches, or fails to reach, within the same protocol), not as
methods to compare with. ``zero`` (no action) is also what an untrained MAPPO actor does in a
deterministic evaluation: its Gaussian head starts with means of ~0.

* ``rendezvous``: PD consensus, u = kp * mean of the visible neighbours' relative positions -
  kd * v (agents with no neighbour only brake).
* ``pursuit``: chase the evader when it is visible, otherwise head for the arena centre.
  ``pursuit_ring`` (name 'ring') closes a ring from each pursuer's own observation: it steers
  to halfway between the angular neighbours it sees, at 0.7 of their mean distance.
  ``pursuit_encircle`` (name 'encircle') is PRIVILEGED: it reads every pursuer's position from
  the global state to close a ring around the evader.
* ``collection``: PD control towards the nearest non-empty pool, pushed away from neighbours
  closer than 3 (obstacles ignored). ``collection_ramp`` (name 'ramp') grows that push
  continuously, from 0 at distance 4 to 1 at contact.

Gains: kp = 0.1, kd = 0.2 make the PD loop of the default dynamics (10 sub-steps of dt = 0.01,
acceleration 10) critically damped before the action's norm saturates at 1.
"""
from __future__ import annotations

import jax.numpy as jnp

from hepn_jax.envs import geometry as geo
from hepn_jax.envs.ring import ring_midpoint
from hepn_jax.errors import ConfigError


def zero(obs, num_neighbours: int = 0):
    """No action."""
    return jnp.zeros(obs.x.shape[:2], obs.x.dtype)


def _neighbours(obs, k: int):
    """The first k rows of the flat observation's neighbour block (``Obs.neighbours``):
    relative positions (N, k, n) and the valid flags (N, k)."""
    rel, valid = obs.neighbours()
    return rel[:, :k], valid[:, :k]


def rendezvous(obs, num_neighbours: int, kp: float = 0.1, kd: float = 0.2):
    """PD consensus on the k-nearest-neighbour block of the flat observation."""
    rel, valid = _neighbours(obs, num_neighbours)
    centre = jnp.sum(rel * valid[..., None], 1) / jnp.maximum(jnp.sum(valid, 1), 1.0)[:, None]
    return kp * centre - kd * obs.x[:, :, 1]


def _unit(v):
    return v / jnp.maximum(geo.safe_norm(v, keepdims=True), 1e-6)


def pursuit(obs, num_neighbours: int = 0):
    """Chase when the evader is seen (``h[:, 0]``), otherwise go to the centre."""
    pos, to_evader, seen = obs.x[:, :, 0], obs.x[:, :, 2], obs.h[:, :1]
    return jnp.where(seen > 0, _unit(to_evader), _unit(-pos))


def collection(obs, num_neighbours: int, kp: float = 0.1, kd: float = 0.2,
               keep_out: float = 3.0):
    """PD control towards the nearest pool that still holds resource, and a unit push away from
    every neighbour closer than ``keep_out`` (agents touch at 2)."""
    rel, valid = _neighbours(obs, num_neighbours)
    close = (valid > 0) & (geo.safe_norm(rel) < keep_out)
    return _to_pool(obs, kp, kd) - jnp.sum(_unit(rel) * close[..., None], 1)


def _to_pool(obs, kp: float, kd: float):
    """PD control towards the nearest pool that still holds resource (none left: brake)."""
    num_pools = obs.x.shape[-1] - 3                                    # pos, vel, pools, obstacle
    to_pool = jnp.swapaxes(obs.x[:, :, 2:2 + num_pools], 1, 2)         # (N, P, n)
    full = obs.h[:, :num_pools] > 0                                    # remaining fraction
    dist = jnp.where(full, geo.safe_norm(to_pool), jnp.inf)
    target = jnp.take_along_axis(to_pool, jnp.argmin(dist, 1)[:, None, None], 1)[:, 0]
    target = jnp.where(jnp.any(full, 1, keepdims=True), target, 0.0)
    return kp * target - kd * obs.x[:, :, 1]


def collection_ramp(obs, num_neighbours: int, kp: float = 0.1, kd: float = 0.2,
                    keep_out: float = 4.0, contact: float = 2.0):
    """:func:`collection` with a continuous push: away from each neighbour closer than
    ``keep_out``, growing linearly from 0 there to 1 at ``contact`` (agents touch at 2)."""
    rel, valid = _neighbours(obs, num_neighbours)
    strength = jnp.clip((keep_out - geo.safe_norm(rel)) / (keep_out - contact), 0.0, 1.0)
    return _to_pool(obs, kp, kd) - jnp.sum(_unit(rel) * (strength * (valid > 0))[..., None], 1)


def pursuit_ring(obs, num_neighbours: int, shrink: float = 0.7, kp: float = 0.3,
                 kd: float = 0.3):
    """Decentralised encirclement from each pursuer's own observation (not privileged).

    A pursuer steers by PD control to the point halfway between the two angular neighbours it
    sees around the evader (:func:`~hepn_jax.envs.ring.ring_midpoint`), at ``shrink`` times
    the mean distance to the evader of itself and those neighbours.
    """
    to_e, vel = obs.x[:, :, 2], obs.x[:, :, 1]
    rel, valid = _neighbours(obs, num_neighbours)
    away = -to_e                                                         # x_i - e
    bearing = _unit(away + ring_midpoint(to_e, rel, valid))
    others = geo.safe_norm(away[:, None, :] + rel)
    mean_r = ((geo.safe_norm(away) + jnp.sum(others * valid, 1))
              / (1.0 + jnp.sum(valid, 1)))
    target = to_e + shrink * mean_r[:, None] * bearing                  # relative to x_i
    return kp * target - kd * vel


def pursuit_encircle(obs, num_neighbours: int = 0, shrink: float = 0.5, min_radius: float = 0.0,
                     kp: float = 0.3, kd: float = 0.3):
    """PRIVILEGED encirclement: reads every pursuer's position from the global state.

    The pursuers, ranked by their bearing around the evader, take N equally spaced slots on a
    ring centred on the evader (the ring's phase is the circular mean of the bearings' offsets
    from the slots, so nobody crosses the ring) of radius ``shrink`` times their mean distance
    (at least ``min_radius``), and steer there by PD control. It shows the task can be solved by
    coordinated closing-in; a learnt policy sees only its own observation (plus messages).
    """
    num = obs.x.shape[0]
    pos, vel = obs.x[:, :, 0], obs.x[:, :, 1]
    evader = obs.state_vec[-1]
    rel = obs.x[:, :, 2]                                                 # evader - x_i
    away = -rel                                                          # x_i - evader
    bearing = jnp.arctan2(away[:, 1], away[:, 0])
    rank = jnp.argsort(jnp.argsort(bearing))
    slot = 2.0 * jnp.pi * rank / num
    offset = jnp.angle(jnp.mean(jnp.exp(1j * (bearing - slot))))
    angle = slot + offset
    radius = jnp.maximum(shrink * jnp.mean(geo.safe_norm(rel)), min_radius)
    target = evader[None, :] + radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    return kp * (target - pos) - kd * vel


POLICIES = {"rendezvous": rendezvous, "pursuit": pursuit, "collection": collection}
# further controllers on the observation
OTHERS = {"pursuit": {"ring": pursuit_ring}, "collection": {"ramp": collection_ramp}}
PRIVILEGED = {"pursuit": {"encircle": pursuit_encircle}}


def names(task: str) -> tuple[str, ...]:
    """The reference policies of ``task``: 'scripted', 'zero', its other controllers and its
    privileged ones."""
    return ("scripted", "zero") + tuple(OTHERS.get(task, {})) + tuple(PRIVILEGED.get(task, {}))


def make(task: str, name: str = "scripted"):
    """``act(obs) -> actions`` for one env: ``name`` is 'scripted' (the task's controller above),
    'zero', another controller of the task (``OTHERS``, e.g. Pursuit's 'ring') or a privileged
    one (``PRIVILEGED``, e.g. Pursuit's 'encircle')."""
    if task not in POLICIES:
        raise ConfigError(f"invalid config: task={task!r}; allowed: {' | '.join(POLICIES)}")
    if name not in names(task):
        raise ConfigError(f"invalid config: policy={name!r}; allowed: {' | '.join(names(task))}")
    for table in (OTHERS, PRIVILEGED):
        if name in table.get(task, {}):
            return table[task][name]
    return zero if name == "zero" else POLICIES[task]
