"""Host loop over jitted chunks of updates: progress, metrics files, evaluation, checkpoints.

A run trains ``M`` members at once (seeds x hyper-parameter settings, ``M = 1`` for a single
run): the trainer's ``init``/``update_chunk``/``evaluate`` are vmapped over the member axis and
jitted once; with several devices the member axis is sharded over them (``jax.sharding``). After
every chunk the host writes one row per update and member to ``metrics.jsonl`` and
``metrics.csv``, checks every loss quantity for NaN/inf (stopping with :class:`TrainingDiverged`,
which names the update, member and quantity, before anything is saved), evaluates every
``eval_every`` updates with mean actions (``eval.jsonl``/``eval.csv``) and checkpoints every
``checkpoint_every`` updates. ``Runner(..., resume=True)`` restores the latest checkpoint
(verified) and drops metric rows written after it, so a resumed run continues exactly.
"""
from __future__ import annotations

import csv
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax import nets
from hepn_jax.train import checkpoint as ckpt
from hepn_jax.train.config import (ADDED_HPARAMS, HParams, TrainConfig, load_json, save_json,
                                   upgrade_config)
from hepn_jax.train.trainer import make_train
from hepn_jax.errors import ConfigError

SKIP_NAN_CHECK = ("episode_return",)   # NaN until the first episode ends, by design
# An update whose approximate KL exceeds this is reported on stderr (healthy: ~0.001-0.01). Such
# updates led to the three faults in experiments/results/diverged/; see experiments/studies/report.py (stability).
KL_WARNING = 1.0
EVAL_KEY = 0x5EED


class TrainingDiverged(RuntimeError):
    """A non-finite training quantity; the message names the update, member and quantity."""


def stack_hparams(hparams: list[HParams]) -> dict:
    return {k: jnp.asarray([h.validate().to_dict()[k] for h in hparams], jnp.float32)
            for k in HParams().to_dict()}


def member_keys(seeds) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def _rows(metrics: dict, members: list[dict]):
    """Host metrics (chunk, M) -> one dict per (update, member), ordered by update."""
    host = {k: np.asarray(v) for k, v in metrics.items()}
    chunk, m = host["update"].shape
    for t in range(chunk):
        for j in range(m):
            yield {**members[j], **{k: float(v[t, j]) for k, v in host.items()}}


class MetricsWriter:
    """Append-only JSONL + CSV of dict rows (CSV columns fixed by the first row)."""

    def __init__(self, folder: str, name: str):
        self.jsonl = os.path.join(folder, f"{name}.jsonl")
        self.csv = os.path.join(folder, f"{name}.csv")
        self.columns = None
        if os.path.exists(self.csv):
            with open(self.csv) as f:
                self.columns = next(csv.reader(f), None)

    def write(self, rows):
        rows = list(rows)
        if not rows:
            return
        if self.columns is None:
            self.columns = list(rows[0])
            with open(self.csv, "w", newline="") as f:
                csv.writer(f).writerow(self.columns)
        with open(self.jsonl, "a") as fj, open(self.csv, "a", newline="") as fc:
            w = csv.DictWriter(fc, self.columns, extrasaction="ignore")
            for r in rows:
                fj.write(json.dumps(r) + "\n")
                w.writerow(r)

    def reset(self):
        """Delete both files (a fresh run; the next write starts a new header)."""
        for path in (self.jsonl, self.csv):
            if os.path.exists(path):
                os.remove(path)
        self.columns = None

    def truncate(self, max_update: int):
        """Keep only rows with ``update <= max_update`` (used on resume). Each file is cut on
        its own, so a CSV without its JSONL twin (a fresh checkout keeps only the CSV) is cut
        too; kept rows are left byte for byte as they were."""
        if os.path.exists(self.jsonl):
            with open(self.jsonl) as f:
                lines = [line for line in f if line.strip()
                         and json.loads(line)["update"] <= max_update]
            _rewrite(self.jsonl, lines)
        if os.path.exists(self.csv):
            with open(self.csv, newline="") as f:
                lines = f.read().splitlines(keepends=True)
            header = next(csv.reader(lines[:1]), None)
            if header is None:
                return
            col = header.index("update")
            body = [line for line, row in zip(lines[1:], csv.reader(lines[1:]))
                    if int(float(row[col])) <= max_update]
            _rewrite(self.csv, lines[:1] + body)
            self.columns = header


def _rewrite(path: str, lines: list[str]) -> None:
    with open(path + ".tmp", "w", newline="") as f:
        f.writelines(lines)
    os.replace(path + ".tmp", path)


