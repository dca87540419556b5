"""Trainer pieces without compiling a training program: configs, GAE, value norm, losses, CLI."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax.train import ppo
from hepn_jax.train.config import HParams, TrainConfig, load_json, save_json
from hepn_jax.train.trainer import make_train

SMALL = TrainConfig(task="rendezvous", method="mlp", num_agents=3, num_envs=4, rollout_length=10,
                    episode_length=10, total_steps=40, eval_length=10, eval_metric_steps=(5, 10))


@pytest.mark.parametrize("change, field", [
    (dict(task="soccer"), "task"),
    (dict(method="transformer"), "method"),
    (dict(num_agents=1), "num_agents"),
    (dict(method="hepn", net={"num_clusters": 3}), "num_clusters"),
    (dict(method="hepn", num_agents=3), "num_clusters"),          # the network default K=3 >= N
    (dict(num_minibatches=3), "num_minibatches"),                # 4 * 10 = 40 is not divisible by 3
    (dict(num_envs=0), "num_envs"),
    (dict(eval_metric_steps=(5, 11)), "eval_metric_steps"),
    (dict(log_std_end="low"), "log_std_end"),
])
def test_bad_config_rejected_before_compile(change, field):
    with pytest.raises(ValueError, match=field):
        make_train(dataclasses.replace(SMALL, **change))


@pytest.mark.parametrize("change, field", [
    (dict(partition_coef=-0.1), "partition_coef"),
    (dict(ent_coef=-1.0), "ent_coef"),
    (dict(lr=0.0), "lr"),
    (dict(gamma=1.5), "gamma"),
    (dict(esp_coef=float("nan")), "esp_coef"),
])
def test_bad_hparams_rejected(change, field):
    with pytest.raises(ValueError, match=field):
        HParams(**change).validate()


def test_unknown_network_field_rejected_before_compile():
    with pytest.raises(ValueError, match="widht"):
        make_train(dataclasses.replace(SMALL, net={"widht": 3}))


def test_config_json_roundtrip(tmp_path):
    cfg = dataclasses.replace(SMALL, net={"hidden": 32}, eval_metric_steps=(3, 7))
    hp = [HParams(partition_coef=0.05), HParams(lr=1e-3)]
    save_json(tmp_path / "c.json", cfg, hp, {"seeds": [0, 1]})
    cfg2, hp2, payload = load_json(tmp_path / "c.json")
    assert cfg2 == cfg and hash(cfg2) == hash(cfg)
    assert hp2 == hp and payload["seeds"] == [0, 1]
    with pytest.raises(ValueError, match="bogus"):
        TrainConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def _gae_reference(r, v, nv, done, trunc, gamma, lam):
    t_len = len(r)
    adv = np.zeros(t_len)
    running = 0.0
    for t in reversed(range(t_len)):
        term = done[t] and not trunc[t]
        delta = r[t] + gamma * (0.0 if term else nv[t]) - v[t]
        running = delta + (0.0 if done[t] else gamma * lam * running)
        adv[t] = running
    return adv


def test_gae_truncation_bootstraps_termination_does_not():
    rng = np.random.default_rng(0)
    t_len = 12
    r, v, nv = rng.normal(size=(3, t_len))
    done, trunc = np.zeros(t_len), np.zeros(t_len)
    done[3] = 1.0                      # termination
    done[8] = trunc[8] = 1.0           # time limit
    adv, ret = ppo.gae(*(jnp.asarray(a, jnp.float32) for a in (r, v, nv, done, trunc)), 0.9, 0.8)
    ref = _gae_reference(r, v, nv, done, trunc, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), ref + v, rtol=1e-5, atol=1e-6)
    # the truncated step bootstraps from V(final_obs); the terminated one ignores it
    assert np.isclose(adv[8], r[8] + 0.9 * nv[8] - v[8], atol=1e-6)
    assert np.isclose(adv[3], r[3] - v[3], atol=1e-6)


def test_value_norm_tracks_and_inverts():
    s = ppo.value_norm_init()
    x = jnp.asarray(np.random.default_rng(1).normal(5.0, 3.0, 4000), jnp.float32)
    for _ in range(3):
        s = ppo.value_norm_update(s, x)
    mean, std = ppo.value_norm_stats(s)
    assert abs(float(mean) - 5.0) < 0.2 and abs(float(std) - 3.0) < 0.2
    np.testing.assert_allclose(ppo.value_norm_denormalize(s, ppo.value_norm_normalize(s, x)), x,
                               rtol=1e-5, atol=1e-4)


def test_value_loss_huber_and_clipping():
    assert float(ppo.huber(jnp.asarray(20.0), 10.0)) == pytest.approx(150.0)   # linear part
    assert float(ppo.huber(jnp.asarray(2.0), 10.0)) == pytest.approx(2.0)      # quadratic part
    # the value moved 1.0 away from old 0 towards target 1: clipped at 0.2 -> the clipped error
    # (0.8) dominates the max and gives 0.32; without clipping the loss would be 0
    loss = ppo.value_loss(jnp.asarray([1.0]), jnp.asarray([0.0]), jnp.asarray([1.0]), 0.2, 10.0)
    assert float(loss) == pytest.approx(0.5 * 0.8 ** 2)


def test_policy_loss_clips_ratio():
    lp_old = jnp.zeros(4)
    lp = jnp.log(jnp.asarray([0.5, 1.0, 1.5, 2.0]))
    loss, frac = ppo.policy_loss(lp, lp_old, jnp.ones(4), 0.2)
    assert float(loss) == pytest.approx(-(0.5 + 1.0 + 1.2 + 1.2) / 4)
    assert float(frac) == pytest.approx(0.75)


def test_adaptive_lr_scale_follows_the_kl_it_reached():
    target = 0.02
    kl = np.array([0.0, 0.009, 0.0101, 0.02, 0.039, 0.0401, 1.78, 0.03])
    scale = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.011])
    want = np.where(kl > 2 * target, scale / 1.5, np.where(kl < target / 2, scale * 1.5, scale))
    want = np.clip(want, 0.01, 10.0)
    got = ppo.adapt_lr_scale(jnp.asarray(scale), jnp.asarray(kl), target)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6)
    assert float(ppo.adapt_lr_scale(9.0, 0.0, target)) == 10.0          # the upper bound
    assert float(ppo.adapt_lr_scale(0.011, 1.0, target)) == pytest.approx(0.01)


def test_cli_help_lists_every_option_and_default(capsys):
    from hepn_jax.cli import main
    for argv in (["--help"], ["train", "--help"], ["sweep", "--help"], ["resume", "--help"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(TrainConfig) + dataclasses.fields(HParams):
        assert "--" + f.name.replace("_", "-") in out, f.name
    assert "default: 0.0005)" in out and "--coefs" in out and "--sweep" in out and "run_dir" in out
    assert "TASK_STEPS" in out                       # the task's budget when not given


def test_sweep_spec_grid_list_and_errors():
    from hepn_jax.train.runner import member_labels
    from hepn_jax.train.sweep import members_of, parse_sweep, settings
    axes = parse_sweep(["lr=3e-4,1e-3", "ent-coef=0,0.01"])
    assert axes == {"lr": [3e-4, 1e-3], "ent_coef": [0.0, 0.01]}
    grid = settings(axes)
    assert grid == [{"lr": 3e-4, "ent_coef": 0.0}, {"lr": 3e-4, "ent_coef": 0.01},
                    {"lr": 1e-3, "ent_coef": 0.0}, {"lr": 1e-3, "ent_coef": 0.01}]
    assert settings(axes, "list") == [{"lr": 3e-4, "ent_coef": 0.0}, {"lr": 1e-3, "ent_coef": 0.01}]
    members = members_of([0, 5], axes)
    assert [s for s, _ in members] == [0, 5] * 4                       # setting-major
    assert members[3][1].lr == 3e-4 and members[3][1].ent_coef == 0.01
    labels = member_labels(members)
    assert set(labels[0]) == {"member", "seed", "partition_coef", "lr", "ent_coef"}
    assert labels[7] == {"member": 7, "seed": 5, "partition_coef": 0.0, "lr": 1e-3,
                         "ent_coef": 0.01}
    for bad, field in ((["momentum=0.9"], "momentum"), (["lr"], "NAME=V1"),
                       (["lr=fast"], "numbers"), (["lr=1,2", "lr=3"], "twice")):
        with pytest.raises(ValueError, match=field):
            parse_sweep(bad)
    with pytest.raises(ValueError, match="equal lengths"):
        settings({"lr": [1.0, 2.0], "gamma": [0.9]}, "list")
    with pytest.raises(ValueError, match="lr"):                          # validated: lr > 0
        members_of([0], {"lr": [0.0]})


def test_cli_rejects_bad_input(capsys):
    from hepn_jax.cli import main
    assert main(["train", "--task", "soccer", "--no-gif"]) == 2
    assert "task" in capsys.readouterr().err
    assert main(["train", "--partition-coef", "-1"]) == 2
    assert "partition_coef" in capsys.readouterr().err


def test_sweep_auto_mode_is_the_measured_fastest():
    from hepn_jax.train.sweep import auto_mode, run_sweep
    # bench_train.md, 2026-12: pinned processes 1.09-1.24x for MLP, HEPN, EPN and HPN
    assert auto_mode("mlp", members=4, cores=2) == "processes"
    assert auto_mode("hepn", members=4, cores=2) == "processes"
    assert auto_mode("epn", members=2, cores=8) == "processes"
    assert auto_mode("mlp", members=1, cores=2) == "single"
    assert auto_mode("mlp", members=4, cores=1) == "single"
    with pytest.raises(ValueError, match="mode='fast'.*auto"):
        run_sweep(SMALL, [(0, HParams())], "/nonexistent", mode="fast")



def test_fields_newer_than_a_saved_config_take_their_defaults():
    from hepn_jax.train.config import upgrade_config
    from hepn_jax.train.runner import upgrade_meta
    saved = SMALL.to_dict()
    del saved["log_std_end"]
    from hepn_jax.nets import NET_FORMAT
    assert TrainConfig.from_dict(upgrade_config(saved, NET_FORMAT)) == SMALL
    shapes = {k: v for k, v in saved.items() if k != "total_steps"}
    meta = upgrade_meta({"config_shapes": shapes, "format": NET_FORMAT})["config_shapes"]
    assert "total_steps" not in meta and meta["log_std_end"] is None
