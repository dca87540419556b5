"""Test-session set-up: XLA's cheapest compile settings for every program the tests build.

Two thirds of the suite's time was XLA compiling (measured per test: 1,514 of 2,186 s), and
the tests need correct numbers, not fast code. The flags are set before any backend starts, so
they also reach the processes that tests spawn (sweep workers, the notebook's kernel, fresh
checkouts), which inherit the environment. ``HEPN_TEST_FULL_OPT=1`` keeps XLA's defaults.
"""
import os

from fastjit import FAST_COMPILE

if os.environ.get("HEPN_TEST_FULL_OPT", "0") != "1":
    _flags = " ".join(f"--{k}={str(v).lower()}" for k, v in FAST_COMPILE.items())
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flags}".strip()
