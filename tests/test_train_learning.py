"""The compiled training program: learning (MLP, HEPN), determinism, sweep == single runs, sharding.

Compiled functions are shared through ``make_train``'s cache and module-level fixtures.
"""
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.runner import stack_hparams
from hepn_jax.train.trainer import make_train

from fastjit import RUN_OPT, XLA_DEFAULTS, optimized_jit, xla_flags


def learn_config(method, net=None, updates=40, epochs=10):
    # A small Rendezvous (N = 3, disk of radius 20) so that gathering is learnable in seconds.
    return TrainConfig(task="rendezvous", method=method, num_agents=3, env={"arena_size": 20.0},
                       net=net or {}, num_envs=8, rollout_length=50, episode_length=50,
                       total_steps=8 * 50 * updates, chunk_updates=updates // 2, eval_envs=16,
                       eval_length=50, eval_metric_steps=(25, 50), num_epochs=epochs,
                       num_minibatches=1)     # 400 env steps per update: one minibatch


MLP = learn_config("mlp")
HEPN = learn_config("hepn", {"num_clusters": 2})
KEY = jax.random.PRNGKey(0)
EVAL_KEY = jax.random.PRNGKey(123)


@pytest.fixture(scope="module")
def mlp_run():
    tr = make_train(MLP)
    hp = HParams().as_arrays()
    train = optimized_jit(tr.train)          # run three times: its run time outweighs its compile
    state, metrics = train(KEY, hp)
    return tr, train, hp, jax.device_get((state, metrics))


def _eval_gain(tr, hp, final_state, initial_state=None):
    ev = jax.jit(tr.evaluate)
    if initial_state is None:
        initial_state = jax.jit(tr.init)(KEY, hp)
    before = float(ev(initial_state.actor_params, EVAL_KEY)["eval_return"])
    after = float(ev(final_state.actor_params, EVAL_KEY)["eval_return"])
    return before, after


def test_mlp_learns_rendezvous(mlp_run):
    tr, _, hp, (state, metrics) = mlp_run
    before, after = _eval_gain(tr, hp, state)
    # initial policy: about -22 (agents stay apart); learned: clearly gathering
    assert after > before + 0.25 * abs(before), (before, after)
    ret = np.asarray(metrics["episode_return"])
    assert np.nanmean(ret[-5:]) > np.nanmean(ret[:3]) + 5.0, ret
    assert np.all(np.isfinite(metrics["policy_loss"])) and np.all(np.asarray(metrics["approx_kl"]) < 0.1)


def test_hepn_learns_rendezvous():
    # The MLP's schedule and hyper-parameters (10 epochs of one minibatch): HEPN's gated coordinate
    # updates and small-gain heads keep every update's approximate KL small (measured < 0.01;
    # ungated it reached 150), and it gathers the agents at least as well as the MLP does
    # (measured -23.5 -> -8.9, MLP -23.2 -> -11.5).
    # Trained as `make train` trains (init, then update chunks; `train` composes the same two and
    # the MLP tests cover it): one init compile, not two. The chunk compiles with RUN_OPT, which
    # compiled as fast as level 0 and ran 3.7x faster (2026-12).
    # 80 updates with the defaults (KL early stop on). After 40 the gain sat on the margin and
    # moved with the CPU's vector width: -25.2 -> -18.0 with the stop and -19.2 without on an
    # AVX2 EPYC, -18.9 with it on an AVX-512 host; after 80, -16.2 and -15.0 (AVX2, 2026-12-23).
    tr = make_train(HEPN)
    for part in (tr.config.net, tr.config.critic):        # resolved: the log map, one world unit
        assert part["obs_transform"] == "log" and part["obs_scale"] == 1.0
    hp = HParams().as_arrays()
    initial = jax.jit(tr.init)(KEY, hp)
    chunk = optimized_jit(tr.update_chunk)
    state, parts = initial, []
    for _ in range(4):
        state, m = chunk(state, hp)
        parts.append(m)
    metrics = jax.tree.map(lambda *a: np.concatenate(a), *parts)
    assert len(metrics["episode_return"]) == 80
    before, after = _eval_gain(tr, hp, state, initial)
    assert after > before + 0.25 * abs(before), (before, after)
    ret = np.asarray(metrics["episode_return"])
    assert np.nanmean(ret[-5:]) > np.nanmean(ret[:3]) + 5.0, ret
    assert np.all(np.isfinite(np.asarray(metrics["partition_loss"])))
    # an explosion shows as KL >> 1 (150 ungated); with the log-radial inputs one of the 40
    # updates of this fast schedule reached 0.10 (2026-12-21)
    assert np.all(np.asarray(metrics["approx_kl"]) < 0.3), metrics["approx_kl"]


