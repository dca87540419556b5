"""Test helper: jit with XLA's cheapest compile settings. Tests need correct numbers, not fast
code, and the network tests compile many shapes."""
import jax
import numpy as np

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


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
