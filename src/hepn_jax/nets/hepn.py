"""HEPN (paper Section 4) and its no-hierarchy ablation EPN, as Flax Linen modules on ONE env.

    ECM  (Eq. 4-9):   L EGN layers on (x, h, A); p_i = softmax(Linear(h_i^(L))) (K clusters);
                      x_k, h_k pooled with P; A_high = P^T A P (weighted).
    ERM  (Eq. 12-15): EGN layers on the K-node graph (x_k, h_k, A_high); x_i,map = sum_k p_ik x_k,
                      h_i,map = sum_k p_ik h_k.
    ACT  (Eq. 16-17): x_hat_i = x_i^(0) - mean_{j in N(i)} x_j^(0) (likewise x_hat_i,map),
                      h_out_i = phi_o(||x_hat_i||^2, ||x_hat_i,map||^2, h_i^(0), h_i,map) in R^M,
                      a_i = (x_i,map - x_i^(0)) h_out_i in R^n.

``HEPN(config)(obs) -> (mean (N, n), aux)`` with aux = {partition_loss (scalar), P (N, K),
edge_weights (N, N), adj_high (K, K)}. EPN (``hierarchical=False``) uses the low-level EGN output
in place of the remapped features and returns an empty aux. Parameters never depend on N.

Choices made where the paper and spec are silent (all config values):

* h^(0) = Linear(width)(obs.h) before the first EGN layer; phi_o sees the raw obs.h as "h_i".
* The cluster logits are a linear read-out of h^(L) (Eq. 6 applies softmax to h^(L) directly,
  which would tie the width to K).
* High-level features are the count-normalised mean (``pooling='mean'``); ``'sum'`` is Eq. 7-8.
* x is multiplied by ``x_scale`` first (a scalar, so equivariance holds); use ~1 / arena size for
  world-unit observations. The norms fed to phi_o go through log1p when ``log_invariants``.
* An agent without neighbours has x_hat = 0 (no relative information).
* The action a_i moves agent i only along the M columns of x_i,map - x_i^(0) (Eq. 17), so it
  cannot push away from one close neighbour; ``pair_term="radial"`` (off by default; the
  trainer's default on Collection) adds
  sum_j w(|r_ij|) r_ij / |r_ij| over the flat observation's k nearest neighbours, w a small MLP
  of the distance (``nets.mlp.RadialPairs``; equivariant, docs/hepn.md "Learning from a teacher").
* phi_o is Linear(head_hidden) -> act -> Linear(M); its output kernel is orthogonal with gain
  ``head_init_gain`` (0.01, the MAPPO Gaussian head's gain), so a fresh policy's action means are
  near zero, as the MLP baseline's are. ``coord_init_gain`` is the EGN layers' (see egn.py).
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets import cluster
from hepn_jax.nets.egn import (ACTIVATIONS, AGGREGATIONS, COORD_GATES, FORMS, MIXINGS, EGNLayer,
                               check_choice)
from hepn_jax.nets.init import orthogonal
from hepn_jax.nets.mlp import PAIR_TERMS, RadialPairs
from hepn_jax.nets.partition import edge_weights, partition_loss_from_weights
from hepn_jax.errors import fail


_fail = fail                      # modules and tests import it under this name


def _check_int(cfg, name: str, lo: int) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        _fail(name, value, f"an integer >= {lo}")


@dataclasses.dataclass(frozen=True)
class HEPNConfig:
    """Static configuration of HEPN / EPN. Defaults: spec 'EGN layer' and 'HEPN' sections."""

    num_clusters: int = 3          # K, must be < N (checked when N is known)
    low_layers: int = 2            # EGN layers in the Equivariant Cluster Module
    high_layers: int = 1           # EGN layers in the Equivariant Remap Module
    width: int = 64                # scalar feature width (h, phi_h, phi_x hidden)
    edge_width: int = 16           # phi_e hidden: the only N x N x E tensor (32 in the earliest studies)
    message_width: int = 64        # phi_e output width F (never materialised per edge)
    coord_hidden: int = 0          # phi_m hidden width (0: phi_m is linear)
    head_hidden: int = 64          # phi_o hidden width
    activation: str = "silu"
    pooling: str = "mean"          # 'mean' (count-normalised) | 'sum' (Eq. 7-8 as written)
    mixing: str = "scalar"         # phi_x / phi_m: per-column scalars | M x M matrix
    hierarchical: bool = True      # False: EPN
    x_scale: float = 1.0           # multiplies obs.x before anything else
    log_invariants: bool = True    # log1p on squared distances / norms fed to MLPs
    remat_edges: bool = True       # recompute the edge stage in the backward pass
    partition_eps: float = 1e-8
    coord_init_gain: float = 1e-3  # EGN phi_x / phi_m output kernels at init (EGNN's choice)
    head_init_gain: float = 0.01   # phi_o output kernel at init (MAPPO's action-head gain)
    aggregation: str = "mean"      # EGN message aggregation for h: 'mean' | 'sum' (paper)
    coord_gate: str = "tanh"       # EGN phi_x = 1 + tanh, phi_m = tanh | 'none' (paper, linear)
    # 'folded' (default): EGN reassociated, the same function 1.56x faster to train; 'plain':
    # the layer step by step as the equations (nets/egn.py, tests/test_egn.py shows them equal)
    egn_form: str = "folded"
    # 'radial': a_i += sum_j w(|r_ij|) r_ij / |r_ij| over the k nearest neighbours (nets.mlp's
    # RadialPairs); the head alone moves agents only along x_map - x (module docstring)
    pair_term: str = "none"

    def validate(self) -> "HEPNConfig":
        for name, lo in (("num_clusters", 1), ("low_layers", 1), ("high_layers", 0), ("width", 1),
                         ("edge_width", 1), ("message_width", 1), ("coord_hidden", 0),
                         ("head_hidden", 1)):
            _check_int(self, name, lo)
        for name, allowed in (("activation", ACTIVATIONS), ("pooling", cluster.POOLINGS),
                              ("mixing", MIXINGS), ("aggregation", AGGREGATIONS),
                              ("coord_gate", COORD_GATES), ("egn_form", FORMS),
                              ("pair_term", PAIR_TERMS)):
            check_choice(name, getattr(self, name), allowed)
        if not isinstance(self.hierarchical, bool):
            _fail("hierarchical", self.hierarchical, "True | False")
        if not self.x_scale > 0:
            _fail("x_scale", self.x_scale, "a number > 0")
        if not self.partition_eps > 0:
            _fail("partition_eps", self.partition_eps, "a number > 0")
        for name in ("coord_init_gain", "head_init_gain"):
            if not getattr(self, name) >= 0:
                _fail(name, getattr(self, name), "a number >= 0")
        return self


def epn_config(**config) -> HEPNConfig:
    """EPN = HEPN without the hierarchy."""
    return HEPNConfig(**{**config, "hierarchical": False}).validate()


class HEPN(nn.Module):
    """Hierarchical Equivariant Policy Network on one env's :class:`Obs`; see module docstring."""

    config: HEPNConfig = HEPNConfig()

    def _egn(self, name: str) -> EGNLayer:
        c = self.config
        return EGNLayer(width=c.width, edge_width=c.edge_width, message_width=c.message_width,
                        coord_hidden=c.coord_hidden, mixing=c.mixing, activation=c.activation,
                        log_invariants=c.log_invariants, remat_edges=c.remat_edges,
                        coord_init_gain=c.coord_init_gain, aggregation=c.aggregation,
                        coord_gate=c.coord_gate, form=c.egn_form, name=name)

    @nn.compact
    def __call__(self, obs: Obs):
        c = self.config
        num_agents = obs.x.shape[0]
        if c.hierarchical:
            cluster.check_clusters(c.num_clusters, num_agents)
        act = ACTIVATIONS[c.activation]
        x0 = obs.x * c.x_scale
        adj = obs.adj.astype(x0.dtype)

        x, h = x0, nn.Dense(c.width, name="embed")(obs.h)
        for layer in range(c.low_layers):
            x, h = self._egn(f"low_{layer}")(x, h, adj)

        aux = {}
        if c.hierarchical:
            p = nn.softmax(nn.Dense(c.num_clusters, name="cluster")(h), axis=-1)
            xk, hk, adj_high = cluster.coarsen(p, h, adj, x, c.pooling)
            for layer in range(c.high_layers):
                xk, hk = self._egn(f"high_{layer}")(xk, hk, adj_high)
            x_map, h_map = cluster.remap(p, xk), cluster.remap(p, hk)
            w = edge_weights(h, adj, c.partition_eps)
            aux = {"partition_loss": partition_loss_from_weights(p, w, adj, c.partition_eps),
                   "P": p, "edge_weights": w, "adj_high": adj_high}
        else:
            x_map, h_map = x, h

        def invariants(v):                                    # (N, n, M) -> (N, M)
            sq = jnp.sum(jnp.square(cluster.neighbour_offset(v, adj)), axis=1)
            return jnp.log1p(sq) if c.log_invariants else sq

        feats = jnp.concatenate([invariants(x0), invariants(x_map), obs.h, h_map], axis=-1)
        h_out = nn.Dense(c.head_hidden, name="head_hidden")(feats)
        h_out = nn.Dense(x0.shape[-1], name="head_out", kernel_init=orthogonal(c.head_init_gain))(
            act(h_out))                                                         # (N, M)
        mean = jnp.einsum("iam,im->ia", x_map - x0, h_out)
        if c.pair_term == "radial":
            mean = mean + RadialPairs(name="pairs")(*obs.neighbours())
        return mean, aux


def EPN(config: HEPNConfig | None = None, **overrides) -> HEPN:
    """The EPN ablation: a HEPN module with ``hierarchical=False``."""
    base = dataclasses.asdict(config) if config is not None else {}
    return HEPN(config=epn_config(**{**base, **overrides}))


def build(method: str, **config) -> nn.Module:
    """The Flax module of 'hepn', 'epn' or 'hpn' from keyword config (validated before use)."""
    if method == "hepn":
        return HEPN(config=HEPNConfig(**config).validate())
    if method == "epn":
        return HEPN(config=epn_config(**config))
    if method == "hpn":
        from hepn_jax.nets.hpn import HPN, HPNConfig
        return HPN(config=HPNConfig(**config).validate())
    _fail("method", method, "hepn | epn | hpn")
