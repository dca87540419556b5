"""Test helpers: XLA's cheapest compile settings (which tests/conftest.py makes the session's
default), and settings that run fast for the few programs whose run time outweighs their compile
time. Tests need correct numbers, not fast code, and they compile many shapes."""
import os

import jax
import numpy as np

# HEPN_TEST_FULL_OPT=1: every program at XLA's defaults (no session flags, no RUN_OPT)
XLA_DEFAULTS = os.environ.get("HEPN_TEST_FULL_OPT", "0") == "1"
# Without XLA CPU's fusion emitters (the older elemental emitter instead) a program compiles at
# level 0 in about half the time, and runs as fast. Measured in one process each, 2026-12-24,
# 2-core AMD EPYC, jax 0.10.2: one training update (Rendezvous, N = 4) compiled in
# 20.1-23.2 / 11.9-12.6 s (HEPN), 11.7 / 6.0 s (MLP), 19.2 / 8.0 s (GCS), 10.6 / 6.5 s
# (GraphSAGE) with / without them, and ran in the same time; tests/test_ppo_update.py,
# test_egn.py and test_hepn.py took 239 / 130 CPU seconds; the whole suite in a fresh clone,
# machine idle, 755 / 414 s. At XLA's default level (the library's training) the two compile
# alike, so the library keeps XLA's defaults.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True,
                "xla_cpu_use_fusion_emitters": False}
# For programs that run long. Level 0 runs some programs orders of magnitude slower (the gradient
# of a Rendezvous step through coincident agents: 16 s against 0.03 s at level 1), and level 1
# without the expensive LLVM passes compiles about as fast as level 0 and runs about as fast as
# XLA's default (level 3). Measured in one process, 2026-12: HEPN's training chunk of the
# learning test compiled in 21.4 / 21.5 / 29.4 s and ran 2 chunks in 8.0 / 29.5 / 8.8 s at
# this / level 0 / level 3; the MLP's whole training program 15.9-19.8 / 14.2 / 21.1-22.3 s and
# 1.3-1.8 / 5.6 / 1.3-1.8 s.
# These programs keep the fusion emitters, which the session's flags turn off: without them the
# two learning tests of tests/test_train_learning.py took 77 CPU s against 85 (2026-12-24), and
# the runs the tests compare would round differently from the ones their margins were set on.
RUN_OPT = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True,
           "xla_cpu_use_fusion_emitters": True}


def xla_flags(options: dict) -> str:
    """The XLA_FLAGS form of compiler options (later flags override earlier ones)."""
    return " ".join(f"--{k}={str(v).lower()}" for k, v in options.items())


def fast_jit(fun):
    """jax.jit compiled with FAST_COMPILE, one executable per input structure and shapes."""
    jitted, cache = jax.jit(fun), {}

    def call(*args):
        leaves, tree = jax.tree.flatten(args)
        key = (tree, tuple((np.shape(v), np.result_type(v)) for v in leaves))
        if key not in cache:
            cache[key] = jitted.lower(*args).compile(compiler_options=FAST_COMPILE)
        return cache[key](*args)

    return call


def optimized_jit(fun, **jit_kwargs):
    """jax.jit compiled with RUN_OPT, whatever the session's XLA_FLAGS say (XLA's defaults with
    ``HEPN_TEST_FULL_OPT=1``)."""
    if XLA_DEFAULTS:
        return jax.jit(fun, **jit_kwargs)
    return jax.jit(fun, compiler_options=RUN_OPT, **jit_kwargs)
