"""Orbax checkpoints of the whole runner state, verified on restore.

A checkpoint is one orbax ``CheckpointManager`` step holding the runner-state pytree (params,
optimiser state, keys, env state, normaliser statistics, update counter) and a JSON item with
the config, the hyper-parameters, the tree's leaf shapes/dtypes and a SHA-256 of every leaf's
bytes. Orbax writes each step to a temporary folder and renames it when complete (atomic); a
restore first compares config and tree structure, then the checksum, and raises
:class:`CheckpointError` naming what differs instead of loading a corrupt or foreign state.
"""
from __future__ import annotations

import hashlib
import os

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt or does not match the run it is loaded into."""


def tree_signature(tree) -> list[str]:
    """One 'path:shape:dtype' string per leaf (leaves: arrays or ShapeDtypeStructs)."""
    return [f"{jax.tree_util.keystr(p)}:{tuple(x.shape)}:{np.dtype(x.dtype)}"
            for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def tree_digest(tree) -> str:
    h = hashlib.sha256()
    for x in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(str(a.shape).encode() + str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _manager(directory: str, keep: int = 2) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def _host_tree(tree):
    """Plain numpy leaves (PRNG key arrays stay uint32 legacy keys in this project)."""
    return jax.tree.map(np.asarray, jax.device_get(tree))


def _stored(x):
    """The array orbax writes for a leaf: itself, or one zero for an empty leaf (orbax cannot
    save zero-size arrays, e.g. the obstacle centres of a Collection without obstacles)."""
    return x if x.size else np.zeros((1,), x.dtype)


def _stored_shape(x):
    return jax.ShapeDtypeStruct(x.shape if np.prod(x.shape) else (1,), x.dtype)


def save(directory: str, step: int, state, meta: dict, keep: int = 2) -> str:
    """Save ``state`` as step ``step`` with ``meta`` (JSON-able); returns the step folder."""
    host = _host_tree(state)
    meta = {**meta, "signature": tree_signature(host), "sha256": tree_digest(host), "step": step}
    with _manager(directory, keep) as mngr:
        stored = jax.tree.map(_stored, host)
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(stored),
                                                meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
    return os.path.join(os.path.abspath(directory), str(step))


def latest_step(directory: str) -> int | None:
    if not os.path.isdir(directory):
        return None
    with _manager(directory) as mngr:
        return mngr.latest_step()


def restore(directory: str, like, expect: dict | None = None, step: int | None = None,
            upgrade=None):
    """Restore into the structure of ``like`` (arrays or ``jax.eval_shape`` output); (state, meta).

    ``expect`` maps meta keys (for example ``config``) to the values this run needs; any
    difference raises :class:`CheckpointError` before the arrays are read. ``upgrade(meta)``, if
    given, rewrites the saved metadata of an older format before the comparison.
    """
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint folder at {directory}")
    with _manager(directory) as mngr:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {directory}")
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001 - any failure to read means unusable
            raise CheckpointError(f"checkpoint {directory} step {step}: metadata unreadable "
                                  f"({type(e).__name__}: {e})") from e
        if upgrade is not None:
            meta = upgrade(meta)
        for k, want in (expect or {}).items():
            if meta.get(k) != want:
                raise CheckpointError(f"checkpoint {directory} step {step} does not match this "
                                      f"run: '{k}' differs (saved {meta.get(k)!r}, run {want!r})")
        sig = tree_signature(like)
        if meta.get("signature") != sig:
            saved = meta.get("signature") or []
            diff = next((f"{a} vs {b}" for a, b in zip(saved, sig) if a != b),
                        f"{len(saved)} leaves vs {len(sig)}")
            raise CheckpointError(f"checkpoint {directory} step {step} has a different state "
                                  f"structure: {diff}")
        abstract = jax.tree.map(_stored_shape, like)
        try:
            state = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
            state = [x if np.prod(ref.shape) else np.zeros(ref.shape, ref.dtype)
                     for x, ref in zip(jax.tree.leaves(state), jax.tree.leaves(like))]
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {directory} step {step}: state unreadable "
                                  f"({type(e).__name__}: {e})") from e
    if tree_digest(state) != meta.get("sha256"):
        raise CheckpointError(f"checkpoint {directory} step {step} is corrupt: checksum mismatch")
    return jax.tree.unflatten(jax.tree.structure(like), state), meta
