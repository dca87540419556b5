"""One whole MAPPO update against an independent NumPy computation.

The networks' forward passes come from JAX (they are tested elsewhere); everything the trainer
does with them is recomputed here in NumPy: per-agent GAE with truncation, the value-norm update,
advantage normalisation, the clipped surrogate and its clip fraction, the entropy bonus's sign,
the partition-loss wiring, the clipped Huber value loss, gradient clipping, Adam's first step,
the learning rate and the log-std projection.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.train import ppo
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.trainer import _MB, make_train

from fastjit import fast_jit

CONFIG = TrainConfig(task="rendezvous", method="hepn", num_agents=4, net={"num_clusters": 2},
                     env={"arena_size": 10.0}, num_envs=2, rollout_length=6, episode_length=4,
                     num_epochs=1, num_minibatches=1, total_steps=12, eval_length=4,
                     eval_metric_steps=(4,))
HP = HParams(lr=3e-3, critic_lr=2e-3, ent_coef=0.05, partition_coef=0.5, clip_eps=0.1,
             value_clip_eps=0.1, max_grad_norm=0.5, gamma=0.9, gae_lambda=0.8)


def np_gae(r, v, nv, done, trunc, gamma, lam):
    """(T, B, N) advantages; done/trunc (T, B) apply to every agent of the env."""
    adv = np.zeros_like(r)
    running = np.zeros_like(r[0])
    for t in reversed(range(len(r))):
        term = (done[t] * (1 - trunc[t]))[:, None]
        delta = r[t] + gamma * (1 - term) * nv[t] - v[t]
        running = delta + gamma * lam * (1 - done[t])[:, None] * running
        adv[t] = running
    return adv


def np_huber(x, d):
    a = np.abs(x)
    return np.where(a <= d, 0.5 * x * x, d * (a - 0.5 * d))


@pytest.fixture(scope="module")
def update():
    tr = make_train(CONFIG)
    hp = HP.as_arrays()
    state0 = jax.jit(tr.init)(jax.random.PRNGKey(7), hp)
    state1, metrics = fast_jit(tr.update)(state0, hp)
    _, traj, _ = fast_jit(tr._rollout)(state0)          # the rollout the update collected
    return tr, hp, jax.device_get((state0, state1, metrics, traj))


def np_batch(tr, traj, vn0):
    """GAE, value-norm update, targets and normalised advantages as the update computes them."""
    g = lambda x: np.asarray(x, np.float64)
    mean0, std0 = (float(x) for x in ppo.value_norm_stats(vn0))
    v, nv = g(traj.value) * std0 + mean0, g(traj.next_value) * std0 + mean0
    r = g(traj.reward)
    assert r.shape == (6, 2, 4)                               # per-agent rewards (credit=agent)
    adv = np_gae(r, v, nv, g(traj.done), g(traj.truncation), HP.gamma, HP.gae_lambda)
    ret = adv + v
    b = float(np.float32(ppo.VALUE_NORM_BETA))        # the float32 weight the trainer uses
    mean = g(vn0.mean) * b + ret.mean() * (1 - b)
    mean_sq = g(vn0.mean_sq) * b + (ret ** 2).mean() * (1 - b)
    debias = g(vn0.debias) * b + (1 - b)
    mu = mean / max(debias, ppo.VALUE_NORM_EPS)
    sd = math.sqrt(max(mean_sq / max(debias, ppo.VALUE_NORM_EPS) - mu ** 2, ppo.VALUE_NORM_MIN_VAR))
    target = (ret - mu) / sd
    adv_n = (adv - adv.mean()) / (adv.std() + 1e-8)
    flat = lambda x: x.reshape((12,) + x.shape[2:])
    return dict(adv=flat(adv_n), target=flat(target), value_norm=(mean, mean_sq, debias))


def test_value_norm_and_targets(update):
    tr, _, (state0, state1, _, traj) = update
    want = np_batch(tr, traj, state0.value_norm)
    got = state1.value_norm
    np.testing.assert_allclose([got.mean, got.mean_sq, got.debias], want["value_norm"], rtol=1e-5)


def np_loss(tr, params, mb_np, traj):
    """The actor and critic losses of the trainer, recomputed from the networks' outputs."""
    actor, critic = params
    obs = jax.tree.map(lambda x: x.reshape((12,) + x.shape[2:]), traj.obs)
    mean, aux = jax.vmap(tr.policy.mean, (None, 0))(actor, obs)
    mean, part = np.asarray(mean, np.float64), np.asarray(aux["partition_loss"], np.float64)
    values = np.asarray(jax.vmap(tr.critic.apply, (None, 0))(critic, obs), np.float64)
    action = np.asarray(traj.action, np.float64).reshape(12, 4, 2)
    old_lp = np.asarray(traj.log_prob, np.float64).reshape(12, 4)
    old_v = np.asarray(traj.value, np.float64).reshape(12, 4)
    log_std = float(actor["log_std"])
    lp = (-0.5 * np.sum((action - mean) ** 2, -1) * math.exp(-2 * log_std)
          - 2 * log_std - math.log(2 * math.pi))
    ratio = np.exp(lp - old_lp)
    adv = mb_np["adv"]
    surr = np.minimum(ratio * adv, np.clip(ratio, 1 - HP.clip_eps, 1 + HP.clip_eps) * adv)
    pg = -surr.mean()
    ent = 2 * (log_std + 0.5 * math.log(2 * math.pi * math.e))
    actor_loss = pg - HP.ent_coef * ent + HP.partition_coef * part.mean()   # bonus lowers the loss
    clipped = old_v + np.clip(values - old_v, -HP.value_clip_eps, HP.value_clip_eps)
    t = mb_np["target"]
    vloss = np.mean(np.maximum(np_huber(t - clipped, 10.0), np_huber(t - values, 10.0)))
    return dict(total=actor_loss + HP.vf_coef * vloss, policy_loss=pg, entropy=ent,
                value_loss=vloss, partition_loss=part.mean(),
                clip_frac=np.mean(np.abs(ratio - 1) > HP.clip_eps),
                approx_kl=np.mean((ratio - 1) - (lp - old_lp)))


