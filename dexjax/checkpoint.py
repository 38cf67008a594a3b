"""Resumable checkpoints of the whole train state with orbax (no pickle anywhere).

One step directory per checkpoint, written by an orbax ``CheckpointManager`` with two items:

- ``state``: the train-state pytree flattened to ``{"000000": leaf, ...}`` (leaves in
  ``jax.tree_util`` order; typed PRNG keys stored as their ``key_data``). The tree structure and
  static fields are never stored: they come from the restore target, so any pytree of arrays works
  (flax.struct dataclasses, optax states, NamedTuples, nested dicts).
- ``meta``: JSON with the format version, the config JSON (verbatim), the caller's ``extra`` and one
  record per leaf (path, shape, dtype), used to give a clear error when the target does not match.

After orbax has finished (saves are synchronous), ``dexjax_manifest.json`` is written into the
step directory: size and sha256 of every file orbax wrote. A step without a manifest, or whose
files are missing, resized or changed, is *corrupt* (``CheckpointCorruptError`` names the step and
the file). ``restore(step=None)`` skips corrupt steps, newest first, with a warning, and restores
the newest valid one. Orbax itself raises on most truncations, but not on every flipped byte, and
a crash between orbax's commit and our manifest leaves a committed step that we never wrote fully:
the manifest makes detection independent of orbax's internals.

Example:
    mgr = Checkpointer(run_dir / "checkpoints", max_to_keep=3)
    mgr.save(step, state, cfg.to_json(), extra={"history_len": len(history)})
    state, config_json, extra = mgr.restore(init_state)      # newest valid step
"""

from __future__ import annotations

import hashlib
import json
import logging as _stdlib_logging
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

_log = _stdlib_logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST_NAME = "dexjax_manifest.json"


class CheckpointCorruptError(RuntimeError):
    """A checkpoint step is incomplete or its files changed after the save."""

    def __init__(self, step: int, path: str | os.PathLike, reason: str):
        self.step, self.path, self.reason = step, str(path), reason
        super().__init__(f"checkpoint step {step} is corrupt: {reason} ({path})")


class CheckpointStructureError(ValueError):
    """The checkpoint's leaves do not match the restore target (paths, shapes or dtypes)."""


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_record(path, leaf) -> dict:
    """Path, shape and dtype of one leaf (typed keys: key dtype, shape of their key data)."""
    if _is_key(leaf):
        data = jax.random.key_data(leaf)
        return {"path": jax.tree_util.keystr(path), "shape": list(data.shape),
                "dtype": str(data.dtype), "key": str(leaf.dtype)}
    arr = leaf if hasattr(leaf, "dtype") else np.asarray(leaf)
    return {"path": jax.tree_util.keystr(path), "shape": list(np.shape(arr)),
            "dtype": str(arr.dtype), "key": None}


