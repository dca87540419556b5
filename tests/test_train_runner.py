"""The host runner: exact resume, checkpoint verification, NaN stop, CLI end to end."""
import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from hepn_jax.train import checkpoint as ckpt
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.runner import (Runner, TrainingDiverged, member_keys, open_run, read_rows,
                                   stack_hparams)

TINY = TrainConfig(task="rendezvous", method="mlp", num_agents=3, num_envs=4, rollout_length=10,
                   episode_length=15, num_epochs=2, num_minibatches=1, total_steps=4 * 10 * 4,
                   chunk_updates=2,
                   eval_envs=2, eval_length=15, eval_metric_steps=(5, 15), eval_every=2,
                   checkpoint_every=2)
MEMBERS = [(0, HParams()), (7, HParams(ent_coef=0.01))]


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("full"))
    r = Runner(TINY, MEMBERS, d, progress=False)
    r.run()
    return d, r


def test_resume_is_exact(full_run, tmp_path):
    d_full, r_full = full_run
    d = str(tmp_path / "half")
    first = Runner(TINY, MEMBERS, d, progress=False)
    first.run(max_chunks=1)
    assert ckpt.latest_step(os.path.join(d, "checkpoints")) == 2
    del first
    resumed = open_run(d, progress=False)          # a fresh runner state restored from disk
    assert resumed.update == 2
    resumed.run()
    assert resumed.update == r_full.update == 4
    for a, b in zip(_leaves(resumed.state), _leaves(r_full.state)):
        np.testing.assert_array_equal(a, b)
    rows_a, rows_b = read_rows(os.path.join(d, "metrics.jsonl")), read_rows(os.path.join(d_full, "metrics.jsonl"))
    assert len(rows_a) == len(rows_b) == 4 * len(MEMBERS)
    assert json.dumps(rows_a, sort_keys=True) == json.dumps(rows_b, sort_keys=True)
    # one row per (update, member), labelled with the member's own seed and coefficient
    assert [(r["update"], r["member"], r["seed"]) for r in rows_a] == \
        [(u, j, s) for u in (1, 2, 3, 4) for j, (s, _) in enumerate(MEMBERS)]
    assert rows_a[1]["entropy"] != rows_a[0]["entropy"]
    for name in ("config.json", "metrics.csv", "eval.csv"):
        assert os.path.exists(os.path.join(d, name))


