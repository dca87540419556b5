"""Learning on the smallest rung of Collection and Pursuit, with margins a broken learner misses.

Each rung (tests/learning.py: 2-3 agents, a small arena, 100-step episodes) trains the MLP with
the library's PPO defaults for 30 updates (48k env steps). The bar is the best of doing nothing
and of every constant action along 8 directions (what a policy that ignores its input reaches),
plus a margin. Measured with 40 updates (2026-12-21, seed 0, lr 1e-3): Collection 129 against a
best constant of 6; Pursuit -75 against -100. A learner whose hidden layers are frozen at their
initial values reaches about the same on these rungs (Collection 133, Pursuit -79, Rendezvous
-8.1 against -8.7), so the tests also require the hidden layers to have moved.
"""
import jax
import numpy as np
import pytest

from learning import constant_action_returns, learner
from hepn_jax.train.config import HParams

from fastjit import optimized_jit

UPDATES = 30


def _train(task):
    tr = learner(task, "mlp", UPDATES)
    hp = HParams().as_arrays()
    init = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    state, metrics = optimized_jit(tr.train)(jax.random.PRNGKey(0), hp)
    ev = optimized_jit(tr.evaluate)(state.actor_params, jax.random.PRNGKey(1000))
    ev = {k: float(v) for k, v in jax.device_get(ev).items()}
    return tr, init, state, ev


def _hidden_moved(init, state):
    a = init.actor_params["net"]["params"]["mlp"]["dense_0"]["kernel"]
    b = state.actor_params["net"]["params"]["mlp"]["dense_0"]["kernel"]
    return float(np.linalg.norm(np.asarray(b) - np.asarray(a)) / np.linalg.norm(np.asarray(a)))


@pytest.mark.parametrize("task, margin", [("collection", 60.0), ("pursuit", 12.0)])
def test_mlp_learns_the_smallest_rung(task, margin):
    tr, init, state, ev = _train(task)
    refs = constant_action_returns(tr)
    bar = max(refs.values())
    assert ev["eval_return"] > bar + margin, (ev["eval_return"], refs)
    assert _hidden_moved(init, state) > 0.02
    if task == "collection":       # mines: an agent in the pool mines 1 per step
        assert ev["eval/mined_mean"] > 0.3, ev
    # Pursuit's return is the mean pursuer distance: a margin of 12 over 100 steps is 3 units
    # closer on average, every step of the episode
