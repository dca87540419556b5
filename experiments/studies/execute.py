"""Train one :class:`~studies.plan.RunSpec` through the trainer's Runner: skip, resume or start.

* finished (``summary.json`` says the budget is reached and every seed's actor is exported):
  skipped;
* interrupted (a checkpoint exists): re-opened with ``open_run`` and continued exactly from it;
* otherwise started afresh (the Runner truncates any metric rows of an earlier attempt).

A run folder is claimed with a lock file (``.lock``, holding the pid) so that several workers can
share one queue; a lock whose process is gone is stale and taken over. Wall-clock time is recorded
per training process (one ``sessions`` entry each) in ``timing.json`` (resumed runs add up),
and each member's final actor is exported to
``actors/seed<s>[-beta<c>]/`` (small, kept in the repository; checkpoints are not).

Checkpoints live on the machine only, so a run left unfinished on one machine would restart in
a fresh checkout. :func:`park` (``reproduce.py park``, run before the last commit from a machine)
copies the latest checkpoint of every unfinished run to ``parked/<step>/``, which git keeps;
:func:`train` restores ``checkpoints/`` from it when there is none (the restore verifies every
leaf's checksum, and the metric rows written after that step are dropped), and a finished run
deletes its parked copy.
"""
from __future__ import annotations

import json
import os
import shutil
import time

LOCK = ".lock"
PARKED = "parked"               # git-kept copy of an unfinished run's latest checkpoint
FAILED = "failed.json"          # written when a run crashed or stalled; delete it to retry
# Runs of this many members or more train one at a time across workers (``--workers 2``): an
# 18-member HEPN sensitivity sweep holds ~11.6 GB, and a second one started beside
# it was killed by the OOM killer on the 24 GB machine.
BIG_MEMBERS = 12
BIG_LOCK_DIR = ".big-run"
# a child that used < 2 s of CPU in this long is stalled (env HEPN_STALL_S overrides)
STALL_S = float(os.environ.get("HEPN_STALL_S", 300))


