"""Checkpoints of the complete train state with orbax (host world: file I/O).

One :class:`Checkpointer` per run directory wraps ``orbax.checkpoint.CheckpointManager``: each
checkpoint holds the whole state pytree (parameters, optimiser states, slow critic, return
statistics, step counters, RNG key: ``args.StandardSave``) and a JSON side record (env steps,
episode counters, the replay position, anything the host loop needs: ``args.JsonSave``).

Saves are atomic: orbax writes into a temporary directory and renames it when complete, so a
run killed mid-save leaves every earlier checkpoint intact (the partial one is ignored and
cleaned up). Saves may run asynchronously; :meth:`Checkpointer.close` waits for them.

Damage after the save is caught at restore: every save stores a sha256 of each state leaf (its
dtype, shape and bytes) in the side record, and :meth:`Checkpointer.restore` compares the
restored arrays with it. A truncated file fails inside orbax / TensorStore, a flipped bit
either fails there or changes a value and fails the checksum; both raise
:class:`CheckpointError` naming the checkpoint and what failed, so a caller can fall back to an
older checkpoint (:meth:`Checkpointer.restore_newest`). Checkpoints written before the checksum
existed restore unchecked.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)

INTEGRITY_KEY = "integrity"
"""Key of the side record that holds the state checksums (reserved: callers may not use it)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored: unreadable, truncated, or failing its checksum."""


def _leaf_bytes(leaf: Any) -> np.ndarray:
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.ascontiguousarray(np.asarray(leaf))


def state_checksums(state: Any) -> dict[str, str]:
    """sha256 of each leaf of a state pytree (over dtype, shape and bytes), by leaf path.

    Args:
        state: a pytree of arrays (device or host).

    Returns:
        ``{jax.tree_util.keystr(path): hex digest}``.
    """
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    host = jax.device_get([leaf for _, leaf in leaves])
    out = {}
    for (path, _), leaf in zip(leaves, host, strict=True):
        array = _leaf_bytes(leaf)
        digest = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
        digest.update(array.reshape(-1).view(np.uint8).data if array.size else b"")
        out[jax.tree_util.keystr(path)] = digest.hexdigest()
    return out


def error_line(err: BaseException, limit: int = 400) -> str:
    """An exception as one short line for a message: its root cause (orbax wraps the
    TensorStore error that names the array and the file in a generic one), whitespace folded."""
    root, seen = err, {id(err)}
    while True:
        cause = root.__cause__ if root.__cause__ is not None else root.__context__
        if cause is None or (root.__cause__ is None and root.__suppress_context__):
            break
        if id(cause) in seen:
            break
        seen.add(id(cause))
        root = cause
    text = " ".join(str(root).split())
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(root).__name__}: {text}" if text else type(root).__name__


class Checkpointer:
    """Save every N steps, keep the last k, restore the latest.

    Args:
        directory: where checkpoints live (created if missing); each is a subdirectory named by
            its step.
        save_every: save only on steps that are multiples of this (``force`` overrides).
        keep: how many of the newest checkpoints to keep.
        read_only: open for restoring only (a reader beside a live writer): nothing is
            created, and :meth:`save` refuses. (Not orbax's ``read_only``, which logs three
            warnings per open; a manager that never saves writes nothing.)
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        save_every: int = 1,
        keep: int = 3,
        read_only: bool = False,
    ):
        if save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {save_every}")
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = os.path.abspath(os.fspath(directory))
        self.save_every = save_every
        # The interval is checked here, not by orbax (which always saves the first step).
        self.read_only = read_only
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, save_interval_steps=1, create=not read_only
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "record")
        )

    def save(
        self, step: int, state: Any, record: dict[str, Any] | None = None, *, force: bool = False
    ) -> bool:
        """Save ``state`` (a pytree of arrays) and a JSON-serialisable ``record`` at ``step``.

        Returns:
            True if a save was started (``step`` is a multiple of ``save_every``, or ``force``).
        """
        if self.read_only:
            raise ValueError(f"{self.directory} was opened read-only; it cannot save")
        if not force and step % self.save_every != 0:
            return False
        record = dict(record or {})
        if INTEGRITY_KEY in record:
            raise ValueError(f"record key {INTEGRITY_KEY!r} is reserved for the checksums")
        record[INTEGRITY_KEY] = {"state_sha256": state_checksums(state)}
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record)
        )
        return bool(self._manager.save(int(step), args=args, force=force))

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Steps of all kept checkpoints, oldest first."""
        return sorted(self._manager.all_steps())

    def step_directory(self, step: int) -> Path:
        """Where the checkpoint of ``step`` lives."""
        return Path(self.directory) / str(int(step))

    def restore(self, target: Any, step: int | None = None) -> tuple[Any, dict[str, Any]] | None:
        """Restore a checkpoint into the structure of ``target``, checking its checksums.

        Args:
            target: a state pytree with the right structure, shapes and dtypes (e.g. a freshly
                initialised one, or ``jax.eval_shape`` of the initialiser).
            step: which checkpoint; the latest when None.

        Returns:
            (state, record), or None if there is no checkpoint.

        Raises:
            CheckpointError: the checkpoint cannot be read or a restored leaf differs from the
                checksum saved with it; the message names the directory and what failed.
        """
        self._manager.wait_until_finished()
        if step is None:
            step = self._manager.latest_step()
            if step is None:
                return None
        where = self.step_directory(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        try:
            restored = self._manager.restore(
                int(step),
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), record=ocp.args.JsonRestore()
                ),
            )
        except Exception as err:  # orbax and TensorStore raise many types on damaged files
            raise CheckpointError(f"{where} is unreadable: {error_line(err)}") from err
        state, record = restored["state"], dict(restored["record"] or {})
        saved = record.pop(INTEGRITY_KEY, {}).get("state_sha256")
        if saved is not None:
            now = state_checksums(state)
            bad = sorted(name for name in set(saved) | set(now) if saved.get(name) != now.get(name))
            if bad:
                more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
                raise CheckpointError(
                    f"{where / 'state'} fails its checksum: leaf {bad[0]}{more} differs from "
                    "what was saved (a damaged file)"
                )
        return state, record

    def read_record(self, step: int) -> dict[str, Any]:
        """The side record of checkpoint ``step`` alone (no state read, no checksum).

        Raises:
            CheckpointError: the record cannot be read.
        """
        self._manager.wait_until_finished()
        try:
            restored = self._manager.restore(
                int(step), args=ocp.args.Composite(record=ocp.args.JsonRestore())
            )
        except Exception as err:  # orbax raises many types on damaged files
            raise CheckpointError(
                f"{self.step_directory(step)}'s record is unreadable: {error_line(err)}"
            ) from err
        record = dict(restored["record"] or {})
        record.pop(INTEGRITY_KEY, None)
        return record

    def restore_newest(
        self, target: Any, accept: Callable[[int, Any, dict[str, Any]], Any] | None = None
    ) -> tuple[int, Any, dict[str, Any], Any, list[tuple[int, str]]] | None:
        """Restore the newest checkpoint that restores (and that ``accept`` takes).

        Each checkpoint that fails is named in one warning line and skipped, never deleted.

        Args:
            target: as for :meth:`restore`.
            accept: optional ``(step, state, record) -> value``, called on a restored
                checkpoint; raising :class:`ValueError` rejects it like a damaged one (e.g. its
                paired replay file is damaged).

        Returns:
            ``(step, state, record, accepted value, skipped)`` with ``skipped`` the
            ``(step, reason)`` of every newer checkpoint that failed; None if there are no
            checkpoints.

        Raises:
            CheckpointError: no checkpoint restores; the message names the directory and each
                checkpoint's failure.
        """
        steps = self.all_steps()
        if not steps:
            return None
        skipped: list[tuple[int, str]] = []
        for step in reversed(steps):
            try:
                state, record = self.restore(target, step)  # type: ignore[misc]
                value = accept(step, state, record) if accept is not None else None
            except ValueError as err:  # CheckpointError, or a rejection by ``accept``
                reason = " ".join(str(err).split())
                log.warning("skipping checkpoint %d: %s", step, reason)
                skipped.append((step, reason))
                continue
            return step, state, record, value, skipped
        raise CheckpointError(
            f"no checkpoint in {self.directory} restores: "
            + "; ".join(f"{step}: {reason}" for step, reason in skipped)
        )

    def set_aside(self, step: int, directory: str | os.PathLike) -> Path:
        """Moves a (damaged) checkpoint out of the way, never deleting it.

        The next save of ``step`` would otherwise collide with it, and keep-k pruning would
        count it. Returns its new path, ``directory/<step>-<time>``.
        """
        self._manager.wait_until_finished()
        dest = Path(directory) / f"{int(step)}-{time.strftime('%Y%m%d-%H%M%S')}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.step_directory(step)), str(dest))
        self._manager.reload()
        return dest

    def wait_until_finished(self) -> None:
        """Block until pending (asynchronous) saves are on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves, then release the manager."""
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
