"""The Equivariant Graph Network (EGN) layer of paper Section 3.4, on ONE graph.

    m_ij = phi_e( ||x_i - x_j||^2 column-wise, h_i, h_j )
    h_i' = phi_h( h_i, sum_j A_ij m_ij )
    x_i' = x_i phi_x(h_i) + (1 / |N(i)|) sum_j A_ij (x_i - x_j) phi_m(m_ij)

``x`` is (N, n, M) (M world-frame column vectors per agent), ``h`` is (N, D), ``adj`` is (N, N)
and may be weighted (the high-level graph P^T A P); |N(i)| is the weighted degree sum_j A_ij.
:class:`EGNLayer` computes these four steps one after the other, with the messages m_ij
(N x N x F) materialised (``form='plain'``, the default).

``form='folded'`` (what HEPN and EPN use by default, ``HEPNConfig.egn_form``) is the same
function of the same parameters,
reassociated (equal to float32 rounding, tests/test_egn.py). phi_e's output layer is linear, so
sum_j A_ij m_ij = W_2 (sum_j A_ij s_ij) + b_2 deg_i with s_ij = act(phi_e's first layer), and
phi_m's first (linear) layer composes with W_2: the only edge-sized tensor is the E-wide s_ij
(E = 16 against F = 64 at the defaults). The node-wise projections of h run as one matmul, and
the x update is x_i sum_j A_ij phi_ij - sum_j A_ij phi_ij x_j. What it buys: HEPN's whole MAPPO
update (rollout, GAE, 5 epochs x 4 minibatches; Pursuit, N = 10, 64 envs x 50 steps) 1.56x
faster, 7.18 -> 4.59 s per update (median of 9 interleaved rounds; 2026-12-21, 2-core AMD EPYC
VM, CPU, jax 0.10.2; ``experiments/bench_egn.py``, docs/benchmarks.md).

Choices made where the paper and spec are silent:

* phi_e is a two-layer MLP with a linear output, Linear(E) -> act -> Linear(F), on
  [d_ij, h_i, h_j]; its first layer's weight is stored in three parts, ``e_dist`` (d_ij),
  ``e_src`` (h_i, with the bias) and ``e_dst`` (h_j).
* The edge width E defaults to 16 (32 in the earliest studies, which keep it): HEPN trains
  1.30-1.41x faster with it, and on Rendezvous (3 seeds x 400k, ``variants`` study) it evaluated at
  -31.5 +- 2.6 against -35.7 +- 4.5 for 32 (converged training return -64.4 +- 28.2 against
  -51.8 +- 5.9, one seed still catching up): with 3 seeds, no evidence of a difference either way.
  Files saved before the change load with 32 (:func:`hepn_jax.nets.legacy_defaults`).
* phi_m is Linear(F -> M) (``coord_hidden=0``, default) or Linear(F -> C) -> act -> Linear(C -> M)
  (``coord_hidden=C``). phi_x is Linear(width) -> act -> Linear(M) around the identity: a fixed
  base of 1 (identity matrix in ``mixing='matrix'``) plus tanh of the read-out (see
  ``coord_gate``), or, ungated, the read-out with its bias initialised to that base.
* The output kernels of phi_x and phi_m are initialised ``coord_init_gain`` (default 1e-3) times
  LeCun-normal, as EGNN (Satorras et al.) initialises its coordinate MLP: a fresh layer is then
  x' ~= x. With gain 1 the coordinates of a fresh 3-layer HEPN grew by up to 1e4 and PPO's
  first update blew up (approx. KL ~1e4 at lr 7e-4).
* phi_h is Linear(width) -> act -> Linear(width) on [h_i, sum_j A_ij m_ij], with a residual
  connection when the input width equals ``width``.
* ``mixing='scalar'``: phi_x and phi_m give one scalar per column (M' = M). ``mixing='matrix'``:
  they give an M x M' matrix applied on the right of x (M' = ``out_channels``). Both are
  O(n)-equivariant, since Q acts on the left.
* ``coord_gate='tanh'`` (default) bounds both coordinate coefficients: phi_x = 1 + tanh(raw)
  (identity + tanh(raw) for ``mixing='matrix'``) and phi_m = tanh(raw); ``'none'`` leaves them
  linear, as the paper writes them. Ungated, a PPO-trained HEPN produced action means of ~140 on
  rare observations after ten updates (coordinates grew x7 per layer), so the approximate KL of
  one update reached 150. The gates act on invariant scalars: equivariance is untouched.
* ``aggregation='mean'`` (default) feeds phi_h the degree-normalised message sum
  (1/|N(i)|) sum_j A_ij m_ij, as the x update already is; ``'sum'`` is the paper's sum_j m_ij.
  With sums, h grew ~8x per layer in a fresh HEPN (degree ~9 on the agent graph, weighted degree
  ~40 on P^T A P), saturating the cluster softmax at init.
* ``log_invariants=True`` feeds log1p(d_ij) instead of d_ij to phi_e (a fixed invariant first
  layer, so equivariance is untouched); raw world-unit squared distances reach 1e4.
* Isolated agents: the 1/|N(i)| factor uses max(deg, eps), and the sum it divides is then 0, so
  the update is x_i phi_x(h_i). Squared distances have no square root, so coincident agents give
  finite values and gradients.
* ``remat_edges=True`` (default) runs the edge stage (everything N x N x E or N x N x F) under
  ``jax.checkpoint``, so the backward pass recomputes it instead of storing it: less memory, for
  1.06x (folded) to 1.09x (plain) slower training updates in the measurement above.
"""
from __future__ import annotations

