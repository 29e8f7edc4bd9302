"""Keep a grid's results small enough to commit: each finished run's records, no weights.

A grid run directory holds checkpoints, the replay queue and videos (tens of MB per run) next
to the few records its tables and curves are made of. :func:`archive_grid` copies only those
records of every finished run into ``dest/runs/<agent>_<task>_seed<s>/`` with the same layout,
so that ``paper_grid.py --report-only --out DEST`` rebuilds the same tables and curves from
the archive, and a later grid given ``--out`` on a copy of it skips the archived runs (a run is
finished when its ``eval/summary.json`` and ``timings.json`` exist, :func:`run_finished`).

Kept per run (whatever of it exists): ``config.json``, ``meta.json``, ``timings.json``,
``report.md``; ``eval/`` and ``eval_selected/`` (``episodes.jsonl``, ``summary.json``,
``summary.md``); ``curve/update_*/`` (the same three); ``metrics.jsonl`` with its ``train``
records thinned to one in ``train_every`` (the evaluation, episode and action records whole);
``reward_calibration.json``, the summary of the run's ``reward_calibration.npz``;
``selected.json`` where the run has a selected checkpoint (its update: without it a run whose
selected checkpoint is the final one, so with no ``eval_selected/``, would drop out of the
selected rows).
Archiving is idempotent: a run already archived is copied again (its records only grow).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

FINISHED_FILES = ("eval/summary.json", "timings.json")
"""What a finished run holds: the final evaluation, and ``timings.json``, which ``train``
writes after the selected checkpoint's evaluation. A run killed during that evaluation has the
first only; counted as finished, it was skipped by the grid and archived with its selected
checkpoint taken for the final one."""


def run_finished(run_dir: str | Path) -> bool:
    """Whether the run at ``run_dir`` finished (every one of :data:`FINISHED_FILES`)."""
    return all((Path(run_dir) / name).exists() for name in FINISHED_FILES)


RUN_FILES = ("config.json", "meta.json", "timings.json", "report.md")
"""Top-level records of a run that the archive keeps."""
EVAL_DIRS = ("eval", "eval_selected")
"""Evaluation folders of a run (the final and the selected checkpoint's)."""
EVAL_FILES = ("episodes.jsonl", "summary.json", "summary.md")
"""Files kept from each evaluation folder (no video)."""
CALIBRATION_SUMMARY = "reward_calibration.json"
"""The reward head's calibration summary the archive writes from a run's
``reward_calibration.npz`` (:func:`hanoiworld_jax.training.curves.calibration_summary`)."""


def _copy_if_exists(src: Path, dst: Path) -> None:
    if src.is_file():
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def thin_metrics(src: Path, dst: Path, train_every: int) -> None:
    """Copies ``metrics.jsonl`` keeping every record but ``train`` ones, of which one in
    ``train_every`` (and the last). A torn last line (a killed run) is dropped."""
    kept: list[str] = []
    train: list[str] = []
    for line in src.read_text().splitlines():
        try:
            kind = json.loads(line).get("kind")
        except json.JSONDecodeError:
            continue
        if kind == "train":
            train.append(line)
            if (len(train) - 1) % train_every == 0:
                kept.append(line)
        else:
            kept.append(line)
    if train and (len(train) - 1) % train_every != 0:
        kept.append(train[-1])  # the last train record: where the run ended
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(".jsonl.tmp")
    tmp.write_text("\n".join(kept) + ("\n" if kept else ""))
    tmp.replace(dst)


def archive_run(run_dir: Path, dest: Path, *, train_every: int = 5) -> Path:
    """Copies one run's records (module docstring) to ``dest`` (its run directory there)."""
    # Imported here, not at the top: importing hanoiworld_jax.training loads jax (seconds),
    # and importing this module should stay cheap.
    from hanoiworld_jax.training.selection import SELECTED_RECORD, has_selected, selected_update

    run_dir, dest = Path(run_dir), Path(dest)
    for name in RUN_FILES:
        _copy_if_exists(run_dir / name, dest / name)
    for folder in EVAL_DIRS:
        for name in EVAL_FILES:
            _copy_if_exists(run_dir / folder / name, dest / folder / name)
    curve = run_dir / "curve"
    if curve.is_dir():
        for point in sorted(p for p in curve.iterdir() if p.is_dir()):
            for name in EVAL_FILES:
                _copy_if_exists(point / name, dest / "curve" / point.name / name)
    if has_selected(run_dir):
        dest.mkdir(parents=True, exist_ok=True)
        record = {"update": selected_update(run_dir)}
        (dest / SELECTED_RECORD).write_text(json.dumps(record) + "\n")
    if (run_dir / "metrics.jsonl").is_file():
        thin_metrics(run_dir / "metrics.jsonl", dest / "metrics.jsonl", train_every)
    calibration = run_dir / "reward_calibration.npz"
    if calibration.is_file():
        # The replayed steps themselves stay behind (tens of kB a run); their summary is what
        # the grid's diagnostics table reads.
        from hanoiworld_jax.training.curves import calibration_summary

        with np.load(calibration) as data:
            summary = calibration_summary(dict(data))
        dest.mkdir(parents=True, exist_ok=True)
        (dest / CALIBRATION_SUMMARY).write_text(json.dumps(summary, indent=1))
    else:  # an archive of an archive
        _copy_if_exists(run_dir / CALIBRATION_SUMMARY, dest / CALIBRATION_SUMMARY)
    return dest


def archive_grid(out: Path, dest: Path, *, train_every: int = 5) -> list[Path]:
    """Archives every finished run of the grid at ``out`` into ``dest``; returns their archive
    directories. Unfinished runs (not :func:`run_finished`) are left out.

    Raises:
        FileNotFoundError: ``out`` holds no ``runs/`` folder (not a grid directory).
        ValueError: ``dest`` is ``out`` itself.
    """
    out, dest = Path(out), Path(dest)
    if not (out / "runs").is_dir():
        raise FileNotFoundError(f"{out} holds no runs/ folder: pass the --out of a grid run")
    if dest.resolve() == out.resolve():
        raise ValueError(f"archive destination {dest} is the grid itself: choose another folder")
    archived = []
    for run_dir in sorted(p for p in (out / "runs").iterdir() if p.is_dir()):
        if run_finished(run_dir):
            archived.append(
                archive_run(run_dir, dest / "runs" / run_dir.name, train_every=train_every)
            )
    for name in ("grid_status.json",):
        _copy_if_exists(out / name, dest / name)
    return archived
