"""Counterfactual credit: the team advantage without the other agents' action noise."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import nets
from hepn_jax.train import ppo
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.trainer import make_train


def _numpy_counterfactual(adv, gz, dones, gamma, lam):
    """A_i,t = A_t - sum_k (gamma lam)^k sum_j c_j,t+k (within the episode) + c_i,t."""
    total = np.zeros_like(adv)
    running = np.zeros_like(adv[0])
    for t in reversed(range(adv.shape[0])):
        running = gz[t].sum(-1) + gamma * lam * (1.0 - dones[t]) * running
        total[t] = running
    return adv[..., None] - total[..., None] + gz


def test_counterfactual_advantages_match_numpy():
    rng = np.random.default_rng(0)
    T, E, N = 7, 3, 4
    adv = rng.normal(size=(T, E)).astype(np.float32)
    gz = rng.normal(size=(T, E, N)).astype(np.float32)
    dones = (rng.random((T, E)) < 0.3).astype(np.float32)
    got = jax.jit(ppo.counterfactual_advantages)(adv, gz, dones, 0.9, 0.8)
    np.testing.assert_allclose(got, _numpy_counterfactual(adv, gz, dones, 0.9, 0.8),
                               rtol=1e-5, atol=1e-5)
    # one step, or every step an episode's end: each agent keeps A minus the others' terms
    ends = np.ones((T, E), np.float32)
    got = ppo.counterfactual_advantages(adv, gz, ends, 0.9, 0.8)
    np.testing.assert_allclose(got, adv[..., None] - (gz.sum(-1, keepdims=True) - gz), atol=1e-5)


@pytest.mark.parametrize("gain", ["exact", "wrong"])
def test_the_baseline_keeps_each_agents_gradient_and_sheds_the_others_noise(gain):
    """A bandit: A = sum_j w_j . z_j + eps with independent standard normal noises z_j. The
    score-function estimate of agent i's gradient is E[A_i z_i] = w_i for any gain g (the
    baseline has mean 0 given a_i); with g = w it sheds the other agents' share of the variance."""
    rng = np.random.default_rng(1)
    M, N, n = 200_000, 8, 2
    w = rng.normal(size=(N, n))
    z = rng.normal(size=(M, N, n))
    adv = np.einsum("mjk,jk->m", z, w) + 0.3 * rng.normal(size=M)
    g = w if gain == "exact" else rng.normal(size=(N, n)) * 0.7
    gz = np.einsum("mjk,jk->mj", z, g)
    per_agent = np.asarray(ppo.counterfactual_advantages(
        jnp.asarray(adv[None], jnp.float32), jnp.asarray(gz[None], jnp.float32),
        jnp.ones((1, M)), 0.99, 0.95))[0]                                    # (M, N)
    team_terms = adv[:, None, None] * z                                     # A z_i
    agent_terms = per_agent[..., None] * z                                  # A_i z_i
    se = team_terms.std(0) / np.sqrt(M)
    np.testing.assert_allclose(agent_terms.mean(0), w, atol=float(5 * se.max()))
    np.testing.assert_allclose(team_terms.mean(0), w, atol=float(5 * se.max()))
    ratio = agent_terms.var(0).mean() / team_terms.var(0).mean()
    if gain == "exact":
        assert ratio < 0.3, ratio     # the other 7 agents' noise is gone
    else:
        assert ratio > 0.5, ratio     # a wrong gain is no help (but no bias either)


@pytest.mark.parametrize("method", ["mlp", "gcs"])
def test_noise_is_the_standard_normal_that_drew_the_action(method):
    """``Policy.noise`` of sampled actions is N(0, I) per agent and independent across agents,
    also for GCS, whose agents' means depend on the actions of their parents in the DAG."""
    cfg = TrainConfig(task="rendezvous", method=method, num_agents=4).validate()
    tr = make_train(cfg)
    obs = tr.env.reset(jax.random.PRNGKey(0)).obs
    params = tr.policy.init(jax.random.PRNGKey(1), obs)
    params = {**params, "log_std": jnp.float32(0.4)}

    def draw(key):
        action, _, extras = tr.policy.sample(params, obs, key)
        return tr.policy.noise(params, obs, action, extras)

    z = np.asarray(jax.jit(jax.vmap(draw))(jax.random.split(jax.random.PRNGKey(2), 4000)))
    flat = z.reshape(4000, -1)
    np.testing.assert_allclose(flat.mean(0), 0.0, atol=0.1)
    np.testing.assert_allclose(np.cov(flat.T), np.eye(flat.shape[1]), atol=0.12)


