"""HPN ablation (paper Table 1): HEPN's cluster / remap hierarchy without equivariance.

Node features are the concatenated raw vector and scalar features f_i = [vec(x_i) x_scale, h_i],
embedded to ``width``. A plain message-passing layer (same structure as the EGN's scalar path,
no geometry): s_ij = act(W_a f_i + W_b f_j + b) (edge width E, node-wise projections broadcast),
m_i = (W_2 sum_j A_ij s_ij + b_2 deg_i) / deg_i, f_i' = f_i + MLP([f_i, m_i]): the degree-normalised
mean of HEPN's default ``aggregation='mean'`` (``'sum'`` drops the 1 / deg_i; with it, features
grew with every layer, a fresh HPN's action means reached ~190 after one PPO update and the
approximate KL of single updates reached 1e3-1e12 on Rendezvous). Then the same Node Feature
Cluster (softmax read-out, pooling, A_high = P^T A P), message passing on the K-node graph, Node
Feature Remap, and an MLP action head on [f_i^(0), f_i^(L), f_i,map] -> n. Permutation-equivariant
over agents; NOT rotation-equivariant (raw coordinates enter MLPs). The partition loss uses
f^(L), exactly as HEPN uses h^(L). The action head's output kernel is orthogonal with gain
``head_init_gain`` (0.01, as HEPN's and the MAPPO MLP's).
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets import cluster
from hepn_jax.nets.egn import ACTIVATIONS, AGGREGATIONS, check_choice
from hepn_jax.nets.init import orthogonal
from hepn_jax.nets.partition import edge_weights, partition_loss_from_weights
from hepn_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class HPNConfig:
    num_clusters: int = 3
    low_layers: int = 2
    high_layers: int = 1
    width: int = 64
    edge_width: int = 32
    head_hidden: int = 64
    activation: str = "silu"
    pooling: str = "mean"
    aggregation: str = "mean"      # message aggregation: 'mean' (HEPN's default) | 'sum'
    x_scale: float = 1.0
    partition_eps: float = 1e-8
    head_init_gain: float = 0.01

    def validate(self) -> "HPNConfig":
        for name, lo in (("num_clusters", 1), ("low_layers", 1), ("high_layers", 0), ("width", 1),
                         ("edge_width", 1), ("head_hidden", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < lo:
                raise ConfigError(f"invalid config: {name}={value!r}; allowed: an integer >= {lo}")
        for name, allowed in (("activation", ACTIVATIONS), ("aggregation", AGGREGATIONS),
                              ("pooling", cluster.POOLINGS)):
            check_choice(name, getattr(self, name), allowed)
        if not self.x_scale > 0:
            raise ConfigError(f"invalid config: x_scale={self.x_scale!r}; allowed: a number > 0")
        if not self.partition_eps > 0:
            raise ConfigError(f"invalid config: partition_eps={self.partition_eps!r}; allowed: > 0")
        if not self.head_init_gain >= 0:
            raise ConfigError(f"invalid config: head_init_gain={self.head_init_gain!r}; allowed: >= 0")
        return self


class MessagePassing(nn.Module):
    """Plain (non-equivariant) message passing on one graph: (f, adj) -> f'."""

    width: int = 64
    edge_width: int = 32
    activation: str = "silu"
    aggregation: str = "mean"
    degree_eps: float = 1e-6

    @nn.compact
    def __call__(self, f: jax.Array, adj: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        a = nn.Dense(self.edge_width, name="e_src")(f)
        b = nn.Dense(self.edge_width, use_bias=False, name="e_dst")(f)
        s_sum = jnp.einsum("ij,ije->ie", adj, act(a[:, None, :] + b[None, :, :]))
        deg = jnp.sum(adj, axis=-1, keepdims=True)
        if self.aggregation == "mean":          # as HEPN's EGN: (1 / |N(i)|) sum_j A_ij m_ij
            inv_deg = 1.0 / jnp.maximum(deg, self.degree_eps)
            s_sum, deg = s_sum * inv_deg, deg * inv_deg
        msg = nn.Dense(self.width, use_bias=False, name="e_out")(s_sum)
        msg = msg + deg * self.param("e_out_bias", nn.initializers.zeros, (self.width,))
        u = nn.Dense(self.width, name="hidden")(jnp.concatenate([f, msg], axis=-1))
        return f + nn.Dense(self.width, name="out")(act(u))


class HPN(nn.Module):
    config: HPNConfig = HPNConfig()

    @nn.compact
    def __call__(self, obs: Obs):
        c = self.config
        num_agents, dim = obs.x.shape[:2]
        cluster.check_clusters(c.num_clusters, num_agents)
        act = ACTIVATIONS[c.activation]
        adj = obs.adj.astype(obs.h.dtype)
        raw = jnp.concatenate([obs.x.reshape(num_agents, -1) * c.x_scale, obs.h], axis=-1)
        f0 = nn.Dense(c.width, name="embed")(raw)
        layer = lambda name: MessagePassing(c.width, c.edge_width, c.activation,  # noqa: E731
                                            c.aggregation, name=name)

        f = f0
        for i in range(c.low_layers):
            f = layer(f"low_{i}")(f, adj)
        p = nn.softmax(nn.Dense(c.num_clusters, name="cluster")(f), axis=-1)
        _, fk, adj_high = cluster.coarsen(p, f, adj, None, c.pooling)
        for i in range(c.high_layers):
            fk = layer(f"high_{i}")(fk, adj_high)
        f_map = cluster.remap(p, fk)

        z = nn.Dense(c.head_hidden, name="head_hidden")(jnp.concatenate([f0, f, f_map], axis=-1))
        mean = nn.Dense(dim, name="head_out", kernel_init=orthogonal(c.head_init_gain))(act(z))
        w = edge_weights(f, adj, c.partition_eps)
        aux = {"partition_loss": partition_loss_from_weights(p, w, adj, c.partition_eps),
               "P": p, "edge_weights": w, "adj_high": adj_high}
        return mean, aux
