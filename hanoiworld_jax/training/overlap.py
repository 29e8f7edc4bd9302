"""Collection overlapped with training, ``hanoiworld train --overlap`` (host: threads).

The serial loop (:mod:`hanoiworld_jax.training.loop`) alternates one collect chunk and the
updates it allows. Here a collector thread steps the envs for chunk k+1 while the learner (the
calling thread) trains on the steps of chunks <= k, as Sebulba/cleanba split actors and
learner. On CPU this pays because highway-env steps in Python, holding the GIL, while XLA's
train step releases it::

    collector | chunk k+1, params of update target(k-1) | idle | chunk k+2, params target(k)
    learner   |   updates target(k-1) .. target(k)   | wait |   updates .. target(k+1)

The rules, and why:

- **One chunk in flight at most.** Its steps enter the queue as they are collected (the queue
  is thread-safe: one lock per method, :mod:`hanoiworld_jax.replay`), but the run's counters
  take them only when this thread joins the chunk. :func:`~.loop.update_target` reads those
  counters (and the queue length at that join), so the learner never runs ahead of the train
  ratio for the env steps counted: it waits for the chunk instead.
- **Batches hold counted steps only.** The prefetcher samples each batch from the queue's
  per-stream counts when the counters last took a chunk (:class:`~hanoiworld_jax.replay.
  Prefetcher`'s ``visible``), never from the part of the chunk in flight that the collector
  thread has written so far: what that part is depends on thread timing, so batches drawn
  from it made two runs of the same seed differ from the tenth update on. With the snapshot
  the batches, and so the run, are the same every time (tests/test_overlap.py).
- **The collector is never more than one chunk ahead of the serial loop.** A chunk starts
  only once the learner has reached the target of the steps counted before the last chunk, so
  the update/env-step relation is the serial loop's shifted by one chunk, and the number of
  updates at the end (the target of the final env steps) is the serial loop's exactly.
- **A chunk acts with a copy of the learner's parameters** taken when it starts (the train step
  donates the state's buffers, which the act function must not read afterwards): at most one
  chunk old. The lag is logged.
- **Checkpoints join the chunk first**, so the queue file saved with a checkpoint holds exactly
  the steps its counters say, and ``--resume`` loses no completed update. An evaluation during
  training joins it too: its envs are its own, but they render in this process, beside an
  in-process collector env (``num_envs`` 1), and pygame is not thread-safe.
- **An error in the collector thread stops the run** with that error, raised here before the
  next update. Nothing is saved after it (the queue may hold part of the failed chunk:
  :attr:`~.loop.Run.chunk_in_flight`), so the last checkpoint is the one to resume. Ctrl-C
  joins the chunk in flight, then the run saves as the serial loop does (a second Ctrl-C
  while that chunk finishes stops without saving).

Metrics: one ``kind: "overlap"`` record per joined chunk (at its env step), and a last one
when the learner has trained on the whole budget: ``params_version`` (the update the chunk's
parameters are from), ``params_lag`` (updates the learner made while it collected),
``replay_ratio`` (replayed steps per env step after the warm-up so far, against
``train_ratio``: one chunk behind it while collecting, equal to it, up to the rounding of the
update count, in the last record), and the cumulative idle seconds of both sides,
``learner_wait_s`` (waiting
for a chunk) and ``collector_wait_s`` (waiting for the learner to allow the next chunk); both
are in ``timings.json`` too (``learner_wait``, ``collector_wait``). ``seconds/collect`` is the
collector thread's busy time there, so it overlaps ``seconds/train``.
"""

from __future__ import annotations

import functools
import queue as queue_lib
import threading
import time
from typing import Any

from hanoiworld_jax.training.collection import PolicySpec
from hanoiworld_jax.training.loop import (
    Run,
    _say,
    chunk_plan,
    open_prefetcher,
    record_chunk,
    show_progress,
    train_update,
    update_target,
)


