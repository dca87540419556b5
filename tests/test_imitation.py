"""The optional imitation of a scripted teacher (train.imitation): configuration, the labels the
rollout records, the loss against NumPy, its schedule, and that it is inert when unused."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.envs import scripted
from hepn_jax.errors import ConfigError
from hepn_jax.train import imitation
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.trainer import _MB, make_train

from fastjit import fast_jit, optimized_jit

CONFIG = TrainConfig(task="pursuit", method="mlp", num_agents=4, teacher="ring", num_envs=2,
                     rollout_length=6, episode_length=5, num_epochs=1, num_minibatches=1,
                     total_steps=12, eval_length=4, eval_metric_steps=(4,))


@pytest.mark.parametrize("fields, field", [
    (dict(teacher="zero"), "teacher"),                     # no action teaches nothing
    (dict(teacher="encircle", task="rendezvous"), "teacher"),   # Pursuit's, not Rendezvous'
    (dict(teacher="ring", teacher_schedule="cosine"), "teacher_schedule"),
])
def test_bad_teacher_settings_are_refused_by_name(fields, field):
    with pytest.raises(ConfigError, match=rf"{field}=.*allowed: "):
        dataclasses.replace(CONFIG, **fields).validate()


def test_every_listed_teacher_is_accepted():
    for task in ("rendezvous", "pursuit", "collection"):
        names = imitation.teachers(task)
        assert "scripted" in names and "zero" not in names
        for name in names:
            dataclasses.replace(CONFIG, task=task, teacher=name).validate()


def test_rollout_records_the_squashed_teacher_action():
    tr = make_train(CONFIG)
    state = jax.jit(tr.init)(jax.random.PRNGKey(3), HParams().as_arrays())
    _, traj, _ = fast_jit(tr._rollout)(state)
    act = scripted.make("pursuit", "ring")
    k = tr.env.config.k_neighbours
    for t in (0, 5):
        for e in range(2):
            obs = jax.tree.map(lambda x: x[t, e], traj.obs)
            raw = np.asarray(act(obs, k), np.float64)
            norm = np.linalg.norm(raw, axis=-1, keepdims=True)
            want = raw * np.minimum(1.0, 1.0 / np.maximum(norm, 1e-12))
            np.testing.assert_allclose(traj.teacher[t, e], want, rtol=1e-5, atol=1e-6)
    assert np.all(np.linalg.norm(traj.teacher, axis=-1) <= 1.0 + 1e-6)


def test_imitation_term_of_the_loss_matches_numpy():
    tr = make_train(CONFIG)
    state = jax.jit(tr.init)(jax.random.PRNGKey(4), HParams().as_arrays())
    _, traj, _ = fast_jit(tr._rollout)(state)
    flat = lambda x: jnp.asarray(x).reshape((12,) + tuple(x.shape[2:]))
    mb = _MB(obs=jax.tree.map(flat, traj.obs), action=flat(traj.action),
             extras=jax.tree.map(flat, traj.extras), adv=jnp.zeros((12, 4)),
             target=jnp.zeros((12, 4)), old_log_prob=flat(traj.log_prob)[None],
             old_value=flat(traj.value)[None], teacher=flat(traj.teacher))
    params = (state.actor_params, state.critic_params)
    loss = jax.jit(lambda c: tr._loss(params, mb, None, HParams(teacher_coef=c).as_arrays()))
    (l0, _), (l3, m3) = loss(0.0), loss(3.0)
    mean = np.asarray(jax.vmap(tr.policy.mean, (None, 0))(state.actor_params, mb.obs)[0],
                      np.float64)
    want = np.mean(np.sum((mean - np.asarray(mb.teacher, np.float64)) ** 2, -1))
    np.testing.assert_allclose(m3["imitation_loss"], want, rtol=1e-5)
    np.testing.assert_allclose(l3 - l0, 3.0 * want, rtol=1e-4)
    assert want > 0.01                                  # an untrained mean is not the teacher's


def test_linear_schedule_falls_to_zero():
    frac = [float(imitation.coef_fraction("linear", jnp.int32(u), 4)) for u in range(4)]
    np.testing.assert_allclose(frac, [1.0, 0.75, 0.5, 0.25])
    assert float(imitation.coef_fraction("constant", jnp.int32(3), 4)) == 1.0


def test_a_zero_coefficient_changes_nothing():
    """With ``teacher_coef=0`` a run with a teacher takes exactly the steps of one without."""
    hp = HParams(teacher_coef=0.0).as_arrays()
    out = []
    for teacher in ("none", "ring"):
        tr = make_train(dataclasses.replace(CONFIG, teacher=teacher))
        state = jax.jit(tr.init)(jax.random.PRNGKey(5), hp)
        state, _ = fast_jit(tr.update)(state, hp)
        out.append(jax.device_get(state.actor_params))
    for a, b in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[1])):
        np.testing.assert_array_equal(a, b)


def test_the_ring_teacher_makes_the_mlp_capture():
    """PPO with the ring teacher captures the evader within 80k env steps; PPO alone captured in
    at most 9% of the episodes up to 2.1M (experiments/results/learning/). Measured with seed 0:
    59% after 100 updates, 91-94% after 400 (AVX2 EPYC, 2026-12-23)."""
    config = TrainConfig(task="pursuit", method="mlp", num_agents=10, teacher="ring",
                         total_steps=100 * 800, chunk_updates=25, eval_envs=32)
    tr = make_train(config)
    hp = HParams(teacher_coef=1.0).as_arrays()
    state = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    evaluate = jax.jit(tr.evaluate)
    before = jax.device_get(evaluate(state.actor_params, jax.random.PRNGKey(1)))
    chunk, losses = optimized_jit(tr.update_chunk), []
    for _ in range(4):
        state, m = chunk(state, hp)
        losses.append(np.asarray(m["imitation_loss"]))
    after = jax.device_get(evaluate(state.actor_params, jax.random.PRNGKey(1)))
    assert before["eval_terminated"] == 0.0
    assert after["eval_terminated"] >= 0.25, after["eval_terminated"]
    assert after["eval_return"] > before["eval_return"] + 60.0, (before["eval_return"],
                                                                 after["eval_return"])
    losses = np.concatenate(losses)
    assert losses[-10:].mean() < 0.7 * losses[:5].mean(), losses
