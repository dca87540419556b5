"""The symmetry contract (spec: envs.md): step(Q s, Q a) = Q step(s, a), equal rewards, dones and
metrics, obs(Q s) = Q obs(s) (x, flat and state vectors rotated; h, adj, scalars unchanged).

Random orthogonal Q (det +1 and -1) on the disk arena, n = 2 for every task and n = 3 for
Rendezvous; the 8 symmetries of the square arena. States are fresh resets given random velocities
in a small arena, so that walls, pools, obstacles and the evader matter.
A per-axis-clipped action must break the contract, so the check is not vacuous.
"""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hepn_jax import envs

N, BATCH = 6, 12
SMALL = {"rendezvous": 8.0, "pursuit": 14.0, "collection": 40.0}   # arena sizes with wall contact


def _random_orthogonal(rng, n, count):
    qs = []
    for i in range(count):
        q, r = np.linalg.qr(rng.normal(size=(n, n)))
        q = q * np.sign(np.diag(r))
        if (np.linalg.det(q) > 0) != (i % 2 == 0):     # alternate det +1 / det -1
            q[:, 0] = -q[:, 0]
        qs.append(q)
    return np.stack(qs).astype(np.float32)


def _square_group():
    mats = []
    for perm in itertools.permutations(range(2)):
        for signs in itertools.product((1.0, -1.0), repeat=2):
            m = np.zeros((2, 2), np.float32)
            m[np.arange(2), perm] = signs
            mats.append(m)
    return np.stack(mats)


_CHECKS = {}


def _checker(task, arena, dim):
    """One compiled function per configuration: states, then both sides of the contract."""
    key = (task, arena, dim)
    if key in _CHECKS:
        return _CHECKS[key]
    env = envs.make(task, num_agents=N, arena=arena, dim=dim, arena_size=SMALL[task])

    def one(k, q, vel, a, qa):
        state = env.reset(k)
        world = state.pipeline_state.replace(vel=vel)
        state = state.replace(pipeline_state=world, obs=env._observe(world))
        q_world = world.transform(q)
        moved = state.replace(pipeline_state=q_world, obs=env._observe(q_world))
        # Both sides through ONE traced step (vmapped over the pair): a single compile.
        pair = jax.tree.map(lambda x, y: jnp.stack([x, y]), state, moved)
        out = jax.vmap(env.step)(pair, jnp.stack([a, qa]))
        plain, rotated = (jax.tree.map(lambda x: x[i], out) for i in (0, 1))
        return state.obs.transform(q), moved.obs, plain, rotated

    fn = jax.jit(jax.vmap(one))
    _CHECKS[key] = (env, fn)
    return env, fn


def _inputs(dim, qs, seed, scale=1.5):
    """Keys, initial velocities (speeds up to the top speed 10) and actions for each Q."""
    rng = np.random.default_rng(seed)
    b = len(qs)
    keys = jax.random.split(jax.random.PRNGKey(seed), b)
    vel = rng.normal(size=(b, N, dim)).astype(np.float32)
    vel *= (10.0 * rng.uniform(size=(b, N, 1)) / np.linalg.norm(vel, axis=-1, keepdims=True))
    a = rng.normal(size=(b, N, dim)).astype(np.float32) * scale
    return keys, vel.astype(np.float32), a


def _worlds_close(got, want, tol):
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=tol, atol=tol)


def _assert_contract(q_obs, moved_obs, plain, rotated, qs, tol=2e-3):
    q = jnp.asarray(qs)
    # obs(Q s) = Q obs(s): vectors rotated, scalars and graph unchanged.
    for g, w in zip(jax.tree.leaves(moved_obs), jax.tree.leaves(q_obs)):
        np.testing.assert_allclose(g, w, rtol=tol, atol=tol)
    # step(Q s, Q a) = Q step(s, a)
    _worlds_close(rotated.pipeline_state, jax.vmap(lambda w, m: w.transform(m))(
        plain.pipeline_state, q), tol)
    want_obs = jax.vmap(lambda o, m: o.transform(m))(plain.obs, q)
    _worlds_close(rotated.obs, want_obs, tol)
    np.testing.assert_array_equal(rotated.obs.adj, plain.obs.adj)
    np.testing.assert_allclose(rotated.obs.h, plain.obs.h, rtol=tol, atol=tol)
    np.testing.assert_allclose(rotated.reward, plain.reward, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(rotated.done, plain.done)
    for name in plain.metrics:
        np.testing.assert_allclose(rotated.metrics[name], plain.metrics[name], rtol=1e-4,
                                   atol=1e-3, err_msg=name)


CASES = [(t, "disk", 2) for t in envs.TASKS] + [("rendezvous", "disk", 3)]


@pytest.mark.parametrize("task, arena, dim", CASES)
def test_disk_random_orthogonal(task, arena, dim):
    _, fn = _checker(task, arena, dim)
    qs = _random_orthogonal(np.random.default_rng(1), dim, BATCH)
    assert {np.sign(np.linalg.det(q)) for q in qs} == {1.0, -1.0}
    keys, vel, a = _inputs(dim, qs, seed=2)
    qa = np.einsum("bij,bnj->bni", qs, a)
    _assert_contract(*fn(keys, qs, vel, a, qa), qs)


@pytest.mark.parametrize("task", envs.TASKS)
def test_square_eight_symmetries(task):
    _, fn = _checker(task, "square", 2)
    qs = _square_group()
    assert len({q.tobytes() for q in qs}) == 8
    keys, vel, a = _inputs(2, qs, seed=3)
    qa = np.einsum("bij,bnj->bni", qs, a)
    _assert_contract(*fn(keys, qs, vel, a, qa), qs)


@pytest.mark.parametrize("task", envs.TASKS)
def test_square_arena_breaks_generic_rotation(task):
    """A 30-degree rotation is no symmetry of the square: the same check must fail there."""
    _, fn = _checker(task, "square", 2)
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    qs = np.tile(np.array([[c, -s], [s, c]], np.float32), (8, 1, 1))
    keys, vel, a = _inputs(2, qs, seed=3, scale=3.0)
    qa = np.einsum("bij,bnj->bni", qs, a)
    with pytest.raises(AssertionError):
        _assert_contract(*fn(keys, qs, vel, a, qa), qs)


@pytest.mark.parametrize("task", envs.TASKS)
def test_per_axis_clipped_action_breaks_symmetry(task):
    """Clipping each action component to [-1, 1] (instead of squashing by the norm) is not
    rotation-equivariant; the same check on the disk must then fail."""
    _, fn = _checker(task, "disk", 2)
    qs = _random_orthogonal(np.random.default_rng(4), 2, BATCH)
    keys, vel, a = _inputs(2, qs, seed=5, scale=3.0)
    qa = np.einsum("bij,bnj->bni", qs, a)
    a_clip, qa_clip = np.clip(a, -1, 1), np.clip(qa, -1, 1)
    with pytest.raises(AssertionError):
        _assert_contract(*fn(keys, qs, vel, a_clip, qa_clip), qs)
    _assert_contract(*fn(keys, qs, vel, a, qa), qs)             # unclipped still holds
