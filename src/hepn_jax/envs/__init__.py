"""The three cooperative swarm tasks as pure-JAX brax environments.

``make(name, num_agents=10, **config)`` builds ``rendezvous``, ``pursuit`` or ``collection``;
every config field of the task's dataclass can be overridden by keyword. Each task is also
registered with brax (``brax.envs.get_environment(name, num_agents=..., ...)``).
Unknown task names, unknown config fields and invalid values raise ``ValueError`` naming the
field and the allowed values, before anything is traced or compiled.
"""
from __future__ import annotations

import dataclasses

from brax import envs as _brax_envs

from hepn_jax.envs.base import Obs, SwarmEnv, WorldConfig
from hepn_jax.envs.collection import Collection, CollectionConfig
from hepn_jax.envs.pursuit import Pursuit, PursuitConfig
from hepn_jax.envs.rendezvous import Rendezvous, RendezvousConfig
from hepn_jax.envs.wrappers import Rollout, TrainingWrapper, rollout
from hepn_jax.errors import ConfigError

TASKS = ("rendezvous", "pursuit", "collection")
ENV_CLASSES: dict[str, type[SwarmEnv]] = {
    "rendezvous": Rendezvous, "pursuit": Pursuit, "collection": Collection}


# The settings that reproduce the original task rules (before the learnable rewards and the
# global evader sighting became the defaults; docs/tasks.md, "Original rules"). Run folders saved
# before that change get them on loading.
ORIGINAL_RULES = {
    "rendezvous": {},
    "pursuit": {"reward": "nearest", "evader_visibility": "local", "distance_unit": "world"},
    "collection": {"shaping": "distance", "shaping_coef": 0.01, "pool_order": "fixed",
                   "collision_penalty": 1.0, "collision_margin": 0.0},
}


def config_fields(name: str) -> tuple[str, ...]:
    """The config field names accepted by ``make(name, ...)``."""
    return tuple(f.name for f in dataclasses.fields(_env_class(name).config_cls))


def _env_class(name: str) -> type[SwarmEnv]:
    if name not in ENV_CLASSES:
        raise ConfigError(f"invalid config: task={name!r}; allowed: {' | '.join(TASKS)}")
    return ENV_CLASSES[name]


def make(name: str, num_agents: int = 10, **config) -> SwarmEnv:
    """Build the task ``name`` with ``num_agents`` agents and config overrides (validated)."""
    cls = _env_class(name)
    allowed = config_fields(name)
    unknown = sorted(set(config) - set(allowed))
    if unknown:
        raise ConfigError(f"invalid config: unknown field(s) {', '.join(unknown)} for task "
                         f"{name!r}; allowed: {', '.join(allowed)}")
    return cls(num_agents=num_agents, **config)


for _name, _cls in ENV_CLASSES.items():
    _brax_envs.register_environment(_name, _cls)

__all__ = ["TASKS", "ORIGINAL_RULES", "ENV_CLASSES", "make", "config_fields", "Obs", "SwarmEnv", "WorldConfig",
           "Rendezvous", "RendezvousConfig", "Pursuit", "PursuitConfig", "Collection",
           "CollectionConfig", "TrainingWrapper", "rollout", "Rollout"]
