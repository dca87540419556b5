"""Pursuit (Hüttenrauch et al., JMLR 2019): N pursuers chase one faster Voronoi-escape evader.

Rules, constants and the reasons for the defaults: docs/tasks.md, "Pursuit" (the original rules:
``envs.ORIGINAL_RULES["pursuit"]``).

Description
-----------
The evader moves first each step, ``evader_speed`` (2) units along :func:`evader_direction`
computed from the pursuers' positions before their move (Voronoi escape from the candidates
strictly closer than ``evader_sense_radius`` (20), at most the ``max_candidates`` (10) nearest;
with none it stands still), and is projected back into the arena (wrapped on the torus); then
the pursuers integrate their actions. With ``evader_speed_min`` each episode draws its evader's
speed uniformly from [evader_speed_min, evader_speed] (a mix of slow and fast evaders to train
on; docs/tasks.md, "A slow evader first"). Arenas: disk, square or torus; n = 2 only.

Observation
-----------
k = min(N - 1, ``max_neighbours``) table rows; e the evader, x_i pursuer i.

* ``x`` (N, 2, 3): [pos, vel, vector to the evader e - x_i].
* ``h`` (N, 2): [evader-visible flag, distance to the evader / arena_size].
  ``evader_visibility="local"`` zeroes the vector and the flag and caps the distance beyond
  ``pursuer_sense_radius`` (20); ``"global"`` (the default) sets the flag to 1 everywhere.
  ``distance_unit="world"`` keeps world units.
* ``adj`` (N, N): the comm-radius graph of the pursuers (no self-loops).
* ``flat_vec`` (N, 2k + 3, 2): [pos, vel, the k nearest neighbours' relative positions, their
  relative velocities, vector to the evader]; ``flat_scalar`` (N, 2 + k): [h, valid flags].
* ``state_vec`` (2N + 1, 2): every pursuer position, every velocity, the evader position;
  ``state_scalar`` (2N,): every pursuer's ``h``.

Action
------
The shared world model's (norm-squashed acceleration).

Reward
------
:func:`pursuit_reward`, with d_i = |e - x_i| after both moves (minimum-image on the torus) and
captured = [min_i d_i < capture_radius]. ``reward="distance"`` (the default)::

    r = -mean_i d_i / arena_size + capture_reward * captured     # capture_reward = 10
        - surround_coef * |mean_i unit(x_i - e)|                 # optional, 0 by default
        - cell_coef * cell_area / arena_area                     # optional, 0 by default
        - ring_coef * mean_i |g_ccw,i - g_cw,i| / (2 pi)         # optional, 0 by default

with cell_area the evader's Voronoi cell measured along ``cell_rays`` rays
(:func:`evader_cell`), arena_area pi s^2 (disk) or 4 s^2 (square, torus), s = arena_size, and
g_ccw,i, g_cw,i the angles from pursuer i to its next neighbours around the evader
(:func:`~hepn_jax.envs.ring.ring_imbalance`).
``reward="nearest"`` (the original): r = -min(min_i d_i, R) / R with R the evader sensing radius
(``reward_norm="sense"``) or the arena diameter (``"global"``). Each pursuer's share
(:func:`pursuit_agent_reward`): ``distance``, its own distance and ring terms / N plus 1/N of
the capture, surround and cell terms, plus ``push_coef`` times its difference reward
(:meth:`Pursuit._push_credit`; 0 by default); ``nearest``, r / N.

Start
-----
Pursuers and evader uniform in the arena, velocities zero (as the original, the evader may start
close to a pursuer).

Termination
-----------
Capture, min_i d_i < ``capture_radius`` (1), on the step it happens; otherwise the time limit.

Choices made where the paper is silent
--------------------------------------
Where the original environment and the paper are silent:

* Voronoi escape as fixed-shape algebra (no Voronoi library): the evader's edge with its closest
  pursuer p lies on the perpendicular bisector of e and p, parametrised m + t eta_v (m the
  midpoint). Every other candidate g gives the half-plane "closer to e than to g", i.e. one linear
  bound on t; the arena gives two more (disk: a line-circle intersection; square: the four walls,
  which is exactly what mirroring e across the walls does in the original). The end points are
  a = m + t_lo eta_v and b = m + t_hi eta_v; l, L, alpha_h and alpha_v follow docs/tasks.md.
  Mirror images of the pursuers (used by the original) never trim the edge inside the arena, so
  they are left out.
* Torus: all vectors are minimum-image; the arena "boundary" of the evader's cell is the square of
  half side ``arena_size`` centred on the evader, i.e. the half-planes of its own periodic images.
* A candidate that coincides with p (within 1e-4) adds no half-plane (it has the same bisector);
  a pursuer exactly on the evader (|xi| < 1e-6) gives the zero direction instead of NaN (such a
  pursuer has captured the evader anyway). Ties in the candidate ranking go to the lower index.
* With local visibility the distance is capped like the original's normalised (1, 0, 0)
  "unseen" reading, so it leaks nothing.
* The cell term is shared equally, not split by the edges each pursuer bounds (with that split
  a pursuer backed off until the wall bounded the cell; docs/tasks.md).
* The global state holds every pursuer position and velocity, the evader position (vectors) and
  every pursuer's ``h`` (scalars). Metrics per step: ``captures`` (1 on the capturing step),
  ``d_min`` (= nearest pursuer-to-evader distance), ``d_max`` (farthest), ``d_mean`` (mean): the
  behaviour metric of paper Table 3 averages these over an episode; ``cell_area`` (the evader's
  cell / the arena's area, measured whatever ``cell_coef``).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from hepn_jax.envs import geometry as geo
from hepn_jax.envs.ring import ring_imbalance, ring_midpoint
from hepn_jax.envs.base import Obs, SwarmEnv, WorldConfig, _fail
from hepn_jax.errors import ConfigError

_COINCIDENT = 1e-4    # candidates this close to p share its bisector: no extra half-plane
_ON_EVADER = 1e-6     # |xi| below this: no direction (p sits on the evader)
REWARD_NORMS = ("sense", "global")
REWARDS = ("distance", "nearest")
VISIBILITIES = ("global", "local")
DISTANCE_UNITS = ("arena", "world")


@dataclasses.dataclass(frozen=True)
class PursuitConfig(WorldConfig):
    """Pursuit constants; every number is a default (docs/tasks.md, "Pursuit")."""

    evader_speed: float = 2.0            # units per env step (pursuers' top speed is 1)
    # None: every episode's evader moves at evader_speed; a number: each episode draws its speed
    # uniformly from [evader_speed_min, evader_speed] (PursuitWorld.evader_speed)
    evader_speed_min: float | None = None
    evader_sense_radius: float = 20.0    # the evader reacts to pursuers strictly closer than this
    pursuer_sense_radius: float = 20.0   # pursuers see the evader strictly closer than this
    capture_radius: float = 1.0
    max_candidates: int = 10             # the evader uses at most this many nearest pursuers
    # "distance": -(mean pursuer-to-evader distance) / arena_size + capture_reward on capture
    # (docs/tasks.md); "nearest": the original -min(d_min, R) / R, flat at -1 out of range.
    reward: str = "distance"
    capture_reward: float = 10.0         # "distance" reward: bonus on the capturing step
    # "distance" reward: minus this times |mean_i unit(x_i - e)|, how one-sided the pursuers are
    # around the evader (0 when they surround it evenly, 1 when all on one side)
    surround_coef: float = 0.0
    # "distance" reward: minus this times the area of the evader's Voronoi cell / the arena's
    # area (Zhou et al. 2016: pursuers that shrink the cell the evader escapes into capture it)
    cell_coef: float = 0.0
    # "distance" reward: minus this times the mean over pursuers of |g_ccw - g_cw| / (2 pi), the
    # imbalance of the angular gaps to a pursuer's two neighbours around the evader (0 when the
    # pursuers stand evenly spaced on any ring around it); each pursuer is credited its own
    ring_coef: float = 0.0
    cell_rays: int = 64                  # rays that measure the cell (:func:`evader_cell`)
    reward_norm: str = "sense"           # "nearest" reward: R = evader_sense_radius | diameter
    # "global": every pursuer observes the vector to the evader; "local": only within
    # pursuer_sense_radius (the original; zero vector and a capped distance beyond it).
    evader_visibility: str = "global"
    distance_unit: str = "arena"         # h's evader distance: / arena_size, or world units
    # add ring.ring_midpoint as a 4th vector of x (and the last row of flat_vec): the move
    # along a pursuer's circle around the evader to halfway between the angular neighbours it sees
    observe_ring: bool = False
    # the fraction of episodes that start with the pursuers on a ring around the evader (radius
    # uniform in [ring_start_radius / 4, ring_start_radius], evenly spaced with a random phase and
    # jitter): a training start distribution in which a capture is near (0: every start uniform)
    ring_start: float = 0.0
    # "distance" reward, agent shares only: each pursuer also gets push_coef times the
    # difference its presence made to the other pursuers' distance term through the evader's
    # move (:meth:`Pursuit._push_credit`); the shares then no longer sum to the team reward
    push_coef: float = 0.0
    ring_start_radius: float = 20.0

    allowed_arenas = ("disk", "square", "torus")

    @property
    def reward_radius(self) -> float:
        """The reward normaliser R: the evader sensing radius or the arena's diameter."""
        if self.reward_norm == "sense":
            return float(self.evader_sense_radius)
        return arena_diameter(self.arena, self.arena_size, self.dim)

    def validate(self) -> "PursuitConfig":
        super().validate()
        if self.dim != 2:
            _fail("dim", self.dim, "2 (the Voronoi-escape evader is planar)")
        for name in ("evader_speed", "evader_sense_radius", "pursuer_sense_radius",
                     "capture_radius", "ring_start_radius"):
            if not getattr(self, name) > 0:
                _fail(name, getattr(self, name), "a number > 0")
        lo = self.evader_speed_min
        if lo is not None and not (isinstance(lo, (int, float)) and 0 < lo <= self.evader_speed):
            _fail("evader_speed_min", lo,
                  f"null or a number in (0, evader_speed={self.evader_speed}]")
        if not isinstance(self.max_candidates, int) or self.max_candidates < 1:
            _fail("max_candidates", self.max_candidates, "an integer >= 1")
        if self.reward_norm not in REWARD_NORMS:
            _fail("reward_norm", self.reward_norm, " | ".join(REWARD_NORMS))
        if self.reward not in REWARDS:
            _fail("reward", self.reward, " | ".join(REWARDS))
        if not isinstance(self.cell_rays, int) or self.cell_rays < 4 or self.cell_rays % 2:
            _fail("cell_rays", self.cell_rays, "an even integer >= 4")
        for name in ("capture_reward", "surround_coef", "cell_coef", "ring_coef", "push_coef"):
            if not getattr(self, name) >= 0:
                _fail(name, getattr(self, name), "a number >= 0")
        if self.evader_visibility not in VISIBILITIES:
            _fail("evader_visibility", self.evader_visibility, " | ".join(VISIBILITIES))
        if not 0.0 <= self.ring_start <= 1.0:
            _fail("ring_start", self.ring_start, "a fraction in [0, 1]")
        if self.ring_start > 0 and not self.ring_start_radius < self.arena_size:
            _fail("ring_start_radius", self.ring_start_radius, f"< arena_size ({self.arena_size})")
        if self.distance_unit not in DISTANCE_UNITS:
            _fail("distance_unit", self.distance_unit, " | ".join(DISTANCE_UNITS))
        return self


