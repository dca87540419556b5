"""The environment contract every swarm task follows: config, structured observation, base class.

A task is a ``brax.envs.base.Env`` whose ``State.pipeline_state`` is the task's own world pytree,
whose ``State.obs`` is an :class:`Obs`, whose ``reward`` is the scalar team reward and whose
``metrics`` hold per-step task quantities (floats). Everything is fixed-shape and pure, so
``reset``/``step`` jit and vmap.
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

from hepn_jax.envs.geometry import ARENAS, NEIGHBOUR_SEARCHES
from hepn_jax.errors import ConfigError, fail


_fail = fail                      # modules and tests import it under this name


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Shared world model (docs/tasks.md, "Shared world model"). Every number is a default."""

    num_agents: int = 10
    dim: int = 2                      # n: the tasks use 2; geometry and Rendezvous also run in 3
    arena: str = "disk"               # "disk" | "square" | "torus" (torus: Pursuit only)
    arena_size: float = 50.0          # disk radius, or half the side of the square / torus
    comm_radius: float = 40.0
    comm_global: bool = False         # link all pairs instead of the comm-radius graph
    dt: float = 0.01
    substeps: int = 10
    damping: float = 0.01
    accel: float = 10.0
    max_speed: float = 10.0
    max_neighbours: int = 10          # flat obs keeps k = min(N - 1, max_neighbours) neighbours;
                                      # 0: none (graph methods never read them;
                                      # 1.7-2.2x faster step)
    neighbour_search: str = "auto"    # how the table is found, not what it holds: "rank" |
                                      # "top_k" | "auto" (rank up to N = 32; geometry.py)

    allowed_arenas: ClassVar[tuple[str, ...]] = ("disk", "square")

    @property
    def k_neighbours(self) -> int:
        return min(self.num_agents - 1, self.max_neighbours)

    @property
    def graph_kwargs(self) -> dict:
        """The keyword arguments of :func:`geometry.neighbour_table` for this world."""
        return dict(arena=self.arena, size=self.arena_size, comm_radius=self.comm_radius,
                    comm_global=self.comm_global, k=self.k_neighbours,
                    search=self.neighbour_search)

    def validate(self) -> "WorldConfig":
        """Raise ``ValueError`` naming the field and the allowed values; return self."""
        if not isinstance(self.num_agents, int) or self.num_agents < 2:
            _fail("num_agents", self.num_agents, "an integer >= 2")
        if self.dim not in (2, 3):
            _fail("dim", self.dim, "2 or 3")
        if self.arena not in self.allowed_arenas:
            _fail("arena", self.arena, " | ".join(self.allowed_arenas))
        assert set(self.allowed_arenas) <= set(ARENAS)
        for name in ("arena_size", "comm_radius", "dt", "accel", "max_speed"):
            if not getattr(self, name) > 0:
                _fail(name, getattr(self, name), "a number > 0")
        if not 0 <= self.damping < 1:
            _fail("damping", self.damping, "0 <= damping < 1")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            _fail("substeps", self.substeps, "an integer >= 1")
        if not isinstance(self.max_neighbours, int) or self.max_neighbours < 0:
            _fail("max_neighbours", self.max_neighbours, "an integer >= 0")
        if self.neighbour_search not in NEIGHBOUR_SEARCHES:
            _fail("neighbour_search", self.neighbour_search, " | ".join(NEIGHBOUR_SEARCHES))
        return self


