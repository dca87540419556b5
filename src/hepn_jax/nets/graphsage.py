"""GraphSAGE actor (Hamilton et al. 2017, mean aggregator) over the communication graph.

Also HEPN's GPN ablation: the paper's Table 1 says GPN "is essentially a basic GNN; we use the
results of GraphSAGE here", so ``make('gpn')`` and ``make('graphsage')`` build this same network.

Layer (mean aggregator, one per ``layers``):
    nbr_i = sum_j A_ij z_j / max(deg_i, 1)          (zero for an isolated agent, never 0/0)
    z_i'  = act(W [z_i ; nbr_i] + b)
    z_i'  = z_i' / sqrt(||z_i'||^2 + eps)           (L2 normalisation, safe at z_i' = 0)
then the Gaussian mean head Dense(n) (orthogonal gain 0.01, as the MAPPO head).

Choices where the spec is silent:
* Node input (``features``): ``'node'`` (default) = the agent's own structured observation,
  x_i flattened (n * M) concatenated with h_i (D). Its size does not depend on N, so parameters
  trained at N = 10 apply at N = 30 (the transfer study). ``'flat'`` = ``obs.flat`` (own features
  plus the k-nearest-neighbour table), whose size changes with k = min(N - 1, 10).
* The input is LayerNorm-ed per agent (MAPPO input normalisation), ReLU non-linearity, width 64,
  no neighbour sampling (the full neighbourhood; N is small), no self-loop beyond the concat.
* ``pair_term="radial"`` (off by default; the trainer's default on Collection) adds the radial
  pair term of ``nets.mlp`` on the flat observation's neighbour block to the mean.
Every operation is per agent or a masked sum over the adjacency, so the network is
permutation-equivariant; acting on raw coordinates, it is not rotation-equivariant.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets.mlp import ACTION_GAIN, ACTIVATIONS, HIDDEN_GAIN, RadialPairs, dense

FEATURES = ("node", "flat")
L2_EPS = 1e-8


def node_features(obs: Obs, features: str) -> jax.Array:
    """(N, F) per-agent input of a non-equivariant graph network."""
    if features == "flat":
        return obs.flat
    x = obs.x.reshape(obs.x.shape[:-2] + (-1,))
    return jnp.concatenate([x, obs.h], axis=-1)


def neighbour_mean(adj: jax.Array, z: jax.Array) -> jax.Array:
    """Mean of the neighbours' rows of ``z`` (N, F) over ``adj`` (N, N); zeros where deg = 0."""
    deg = jnp.sum(adj, axis=-1, keepdims=True)
    return (adj @ z) / jnp.maximum(deg, 1.0)


def l2_normalise(z: jax.Array, eps: float = L2_EPS) -> jax.Array:
    return z * jax.lax.rsqrt(jnp.sum(jnp.square(z), axis=-1, keepdims=True) + eps)


class SAGELayer(nn.Module):
    """One mean-aggregator GraphSAGE layer (concat own + neighbour mean, linear, act, L2)."""

    width: int = 64
    activation: str = "relu"
    normalise: bool = True

    @nn.compact
    def __call__(self, z: jax.Array, adj: jax.Array) -> jax.Array:
        z = jnp.concatenate([z, neighbour_mean(adj, z)], axis=-1)
        z = ACTIVATIONS[self.activation](dense(self.width, HIDDEN_GAIN, name="linear")(z))
        return l2_normalise(z) if self.normalise else z


class GraphSAGE(nn.Module):
    """``layers`` SAGE layers on (node features, adj), then Dense(n) -> (mean (N, n), {})."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    features: str = "node"
    normalise: bool = True
    pair_term: str = "none"          # nets.mlp.PAIR_TERMS: "radial" adds nets.mlp.RadialPairs

    @nn.compact
    def __call__(self, obs: Obs):
        n = obs.flat_vec.shape[-1]
        adj = obs.adj.astype(jnp.float32)
        z = nn.LayerNorm(name="input_norm")(node_features(obs, self.features))
        for i in range(self.layers):
            z = SAGELayer(self.hidden, self.activation, self.normalise, name=f"sage_{i}")(z, adj)
        mean = dense(n, ACTION_GAIN, name="out")(z)
        if self.pair_term == "radial":
            mean = mean + RadialPairs(name="pairs")(*obs.neighbours())
        return mean, {}