def log(path: str | None, msg: str) -> None:
    line = f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC  {msg}"
    print(line, flush=True)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def acquire(run_dir: str) -> bool:
    """Claim ``run_dir`` for this process; False if a live process holds it."""
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, LOCK)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                with open(path) as f:
                    pid = int(f.read().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid == os.getpid():
                return True
            if pid and _alive(pid):
                return False
            try:
                os.remove(path)        # stale: its process is gone
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def release(run_dir: str) -> None:
    path = os.path.join(run_dir, LOCK)
    try:
        with open(path) as f:
            if f.read().strip() == str(os.getpid()):
                os.remove(path)
    except FileNotFoundError:
        pass


def member_name(seed: int, coef: float | None = None) -> str:
    return f"seed{seed}" + (f"-beta{coef:g}" if coef is not None else "")


def status(spec, root: str) -> dict:
    """{'state': 'done' | 'partial' | 'new' | 'failed', 'env_steps': int, 'target': int}."""
    d = spec.directory(root)
    target = spec.config().num_updates * spec.config().batch_steps
    summ = os.path.join(d, "summary.json")
    failed = os.path.join(d, FAILED)
    if os.path.exists(summ):
        with open(summ) as f:
            s = json.load(f)
        actors = [os.path.join(d, "actors", a) for a in s.get("actors", [])]
        if s.get("env_steps", 0) >= target and actors and all(os.path.isdir(a) for a in actors):
            return {"state": "done", "env_steps": s["env_steps"], "target": target}
    steps = last_logged_steps(d)
    if os.path.exists(failed):
        with open(failed) as f:
            reason = json.load(f).get("reason", "")
        return {"state": "failed", "env_steps": steps, "target": target, "reason": reason}
    if _latest(os.path.join(d, "checkpoints")) is not None \
            or _latest(os.path.join(d, PARKED)) is not None:
        return {"state": "partial", "env_steps": steps, "target": target}
    return {"state": "new", "env_steps": 0, "target": target}


def _latest(folder: str) -> int | None:
    if not os.path.isdir(folder):
        return None
    from hepn_jax.train import checkpoint as ckpt
    return ckpt.latest_step(folder)


def _copy_step(src: str, step: int, dst: str) -> None:
    """Make ``dst`` hold exactly step ``step`` of ``src`` (copied beside it, then renamed)."""
    tmp = dst + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(os.path.join(src, str(step)), os.path.join(tmp, str(step)))
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def park(run_dir: str) -> int | None:
    """Copy the latest checkpoint of an unfinished run to ``parked/``; returns its step (None:
    nothing to park). A finished run's parked copy is deleted."""
    if os.path.exists(os.path.join(run_dir, "summary.json")):      # finished: nothing to keep
        drop_parked(run_dir)
        return None
    step = _latest(os.path.join(run_dir, "checkpoints"))
    if step is None:
        return None
    if _latest(os.path.join(run_dir, PARKED)) != step:
        _copy_step(os.path.join(run_dir, "checkpoints"), step, os.path.join(run_dir, PARKED))
    return step


def drop_parked(run_dir: str) -> None:
    shutil.rmtree(os.path.join(run_dir, PARKED), ignore_errors=True)


def park_all(root: str) -> dict[str, int]:
    """:func:`park` every run folder under ``root/runs``; {run id: parked step}."""
    runs = os.path.join(root, "runs")
    out = {}
    for name in sorted(os.listdir(runs)) if os.path.isdir(runs) else []:
        step = park(os.path.join(runs, name))
        if step is not None:
            out[name] = step
    return out


def unpark(run_dir: str) -> int | None:
    """Restore ``checkpoints/`` from ``parked/`` when the run has no checkpoint of its own (a
    fresh checkout); returns the restored step."""
    if _latest(os.path.join(run_dir, "checkpoints")) is not None:
        return None
    step = _latest(os.path.join(run_dir, PARKED))
    if step is not None:
        _copy_step(os.path.join(run_dir, PARKED), step, os.path.join(run_dir, "checkpoints"))
    return step


STALE = ("metrics.csv", "metrics.jsonl", "eval.csv", "eval.jsonl", "timing.json", "summary.json")


def clear_stale(run_dir: str) -> None:
    """Remove what an earlier attempt without a usable checkpoint left (for example the metrics
    CSV of a partial run in a fresh checkout, whose checkpoints are not in git), so a restart
    does not append to it."""
    for name in STALE:
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            os.remove(path)


def last_logged_steps(run_dir: str) -> int:
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return 0
    import csv
    last = 0
    with open(path) as f:
        for row in csv.DictReader(f):
            last = max(last, int(float(row["env_steps"])))
    return last


def _timing(run_dir: str) -> dict:
    path = os.path.join(run_dir, "timing.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    return {"sessions": []}


def _record_session(run_dir: str, index: int | None, entry: dict) -> int:
    """Write (or overwrite) session ``index`` of timing.json atomically; returns its index. Called
    after every block, so a session that is killed still leaves its wall time and code version."""
    timing = _timing(run_dir)
    if index is None or index >= len(timing["sessions"]):
        timing["sessions"].append(entry)
        index = len(timing["sessions"]) - 1
    else:
        timing["sessions"][index] = entry
    path = os.path.join(run_dir, "timing.json")
    with open(path + ".tmp", "w") as f:
        json.dump(timing, f, indent=2)
    os.replace(path + ".tmp", path)
    return index


def wall_seconds(run_dir: str) -> float:
    return float(sum(s["wall_s"] for s in _timing(run_dir)["sessions"]))


def code_version() -> dict:
    """The commit and a SHA-256 of every source file of hepn_jax, recorded with each session,
    so results can be matched to the code that produced them (the work tree may be ahead of
    the commit)."""
    import hashlib
    import subprocess
    src = os.path.dirname(os.path.abspath(__import__("hepn_jax").__file__))
    h = hashlib.sha256()
    for folder, _, files in sorted(os.walk(src)):
        for name in sorted(files):
            if name.endswith(".py"):
                with open(os.path.join(folder, name), "rb") as f:
                    h.update(name.encode() + f.read())
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=src, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"commit": commit, "src_sha256": h.hexdigest()[:16]}


def _device() -> str:
    import platform
    import jax
    from studies.machine import cpu_model
    d = jax.devices()[0]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    # the cores this process may use: a run of a ``--workers 2`` queue is pinned to one
    return (f"{d.platform}:{getattr(d, 'device_kind', '')} x{len(jax.devices())} on "
            f"{platform.node()} ({cpu_model()}), {cores} core{'s' if cores != 1 else ''}")


def train(spec, root: str, log_path: str | None = None, block_chunks: int = 2,
          on_block=None, max_seconds: float | None = None) -> str:
    """Bring ``spec`` to its budget; returns 'done', 'skipped', 'busy' or 'paused'.

    ``on_block()`` is called after every ``block_chunks`` chunks (the studies refresh their
    tables there); ``max_seconds`` pauses the run (checkpointed) once exceeded.
    """
    st = status(spec, root)
    if st["state"] == "done":
        return "skipped"
    d = spec.directory(root)
    if not acquire(d):
        log(log_path, f"{spec.run_id}: busy (another worker holds it)")
        return "busy"
    try:
        from hepn_jax.train.runner import Runner, open_run
        t_start = time.time()
        if st["state"] == "partial":
            if unpark(d) is not None:
                log(log_path, f"{spec.run_id}: checkpoint restored from {PARKED}/")
            runner = open_run(d, total_steps=spec.total_steps, progress=False)
            log(log_path, f"{spec.run_id}: resumed at update {runner.update} "
                          f"({runner.update * runner.config.batch_steps:,} env steps)")
        else:
            clear_stale(d)
            runner = Runner(spec.config(), spec.members(), d, resume=False, progress=False)
            log(log_path, f"{spec.run_id}: started ({len(runner.members)} members, "
                          f"{runner.config.num_updates} updates of {runner.config.batch_steps} "
                          f"env steps)")
        first_update = runner.update
        c = runner.config
        session = {"start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
                   "device": _device(), "from_update": first_update, **code_version()}
        rates, first_chunk = [], None
        paused = False
        slot = None

        def record():
            return _record_session(d, slot, {
                **session, "to_update": runner.update, "wall_s": time.time() - t_start,
                "first_block_chunk_s": first_chunk,
                "member_env_steps_per_s": (sum(rates) / len(rates)) if rates else None})

        while runner.update < c.num_updates:
            t0 = time.time()
            out = runner.run(max_chunks=block_chunks)
            if first_chunk is None:
                first_chunk = out["first_chunk_s"]
            timed = out["steps_per_s"] == out["steps_per_s"]   # NaN: only a compiling chunk ran
            if timed:
                rates.append(out["steps_per_s"])
            rate = (f"{out['steps_per_s']:,.0f} member-env-steps/s" if timed
                    else "rate not measured (compiling chunk only)")
            log(log_path, f"{spec.run_id}: update {runner.update}/{c.num_updates} "
                          f"({runner.update * c.batch_steps:,} env steps) return "
                          f"{out['episode_return']:.3f}, {rate}, block {time.time() - t0:.0f}s")
            slot = record()
            if on_block is not None:
                on_block()
            if max_seconds is not None and time.time() - t_start > max_seconds \
                    and runner.update < c.num_updates:
                runner.save()
                paused = True
                break
        wall = time.time() - t_start
        record()
        if paused:
            log(log_path, f"{spec.run_id}: paused at update {runner.update} after {wall:.0f}s")
            return "paused"
        actors = export_members(runner, spec)
        summary = {"run_id": spec.run_id, "env_steps": runner.update * c.batch_steps,
                   "updates": runner.update, "members": len(runner.members),
                   "wall_s_total": wall_seconds(d), "actors": actors,
                   "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        with open(os.path.join(d, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        drop_parked(d)
        log(log_path, f"{spec.run_id}: done, {summary['env_steps']:,} env steps, "
                      f"{summary['wall_s_total']:.0f}s wall in total")
        return "done"
    finally:
        release(d)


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


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc), NaN if unreadable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def spec_to_json(spec) -> str:
    import dataclasses
    return json.dumps(dataclasses.asdict(spec))


def spec_from_json(text: str):
    from studies.plan import RunSpec
    d = json.loads(text)
    return RunSpec(**{**d, "seeds": tuple(d["seeds"]), "coefs": tuple(d["coefs"]),
                      "net": tuple(tuple(pair) for pair in d.get("net", ()))})


def train_isolated(spec, root: str, log_path: str | None = None, on_poll=None,
                   max_seconds: float | None = None, poll_s: float = 30.0,
                   stall_s: float = STALL_S) -> str:
    """:func:`train` in a child process, watched: a child that crashes, or that stops using the
    CPU for ``stall_s`` (a hung XLA execution), is ended and the run is marked failed
    (``failed.json``) so the queue moves on. ``on_poll()`` runs in this process every poll."""
    if status(spec, root)["state"] in ("done", "failed"):
        return "skipped"
    if len(spec.members()) < BIG_MEMBERS:
        return _train_child(spec, root, log_path, on_poll, max_seconds, poll_s, stall_s)
    big = os.path.join(root, "runs", BIG_LOCK_DIR)
    if not acquire(big):
        log(log_path, f"{spec.run_id}: waits (another worker trains a run of >= {BIG_MEMBERS} "
                      f"members; two do not fit in memory)")
        return "busy"
    try:
        return _train_child(spec, root, log_path, on_poll, max_seconds, poll_s, stall_s)
    finally:
        release(big)


def _train_child(spec, root, log_path, on_poll, max_seconds, poll_s, stall_s) -> str:
    import subprocess
    import sys
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          "reproduce.py")
    cmd = [sys.executable, script, "_run", "--root", root, "--spec", spec_to_json(spec)]
    if log_path:
        cmd += ["--log", log_path]
    if max_seconds is not None:
        cmd += ["--max-seconds", str(max_seconds)]
    err_path = os.path.join(spec.directory(root), "stderr.txt")
    os.makedirs(spec.directory(root), exist_ok=True)
    with open(err_path, "a") as err:
        child = subprocess.Popen(cmd, stderr=err)
        last_cpu, last_change = 0.0, time.time()
        while child.poll() is None:
            time.sleep(poll_s)
            cpu = _cpu_seconds(child.pid)
            if cpu == cpu and cpu > last_cpu + 2.0:
                last_cpu, last_change = cpu, time.time()
            elif time.time() - last_change > stall_s:
                child.kill()
                child.wait()
                _fail(spec, root, log_path, f"stalled: no CPU use for {stall_s:.0f}s "
                                            f"(hung execution) after {last_cpu:.0f} CPU s")
                return "failed"
            if on_poll is not None:
                on_poll()
    codes = {0: "done", 3: "busy", 4: "paused", 5: "skipped"}
    if child.returncode in codes:
        return codes[child.returncode]
    with open(err_path) as f:
        tail = f.read()[-1500:]
    _fail(spec, root, log_path, f"exit code {child.returncode}: {tail.strip()[-600:]}")
    return "failed"


