"""experiments/probe_placement.py: where a policy puts the swarm (kept from going stale)."""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import envs, nets
from hepn_jax.train import export
from hepn_jax.train.config import TrainConfig

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import probe_placement  # noqa: E402

CFG = TrainConfig(task="collection", method="mlp", num_agents=4)


def _export(tmp_path, name, transform):
    env = envs.make(CFG.task, num_agents=CFG.num_agents)
    obs = jax.jit(env.reset)(jax.random.PRNGKey(0)).obs
    params = transform(nets.make(CFG.method).init(jax.random.PRNGKey(1), obs))
    return export.export_actor(str(tmp_path / name), CFG, params), env


def test_a_still_swarm_stays_where_it_was_placed(tmp_path):
    """Zero weights and log-std -20: the agents never move, so the probe's speed is 0 and its
    radius, wall share and collisions are those of the initial placement, computed here from the
    reset states of the same episodes."""
    still = lambda p: {**jax.tree.map(jnp.zeros_like, p), "log_std": jnp.asarray(-20.0)}
    folder, env = _export(tmp_path, "still", still)
    key, episodes = jax.random.PRNGKey(3), 4
    row = probe_placement.placement(export.load_actor(folder), key, episodes, steps=6)
    zero = lambda obs, k: jnp.zeros((CFG.num_agents, 2))
    traj = jax.vmap(lambda k: envs.rollout(env, zero, k, 6))(jax.random.split(key, episodes))
    pos = np.asarray(traj.worlds.pos[:, 0])                                  # (E, N, 2) at reset
    radius = np.linalg.norm(pos, axis=-1) / env.config.arena_size
    gaps = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    pairs = np.triu(gaps < 2 * env.config.agent_radius, 1).sum((1, 2)).mean()
    assert row["speed"] < 1e-3 and row["log_std"] == -20.0
    np.testing.assert_allclose(row["radius"], radius.mean(), rtol=1e-4)
    assert row["at_wall"] == pytest.approx((radius > 0.95).mean())
    assert row["collisions"] == pytest.approx(pairs, abs=1e-6)


def test_command_line_writes_a_fresh_and_a_trained_row_and_rejects_a_non_actor(tmp_path):
    folder, _ = _export(tmp_path, "actor", lambda p: p)
    out = tmp_path / "placement.md"
    probe_placement.main([folder, folder, "--episodes", "2", "--steps", "6", "--out", str(out)])
    rows = [line for line in out.read_text().splitlines() if line.startswith("| actor")
            or "init |" in line or "trained |" in line]
    assert [r.split(" | ")[1] for r in rows[1:]] == ["fresh init", "trained", "trained"]
    for r in rows[1:]:
        values = [float(v) for v in r.strip(" |").split(" | ")[3:]]
        assert len(values) == len(probe_placement.COLUMNS) and np.all(np.isfinite(values))
        cols = dict(zip(probe_placement.COLUMNS, values))
        assert 0 <= cols["at_wall"] <= 1 and 0 <= cols["radius"] <= 1 + 1e-6
        assert 0 <= cols["polarisation"] <= 1 + 1e-6
    with pytest.raises(SystemExit, match="actors"):
        probe_placement.main([str(tmp_path), "--episodes", "1", "--steps", "2"])
