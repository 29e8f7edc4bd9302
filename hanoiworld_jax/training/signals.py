"""SIGTERM as Ctrl-C for a run: ``kill PID`` (or a cluster scheduler's preemption) saves first.

A background job started from a shell (``nohup hanoiworld train ... &``) ignores SIGINT, so
Ctrl-C cannot reach it; ``kill`` sends SIGTERM, whose default action ends the process at once,
losing every update since the last periodic checkpoint. Under :func:`terminate_as_interrupt`
SIGTERM raises KeyboardInterrupt in the main thread instead, and the train loop's Ctrl-C path
saves a checkpoint with its paired queue file before exiting (exit status 130).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


def _raise_interrupt(signum: int, frame: object) -> None:
    del frame
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt; the previous handler comes back after.

    Only the main thread can set signal handlers: called from another thread (a Ray actor, a
    test runner's worker thread) it changes nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
