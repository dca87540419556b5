"""The persistent compilation cache of the command line: where it goes, off, bad folders, and a
second process loading (not compiling) what the first compiled, with the same result; the
processes a run starts inherit the folder."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

from hepn_jax.train import compile_cache

SCRIPT = textwrap.dedent("""
    import json, os, jax, jax.numpy as jnp, numpy as np
    from hepn_jax.train import compile_cache
    compile_cache.MIN_COMPILE_S = 0.0            # store even this small program
    folder = compile_cache.enable()
    events = []
    jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
    out = jax.jit(lambda x: jnp.sin(x) @ x.T + 3.0)(jnp.arange(12.0).reshape(3, 4))
    print(json.dumps({"folder": folder, "out": np.asarray(out).tolist(),
                      "inherited": os.environ.get("JAX_COMPILATION_CACHE_DIR"),
                      "hits": events.count("/jax/compilation_cache/cache_hits")}))
""")


def _run(tmp_path, **env):
    base = {k: v for k, v in os.environ.items()
            if k not in ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV, "XDG_CACHE_HOME")}
    done = subprocess.run([sys.executable, "-c", SCRIPT], env={**base, **env}, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_first_ones_program(tmp_path):
    folder = str(tmp_path / "cache")
    first = _run(tmp_path, HEPN_XLA_CACHE=folder)
    assert first["folder"] == first["inherited"] == folder and first["hits"] == 0
    assert any(name.endswith("-cache") for name in os.listdir(folder))
    second = _run(tmp_path, HEPN_XLA_CACHE=folder)
    assert second["hits"] >= 1 and second["out"] == first["out"]     # (arange, reshape too)


def test_default_folder_off_given_folder_kept_bad_folder_named(tmp_path, monkeypatch):
    import jax
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.folder_for("") == str(tmp_path / "xdg" / "hepn-jax" / "xla")
    assert os.path.isdir(tmp_path / "xdg" / "hepn-jax" / "xla")
    assert all(compile_cache.folder_for(v) is None for v in ("off", "0", "None", " false"))
    given = jax.config.jax_compilation_cache_dir        # the test session's own (conftest)
    assert given and compile_cache.enable() == given
    assert compile_cache.enable("off") is None and jax.config.jax_compilation_cache_dir == given
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=compile_cache.ENV):
        compile_cache.enable(str(tmp_path / "file" / "sub"))
    assert jax.config.jax_compilation_cache_dir == given
    # the default folder unwritable: a warning, and no cache rather than no training
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))
    with pytest.warns(UserWarning, match=compile_cache.ENV):
        assert compile_cache.folder_for("") is None