def read_rows(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def upgrade_meta(meta: dict) -> dict:
    """Checkpoint metadata of an older format -> the config it was trained with
    (:func:`hepn_jax.train.config.upgrade_config`); hyper-parameters added since take their
    values every earlier run trained with (``config.ADDED_HPARAMS``)."""
    if isinstance(meta.get("hparams"), list):
        meta = {**meta, "hparams": [{**ADDED_HPARAMS, **h} for h in meta["hparams"]]}
    cfg = meta.get("config_shapes")
    if not isinstance(cfg, dict) or "method" not in cfg:
        return meta
    new = upgrade_config(cfg, meta.get("format", 1))
    if "total_steps" not in cfg:          # left out on purpose: a resumed run may be extended
        new.pop("total_steps", None)
    return meta if new == cfg else {**meta, "config_shapes": new}


def member_labels(members) -> list[dict]:
    """One label per member: its index, seed, partition coefficient and every other
    hyper-parameter that differs between the members (the fields a sweep varies)."""
    dicts = [h.to_dict() for _, h in members]
    varied = [k for k in dicts[0] if k != "partition_coef" and len({d[k] for d in dicts}) > 1]
    return [{"member": j, "seed": s, "partition_coef": h.partition_coef,
             **{k: dicts[j][k] for k in varied}} for j, (s, h) in enumerate(members)]


class Runner:
    """Train ``members`` = list of (seed, HParams) for ``config`` into ``run_dir``."""

    def __init__(self, config: TrainConfig, members, run_dir: str, resume: bool = False,
                 progress: bool = True, shard: bool | None = None):
        self.trainer = make_train(config)
        self.config = self.trainer.config          # resolved (task-dependent defaults filled)
        self.members = [(int(s), h.validate()) for s, h in members]
        if not self.members:
            raise ConfigError("invalid config: members=[]; allowed: at least one (seed, hparams)")
        if self.config.lr_schedule == "adaptive" and any(h.target_kl <= 0 for _, h in self.members):
            raise ConfigError("invalid config: target_kl=0 with lr_schedule='adaptive'; allowed: "
                              "target_kl > 0 (the KL the adaptive schedule steers to), or another "
                              "lr_schedule")
        self.run_dir = run_dir
        self.progress = progress
        os.makedirs(run_dir, exist_ok=True)
        m = len(self.members)
        devices = jax.devices()
        self.sharding = None
        if (shard if shard is not None else len(devices) > 1) and len(devices) > 1 \
                and m % len(devices) == 0:
            mesh = jax.sharding.Mesh(np.array(devices), ("members",))
            self.sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members"))
        self._init = self.trainer.members_init
        self._chunk = self.trainer.members_chunk
        self._eval = self.trainer.members_evaluate
        self.hparams = self._place(stack_hparams([h for _, h in self.members]))
        self.labels = member_labels(self.members)
        self.ckpt_dir = os.path.join(run_dir, "checkpoints")
        self.metrics = MetricsWriter(run_dir, "metrics")
        self.evals = MetricsWriter(run_dir, "eval")
        self.meta = {"config": self.config.to_dict(),
                     "hparams": [h.to_dict() for _, h in self.members],
                     "seeds": [s for s, _ in self.members]}
        keys = member_keys(self.meta["seeds"])
        if resume:      # restore into the abstract state: nothing is compiled for a bad checkpoint
            self._resume(jax.eval_shape(self._init, keys, self.hparams))
        else:
            self.state = self._place(self._init(keys, self.hparams))
            save_json(os.path.join(run_dir, "config.json"), self.config,
                      [h for _, h in self.members], {"seeds": self.meta["seeds"]})
            for w in (self.metrics, self.evals):
                w.reset()

    # --- helpers -------------------------------------------------------------------------------
    def _place(self, tree):
        return tree if self.sharding is None else jax.device_put(tree, self.sharding)

    @property
    def update(self) -> int:
        return int(np.asarray(self.state.update)[0])

    def _expect(self):
        cfg = dict(self.meta["config"])
        cfg.pop("total_steps")            # a resumed run may be extended
        return {"config_shapes": cfg, "hparams": self.meta["hparams"], "seeds": self.meta["seeds"]}

    def _resume(self, like):
        state, meta = ckpt.restore(self.ckpt_dir, like, expect=self._expect(), upgrade=upgrade_meta)
        self.state = self._place(jax.tree.map(jnp.asarray, state))
        for w in (self.metrics, self.evals):
            w.truncate(self.update)

    def save(self):
        meta = {**self._expect(), "update": self.update, "config_full": self.meta["config"],
                "format": nets.NET_FORMAT}
        ckpt.save(self.ckpt_dir, self.update, self.state, meta, keep=self.config.keep_checkpoints)

    def evaluate(self, write: bool = True) -> list[dict]:
        keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), EVAL_KEY)
                          for s in self.meta["seeds"]])
        out = jax.device_get(self._eval(self.state.actor_params, keys))
        rows = [{**lab, "update": self.update,
                 "env_steps": self.update * self.config.batch_steps,
                 **{k: float(np.asarray(v)[j]) for k, v in out.items()}}
                for j, lab in enumerate(self.labels)]
        if write:
            self.evals.write(rows)
        return rows

    def _check_finite(self, metrics: dict):
        host = {k: np.asarray(v) for k, v in metrics.items() if k not in SKIP_NAN_CHECK}
        bad = [(t, j, k) for k, v in host.items() for t, j in zip(*np.nonzero(~np.isfinite(v)))]
        if bad:
            t, j, k = min(bad)
            upd = int(np.asarray(metrics["update"])[t, j])
            last = ckpt.latest_step(self.ckpt_dir)
            raise TrainingDiverged(
                f"training diverged: non-finite '{k}' at update {upd} (member {j}, seed "
                f"{self.members[j][0]}); stopped without saving; last good checkpoint: "
                f"{'update ' + str(last) if last is not None else 'none'} in {self.ckpt_dir}")

    def _warn_kl(self, metrics: dict):
        kl = np.asarray(metrics["approx_kl"])
        for t, j in zip(*np.nonzero(kl > KL_WARNING)):
            sys.stderr.write(f"warning: update {int(np.asarray(metrics['update'])[t, j])} (member "
                             f"{j}, seed {self.members[j][0]}): approximate KL {kl[t, j]:.3g} > "
                             f"{KL_WARNING:g}: the policy moved far in one update\n")

    # --- the loop ------------------------------------------------------------------------------
    def run(self, max_chunks: int | None = None) -> dict:
        """Train until ``config.num_updates`` (or ``max_chunks`` more chunks); returns a summary."""
        c = self.config
        chunk = c.chunk
        every_eval = max(1, math.ceil(c.eval_every / chunk))
        every_ckpt = max(1, math.ceil(c.checkpoint_every / chunk))
        total_chunks = c.num_updates // chunk
        done_chunks = self.update // chunk
        todo = total_chunks - done_chunks if max_chunks is None else min(max_chunks,
                                                                         total_chunks - done_chunks)
        m = len(self.members)
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=c.num_updates * c.batch_steps, initial=self.update * c.batch_steps,
                       unit="step", unit_scale=True, dynamic_ncols=True, desc="env steps")
        if self.update == 0 and not os.path.exists(self.evals.jsonl):
            self.evaluate()
        t_compile, steps_per_s, last_return = None, float("nan"), float("nan")
        try:
            for i in range(todo):
                t0 = time.perf_counter()
                state, metrics = self._chunk(self.state, self.hparams)
                # vmap puts the member axis first: (M, chunk) -> (chunk, M)
                metrics = {k: np.swapaxes(np.asarray(v), 0, 1)
                           for k, v in jax.device_get(metrics).items()}
                dt = time.perf_counter() - t0
                self._check_finite(metrics)
                self._warn_kl(metrics)
                self.state = state
                self.metrics.write(_rows(metrics, self.labels))
                if t_compile is None:
                    t_compile = dt
                else:
                    steps_per_s = m * chunk * c.batch_steps / dt
                ret = np.asarray(metrics["episode_return"])[-1]
                if np.isfinite(ret).any():
                    last_return = float(np.nanmean(ret))
                k = done_chunks + i + 1
                if k % every_eval == 0 or k == total_chunks:
                    self.evaluate()
                if k % every_ckpt == 0 or k == total_chunks:
                    self.save()
                if bar is not None:
                    bar.update(chunk * c.batch_steps)
                    bar.set_postfix({"steps/s": f"{steps_per_s:,.0f}", "return": f"{last_return:.2f}",
                                     "update": self.update})
        finally:
            if bar is not None:
                bar.close()
        return {"update": self.update, "env_steps": self.update * c.batch_steps,
                "members": m, "steps_per_s": steps_per_s, "first_chunk_s": t_compile,
                "episode_return": last_return}


def open_run(run_dir: str, total_steps: int | None = None, progress: bool = True) -> Runner:
    """Re-open a run folder for ``--resume`` (optionally with a larger ``total_steps``)."""
    config, hparams, payload = load_json(os.path.join(run_dir, "config.json"))
    if total_steps is not None:
        config = TrainConfig.from_dict({**config.to_dict(), "total_steps": int(total_steps)})
    members = list(zip(payload["seeds"], hparams))
    runner = Runner(config, members, run_dir, resume=True, progress=progress)
    save_json(os.path.join(run_dir, "config.json"), config, hparams, {"seeds": payload["seeds"]})
    return runner