from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.errors import ConfigError, fail

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "silu": nn.silu, "relu": nn.relu, "tanh": jnp.tanh, "gelu": nn.gelu, "elu": nn.elu,
}
MIXINGS = ("scalar", "matrix")
AGGREGATIONS = ("mean", "sum")
COORD_GATES = ("tanh", "none")
FORMS = ("plain", "folded")


def check_choice(field: str, value, allowed) -> None:
    """Raise the project's config error unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        fail(field, value, " | ".join(allowed))


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    check_choice("activation", name, ACTIVATIONS)
    return ACTIVATIONS[name]


def column_sq_dists(x: jax.Array) -> jax.Array:
    """(N, n, M) -> (N, N, M): ||x_i[:, m] - x_j[:, m]||^2 for every pair and column."""
    diff = x[:, None] - x[None, :]
    return jnp.sum(diff * diff, axis=-2)


class EGNLayer(nn.Module):
    """One EGN layer on one graph: ``(x, h, adj) -> (x', h')``; see the module docstring."""

    width: int = 64
    edge_width: int = 16
    message_width: int = 64
    coord_hidden: int = 0
    mixing: str = "scalar"
    out_channels: int | None = None
    activation: str = "silu"
    log_invariants: bool = True
    remat_edges: bool = True
    degree_eps: float = 1e-6
    coord_init_gain: float = 1e-3
    aggregation: str = "mean"
    coord_gate: str = "tanh"
    form: str = "plain"

    def _dense(self, name: str, fan_in: int, fan_out: int, bias_init=nn.initializers.zeros,
               gain: float = 1.0):
        init = nn.initializers.variance_scaling(gain * gain, "fan_in", "truncated_normal")
        kernel = self.param(name, init, (fan_in, fan_out))
        return kernel, self.param(name + "_bias", bias_init, (fan_out,))

    @nn.compact
    def __call__(self, x: jax.Array, h: jax.Array, adj: jax.Array):
        act = activation(self.activation)
        check_choice("mixing", self.mixing, MIXINGS)
        check_choice("aggregation", self.aggregation, AGGREGATIONS)
        check_choice("coord_gate", self.coord_gate, COORD_GATES)
        check_choice("form", self.form, FORMS)
        _, _, m_in = x.shape
        m_out = m_in if self.out_channels is None else self.out_channels
        if self.mixing == "scalar" and m_out != m_in:
            raise ConfigError(f"invalid config: out_channels={self.out_channels!r}; allowed: None or "
                              f"{m_in} with mixing='scalar' (use mixing='matrix' to change M)")
        k = m_in if self.mixing == "scalar" else m_in * m_out       # phi_x / phi_m outputs
        e, f, width, d_in = self.edge_width, self.message_width, self.width, h.shape[-1]
        gate = self.coord_gate == "tanh"
        adj = adj.astype(x.dtype)

        # Parameters (created in this order, so a seed gives the same initial values as before).
        wa, ba = self._dense("e_src", d_in, e)                   # phi_e layer 1, h_i part
        wb = self.param("e_dst", nn.initializers.lecun_normal(), (d_in, e))       # h_j part
        wc = self.param("e_dist", nn.initializers.lecun_normal(), (m_in, e))      # d_ij part
        w2, b2 = self._dense("e_out", e, f)                      # phi_e layer 2 (linear output)
        hid = self.coord_hidden if self.coord_hidden else k
        gain = self.coord_init_gain
        u1, c1 = self._dense("m_in", f, hid, gain=1.0 if self.coord_hidden else gain)  # phi_m 1
        wxh, bxh = self._dense("x_hidden", d_in, width)          # phi_x layer 1
        x_base = (jnp.ones((k,), x.dtype) if self.mixing == "scalar"
                  else jnp.eye(m_in, m_out, dtype=x.dtype).reshape(-1))
        base_init = nn.initializers.zeros if gate else (lambda *_: x_base)
        wxo, bxo = self._dense("x_out", width, k, base_init, gain=gain)          # phi_x layer 2
        whh, bhh = self._dense("h_hidden", d_in + f, width)      # phi_h on [h_i, sum_j m_ij]
        who, bho = self._dense("h_out", width, width)
        u2, c2 = self._dense("m_out", hid, k, gain=gain) if self.coord_hidden else (None, None)

        def phi_e(d, h_i, h_j):                                  # (..., F)
            return act(d @ wc + h_i @ wa + ba + h_j @ wb) @ w2 + b2

        def phi_m(m):                                            # (..., k)
            out = m @ u1 + c1
            if self.coord_hidden:
                out = act(out) @ u2 + c2
            return jnp.tanh(out) if gate else out

        def phi_x(h_i):                                          # (..., k)
            out = act(h_i @ wxh + bxh) @ wxo + bxo
            return x_base + jnp.tanh(out) if gate else out

        def phi_h(h_i, msg):                                     # (..., width)
            return act(jnp.concatenate([h_i, msg], axis=-1) @ whh + bhh) @ who + bho

        d = column_sq_dists(x)                                   # (N, N, M)
        if self.log_invariants:
            d = jnp.log1p(d)
        deg = jnp.sum(adj, axis=-1)
        inv_deg = 1.0 / jnp.maximum(deg, self.degree_eps)

        if self.form == "folded":
            return _folded(self, act, gate, x, h, adj, d, deg, inv_deg, x_base, m_in, m_out,
                           (wa, ba, wb, wc, w2, b2, u1, c1, u2, c2, wxh, bxh, wxo, bxo, whh, bhh,
                            who, bho))

        def edges(d, h, adj):
            """sum_j A_ij m_ij (N, F) and A_ij phi_m(m_ij) (N, N, k)."""
            m = phi_e(d, h[:, None, :], h[None, :, :])          # (N, N, F)
            return jnp.einsum("ij,ijf->if", adj, m), adj[:, :, None] * phi_m(m)

        if self.remat_edges:
            edges = jax.checkpoint(edges)
        msg, a_phi = edges(d, h, adj)

        # h_i' = phi_h(h_i, sum_j A_ij m_ij), the sum divided by |N(i)| for aggregation='mean'.
        if self.aggregation == "mean":
            msg = msg * inv_deg[:, None]
        u = phi_h(h, msg)
        h_new = h + u if d_in == width else u

        # x_i' = x_i phi_x(h_i) + (1/|N(i)|) sum_j A_ij (x_i - x_j) phi_m(m_ij).
        diff = x[:, None] - x[None, :]                           # (N, N, n, M)
        gx = phi_x(h)
        if self.mixing == "scalar":
            x_new = x * gx[:, None, :] + jnp.einsum("ijam,ijm->iam", diff, a_phi) * inv_deg[:, None, None]
        else:
            gx = gx.reshape(-1, m_in, m_out)
            phi = a_phi.reshape(a_phi.shape[:2] + (m_in, m_out))
            x_new = (jnp.einsum("iam,imk->iak", x, gx)
                     + jnp.einsum("ijam,ijmk->iak", diff, phi) * inv_deg[:, None, None])
        return x_new, h_new


def _folded(layer: EGNLayer, act, gate, x, h, adj, d, deg, inv_deg, x_base, m_in, m_out,
            params):
    """``form='folded'``: the same function as the plain form, reassociated (module docstring)."""
    (wa, ba, wb, wc, w2, b2, u1, c1, u2, c2, wxh, bxh, wxo, bxo, whh, bhh, who, bho) = params
    e, width, d_in = wa.shape[1], wxh.shape[1], h.shape[-1]
    # Every node-wise projection of h in ONE matmul: e_src | e_dst | x_hidden | h_hidden[h].
    node = h @ jnp.concatenate([wa, wb, wxh, whh[:d_in]], axis=1)
    node = node + jnp.concatenate([ba, jnp.zeros((e,), ba.dtype), bxh, bhh])
    a, b, gx, hh = jnp.split(node, [e, 2 * e, 2 * e + width], axis=1)
    # phi_m's first layer and phi_h's message part composed with phi_e's linear output layer.
    wm, bm = w2 @ u1, b2 @ u1 + c1
    w_msg, b_msg = w2 @ whh[d_in:], b2 @ whh[d_in:]

    def edges(a, b, d, adj):
        """S (N, E) = sum_j A_ij s_ij and (N, N, k) A_ij phi_m(m_ij), s_ij phi_e's hidden layer."""
        s = act(a[:, None, :] + b[None, :, :] + jnp.einsum("ijm,me->ije", d, wc))
        # A contraction, not broadcast-multiply-reduce: XLA then never materialises adj
        # broadcast to N x N x E.
        s_sum = jnp.einsum("ij,ije->ie", adj, s)
        phi = s @ wm + bm
        if layer.coord_hidden:
            phi = act(phi) @ u2 + c2
        if gate:
            phi = jnp.tanh(phi)
        return s_sum, adj[:, :, None] * phi

    if layer.remat_edges:
        edges = jax.checkpoint(edges)
    s_sum, a_phi = edges(a, b, d, adj)

    # x update; sum_j A_ij (x_i - x_j) phi_ij = x_i sum_j A_ij phi_ij - sum_j A_ij phi_ij x_j.
    gx = act(gx) @ wxo + bxo
    if gate:
        gx = x_base + jnp.tanh(gx)
    if layer.mixing == "scalar":
        r = jnp.sum(a_phi, axis=1)                                                # (N, M)
        agg = x * r[:, None, :] - jnp.einsum("ijm,jam->iam", a_phi, x)
        x_new = x * gx[:, None, :] + agg * inv_deg[:, None, None]
    else:
        gx = gx.reshape(-1, m_in, m_out)
        phi = a_phi.reshape(a_phi.shape[:2] + (m_in, m_out))
        r = jnp.sum(phi, axis=1)                                                  # (N, M, M')
        agg = jnp.einsum("iam,imk->iak", x, r) - jnp.einsum("jam,ijmk->iak", x, phi)
        x_new = jnp.einsum("iam,imk->iak", x, gx) + agg * inv_deg[:, None, None]

    # h update: sum_j A_ij m_ij = W_2 S_i + b_2 deg_i (divided by the degree for 'mean').
    if layer.aggregation == "mean":
        s_sum, deg = s_sum * inv_deg[:, None], deg * inv_deg
    u = act(hh + s_sum @ w_msg + deg[:, None] * b_msg) @ who + bho
    return x_new, (h + u if d_in == width else u)
