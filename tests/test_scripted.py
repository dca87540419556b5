"""Scripted reference policies: world-frame equivariant, and they do their task."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import ortho_group

from hepn_jax import envs
from hepn_jax.envs import scripted
from hepn_jax.train.evaluation import evaluate_policy


@pytest.mark.parametrize("task,name", [(t, "scripted") for t in envs.TASKS]
                         + [("pursuit", "ring"), ("collection", "ramp")])
@pytest.mark.parametrize("det", [1, -1])
def test_scripted_policies_are_equivariant(task, name, det):
    env = envs.make(task, num_agents=6)
    k = env.config.k_neighbours
    act = scripted.make(task, name)
    policy = jax.jit(lambda obs: act(obs, k))             # jitted: one compile, not one per op
    step = jax.jit(lambda state: env.step(state, policy(state.obs)))
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    for _ in range(5):                                    # non-zero velocities
        state = step(state)
    q = ortho_group.rvs(2, random_state=det + 5)
    if np.linalg.det(q) * det < 0:
        q[:, 0] *= -1
    q = jnp.asarray(q, jnp.float32)
    a = np.asarray(policy(state.obs))
    assert np.abs(a).max() > 1e-3                         # not vacuous
    rotated = jax.jit(lambda obs: obs.transform(q))(state.obs)
    np.testing.assert_allclose(policy(rotated), a @ np.asarray(q).T, atol=1e-5)


@pytest.mark.parametrize("task,metric", [("rendezvous", "eval/pairwise_distance_sum@100"),
                                         ("collection", "eval/pool_dist@100")])
def test_scripted_policies_beat_doing_nothing(task, metric):
    env = envs.make(task, num_agents=4)
    k = env.config.k_neighbours
    out = {}
    for name in ("zero", "scripted"):
        act = jax.vmap(lambda obs, f=scripted.make(task, name): f(obs, k))
        out[name] = jax.jit(lambda key: evaluate_policy(
            env, act, key, num_envs=8, length=100, horizon=100, metric_steps=(100,)))(
            jax.random.PRNGKey(0))
    assert float(out["scripted"]["eval_return"]) > float(out["zero"]["eval_return"]) + 10
    assert float(out["scripted"][metric]) < 0.7 * float(out["zero"][metric])   # isolated agents stay put


def test_ring_controller_captures_where_the_chase_does_not():
    env = envs.make("pursuit", num_agents=10)
    k = env.config.k_neighbours
    out = {}
    for name in ("scripted", "ring"):
        act = jax.vmap(lambda obs, f=scripted.make("pursuit", name): f(obs, k))
        out[name] = jax.jit(lambda key: evaluate_policy(
            env, act, key, num_envs=32, length=300, horizon=200))(jax.random.PRNGKey(0))
    assert float(out["ring"]["eval_terminated"]) >= 0.8           # 94-100% on 64 episodes
    assert float(out["scripted"]["eval_terminated"]) <= 0.2       # the chase: 3%


def test_the_ramp_push_matches_numpy():
    """Collection's 'ramp' = the PD pool control of 'scripted' minus, for each visible neighbour
    at distance d, unit(rel) * clip((4 - d) / (4 - 2), 0, 1)."""
    env = envs.make("collection", num_agents=10)
    k = env.config.k_neighbours
    state = jax.jit(env.reset)(jax.random.PRNGKey(4))
    step = jax.jit(lambda s: env.step(s, scripted.collection(s.obs, k)))
    for _ in range(60):                                   # agents crowd at the pools
        state = step(state)
    obs = state.obs
    rel = np.asarray(obs.flat_vec[:, 2:2 + k], np.float64)
    valid = np.asarray(obs.flat_scalar[:, -k:], np.float64)
    d = np.linalg.norm(rel, axis=-1)
    strength = np.clip((4.0 - d) / 2.0, 0.0, 1.0) * (valid > 0)
    assert strength.max() > 0                             # someone is inside the ramp
    push = -np.sum(rel / np.maximum(d, 1e-9)[..., None] * strength[..., None], axis=1)
    close = (valid > 0) & (d < 3.0)
    step_push = -np.sum(rel / np.maximum(d, 1e-9)[..., None] * close[..., None], axis=1)
    pd = np.asarray(scripted.collection(obs, k)) - step_push
    np.testing.assert_allclose(np.asarray(scripted.collection_ramp(obs, k)), pd + push, atol=1e-5)


def test_scripted_make_rejects_unknown_names():
    with pytest.raises(ValueError, match="policy.*scripted \\| zero"):
        scripted.make("rendezvous", "ring")
    with pytest.raises(ValueError, match="policy.*scripted \\| zero"):
        scripted.make("rendezvous", "greedy")
    with pytest.raises(ValueError, match="task.*rendezvous"):
        scripted.make("soccer")
