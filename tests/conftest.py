"""Test-session set-up: XLA's cheapest compile settings, and one compilation cache per session.

Two thirds of the suite's time was XLA compiling (measured per test: 1,514 of 2,186 s), and
the tests need correct numbers, not fast code. Both settings go through the environment before
any backend starts, so they also reach the processes that tests spawn (the xdist workers, sweep
workers, the notebook's kernel, fresh checkouts), which inherit it:

- XLA_FLAGS with ``FAST_COMPILE`` (``fastjit.optimized_jit`` compiles a program whose run time
  outweighs its compile with ``fastjit.RUN_OPT``). ``HEPN_TEST_FULL_OPT=1`` keeps the defaults.
- JAX's persistent compilation cache in a temporary folder that the session's processes share
  and that the first process removes at the end: a program compiled once (say, the training
  step that a fresh checkout resumes) is loaded, not compiled again, by the next process that
  builds it. ``HEPN_TEST_XLA_CACHE`` names another folder (kept).
"""
import os
import shutil
import tempfile

from fastjit import FAST_COMPILE, XLA_DEFAULTS, xla_flags

if not XLA_DEFAULTS:
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {xla_flags(FAST_COMPILE)}".strip()

_OWN_CACHE = "HEPN_TEST_XLA_CACHE" not in os.environ
if _OWN_CACHE:
    os.environ["HEPN_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="hepn-test-xla-cache-")
from hepn_jax.train import compile_cache  # noqa: E402  (after XLA_FLAGS: it imports the library)

# The library's own switch: jax.config for this process, the environment for the processes the
# session spawns; programs under 1 s to compile are skipped.
compile_cache.enable(os.environ["HEPN_TEST_XLA_CACHE"])


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["HEPN_TEST_XLA_CACHE"], ignore_errors=True)