def arena_area(arena: str, size: float) -> float:
    """The arena's area (the torus: one period, side 2 * size)."""
    return math.pi * size * size if arena == "disk" else 4.0 * size * size


def arena_diameter(arena: str, size: float, dim: int = 2) -> float:
    """Largest distance between two points of the arena (minimum-image distance on the torus)."""
    if arena == "disk":
        return 2.0 * size
    if arena == "square":
        return 2.0 * size * math.sqrt(dim)
    if arena == "torus":
        return size * math.sqrt(dim)
    raise ConfigError(f"invalid arena={arena!r}; allowed: {' | '.join(geo.ARENAS)}")


@struct.dataclass
class PursuitWorld:
    """Everything dynamic in one Pursuit env.

    pos, vel (N, 2): pursuers; evader (2,): evader position; evader_vel (2,): the evader's last
    displacement per step (zero when it stood still); t: int32 step counter; evader_speed: this
    episode's evader speed with ``evader_speed_min`` (else None: ``evader_speed``).
    """

    pos: jax.Array
    vel: jax.Array
    evader: jax.Array
    evader_vel: jax.Array
    t: jax.Array
    evader_speed: jax.Array | None = None

    def transform(self, q: jax.Array) -> "PursuitWorld":
        """The world with the orthogonal map ``q`` applied to every vector."""
        return self.replace(pos=self.pos @ q.T, vel=self.vel @ q.T, evader=q @ self.evader,
                            evader_vel=q @ self.evader_vel)


