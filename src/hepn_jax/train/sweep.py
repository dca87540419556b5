"""Sweeps over seeds x any traced hyper-parameters: one vmapped program, sharded or split.

* :func:`parse_sweep` / :func:`members_of` turn ``lr=3e-4,1e-3 ent_coef=0,0.01`` into members, a
  grid (Cartesian product) or a list (zipped); the partition-coefficient sweep of the paper is
  ``partition_coef=0,0.01,...`` (:func:`sweep_members`). Every member of one sweep shares the
  static :class:`TrainConfig`, so the whole sweep is one compiled program.

* :func:`make_sweep` is ``jit(vmap(train))`` over a member axis (one compiled program trains every
  seed and coefficient); ``shard=True`` places the member axis over all devices with
  ``jax.sharding`` (on CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` makes 2).
* :func:`run_sweep` trains the grid through the :class:`Runner` (progress, metrics, evaluation,
  checkpoints) in one of three modes: ``single`` (one process, one device), ``shard`` (one
  process, the member axis sharded over the devices it sees) or ``processes`` (the grid split over
  P worker processes, each pinned to one core, results merged). ``auto`` picks the mode measured
fastest on the 2-core CPU (experiments/bench_train.py, 2 seeds, N = 10, studies paused;
experiments/results/bench_train.md): ``processes`` for every method. Measured 2026-12, against one
process with the seeds vmapped: HEPN 1.09-1.10x (two runs; sharded 1.06-1.08x), EPN 1.24x
(sharded 1.04x), HPN 1.18x (sharded 1.14x), MLP 1.11-1.15x (sharded 1.06-1.13x). An earlier measurement had
found one process fastest for HEPN (two processes 0.62x, sharded 0.61x), at edge width 32 and
before ``nets/kernels.py``, when its edge stage was memory-bound. With one member or one core:
single.

Member order: setting-major, ``member = setting_index * len(seeds) + seed_index``.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import subprocess
import sys
from hepn_jax.errors import ConfigError

MODES = ("auto", "single", "shard", "processes")


def auto_mode(method: str, members: int, cores: int) -> str:
    """The sweep mode ``auto`` resolves to (see the module docstring for the measurements; the
    same for every method)."""
    if members < 2 or cores < 2:
        return "single"
    return "processes"


SWEEP_MODES = ("grid", "list")


def parse_sweep(specs) -> dict:
    """``["lr=3e-4,1e-3", "ent_coef=0,0.01"]`` -> ``{"lr": [3e-4, 1e-3], "ent_coef": [0, 0.01]}``.

    Every name must be an :class:`HParams` field (the traced scalars one program can sweep);
    raises ``ValueError`` naming the bad item and the allowed fields.
    """
    from hepn_jax.train.config import HParams
    fields = [f.name for f in dataclasses.fields(HParams)]
    axes = {}
    for spec in specs:
        name, sep, values = str(spec).partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not values.strip():
            raise ConfigError(f"invalid config: sweep={spec!r}; allowed: NAME=V1,V2,... with NAME "
                             f"one of {', '.join(fields)}")
        if name not in fields:
            raise ConfigError(f"invalid config: sweep field {name!r}; allowed (traced "
                             f"hyper-parameters): {', '.join(fields)}")
        if name in axes:
            raise ConfigError(f"invalid config: sweep field {name!r} given twice; allowed: once")
        try:
            axes[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"invalid config: sweep={spec!r}; allowed: numbers separated by "
                             "commas") from None
    return axes


def settings(axes: dict, mode: str = "grid") -> list[dict]:
    """The hyper-parameter settings of a sweep: the Cartesian product of ``axes`` (``grid``,
    first axis slowest) or the i-th value of every axis together (``list``: equal lengths)."""
    if mode not in SWEEP_MODES:
        raise ConfigError(f"invalid config: sweep_mode={mode!r}; allowed: {' | '.join(SWEEP_MODES)}")
    names = list(axes)
    if not names:
        return [{}]
    if mode == "list":
        sizes = {len(v) for v in axes.values()}
        if len(sizes) != 1:
            raise ConfigError(f"invalid config: sweep lists of lengths "
                             f"{[len(v) for v in axes.values()]}; allowed: equal lengths in "
                             "sweep_mode=list")
        return [dict(zip(names, vals)) for vals in zip(*axes.values())]
    return [dict(zip(names, vals)) for vals in itertools.product(*axes.values())]


def members_of(seeds, axes: dict, base=None, mode: str = "grid"):
    """[(seed, HParams)] for every setting of :func:`settings` x seed, setting-major
    (``member = setting_index * len(seeds) + seed_index``); each HParams is validated."""
    from hepn_jax.train.config import HParams
    base = base or HParams()
    return [(int(s), dataclasses.replace(base, **point).validate())
            for point in settings(axes, mode) for s in seeds]


def sweep_members(seeds, coefs, base=None):
    """[(seed, HParams with partition_coef=c)] in coefficient-major order (the partition-loss
    sweep of paper Fig. 5: ``members_of(seeds, {"partition_coef": coefs})``)."""
    return members_of(seeds, {"partition_coef": [float(c) for c in coefs]}, base)


def make_sweep(config, shard: bool = False):
    """``fn(keys (M, 2), hparams {name: (M,)}) -> (states, metrics)``: vmapped ``train``, jitted."""
    import jax
    import numpy as np
    from hepn_jax.train.trainer import make_train
    fn = make_train(config).members_train
    if not shard or len(jax.devices()) < 2:
        return fn
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("members",))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members"))

    def sharded(keys, hparams):
        if keys.shape[0] % len(jax.devices()):
            raise ConfigError(f"invalid config: members={keys.shape[0]}; allowed: a multiple of "
                             f"the {len(jax.devices())} devices when sharding")
        return fn(jax.device_put(keys, spec), jax.device_put(hparams, spec))
    return sharded


def _merge(out_dir: str, parts: list[str], sizes: list[int], members):
    """Concatenate the parts' metrics/eval files with global member indices and the labels of
    the whole sweep (a part alone does not know which fields vary across all members)."""
    from hepn_jax.train.runner import MetricsWriter, member_labels, read_rows
    labels = member_labels(members)
    for name in ("metrics", "eval"):
        writer = MetricsWriter(out_dir, name)
        writer.reset()
        offset = 0
        rows = []
        for part, size in zip(parts, sizes):
            path = os.path.join(part, f"{name}.jsonl")
            if os.path.exists(path):
                rows += [{**r, **labels[r["member"] + offset]} for r in read_rows(path)]
            offset += size
        rows.sort(key=lambda r: (r["update"], r["member"]))
        writer.write(rows)


def run_sweep(config, members, out_dir: str, mode: str = "auto", processes: int = 2,
              progress: bool = True, resume: bool = False) -> dict:
    """Train ``members`` (list of (seed, HParams)) for ``config`` into ``out_dir``."""
    from hepn_jax.train.config import save_json
    if mode not in MODES:
        raise ConfigError(f"invalid config: mode={mode!r}; allowed: {' | '.join(MODES)}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if mode == "auto":
        mode = auto_mode(config.method, len(members), cores or 1)
    config.validate()
    os.makedirs(out_dir, exist_ok=True)
    if mode in ("single", "shard"):
        from hepn_jax.train.runner import Runner
        runner = Runner(config, members, out_dir, resume=resume, progress=progress,
                        shard=(mode == "shard"))
        return {**runner.run(), "mode": mode, "devices": len(__import__("jax").devices())}
    p = max(1, min(processes, len(members)))
    bounds = [round(i * len(members) / p) for i in range(p + 1)]
    groups = [members[bounds[i]:bounds[i + 1]] for i in range(p)]
    parts = [os.path.join(out_dir, f"part{i}") for i in range(p)]
    save_json(os.path.join(out_dir, "config.json"), config, [h for _, h in members],
              {"seeds": [s for s, _ in members], "mode": mode, "parts": parts})
    procs = []
    for i, (part, group) in enumerate(zip(parts, groups)):
        os.makedirs(part, exist_ok=True)
        if not resume:
            save_json(os.path.join(part, "config.json"), config, [h for _, h in group],
                      {"seeds": [s for s, _ in group]})
        cmd = [sys.executable, "-m", "hepn_jax.train.sweep", "--worker", part,
               "--core", str(i % max(cores, 1))]
        if resume:
            cmd.append("--resume")
        if progress and i == 0:
            cmd.append("--progress")
        procs.append(subprocess.Popen(cmd))
    codes = [proc.wait() for proc in procs]
    if any(codes):
        raise RuntimeError(f"sweep worker(s) failed with exit codes {codes}; see {parts}")
    _merge(out_dir, parts, [len(g) for g in groups], members)
    summaries = []
    for part in parts:
        with open(os.path.join(part, "summary.json")) as f:
            summaries.append(json.load(f))
    total_rate = sum(s["steps_per_s"] for s in summaries)
    return {**summaries[0], "members": len(members), "steps_per_s": total_rate, "mode": mode,
            "processes": p}


def _worker(part: str, core: int, resume: bool, progress: bool):
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    from hepn_jax.train.config import load_json
    from hepn_jax.train.runner import Runner
    config, hparams, payload = load_json(os.path.join(part, "config.json"))
    runner = Runner(config, list(zip(payload["seeds"], hparams)), part, resume=resume,
                    progress=progress)
    summary = runner.run()
    with open(os.path.join(part, "summary.json"), "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="internal: one sweep worker process")
    ap.add_argument("--worker", required=True)
    ap.add_argument("--core", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--progress", action="store_true")
    a = ap.parse_args()
    _worker(a.worker, a.core, a.resume, a.progress)
