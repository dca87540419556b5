"""Train the runs of the plan through the library's Runner: skip finished, resume interrupted.

* finished (``summary.json`` says the budget is reached): skipped;
* interrupted (a checkpoint exists): re-opened with ``open_run`` and continued exactly from it;
* otherwise started afresh (metric rows of an earlier attempt without a checkpoint are removed).

Checkpoints live on the machine only (``checkpoints/`` is git-ignored). :func:`park` copies the
latest checkpoint of an unfinished run to ``parked/<step>/``, which git keeps; :func:`train`
restores ``checkpoints/`` from it in a fresh checkout (the restore verifies every leaf's checksum
and drops the metric rows written after that step), and a finished run deletes its parked copy.
A run that raises is marked ``failed.json`` (delete it to retry) and the queue goes on. Each
training process adds one entry (updates, wall seconds, device, commit) to the run's
``timing.json``; each member's final actor is exported to ``actors/seed<s>[-beta<c>]/``.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import time

PARKED = "parked"
FAILED = "failed.json"
STALE = ("metrics.csv", "metrics.jsonl", "eval.csv", "eval.jsonl", "timing.json", "summary.json")


def log(path: str | None, msg: str) -> None:
    line = f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC  {msg}"
    print(line, flush=True)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")


def _read(path: str, default=None):
    if not os.path.exists(path):
        return default
    with open(path) as f:
        return json.load(f)


def _latest(folder: str) -> int | None:
    if not os.path.isdir(folder):
        return None
    from hepn_jax.train import checkpoint as ckpt
    return ckpt.latest_step(folder)


def last_logged_steps(run_dir: str) -> int:
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        return max((int(float(r["env_steps"])) for r in csv.DictReader(f)), default=0)


def status(spec, root: str) -> dict:
    """{'state': 'done' | 'partial' | 'new' | 'failed', 'env_steps': int, 'target': int}."""
    d = spec.directory(root)
    target = spec.config().num_updates * spec.config().batch_steps
    summary = _read(os.path.join(d, "summary.json"), {})
    if summary.get("env_steps", 0) >= target:
        return {"state": "done", "env_steps": summary["env_steps"], "target": target}
    steps = last_logged_steps(d)
    failed = _read(os.path.join(d, FAILED))
    if failed is not None:
        return {"state": "failed", "env_steps": steps, "target": target,
                "reason": failed.get("reason", "")}
    if any(_latest(os.path.join(d, f)) is not None for f in ("checkpoints", PARKED)):
        return {"state": "partial", "env_steps": steps, "target": target}
    return {"state": "new", "env_steps": 0, "target": target}


def _copy_step(src: str, step: int, dst: str) -> None:
    """Make ``dst`` hold exactly step ``step`` of ``src`` (copied beside it, then renamed)."""
    tmp = dst + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(os.path.join(src, str(step)), os.path.join(tmp, str(step)))
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def park(run_dir: str) -> int | None:
    """Copy an unfinished run's latest checkpoint to ``parked/``; returns its step (None: nothing
    to park). A finished run's parked copy is deleted."""
    if os.path.exists(os.path.join(run_dir, "summary.json")):
        shutil.rmtree(os.path.join(run_dir, PARKED), ignore_errors=True)
        return None
    step = _latest(os.path.join(run_dir, "checkpoints"))
    if step is not None and _latest(os.path.join(run_dir, PARKED)) != step:
        _copy_step(os.path.join(run_dir, "checkpoints"), step, os.path.join(run_dir, PARKED))
    return step


def park_all(root: str) -> dict[str, int]:
    """:func:`park` every run folder under ``root/runs``; {run id: parked step}."""
    runs = os.path.join(root, "runs")
    names = sorted(os.listdir(runs)) if os.path.isdir(runs) else []
    steps = {name: park(os.path.join(runs, name)) for name in names}
    return {name: step for name, step in steps.items() if step is not None}


def unpark(run_dir: str) -> int | None:
    """Restore ``checkpoints/`` from ``parked/`` when the run has no checkpoint of its own."""
    if _latest(os.path.join(run_dir, "checkpoints")) is not None:
        return None
    step = _latest(os.path.join(run_dir, PARKED))
    if step is not None:
        _copy_step(os.path.join(run_dir, PARKED), step, os.path.join(run_dir, "checkpoints"))
    return step


def wall_seconds(run_dir: str) -> float:
    return float(sum(s["wall_s"] for s in _read(os.path.join(run_dir, "timing.json"),
                                                 {"sessions": []})["sessions"]))


