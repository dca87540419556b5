"""The observation transform (nets.api.scale_obs): the log-radial map against NumPy, its O(n)
equivariance, and how the trainer resolves its scale."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import nets
from hepn_jax.envs.base import Obs
from hepn_jax.errors import ConfigError
from hepn_jax.nets.api import Policy, scale_obs
from hepn_jax.train.config import TrainConfig
from hepn_jax.train.trainer import resolve
from test_hepn import batch_obs, module, orthogonal_batch, params, rel_err


def _np_log_radial(w, axis):
    r = np.linalg.norm(w, axis=axis, keepdims=True)
    return np.where(r > 0, w / np.where(r > 0, r, 1.0) * np.log1p(r), 0.0)


def test_log_transform_matches_numpy_per_vector_axis():
    obs = batch_obs(jax.random.PRNGKey(0), 4, 6, 2)
    obs = obs.replace(x=obs.x.at[:, 0, :, 1].set(0.0) * 30.0)      # zero vectors and large ones
    out = jax.vmap(lambda o: scale_obs(o, 0.5, "log"))(obs)
    np.testing.assert_allclose(out.x, _np_log_radial(0.5 * np.asarray(obs.x), -2), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(out.flat_vec, _np_log_radial(0.5 * np.asarray(obs.flat_vec), -1),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(out.state_vec, _np_log_radial(0.5 * np.asarray(obs.state_vec), -1),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(out.h, obs.h)                       # scalars untouched
    np.testing.assert_array_equal(out.x[:, 0, :, 1], 0.0)
    lin = jax.vmap(lambda o: scale_obs(o, 0.5))(obs)
    np.testing.assert_allclose(lin.x, 0.5 * np.asarray(obs.x), rtol=1e-6)
    grad = jax.grad(lambda x: jnp.sum(scale_obs(obs.replace(x=x), 1.0, "log").x))(obs.x)
    assert np.all(np.isfinite(np.asarray(grad)))                      # finite at the zero vectors


def test_log_transform_commutes_with_rotations_and_reflections():
    obs = batch_obs(jax.random.PRNGKey(1), 6, 7, 3)
    q = orthogonal_batch(jax.random.PRNGKey(2), 6, 3)                 # det +1 and -1 alternate
    f = jax.vmap(lambda o: scale_obs(o, 2.0, "log"))
    a = f(jax.vmap(Obs.transform)(obs, q))
    b = jax.vmap(Obs.transform)(f(obs), q)
    for u, v in ((a.x, b.x), (a.flat_vec, b.flat_vec), (a.state_vec, b.state_vec)):
        np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-6)


def test_hepn_with_the_log_transform_stays_equivariant():
    obs = batch_obs(jax.random.PRNGKey(3), 8, 10, 2)
    obs = obs.replace(x=obs.x * 20.0)                                   # world-unit magnitudes
    q = orthogonal_batch(jax.random.PRNGKey(4), 8, 2)
    policy = Policy("hepn", module("hepn"), obs_transform="log")
    pp = {"net": params("hepn", 2), "log_std": jnp.asarray(-0.3)}
    mean = jax.jit(jax.vmap(lambda o: policy.mean(pp, o)[0]))
    a, a_q = mean(obs), mean(jax.vmap(Obs.transform)(obs, q))
    assert float(jnp.max(rel_err(a_q, jnp.einsum("bij,bnj->bni", q, a)))) < 1e-4


def test_trainer_resolves_the_scale_of_each_transform_and_rejects_others():
    log = resolve(TrainConfig(task="pursuit", method="mlp", net={"obs_transform": "log"},
                              critic={"obs_transform": "log"}))
    assert log.net["obs_scale"] == 1.0 and log.critic["obs_scale"] == 1.0
    assert resolve(TrainConfig(task="pursuit", method="mlp")).net == log.net     # the default
    lin = resolve(TrainConfig(task="pursuit", method="mlp", net={"obs_transform": "linear"},
                              critic={"obs_transform": "linear"}))
    assert lin.net["obs_scale"] == pytest.approx(1 / 50) and lin.critic["obs_scale"] == pytest.approx(1 / 50)
    with pytest.raises(ConfigError, match="obs_transform.*linear.*log"):
        nets.make("mlp", obs_transform="sqrt")
    with pytest.raises(ConfigError, match="obs_transform"):
        nets.make_critic(obs_transform="sqrt")