def _mb(traj, mb_np):
    flat = lambda x: jnp.asarray(x).reshape((12,) + tuple(x.shape[2:]))
    return _MB(obs=jax.tree.map(flat, traj.obs), action=flat(traj.action),
               extras=jax.tree.map(flat, traj.extras), adv=jnp.asarray(mb_np["adv"], jnp.float32),
               target=jnp.asarray(mb_np["target"], jnp.float32),
               old_log_prob=flat(traj.log_prob)[None], old_value=flat(traj.value)[None])


def test_losses_after_the_update_match_numpy(update):
    # at the updated parameters the ratio differs from 1, so clipping and the KL are exercised
    tr, hp, (state0, state1, _, traj) = update
    mb_np = np_batch(tr, traj, state0.value_norm)
    params = (state1.actor_params, state1.critic_params)
    total, got = jax.jit(tr._loss)(params, _mb(traj, mb_np), None, hp)
    want = np_loss(tr, params, mb_np, traj)
    assert want["clip_frac"] > 0.0, "the update should have moved some ratios past the clip"
    for k in ("policy_loss", "entropy", "value_loss", "partition_loss", "clip_frac", "approx_kl"):
        np.testing.assert_allclose(float(got[k]), want[k], rtol=2e-3, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(float(total), want["total"], rtol=2e-3, atol=1e-5)


def np_adam_first_step(grads, max_norm, lr, eps):
    leaves = [np.asarray(g, np.float64) for g in jax.tree.leaves(grads)]
    norm = math.sqrt(sum(float(np.sum(g * g)) for g in leaves))
    scale = min(1.0, max_norm / max(norm, 1e-12))
    # Adam's first step: m / (1 - b1) = g, v / (1 - b2) = g^2
    return [-lr * (g * scale) / (np.abs(g * scale) + eps) for g in leaves], norm


def test_one_sgd_step_is_clipped_adam_with_the_log_std_projected(update):
    tr, hp, (state0, state1, metrics, traj) = update
    mb_np = np_batch(tr, traj, state0.value_norm)
    params0 = (state0.actor_params, state0.critic_params)
    grad = fast_jit(lambda p, mb, h: jax.grad(tr._loss, has_aux=True)(p, mb, None, h)[0])
    grads = grad(params0, _mb(traj, mb_np), hp)
    for i, (name, lr) in enumerate((("actor", HP.lr), ("critic", HP.critic_lr))):
        steps, norm = np_adam_first_step(grads[i], HP.max_grad_norm, lr, CONFIG.adam_eps)
        np.testing.assert_allclose(float(metrics[f"grad_norm_{name}"]), norm, rtol=1e-3)
        before, after = jax.tree.leaves(params0[i]), jax.tree.leaves((state1.actor_params,
                                                                      state1.critic_params)[i])
        for b, a, s in zip(before, after, steps):
            want = np.asarray(b, np.float64) + s
            if i == 0 and np.ndim(b) == 0:              # the log-std, projected into its bounds
                want = np.clip(want, tr.policy.log_std_min, tr.policy.log_std_max)
            np.testing.assert_allclose(np.asarray(a), want, rtol=1e-4, atol=2e-6)
    # the entropy bonus raises the log-std; without it, and with ent_coef large, the sign shows
    g_ls = float(grads[0]["log_std"])
    pg_only = grad(params0, _mb(traj, mb_np), {**hp, "ent_coef": jnp.float32(0.0)})[0]
    assert g_ls == pytest.approx(float(pg_only["log_std"]) - HP.ent_coef * 2, abs=1e-4)


def test_log_std_stays_in_its_bounds():
    tr = make_train(CONFIG)
    p = {"net": {}, "log_std": jnp.asarray(5.0)}
    assert float(tr.policy.project(p)["log_std"]) == tr.policy.log_std_max
    p = {"net": {}, "log_std": jnp.asarray(-9.0)}
    assert float(tr.policy.project(p)["log_std"]) == tr.policy.log_std_min


def test_log_std_cap_falls_to_log_std_end():
    """With ``log_std_end`` the log-std's cap falls linearly over the updates and reaches it in
    the last one; without it the log-std is free below ``log_std_max``. (The cap is the
    trainer's, the same for every method: the MLP compiles fastest.)"""
    base = dataclasses.replace(CONFIG, method="mlp", net={})
    config = dataclasses.replace(base, log_std_end=-2.5, total_steps=3 * CONFIG.batch_steps)
    tr = make_train(config)
    hp = HParams().as_arrays()
    state = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    step = jax.jit(tr.update)
    top = tr.policy.log_std_max
    for u in range(3):
        state, _ = step(state, hp)
        cap = top + (-2.5 - top) * (u + 1) / 3
        assert float(state.actor_params["log_std"]) <= cap + 1e-6
    assert float(state.actor_params["log_std"]) == pytest.approx(-2.5)
    free = make_train(base)
    s0 = jax.jit(free.init)(jax.random.PRNGKey(0), hp)
    s1, _ = jax.jit(free.update)(s0, hp)
    assert abs(float(s1.actor_params["log_std"]) - free.policy.init_log_std) < 0.1


def test_team_share_mixes_the_agent_and_team_rewards():
    """With ``team_share`` w each agent learns from (1 - w) * its own share + w * team / N."""
    cfg = dataclasses.replace(CONFIG, method="mlp", net={})
    key, hp = jax.random.PRNGKey(3), HP.as_arrays()
    rewards = {}
    for w in (0.0, 1.0, 0.25):
        tr = make_train(dataclasses.replace(cfg, team_share=w))
        state = jax.jit(tr.init)(key, hp)
        _, traj, _ = fast_jit(tr._rollout)(state)
        rewards[w] = np.asarray(traj.reward)                          # (T, E, N)
    own, team_split = rewards[0.0], rewards[1.0]
    np.testing.assert_allclose(team_split, np.broadcast_to(team_split.mean(-1, keepdims=True),
                                                           team_split.shape), rtol=1e-6)
    np.testing.assert_allclose(team_split.sum(-1), own.sum(-1), rtol=1e-5)   # shares sum to the team
    assert np.abs(own - team_split).max() > 1e-3                            # not vacuous
    np.testing.assert_allclose(rewards[0.25], 0.75 * own + 0.25 * team_split, rtol=1e-5, atol=1e-7)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="team_share"):
            dataclasses.replace(cfg, team_share=bad).validate()
    with pytest.raises(ValueError, match="team_share"):
        dataclasses.replace(cfg, team_share=0.5, credit="team").validate()