def check_finite(state: Any) -> None:
    """Raises ValueError naming the first floating leaf that holds a NaN or an infinity."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        if _is_key(leaf) or not (hasattr(leaf, "dtype") or isinstance(leaf, float)):
            continue
        arr = np.asarray(leaf)
        if jnp.issubdtype(arr.dtype, jnp.inexact) and not np.all(np.isfinite(arr)):
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise ValueError(
                f"refusing to checkpoint: leaf {jax.tree_util.keystr(path)} has {bad} non-finite "
                f"value(s) (shape {arr.shape}, dtype {arr.dtype})")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _step_files(step_dir: Path) -> list[Path]:
    return sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST_NAME)


class Checkpointer:
    """Synchronous orbax checkpoints of a train-state pytree plus config JSON and metadata.

    Args:
      directory: folder holding one sub-folder per step (created if missing).
      max_to_keep: number of newest steps kept; older ones are deleted after each save.
    """

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
        self._mgr = ocp.CheckpointManager(self.directory, options=options)

    # ----------------------------------------------------------------------------- queries
    def all_steps(self) -> list[int]:
        """Every committed step, oldest first (corrupt ones included; see ``is_valid``)."""
        self._mgr.reload()
        return sorted(int(s) for s in self._mgr.all_steps())

    def latest_step(self) -> int | None:
        """The newest committed step, or None when there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def verify(self, step: int) -> None:
        """Raises ``CheckpointCorruptError`` unless every file of ``step`` matches its manifest."""
        step_dir = self.step_dir(step)
        manifest_path = step_dir / MANIFEST_NAME
        if not step_dir.is_dir():
            raise CheckpointCorruptError(step, step_dir, "step directory is missing")
        try:
            manifest = json.loads(manifest_path.read_text())
            files = manifest["files"]
        except FileNotFoundError:
            raise CheckpointCorruptError(
                step, manifest_path, "no manifest: the save did not finish") from None
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CheckpointCorruptError(step, manifest_path, f"unreadable manifest ({e})") from e
        for rel, rec in files.items():
            path = step_dir / rel
            if not path.is_file():
                raise CheckpointCorruptError(step, path, "file is missing")
            size = path.stat().st_size
            if size != rec["size"]:
                raise CheckpointCorruptError(
                    step, path, f"file has {size} bytes, {rec['size']} were written")
            if _sha256(path) != rec["sha256"]:
                raise CheckpointCorruptError(step, path, "sha256 differs from the one written")

    def is_valid(self, step: int) -> bool:
        try:
            self.verify(step)
        except CheckpointCorruptError:
            return False
        return True

    # ----------------------------------------------------------------------------- save
    def save(self, step: int, state: Any, config_json: str, extra: dict | None = None) -> None:
        """Saves ``state`` at ``step`` and waits until it is on disk with its manifest.

        Args:
          step: the step number (folder name); an existing step of that number is replaced.
          state: pytree of arrays (jax, numpy or typed PRNG keys).
          config_json: the run's config as JSON, stored verbatim.
          extra: small JSON-serialisable metadata (e.g. the metrics history length).

        Raises:
          ValueError: a floating leaf is not finite (the message names the leaf path).
          TypeError: ``extra`` or ``config_json`` is not JSON.
        """
        step = int(step)
        check_finite(state)
        json.loads(config_json)  # must be JSON: a resume re-reads it
        leaves_with_path = jax.tree_util.tree_flatten_with_path(state)[0]
        meta = {
            "format": FORMAT_VERSION,
            "config_json": config_json,
            "extra": dict(extra or {}),
            "leaves": [_leaf_record(p, x) for p, x in leaves_with_path],
        }
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise TypeError(f"checkpoint extra must be finite plain JSON: {e}") from e
        # Zero-size leaves (e.g. empty contact arrays of an mjx.Data) hold no data and orbax
        # refuses them: they are recorded in the leaf list only and rebuilt from the target.
        flat = {f"{i:06d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
                for i, (_, x) in enumerate(leaves_with_path) if np.size(x) > 0}
        if step in self.all_steps():
            _log.warning("checkpoint step %d exists in %s: replacing it", step, self.directory)
            self._mgr.delete(step)
        self._mgr.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(flat), meta=ocp.args.JsonSave(meta)), force=True)
        self._mgr.wait_until_finished()
        self._write_manifest(step)

    def _write_manifest(self, step: int) -> None:
        step_dir = self.step_dir(step)
        files = {str(p.relative_to(step_dir)): {"size": p.stat().st_size, "sha256": _sha256(p)}
                 for p in _step_files(step_dir)}
        tmp = step_dir / (MANIFEST_NAME + ".tmp")
        tmp.write_text(json.dumps({"format": FORMAT_VERSION, "step": step, "files": files}))
        os.replace(tmp, step_dir / MANIFEST_NAME)  # atomic: a manifest is whole or absent

    # ----------------------------------------------------------------------------- restore
    def restore(self, target_state: Any, step: int | None = None) -> tuple[Any, str, dict]:
        """Restores a checkpoint into the structure of ``target_state``.

        Args:
          target_state: a pytree like the saved one (same leaves, shapes, dtypes); its static
            fields and tree structure are reused, its leaf values are ignored.
          step: the step to restore; None = the newest valid step, skipping corrupt ones with a
            warning.

        Returns:
          ``(state, config_json, extra)``.

        Raises:
          FileNotFoundError: no checkpoint (or no valid one) in the directory, or ``step`` absent.
          CheckpointCorruptError: the requested ``step`` is corrupt.
          CheckpointStructureError: the checkpoint does not match ``target_state``.
        """
        steps = self.all_steps()
        if step is not None:
            if int(step) not in steps:
                raise FileNotFoundError(
                    f"no checkpoint step {step} in {self.directory} (steps: {steps})")
            return self._restore_step(int(step), target_state)
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        errors = []
        for s in reversed(steps):
            try:
                return self._restore_step(s, target_state)
            except CheckpointCorruptError as e:
                errors.append(str(e))
                _log.warning("%s; falling back to the previous checkpoint", e)
        raise FileNotFoundError(
            f"no valid checkpoint in {self.directory}: " + "; ".join(errors))

    def _restore_step(self, step: int, target_state: Any) -> tuple[Any, str, dict]:
        self.verify(step)
        try:
            meta = self._mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = meta["meta"]
        except Exception as e:  # noqa: BLE001 -- any read failure of a verified step is corruption
            raise CheckpointCorruptError(step, self.step_dir(step) / "meta", repr(e)) from e
        leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(target_state)
        _check_structure(step, meta["leaves"], [_leaf_record(p, x) for p, x in leaves_with_path])
        abstract = {}
        for i, (_, x) in enumerate(leaves_with_path):
            if np.size(x) == 0:
                continue
            data = jax.random.key_data(x) if _is_key(x) else x
            sharding = getattr(data, "sharding", None)
            if not isinstance(sharding, jax.sharding.Sharding):
                sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            dtype = data.dtype if hasattr(data, "dtype") else np.asarray(data).dtype
            abstract[f"{i:06d}"] = jax.ShapeDtypeStruct(np.shape(data), dtype, sharding=sharding)
        try:
            flat = self._mgr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
        except Exception as e:  # noqa: BLE001
            raise CheckpointCorruptError(step, self.step_dir(step) / "state", repr(e)) from e
        leaves = []
        for i, (_, x) in enumerate(leaves_with_path):
            if np.size(x) == 0:
                leaves.append(jnp.zeros(np.shape(x), x.dtype))
                continue
            value = flat[f"{i:06d}"]
            if _is_key(x):
                value = jax.random.wrap_key_data(value, impl=jax.random.key_impl(x))
            leaves.append(value)
        return jax.tree_util.tree_unflatten(treedef, leaves), meta["config_json"], meta["extra"]

    def close(self) -> None:
        self._mgr.close()


