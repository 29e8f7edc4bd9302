"""One writer per run directory (host world: files, processes).

``hanoiworld train`` holds an exclusive ``fcntl.flock`` on ``<run_dir>/.lock`` from the moment it
opens the run directory until it returns. The kernel releases a flock when the process that
holds it dies (``kill -9``, a crash, a lost node on a local disk), so a crashed run never leaves
the directory stuck: the next ``train --resume`` takes the lock over. The file itself stays (while
held it names the holder: pid, host, start time; a clean release empties it); deleting it while
another process opens it would let two writers in, so it is never removed.

Readers (``hanoiworld evaluate --run-dir``) take no lock: every file a reader opens is replaced
atomically by the writer (orbax renames finished checkpoints into place; queue and JSON files
are renamed over), so a reader sees a complete old or a complete new file.

On a file system without flock support (some network and parallel file systems) the lock is
skipped with one warning: the run works, unprotected against a second writer.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

LOCK_FILE = ".lock"


class RunDirectoryError(RuntimeError):
    """A run directory that cannot be used as asked (``hanoiworld`` prints one ``error:`` line):
    another writer holds it, or a write into it failed."""


class RunLockedError(RunDirectoryError):
    """Another live process is training in this run directory."""


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "another process (no details in the lock file)"
    started = holder.get("started")
    when = (
        time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started))
        if isinstance(started, int | float)
        else "?"
    )
    return f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} (since {when})"


class RunLock:
    """An exclusive lock on a run directory, held by one live process.

    Args:
        run_dir: the run directory (must exist).

    Raises (on :meth:`acquire`):
        RunLockedError: a live process holds the lock; the message names its pid and host.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def read_holder(self) -> dict[str, Any]:
        """What the lock file says about its last holder (empty if unreadable)."""
        try:
            holder = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}
        return holder if isinstance(holder, dict) else {}

    def acquire(self) -> RunLock:
        """Takes the lock (without waiting); a lock left by a dead process is taken over."""
        import fcntl

        if self._fd is not None:
            return self
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise RunDirectoryError(
                f"cannot open the lock file {self.path}: {err.strerror} (is the run directory "
                "writable?)"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise RunLockedError(
                    f"run directory {self.path.parent} is being trained by "
                    f"{_describe(self.read_holder())}; wait for it to finish or stop it, or "
                    "choose another --run-dir (`hanoiworld evaluate --run-dir` may read it "
                    "meanwhile)"
                ) from None
            log.warning(
                "cannot lock %s (%s): this file system has no flock; the run is not "
                "protected against a second writer",
                self.path,
                err.strerror,
            )
            return self
        # A clean release empties the file: a record left in it is a holder that died.
        previous = self.read_holder()
        if previous.get("pid") is not None:
            log.warning(
                "taking over the lock of %s, which stopped without releasing it",
                _describe(previous),
            )
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Releases the lock (closing the file releases the flock); the file stays, empty."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass  # a full or read-only disk: the record stays; the flock is released anyway
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
