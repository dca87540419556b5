"""experiments/learning_study.py: the exploit step and the ranking of the population curriculum."""
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))

from learning_study import exploit, ranking, truncation_sources  # noqa: E402


def test_the_exploit_step_copies_the_best_member_into_every_member():
    rng = np.random.default_rng(0)
    members = {"actor": {"w": rng.normal(size=(4, 3, 5)), "b": rng.normal(size=(4, 5))},
               "opt": (np.arange(4), rng.normal(size=(4, 2))),      # a step count per member
               "value_norm": {"mean": rng.normal(size=(4,))}}
    members = jax.tree.map(lambda x: x.astype(np.int32 if x.dtype.kind == "i" else np.float32),
                           members)
    copied = exploit(members, 2)
    for leaf, new in zip(jax.tree.leaves(members), jax.tree.leaves(copied)):
        assert new.shape == leaf.shape
        for j in range(4):
            np.testing.assert_array_equal(np.asarray(new[j]), leaf[2])


def test_the_fittest_member_by_return_or_by_captures_then_return():
    evals = [{"eval_return": -90.0, "eval_terminated": 0.25},
             {"eval_return": -80.0, "eval_terminated": 0.125},
             {"eval_return": -95.0, "eval_terminated": 0.5},
             {"eval_return": -85.0, "eval_terminated": 0.5}]
    assert ranking(evals)[0] == 1                       # the highest return
    assert ranking(evals, "captures")[0] == 3           # the most captures; of those, more return
    assert ranking(evals[:3], "captures")[0] == 2


def test_truncation_selection_copies_the_better_half_over_the_worse_half():
    evals = [{"eval_return": r, "eval_terminated": c}
             for r, c in ((-90.0, 0.3), (-80.0, 0.1), (-95.0, 0.5), (-85.0, 0.2))]
    order = ranking(evals, "captures")
    assert order == [2, 0, 3, 1]
    src = truncation_sources(order)
    assert src == [0, 2, 2, 0]                       # the worst (1) copies the best (2), 3 copies 0
    members = {"w": np.arange(4.0)[:, None] * np.ones((4, 3))}
    np.testing.assert_array_equal(np.asarray(exploit(members, src)["w"][:, 0]), [0, 2, 2, 0])
    assert truncation_sources([1, 0, 2]) == [0, 1, 1]          # an odd middle member continues
