"""JAX's persistent compilation cache for the command line and the experiment scripts.

A HEPN run compiles three programs (init, the update chunk, evaluation) in about 46 s on 2 CPU
cores (Pursuit, N = 10, 2026-12), and every new process compiled them again: a ``resume``, an
``eval``, an ``export``, the next ``make train`` of the same config, each parked study run. With
the cache, a process that builds a program an earlier one compiled loads the executable instead
(same binary, so the same bits).

``enable()`` is called by ``hepn-train``, ``experiments/reproduce.py`` and the quickstart
notebook; the library itself never changes JAX's configuration on import. Where it goes:

* ``HEPN_XLA_CACHE=<folder>``: that folder; ``HEPN_XLA_CACHE=off`` (or 0, none, false): no cache;
* unset: ``$XDG_CACHE_HOME/hepn-jax/xla`` (``~/.cache/hepn-jax/xla``);
* a cache folder already given to JAX (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept.

The processes it starts (a pinned-process sweep's workers) inherit the setting.

Programs under ``MIN_COMPILE_S`` to compile are not stored; the folder is kept under
``MAX_BYTES``, least recently used entries evicted first (JAX's own LRU cache).
"""
from __future__ import annotations

import os
import warnings
from hepn_jax.errors import ConfigError

ENV = "HEPN_XLA_CACHE"
OFF = ("off", "0", "none", "false", "no")
MIN_COMPILE_S = 1.0
MAX_BYTES = 2 * 1024 ** 3


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "hepn-jax", "xla")


def folder_for(value: str) -> str | None:
    """The folder that a ``HEPN_XLA_CACHE`` value means, created; None for off. A folder that
    cannot be created is an error when named, a warning (and no cache, not no training) when it
    is the default one (``value`` empty)."""
    if value.strip().lower() in OFF:
        return None
    folder = os.path.abspath(os.path.expanduser(value or default_dir()))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        if not value:
            warnings.warn(f"no compilation cache: cannot create {folder} ({e}); set {ENV}", stacklevel=2)
            return None
        raise ConfigError(f"invalid {ENV}={value!r}: cannot create the folder ({e}); allowed: a "
                         f"writable folder, or one of {', '.join(OFF)}") from e
    return folder


def enable(path: str | None = None) -> str | None:
    """Turn the cache on in ``path`` (else as the module docstring says); returns its folder, or
    None when it is off. Call before the first compile."""
    import jax
    given = jax.config.jax_compilation_cache_dir
    if path is None and given:
        return given
    folder = folder_for(path if path is not None else os.environ.get(ENV, ""))
    if folder is None:
        return None
    # jax.config for this process (jax may have read its environment already), the environment
    # for the processes it starts (the workers of a pinned-process sweep)
    for name, setting in (("jax_compilation_cache_dir", folder),
                          ("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S),
                          ("jax_compilation_cache_max_size", MAX_BYTES)):
        jax.config.update(name, setting)
        os.environ[name.upper()] = str(setting)
    return folder
