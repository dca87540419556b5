"""Imitation of a scripted teacher: an optional actor loss that pulls PPO towards a reference.

With ``TrainConfig.teacher`` set to one of the task's reference controllers
(``envs.scripted.names``, e.g. Pursuit's ``"ring"``, or the privileged ``"encircle"``), the
rollout also records the teacher's action on every state the *learner* visits (so the labels
follow the learner's own state distribution, as in DAgger, Ross et al. 2011), squashed by norm
as the environment applies it. The actor loss then gains

    teacher_coef * mean_{b, i} |mu_theta(o_{b,i}) - squash(a_teacher(o_{b,i}))|^2

(``HParams.teacher_coef``, default 1, traced, so a sweep can vary it; ``TrainConfig.teacher_schedule``
keeps it constant or lets it fall linearly to 0 at the last update). It acts on the mean only,
so the noise PPO explores with is left to PPO. This is learning from demonstrations, not from
the reward alone: runs that use it say so (docs/hepn.md, "Learning from a teacher").
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from hepn_jax.envs import geometry as geo
from hepn_jax.envs import scripted

SCHEDULES = ("constant", "linear")


def teachers(task: str) -> tuple[str, ...]:
    """The references of ``task`` that can teach ('zero' teaches nothing)."""
    return tuple(n for n in scripted.names(task) if n != "zero")


def make_teacher(task: str, name: str, num_neighbours: int):
    """``teach(obs) -> actions (E, N, n)`` over a batch of envs: the reference ``name``'s
    actions, squashed by norm (:func:`~hepn_jax.envs.geometry.squash_action`)."""
    act = scripted.make(task, name)
    return jax.vmap(lambda obs: geo.squash_action(act(obs, num_neighbours)))


def imitation_loss(mean: jax.Array, target: jax.Array) -> jax.Array:
    """Mean over samples and agents of the squared distance of the policy mean to the teacher's
    action (both (..., N, n), world frame, so the loss is O(n)-invariant)."""
    return jnp.mean(jnp.sum(jnp.square(mean - target), axis=-1))


def coef_fraction(schedule: str, update, num_updates: int):
    """The multiplier of ``teacher_coef`` during update ``update`` (0-based)."""
    if schedule == "constant":
        return jnp.float32(1.0)
    return 1.0 - update.astype(jnp.float32) / num_updates