def test_corrupt_checkpoint_reported(full_run, tmp_path):
    import shutil
    d = str(tmp_path / "corrupt")
    shutil.copytree(full_run[0], d)
    step_dir = os.path.join(d, "checkpoints", "4")
    files = [os.path.join(root, f) for root, _, fs in os.walk(step_dir) for f in fs
             if "state" in root and os.path.getsize(os.path.join(root, f)) > 64]
    victim = max(files, key=os.path.getsize)
    with open(victim, "r+b") as f:
        data = bytearray(f.read())
        for i in range(len(data) // 3, len(data) // 3 + 32):
            data[i] ^= 0xFF
        f.seek(0)
        f.write(data)
    with pytest.raises(ckpt.CheckpointError, match="corrupt|unreadable"):
        open_run(d, progress=False)


def test_mismatched_checkpoint_reported(full_run, tmp_path):
    import shutil
    d = str(tmp_path / "mismatch")
    shutil.copytree(full_run[0], d)
    with pytest.raises(ckpt.CheckpointError, match="num_envs"):
        Runner(dataclasses.replace(TINY, num_envs=2), MEMBERS, d, resume=True, progress=False)
    with pytest.raises(ckpt.CheckpointError, match="hparams"):
        Runner(TINY, [(0, HParams()), (7, HParams())], d, resume=True, progress=False)
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint"):
        Runner(TINY, MEMBERS, str(tmp_path / "empty"), resume=True, progress=False)


def test_far_policy_moves_are_reported(tmp_path, capsys, monkeypatch):
    from hepn_jax.train import runner
    r = Runner(TINY, MEMBERS, str(tmp_path / "kl"), progress=False)
    r.run(max_chunks=1)
    assert "approximate KL" not in capsys.readouterr().err      # a healthy tiny run: silent
    monkeypatch.setattr(runner, "KL_WARNING", 0.0)
    r.run(max_chunks=1)
    err = capsys.readouterr().err
    assert "warning: update 3 (member 1, seed 7): approximate KL" in err
    assert err.count("approximate KL") == 4                        # 2 updates x 2 members


def test_adaptive_lr_shrinks_after_far_moves_grows_after_small_ones_and_resumes(tmp_path):
    """``lr_schedule="adaptive"``: a member whose steps move the policy far (lr 0.05) has its
    rates scaled down, one that barely moves it (lr 1e-7) up by 1.5 per update; the scale is
    part of the checkpointed state, so a resumed run equals the uninterrupted one."""
    from hepn_jax.errors import ConfigError
    cfg = dataclasses.replace(TINY, lr_schedule="adaptive")
    members = [(0, HParams(lr=0.05, critic_lr=0.05)), (7, HParams(lr=1e-7, critic_lr=1e-7))]
    whole = Runner(cfg, members, str(tmp_path / "whole"), progress=False)
    whole.run()
    scale = np.asarray(whole.state.lr_scale)
    assert scale[0] < 1.0
    np.testing.assert_allclose(scale[1], 1.5 ** 4, rtol=1e-6)
    rows = read_rows(os.path.join(tmp_path, "whole", "metrics.jsonl"))
    assert [r["lr_scale"] for r in rows if r["member"] == 1] == pytest.approx(
        [1.5, 1.5 ** 2, 1.5 ** 3, 1.5 ** 4])
    part = Runner(cfg, members, str(tmp_path / "part"), progress=False)
    part.run(max_chunks=1)
    resumed = open_run(str(tmp_path / "part"), progress=False)
    resumed.run()
    for a, b in zip(_leaves(whole.state), _leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ConfigError, match="target_kl"):
        Runner(cfg, [(0, HParams(target_kl=0.0))], str(tmp_path / "bad"), progress=False)
    assert not os.path.exists(tmp_path / "bad")                 # rejected before anything is written


def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path):
    d = str(tmp_path / "nan")
    r = Runner(TINY, MEMBERS, d, progress=False)
    r.run(max_chunks=1)
    ckdir = os.path.join(d, "checkpoints")
    good = ckpt.restore(ckdir, jax.eval_shape(lambda: r.state), expect=None)[1]["sha256"]
    r.hparams = stack_hparams([HParams(lr=1e38, critic_lr=1e38, max_grad_norm=1e38)] * 2)
    with pytest.raises(TrainingDiverged, match=r"non-finite '[\w/]+' at update 3"):
        r.run()
    assert ckpt.latest_step(ckdir) == 2
    like = jax.eval_shape(r.trainer.members_init, member_keys([0, 7]), r.hparams)
    assert ckpt.restore(ckdir, like)[1]["sha256"] == good
    assert max(row["update"] for row in read_rows(os.path.join(d, "metrics.jsonl"))) == 2


def test_cli_train_leaves_outputs(tmp_path, capsys):
    from hepn_jax.cli import main
    d = str(tmp_path / "cli")
    args = ["train", "--run-dir", d, "--no-progress", "--gif-steps", "6", "--seeds", "2"]
    for f in dataclasses.fields(TrainConfig):
        v = getattr(TINY, f.name)
        if isinstance(v, dict):
            continue
        args += [f"--{f.name.replace('_', '-')}"] + ([str(x) for x in v] if isinstance(v, tuple) else [str(v)])
    assert main(args) == 0
    out = capsys.readouterr().out
    assert os.path.abspath(d) in out
    assert " env-steps/s; " in out and "nan" not in out       # the second chunk is timed
    for name in ("metrics.csv", "metrics.jsonl", "eval.csv", "learning_curve.png", "episode.gif",
                 "config.json", "actor/actor.json", "actor/actor.msgpack"):
        assert os.path.getsize(os.path.join(d, name)) > 0, name
    assert ckpt.latest_step(os.path.join(d, "checkpoints")) == 4
    # the exported actor runs without the training code
    from hepn_jax.train.export import load_actor
    actor = load_actor(os.path.join(d, "actor"))
    env = actor.make_env()
    obs = env.reset(jax.random.PRNGKey(0)).obs
    a = np.asarray(actor.act(obs))
    assert a.shape == (3, 2) and np.all(np.isfinite(a))


