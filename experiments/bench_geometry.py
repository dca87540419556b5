"""What each speed trick of ``envs/geometry.py`` buys on the env benchmark's workload.

Each trick is timed against its plain-``jnp`` replacement inside the whole env step: the jitted
``lax.scan`` of ``TrainingWrapper.step`` (observation and auto-reset included, as in
``bench_envs.py``) at N = 10 for every task, compile time excluded. A variant is built by
monkeypatching the geometry functions (and ``base.materialize``) before tracing, then
restoring them; every function is patched in every variant, with this file's own copies of the
tricked and the plain forms, so the numbers do not depend on which forms ``geometry.py`` holds
today. The tricks (name: trick / plain replacement):

* ``sum_sq``: the squared norm over a short last axis as explicit slice sums / ``jnp.sum(v * v)``
  (through ``safe_norm``: every distance, speed and norm of the step);
* ``total``: sums as a dot with a vector of ones / ``jnp.sum``;
* ``materialize``: the action behind an identity divide that XLA will not duplicate / the action;
* ``rank_search``: the k-nearest table by comparison ranks / ``lax.top_k``; within it
  ``rank_lanes``: the comparisons' minor axis padded with +inf keys to a multiple of 8 / not
  padded, and ``rank_middle_axis``: the two rank reductions over the middle axis (N <= 20) / over
  the minor axis;
* ``neighbour_key``: the search key straight from the distances / from the float adjacency, as
  ``nearest_neighbours`` builds it;
* ``components``: the integrator and arena boundary on per-axis component arrays (``_split``,
  ``_sq``, ``_boundary_components``) / on (..., n) arrays: per sub-step ``clip_speed``,
  ``x + v dt`` and ``apply_boundary``;
* ``rsqrt_cap``: speed/action capping and the disk normal via ``rsqrt`` / ``min(1, cap / |v|)``
  and ``p / |p|``. Both forms keep the wall fix (no ``where``-guarded argument, see
  ``geometry._cap_scale``).

Since the commit after f55f4c1 the tasks call ``jnp.sum`` and take the action as it comes, so
``total`` and ``materialize`` only change the step on earlier commits (measured there).

Variants: ``tricks`` (all tricks), ``-NAME`` (all tricks but NAME, which is plain), ``plain`` (no
trick) and, with ``--kept``, ``kept`` (only the named tricks). The variants of one task are
compiled first and then timed in interleaved rounds (the order rotates every round); a trick's
speed-up is, per round, the time of the variant without it over the time of ``tricks`` (and
``plain`` / ``tricks`` for all at once, ``plain`` / ``kept`` for the kept set): the median and
range over rounds are reported. The first step's reward of every variant is compared with
``tricks`` (same state and actions: they may differ by float rounding only).

Usage: python experiments/bench_geometry.py [--envs 2048] [--steps 100] [--rounds 7]
       [--tasks rendezvous,pursuit,collection] [--variants tricks,-total,plain] [--kept a,b]
(adds its table at the top of experiments/results/bench_geometry.md, earlier runs kept below)
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax import envs
from hepn_jax.envs import base
from hepn_jax.envs import geometry as geo
from machine import cpu_model

import bench_envs

TRICKS = ("sum_sq", "total", "materialize", "rank_search", "rank_lanes", "rank_middle_axis",
          "neighbour_key", "components", "rsqrt_cap")
N_AGENTS = 10
EPS = 1e-12
PATCHED = ("sum_sq", "safe_norm", "total", "materialize", "_cap_scale", "squash_action",
           "clip_speed", "apply_boundary", "integrate", "neighbour_key", "_table_from_key",
           "nearest_neighbours", "neighbour_table")


def geometry(plain: frozenset[str]) -> dict:
    """The patched geometry functions: each trick in ``plain`` in its plain-jnp form."""
    trick = {t: t not in plain for t in TRICKS}

    def sum_sq(v, axis=-1, keepdims=False):
        if trick["sum_sq"] and axis in (-1, v.ndim - 1) and v.shape[-1] <= 4:
            sq = v[..., 0] * v[..., 0]
            for i in range(1, v.shape[-1]):
                sq = sq + v[..., i] * v[..., i]
            return sq[..., None] if keepdims else sq
        return jnp.sum(v * v, axis=axis, keepdims=keepdims)

    def safe_norm(v, axis=-1, keepdims=False):
        sq = sum_sq(v, axis=axis, keepdims=keepdims)
        return jnp.where(sq > EPS, jnp.sqrt(jnp.maximum(sq, EPS)), 0.0)

    def total(x, axis=None):
        if not trick["total"]:
            return jnp.sum(x, axis=axis)
        axes = tuple(range(x.ndim)) if axis is None else (axis,) if isinstance(axis, int) \
            else axis
        axes = tuple(sorted(a % x.ndim for a in axes))
        keep = [a for a in range(x.ndim) if a not in axes]
        size = math.prod(x.shape[a] for a in axes)
        rows = jnp.transpose(x, keep + list(axes)).reshape([x.shape[a] for a in keep] + [size])
        return jnp.dot(rows, jnp.ones((size,), x.dtype), precision=jax.lax.Precision.HIGHEST)

    def materialize(x):
        if not trick["materialize"]:
            return x
        return x / jnp.where(jnp.isnan(x), 2.0, 1.0).astype(x.dtype)

    def scale_from_sq(sq, cap):        # min(1, cap / |v|) from |v|^2, unguarded (wall fix)
        if trick["rsqrt_cap"]:
            return jnp.where(sq > cap * cap, cap * jax.lax.rsqrt(jnp.maximum(sq, EPS)), 1.0)
        return jnp.minimum(1.0, cap / jnp.sqrt(jnp.maximum(sq, EPS)))

    def unit(p, sq):                    # p / |p| (a list of components or an array), unguarded
        if trick["rsqrt_cap"]:
            inv = jax.lax.rsqrt(jnp.maximum(sq, EPS))
            return [pi * inv for pi in p] if isinstance(p, list) else p * inv
        r = jnp.sqrt(jnp.maximum(sq, EPS))
        return [pi / r for pi in p] if isinstance(p, list) else p / r

    def _cap_scale(v, cap):
        return scale_from_sq(sum_sq(v, keepdims=True), cap)

    def squash_action(u):
        return u * _cap_scale(u, 1.0)

    def clip_speed(v, max_speed):
        return v * _cap_scale(v, max_speed)

    def _sq(c):
        out = c[0] * c[0]
        for ci in c[1:]:
            out = out + ci * ci
        return out

    def boundary_components(p, v, arena, size):
        if arena == "disk":
            sq = _sq(p)
            outside = sq > size * size
            normal = unit(p, sq)
            p = [jnp.where(outside, ni * size, pi) for ni, pi in zip(normal, p)]
            v_out = sum(vi * ni for vi, ni in zip(v, normal))
            hit = outside & (v_out > 0)
            v = [jnp.where(hit, vi - v_out * ni, vi) for vi, ni in zip(v, normal)]
            return p, v
        half = size
        if arena == "square":
            v = [jnp.where(((pi > half) & (vi > 0)) | ((pi < -half) & (vi < 0)), 0.0, vi)
                 for pi, vi in zip(p, v)]
            return [jnp.clip(pi, -half, half) for pi in p], v
        return [jnp.mod(pi + half, 2.0 * half) - half for pi in p], v

    def boundary_arrays(pos, vel, arena, size):
        if arena == "disk":
            sq = sum_sq(pos, keepdims=True)
            outside = sq > size * size
            normal = unit(pos, sq)
            pos = jnp.where(outside, normal * size, pos)
            v_out = jnp.sum(vel * normal, axis=-1, keepdims=True)
            vel = jnp.where(outside & (v_out > 0), vel - v_out * normal, vel)
            return pos, vel
        if arena == "square":
            vel = jnp.where(((pos > size) & (vel > 0)) | ((pos < -size) & (vel < 0)), 0.0, vel)
            return jnp.clip(pos, -size, size), vel
        return jnp.mod(pos + size, 2.0 * size) - size, vel

    def split(v):
        return [v[..., i] for i in range(v.shape[-1])]

    def apply_boundary(pos, vel, arena, size):
        if not trick["components"]:
            return boundary_arrays(pos, vel, arena, size)
        p, v = boundary_components(split(pos), split(vel), arena, size)
        return jnp.stack(p, axis=-1), jnp.stack(v, axis=-1)

    def integrate(pos, vel, action, *, arena, size, dt, substeps, damping, accel, max_speed):
        clip_each = accel * dt > damping * max_speed     # later clips provably inactive if not
        if not trick["components"]:
            u = squash_action(action)
            for sub in range(substeps):
                vel = (1.0 - damping) * vel + (accel * dt) * u
                if clip_each or sub == 0:
                    vel = clip_speed(vel, max_speed)
                pos, vel = boundary_arrays(pos + vel * dt, vel, arena, size)
            return pos, vel
        u = split(squash_action(action))
        p, v = split(pos), split(vel)
        for sub in range(substeps):
            v = [(1.0 - damping) * vi + (accel * dt) * ui for vi, ui in zip(v, u)]
            if clip_each or sub == 0:
                scale = scale_from_sq(_sq(v), max_speed)
                v = [vi * scale for vi in v]
            p = [pi + vi * dt for pi, vi in zip(p, v)]
            p, v = boundary_components(p, v, arena, size)
        return jnp.stack(p, axis=-1), jnp.stack(v, axis=-1)

    def neighbour_key(dist, radius, fully_connected=False):
        off_diag = ~jnp.eye(dist.shape[0], dtype=bool)
        edge = off_diag if fully_connected else (dist < radius) & off_diag
        return jnp.where(edge, dist, jnp.inf)

    def rank_search(key, k):            # geometry._rank_search at the measured commit
        n = key.shape[-1]
        width = -(-n // 8) * 8 if trick["rank_lanes"] else n
        order = jnp.arange(n, dtype=jnp.int32)
        wide = jnp.arange(width, dtype=jnp.int32)
        slots = jnp.arange(k, dtype=jnp.int32)
        padded = jnp.pad(key, ((0, 0), (0, width - n)), constant_values=jnp.inf)
        if trick["rank_middle_axis"] and n <= 20:
            kl, kj = key[:, :, None], padded[:, None, :]
            before = (kl < kj) | ((kl == kj) & (order[None, :, None] < wide[None, None, :]))
            rank = jnp.sum(before.astype(jnp.int32), axis=1)[:, :n]
            hit = rank[:, :, None] == slots[None, None, :]
            return jnp.sum(jnp.where(hit, order[None, :, None], 0), axis=1)
        kj, kl = key[:, :, None], padded[:, None, :]
        before = (kl < kj) | ((kl == kj) & (wide[None, None, :] < order[None, :, None]))
        rank = jnp.sum(before.astype(jnp.int32), axis=-1)
        hit = rank[:, None, :] == slots[None, :, None]
        return jnp.sum(jnp.where(hit, order, 0), axis=-1)

    def table_from_key(diff, key, k, search="auto"):
        n = key.shape[0]
        if k == 0:
            return (jnp.zeros((n, 0), jnp.int32),
                    jnp.zeros((n, 0) + diff.shape[-1:], diff.dtype), jnp.zeros((n, 0), key.dtype))
        if trick["rank_search"] and search != "top_k" and n <= 32:
            idx = rank_search(key, k)
            valid = jnp.isfinite(jnp.take_along_axis(key, idx, axis=1,
                                                     mode="promise_in_bounds"))
        else:
            neg, idx = jax.lax.top_k(-key, k)
            valid = jnp.isfinite(neg)
        rel = jnp.take_along_axis(diff, idx[:, :, None], axis=1,
                                  mode="promise_in_bounds") * valid[..., None]
        return idx, rel, valid.astype(key.dtype)

    def nearest_neighbours(diff, dist, adj, k, search="auto"):
        key = jnp.where((adj > 0) & ~jnp.eye(dist.shape[0], dtype=bool), dist, jnp.inf)
        return table_from_key(diff, key, k, search)

    def neighbour_table(pos, vel, *, arena, size, comm_radius, comm_global, k, search="auto"):
        diff, dist = geo.pairwise(pos, arena, size)
        adj = geo.comm_graph(dist, comm_radius, comm_global)
        if trick["neighbour_key"]:
            idx, rel_pos, valid = table_from_key(
                diff, neighbour_key(dist, comm_radius, comm_global), k, search)
        else:
            idx, rel_pos, valid = nearest_neighbours(diff, dist, adj, k, search)
        rel_vel = (vel.at[idx].get(mode="promise_in_bounds") - vel[:, None, :]) * valid[..., None]
        return dist, adj, rel_pos, rel_vel, valid

    return {"sum_sq": sum_sq, "safe_norm": safe_norm, "total": total,
            "materialize": materialize, "_cap_scale": _cap_scale,
            "squash_action": squash_action, "clip_speed": clip_speed,
            "apply_boundary": apply_boundary, "integrate": integrate,
            "neighbour_key": neighbour_key, "_table_from_key": table_from_key,
            "nearest_neighbours": nearest_neighbours, "neighbour_table": neighbour_table}


@contextlib.contextmanager
def patched(plain: frozenset[str]):
    """Geometry (and base.materialize) with the given tricks plain, restored on exit."""
    missing = object()
    saved = {name: getattr(geo, name, missing) for name in PATCHED}
    saved_base = getattr(base, "materialize", missing)
    fns = geometry(plain)
    for name in PATCHED:
        setattr(geo, name, fns[name])
    base.materialize = fns["materialize"]
    try:
        yield
    finally:
        for name, fn in saved.items():
            if fn is missing:
                delattr(geo, name)
            else:
                setattr(geo, name, fn)
        if saved_base is missing:
            del base.materialize
        else:
            base.materialize = saved_base


def compiled_scan(task: str, n_envs: int, steps: int, plain: frozenset[str]):
    """(compile seconds, first rewards, run()) of bench_envs' scan, traced under the variant's
    geometry."""
    with patched(plain):
        return bench_envs.compiled_scan(task, N_AGENTS, n_envs, steps)


def variant_sets(names: list[str], kept: frozenset[str]) -> dict[str, frozenset[str]]:
    """variant name -> the set of tricks it runs plain."""
    everything = frozenset(TRICKS)
    out = {}
    for name in names:
        if name == "tricks":
            out[name] = frozenset()
        elif name == "plain":
            out[name] = everything
        elif name == "kept":
            out[name] = everything - kept
        elif name.startswith("-") and name[1:] in TRICKS:
            out[name] = frozenset({name[1:]})
        else:
            raise SystemExit(f"unknown variant {name!r}; allowed: tricks | plain | kept | "
                             + " | ".join("-" + t for t in TRICKS))
    return out


def bench_task(task, variants, n_envs, steps, rounds):
    runs, first, compile_s = {}, {}, {}
    for name, plain in variants.items():
        compile_s[name], first[name], runs[name] = compiled_scan(task, n_envs, steps, plain)
        print(f"  {task}: compiled {name} in {compile_s[name]:.1f} s", flush=True)
    names = list(runs)
    took = {name: [] for name in names}
    for r in range(rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for name in order:
            t0 = time.perf_counter()
            runs[name]()
            took[name].append(time.perf_counter() - t0)
        print(f"  {task}: round {r + 1}: "
              + ", ".join(f"{n} {took[n][-1]:.3f}" for n in names), flush=True)
    ref = first.get("tricks", first[names[0]])
    diff = {n: float(np.max(np.abs(first[n] - ref))) for n in names}
    return took, diff, compile_s


def ratio_rows(task, took):
    """Speed-up rows: per round, the slower variant's time over the faster's."""
    rows = []

    def row(label, slow, fast):
        r = sorted(a / b for a, b in zip(took[slow], took[fast]))
        rows.append(f"| {task} | {label} | {r[len(r) // 2]:.2f}x | {r[0]:.2f}-{r[-1]:.2f}x |")

    if "tricks" in took:
        for name in took:
            if name.startswith("-"):
                row(f"`{name[1:]}`", name, "tricks")
        if "plain" in took:
            row("all tricks at once", "plain", "tricks")
    if "plain" in took and "kept" in took:
        row("the kept tricks at once", "plain", "kept")
    if "kept" in took and "tricks" in took:
        row("all tricks against the kept ones", "kept", "tricks")
    return rows


def variant_rows(task, took, n_envs, steps, diff, compile_s):
    return [f"| {task} | `{name}` | {steps * n_envs / float(np.median(t)):,.0f} | "
            f"{diff[name]:.1e} | {compile_s[name]:.0f} |" for name, t in took.items()]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=2048)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--tasks", default=",".join(envs.TASKS))
    parser.add_argument("--variants", default=",".join(["tricks"] + ["-" + t for t in TRICKS]
                                                       + ["plain"]))
    parser.add_argument("--kept", default="", help="comma-separated tricks of variant 'kept'")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"
                                             / "bench_geometry.md"))
    args = parser.parse_args()
    kept = frozenset(t for t in args.kept.split(",") if t)
    if kept - set(TRICKS):
        raise SystemExit(f"unknown trick(s) {sorted(kept - set(TRICKS))}; allowed: {TRICKS}")
    variants = variant_sets([v for v in args.variants.split(",") if v], kept)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = "unknown"
    rows, vrows = [], []
    for task in args.tasks.split(","):
        took, diff, compile_s = bench_task(task, variants, args.envs, args.steps, args.rounds)
        rows += ratio_rows(task, took)
        vrows += variant_rows(task, took, args.envs, args.steps, diff, compile_s)
        print("\n".join(rows + vrows), flush=True)
    kept_line = f"; kept = {{{', '.join(sorted(kept))}}}" if "kept" in variants else ""
    header = [
        f"Geometry tricks on the env step ({cpu_model()}, {os.cpu_count()} CPU cores, "
        f"jax {jax.__version__} on {jax.default_backend()}, commit {commit}; N = {N_AGENTS}, "
        f"{args.envs} envs x {args.steps} scanned TrainingWrapper steps, compile excluded; "
        f"{args.rounds} interleaved rounds; load average {os.getloadavg()[0]:.1f} at the end"
        f"{kept_line}). Speed-up of a trick: median and range over rounds of the time without "
        "it over the time with it (all other tricks on).",
        "",
        "| task | trick | speed-up | range |",
        "|---|---|---|---|",
    ] + rows + [
        "",
        "Variants: median env-steps/s; reward diff = max |first step's reward - `tricks`'| "
        "(same state and actions).",
        "",
        "| task | variant | env-steps/s | reward diff | compile s |",
        "|---|---|---|---|---|",
    ] + vrows
    table = "\n".join(header) + "\n"
    print("\n" + table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    earlier = out.read_text() if out.exists() else ""
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out.write_text(f"# Run of {stamp}\n\n{table}" + (f"\n{earlier}" if earlier else ""))


if __name__ == "__main__":
    main()
