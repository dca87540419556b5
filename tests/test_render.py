"""Rendering: a tiny rollout of every task becomes a valid animated GIF and a PNG."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from hepn_jax import envs
from hepn_jax.envs import render


@pytest.mark.parametrize("task", envs.TASKS)
def test_gif_and_png(task, tmp_path):
    env = envs.make(task, num_agents=4)
    traj = jax.jit(lambda k: envs.rollout(env, lambda o, key: jax.random.normal(key, (4, 2)), k,
                                          num_steps=3))(jax.random.PRNGKey(0))
    out = render.render_rollout(traj.worlds, env, gif_path=tmp_path / "r.gif",
                                png_path=tmp_path / "r.png", fps=5, title=task)
    assert out["gif"].stat().st_size > 1000 and out["png"].stat().st_size > 1000
    with Image.open(out["gif"]) as gif:
        assert gif.format == "GIF" and gif.n_frames == 4
        first = np.asarray(gif.convert("RGB"))
        gif.seek(3)
        last = np.asarray(gif.convert("RGB"))
    assert first.std() > 0 and not np.array_equal(first, last)      # frames show motion
    with Image.open(out["png"]) as png:
        assert png.format == "PNG" and png.size[0] > 100
        assert np.asarray(png.convert("L")).std() > 0


def test_draw_world_elements():
    """Pools, obstacles and the evader are drawn when the world has them."""
    from matplotlib.figure import Figure
    for task, artists in (("collection", 3 * 2 + 3 + 1), ("pursuit", 2)):
        env = envs.make(task, num_agents=3)
        world = jax.jit(env.reset)(jax.random.PRNGKey(1)).pipeline_state
        ax = Figure().add_subplot()
        render.draw_world(ax, world, env)
        assert len(ax.patches) >= artists, task
    with pytest.raises(ValueError, match="stride"):
        render.save_gif(world, env, "x.gif", stride=0)


def test_the_episode_shown_ends_at_the_termination():
    """A rollout keeps simulating after a capture; the GIF shows the worlds up to it only."""
    env = envs.make("pursuit", num_agents=3, capture_radius=1000.0)      # captured at step 1
    traj = jax.jit(lambda k: envs.rollout(env, lambda o, key: jnp.zeros((3, 2)), k,
                                          num_steps=5))(jax.random.PRNGKey(0))
    assert np.asarray(traj.done)[0] == 1.0
    shown = traj.episode_worlds()
    assert jax.tree.leaves(shown)[0].shape[0] == 2                      # the start and step 1
    np.testing.assert_array_equal(shown.pos, np.asarray(traj.worlds.pos)[:2])
    never = traj._replace(alive=np.ones(5, np.float32))                  # no termination
    assert jax.tree.leaves(never.episode_worlds())[0].shape[0] == 6