def test_files_of_an_older_format_load_with_the_defaults_they_were_saved_under(tmp_path):
    """Format 1 (the earliest files) recorded only the net fields that were set, when HEPN's
    edge width defaulted to 32 (now 16): a config.json, actor.json or checkpoint of that format
    must rebuild the network it was trained with, not today's default."""
    from hepn_jax import nets
    from hepn_jax.envs import make as make_env
    from hepn_jax.train import export
    from hepn_jax.train.config import load_json, save_json
    from hepn_jax.train.runner import upgrade_meta
    assert nets.defaults("hepn")["edge_width"] == 16 and nets.NET_FORMAT == 7
    fmt2 = {"init_log_std": -0.5, "log_std_min": -20.0, "log_std_max": 2.0, "obs_scale": 1.0,
            "obs_transform": "linear", "mean_bound": "none"}
    cfg = dataclasses.replace(TINY, method="hepn", net={"x_scale": 0.02, "num_clusters": 2})
    path = str(tmp_path / "config.json")
    save_json(path, cfg, [HParams()], {"seeds": [0]})
    assert load_json(path)[0].net == cfg.net                         # current format: as saved
    with open(path) as f:
        payload = json.load(f)
    payload.pop("format")
    with open(path, "w") as f:
        json.dump(payload, f)
    assert load_json(path)[0].net == {**cfg.net, "edge_width": 32, **fmt2}   # format 1
    payload["format"] = 2                  # what a format-2 file holds: none of the new fields
    for key in ("credit", "eval_noise", "lr_schedule"):
        payload["config"].pop(key)
    payload["config"]["critic"] = {}
    with open(path, "w") as f:
        json.dump(payload, f)
    old_cfg = load_json(path)[0]                                     # format 2: its defaults
    assert old_cfg.net == {**cfg.net, **fmt2}
    assert old_cfg.critic == {"obs_scale": 1.0, "obs_transform": "linear"}
    assert old_cfg.credit == "team" and old_cfg.env == {} and not old_cfg.eval_noise
    pursuit = dataclasses.replace(cfg, task="pursuit", num_agents=4)
    save_json(path, pursuit, [HParams()], {"seeds": [0]})
    with open(path) as f:
        payload = json.load(f)
    payload["format"] = 2
    payload["config"]["env"] = {}
    with open(path, "w") as f:
        json.dump(payload, f)
    assert load_json(path)[0].env == {"reward": "nearest", "evader_visibility": "local",
                                      "distance_unit": "world"}     # the original rules
    mlp = dataclasses.replace(TINY, net={})
    save_json(path, mlp, [HParams()], {"seeds": [0]})
    assert load_json(path)[0].net == {}                              # nothing changed for the MLP
    with open(path) as f:
        payload = json.load(f)
    payload["format"] = 2
    with open(path, "w") as f:
        json.dump(payload, f)
    assert load_json(path)[0].net == fmt2                            # format 2: the old log-std
    # an actor exported in format 1 with edge-32 parameters loads and acts like the edge-32 net
    env = make_env("rendezvous", num_agents=3)
    obs = jax.jit(env.reset)(jax.random.PRNGKey(0)).obs
    old = nets.make("hepn", edge_width=32, obs_transform="linear", mean_bound="none", **cfg.net)
    params = jax.jit(old.init)(jax.random.PRNGKey(1), obs)
    folder = export.export_actor(str(tmp_path / "actor"), cfg, params)
    with open(os.path.join(folder, "actor.json")) as f:
        spec = json.load(f)
    assert spec["format"] == nets.NET_FORMAT
    spec["format"] = 1
    with open(os.path.join(folder, "actor.json"), "w") as f:
        json.dump(spec, f)
    actor = export.load_actor(folder)
    old_mean = jax.jit(old.mean)(params, obs)[0]
    np.testing.assert_allclose(np.asarray(actor.act(obs)), np.asarray(old_mean),
                               rtol=1e-6, atol=1e-7)
    # checkpoint metadata: without a format it is compared as the config it was trained with
    meta = {"config_shapes": {"method": "hepn", "net": {"x_scale": 0.02}}, "seeds": [0]}
    assert upgrade_meta(meta)["config_shapes"]["net"] == {"x_scale": 0.02, "edge_width": 32,
                                                           **fmt2}
    from hepn_jax.train.config import ADDED_FIELDS
    assert upgrade_meta({**meta, "format": 5}) == {
        **meta, "format": 5, "config_shapes": {**meta["config_shapes"], **ADDED_FIELDS}}
    unbounded = {"mean_bound": "none"}            # format 4: the policy mean was unbounded
    assert upgrade_meta({**meta, "format": 4})["config_shapes"]["net"] == {"x_scale": 0.02,
                                                                           **unbounded}
    linear = {"obs_transform": "linear"}          # format 3: the vectors were scaled linearly
    assert upgrade_meta({**meta, "format": 3})["config_shapes"] == {
        "method": "hepn", "net": {"x_scale": 0.02, **linear, **unbounded}, "critic": linear,
        **ADDED_FIELDS}
    mlp_meta = {"config_shapes": {"method": "mlp", "net": {}, **ADDED_FIELDS}, "format": 5}
    assert upgrade_meta(mlp_meta) == mlp_meta
    # hyper-parameters added since a checkpoint was saved take the values it trained with
    from hepn_jax.train.config import ADDED_HPARAMS
    full = HParams(**ADDED_HPARAMS).to_dict()
    saved = {k: v for k, v in full.items() if k not in ADDED_HPARAMS}
    assert upgrade_meta({**mlp_meta, "hparams": [saved]})["hparams"] == [full]


