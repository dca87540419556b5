"""Scripted reference policies: world-frame equivariant, and they do their task."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import ortho_group

from hepn_jax import envs
from hepn_jax.envs import scripted
from hepn_jax.train.evaluation import evaluate_policy


@pytest.mark.parametrize("task", envs.TASKS)
@pytest.mark.parametrize("det", [1, -1])
def test_scripted_policies_are_equivariant(task, det):
    env = envs.make(task, num_agents=6)
    k = env.config.k_neighbours
    act = scripted.make(task)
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


def test_scripted_make_rejects_unknown_names():
    with pytest.raises(ValueError, match="policy.*scripted \\| zero"):
        scripted.make("rendezvous", "greedy")
    with pytest.raises(ValueError, match="task.*rendezvous"):
        scripted.make("soccer")
