"""The EGN layer against a plain transcription of its equations (NumPy, float64, loops over i, j).

    m_ij = phi_e(d_ij, h_i, h_j)                    d_ij = ||x_i - x_j||^2 per column (log1p)
    h_i' = phi_h(h_i, agg_j A_ij m_ij)              agg: sum, or sum / max(deg_i, eps)
    x_i' = x_i phi_x(h_i) + (1 / max(deg_i, eps)) sum_j A_ij (x_i - x_j) phi_m(m_ij)

for every form of the layer, both mixings, both aggregations, gates on and off, a linear and a
two-layer phi_m, on random inputs (a weighted graph with an isolated agent) and random parameters.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.nets import egn

N, n, M, D = 6, 3, 2, 5


def silu(z):
    return z / (1.0 + np.exp(-z))


def reference(p, x, h, adj, *, mixing, m_out, aggregation, coord_gate, coord_hidden,
              log_invariants=True, eps=1e-6):
    """The equations, one agent pair at a time."""
    p = {k: np.asarray(v, np.float64) for k, v in p.items()}
    x, h, adj = (np.asarray(a, np.float64) for a in (x, h, adj))
    gate = coord_gate == "tanh"

    def phi_e(d, h_i, h_j):
        s = silu(d @ p["e_dist"] + h_i @ p["e_src"] + p["e_src_bias"] + h_j @ p["e_dst"])
        return s @ p["e_out"] + p["e_out_bias"]

    def phi_m(m):
        out = m @ p["m_in"] + p["m_in_bias"]
        if coord_hidden:
            out = silu(out) @ p["m_out"] + p["m_out_bias"]
        return np.tanh(out) if gate else out

    def phi_x(h_i):
        out = silu(h_i @ p["x_hidden"] + p["x_hidden_bias"]) @ p["x_out"] + p["x_out_bias"]
        if not gate:
            return out
        base = np.ones(M) if mixing == "scalar" else np.eye(M, m_out).reshape(-1)
        return base + np.tanh(out)

    def phi_h(h_i, msg):
        z = np.concatenate([h_i, msg])
        return silu(z @ p["h_hidden"] + p["h_hidden_bias"]) @ p["h_out"] + p["h_out_bias"]

    width = p["h_out"].shape[1]
    x_new, h_new = [], []
    for i in range(N):
        msg = np.zeros(p["e_out"].shape[1])
        coord = np.zeros((n, m_out))
        for j in range(N):
            d = np.sum((x[i] - x[j]) ** 2, axis=0)             # (M,)
            if log_invariants:
                d = np.log1p(d)
            m_ij = phi_e(d, h[i], h[j])
            msg += adj[i, j] * m_ij
            c = phi_m(m_ij)
            if mixing == "scalar":
                coord += adj[i, j] * (x[i] - x[j]) * c[None, :]
            else:
                coord += adj[i, j] * (x[i] - x[j]) @ c.reshape(M, m_out)
        inv_deg = 1.0 / max(adj[i].sum(), eps)
        if aggregation == "mean":
            msg = msg * inv_deg
        u = phi_h(h[i], msg)
        h_new.append(h[i] + u if h.shape[1] == width else u)
        gx = phi_x(h[i])
        own = x[i] * gx[None, :] if mixing == "scalar" else x[i] @ gx.reshape(M, m_out)
        x_new.append(own + inv_deg * coord)
    return np.stack(x_new), np.stack(h_new)


def inputs(seed):
    kx, kh, ka, kw = jax.random.split(jax.random.PRNGKey(seed), 4)
    x = jax.random.normal(kx, (N, n, M))
    h = jax.random.normal(kh, (N, D))
    adj = (jax.random.uniform(ka, (N, N)) < 0.6) * jax.random.uniform(kw, (N, N), minval=0.2)
    adj = adj.at[0, :].set(0.0).at[:, 0].set(0.0)             # agent 0 isolated
    return x, h, adj


def random_params(variables, seed):
    """Every parameter redrawn (biases too), ~unit-scale pre-activations."""
    rng = np.random.default_rng(seed)
    fill = lambda a: jnp.asarray(rng.normal(size=a.shape) * (  # noqa: E731
        0.5 if a.ndim < 2 else 1.0 / np.sqrt(a.shape[0])), a.dtype)
    return jax.tree.map(fill, variables)


CASES = list(itertools.product(egn.MIXINGS, egn.AGGREGATIONS, egn.COORD_GATES, (0, 4)))


@pytest.mark.parametrize("form", egn.FORMS)
@pytest.mark.parametrize("mixing,aggregation,coord_gate,coord_hidden", CASES)
def test_layer_is_the_equations(form, mixing, aggregation, coord_gate, coord_hidden):
    x, h, adj = inputs(0)
    m_out = M if mixing == "scalar" else 3
    layer = egn.EGNLayer(width=7, edge_width=6, message_width=8, coord_hidden=coord_hidden,
                         mixing=mixing, out_channels=None if mixing == "scalar" else m_out,
                         aggregation=aggregation, coord_gate=coord_gate, coord_init_gain=1.0,
                         form=form)
    init = layer.init(jax.random.PRNGKey(1), x, h, adj)
    for variables in (init, random_params(init, 2)):             # the init and random params
        x_new, h_new = jax.jit(layer.apply)(variables, x, h, adj)
        x_ref, h_ref = reference(variables["params"], x, h, adj, mixing=mixing, m_out=m_out,
                                 aggregation=aggregation, coord_gate=coord_gate,
                                 coord_hidden=coord_hidden)
        np.testing.assert_allclose(x_new, x_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(h_new, h_ref, rtol=1e-5, atol=1e-5)
        # the coordinate term matters here (the test would miss a wrong phi_m otherwise)
        assert np.max(np.abs(x_ref - reference(
            {**variables["params"], "m_in_bias": variables["params"]["m_in_bias"] + 1.0},
            x, h, adj, mixing=mixing, m_out=m_out, aggregation=aggregation,
            coord_gate=coord_gate, coord_hidden=coord_hidden)[0])) > 1e-3


def test_parameter_names_and_shapes():
    """The names and shapes saved actors carry (both forms: one parameter set)."""
    x, h, adj = inputs(0)
    for form in egn.FORMS:
        shapes = jax.tree.map(jnp.shape, egn.EGNLayer(width=7, edge_width=6, message_width=8,
                              coord_hidden=4, form=form).init(jax.random.PRNGKey(1), x, h, adj))
        assert shapes["params"] == {
            "e_src": (D, 6), "e_src_bias": (6,), "e_dst": (D, 6), "e_dist": (M, 6),
            "e_out": (6, 8), "e_out_bias": (8,), "m_in": (8, 4), "m_in_bias": (4,),
            "m_out": (4, M), "m_out_bias": (M,), "x_hidden": (D, 7), "x_hidden_bias": (7,),
            "x_out": (7, M), "x_out_bias": (M,), "h_hidden": (D + 8, 7), "h_hidden_bias": (7,),
            "h_out": (7, 7), "h_out_bias": (7,)}


def test_invalid_form_raises():
    x, h, adj = inputs(0)
    with pytest.raises(ValueError, match="form='fast'.*plain"):
        egn.EGNLayer(form="fast").init(jax.random.PRNGKey(0), x, h, adj)