def test_same_key_same_bits(mlp_run):
    tr, train, hp, (state, metrics) = mlp_run
    state2, metrics2 = jax.device_get(train(KEY, hp))
    for a, b in zip(jax.tree.leaves((state, metrics)), jax.tree.leaves((state2, metrics2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state3, _ = jax.device_get(train(jax.random.PRNGKey(1), hp))
    assert not np.array_equal(state3.actor_params["log_std"], state.actor_params["log_std"]) or \
        not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state3.actor_params),
                                                      jax.tree.leaves(state.actor_params)))


SWEEP_HP = [HParams(), HParams(ent_coef=0.0, lr=1e-3, partition_coef=0.5)]
SWEEP_SEEDS = [0, 3]


@pytest.fixture(scope="module")
def sweep_run():
    tr = make_train(MLP)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in SWEEP_SEEDS])
    # tr.members_train, at XLA's default optimisation (its run time outweighs its compile)
    return jax.device_get(optimized_jit(jax.vmap(tr.train))(keys, stack_hparams(SWEEP_HP)))


def _assert_same_run(a_metrics, b_metrics, updates=2):
    """Same run up to float rounding: every metric of the first updates agrees closely.

    A vmapped (or sharded) program batches the matmuls differently from the single run, so the
    bits differ at the 1e-7 level and RL's chaotic dynamics amplify that over many updates; a
    wrong key or hyper-parameter differs by orders of magnitude more from the first update on.
    """
    for k in a_metrics:      # a clip fraction counts samples: one may cross the clip (1/2400)
        atol = 2e-3 if k == "clip_frac" else 1e-4
        np.testing.assert_allclose(np.asarray(a_metrics[k])[:updates],
                                   np.asarray(b_metrics[k])[:updates], rtol=1e-3, atol=atol,
                                   err_msg=k)


def test_sweep_element_equals_single_run(mlp_run, sweep_run):
    tr, train, _, _ = mlp_run
    for i, (seed, hp) in enumerate(zip(SWEEP_SEEDS, SWEEP_HP)):
        single = jax.device_get(train(jax.random.PRNGKey(seed), hp.as_arrays()))
        element = jax.tree.map(lambda x: x[i], sweep_run)
        _assert_same_run(single[1], element[1])
        # 40 updates later the rounding has grown chaotically (measured 2026-12, member 1: 0.01 at
        # update 5, 1.6 at the end; seed-to-seed std of the final return 1.2 and 2.3 for the two
        # members), so the final returns are compared on the scale of what the run learned. The
        # first updates above catch a wrong key or hyper-parameter; this catches an element that
        # stops learning or diverges later in the run.
        ret, other = (np.asarray(m["episode_return"]) for m in (single[1], element[1]))
        gain = np.nanmean(ret[-5:]) - np.nanmean(ret[:3])
        assert gain > 5.0, ret
        assert abs(np.nanmean(other[-5:]) - np.nanmean(ret[-5:])) < 0.3 * gain, (ret, other)
    # the two members really differ, from the first update on
    assert not np.allclose(sweep_run[1]["policy_loss"][0, :3], sweep_run[1]["policy_loss"][1, :3],
                           rtol=1e-3, atol=1e-4)


SHARD_SCRIPT = textwrap.dedent("""
    import os, sys, json
    flags = os.environ.get("XLA_FLAGS", "")            # the test session's compile settings, kept
    os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=2"
    import jax, jax.numpy as jnp, numpy as np
    sys.path[:0] = json.loads(sys.argv[2])
    from test_train_learning import MLP, SWEEP_HP, SWEEP_SEEDS
    from hepn_jax.train.runner import stack_hparams
    from hepn_jax.train.sweep import make_sweep
    assert len(jax.devices()) == 2
    keys = jnp.stack([jax.random.PRNGKey(s) for s in SWEEP_SEEDS])
    _, metrics = make_sweep(MLP, shard=True)(keys, stack_hparams(SWEEP_HP))
    assert len(metrics["episode_return"].sharding.device_set) == 2
    np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in metrics.items()})
""")


def test_sharded_sweep_matches(sweep_run, tmp_path):
    out = tmp_path / "shard.npz"
    paths = [os.path.dirname(__file__)] + sys.path
    env = dict(os.environ)        # the sweep runs 40 updates: compiled with RUN_OPT (see fastjit)
    if not XLA_DEFAULTS:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags(RUN_OPT)}"
    proc = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, str(out), json.dumps(paths)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(out)
    for i in range(len(SWEEP_SEEDS)):
        _assert_same_run({k: v[i] for k, v in sweep_run[1].items()}, {k: got[k][i] for k in got})