class CollectorThread:
    """One collect chunk at a time of a collection backend, in a daemon thread.

    :meth:`start` hands it a chunk, :meth:`join` waits for it and returns its result (or
    raises the thread's error), :meth:`close` stops the thread once its chunk is done.

    Args:
        collection: the run's backend (``collect(spec, params, calls, params_version)``).
    """

    def __init__(self, collection: Any) -> None:
        self._collection = collection
        self._jobs: queue_lib.Queue = queue_lib.Queue()
        self._results: queue_lib.Queue = queue_lib.Queue()
        self.idle_seconds = 0.0
        """Seconds the thread waited for its next chunk after finishing one."""
        self.error: BaseException | None = None
        """The exception its last chunk raised (the thread has stopped), or None."""
        self._thread = threading.Thread(target=self._work, name="collector", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        finished = None
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if finished is not None:
                self.idle_seconds += time.perf_counter() - finished
            spec, params, calls, version = job
            t0 = time.perf_counter()
            try:
                result = self._collection.collect(spec, params, calls, params_version=version)
            except BaseException as err:  # noqa: BLE001 - handed to the learner, not swallowed
                self.error = err
                self._results.put((None, err, time.perf_counter() - t0))
                return
            finished = time.perf_counter()
            self._results.put((result, None, finished - t0))

    def start(self, spec: PolicySpec, params: Any, calls: int, version: int) -> None:
        """Hands the thread a chunk of ``calls`` policy calls (``params`` of update
        ``version``; None for the warm-up's random policy, which reads none)."""
        self._jobs.put((spec, params, calls, version))

    def join(self) -> tuple[Any, float, float]:
        """Waits for the chunk handed out last.

        Returns:
            (its ``CollectResult``, its seconds of collection, the seconds waited here).

        Raises:
            The chunk's exception (a ``RuntimeError`` from it when it was not an
            ``Exception``, e.g. an interrupt of that thread).
        """
        t0 = time.perf_counter()
        while True:
            try:
                # A timeout, so that Ctrl-C interrupts the wait.
                result, err, seconds = self._results.get(timeout=0.1)
                break
            except queue_lib.Empty:
                if not self._thread.is_alive() and self._results.empty():
                    raise RuntimeError("the collector thread stopped without a result") from None
        if err is not None:
            if isinstance(err, Exception):
                raise err
            raise RuntimeError(f"the collector thread stopped: {err!r}") from err
        return result, seconds, time.perf_counter() - t0

    def close(self) -> None:
        """Stops the thread, after the chunk it may be collecting (an env is never closed
        under it)."""
        self._jobs.put(None)
        while self._thread.is_alive():
            self._thread.join(timeout=0.1)


def _param_copy(params: Any) -> Any:
    """A copy of ``params`` in buffers of its own: the next train step donates the state's
    (XLA:CPU really frees donated buffers). One jitted call for the whole tree: ``jnp.copy``
    leaf by leaf would compile one program per leaf shape."""
    import jax

    return jax.block_until_ready(_copy_tree()(params))


@functools.cache
def _copy_tree() -> Any:
    import jax
    import jax.numpy as jnp

    return jax.jit(lambda tree: jax.tree.map(jnp.copy, tree))


class OverlapLoop:
    """The collect and update phases of one run at once (the module docstring's rules).

    Args:
        run: the opened run (:func:`~.loop.open_run`); its counters may be a resumed run's.
    """

    def __init__(self, run: Run) -> None:
        self.run = run
        self.worker = CollectorThread(run.collector)
        self.chunk: tuple[PolicySpec, int, int] | None = None
        """The chunk in flight: (its policy, its policy calls, its params version)."""
        self.stored = len(run.queue)
        """The queue's length when the counters last took a chunk (what the learner may use)."""
        self.counted = run.queue.counts()
        """The queue's per-stream counts then: the snapshot the batches are sampled from."""
        # On resume, the target before the last chunk (the serial loop, and this one, save
        # with the learner at least there), so the first chunk starts at once.
        last_chunk = run.sched.collect_chunk * run.sched.num_envs
        self.gate = update_target(
            run,
            env_steps=max(run.counters.env_steps - last_chunk, 0),
            stored=max(self.stored - last_chunk, 0),
        )
        """The updates the learner must reach before the next chunk may start."""
        self.prefetch: Any = None
        self.last_chunk: tuple[int, int] | None = None
        """(params version, params lag) of the chunk joined last (the final record's)."""
        run.timings.setdefault("learner_wait", 0.0)
        run.timings.setdefault("collector_wait", 0.0)

    def target(self) -> int:
        """The updates the train ratio allows for the steps counted so far."""
        return update_target(self.run, stored=self.stored)

    def run_to_end(self) -> None:
        """Collects the env-step budget and trains to the target of all of it."""
        run, counters = self.run, self.run.counters
        while True:
            if self.worker.error is not None:
                self.join_chunk()  # raises the collector's error now, not a chunk later
            if self.chunk is None and not run.done and counters.updates >= self.gate:
                self.start_chunk()
            if counters.updates < self.target():
                if self.prefetch is None:  # only once the queue holds a sequence
                    self.prefetch = open_prefetcher(run, visible=lambda: self.counted)
                train_update(
                    run,
                    self.prefetch,
                    before_checkpoint=self.join_chunk,
                    before_eval=self.join_chunk,
                )
            elif self.chunk is not None:
                self.join_chunk()  # the learner waits for data (learner_wait)
            else:
                if self.last_chunk is not None:
                    self._log(*self.last_chunk)  # the ratio achieved over the whole budget
                return

    def start_chunk(self) -> None:
        """Hands the collector the next chunk, with a copy of the learner's parameters."""
        run = self.run
        spec, calls = chunk_plan(run)
        params = None if spec.kind == "random" else _param_copy(run.state.params)
        run.chunk_in_flight = True
        self.worker.start(spec, params, calls, run.counters.updates)
        self.chunk = (spec, calls, run.counters.updates)

    def join_chunk(self) -> None:
        """Waits for the chunk in flight (if any) and counts it; logs the ``overlap`` record."""
        if self.chunk is None:
            return
        run = self.run
        result, seconds, waited = self.worker.join()
        spec, calls, version = self.chunk
        self.chunk = None
        gate = self.target()  # before the counters take the chunk: the next one waits for it
        record_chunk(run, spec, calls, result, seconds)
        self.stored = len(run.queue)  # no chunk in flight: every stored step is counted
        self.counted = run.queue.counts()
        run.chunk_in_flight = False
        self.gate = gate
        run.timings["learner_wait"] += waited
        run.timings["collector_wait"] = self.worker.idle_seconds
        self.last_chunk = (version, run.counters.updates - version)
        self._log(*self.last_chunk)
        show_progress(run)

    def _log(self, version: int, lag: int) -> None:
        run, counters = self.run, self.run.counters
        replayed = counters.updates * run.agent.cfg.batch_size * run.agent.cfg.seq_len
        after_warmup = counters.env_steps - run.sched.warmup_steps
        run.logger.write(
            counters.env_steps,
            {
                "updates": float(counters.updates),
                "update_target": float(self.target()),
                "params_version": float(version),
                "params_lag": float(lag),
                "replay_ratio": replayed / after_warmup if after_warmup > 0 else 0.0,
                "train_ratio": float(run.sched.train_ratio),
                "learner_wait_s": run.timings["learner_wait"],
                "collector_wait_s": run.timings["collector_wait"],
            },
            kind="overlap",
        )

    def finish_after_interrupt(self) -> None:
        """Ctrl-C: joins the chunk in flight so that the run's save is consistent."""
        if self.chunk is not None and self.worker.error is None:
            _say(
                f"interrupted: finishing the collect chunk in flight ({self.chunk[1]} policy "
                "calls) before saving; Ctrl-C again to stop without saving"
            )
            self.join_chunk()

    def close(self) -> None:
        """Stops the prefetch and collector threads (the latter after its chunk)."""
        if self.prefetch is not None:
            self.prefetch.close()
        self.worker.close()


def train_overlapped(run: Run) -> None:
    """Phases 2 and 3 with ``--overlap``: collection in a thread, training here, until the
    env-step budget is collected and trained on. Leaves no chunk in flight on return or on
    Ctrl-C (re-raised for :func:`~.loop.train` to save), so a checkpoint after it is
    consistent; after any other error the run saves nothing."""
    loop = OverlapLoop(run)
    try:
        try:
            loop.run_to_end()
        except KeyboardInterrupt:
            loop.finish_after_interrupt()
            raise
    finally:
        loop.close()
