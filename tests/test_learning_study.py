"""experiments/learning_study.py: the exploit step of the population curriculum."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))

from learning_study import exploit  # noqa: E402


def test_the_exploit_step_copies_the_best_member_into_every_member():
    rng = np.random.default_rng(0)
    normal = lambda *shape: rng.normal(size=shape).astype(np.float32)   # noqa: E731
    members = {"actor": {"w": normal(4, 3, 5), "b": normal(4, 5)},
               "opt": (np.arange(4, dtype=np.int32), normal(4, 2)),   # a step count per member
               "value_norm": {"mean": normal(4)}}
    copied = exploit(members, 2)
    for leaf, new in zip(_leaves(members), _leaves(copied)):
        assert new.shape == leaf.shape
        for j in range(4):
            np.testing.assert_array_equal(new[j], leaf[2])


def _leaves(tree):
    import jax
    return [np.asarray(x) for x in jax.tree.leaves(tree)]