def _fail(spec, root, log_path, reason: str) -> None:
    release_any(spec.directory(root))
    with open(os.path.join(spec.directory(root), FAILED), "w") as f:
        json.dump({"reason": reason, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                   "env_steps": last_logged_steps(spec.directory(root))}, f, indent=1)
    log(log_path, f"{spec.run_id}: FAILED ({reason.splitlines()[0][:200]}); delete "
                  f"{os.path.join(spec.directory(root), FAILED)} to retry")


def release_any(run_dir: str) -> None:
    """Remove the lock of a child that was killed (its pid is gone)."""
    path = os.path.join(run_dir, LOCK)
    try:
        with open(path) as f:
            pid = int(f.read().strip() or 0)
        if not pid or not _alive(pid):
            os.remove(path)
    except (OSError, ValueError):
        pass


def child_main(root: str, spec_json: str, log_path: str | None, max_seconds: float | None) -> int:
    """Entry of the training child (``reproduce.py _run``): exit 0 done, 3 busy, 4 paused,
    5 skipped; an exception exits non-zero with its traceback on stderr."""
    spec = spec_from_json(spec_json)
    result = train(spec, root, log_path, max_seconds=max_seconds)
    return {"done": 0, "busy": 3, "paused": 4, "skipped": 5}[result]
