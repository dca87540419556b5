"""hepn-jax: Hierarchical Equivariant Policy Networks and on-device MAPPO for swarms, in JAX."""
import os as _os

# XLA's CPU runtime can run two LAPACK calls (e.g. the QR decompositions of orthogonal
# initialisers of actor and critic) concurrently; scipy's bundled OpenBLAS, which jaxlib uses for
# LAPACK, then deadlocks in its own thread pool (every thread in futex wait, no CPU use). One
# OpenBLAS thread removes the hang; XLA's own kernels keep using every core. This must be set
# before scipy's OpenBLAS loads, i.e. before jax runs its first computation.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"


def _import_brax_quietly():
    """brax imports mujoco, whose optional GPU back-end (warp) prints "Failed to import warp"
    to stdout when absent; the library never uses it, so that line is swallowed here, once."""
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()):
        import brax.envs  # noqa: F401


_import_brax_quietly()
