"""Resource Collection: N agents mine K resource pools while avoiding each other and obstacles.

The paper names this task but gives no rules, so the rules below are THIS PROJECT'S DESIGN
(docs/tasks.md, "Resource Collection", with the reasons for the defaults; the original rules:
``envs.ORIGINAL_RULES["collection"]``).

Description
-----------
N agents are discs of radius ``agent_radius`` (1) with the shared holonomic dynamics; K =
``num_pools`` (3) pools are discs of radius ``pool_radius`` (5) holding ``pool_capacity`` (800)
units each; ``num_obstacles`` (3) static obstacles are discs of radius ``obstacle_radius`` (4).
Obstacles only penalise: agents pass through them (no contact forces).

Mining, after the move: agent i is in pool k when |x_i - c_k| < pool_radius (pools never
overlap, so at most one pool). Pool k with n_k agents inside and R_k units left yields
m_k = min(n_k * mine_rate, R_k) units this step, split equally between its n_k agents: each
removes min(rate, R_k / n_k), so a lone agent removes min(1, remaining), the rule is
permutation-invariant and deterministic, and the total never exceeds what remains.

Observation
-----------
k = min(N - 1, ``max_neighbours``) table rows; pools per agent nearest first, empty pools last
(``pool_order="fixed"``: the reset order).

* ``x`` (N, n, K + 3): [pos, vel, vector to each pool centre (that order), vector to the
  nearest obstacle centre].
* ``h`` (N, K + 2): [each pool's remaining fraction (same order), in-pool flag (inside a
  non-empty pool, i.e. mining), centre distance to the nearest obstacle divided by
  ``arena_size``] (``obstacle_distance_unit='world'`` keeps world units). With no obstacles the
  obstacle vector is zero and its distance the arena diameter.
* ``adj`` (N, N): the comm-radius graph (no self-loops).
* ``flat_vec`` (N, 2k + K + 3, n): [pos, vel, the k nearest neighbours' relative pos, relative
  vel, pool vectors, obstacle vector]; ``flat_scalar`` (N, K + 2 + k): [h, neighbour valid
  flags].
* ``state_vec`` (2N + K + O, n): every position, velocity, pool and obstacle centre (reset
  order); ``state_scalar`` (K + 2N,): the remaining fractions (reset order), in-pool flags and
  obstacle distances.

Action
------
The shared world model's (norm-squashed acceleration).

Reward
------
The team reward, everything after the move and this step's mining (m_k above, r_a =
``agent_radius``, d_ij agent centre distances, O_i = agent i overlaps at least one obstacle,
centre distance < agent_radius + obstacle_radius)::

    r = mine_reward * sum_k m_k
        - sum_{i<j, d_ij < 2 r_a + m} (collision_penalty + collision_depth * max(0, 1 - d_ij / (2 r_a)))
        - obstacle_penalty * #{i : O_i}
        + shaping_coef * S

m = ``collision_margin`` (0.5 by default; 0 in the original rules): a pair closer than 2 r_a + m
pays the collision penalty before it touches, so the penalty asks for a clearance between
agents; the ``agent_collisions`` metric still counts pairs in contact (d_ij < 2 r_a) only.
``collision_depth`` is optional (0 by default): the pair's overlap depth max(0, 2 r_a - d) /
(2 r_a), 0 at contact and 1 when coincident. The shaping S uses each agent's nearest pool c(i)
among those non-empty after this step's mining (the nearest pool of all once every pool is
empty):

* ``shaping="progress"`` (default): S = sum_i (g_i(before the move) - g_i(after)),
  g_i = max(|x_i - c(i)| - pool_radius, 0), the distance each agent closed this step to the
  edge of its nearest non-empty pool c(i);
* ``shaping="distance"`` (the original): S = -mean_i |x_i - c(i)| (the centre distance).

Defaults: +``mine_reward`` (1) per unit mined, -``collision_penalty`` (30) per unordered agent
pair with centre distance < 2 * agent_radius + ``collision_margin`` (0.5; counted once per
pair), -``obstacle_penalty`` (1) per overlapping agent, ``shaping_coef`` 1. Each agent's share (``info["agent_reward"]``): its
own mined units, half of each of its pairs' costs, its own obstacle penalty and its own shaping
term.

Start
-----
Agents uniform in the arena, velocities zero, every pool full. Placement at reset: pools first,
then obstacles, each fully inside the arena and at least ``placement_gap`` (2, one agent
diameter, so an agent in a pool never touches an obstacle) from every disc placed before it.

Termination
-----------
Every pool empty; otherwise the time limit.

Choices made where the paper is silent
--------------------------------------
Everything above; besides:

* Placement: each disc draws ``placement_candidates`` (64) uniform candidates and keeps the
  first one that clears all earlier discs (fixed-shape rejection sampling in a ``lax.scan``;
  selection depends on distances only, so the layout's law is rotation invariant on the disk and
  invariant under the square's symmetries). The constructor raises ``ValueError`` unless, for
  every disc, the arena volume excluded by the discs before it is at most
  ``placement_max_fill`` (0.5) of the volume its centre may take; then a candidate is rejected
  with probability <= 0.5 and all 64 fail with probability <= 2^-64 (in that case the candidate
  with the largest clearance is kept).
* Collisions are evaluated after the move; coincident agents count, without NaN.
* Both shaping distances are taken against the pools non-empty after this step's mining, so a
  pool running dry does not turn into a penalty; the progress shaping is at most ~1 per agent
  and step, the scale of the penalties.
* The pools are listed nearest first so that the first vector is where to go; the order depends
  on distances only, so the observation stays equivariant.
* The obstacle distance is divided by ``arena_size`` (O(1), like every other scalar): in world
  units (up to ~80 in the default arena) HEPN, which feeds scalars un-normalised, reached
  approximate KL ~1e3 in its PPO updates.
* Metrics per step: ``mined`` (units), ``agent_collisions`` (pairs), ``obstacle_collisions``
  (agents), ``pool_dist`` (the shaping distance: behaviour metric of paper Table 3, read at steps
  50/100/200) and ``remaining`` (fraction of all units left).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from hepn_jax.envs import geometry as geo
from hepn_jax.envs.base import Obs, SwarmEnv, WorldConfig, _fail
from hepn_jax.errors import ConfigError


DISTANCE_UNITS = ("arena", "world")
SHAPINGS = ("progress", "distance")
POOL_ORDERS = ("nearest", "fixed")


@dataclasses.dataclass(frozen=True)
class CollectionConfig(WorldConfig):
    """Resource Collection constants (this project's design); every number is a default."""

    num_pools: int = 3
    pool_radius: float = 5.0
    pool_capacity: float = 800.0
    num_obstacles: int = 3
    obstacle_radius: float = 4.0
    agent_radius: float = 1.0
    mine_rate: float = 1.0               # units an agent removes per step from a non-empty pool
    mine_reward: float = 1.0             # team reward per unit mined
    # per overlapping agent pair per step: dearer than the unit a crowded pool's extra agent mines
    # (at 1, the original weight, crowding paid; docs/tasks.md)
    collision_penalty: float = 30.0
    # plus this times the pair's overlap depth max(0, 2 r - d) / (2 r) (0 at contact, 1 when
    # coincident), so the penalty also says how far apart to move (docs/tasks.md)
    collision_depth: float = 0.0
    # world units of clearance the collision penalty asks for: a pair closer than
    # 2 * agent_radius + collision_margin pays it (the metric still counts contacts only; at 0,
    # the original rule, the learnt mean actions collided 2.5-14x as often as the controller)
    collision_margin: float = 0.5
    obstacle_penalty: float = 1.0        # per agent overlapping an obstacle per step
    # "progress": +shaping_coef per unit each agent moved towards the edge of its nearest
    # non-empty pool this step, summed over agents (at most ~1 per agent and step, the scale of
    # the penalties); "distance": the original -shaping_coef * mean distance to the nearest
    # non-empty pool's centre (use shaping_coef=0.01 for the original weight).
    shaping: str = "progress"
    # Order of the pool vectors and remaining fractions in each agent's observation: "nearest"
    # (by distance, empty pools last: the first vector is where to go) or "fixed" (reset order).
    pool_order: str = "nearest"
    shaping_coef: float = 1.0
    placement_gap: float = 2.0           # clearance between any two placed discs
    placement_candidates: int = 64       # rejection-sampling candidates per disc
    placement_max_fill: float = 0.5      # max excluded fraction of the arena for any disc
    # Unit of the obstacle-distance scalar in obs.h / the state: 'arena' divides it by arena_size
    # (O(1), like every other scalar), 'world' keeps world units (up to ~80 in the default arena;
    # HEPN feeds scalars un-normalised, and its PPO updates then reached approximate KL ~1e3).
    obstacle_distance_unit: str = "arena"

    @property
    def disc_radii(self) -> tuple[float, ...]:
        """Radii of the placed discs in placement order: pools, then obstacles."""
        return (self.pool_radius,) * self.num_pools + (self.obstacle_radius,) * self.num_obstacles

    def validate(self) -> "CollectionConfig":
        super().validate()
        if not isinstance(self.num_pools, int) or self.num_pools < 1:
            _fail("num_pools", self.num_pools, "an integer >= 1")
        if not isinstance(self.num_obstacles, int) or self.num_obstacles < 0:
            _fail("num_obstacles", self.num_obstacles, "an integer >= 0")
        if self.pool_order not in POOL_ORDERS:
            _fail("pool_order", self.pool_order, " | ".join(POOL_ORDERS))
        if self.shaping not in SHAPINGS:
            _fail("shaping", self.shaping, " | ".join(SHAPINGS))
        for name in ("pool_radius", "pool_capacity", "obstacle_radius", "agent_radius",
                     "mine_rate"):
            if not getattr(self, name) > 0:
                _fail(name, getattr(self, name), "a number > 0")
        for name in ("mine_reward", "collision_penalty", "collision_depth", "collision_margin",
                     "obstacle_penalty",
                     "shaping_coef",
                     "placement_gap"):
            if not getattr(self, name) >= 0:
                _fail(name, getattr(self, name), "a number >= 0")
        if not isinstance(self.placement_candidates, int) or self.placement_candidates < 1:
            _fail("placement_candidates", self.placement_candidates, "an integer >= 1")
        if not 0 < self.placement_max_fill < 1:
            _fail("placement_max_fill", self.placement_max_fill, "0 < placement_max_fill < 1")
        if self.obstacle_distance_unit not in DISTANCE_UNITS:
            _fail("obstacle_distance_unit", self.obstacle_distance_unit, " | ".join(DISTANCE_UNITS))
        for name in ("pool_radius", "obstacle_radius"):
            if getattr(self, name) >= self.arena_size:
                _fail(name, getattr(self, name), f"a number < arena_size={self.arena_size}")
        self._check_placement()
        return self

    def _check_placement(self) -> None:
        radii, n = self.disc_radii, self.dim
        ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
        for j, r in enumerate(radii):
            free = self.arena_size - r
            region = ball * free ** n if self.arena == "disk" else (2 * free) ** n
            blocked = sum(ball * (radii[i] + r + self.placement_gap) ** n for i in range(j))
            if blocked > self.placement_max_fill * region:
                raise ConfigError(
                    f"invalid config: num_pools={self.num_pools}, num_obstacles="
                    f"{self.num_obstacles} (pool_radius={self.pool_radius}, obstacle_radius="
                    f"{self.obstacle_radius}, placement_gap={self.placement_gap}) cannot be "
                    f"placed without overlap in the {self.arena} arena of arena_size="
                    f"{self.arena_size}: disc {j} would see {blocked / region:.0%} of its "
                    f"region excluded; allowed: at most placement_max_fill="
                    f"{self.placement_max_fill} (use fewer or smaller discs or a larger arena)")


@struct.dataclass
class CollectionWorld:
    """Everything dynamic in one Resource Collection env.

    pos, vel (N, n): agents; pools (K, n): pool centres; remaining (K,): units left per pool;
    obstacles (O, n): obstacle centres; t: int32 step counter.
    """

    pos: jax.Array
    vel: jax.Array
    pools: jax.Array
    remaining: jax.Array
    obstacles: jax.Array
    t: jax.Array

    def transform(self, q: jax.Array) -> "CollectionWorld":
        """The world with the orthogonal map ``q`` applied to every vector."""
        return self.replace(pos=self.pos @ q.T, vel=self.vel @ q.T, pools=self.pools @ q.T,
                            obstacles=self.obstacles @ q.T)


def place_discs(key: jax.Array, radii: tuple[float, ...], gap: float, arena: str, size: float,
                dim: int, candidates: int) -> jax.Array:
    """Centres (E, dim) of discs with ``radii``, inside the arena and ``gap`` apart (see module)."""
    radii_arr = jnp.asarray(radii, jnp.float32)
    count = len(radii)

    def place(carry, inp):
        centres, placed = carry
        j, k = inp
        r = radii_arr[j]
        cand = geo.sample_in_arena(k, (candidates,), dim, arena, size, margin=r)
        dist = geo.safe_norm(cand[:, None, :] - centres[None, :, :])           # (C, E)
        clear = jnp.where(placed[None, :], dist - radii_arr[None, :] - r - gap, jnp.inf)
        worst = jnp.min(clear, axis=1)
        ok = worst >= 0
        pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(worst))
        return (centres.at[j].set(cand[pick]), placed.at[j].set(True)), None

    init = (jnp.zeros((count, dim), jnp.float32), jnp.zeros((count,), bool))
    (centres, _), _ = jax.lax.scan(place, init, (jnp.arange(count), jax.random.split(key, count)))
    return centres


