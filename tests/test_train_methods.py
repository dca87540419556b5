"""Method-specific training terms: ESP augmentation + consistency loss, GCS generator gradients."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import nets
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.trainer import _MB, make_train


def tiny(method, **kw):
    return TrainConfig(task="rendezvous", method=method, num_agents=3, num_envs=4,
                       rollout_length=10, episode_length=10, num_epochs=2, total_steps=80,
                       chunk_updates=2, eval_envs=2, eval_length=10, eval_metric_steps=(10,), **kw)


@functools.lru_cache(maxsize=None)
def _grad_fn(tr):
    return jax.jit(jax.grad(tr._loss, has_aux=True))


def _grads(tr, params, critic_params, mb, group, hp):
    return _grad_fn(tr)((params, critic_params), mb, group, hp)


def _minibatch(tr, key, batch=6):
    return jax.jit(functools.partial(_make_minibatch, tr, batch=batch))(key)


def _make_minibatch(tr, key, batch):
    """A minibatch of `batch` env steps from random states, actions sampled from the policy."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.vmap(tr.env.reset)(jax.random.split(k1, batch)).obs
    params = tr.policy.init(k2, jax.tree.map(lambda x: x[0], obs))
    action, log_prob, extras = jax.vmap(tr.policy.sample, (None, 0, 0))(
        params, obs, jax.random.split(k3, batch))
    per = (batch, tr.config.num_agents) if tr.config.credit == "agent" else (batch,)
    adv = jax.random.normal(k4, per)
    mb = _MB(obs=obs, action=action, extras=extras, adv=adv, target=jnp.zeros(per),
             old_log_prob=log_prob[None], old_value=jnp.zeros((1,) + per))
    return params, mb


@pytest.fixture(scope="module")
def esp():
    return make_train(tiny("esp"))


def test_esp_group_and_augmented_batch(esp):
    g = np.asarray(esp.views.group(jax.random.PRNGKey(0)))
    assert g.shape == (4, 2, 2)
    np.testing.assert_array_equal(g[0], np.eye(2))
    params, mb = _minibatch(esp, jax.random.PRNGKey(1))
    critic = jax.jit(esp.critic.init)(jax.random.PRNGKey(2), jax.tree.map(lambda x: x[0], mb.obs))
    group = jnp.asarray(g)
    lp, ent, aux = jax.jit(esp.views.actor)(params, mb, group)
    assert lp.shape == (4, 6, 3)
    # copy k is the rotated transition: its log-prob equals the policy's on (g o, g a)
    q = group[1]
    mean_q, _ = jax.jit(jax.vmap(esp.policy.mean, (None, 0)))(params, mb.obs.transform(q))
    from hepn_jax.nets.api import gaussian_log_prob
    np.testing.assert_allclose(lp[1], gaussian_log_prob(mb.action @ q.T, mean_q, params["log_std"]),
                               rtol=1e-5, atol=1e-5)
    mb = mb.replace(old_log_prob=lp, old_value=jax.jit(esp.views.values)(critic, mb.obs, group))
    hp0 = HParams(esp_coef=0.0).as_arrays()
    hp1 = HParams(esp_coef=1.0).as_arrays()
    g0, m0 = _grads(esp, params, critic, mb, group, hp0)
    g1, m1 = _grads(esp, params, critic, mb, group, hp1)
    assert float(m1["esp_actor_consistency"]) > 1e-6   # the MLP is not equivariant
    assert float(m1["esp_critic_consistency"]) > 0
    diff = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1))]
    assert max(diff) > 1e-6            # the consistency loss reaches actor and critic gradients
    # identity-only group: no consistency at all
    _, m_id = _grads(esp, params, critic, mb.replace(old_log_prob=lp[:1], old_value=mb.old_value[:1]),
                     group[:1], hp1)
    assert float(m_id["esp_actor_consistency"]) == 0.0


