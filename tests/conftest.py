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

import jax

from fastjit import FAST_COMPILE, XLA_DEFAULTS, xla_flags

if not XLA_DEFAULTS:
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {xla_flags(FAST_COMPILE)}".strip()

_OWN_CACHE = "HEPN_TEST_XLA_CACHE" not in os.environ
if _OWN_CACHE:
    os.environ["HEPN_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="hepn-test-xla-cache-")
# Through the environment for the processes the session spawns, and through jax.config for this
# one (jax may already have read its environment). Programs under 1 s to compile are skipped.
_CACHE = {"jax_compilation_cache_dir": os.environ["HEPN_TEST_XLA_CACHE"],
          "jax_persistent_cache_min_compile_time_secs": 1.0}
for _name, _value in _CACHE.items():
    os.environ[_name.upper()] = str(_value)
    jax.config.update(_name, _value)


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["HEPN_TEST_XLA_CACHE"], ignore_errors=True)