def _interval(slope: jax.Array, rhs: jax.Array, active: jax.Array):
    """Bounds on t from the linear constraints slope * t <= rhs (inactive/zero-slope rows: none)."""
    up = active & (slope > 0)
    lo = active & (slope < 0)
    t_hi = jnp.min(jnp.where(up, rhs / jnp.where(up, slope, 1.0), jnp.inf))
    t_lo = jnp.max(jnp.where(lo, rhs / jnp.where(lo, slope, 1.0), -jnp.inf))
    return t_lo, t_hi


def _arena_interval(evader, m, eta_v, arena: str, size: float):
    """Bounds on t keeping the bisector point m + t eta_v (relative to the evader) in the arena."""
    if arena == "disk":
        w = evader + m                       # world-frame midpoint, inside the disk
        b = jnp.dot(w, eta_v)
        c = jnp.dot(w, w) - size * size
        root = jnp.sqrt(jnp.maximum(b * b - c, 0.0))
        return -b - root, -b + root
    w = evader + m if arena == "square" else m   # torus: box centred on the evader
    slope = jnp.concatenate([eta_v, -eta_v])
    rhs = jnp.concatenate([size - w, size + w])
    return _interval(slope, rhs, jnp.ones_like(slope, dtype=bool))


def evader_direction(evader: jax.Array, pursuers: jax.Array, sense_radius: float = 20.0,
                     arena: str = "disk", size: float = 50.0,
                     max_candidates: int = 10) -> jax.Array:
    """Unit Voronoi-escape direction (2,) of the evader, or zeros when no pursuer is in range.

    ``evader`` (2,) and ``pursuers`` (N, 2) are world-frame positions; ``size`` is the disk
    radius or half side of the square/torus. Candidates are the pursuers strictly closer than
    ``sense_radius``, at most the ``max_candidates`` nearest. Pure and fixed-shape (vmap it).
    """
    if arena not in geo.ARENAS:
        raise ConfigError(f"invalid arena={arena!r}; allowed: {' | '.join(geo.ARENAS)}")
    evader = jnp.asarray(evader)
    pursuers = jnp.asarray(pursuers)
    n_p = pursuers.shape[0]
    rel = geo.displacement(evader[None, :], pursuers, arena, size)       # (N, 2) g - e
    sq = jnp.sum(rel * rel, axis=-1)
    dist = geo.safe_norm(rel)
    cand = dist < sense_radius
    idx = jnp.arange(n_p)
    if n_p > max_candidates:
        closer = (dist[None, :] < dist[:, None]) | (
            (dist[None, :] == dist[:, None]) & (idx[None, :] < idx[:, None]))
        cand = cand & (jnp.sum(closer, axis=-1) < max_candidates)
    ip = jnp.argmin(dist)
    xi, r = rel[ip], dist[ip]
    eta_h = xi / jnp.maximum(r, _ON_EVADER)
    eta_v = jnp.stack([-eta_h[1], eta_h[0]])                            # eta_h turned by +90 deg
    m = 0.5 * xi
    # Half-plane of candidate g, relative to e: x . g <= |g|^2 / 2, at x = m + t eta_v.
    others = cand & (idx != ip) & (geo.safe_norm(rel - xi) > _COINCIDENT)
    t_lo, t_hi = _interval(rel @ eta_v, 0.5 * sq - rel @ m, others)
    b_lo, b_hi = _arena_interval(evader, m, eta_v, arena, size)
    t_lo, t_hi = jnp.maximum(t_lo, b_lo), jnp.minimum(t_hi, b_hi)
    # Spec step 3-4 with a = m + t_lo eta_v, b = m + t_hi eta_v, so (b - a) . eta_v = t_hi - t_lo.
    ab = t_hi - t_lo
    big_l = jnp.abs(ab)
    on_edge = (t_lo <= 0.0) & (t_hi >= 0.0)
    small_l = jnp.where(on_edge, jnp.where(ab > 0, jnp.abs(t_lo), jnp.abs(t_hi)),
                        jnp.where(ab > 0, 0.0, big_l))
    alpha_h = -0.5 * big_l
    alpha_v = (small_l ** 2 - (big_l - small_l) ** 2) / (2.0 * jnp.maximum(r, _ON_EVADER))
    d = alpha_h * eta_h - alpha_v * eta_v
    norm = jnp.sqrt(alpha_h ** 2 + alpha_v ** 2)
    ok = jnp.any(cand) & (r >= _ON_EVADER) & (norm > 0)
    return jnp.where(ok, d / jnp.where(ok, norm, 1.0), 0.0)