def test_esp_old_log_prob_choices_and_ratio_bound(esp):
    """'behaviour': every copy's PPO denominator is the sampled action's log-prob, so the ratio
    pi(g a | g o) / pi_old(a | o) <= exp(|eps|^2 / 2) even for a far-from-equivariant actor with
    huge means, where 'recomputed' makes a copy's ratio overflow after a small parameter change.
    The mean is left unbounded (``mean_bound="none"``) so that it can grow that large."""
    esp = dataclasses.replace(esp, policy=dataclasses.replace(esp.policy, mean_bound="none"))
    params, mb = _minibatch(esp, jax.random.PRNGKey(5))
    from hepn_jax.nets.api import gaussian_log_prob
    group = jax.jit(esp.views.group)(jax.random.PRNGKey(0))

    @jax.jit                                  # the set-up as one program, not one per eager op
    def setup(params, obs):
        # a badly non-equivariant actor: means of order 100 (as the diverged run's grew)
        big = {**jax.tree.map(lambda x: x * 40.0, params), "log_std": params["log_std"]}
        nudged = {**jax.tree.map(lambda x: x * 1.01, big), "log_std": big["log_std"]}
        mean0, _ = jax.vmap(esp.policy.mean, (None, 0))(big, obs)
        noise = jax.random.normal(jax.random.PRNGKey(6), mean0.shape)
        action = mean0 + jnp.exp(params["log_std"]) * noise
        return big, nudged, mean0, action, gaussian_log_prob(action, mean0, big["log_std"])

    big, nudged, mean0, action, behaviour = setup(params, mb.obs)
    mb = mb.replace(action=action)
    old = np.asarray(jax.jit(esp.views.old_log_probs)(big, mb, behaviour, group))
    np.testing.assert_array_equal(old, np.broadcast_to(np.asarray(behaviour), old.shape))
    eps2 = np.sum(np.square((np.asarray(action) - np.asarray(mean0))
                            / np.exp(float(params["log_std"]))), axis=-1)
    new, _, _ = jax.jit(esp.views.actor)(nudged, mb, group)
    assert np.all(np.asarray(new) - old <= eps2 / 2 + 1e-3)
    assert float(jnp.max(jnp.abs(mean0))) > 20.0
    rec = dataclasses.replace(esp, policy=dataclasses.replace(esp.policy, old_log_prob="recomputed"))
    old_rec = np.asarray(jax.jit(rec.views.old_log_probs)(big, mb, behaviour, group))
    np.testing.assert_allclose(old_rec[0], behaviour, rtol=1e-4, atol=1e-3)   # identity copy
    assert np.max(np.abs(np.asarray(new)[1:] - old_rec[1:])) > 20.0        # |log ratio| > 20
    with pytest.raises(ValueError, match="old_log_prob"):
        nets.make("esp", old_log_prob="fresh")


def test_esp_kl_early_stop_reads_the_policy_change(esp):
    """At the rollout's own parameters the KL the early stop reads is 0 for ESP too: it is the
    as-collected copy's. The other copies share the behaviour log-prob, so their 'KL' measures
    how far the network is from equivariant (here a scaled-up, non-equivariant MLP: > 0.03, which
    stopped every update of ESP on Pursuit when it was averaged in)."""
    params, mb = _minibatch(esp, jax.random.PRNGKey(7))
    big = {**jax.tree.map(lambda x: x * 4.0, params), "log_std": params["log_std"]}
    action, behaviour, _ = jax.vmap(esp.policy.sample, (None, 0, 0))(
        big, mb.obs, jax.random.split(jax.random.PRNGKey(8), mb.action.shape[0]))
    mb = mb.replace(action=action, old_log_prob=behaviour[None])
    group = jax.jit(esp.views.group)(jax.random.PRNGKey(0))
    mb = mb.replace(old_log_prob=jax.jit(esp.views.old_log_probs)(big, mb, behaviour, group))
    critic = jax.jit(esp.critic.init)(jax.random.PRNGKey(2), jax.tree.map(lambda x: x[0], mb.obs))
    _, metrics = jax.jit(esp._loss)((big, critic), mb, group, HParams().as_arrays())
    assert abs(float(metrics["approx_kl"])) < 1e-6
    lp, _, _ = jax.jit(esp.views.actor)(big, mb, group)
    from hepn_jax.train import ppo
    assert float(ppo.approx_kl(lp, mb.old_log_prob)) > 0.03        # all copies: what it read


def test_esp_trains_finite(esp):
    hp = HParams().as_arrays()
    state, metrics = jax.jit(esp.update_chunk)(jax.jit(esp.init)(jax.random.PRNGKey(0), hp), hp)
    for k in ("esp_actor_consistency", "esp_critic_consistency", "policy_loss", "value_loss"):
        assert np.all(np.isfinite(np.asarray(metrics[k]))), k
    assert np.all(np.asarray(metrics["esp_actor_consistency"]) > 0)


def test_gcs_generator_gets_gradients():
    tr = make_train(tiny("gcs"))
    params, mb = _minibatch(tr, jax.random.PRNGKey(3))
    critic = jax.jit(tr.critic.init)(jax.random.PRNGKey(4), jax.tree.map(lambda x: x[0], mb.obs))
    grads, metrics = _grads(tr, params, critic, mb, None, HParams(gcs_coef=1.0).as_arrays())
    assert "gcs_score_loss" in metrics and np.isfinite(float(metrics["extra_loss"]))
    flat = jax.tree_util.tree_flatten_with_path(grads[0])[0]
    gen = [float(jnp.max(jnp.abs(g))) for p, g in flat if "gen" in jax.tree_util.keystr(p)]
    assert gen, [jax.tree_util.keystr(p) for p, _ in flat]
    assert max(gen) > 0.0
    # without the score-function term the generator gets no gradient from the PPO loss
    grads0, _ = _grads(tr, params, critic, mb, None, HParams(gcs_coef=0.0).as_arrays())
    gen0 = [float(jnp.max(jnp.abs(g))) for p, g in jax.tree_util.tree_flatten_with_path(grads0[0])[0]
            if "gen" in jax.tree_util.keystr(p)]
    assert max(gen0) < max(gen)
