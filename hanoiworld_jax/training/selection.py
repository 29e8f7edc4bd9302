"""Checkpoint selection on the learning curve (host): keep the agent of the best curve point.

An RSSM agent's greedy policy can reach a good driver and lose it again a few hundred updates
later (the long preset on highway-fast met the learning bar at 3 of 15 curve points, then
learnt to tailgate). The final checkpoint is what the run ends with; the *selected* one is the
state at the best evaluation during training, chosen on the curve's own held-out seeds
(``curve_seed``), never on the final evaluation's (``eval_seed``). Selecting on one set of
seeds and reporting on another is early stopping on a validation set: both the final and the
selected agent are evaluated and reported, side by side.

Best (:func:`curve_rank`): the lowest collision rate (where the task reports crashes), then
the highest mean return; an earlier point wins a tie. The selected state is a checkpoint of
the whole train state in ``<run_dir>/selected/<update>/`` (one kept, saved atomically like the
run's own), its side record holding the curve point. A resumed run reads it back and goes on
comparing against it.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SELECTED_DIR = "selected"
"""Run-directory folder of the selected checkpoint: ``selected/<update>/``."""
SELECTED_EVAL_DIR = "eval_selected"
"""Run-directory folder of the selected checkpoint's final evaluation (``eval/``'s seeds)."""
SELECTED_RECORD = "selected.json"
"""An archived run's note that it had a selected checkpoint (``{"update": N}``, N None where
unreadable): the archive keeps no weights, so no ``selected/``, and without the note a run whose
selected checkpoint is the final one (it has no ``eval_selected/``) would drop out of the
selected rows (:mod:`hanoiworld_jax.archive`)."""


def has_selected(run_dir: str | Path) -> bool:
    """Whether a run (``selected/``) or its archive (:data:`SELECTED_RECORD`) has a selected
    checkpoint; without ``eval_selected/`` it is then the final one."""
    run_dir = Path(run_dir)
    return (run_dir / SELECTED_DIR).is_dir() or (run_dir / SELECTED_RECORD).is_file()


def selected_update(run_dir: str | Path) -> int | None:
    """The update of a run's selected checkpoint, from its archive's :data:`SELECTED_RECORD`
    or its ``selected/`` checkpoint's record; None where there is none or it is unreadable."""
    run_dir = Path(run_dir)
    record = run_dir / SELECTED_RECORD
    if record.is_file():
        try:
            update = json.loads(record.read_text()).get("update")
        except (OSError, ValueError, AttributeError):
            return None
        return None if update is None else int(update)
    if not (run_dir / SELECTED_DIR).is_dir():
        return None
    selection = CurveSelection(run_dir, read_only=True)
    try:
        return selection.update
    finally:
        selection.close()


def curve_rank(point: dict[str, Any]) -> tuple[float, float]:
    """The ordering key of a curve point (bigger is better): (−collision rate, mean return).

    Args:
        point: an ``eval`` record (``reward``, ``collision_rate`` when the task reports crashes).
    """
    collision = point.get("collision_rate")
    reward = point.get("reward")
    return (
        -float(collision) if collision is not None else 0.0,
        float(reward) if reward is not None and math.isfinite(reward) else -math.inf,
    )


class CurveSelection:
    """The run's selected checkpoint: offered every curve point, it keeps the best.

    Args:
        run_dir: the run directory.
        read_only: open for reading (``evaluate --run-dir DIR --checkpoint selected``).
    """

    def __init__(self, run_dir: str | Path, *, read_only: bool = False) -> None:
        from hanoiworld_jax.checkpoint import Checkpointer

        self.directory = Path(run_dir) / SELECTED_DIR
        self.checkpointer = Checkpointer(self.directory, keep=1, read_only=read_only)
        self.point: dict[str, Any] | None = None
        step = self.checkpointer.latest_step()
        if step is not None:
            try:
                self.point = self.checkpointer.read_record(step).get("curve_point")
            except ValueError as err:  # a damaged record: the next curve point replaces it
                log.warning("ignoring the selected checkpoint %d: %s", step, err)

    @property
    def update(self) -> int | None:
        """The update of the selected checkpoint, or None before the first curve point."""
        return None if self.point is None else int(self.point["updates"])

    def offer(self, state: Any, point: dict[str, Any]) -> bool:
        """Keeps ``state`` if ``point`` (its curve point, with ``updates``) beats the selected
        one; returns whether it did. The save is complete on disk when this returns."""
        if self.point is not None and curve_rank(point) <= curve_rank(self.point):
            return False
        step = int(point["updates"])
        self.checkpointer.save(step, state, {"curve_point": dict(point)}, force=True)
        self.checkpointer.wait_until_finished()
        self.point = dict(point)
        log.info("update %d is the best curve point so far: selected", step)
        return True

    def restore(self, target: Any) -> tuple[Any, dict[str, Any]]:
        """(state, curve point) of the selected checkpoint, into the structure of ``target``.

        Raises:
            FileNotFoundError: the run has no selected checkpoint (no evaluation during
                training ran: ``eval_every`` 0).
            CheckpointError: it is damaged.
        """
        step = self.checkpointer.latest_step()
        if step is None:
            raise FileNotFoundError(
                f"{self.directory} holds no selected checkpoint: the run made no evaluation "
                "during training (eval_every 0); evaluate its final checkpoint instead "
                "(--checkpoint final)"
            )
        state, record = self.checkpointer.restore(target, step)  # type: ignore[misc]
        return state, dict(record.get("curve_point") or {"updates": step})

    def close(self) -> None:
        self.checkpointer.close()