def test_kl_early_stop_takes_one_step_then_no_more():
    """``target_kl``: the first minibatch starts at the rollout policy (KL 0) and steps; with a
    tiny target every later minibatch is skipped, so each parameter moves by at most one Adam
    step (lr); a huge target changes nothing against no early stop."""
    cfg = dataclasses.replace(CONFIG, method="mlp", net={}, num_epochs=3, num_minibatches=2,
                              num_envs=4)
    tr = make_train(cfg)
    hp = HParams(lr=1e-2, target_kl=0.0)
    state0 = jax.jit(tr.init)(jax.random.PRNGKey(0), hp.as_arrays())
    step = jax.jit(tr.update)
    run = lambda **kw: jax.device_get(step(state0, dataclasses.replace(hp, **kw).as_arrays()))
    off, huge, tiny = run(), run(target_kl=1e9), run(target_kl=1e-12)
    for a, b in zip(jax.tree.leaves(off[0].actor_params), jax.tree.leaves(huge[0].actor_params)):
        np.testing.assert_array_equal(a, b)
    assert float(off[1]["kl_stopped"]) == 0.0
    assert float(tiny[1]["kl_stopped"]) == pytest.approx(5 / 6)   # 6 minibatches, 1 step
    moves = [np.max(np.abs(np.asarray(b) - np.asarray(a))) for a, b in zip(
        jax.tree.leaves(state0.actor_params), jax.tree.leaves(tiny[0].actor_params))]
    assert 0 < max(moves) <= 1e-2 * (1 + 1e-4)
    full = [np.max(np.abs(np.asarray(b) - np.asarray(a))) for a, b in zip(
        jax.tree.leaves(state0.actor_params), jax.tree.leaves(off[0].actor_params))]
    assert max(full) > 1.5e-2                                     # without the stop: several