def test_older_collection_files_keep_their_collision_rules_and_no_pair_term(tmp_path):
    """Format 6 made Collection's collision dearer (1 -> 30) and gave every network but HPN's
    the radial pair term on it, format 7 a collision margin (0 -> 0.5): a config, checkpoint or
    actor of format 5 or 6 keeps what it trained with, a current one resolves to the new
    defaults, and a config that sets them keeps its own."""
    from hepn_jax.envs import make as make_env
    from hepn_jax.train import export
    from hepn_jax.train.config import load_json, save_json
    from hepn_jax.train.runner import upgrade_meta
    from hepn_jax.train.trainer import resolve
    assert make_env("collection").config.collision_penalty == 30.0
    assert make_env("collection").config.collision_margin == 0.5
    cfg = dataclasses.replace(TINY, task="collection", method="mlp", num_agents=3)
    assert resolve(cfg).net["pair_term"] == "radial" and resolve(cfg).env == {}
    hpn = dataclasses.replace(cfg, method="hpn", net={"num_clusters": 2})
    assert "pair_term" not in resolve(hpn).net
    own = dataclasses.replace(cfg, net={"pair_term": "none"})
    assert resolve(own).net["pair_term"] == "none"
    assert "pair_term" not in resolve(dataclasses.replace(cfg, task="pursuit")).net
    path = str(tmp_path / "config.json")
    save_json(path, cfg, [HParams()], {"seeds": [0]})
    assert load_json(path)[0] == cfg                                # current format: as saved
    with open(path) as f:
        payload = json.load(f)
    payload["format"] = 5
    with open(path, "w") as f:
        json.dump(payload, f)
    old = load_json(path)[0]
    original = {"collision_penalty": 1.0, "collision_margin": 0.0}
    assert old.env == original and old.net == {"pair_term": "none"}
    assert resolve(old).net["pair_term"] == "none"
    payload["format"] = 6
    with open(path, "w") as f:
        json.dump(payload, f)
    six = load_json(path)[0]
    assert six.env == {"collision_margin": 0.0} and six.net == cfg.net
    assert resolve(six).net["pair_term"] == "radial"
    meta = {"config_shapes": {"task": "collection", "method": "hpn", "net": {}}, "format": 5}
    assert upgrade_meta(meta)["config_shapes"]["env"] == original
    assert upgrade_meta(meta)["config_shapes"]["net"] == {}         # HPN has no pair term
    policy = export.nets.make("mlp")
    params = jax.jit(policy.init)(jax.random.PRNGKey(0),
                                  jax.jit(make_env("collection", num_agents=3).reset)(
                                      jax.random.PRNGKey(0)).obs)
    folder = export.export_actor(str(tmp_path / "actor"), cfg, params)
    with open(os.path.join(folder, "actor.json")) as f:
        spec = json.load(f)
    spec["format"] = 5
    with open(os.path.join(folder, "actor.json"), "w") as f:
        json.dump(spec, f)
    env = export.load_actor(folder).make_env().config
    assert env.collision_penalty == 1.0 and env.collision_margin == 0.0


