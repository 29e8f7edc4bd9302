"""Atomic writes of files and directories (host): a kill never leaves half an output.

The files are synced to disk before the rename that publishes them, so a power loss or a
crash of the machine either leaves the old output or the new one complete, never a new
directory of empty or short files (which some file systems show after a rename of unsynced
data). A write that fails (no space left, permission denied) raises and leaves the old output.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _fsync_tree(root: Path) -> None:
    """fsync every file under ``root``, then the directories (where the platform allows)."""
    for directory, _, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(directory, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for directory, _, _ in os.walk(root):
        fsync_directory(directory)


def fsync_directory(directory: str | os.PathLike) -> None:
    """Makes the renames in ``directory`` durable (a no-op where the platform refuses)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a directory; the rename stays atomic
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary sibling directory that replaces ``path`` when the block succeeds.

    On an exception the temporary directory is removed and ``path`` is untouched. A directory
    cannot be renamed over a non-empty one, so an existing ``path`` is first moved aside: at
    every moment ``path`` holds either the old or the new complete directory (or, for an
    instant between two renames, none).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        _fsync_tree(tmp)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rename(path, old / path.name)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
        fsync_directory(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
