"""API conformance of every task: shapes/dtypes under jit and vmap over 1024 envs, auto-reset with
fresh initial states, termination vs truncation, and clear errors for invalid configuration."""
import functools
import re

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import envs
from hepn_jax.envs import TrainingWrapper

N, B, EP, STEPS = 5, 1024, 3, 4


def _run(task):
    env = envs.make(task, num_agents=N)
    wrapped = TrainingWrapper(env, episode_length=EP)

    @jax.jit
    def go(keys, actions):
        first = wrapped.reset(keys)

        def body(state, a):
            nxt = wrapped.step(state, a)
            return nxt, nxt
        _, traj = jax.lax.scan(body, first, actions)
        return first, traj

    keys = jax.random.split(jax.random.PRNGKey(7), B)
    actions = jax.random.normal(jax.random.PRNGKey(8), (STEPS, B, N, env.config.dim))
    first, traj = go(keys, actions)
    return env, wrapped, jax.device_get(first), jax.device_get(traj)


@pytest.fixture(scope="module", params=envs.TASKS)
def run(request):
    return (request.param,) + _run(request.param)


def test_shapes_and_dtypes(run):
    task, env, wrapped, first, traj = run
    n = env.config.dim
    obs = first.obs
    assert obs.x.shape[:3] == (B, N, n) and obs.x.ndim == 4
    assert obs.h.shape[:2] == (B, N) and obs.h.ndim == 3
    assert obs.adj.shape == (B, N, N)
    assert obs.flat_vec.shape[:2] == (B, N) and obs.flat_vec.shape[3] == n
    assert obs.flat_scalar.shape[:2] == (B, N) and obs.flat_scalar.ndim == 3
    assert obs.state_vec.shape[0] == B and obs.state_vec.shape[2] == n
    assert obs.state_scalar.ndim == 2 and obs.state_scalar.shape[0] == B
    for leaf in jax.tree.leaves(obs):
        assert leaf.dtype == np.float32
    v, s = obs.flat_vec.shape[2], obs.flat_scalar.shape[2]
    assert obs.flat.shape == (B, N, v * n + s)
    assert env.observation_size == v * n + s
    assert env.action_size == n
    # k = min(N - 1, 10) neighbour rows: own pos and vel + k relative pos + k relative vel.
    assert v >= 2 + 2 * (N - 1) and s >= N - 1
    adj = np.asarray(obs.adj)
    assert set(np.unique(adj)) <= {0.0, 1.0}
    assert np.all(np.diagonal(adj, axis1=1, axis2=2) == 0)
    np.testing.assert_array_equal(adj, np.swapaxes(adj, 1, 2))
    for state in (first, traj):
        lead = (B,) if state is first else (STEPS, B)
        assert state.reward.shape == lead and state.reward.dtype == np.float32
        assert state.done.shape == lead and state.done.dtype == np.float32
        assert set(state.metrics) == set(env.metric_names) and env.metric_names
        for value in state.metrics.values():
            assert value.shape == lead and value.dtype == np.float32
        assert state.info["rng"].shape == lead + (2,) and state.info["rng"].dtype == np.uint32
        assert state.info["steps"].shape == lead and state.info["steps"].dtype == np.int32
        assert state.info["truncation"].dtype == np.float32
        assert jax.tree.structure(state.info["final_obs"]) == jax.tree.structure(obs)
        assert state.pipeline_state.t.shape == lead and state.pipeline_state.t.dtype == np.int32
        for leaf in jax.tree.leaves(state):
            if np.issubdtype(leaf.dtype, np.floating):
                assert np.all(np.isfinite(leaf)), task


def test_auto_reset_and_truncation(run):
    task, env, wrapped, first, traj = run
    done, trunc, steps = traj.done, traj.info["truncation"], traj.info["steps"]
    terminated = (done > 0) & (trunc == 0)
    # Time limit: an env that did not terminate ends exactly at step EP (index EP - 1).
    alive = np.cumprod(1 - terminated[:EP - 1], axis=0).astype(bool)   # no termination so far
    survivors = alive[-1]
    assert survivors.sum() > B // 2, task
    assert np.all(done[EP - 1][survivors] == 1.0)
    assert np.all(trunc[EP - 1][survivors] == 1.0)
    assert np.all(trunc[: EP - 1] == 0.0)
    assert np.all(trunc <= done)
    assert np.all(steps[done > 0] == 0)
    assert np.all(steps[0][done[0] == 0] == 1)
    t = traj.pipeline_state.t
    np.testing.assert_array_equal(t, steps)                   # world clock restarts with the env
    # final_obs is the ended episode's last obs; obs is the new episode's first obs.
    d = done > 0
    np.testing.assert_array_equal(traj.info["final_obs"].x[~d], traj.obs.x[~d])
    assert np.all(np.any(traj.info["final_obs"].x[d] != traj.obs.x[d], axis=(1, 2, 3)))
    # Fresh initial states: differ between envs and differ from each env's first episode.
    reset_pos = traj.pipeline_state.pos[EP - 1][survivors]
    first_pos = first.pipeline_state.pos[survivors]
    assert len(np.unique(reset_pos[:, 0, 0])) == len(reset_pos)
    assert np.all(np.any(reset_pos != first_pos, axis=(1, 2)))
    np.testing.assert_array_equal(traj.pipeline_state.vel[EP - 1][survivors], 0.0)
    # Each reset advances that env's key chain and nothing else's.
    rng_changed = np.any(traj.info["rng"] != np.concatenate(
        [first.info["rng"][None], traj.info["rng"][:-1]]), axis=-1)
    np.testing.assert_array_equal(rng_changed, d)


