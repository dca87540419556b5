"""Rendezvous (Hüttenrauch et al., JMLR 2019): N agents gather without a given meeting point.

Rules and constants: docs/tasks.md, "Rendezvous" (and "Shared world model" for the dynamics, the
arena and the graph). Works in n = 2 and n = 3 on the disk and square arenas.

Description
-----------
N agents with the shared holonomic dynamics gather anywhere in the arena; nothing marks a
meeting point, so the only cue is where the others are.

Observation
-----------
k = min(N - 1, ``max_neighbours``) table rows; "neighbour" means linked in ``adj``.

* ``x`` (N, n, 2): [own position, own velocity].
* ``h`` (N, 2): [own speed |v_i|, fraction of the other N - 1 agents that are neighbours].
* ``adj`` (N, N): the comm-radius graph, |x_i - x_j| < ``comm_radius`` (40), no self-loops;
  ``comm_global`` links every pair.
* ``flat_vec`` (N, 2 + 2k, n): [own position, own velocity, the k nearest neighbours' relative
  positions, their relative velocities] (neighbour minus own, zero rows where fewer are in range);
  ``flat_scalar`` (N, 2 + k): [h, the k rows' valid flags].
* ``state_vec`` (2N, n): every position, then every velocity; ``state_scalar`` (2N,): every
  agent's ``h``.

Action
------
The shared world model's: u_i in R^n per agent, squashed by norm to u_i / max(1, |u_i|)
(:func:`geometry.squash_action`), then integrated as acceleration.

Reward
------
The shared team reward, with d_ij the distances after the move, R = ``comm_radius``,
P = N (N - 1) / 2 unordered pairs and u_i the applied (squashed) action::

    r = -(1 / P) * sum_{i<j} min(d_ij, R) / R
        - action_penalty * sum_i |u_i|^2 / (N n)           # action_penalty = 0.001

i.e. minus the mean over unordered pairs of min(d_ij, R) / R, minus ``action_penalty`` times
the mean squared action component. Agent i's share (``info["agent_reward"]``, the shares sum
to r) is half of its pairs' terms and its own action penalty:
r_i = -(1 / (2P)) sum_{j != i} min(d_ij, R) / R - action_penalty |u_i|^2 / (N n).

Start
-----
Positions uniform in the arena, velocities zero.

Termination
-----------
None: no early termination; episodes end at the time limit only (``TrainingWrapper``'s
``episode_length``).

Choices made where the paper is silent
--------------------------------------
* The action penalty uses the *applied* action, i.e. after norm squashing, as the original
  penalised its clipped action; the penalty is thus invariant and bounded by ``action_penalty/n``.
* The comm-radius graph (or the ``comm_global`` graph) also decides which neighbours count in
  ``h`` and which rows of the flat observation are valid.
* Relative velocity in the flat observation is neighbour velocity minus own velocity.
* The global state holds every position and velocity (vectors) and every agent's ``h`` (scalars).
* Metrics are per-step: ``pairwise_distance_sum`` (the behaviour metric of paper Table 3, read at
  steps 50/100/200 by the evaluation), ``mean_pairwise_distance``, ``max_pairwise_distance``,
  ``mean_neighbour_fraction`` and ``mean_speed``.
* Speed (profiled with XLA cost analysis on CPU): the dynamics run on per-axis component arrays
  (see :func:`geometry.integrate`); the neighbour table is found by comparison ranks up to
  N = 32 and by ``lax.top_k`` above (:func:`geometry.nearest_neighbours`; measured in
  ``experiments/results/bench_geometry.md``).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from hepn_jax.envs import geometry as geo
from hepn_jax.envs.base import Obs, SwarmEnv, WorldConfig, _fail

@dataclasses.dataclass(frozen=True)
class RendezvousConfig(WorldConfig):
    """Rendezvous constants; every number is a default (docs/tasks.md)."""

    action_penalty: float = 0.001

    def validate(self) -> "RendezvousConfig":
        super().validate()
        if not self.action_penalty >= 0:
            _fail("action_penalty", self.action_penalty, "a number >= 0")
        return self


@struct.dataclass
class RendezvousWorld:
    """Everything dynamic in one Rendezvous env: positions, velocities (N, n) and the step ``t``."""

    pos: jax.Array
    vel: jax.Array
    t: jax.Array

    def transform(self, q: jax.Array) -> "RendezvousWorld":
        """The world with the orthogonal map ``q`` applied to every vector."""
        return self.replace(pos=self.pos @ q.T, vel=self.vel @ q.T)


class Rendezvous(SwarmEnv):
    """Rendezvous task; ``pipeline_state`` is a :class:`RendezvousWorld`."""

    config_cls = RendezvousConfig
    metric_names = ("pairwise_distance_sum", "mean_pairwise_distance", "max_pairwise_distance",
                    "mean_neighbour_fraction", "mean_speed")

    def _init_world(self, key: jax.Array) -> RendezvousWorld:
        c = self.config
        pos = geo.sample_in_arena(key, (c.num_agents,), c.dim, c.arena, c.arena_size)
        return RendezvousWorld(pos=pos, vel=jnp.zeros_like(pos), t=jnp.zeros((), jnp.int32))

    def _step_world(self, world: RendezvousWorld, action: jax.Array):
        # Reward (module docstring, "Reward"), d_ij after the move, R = comm_radius, u applied:
        #   r   = -mean_{i<j} min(d_ij, R) / R - action_penalty * mean(u ** 2)
        #   r_i = -sum_{j != i} min(d_ij, R) / R / (2 P) - action_penalty * |u_i|^2 / (N n)
        # with P = N (N - 1) / 2; ``capped`` below is symmetric with a zero diagonal, so half its
        # total is the sum over unordered pairs.
        c = self.config
        pos, vel = geo.integrate(world.pos, world.vel, action, arena=c.arena, size=c.arena_size,
                                 dt=c.dt, substeps=c.substeps, damping=c.damping, accel=c.accel,
                                 max_speed=c.max_speed)
        world = RendezvousWorld(pos=pos, vel=vel, t=world.t + 1)
        _, dist = geo.pairwise(pos, c.arena, c.arena_size)
        n_agents = c.num_agents
        pairs = n_agents * (n_agents - 1) / 2.0
        capped = jnp.minimum(dist, c.comm_radius) / c.comm_radius
        u = geo.squash_action(action)
        reward = (-0.5 * jnp.sum(capped) / pairs
                  - c.action_penalty * jnp.sum(u * u) / u.size)
        # agent i's share: half of its pairs' terms and its own action penalty
        agent_reward = (-0.5 * jnp.sum(capped, axis=1) / pairs
                        - c.action_penalty * jnp.sum(u * u, axis=1) / u.size)
        adj = geo.comm_graph(dist, c.comm_radius, c.comm_global)
        total = 0.5 * jnp.sum(dist)
        metrics = {
            "pairwise_distance_sum": total,
            "mean_pairwise_distance": total / pairs,
            "max_pairwise_distance": jnp.max(dist),
            "mean_neighbour_fraction": jnp.sum(adj) / (n_agents * (n_agents - 1)),
            "mean_speed": jnp.sum(geo.safe_norm(vel)) / n_agents,
        }
        return world, reward, agent_reward, jnp.zeros((), bool), metrics

    def _observe(self, world: RendezvousWorld) -> Obs:
        c = self.config
        n_agents = c.num_agents
        pos, vel = world.pos, world.vel
        dist, adj, rel_pos, rel_vel, valid = geo.neighbour_table(pos, vel, **c.graph_kwargs)
        speed = geo.safe_norm(vel)
        frac = jnp.sum(adj, axis=-1) / (n_agents - 1)
        h = jnp.stack([speed, frac], axis=-1)
        x = jnp.stack([pos, vel], axis=-1)
        flat_vec = jnp.concatenate([pos[:, None], vel[:, None], rel_pos, rel_vel], axis=1)
        flat_scalar = jnp.concatenate([h, valid], axis=-1)
        return Obs(x=x, h=h, adj=adj, flat_vec=flat_vec, flat_scalar=flat_scalar,
                   state_vec=jnp.concatenate([pos, vel], axis=0), state_scalar=h.reshape(-1))