def one_sidedness(rel: jax.Array) -> jax.Array:
    """|mean_i unit(x_i - e)| from the vectors ``rel`` (N, 2) = e - x_i: 0 when the pursuers
    surround the evader evenly, 1 when they all sit in one direction."""
    return geo.safe_norm(jnp.mean(-rel / jnp.maximum(geo.safe_norm(rel, keepdims=True), 1e-6),
                                  axis=0))


def evader_cell(rel: jax.Array, evader: jax.Array, c: PursuitConfig) -> jax.Array:
    """The area of the evader's Voronoi cell, measured along ``c.cell_rays`` rays.

    ``rel`` (N, 2) = e - x_i, ``evader`` (2,) world position. Along the unit ray u the cell
    ends at rho(u) = min(wall, min_i |g_i|^2 / (2 u . g_i) over u . g_i > 0), g_i = x_i - e
    (where the bisector of e and pursuer i cuts the ray). The rays are evenly spaced starting at
    the nearest pursuer's bearing, so the measure is O(2)-invariant; the area is the polar sum
    sum_k rho_k^2 pi / K (the exact cell as K grows).
    """
    g = -rel
    sq = jnp.sum(g * g, axis=-1)
    near = g[jnp.argmin(sq)]
    u0 = near / jnp.maximum(geo.safe_norm(near), _ON_EVADER)
    theta = 2.0 * jnp.pi * jnp.arange(c.cell_rays) / c.cell_rays
    u = jnp.cos(theta)[:, None] * u0 + jnp.sin(theta)[:, None] * jnp.stack([-u0[1], u0[0]])
    proj = u @ g.T                                                         # (K, N)
    ahead = proj > 0
    t = jnp.where(ahead, sq / (2.0 * jnp.where(ahead, proj, 1.0)), jnp.inf)
    wall = jax.vmap(lambda v: _arena_interval(evader, jnp.zeros(2), v, c.arena,
                                              c.arena_size)[1])(u)       # (K,)
    rho = jnp.minimum(jnp.min(t, axis=-1), wall)
    return jnp.sum(rho * rho) * jnp.pi / c.cell_rays


