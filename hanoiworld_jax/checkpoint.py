"""Checkpoints of the complete train state with orbax (host world: file I/O).

One :class:`Checkpointer` per run directory wraps ``orbax.checkpoint.CheckpointManager``: each
checkpoint holds the whole state pytree (parameters, optimiser states, slow critic, return
statistics, step counters, RNG key: ``args.StandardSave``) and a JSON side record (env steps,
episode counters, the replay position, anything the host loop needs: ``args.JsonSave``).

Saves are atomic: orbax writes into a temporary directory and renames it when complete, so a
run killed mid-save leaves every earlier checkpoint intact (the partial one is ignored and
cleaned up). Saves may run asynchronously; :meth:`Checkpointer.close` waits for them.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """Save every N steps, keep the last k, restore the latest.

    Args:
        directory: where checkpoints live (created if missing); each is a subdirectory named by
            its step.
        save_every: save only on steps that are multiples of this (``force`` overrides).
        keep: how many of the newest checkpoints to keep.
    """

    def __init__(self, directory: str | os.PathLike, *, save_every: int = 1, keep: int = 3):
        if save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {save_every}")
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = os.path.abspath(os.fspath(directory))
        self.save_every = save_every
        # The interval is checked here, not by orbax (which always saves the first step).
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=1, create=True)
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
        if not force and step % self.save_every != 0:
            return False
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(dict(record or {}))
        )
        return bool(self._manager.save(int(step), args=args, force=force))

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Steps of all kept checkpoints, oldest first."""
        return sorted(self._manager.all_steps())

    def restore(self, target: Any, step: int | None = None) -> tuple[Any, dict[str, Any]] | None:
        """Restore a checkpoint into the structure of ``target``.

        Args:
            target: a state pytree with the right structure, shapes and dtypes (e.g. a freshly
                initialised one, or ``jax.eval_shape`` of the initialiser).
            step: which checkpoint; the latest when None.

        Returns:
            (state, record), or None if there is no checkpoint.
        """
        self._manager.wait_until_finished()
        if step is None:
            step = self._manager.latest_step()
            if step is None:
                return None
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        restored = self._manager.restore(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), record=ocp.args.JsonRestore()
            ),
        )
        return restored["state"], dict(restored["record"] or {})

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