def test_sweep_in_pinned_processes_equals_the_single_process_sweep(tmp_path):
    """``make sweep``'s default mode splits the members over worker processes and merges their
    files: the merged metrics and evaluations are the single-process sweep's, member for member
    (to float rounding: the programs batch different member counts)."""
    import csv
    from hepn_jax.train.sweep import run_sweep
    cfg = dataclasses.replace(TINY, total_steps=2 * TINY.batch_steps)                 # 2 updates
    members = [(0, HParams(partition_coef=0.0)), (1, HParams(lr=1e-3)), (2, HParams())]
    out = {}
    for mode in ("single", "processes"):
        summary = run_sweep(cfg, members, str(tmp_path / mode), mode=mode, progress=False)
        assert summary["mode"] == mode and summary["members"] == 3
        out[mode] = {name: list(csv.DictReader(open(tmp_path / mode / f"{name}.csv")))
                     for name in ("metrics", "eval")}
    for name, rows in out["single"].items():
        other = out["processes"][name]
        assert [(r["member"], r["seed"], r["update"]) for r in rows] == \
               [(r["member"], r["seed"], r["update"]) for r in other]
        for a, b in zip(rows, other):
            for key, value in a.items():
                np.testing.assert_allclose(float(b[key]), float(value), rtol=1e-3, atol=1e-4,
                                           err_msg=f"{name} {key} member {a['member']}")
    assert out["single"]["metrics"][0]["policy_loss"] != out["single"]["metrics"][2]["policy_loss"]


def test_edge_configs_train_save_and_resume(tmp_path):
    """A Collection without obstacles, and with one pool, has zero-size arrays in its state
    (orbax cannot write those): it trains, checkpoints and resumes to the uninterrupted run's
    state."""
    env = {"num_pools": 1, "num_obstacles": 0}
    cfg = dataclasses.replace(TINY, task="collection", env=env, total_steps=4 * TINY.batch_steps)
    whole = Runner(cfg, MEMBERS[:1], str(tmp_path / "whole"), progress=False)
    whole.run()
    part = Runner(cfg, MEMBERS[:1], str(tmp_path / "part"), progress=False)
    part.run(max_chunks=1)
    resumed = Runner(cfg, MEMBERS[:1], str(tmp_path / "part"), resume=True, progress=False)
    assert resumed.update == 2
    resumed.run()
    for a, b in zip(_leaves(whole.state), _leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)


def test_a_run_on_mixed_evader_speeds_trains_and_resumes_but_is_scored_on_the_task(tmp_path):
    """``env`` draws each episode's evader speed from [0.5, 2]; ``eval_env`` scores the run, its
    references and its exported actor on the task's fixed speed."""
    from hepn_jax.train.export import export_actor, load_actor
    from hepn_jax.train.outcome import reference_scores
    from hepn_jax.train.trainer import make_train
    cfg = dataclasses.replace(TINY, task="pursuit", env={"evader_speed_min": 0.5},
                              eval_env={"evader_speed_min": None}, total_steps=4 * TINY.batch_steps)
    whole = Runner(cfg, MEMBERS[:1], str(tmp_path / "whole"), progress=False)
    whole.run()
    part = Runner(cfg, MEMBERS[:1], str(tmp_path / "part"), progress=False)
    part.run(max_chunks=1)
    resumed = Runner(cfg, MEMBERS[:1], str(tmp_path / "part"), resume=True, progress=False)
    resumed.run()
    for a, b in zip(_leaves(whole.state), _leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    speeds = np.asarray(whole.state.env_state.pipeline_state.evader_speed)
    assert speeds.shape == (1, cfg.num_envs) and np.all((speeds >= 0.5) & (speeds <= 2.0))

    trained = whole.trainer
    on_task = make_train(dataclasses.replace(cfg, env={}, eval_env={}))
    assert trained.env.config.evader_speed_min == 0.5
    assert trained.task_env.config == on_task.env.config
    params = jax.tree.map(lambda x: x[0], whole.state.actor_params)
    key = jax.random.PRNGKey(5)
    got, want = trained.evaluate(params, key), on_task.evaluate(params, key)
    assert got.keys() == want.keys()
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    got, want = reference_scores(trained, key), reference_scores(on_task, key)
    assert got.keys() == want.keys()
    for name in got:
        for k in got[name]:
            np.testing.assert_array_equal(got[name][k], want[name][k], err_msg=f"{name} {k}")
    actor = load_actor(export_actor(str(tmp_path / "actor"), trained.config, params))
    assert actor.make_env().config == on_task.env.config


@pytest.mark.parametrize("eval_env", [{"bogus": 1.0}, {"observe_ring": True}, [1]])
def test_bad_eval_env_names_the_field(eval_env):
    from hepn_jax.train.trainer import make_train
    with pytest.raises(ValueError, match="eval_env"):
        make_train(dataclasses.replace(TINY, task="pursuit", eval_env=eval_env))
