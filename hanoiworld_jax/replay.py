"""Bounded transition queue and its prefetch thread (host world: NumPy, threads, files).

The queue holds consecutive steps per *stream* (one stream per collector environment) in
preallocated ring buffers, in the step convention of :mod:`hanoiworld_jax.types`: the
observation o_t (``frame`` and/or ``embed``), the action a_t chosen at o_t, the reward that led
to o_t, and the ``is_first`` / ``is_last`` / ``is_terminal`` flags.

Sampling draws ``[B, T, ...]`` windows of T consecutive steps of one stream, uniformly over every
valid window. A window may cross an episode boundary (the RSSM resets on ``is_first``), so
episodes shorter than T still train; it never spans two streams, and never the eviction seam
of a ring buffer (where the newest step overwrote the oldest), because windows are addressed in
the logical order in which steps were added, not in ring positions.

Thread safety: one writer thread (the collector) and one reader thread (the learner or the
:class:`Prefetcher`) may share a queue. Every public method takes one lock; :meth:`sample`
holds it only to draw indices and copy the window out with one fancy-indexing gather.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import queue as queue_lib
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from hanoiworld_jax.atomic import fsync_directory
from hanoiworld_jax.types import Batch

Spec = dict[str, tuple[tuple[int, ...], np.dtype]]
"""Per-step key -> (shape of one step, dtype), e.g. ``{"embed": ((2048,), np.float16)}``."""

FIXED_SPEC: Spec = {
    "reward": ((), np.dtype(np.float32)),
    "is_first": ((), np.dtype(np.bool_)),
    "is_last": ((), np.dtype(np.bool_)),
    "is_terminal": ((), np.dtype(np.bool_)),
}
"""Keys every queue stores besides those of its spec."""

_FORMAT_VERSION = 2
"""Version 2 adds the ``sha256`` member and the ``checkpoint`` tag; version 1 files still load."""
_READABLE_VERSIONS = (1, 2)


class ReplayFileError(ValueError):
    """A queue file that cannot be used: truncated, corrupt, failing its checksum."""


def _checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 over the members of a queue file (names, dtypes, shapes and bytes, sorted)."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.asarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(np.ascontiguousarray(array).reshape(-1).view(np.uint8).data)
    return digest.hexdigest()


def transition_spec(
    *,
    frame_shape: tuple[int, ...] | None = (64, 64, 3),
    embed_dim: int | None = None,
    action_shape: tuple[int, ...] = (),
    action_dtype: np.dtype | type = np.int32,
) -> Spec:
    """Builds a queue spec in the :mod:`hanoiworld_jax.types` convention.

    Args:
        frame_shape: shape of one uint8 frame, or None to store no frames.
        embed_dim: E of the float16 embedding ``[E]``, or None to store no embeddings.
        action_shape: ``()`` for a discrete action, ``(A,)`` for a continuous one.
        action_dtype: int32 for discrete actions, float32 for continuous ones.

    Returns:
        The spec (without the fixed keys, which every queue adds).
    """
    spec: Spec = {}
    if frame_shape is not None:
        spec["frame"] = (tuple(frame_shape), np.dtype(np.uint8))
    if embed_dim is not None:
        spec["embed"] = ((int(embed_dim),), np.dtype(np.float16))
    if not spec:
        raise ValueError("transition_spec: store frames, embeddings or both (both were None).")
    spec["action"] = (tuple(action_shape), np.dtype(action_dtype))
    return spec


def _normalise_spec(spec: Mapping[str, Any]) -> Spec:
    out: Spec = {}
    for key, value in spec.items():
        try:
            shape, dtype = value
            shape = tuple(int(d) for d in shape)
            dtype = np.dtype(dtype)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"spec[{key!r}] must be (shape tuple, dtype), e.g. ((2048,), np.float16); "
                f"got {value!r}."
            ) from error
        if key in FIXED_SPEC:
            if (shape, dtype) != FIXED_SPEC[key]:
                raise ValueError(
                    f"spec[{key!r}] = {(shape, dtype)} conflicts with the fixed key {key!r} "
                    f"= {FIXED_SPEC[key]}; leave the fixed keys out of the spec."
                )
            continue
        out[key] = (shape, dtype)
    if "action" not in out:
        raise ValueError("spec needs an 'action' entry, e.g. {'action': ((), np.int32), ...}.")
    if len(out) < 2:
        raise ValueError("spec needs an observation key ('frame' and/or 'embed') besides 'action'.")
    return out


class TransitionQueue:
    """A bounded queue of consecutive steps in per-collector streams.

    Args:
        capacity: total steps held, split evenly across streams (``capacity // num_streams``
            each; the remainder is unused). When a stream is full its oldest step is evicted.
        num_streams: number of independent streams (one per collector environment).
        spec: per-step key -> (shape, dtype) for the observation keys and ``action``; see
            :func:`transition_spec`. ``reward``, ``is_first``, ``is_last``, ``is_terminal``
            are always added.
        seed: seed of the sampler's NumPy generator; sampling is deterministic given the seed
            and the sequence of calls.
    """

    def __init__(self, capacity: int, num_streams: int, spec: Mapping[str, Any], seed: int):
        if num_streams < 1:
            raise ValueError(f"num_streams must be >= 1, got {num_streams}.")
        if capacity < num_streams:
            raise ValueError(
                f"capacity ({capacity}) must be >= num_streams ({num_streams}): it is split "
                "evenly across streams."
            )
        self.num_streams = int(num_streams)
        self.stream_capacity = int(capacity) // self.num_streams
        self.capacity = self.stream_capacity * self.num_streams
        self.seed = int(seed)
        self.spec: Spec = {**_normalise_spec(spec), **FIXED_SPEC}
        # np.zeros maps pages lazily, so an unfilled queue costs little resident memory, but
        # memory_bytes() reports the full reservation the queue will reach.
        self._data = {
            key: np.zeros((self.num_streams, self.stream_capacity, *shape), dtype)
            for key, (shape, dtype) in self.spec.items()
        }
        # Steps ever added per stream; the stored steps of stream s are the logical indices
        # [count - stored, count) at ring positions index % stream_capacity.
        self._count = np.zeros(self.num_streams, np.int64)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self.batches_used = 0
        """Batches a :class:`Prefetcher` has handed out from this queue, over all of them (saved
        with the queue): the number of the next prefetched batch, whose draws are
        :meth:`batch_rng` of it."""
        self._lock = threading.Lock()
        self.saved_with: dict[str, int] | None = None
        """The ``checkpoint`` counters of the file :meth:`load` read (None: untagged, new)."""

    # ----------------------------------------------------------------------------- writing

    def _check_step(self, step: Mapping[str, Any], lead: tuple[int, ...]) -> dict[str, np.ndarray]:
        missing = sorted(set(self.spec) - set(step))
        extra = sorted(set(step) - set(self.spec))
        if missing or extra:
            raise ValueError(
                f"step keys do not match the queue spec: missing {missing}, unexpected {extra}; "
                f"expected {sorted(self.spec)}."
            )
        out = {}
        for key, (shape, dtype) in self.spec.items():
            value = np.asarray(step[key])
            if value.shape != (*lead, *shape):
                raise ValueError(
                    f"step[{key!r}] has shape {value.shape}, expected {(*lead, *shape)}."
                )
            if not np.can_cast(value.dtype, dtype, casting="same_kind"):
                raise ValueError(
                    f"step[{key!r}] has dtype {value.dtype}, which does not cast safely to "
                    f"the spec's {dtype}; convert it first."
                )
            out[key] = value
        return out

    def add(self, step: Mapping[str, Any], stream: int = 0) -> None:
        """Appends one step to a stream.

        Args:
            step: one value per spec key (``frame: [64, 64, 3] uint8``, ``embed: [E]``,
                ``action: [] or [A]``, ``reward: []``, flags ``[]`` bool).
            stream: index of the stream in ``[0, num_streams)``.
        """
        if not 0 <= stream < self.num_streams:
            raise ValueError(f"stream {stream} out of range [0, {self.num_streams}).")
        values = self._check_step(step, ())
        with self._lock:
            position = self._count[stream] % self.stream_capacity
            for key, value in values.items():
                self._data[key][stream, position] = value
            self._count[stream] += 1

    def add_batch(self, steps: Mapping[str, Any], streams: Sequence[int] | None = None) -> None:
        """Appends one step to each of N distinct streams.

        Args:
            steps: one ``[N, ...]`` array per spec key.
            streams: the N distinct stream indices the rows go to; default ``range(N)``.
        """
        first = np.asarray(next(iter(steps.values()))) if steps else np.zeros(0)
        n = first.shape[0] if first.ndim else 0
        streams_arr = np.arange(n) if streams is None else np.asarray(streams, np.int64)
        if streams_arr.shape != (n,):
            raise ValueError(f"streams has shape {streams_arr.shape}, expected ({n},).")
        if n == 0:
            raise ValueError("add_batch needs a leading axis N >= 1 on every step value.")
        if len(np.unique(streams_arr)) != n:
            raise ValueError(f"add_batch streams must be distinct, got {streams_arr.tolist()}.")
        if streams_arr.min() < 0 or streams_arr.max() >= self.num_streams:
            raise ValueError(f"streams {streams_arr.tolist()} out of [0, {self.num_streams}).")
        values = self._check_step(steps, (n,))
        with self._lock:
            positions = self._count[streams_arr] % self.stream_capacity
            for key, value in values.items():
                self._data[key][streams_arr, positions] = value
            self._count[streams_arr] += 1

    def mark_last(self, stream: int) -> bool:
        """Marks the newest step of a stream as a truncated last step.

        Used when a collector loses an environment mid-episode: the newest step becomes
        ``is_last=True, is_terminal=False`` with a zero action (the convention for last steps).

        Returns:
            False if the stream is empty (nothing to mark), else True.
        """
        if not 0 <= stream < self.num_streams:
            raise ValueError(f"stream {stream} out of range [0, {self.num_streams}).")
        with self._lock:
            if self._count[stream] == 0:
                return False
            position = (self._count[stream] - 1) % self.stream_capacity
            self._data["is_last"][stream, position] = True
            self._data["action"][stream, position] = 0
            return True

    # ----------------------------------------------------------------------------- reading

    def __len__(self) -> int:
        """Steps stored now (at most ``capacity``)."""
        with self._lock:
            return int(np.minimum(self._count, self.stream_capacity).sum())

    @property
    def num_steps_added(self) -> int:
        """Steps ever added, evicted ones included."""
        with self._lock:
            return int(self._count.sum())

    def stream_sizes(self) -> np.ndarray:
        """Steps stored per stream: ``[num_streams]`` int64."""
        with self._lock:
            return np.minimum(self._count, self.stream_capacity)

    def num_windows(self, length: int) -> int:
        """Number of distinct valid windows of ``length`` consecutive steps."""
        with self._lock:
            stored = np.minimum(self._count, self.stream_capacity)
            return int(np.maximum(stored - length + 1, 0).sum())

    def read_stream(self, stream: int) -> Batch:
        """The stored steps of one stream in the order they were added (oldest first).

        Returns:
            One ``[n, ...]`` array per key, n = steps stored in the stream; copies.
        """
        if not 0 <= stream < self.num_streams:
            raise ValueError(f"stream {stream} out of range [0, {self.num_streams}).")
        with self._lock:
            count = int(self._count[stream])
            stored = min(count, self.stream_capacity)
            positions = np.arange(count - stored, count) % self.stream_capacity
            return {key: array[stream, positions] for key, array in self._data.items()}

    def memory_bytes(self) -> int:
        """Bytes reserved by the ring buffers (the full capacity, filled or not)."""
        return int(sum(array.nbytes for array in self._data.values()))

    def counts(self) -> np.ndarray:
        """Steps ever added per stream, evicted ones included: ``[num_streams]`` int64 (a copy).
        A snapshot to pass to :meth:`sample` as ``visible``."""
        with self._lock:
            return self._count.copy()

    def sample(
        self,
        batch_size: int,
        length: int,
        terminal_fraction: float = 0.0,
        visible: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> Batch:
        """Samples windows of consecutive steps, uniformly over all valid windows.

        Windows are drawn with replacement; each lies inside one stream's stored steps.
        With ``terminal_fraction > 0``, ``round(terminal_fraction * B)`` of the windows (the
        first rows) are instead drawn among the windows that contain a terminal step: a stored
        terminal step uniformly, then a window holding it uniformly (so the crash sits anywhere
        in the window). Measured on highway-fast's quick replay (4000 steps, 54 terminal): uniform
        B16 x T32 windows already hold a terminal step in 36 % of windows (6.9 terminal steps per
        batch), 0.25 gives 52 % (10.3), 1.0 all (21); it matters more for short windows or long
        episodes. When no terminal step is stored yet, every window is uniform.

        Args:
            batch_size: B, windows per batch.
            length: T, steps per window.
            terminal_fraction: share of the windows that contain a terminal step, in [0, 1].
            visible: a :meth:`counts` snapshot ``[num_streams]``: sample only among the steps
                added before it, as if the later ones (a collect chunk still in flight in
                another thread) were not there yet. The draws are then the same whatever the
                writer added since, so a learner that passes the steps it has counted samples
                the same batches however far the collector has got (while the ring has not
                evicted since the snapshot: eviction is by the steps added now). None: every
                stored step.
            rng: the generator of this batch's draws (a :class:`Prefetcher` passes
                :meth:`batch_rng` of the batch's number); None: the queue's own stream.

        Returns:
            One ``[B, T, ...]`` array per key (``frame: [B, T, 64, 64, 3] uint8``,
            ``embed: [B, T, E] float16``, ``action``, ``reward: [B, T] float32``, flags
            ``[B, T]`` bool); fresh copies that later writes do not touch.
        """
        if batch_size < 1 or length < 1:
            raise ValueError(f"batch_size and length must be >= 1, got {batch_size}, {length}.")
        if not 0.0 <= terminal_fraction <= 1.0:
            raise ValueError(f"terminal_fraction must be in [0, 1], got {terminal_fraction}.")
        if length > self.stream_capacity:
            raise ValueError(
                f"length {length} exceeds the per-stream capacity {self.stream_capacity} "
                f"(capacity {self.capacity} / {self.num_streams} streams); raise capacity."
            )
        rng = self._rng if rng is None else rng
        with self._lock:
            # Stream s's samplable steps: logical indices [oldest, end), oldest by eviction now.
            oldest = self._count - np.minimum(self._count, self.stream_capacity)
            end = self._count if visible is None else self._visible_end(visible)
            stored = np.maximum(end - oldest, 0)
            windows = np.maximum(stored - length + 1, 0)
            total = int(windows.sum())
            if total == 0:
                raise ValueError(
                    f"too few steps to sample windows of length {length}: streams hold "
                    f"{stored.tolist()} steps; collect more before sampling."
                )
            n_terminal = int(round(terminal_fraction * batch_size))
            stream_t, start_t = (
                self._terminal_windows(n_terminal, length, oldest, end, rng)
                if n_terminal
                else (np.zeros(0, np.int64), np.zeros(0, np.int64))
            )
            # One uniform draw over the concatenation of every stream's windows.
            flat = rng.integers(0, total, size=batch_size - len(stream_t))
            ends = np.cumsum(windows)
            stream = np.searchsorted(ends, flat, side="right")
            offset = flat - (ends - windows)[stream]
            start = oldest[stream] + offset
            stream = np.concatenate([stream_t, stream])
            start = np.concatenate([start_t, start])
            positions = (start[:, None] + np.arange(length)) % self.stream_capacity
            rows = stream[:, None]
            return {key: array[rows, positions] for key, array in self._data.items()}

    def batch_rng(self, number: int) -> np.random.Generator:
        """The generator of prefetched batch ``number``: a function of the queue's seed and the
        number alone, so a batch does not depend on how many batches a prefetch thread drew
        ahead and dropped when its prefetcher closed (that count depends on thread timing)."""
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence((self.seed, number))))

    def _visible_end(self, visible: np.ndarray) -> np.ndarray:
        """``visible`` checked against the steps added: ``[num_streams]`` int64. Lock held."""
        visible = np.asarray(visible)
        if visible.shape != self._count.shape or not np.issubdtype(visible.dtype, np.integer):
            raise ValueError(
                f"visible must be an integer counts() snapshot of shape {self._count.shape}, "
                f"got {visible.dtype} {visible.shape}."
            )
        if np.any(visible < 0) or np.any(visible > self._count):
            raise ValueError(
                f"visible {visible.tolist()} is not a snapshot of this queue: it holds "
                f"{self._count.tolist()} steps per stream (a snapshot never exceeds them)."
            )
        return visible.astype(np.int64)

    def _terminal_windows(
        self, n: int, length: int, oldest: np.ndarray, end: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """``n`` windows holding a terminal step among each stream's logical steps
        ``[oldest, end)``: (stream [n], logical start index [n]); empty arrays when no stream
        long enough for a window holds one there. Lock held."""
        terminal = self._data["is_terminal"]
        # Streams too short for one window cannot give one; unfilled ring slots are False.
        rows, ring = np.nonzero(terminal & (end - oldest >= length)[:, None])
        step = oldest[rows] + (ring - oldest[rows]) % self.stream_capacity  # logical index
        keep = step < end[rows]  # not the steps added after a ``visible`` snapshot
        rows, step = rows[keep], step[keep]
        if len(rows) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pick = rng.integers(0, len(rows), size=n)
        rows, step = rows[pick], step[pick]
        low = np.maximum(oldest[rows], step - length + 1)
        high = np.minimum(step, end[rows] - length)  # inclusive: window inside [oldest, end)
        start = low + (rng.random(n) * (high - low + 1)).astype(np.int64)
        return rows.astype(np.int64), start

    # ---------------------------------------------------------------------------- save/load

    def save(self, path: str | os.PathLike, checkpoint: Mapping[str, int] | None = None) -> None:
        """Writes the queue (contents, counters, sampler state) to an ``.npz`` file.

        The file is written to a temporary name in the same directory, synced, and renamed
        over ``path``, so a kill leaves either the old file or the new one, never a torn one.
        It carries a sha256 of its other members (checked by :meth:`load`) and, when given,
        the counters of the checkpoint it is saved with (:attr:`saved_with` after a load).
        The lock is held while writing (the writer waits; saves are rare).

        Args:
            path: the file to write.
            checkpoint: e.g. ``{"updates": 730, "env_steps": 1460}``: which checkpoint this
                queue belongs to, so that a resume can tell a paired file from a stray one.

        Raises:
            OSError: the write failed (no space left, permission denied); ``path`` is
                untouched and no temporary file is left.
        """
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        with self._lock:
            stored = np.minimum(self._count, self.stream_capacity)
            # Rings fill from position 0, so positions [0, max stored) hold every stored step.
            filled = int(stored.max())
            meta = {
                "format_version": _FORMAT_VERSION,
                "capacity": self.capacity,
                "num_streams": self.num_streams,
                "seed": self.seed,
                "spec": {k: [list(s), d.str] for k, (s, d) in self.spec.items()},
                "rng_state": self._rng.bit_generator.state,
                "batches_used": int(self.batches_used),
                "checkpoint": {k: int(v) for k, v in checkpoint.items()} if checkpoint else None,
            }
            arrays = {f"data/{k}": v[:, :filled] for k, v in self._data.items()}
            arrays["count"] = self._count
            arrays["meta"] = np.array(json.dumps(meta))
            arrays["sha256"] = np.array(_checksum(arrays))
            handle, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=directory)
            try:
                with os.fdopen(handle, "wb") as file:
                    np.savez(file, **arrays)
                    file.flush()
                    os.fsync(file.fileno())
                os.replace(tmp, path)
            except BaseException:
                if os.path.exists(tmp):
                    os.remove(tmp)
                raise
        fsync_directory(directory)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TransitionQueue:
        """Reads a queue written by :meth:`save`; sampling continues where it left off.

        Raises:
            FileNotFoundError: no file at ``path``.
            ReplayFileError: the file is truncated, corrupt, of an unknown format, or fails
                its checksum; the message names the file and what failed.
        """
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"no transition-queue file {path}")
        try:
            with np.load(path, allow_pickle=False) as file:
                members = {name: file[name] for name in file.files}
        except Exception as err:  # zipfile, zlib, numpy and OS errors on a damaged file
            raise ReplayFileError(f"{path} is damaged ({type(err).__name__}: {err})") from None
        try:
            meta = json.loads(str(members["meta"]))
            version = meta.get("format_version")
        except (KeyError, ValueError, AttributeError) as err:
            raise ReplayFileError(f"{path} has no readable header ({err})") from None
        if version not in _READABLE_VERSIONS:
            raise ReplayFileError(
                f"{path}: queue format {version} is not a supported one {_READABLE_VERSIONS}."
            )
        saved_sum = members.pop("sha256", None)
        if version >= 2:
            if saved_sum is None:
                raise ReplayFileError(f"{path} lacks its sha256 member (a damaged file)")
            if str(saved_sum) != _checksum(members):
                raise ReplayFileError(f"{path} fails its sha256 checksum (a damaged file)")
        try:
            spec = {k: (tuple(s), np.dtype(d)) for k, (s, d) in meta["spec"].items()}
            out = cls(meta["capacity"], meta["num_streams"], spec, meta["seed"])
            for key, array in out._data.items():
                saved = members[f"data/{key}"]
                array[:, : saved.shape[1]] = saved
            out._count[:] = members["count"]
            out._rng.bit_generator.state = meta["rng_state"]
            out.batches_used = int(meta.get("batches_used", 0))  # files before it: 0
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise ReplayFileError(f"{path} is inconsistent ({type(err).__name__}: {err})") from None
        tag = meta.get("checkpoint")
        out.saved_with = dict(tag) if isinstance(tag, dict) else None
        return out


class _ThreadError:
    def __init__(self, error: BaseException):
        self.error = error


class Prefetcher:
    """A daemon thread that keeps ``depth`` sampled batches ready.

    Args:
        queue: the transition queue to sample from.
        batch_size: B.
        length: T.
        depth: batches kept ready.
        transform: optional function applied to each batch in the thread (e.g. a
            ``jax.device_put``), so that work also overlaps the learner's step.
        terminal_fraction: share of each batch's windows that hold a terminal step
            (:meth:`TransitionQueue.sample`).
        visible: optional function, called in the caller's thread, that returns the
            :meth:`TransitionQueue.counts` snapshot the learner may sample from (the steps it
            has counted). With it, batch i is drawn from the snapshot taken when batch
            i - ``depth`` was handed out (at construction for the first ``depth``), and the
            thread draws exactly one batch per snapshot: the batches no longer depend on how
            far another thread's writes have got when the thread draws, so a run whose
            collector writes while the learner trains (``--overlap``) samples the same
            batches every time. Without it, each batch holds whatever the queue held when the
            thread drew it (the serial loop, where nothing writes while it trains).

    Batch i (counted over every prefetcher of the queue: ``queue.batches_used`` when this one
    opens, plus the batches it has handed out) is drawn with ``queue.batch_rng(i)``. The thread
    runs up to ``depth + 1`` batches ahead and :meth:`close` drops them; how many it had drawn
    depends on thread timing, so with draws from one shared stream the batches after a close,
    and the run, changed with the machine's load. Numbered draws make the batches the same
    however far the thread had got.

    An exception in the thread (for example too few steps to sample) is re-raised by the next
    :meth:`next` call; the thread then stops.
    """

    def __init__(
        self,
        queue: TransitionQueue,
        batch_size: int,
        length: int,
        depth: int = 2,
        transform: Callable[[Batch], Any] | None = None,
        terminal_fraction: float = 0.0,
        visible: Callable[[], np.ndarray] | None = None,
    ):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}.")
        self._visible = visible
        self._snapshots: queue_lib.Queue | None = None
        if visible is not None:
            self._snapshots = queue_lib.Queue()
            for _ in range(depth):
                self._snapshots.put(np.asarray(visible()).copy())
        self._queue = queue
        self._batch_size = batch_size
        self._length = length
        self._transform = transform
        self._terminal_fraction = terminal_fraction
        self._first = queue.batches_used  # the number of this prefetcher's first batch
        self._ready: queue_lib.Queue = queue_lib.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._failed: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="replay-prefetch", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        # Poll so that close() can stop a thread blocked on a full buffer.
        while not self._stop.is_set():
            try:
                self._ready.put(item, timeout=0.05)
                return True
            except queue_lib.Full:
                continue
        return False

    def _next_snapshot(self) -> tuple[bool, np.ndarray | None]:
        """(False, None) once closed; else (True, the snapshot of the next batch or None)."""
        if self._snapshots is None:
            return not self._stop.is_set(), None
        while not self._stop.is_set():
            try:
                return True, self._snapshots.get(timeout=0.05)
            except queue_lib.Empty:
                continue
        return False, None

    def _run(self) -> None:
        try:
            for number in itertools.count(self._first):
                going, visible = self._next_snapshot()
                if not going:
                    return
                batch = self._queue.sample(
                    self._batch_size,
                    self._length,
                    self._terminal_fraction,
                    visible=visible,
                    rng=self._queue.batch_rng(number),
                )
                if self._transform is not None:
                    batch = self._transform(batch)
                if not self._put(batch):
                    return
        except BaseException as error:  # noqa: BLE001 - handed to the caller, not swallowed
            self._put(_ThreadError(error))

    def next(self) -> Any:
        """Returns the next batch (``[B, T, ...]`` arrays); re-raises the thread's error."""
        if self._failed is not None:
            raise RuntimeError("prefetch thread failed earlier") from self._failed
        while True:
            if self._stop.is_set():
                raise RuntimeError("Prefetcher is closed.")
            try:
                item = self._ready.get(timeout=0.1)
                break
            except queue_lib.Empty:
                if not self._thread.is_alive() and self._ready.empty():
                    raise RuntimeError("prefetch thread stopped without a batch.") from None
        if isinstance(item, _ThreadError):
            self._failed = item.error
            raise item.error
        self._queue.batches_used += 1
        if self._snapshots is not None:
            self._snapshots.put(np.asarray(self._visible()).copy())  # batch i + depth's
        return item

    __next__ = next

    def __iter__(self) -> Iterator[Any]:
        return self

    def close(self) -> None:
        """Stops the thread and drops the ready batches."""
        self._stop.set()
        while True:
            try:
                self._ready.get_nowait()
            except queue_lib.Empty:
                break
        self._thread.join(timeout=5.0)

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