def _check_structure(step: int, saved: list[dict], target: list[dict]) -> None:
    """Raises ``CheckpointStructureError`` listing up to 5 differences of saved vs target leaves."""
    diffs = []
    if len(saved) != len(target):
        diffs.append(f"{len(saved)} leaves saved, target has {len(target)}")
    saved_by_path = {r["path"]: r for r in saved}
    target_paths = {r["path"] for r in target}
    for r in target:
        s = saved_by_path.get(r["path"])
        if s is None:
            diffs.append(f"{r['path']}: not in the checkpoint")
        elif (s["shape"], s["dtype"], s["key"]) != (r["shape"], r["dtype"], r["key"]):
            diffs.append(f"{r['path']}: saved shape {s['shape']} {s['key'] or s['dtype']}, "
                         f"target {r['shape']} {r['key'] or r['dtype']}")
    diffs += [f"{p}: in the checkpoint, not in the target"
              for p in saved_by_path if p not in target_paths]
    if not diffs and [r["path"] for r in saved] != [r["path"] for r in target]:
        diffs.append("same leaves in a different order")
    if diffs:
        more = f" (and {len(diffs) - 5} more)" if len(diffs) > 5 else ""
        raise CheckpointStructureError(
            f"checkpoint step {step} does not match the restore target: "
            + "; ".join(diffs[:5]) + more)