@struct.dataclass
class Obs:
    """Structured per-agent observation of one env (leading batch axes are added by vmap).

    x           (N, n, M)  equivariant vector features: world rotation Q maps each column to Q col
    h           (N, D)     invariant scalars
    adj         (N, N)     0/1 communication graph, no self-loops
    flat_vec    (N, V, n)  the vector part of the flat per-agent observation
    flat_scalar (N, S)     the scalar part of the flat per-agent observation
    state_vec   (G, n)     vector part of the global state (centralised critic)
    state_scalar (C,)      scalar part of the global state

    Splitting vectors from scalars lets any symmetry element act on an observation without
    knowing the task (:meth:`transform`); ``flat`` and ``state`` are the concatenated forms.
    """

    x: jax.Array
    h: jax.Array
    adj: jax.Array
    flat_vec: jax.Array
    flat_scalar: jax.Array
    state_vec: jax.Array
    state_scalar: jax.Array

    @property
    def flat(self) -> jax.Array:
        """(..., N, V * n + S): the per-agent vector for non-graph methods."""
        v = self.flat_vec
        return jnp.concatenate([v.reshape(v.shape[:-2] + (-1,)), self.flat_scalar], axis=-1)

    @property
    def state(self) -> jax.Array:
        """(..., G * n + C): the global state for a centralised critic."""
        v = self.state_vec
        return jnp.concatenate([v.reshape(v.shape[:-2] + (-1,)), self.state_scalar], axis=-1)

    def neighbours(self) -> tuple[jax.Array, jax.Array]:
        """The flat observation's k-nearest-neighbour block: relative positions (..., N, k, n) and
        valid flags (..., N, k). Every task lays the flat observation out as [pos, vel, the k
        relative positions, ...] and [h, the k valid flags], so k is ``flat_scalar``'s width less
        ``h``'s."""
        k = self.flat_scalar.shape[-1] - self.h.shape[-1]
        return self.flat_vec[..., 2:2 + k, :], self.flat_scalar[..., self.h.shape[-1]:]

    def transform(self, q: jax.Array) -> "Obs":
        """Apply the orthogonal world transform ``q`` (n, n) to every vector, scalars unchanged."""
        return self.replace(
            x=jnp.einsum("ab,...bm->...am", q, self.x),
            flat_vec=jnp.einsum("ab,...b->...a", q, self.flat_vec),
            state_vec=jnp.einsum("ab,...b->...a", q, self.state_vec),
        )


class SwarmEnv(Env):
    """Base of the three tasks. Subclasses implement ``_init_world``, ``_step_world``, ``_observe``.

    * ``_init_world(key) -> world`` draws a fresh initial world pytree (must include ``t``, the
      step counter, as an int32 scalar).
    * ``_step_world(world, action) -> (world, reward, agent_reward, terminated, metrics)``:
      ``reward`` is the team reward and ``agent_reward`` (N,) its split over the agents (each
      agent's own terms; they sum to ``reward``), which ``state.info['agent_reward']`` carries
      for per-agent credit assignment.
    * ``_observe(world) -> Obs``.
    """

    config_cls: ClassVar[type] = WorldConfig
    metric_names: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: WorldConfig | None = None, **overrides):
        config = config if config is not None else self.config_cls()
        if overrides:
            allowed = [f.name for f in dataclasses.fields(config)]
            unknown = sorted(set(overrides) - set(allowed))
            if unknown:
                raise ConfigError(f"invalid config: unknown field(s) {', '.join(unknown)} for "
                                 f"{type(self).__name__}; allowed: {', '.join(allowed)}")
            config = dataclasses.replace(config, **overrides)
        self.config = config.validate()

    # --- brax protocol -------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        world = self._init_world(rng)
        obs = self._observe(world)
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in self.metric_names}
        info = {"agent_reward": jnp.zeros((self.config.num_agents,), jnp.float32)}
        return State(pipeline_state=world, obs=obs, reward=zero, done=zero, metrics=metrics,
                     info=info)

    def step(self, state: State, action: jax.Array) -> State:
        self.check_action(action)
        action = jnp.asarray(action).astype(jnp.float32)
        world, reward, agent_reward, terminated, metrics = self._step_world(
            state.pipeline_state, action)
        obs = self._observe(world)
        info = {**state.info, "agent_reward": agent_reward.astype(jnp.float32)}
        return state.replace(pipeline_state=world, obs=obs, reward=reward.astype(jnp.float32),
                             done=terminated.astype(jnp.float32), metrics=metrics, info=info)

    def check_action(self, action) -> None:
        want = (self.config.num_agents, self.config.dim)
        if tuple(action.shape[-2:]) != want:
            raise ValueError(f"action shape {tuple(action.shape)} is invalid; expected {want} "
                             "(num_agents, dim) per env")

    @property
    def observation_size(self) -> int:
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs   # shapes only, no compute
        return int(obs.flat_vec.shape[-2] * obs.flat_vec.shape[-1] + obs.flat_scalar.shape[-1])

    @property
    def action_size(self) -> int:
        return self.config.dim

    @property
    def backend(self) -> str:
        return "jax"

    # --- task hooks ----------------------------------------------------------------------------
    @abc.abstractmethod
    def _init_world(self, key: jax.Array) -> Any:
        """A fresh initial world pytree."""

    @abc.abstractmethod
    def _step_world(self, world: Any, action: jax.Array):
        """(world, reward, agent_reward (N,), terminated, metrics) after one env step."""

    @abc.abstractmethod
    def _observe(self, world: Any) -> Obs:
        """The structured observation of ``world``."""
