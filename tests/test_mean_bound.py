"""The radial mean bound (nets.api.bound_mean): against NumPy, inside the unit ball, finite at
zero, O(n)-equivariant inside HEPN, and validated by nets.make before anything is traced."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import nets
from hepn_jax.envs.base import Obs
from hepn_jax.errors import ConfigError
from hepn_jax.nets.api import Policy, bound_mean
from test_hepn import batch_obs, module, orthogonal_batch, params, rel_err


def test_tanh_bound_matches_numpy_and_keeps_the_direction():
    m = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (50, 3))) * np.logspace(-4, 3, 50)[:, None]
    m = m.astype(np.float32)
    m[0] = 0.0
    out = np.asarray(bound_mean(jnp.asarray(m), "tanh"))
    r = np.linalg.norm(m, axis=-1, keepdims=True)
    want = np.where(r > 0, m * np.tanh(r) / np.where(r > 0, r, 1.0), 0.0)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-7)
    assert np.all(np.linalg.norm(out, axis=-1) <= 1.0)
    cos = np.sum(out[1:] * m[1:], -1) / (np.linalg.norm(out[1:], axis=-1) * r[1:, 0])
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)
    np.testing.assert_array_equal(bound_mean(jnp.asarray(m), "none"), m)
    grad = jax.grad(lambda x: jnp.sum(bound_mean(x, "tanh")))(jnp.zeros((4, 2)))
    np.testing.assert_allclose(grad, 1.0)                  # the identity's slope at the origin


def test_hepn_with_the_mean_bound_stays_equivariant_and_bounded():
    obs = batch_obs(jax.random.PRNGKey(3), 8, 10, 2)
    obs = obs.replace(x=obs.x * 20.0)
    q = orthogonal_batch(jax.random.PRNGKey(4), 8, 2)         # det +1 and -1 alternate
    policy = Policy("hepn", module("hepn"), obs_transform="log", mean_bound="tanh")
    pp = {"net": params("hepn", 2), "log_std": jnp.asarray(-0.3)}
    pp["net"] = jax.tree.map(lambda w: 30.0 * w, pp["net"])   # a large, saturating mean
    mean = jax.jit(jax.vmap(lambda o: policy.mean(pp, o)[0]))
    a, a_q = mean(obs), mean(jax.vmap(Obs.transform)(obs, q))
    assert float(jnp.max(jnp.linalg.norm(a, axis=-1))) <= 1.0
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < 1e-4


@pytest.mark.parametrize("method", ["mlp", "gcs"])
def test_every_method_takes_the_bound(method):
    policy = nets.make(method, mean_bound="tanh")
    assert policy.mean_bound == "tanh"
    assert nets.make(method).mean_bound == "tanh"                 # the default
    assert nets.make(method, mean_bound="none").mean_bound == "none"


def test_a_bad_mean_bound_is_refused_by_name():
    with pytest.raises((ConfigError, ValueError), match="mean_bound"):
        nets.make("hepn", mean_bound="clip")
