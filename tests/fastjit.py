"""Test helpers: XLA's cheapest compile settings (which tests/conftest.py makes the session's
default), and XLA's defaults back for the few programs whose run time outweighs their compile
time. Tests need correct numbers, not fast code, and they compile many shapes."""
import jax
import numpy as np

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
# XLA's own defaults. Level 0 runs some programs orders of magnitude slower (measured: the
# gradient of a Rendezvous step through coincident agents, 16 s against 0.03 s at level 1).
FULL_OPT = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}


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
    """jax.jit with XLA's default optimisation, whatever the session's XLA_FLAGS say."""
    return jax.jit(fun, compiler_options=FULL_OPT, **jit_kwargs)
