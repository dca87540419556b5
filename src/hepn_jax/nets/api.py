"""The actor contract shared by every method, and the isotropic Gaussian policy around it.

A method's network is a Flax Linen module applied to ONE env's :class:`hepn_jax.envs.base.Obs`
(N agents; the trainer vmaps over envs) that returns ``(mean, aux)``: the (N, n) world-frame
action mean and a dict of scalars the losses need (for HEPN: ``partition_loss``).

The policy distribution is a Gaussian with that mean and ONE shared, state-independent log-std
(isotropic, so log pi(Q a | Q s) = log pi(a | s)). Log-probs are of the unsquashed sample; the
environment squashes by norm. The log-std is kept in ``[log_std_min, log_std_max]`` (the trainer
projects it back after every step, :meth:`Policy.project`): with a small sigma the squash is
rarely active, so the mean action, which evaluation applies, is the action PPO trained
(docs/hepn.md, "Policy distribution"). That holds while the mean stays in the unit ball, which
``mean_bound="tanh"`` (the default, :func:`bound_mean`) ensures; ``"none"`` leaves it unbounded.

``obs_scale`` multiplies every observation vector (``x``, ``flat_vec``, ``state_vec``) before
the network: one scalar for all vectors, so equivariance is untouched. ``obs_transform`` then
maps each scaled vector w: ``"linear"`` keeps it, ``"log"`` takes unit(w) log(1 + |w|), a radial
rescale (so it commutes with every rotation and reflection) that keeps contact-scale vectors
(|w| ~ 1) as visible as arena-scale ones (|w| ~ 50 -> 3.9). The trainer sets ``obs_scale`` to
1 / arena_size for ``"linear"`` and to 1 (one world unit, the agents' radius) for ``"log"``
(docs/hepn.md, "Observation scale").
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs

Params = Any
MEAN_BOUNDS = ("none", "tanh")


def bound_mean(mean: jax.Array, kind: str) -> jax.Array:
    """The policy mean as the Gaussian sees it. ``"tanh"``: m tanh(|m|) / |m|, a radial map
    into the open unit ball (the direction kept, so it commutes with every rotation and
    reflection); ``"none"``: m as the network gives it (the env squashes by norm)."""
    if kind == "none":
        return mean
    r2 = jnp.sum(jnp.square(mean), axis=-1, keepdims=True)
    tiny = r2 < 1e-12
    r = jnp.sqrt(jnp.where(tiny, 1.0, r2))          # no 0/0 in the value or the gradient
    return mean * jnp.where(tiny, 1.0 - r2 / 3.0, jnp.tanh(r) / r)


def gaussian_log_prob(action: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Sum over the n action components of an isotropic Gaussian log-density, shape (N,)."""
    n = action.shape[-1]
    z2 = jnp.sum(jnp.square(action - mean), axis=-1) * jnp.exp(-2.0 * log_std)
    return -0.5 * z2 - n * log_std - 0.5 * n * math.log(2.0 * math.pi)


def gaussian_entropy(log_std: jax.Array, n: int) -> jax.Array:
    return n * (log_std + 0.5 * math.log(2.0 * math.pi * math.e))


OBS_TRANSFORMS = ("linear", "log")


def log_radial(w: jax.Array, axis: int) -> jax.Array:
    """unit(w) * log(1 + |w|) along the vector ``axis`` (0 -> 0, with a finite gradient)."""
    sq = jnp.sum(jnp.square(w), axis=axis, keepdims=True)
    small = sq < 1e-12
    r = jnp.sqrt(jnp.where(small, 1.0, sq))
    return w * jnp.where(small, 1.0, jnp.log1p(r) / r)


def scale_obs(obs: Obs, scale: float, transform: str = "linear") -> Obs:
    """Every vector of ``obs`` times the scalar ``scale``, then ``transform`` (module docstring;
    scalars unchanged). ``x`` holds its components on axis -2, ``flat_vec`` and ``state_vec``
    on axis -1."""
    if scale == 1.0 and transform == "linear":
        return obs
    x, flat_vec, state_vec = obs.x * scale, obs.flat_vec * scale, obs.state_vec * scale
    if transform == "log":
        x, flat_vec, state_vec = log_radial(x, -2), log_radial(flat_vec, -1), log_radial(state_vec, -1)
    return obs.replace(x=x, flat_vec=flat_vec, state_vec=state_vec)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A network plus the shared-log-std Gaussian. Methods with special sampling subclass this.

    ``extras`` is whatever ``sample`` must hand to ``evaluate`` through the rollout buffer
    (empty for most methods; the sampled DAG for GCS).
    """

    name: str
    module: nn.Module
    init_log_std: float = -0.5
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    obs_scale: float = 1.0
    obs_transform: str = "linear"
    mean_bound: str = "tanh"        # :func:`bound_mean`

    def init(self, key: jax.Array, obs: Obs) -> Params:
        return {"net": self.module.init(key, self.scaled(obs)),
                "log_std": jnp.asarray(self.init_log_std, jnp.float32)}

    def scaled(self, obs: Obs) -> Obs:
        """``obs`` with every vector multiplied by ``obs_scale``, then ``obs_transform``."""
        return scale_obs(obs, self.obs_scale, self.obs_transform)

    def project(self, params: Params, log_std_max=None) -> Params:
        """``params`` with the log-std clipped into its bounds (after an optimiser step);
        ``log_std_max`` (may be traced) replaces the upper bound when given."""
        upper = self.log_std_max if log_std_max is None else log_std_max
        return {**params, "log_std": jnp.clip(params["log_std"], self.log_std_min, upper)}

    def mean(self, params: Params, obs: Obs):
        """(mean (N, n), aux dict) for one env."""
        mean, aux = self.module.apply(params["net"], self.scaled(obs))
        return bound_mean(mean, self.mean_bound), aux

    def sample(self, params: Params, obs: Obs, key: jax.Array):
        """(action (N, n), log_prob (N,), extras) for one env."""
        mean, _ = self.mean(params, obs)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
        return action, gaussian_log_prob(action, mean, params["log_std"]), {}

    def evaluate(self, params: Params, obs: Obs, action: jax.Array, extras: Any):
        """(log_prob (N,), entropy (N,), aux) of a stored action under the current params."""
        mean, aux = self.mean(params, obs)
        log_prob = gaussian_log_prob(action, mean, params["log_std"])
        entropy = jnp.broadcast_to(gaussian_entropy(params["log_std"], action.shape[-1]), log_prob.shape)
        return log_prob, entropy, aux

    def noise(self, params: Params, obs: Obs, action: jax.Array, extras: Any) -> jax.Array:
        """The standardised noise z (N, n) that drew ``action``: (action - mean) / sigma."""
        mean, _ = self.mean(params, obs)
        return (action - mean) * jnp.exp(-params["log_std"])

    def extra_loss(self, aux: dict, advantages: jax.Array, hparams: dict):
        """Method-specific loss added to the actor loss, for one env: (scalar, metrics dict).

        ``advantages`` (N,) are the normalised advantages of that env's agents; ``hparams`` the
        traced training scalars (``partition_coef``, ...). Default: the partition loss if the
        network reports one.
        """
        if "partition_loss" in aux:
            loss = aux["partition_loss"]
            return hparams["partition_coef"] * loss, {"partition_loss": loss}
        return jnp.zeros(()), {}
