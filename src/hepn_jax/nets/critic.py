"""The centralised MAPPO critic shared by every method: an MLP over the global state.

With ``per_agent=False``, ``V(s)`` is evaluated once per env (a team reward needs one value per
env), on ``obs.state`` = concatenated world-frame state vectors and state scalars. With
``per_agent=True`` (per-agent credit, ``TrainConfig.credit="agent"``) the same MLP gives every
agent its own value ``V_i(s, o_i)`` from the global state concatenated with the agent's flat
observation (MAPPO's agent-specific global state), shape (N,). Architecture as the
on-policy reference critic: LayerNorm on the input, ``layers`` x [Dense(hidden), ReLU,
LayerNorm], a scalar Dense read-out with orthogonal gain 1. The spec makes this critic the
default for all methods so comparisons are about the actor; it is not rotation-invariant (ESP's
consistency loss penalises that, the others ignore it).

With a :class:`NoiseGainNet` (``TrainConfig.credit="counterfactual"``) the critic also predicts,
per agent j, the vector g_j(s, o_j) of the team advantage's first-order response to that agent's
standardised action noise z_j, A ~ sum_j g_j . z_j (:func:`hepn_jax.train.ppo.counterfactual_advantages`
uses it to take the other agents' noise out of each agent's advantage). Its parameters then sit
beside the value's: ``{"value": ..., "gain": ...}``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets.api import scale_obs
from hepn_jax.nets.mlp import MLPCore


class CriticNet(nn.Module):
    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    per_agent: bool = False               # one value per agent from (state, own observation)
    inputs: str = "state"                 # "state" | "agents" (a set of the agents' observations)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        if self.inputs == "agents":
            return self._over_agents(obs)
        inputs = obs.state
        if self.per_agent:
            flat = obs.flat
            state = jnp.broadcast_to(inputs, flat.shape[:-1] + inputs.shape[-1:])
            inputs = jnp.concatenate([state, flat], axis=-1)
        v = MLPCore(out=1, hidden=self.hidden, layers=self.layers, activation=self.activation,
                    out_gain=1.0, name="mlp")(inputs)
        return v[..., 0]

    def _over_agents(self, obs: Obs) -> jax.Array:
        """Deep Sets over the agents (Zaheer et al. 2017): every agent's flat observation o_i is
        embedded by one shared MLP phi, the embeddings are averaged, and rho reads the mean
        (and, with ``per_agent``, agent i's own embedding beside it):
        ``V(s) = rho(mean_j phi(o_j))``, ``V_i(s) = rho(mean_j phi(o_j), phi(o_i))``. The value
        is then the same for every ordering of the agents, which a state MLP must learn."""
        phi = MLPCore(out=self.hidden, hidden=self.hidden, layers=1, activation=self.activation,
                      out_gain=1.0, name="phi")(obs.flat)                    # (N, hidden)
        pooled = jnp.mean(phi, axis=-2)
        if self.per_agent:
            pooled = jnp.concatenate([jnp.broadcast_to(pooled, phi.shape), phi], axis=-1)
        v = MLPCore(out=1, hidden=self.hidden, layers=self.layers, activation=self.activation,
                    out_gain=1.0, name="rho")(pooled)
        return v[..., 0]


class NoiseGainNet(nn.Module):
    """g_j(s, o_j) in R^n for every agent j: the critic's MLP over the global state concatenated
    with agent j's flat observation, n outputs (the world's dimension, read from ``obs.x``),
    read-out gain 0.01 so the first predictions are ~0 and the first advantages the team's."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        flat = obs.flat
        state = jnp.broadcast_to(obs.state, flat.shape[:-1] + obs.state.shape[-1:])
        return MLPCore(out=obs.x.shape[-2], hidden=self.hidden, layers=self.layers,
                       activation=self.activation, out_gain=0.01, name="mlp")(
            jnp.concatenate([state, flat], axis=-1))


@dataclasses.dataclass(frozen=True)
class Critic:
    """``init(key, obs) -> params``; ``apply(params, obs) -> value`` for ONE env (vmap for more):
    a scalar, or (N,) with ``per_agent``; with a ``gain_module``, ``gain(params, obs)`` -> (N, n)."""

    module: CriticNet
    obs_scale: float = 1.0          # multiplies the state's vectors (see nets.api.scale_obs)
    obs_transform: str = "linear"   # then "linear" | "log" (nets.api.scale_obs)
    gain_module: NoiseGainNet | None = None

    def _scaled(self, obs: Obs) -> Obs:
        return scale_obs(obs, self.obs_scale, self.obs_transform)

    def init(self, key: jax.Array, obs: Obs) -> Any:
        if self.gain_module is None:
            return self.module.init(key, self._scaled(obs))
        k_value, k_gain = jax.random.split(key)
        return {"value": self.module.init(k_value, self._scaled(obs)),
                "gain": self.gain_module.init(k_gain, self._scaled(obs))}

    def apply(self, params: Any, obs: Obs) -> jax.Array:
        if self.gain_module is not None:
            params = params["value"]
        return jnp.asarray(self.module.apply(params, self._scaled(obs)), jnp.float32)

    def gain(self, params: Any, obs: Obs) -> jax.Array:
        return jnp.asarray(self.gain_module.apply(params["gain"], self._scaled(obs)), jnp.float32)