def pursuit_reward(rel: jax.Array, dist: jax.Array, captured: jax.Array,
                   c: PursuitConfig, cell_area: jax.Array = 0.0) -> jax.Array:
    """The team reward from the vectors ``rel`` = e - x_i (N, 2) and distances ``dist`` (N,)
    after the move, and the evader's cell area (:func:`evader_cell`).

    ``distance``: r = -mean_i |e - x_i| / arena_size + capture_reward * [captured]
                      - surround_coef * |mean_i unit(x_i - e)|
                      - cell_coef * cell_area / arena_area
                      - ring_coef * mean_i |g_ccw,i - g_cw,i| / (2 pi)
    ``nearest``:  r = -min(min_i |e - x_i|, R) / R
    """
    if c.reward == "distance":
        ring = jnp.mean(ring_imbalance(rel)) if c.ring_coef else 0.0
        return (-jnp.mean(dist) / c.arena_size + c.capture_reward * captured
                - c.surround_coef * one_sidedness(rel)
                - c.cell_coef * cell_area / arena_area(c.arena, c.arena_size)
                - c.ring_coef * ring)
    big_r = c.reward_radius
    return -jnp.minimum(jnp.min(dist), big_r) / big_r


def pursuit_agent_reward(rel: jax.Array, dist: jax.Array, captured: jax.Array,
                         c: PursuitConfig, cell_area: jax.Array = 0.0) -> jax.Array:
    """The team reward split over the pursuers (N,): each its own distance and ring terms and an
    equal share of the capture bonus, the surround term and the cell term (``distance``), or an
    equal share (``nearest``). The cell is shared, not split by the edges each pursuer bounds: with
    that split a pursuer lowered its own share by backing off until the wall bounded the cell
    instead, and the learnt cell grew (docs/tasks.md)."""
    n = dist.shape[0]
    if c.reward == "distance":
        shared = (c.capture_reward * captured - c.surround_coef * one_sidedness(rel)
                  - c.cell_coef * cell_area / arena_area(c.arena, c.arena_size))
        own = -dist / c.arena_size
        if c.ring_coef:
            own = own - c.ring_coef * ring_imbalance(rel)
        return (own + shared) / n
    return jnp.full((n,), pursuit_reward(rel, dist, captured, c) / n)