def test_initial_states_depend_on_key_only():
    env = envs.make("rendezvous", num_agents=N)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    reset = jax.jit(jax.vmap(env.reset))
    a, b = reset(keys), reset(keys)
    np.testing.assert_array_equal(a.pipeline_state.pos, b.pipeline_state.pos)
    assert len(np.unique(np.asarray(a.pipeline_state.pos)[:, 0, 0])) == 4


def test_brax_registry_and_make():
    for task in envs.TASKS:
        env = brax.envs.get_environment(task, num_agents=3)
        assert isinstance(env, envs.ENV_CLASSES[task]) and env.config.num_agents == 3
        made = envs.make(task, num_agents=4, comm_radius=30.0)
        assert made.config.num_agents == 4 and made.config.comm_radius == 30.0
        assert "comm_radius" in envs.config_fields(task)


@pytest.mark.parametrize("task", envs.TASKS)
@pytest.mark.parametrize("kwargs, field", [
    ({"num_agents": 1}, "num_agents"),
    ({"num_agents": 0}, "num_agents"),
    ({"arena": "hexagon"}, "arena"),
    ({"arena_size": 0.0}, "arena_size"),
    ({"comm_radius": -1.0}, "comm_radius"),
    ({"comm_radus": 3.0}, "comm_radus"),
    ({"max_neighbours": -1}, "max_neighbours"),
    ({"neighbour_search": "sort"}, "neighbour_search"),
])
def test_invalid_config_names_field(task, kwargs, field):
    kwargs = {"num_agents": 4, **kwargs}
    with pytest.raises(ValueError, match=field) as err:
        envs.make(task, **kwargs)
    assert "allowed" in str(err.value)


@pytest.mark.parametrize("task", envs.TASKS)
def test_no_neighbour_rows_changes_only_the_flat_block(task):
    """max_neighbours=0 drops the flat obs's neighbour rows (no top_k) and nothing else."""
    full, lean = (envs.make(task, num_agents=N, max_neighbours=m) for m in (10, 0))
    k = full.config.k_neighbours
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    actions = jax.random.normal(jax.random.PRNGKey(6), (3, 8, N, full.config.dim))

    def roll(env):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s
        return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]
    a, b = (jax.device_get(jax.jit(roll, static_argnums=0)(env)) for env in (full, lean))
    # two programs: XLA may fuse (and so round) them differently, by a float32 ulp or so
    same = functools.partial(np.testing.assert_allclose, rtol=1e-6, atol=1e-6)
    for name in ("x", "h", "adj", "state_vec", "state_scalar"):
        same(getattr(a.obs, name), getattr(b.obs, name), err_msg=name)
    same(a.reward, b.reward)
    same(a.pipeline_state.pos, b.pipeline_state.pos)
    # flat_vec rows: [pos, vel, k rel_pos, k rel_vel, task rows]; flat_scalar: [h, k valid]
    keep = np.r_[0:2, 2 + 2 * k:a.obs.flat_vec.shape[-2]]
    same(a.obs.flat_vec[..., keep, :], b.obs.flat_vec)
    np.testing.assert_array_equal(a.obs.flat_scalar[..., :-k], b.obs.flat_scalar)
    assert lean.observation_size == full.observation_size - k * (2 * full.config.dim + 1)


def test_invalid_task_and_arena_per_task():
    allowed = "task='flocking'; allowed: rendezvous | pursuit | collection"
    with pytest.raises(ValueError, match=re.escape(allowed)):
        envs.make("flocking")
    for task in ("rendezvous", "collection"):
        with pytest.raises(ValueError, match=re.escape("arena='torus'; allowed: disk | square")):
            envs.make(task, arena="torus")
    envs.make("pursuit", arena="torus")
    with pytest.raises(ValueError, match="unknown field"):
        brax.envs.get_environment("rendezvous", num_agent=3)
    with pytest.raises(ValueError, match="episode_length"):
        TrainingWrapper(envs.make("rendezvous"), episode_length=0)


@pytest.mark.parametrize("task", envs.TASKS)
def test_wrong_action_shape(task):
    env = envs.make(task, num_agents=3)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))   # checks run before any compute
    with pytest.raises(ValueError, match=r"expected \(3, 2\)"):
        env.step(state, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"expected \(3, 2\)"):
        env.step(state, jnp.zeros((3, 3)))
    wrapped = TrainingWrapper(env, episode_length=5)
    with pytest.raises(ValueError, match="keys"):
        wrapped.reset(jax.random.PRNGKey(0))
    batch = jax.eval_shape(wrapped.reset, jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(ValueError, match=r"expected \(2, 3, 2\)"):
        wrapped.step(batch, jnp.zeros((2, 3, 3)))