class Collection(SwarmEnv):
    """Resource Collection task; ``pipeline_state`` is a :class:`CollectionWorld`."""

    config_cls = CollectionConfig
    metric_names = ("mined", "agent_collisions", "obstacle_collisions", "pool_dist", "remaining")

    def _init_world(self, key: jax.Array) -> CollectionWorld:
        c = self.config
        ka, kd = jax.random.split(key)
        pos = geo.sample_in_arena(ka, (c.num_agents,), c.dim, c.arena, c.arena_size)
        discs = place_discs(kd, c.disc_radii, c.placement_gap, c.arena, c.arena_size, c.dim,
                            c.placement_candidates)
        return CollectionWorld(
            pos=pos, vel=jnp.zeros_like(pos), pools=discs[:c.num_pools],
            remaining=jnp.full((c.num_pools,), c.pool_capacity, jnp.float32),
            obstacles=discs[c.num_pools:], t=jnp.zeros((), jnp.int32))

    def _pool_geometry(self, world: CollectionWorld):
        """Vectors (N, K, n) and distances (N, K) from agents to pool centres, inside flags."""
        c = self.config
        to_pool = geo.displacement(world.pos[:, None, :], world.pools[None, :, :], c.arena,
                                   c.arena_size)
        d_pool = geo.safe_norm(to_pool)
        return to_pool, d_pool, d_pool < c.pool_radius

    def _obstacle_geometry(self, world: CollectionWorld):
        """Vector (N, n) and distance (N,) to the nearest obstacle centre, and overlap flags."""
        c = self.config
        if c.num_obstacles == 0:
            zeros = jnp.zeros_like(world.pos)
            diameter = 2.0 * c.arena_size * (1.0 if c.arena == "disk" else math.sqrt(c.dim))
            return zeros, jnp.full(zeros.shape[:1], diameter), jnp.zeros(zeros.shape[:1], bool)
        to_obs = geo.displacement(world.pos[:, None, :], world.obstacles[None, :, :], c.arena,
                                  c.arena_size)
        d_obs = geo.safe_norm(to_obs)                                           # (N, O)
        nearest = jax.nn.one_hot(jnp.argmin(d_obs, axis=1), c.num_obstacles, dtype=d_obs.dtype)
        vec = jnp.einsum("io,ion->in", nearest, to_obs)
        dist = jnp.min(d_obs, axis=1)
        return vec, dist, dist < c.agent_radius + c.obstacle_radius

    @staticmethod
    def _nearest_pool_dist(d_pool: jax.Array, remaining: jax.Array) -> jax.Array:
        """(N,) distance to the nearest non-empty pool, or to the nearest pool if all are empty."""
        full = remaining > 0
        to_full = jnp.min(jnp.where(full[None, :], d_pool, jnp.inf), axis=1)
        return jnp.where(jnp.any(full), to_full, jnp.min(d_pool, axis=1))

    def _step_world(self, world: CollectionWorld, action: jax.Array):
        # Reward (module docstring, "Reward"), after the move and this step's mining:
        #   r = mine_reward * sum_k mined_k
        #       - sum_{i<j, d_ij < 2 r_a + margin}
        #             (collision_penalty + collision_depth * max(0, 1 - d_ij / (2 r_a)))
        #       - obstacle_penalty * (agents overlapping an obstacle)
        #       + shaping_coef * S,  S = sum_i (gap_i(before) - gap_i(after))   ("progress")
        #                            S = -mean_i d_near_i                        ("distance")
        # agent_reward splits it: own mined units, half of each own pair's cost, own obstacle
        # penalty, own shaping term (own_pairs and own_shaping below also build r).
        c = self.config
        pos, vel = geo.integrate(world.pos, world.vel, action, arena=c.arena,
                                 size=c.arena_size, dt=c.dt, substeps=c.substeps,
                                 damping=c.damping, accel=c.accel, max_speed=c.max_speed)
        moved = world.replace(pos=pos, vel=vel, t=world.t + 1)
        _, d_pool, inside = self._pool_geometry(moved)
        count = jnp.sum(inside.astype(jnp.float32), axis=0)                 # (K,)
        mined = jnp.minimum(count * c.mine_rate, world.remaining)
        own_mined = inside.astype(jnp.float32) @ (mined / jnp.maximum(count, 1.0))   # (N,)
        remaining = jnp.maximum(world.remaining - mined, 0.0)
        moved = moved.replace(remaining=remaining)
        _, dist = geo.pairwise(pos, c.arena, c.arena_size)
        others = ~jnp.eye(c.num_agents, dtype=bool)
        close = (dist < 2.0 * c.agent_radius) & others                     # in contact
        near = (dist < 2.0 * c.agent_radius + c.collision_margin) & others  # penalised
        depth = jnp.where(close, 1.0 - dist / (2.0 * c.agent_radius), 0.0)   # (N, N) in [0, 1]
        pair_cost = c.collision_penalty * near.astype(jnp.float32) + c.collision_depth * depth
        pairs = 0.5 * jnp.sum(close.astype(jnp.float32))
        own_pairs = 0.5 * jnp.sum(pair_cost, axis=1)                    # half of each pair
        _, _, hit = self._obstacle_geometry(moved)
        hits = jnp.sum(hit.astype(jnp.float32))
        d_near = self._nearest_pool_dist(d_pool, remaining)
        pool_dist = jnp.mean(d_near)
        if c.shaping == "progress":      # both potentials against this step's non-empty pools
            _, d_before, _ = self._pool_geometry(world)
            d_before = self._nearest_pool_dist(d_before, remaining)
            gap = lambda d: jnp.maximum(d - c.pool_radius, 0.0)
            own_shaping = gap(d_before) - gap(d_near)
        else:
            own_shaping = -d_near / c.num_agents
        shaping = jnp.sum(own_shaping)
        total = jnp.sum(mined)
        reward = (c.mine_reward * total - jnp.sum(own_pairs)
                  - c.obstacle_penalty * hits + c.shaping_coef * shaping)
        agent_reward = (c.mine_reward * own_mined - own_pairs
                        - c.obstacle_penalty * hit.astype(jnp.float32)
                        + c.shaping_coef * own_shaping)
        metrics = {"mined": total, "agent_collisions": pairs, "obstacle_collisions": hits,
                   "pool_dist": pool_dist,
                   "remaining": jnp.sum(remaining) / (c.num_pools * c.pool_capacity)}
        return moved, reward, agent_reward, jnp.all(remaining <= 0), metrics

    def _observe(self, world: CollectionWorld) -> Obs:
        c = self.config
        n_agents = c.num_agents
        pos, vel = world.pos, world.vel
        dist, adj, rel_pos, rel_vel, valid = geo.neighbour_table(pos, vel, **c.graph_kwargs)
        to_pool, d_pool, inside = self._pool_geometry(world)
        to_obs, d_obs, _ = self._obstacle_geometry(world)
        if c.obstacle_distance_unit == "arena":
            d_obs = d_obs / c.arena_size
        full = world.remaining > 0
        in_pool = jnp.any(inside & full[None, :], axis=1).astype(pos.dtype)
        frac = world.remaining / c.pool_capacity
        own_frac = jnp.broadcast_to(frac, (n_agents, c.num_pools))
        if c.pool_order == "nearest":    # each agent's pools by distance, empty ones last
            order = jnp.argsort(d_pool + jnp.where(full, 0.0, 1e6)[None, :], axis=1)
            to_pool = jnp.take_along_axis(to_pool, order[:, :, None], axis=1)
            own_frac = jnp.take_along_axis(own_frac, order, axis=1)
        h = jnp.concatenate([own_frac, in_pool[:, None], d_obs[:, None]], axis=-1)
        x = jnp.concatenate([pos[..., None], vel[..., None], jnp.swapaxes(to_pool, 1, 2),
                             to_obs[..., None]], axis=-1)
        flat_vec = jnp.concatenate([pos[:, None], vel[:, None], rel_pos, rel_vel, to_pool,
                                    to_obs[:, None]], axis=1)
        flat_scalar = jnp.concatenate([h, valid], axis=-1)
        state_vec = jnp.concatenate([pos, vel, world.pools, world.obstacles], axis=0)
        state_scalar = jnp.concatenate([frac, in_pool, d_obs])
        return Obs(x=x, h=h, adj=adj, flat_vec=flat_vec, flat_scalar=flat_scalar,
                   state_vec=state_vec, state_scalar=state_scalar)
