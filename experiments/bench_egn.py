"""EGN forms and the speed tricks of the nets, timed on the WHOLE MAPPO training update.

    .venv/bin/python experiments/bench_egn.py [--task pursuit] [--repeats 9] [--only hepn mlp esp]

One jitted update (rollout + GAE + epochs; ``TrainConfig`` defaults: N = 10, 64 envs x 50 steps,
5 epochs x 4 minibatches) per variant, all compiled in this one process, then timed interleaved
(A, B, C, ..., A, B, C, ...) ``--repeats`` times; prints the median seconds per update and each
variant's speed against its method's first row (median and range of the per-round ratios), as
the markdown table in docs/benchmarks.md.

Variants that are no longer in the package are rebuilt from git as of commit ``LEGACY_COMMIT``:
the folded EGN layer with ``nets/kernels.py`` (hand-written derivatives of tanh and of the
distance term), and the MLP core with ``fast_backward=True`` (``nets/layernorm.py``, a
hand-written LayerNorm VJP, with the MLP under ``jax.checkpoint(everything_saveable)``). They are
swapped in while a variant is traced and compiled, and put back afterwards.
"""
from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import subprocess
import sys
import time
import types

LEGACY_COMMIT = "e7f694e"          # last commit with nets/kernels.py and the folded-only EGN


def _ready(tree):
    import jax
    for leaf in jax.tree.leaves(tree):
        leaf.block_until_ready()
    return tree


def _git_module(name: str, path: str, replace: dict | None = None) -> types.ModuleType:
    src = subprocess.run(["git", "show", f"{LEGACY_COMMIT}:{path}"], check=True,
                         capture_output=True, text=True).stdout
    for old, new in (replace or {}).items():
        src = src.replace(old, new)
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    exec(compile(src, f"{LEGACY_COMMIT}:{path}", "exec"), mod.__dict__)
    return mod


def legacy_egn(with_kernels: bool) -> types.ModuleType:
    """The EGN module of LEGACY_COMMIT; without kernels, its tanh and edge_linear are jnp's."""
    import jax.numpy as jnp
    kernels = _git_module("legacy_kernels", "src/hepn_jax/nets/kernels.py")
    if not with_kernels:
        kernels = types.SimpleNamespace(
            tanh=jnp.tanh, edge_linear=lambda d, w: jnp.einsum("ijm,me->ije", d, w))
    name = "legacy_egn_kernels" if with_kernels else "legacy_egn_plain_ops"
    mod = _git_module(name, "src/hepn_jax/nets/egn.py",
                      {"from hepn_jax.nets import kernels": ""})
    mod.kernels = kernels
    return mod


@contextlib.contextmanager
def patched(pairs):
    """Set ``obj.attr = value`` for each (obj, attr, value) for the duration of the block."""
    saved = [(obj, attr, getattr(obj, attr)) for obj, attr, _ in pairs]
    try:
        for obj, attr, value in pairs:
            setattr(obj, attr, value)
        yield
    finally:
        for obj, attr, value in saved:
            setattr(obj, attr, value)


def legacy_core():
    """``nets.mlp.core`` as of LEGACY_COMMIT, ``fast_backward=True``: the hand-written LayerNorm
    VJP (``nets/layernorm.py``) and the MLP under ``jax.checkpoint(everything_saveable)``."""
    _git_module("legacy_layernorm", "src/hepn_jax/nets/layernorm.py")
    old = _git_module("legacy_mlp", "src/hepn_jax/nets/mlp.py",
                      {"from hepn_jax.nets.layernorm import LayerNorm":
                       "from legacy_layernorm import LayerNorm"})
    return old.core


def variants(only):
    """(method, label, net, patches) for every row of the table; each method's first row is
    the package as it is."""
    from hepn_jax.nets import critic, hepn, mlp
    rows = []
    if "hepn" in only:
        old = legacy_egn(with_kernels=True)
        rows += [
            ("hepn", "EGN plain form (default)", {}, []),
            ("hepn", "EGN folded form (egn_form='folded')", {"egn_form": "folded"}, []),
            ("hepn", f"EGN folded form + nets/kernels.py (as of {LEGACY_COMMIT})", {},
             [(hepn, "EGNLayer", old.EGNLayer), (hepn, "ACTIVATIONS", old.ACTIVATIONS)]),
            ("hepn", "EGN plain form, remat_edges=False", {"remat_edges": False}, []),
            ("hepn", "EGN folded form, remat_edges=False",
             {"egn_form": "folded", "remat_edges": False}, []),
        ]
    for method in ("mlp", "esp"):
        if method in only:
            fast = legacy_core()
            rows += [(method, "flax LayerNorm, plain autodiff (default)", {}, []),
                     (method, f"fast_backward=True as of {LEGACY_COMMIT} (actor and critic)", {},
                      [(mlp, "MLPCore", fast), (critic, "MLPCore", fast)])]
    return rows


def main():
    import jax
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.trainer import make_train
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="pursuit")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--only", nargs="+", default=["hepn", "mlp", "esp"])
    a = ap.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
          f"jax {jax.__version__}, {jax.devices()[0].device_kind}, commit {commit}, "
          f"task {a.task}", flush=True)
    runs = []
    for method, label, net, patches in variants(a.only):
        cfg = TrainConfig(task=a.task, method=method, net=net, chunk_updates=1,
                          total_steps=10 ** 9)
        hp = HParams().as_arrays()
        with patched(patches):
            tr = make_train(cfg)
            state = _ready(jax.jit(tr.init)(jax.random.PRNGKey(0), hp))
            t0 = time.perf_counter()
            fn = jax.jit(tr.update_chunk).lower(state, hp).compile()
            compile_s = time.perf_counter() - t0
        state = _ready(fn(state, hp))[0]                      # warm-up
        runs.append({"method": method, "label": label, "fn": fn, "state": state, "hp": hp,
                     "times": [], "compile": compile_s, "steps": cfg.batch_steps})
        print(f"compiled {method}: {label} ({compile_s:.0f} s)", file=sys.stderr, flush=True)
    for r in range(a.repeats):
        for run in runs:
            t0 = time.perf_counter()
            run["state"] = _ready(run["fn"](run["state"], run["hp"]))[0]
            run["times"].append(time.perf_counter() - t0)
        print(f"round {r + 1}: " + " ".join(f"{x['times'][-1]:.2f}" for x in runs),
              file=sys.stderr, flush=True)
    print("| method | variant | s / update (median) | env-steps/s | speed vs first row: median "
          "(range over rounds) | compile s |")
    print("|---|---|---|---|---|---|")
    base = {}
    for run in runs:
        ref = base.setdefault(run["method"], run)
        med = statistics.median(run["times"])
        ratios = [b / t for b, t in zip(ref["times"], run["times"])]
        print(f"| {run['method']} | {run['label']} | {med:.2f} | {run['steps'] / med:,.0f} | "
              f"{statistics.median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f}) | "
              f"{run['compile']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