def _tiny(method):
    return TrainConfig(task="pursuit", method=method, num_agents=3, num_envs=4,
                       rollout_length=10, episode_length=10, num_epochs=2, total_steps=80,
                       chunk_updates=2, eval_envs=2, eval_length=10, eval_metric_steps=(10,),
                       credit="counterfactual")


@pytest.mark.parametrize("method", ["mlp", "gcs", "esp"])
def test_counterfactual_update_runs_for_every_sampling_path(method):
    """Plain, DAG-ordered (GCS) and group-copy (ESP) sampling: the update runs, the critic carries
    the value and the gain networks, and the gains' fit is reported."""
    tr = make_train(_tiny(method))
    hp = HParams().as_arrays()
    state = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    assert set(state.critic_params) == {"value", "gain"}
    state, metrics = jax.jit(tr.update)(state, hp)
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves(metrics))
    assert 0.0 < float(metrics["gain_loss"]) < 10.0


def test_the_gain_loss_fits_the_advantages_response_to_each_agents_noise():
    """On a minibatch whose team advantage is sum_j w_j . z_j, gradient steps on the PPO loss
    bring the critic's gains to w: the gain loss falls to a small part of where it starts."""
    import optax
    from hepn_jax.train.trainer import _MB
    tr = make_train(_tiny("mlp"))
    b, key = 32, jax.random.PRNGKey(3)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.vmap(tr.env.reset)(jax.random.split(k1, b)).obs
    one = jax.tree.map(lambda x: x[0], obs)
    params = tr.policy.init(k2, one)
    action, log_prob, extras = jax.vmap(tr.policy.sample, (None, 0, 0))(
        params, obs, jax.random.split(k3, b))
    noise = jax.random.normal(k4, action.shape)
    w = jnp.asarray([[0.8, -0.5], [0.1, 0.9], [-0.7, 0.3]])
    mb = _MB(obs=obs, action=action, extras=extras, adv=jnp.zeros((b, 3)), target=jnp.zeros(b),
             old_log_prob=log_prob[None], old_value=jnp.zeros((1, b)),
             gain_target=jnp.einsum("bjk,jk->b", noise, w), noise=noise)
    critic = tr.critic.init(jax.random.PRNGKey(4), one)
    hp = HParams().as_arrays()
    opt = optax.adam(3e-3)

    @jax.jit
    def step(carry, _):
        critic, opt_state = carry
        grads, metrics = jax.grad(tr._loss, has_aux=True)((params, critic), mb, None, hp)
        updates, opt_state = opt.update(grads[1], opt_state)
        return (optax.apply_updates(critic, updates), opt_state), metrics["gain_loss"]

    _, losses = jax.lax.scan(step, (critic, opt.init(critic)), None, length=300)
    assert float(losses[-1]) < 0.05 * float(losses[0]), (float(losses[0]), float(losses[-1]))


def test_the_gain_networks_follow_the_credit():
    obs = make_train(_tiny("mlp")).env.reset(jax.random.PRNGKey(0)).obs
    plain = make_train(dataclasses.replace(_tiny("mlp"), credit="team"))
    assert "gain" not in plain.critic.init(jax.random.PRNGKey(0), obs)
    with pytest.raises(ValueError, match="critic.noise_gain"):
        dataclasses.replace(_tiny("mlp"), critic={"noise_gain": True}).validate()
    with pytest.raises(ValueError, match="credit"):
        dataclasses.replace(_tiny("mlp"), credit="counterfactually").validate()
    assert nets.make_critic(noise_gain=True).gain_module is not None