class Pursuit(SwarmEnv):
    """Pursuit task; ``pipeline_state`` is a :class:`PursuitWorld`."""

    config_cls = PursuitConfig
    metric_names = ("captures", "d_min", "d_max", "d_mean", "cell_area")

    def _evader_dist(self, evader, pos):
        c = self.config
        rel = geo.displacement(pos, evader[None, :], c.arena, c.arena_size)   # (N, 2) e - x_i
        return rel, geo.safe_norm(rel)

    def _init_world(self, key: jax.Array) -> PursuitWorld:
        c = self.config
        kp, ke = jax.random.split(key)
        pos = geo.sample_in_arena(kp, (c.num_agents,), c.dim, c.arena, c.arena_size)
        evader = geo.sample_in_arena(ke, (), c.dim, c.arena, c.arena_size)
        if c.ring_start > 0:
            pos, evader = self._ring_start(jax.random.fold_in(key, 1), pos, evader)
        speed = None
        if c.evader_speed_min is not None:
            speed = jax.random.uniform(jax.random.fold_in(key, 2), (), minval=c.evader_speed_min,
                                       maxval=c.evader_speed)
        return PursuitWorld(pos=pos, vel=jnp.zeros_like(pos), evader=evader,
                            evader_vel=jnp.zeros_like(evader), t=jnp.zeros((), jnp.int32),
                            evader_speed=speed)

    def _speed(self, world: PursuitWorld):
        """The evader's speed in ``world``'s episode."""
        return self.config.evader_speed if world.evader_speed is None else world.evader_speed

    def _ring_start(self, key, pos, evader):
        """With probability ``ring_start``: the evader at least ``ring_start_radius`` inside the
        arena and the pursuers evenly spaced around it (random phase, +-0.2 of a slot jitter)."""
        c = self.config
        kuse, ke, kr, kphase, kjit = jax.random.split(key, 5)
        radius = c.ring_start_radius * jax.random.uniform(kr, (), minval=0.25, maxval=1.0)
        centre = geo.sample_in_arena(ke, (), c.dim, c.arena, c.arena_size,
                                     margin=c.ring_start_radius)
        slot = 2.0 * jnp.pi / c.num_agents
        angle = (jax.random.uniform(kphase, (), maxval=2.0 * jnp.pi) + slot * (
            jnp.arange(c.num_agents) + jax.random.uniform(kjit, (c.num_agents,), minval=-0.2,
                                                          maxval=0.2)))
        ring = centre + radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
        use = jax.random.bernoulli(kuse, c.ring_start)
        return jnp.where(use, ring, pos), jnp.where(use, centre, evader)

    def _push_credit(self, before: PursuitWorld, pos, evader):
        """(N,): for each pursuer i, the others' distance term -sum_{j != i} d_j / (N s) with the
        evader's actual move minus that with the move it would have made had i been absent
        (a difference reward: positive when i drove the evader towards the others)."""
        c = self.config
        n = pos.shape[0]
        far = before.evader + jnp.array([1.5 * c.evader_sense_radius, 0.0])   # never a candidate
        without = jnp.where(jnp.eye(n, dtype=bool)[:, :, None], far, before.pos[None])

        def evader_without(p):
            step = self._speed(before) * evader_direction(before.evader, p, c.evader_sense_radius,
                                                     c.arena, c.arena_size, c.max_candidates)
            return geo.apply_boundary(before.evader + step, step, c.arena, c.arena_size)[0]

        def others(e):                                   # (N,): sum over j != i of d_j
            d = self._evader_dist(e, pos)[1]
            return jnp.sum(d) - d
        counterfactual = jax.vmap(evader_without)(without)                   # (N, 2)
        d_cf = jax.vmap(lambda e, i: others(e)[i])(counterfactual, jnp.arange(n))
        return (d_cf - others(evader)) / (n * c.arena_size)

    def _step_world(self, world: PursuitWorld, action: jax.Array):
        # Reward (module docstring, "Reward"; pursuit_reward), d_i = |e - x_i| after both moves:
        #   "distance": r = -mean_i d_i / arena_size + capture_reward * [min_i d_i < capture_radius]
        #                   - surround_coef * |mean_i unit(x_i - e)| - cell_coef * cell / arena_area
        #                   - ring_coef * mean_i |g_ccw,i - g_cw,i| / (2 pi)
        #   "nearest":  r = -min(min_i d_i, R) / R
        c = self.config
        direction = evader_direction(world.evader, world.pos, c.evader_sense_radius, c.arena,
                                     c.arena_size, c.max_candidates)
        step = self._speed(world) * direction
        evader, _ = geo.apply_boundary(world.evader + step, step, c.arena, c.arena_size)
        pos, vel = geo.integrate(world.pos, world.vel, action, arena=c.arena,
                                 size=c.arena_size, dt=c.dt, substeps=c.substeps,
                                 damping=c.damping, accel=c.accel, max_speed=c.max_speed)
        moved = geo.displacement(world.evader, evader, c.arena, c.arena_size)
        before = world
        world = world.replace(pos=pos, vel=vel, evader=evader, evader_vel=moved, t=world.t + 1)
        rel, dist = self._evader_dist(evader, pos)
        d_min = jnp.min(dist)
        captured = d_min < c.capture_radius
        cell = evader_cell(rel, evader, c)
        reward = pursuit_reward(rel, dist, captured, c, cell)
        agent_reward = pursuit_agent_reward(rel, dist, captured, c, cell)
        if c.push_coef and c.reward == "distance":
            agent_reward = agent_reward + c.push_coef * self._push_credit(before, pos, evader)
        metrics = {"captures": captured.astype(jnp.float32), "d_min": d_min,
                   "d_max": jnp.max(dist), "d_mean": jnp.mean(dist),
                   "cell_area": cell / arena_area(c.arena, c.arena_size)}
        return world, reward, agent_reward, captured, metrics

    def _observe(self, world: PursuitWorld) -> Obs:
        c = self.config
        pos, vel = world.pos, world.vel
        dist, adj, rel_pos, rel_vel, valid = geo.neighbour_table(pos, vel, **c.graph_kwargs)
        to_e, d_e = self._evader_dist(world.evader, pos)
        if c.evader_visibility == "global":
            seen = jnp.ones_like(d_e)
        else:
            seen = (d_e < c.pursuer_sense_radius).astype(pos.dtype)
            to_e = to_e * seen[:, None]
            d_e = jnp.minimum(d_e, c.pursuer_sense_radius)
        if c.distance_unit == "arena":
            d_e = d_e / c.arena_size
        h = jnp.stack([seen, d_e], axis=-1)
        vectors = [pos, vel, to_e]
        if c.observe_ring:
            vectors.append(ring_midpoint(to_e, rel_pos, valid) * seen[:, None])
        x = jnp.stack(vectors, axis=-1)
        flat_vec = jnp.concatenate([pos[:, None], vel[:, None], rel_pos, rel_vel,
                                    jnp.stack(vectors[2:], axis=1)], axis=1)
        flat_scalar = jnp.concatenate([h, valid], axis=-1)
        state_vec = jnp.concatenate([pos, vel, world.evader[None, :]], axis=0)
        return Obs(x=x, h=h, adj=adj, flat_vec=flat_vec, flat_scalar=flat_scalar,
                   state_vec=state_vec, state_scalar=h.reshape(-1))