def _record(run_dir: str, index: int | None, entry: dict) -> int:
    """Write (or overwrite) entry ``index`` of timing.json atomically; returns its index. Called
    after every block, so a killed process still leaves its wall time."""
    path = os.path.join(run_dir, "timing.json")
    timing = _read(path, {"sessions": []})
    if index is None:
        timing["sessions"].append(entry)
        index = len(timing["sessions"]) - 1
    timing["sessions"][index] = entry
    with open(path + ".tmp", "w") as f:
        json.dump(timing, f, indent=2)
    os.replace(path + ".tmp", path)
    return index


def _provenance() -> dict:
    import platform

    import jax
    d = jax.devices()[0]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=os.path.dirname(__file__),
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"device": f"{d.platform}:{d.device_kind} on {platform.node()}", "commit": commit}


def member_name(seed: int, coef: float | None = None) -> str:
    return f"seed{seed}" + (f"-beta{coef:g}" if coef is not None else "")


def train(spec, root: str, log_path: str | None = None, block_chunks: int = 2,
          on_block=None, max_seconds: float | None = None) -> str:
    """Bring ``spec`` to its budget; returns 'done', 'skipped' or 'paused' (``max_seconds``
    exceeded: checkpointed, a later call resumes). ``on_block()`` runs after every block."""
    st = status(spec, root)
    if st["state"] == "done":
        return "skipped"
    from hepn_jax.train.runner import Runner, open_run
    d, t_start = spec.directory(root), time.time()
    if st["state"] == "partial":
        if unpark(d) is not None:
            log(log_path, f"{spec.run_id}: checkpoint restored from {PARKED}/")
        runner = open_run(d, total_steps=spec.total_steps, progress=False)
    else:
        os.makedirs(d, exist_ok=True)
        for name in STALE:
            if os.path.exists(os.path.join(d, name)):
                os.remove(os.path.join(d, name))
        runner = Runner(spec.config(), spec.members(), d, resume=False, progress=False)
    c, first, slot = runner.config, runner.update, None
    log(log_path, f"{spec.run_id}: {st['state']} run from update {first} of {c.num_updates} "
                  f"({len(runner.members)} members)")
    session = {"start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
               "from_update": first, **_provenance()}
    while runner.update < c.num_updates:
        out = runner.run(max_chunks=block_chunks)
        log(log_path, f"{spec.run_id}: update {runner.update}/{c.num_updates}, return "
                      f"{out['episode_return']:.3f}, {out['steps_per_s']:,.0f} member-env-steps/s")
        slot = _record(d, slot, {**session, "to_update": runner.update,
                                 "wall_s": time.time() - t_start})
        if on_block is not None:
            on_block()
        if max_seconds is not None and time.time() - t_start > max_seconds \
                and runner.update < c.num_updates:
            runner.save()
            log(log_path, f"{spec.run_id}: paused at update {runner.update}")
            return "paused"
    summary = {"run_id": spec.run_id, "env_steps": runner.update * c.batch_steps,
               "updates": runner.update, "members": len(runner.members),
               "wall_s_total": wall_seconds(d), "actors": export_members(runner, spec),
               "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    with open(os.path.join(d, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    shutil.rmtree(os.path.join(d, PARKED), ignore_errors=True)
    log(log_path, f"{spec.run_id}: done, {summary['env_steps']:,} env steps")
    return "done"


def export_members(runner, spec) -> list[str]:
    """Export every member's actor; returns the folder names under ``actors/``."""
    import jax
    from hepn_jax.train import export
    names = []
    for j, (seed, hp) in enumerate(runner.members):
        name = member_name(seed, hp.partition_coef if spec.coefs else None)
        params = jax.tree.map(lambda x, j=j: x[j], runner.state.actor_params)
        export.export_actor(os.path.join(runner.run_dir, "actors", name), runner.config, params)
        names.append(name)
    return names


def train_all(specs, root: str, log_path: str | None = None,
              deadline: float | None = None) -> dict:
    """Train ``specs`` in order (finished and failed ones skipped) until ``deadline`` (a
    time.time()); a run that raises is marked failed and the next one starts. Returns counts."""
    counts = {"done": 0, "skipped": 0, "paused": 0, "failed": 0}
    for spec in specs:
        if status(spec, root)["state"] == "failed":
            counts["failed"] += 1
            continue
        left = None if deadline is None else deadline - time.time()
        if left is not None and left < 60:
            counts["paused"] += 1
            continue
        try:
            counts[train(spec, root, log_path, max_seconds=left)] += 1
        except Exception as e:  # noqa: BLE001 - one failing run must not stop the queue
            reason = f"{type(e).__name__}: {e}"
            with open(os.path.join(spec.directory(root), FAILED), "w") as f:
                json.dump({"reason": reason, "env_steps": last_logged_steps(spec.directory(root)),
                           "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, f)
            log(log_path, f"{spec.run_id}: FAILED ({reason[:200]}); delete {FAILED} to retry")
            counts["failed"] += 1
    return counts
