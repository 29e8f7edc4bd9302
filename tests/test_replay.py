"""Tests of the transition queue and its prefetcher (host code)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from hanoiworld_jax.replay import Prefetcher, TransitionQueue, transition_spec

EMBED = 4


def make_queue(capacity: int = 12, num_streams: int = 2, seed: int = 0) -> TransitionQueue:
    spec = transition_spec(frame_shape=(2, 2, 3), embed_dim=EMBED)
    return TransitionQueue(capacity, num_streams, spec, seed=seed)


def step(stream: int, index: int, *, is_first: bool = False) -> dict[str, np.ndarray]:
    """A step whose values encode (stream, index) so a sample can be traced back."""
    value = 1000 * stream + index
    return {
        "frame": np.full((2, 2, 3), index % 256, np.uint8),
        "embed": np.full(EMBED, value, np.float16),
        "action": np.int32(value),
        "reward": np.float32(value),
        "is_first": is_first,
        "is_last": False,
        "is_terminal": False,
    }


def fill(queue: TransitionQueue, steps_per_stream: int) -> None:
    for index in range(steps_per_stream):
        for stream in range(queue.num_streams):
            queue.add(step(stream, index), stream)


def test_queue__evicts_oldest_at_capacity():
    queue = make_queue(capacity=12, num_streams=2)
    fill(queue, 9)  # 6 per stream fit; indices 0..2 of each stream are evicted
    assert len(queue) == 12
    assert queue.num_steps_added == 18
    for stream in range(2):
        stored = queue.read_stream(stream)["action"]
        np.testing.assert_array_equal(stored, 1000 * stream + np.arange(3, 9))


def test_queue__capacity_split_evenly_across_streams():
    queue = make_queue(capacity=13, num_streams=3)
    assert queue.stream_capacity == 4 and queue.capacity == 12
    with pytest.raises(ValueError, match="capacity"):
        make_queue(capacity=2, num_streams=3)


def test_queue__windows_stay_in_one_stream_and_never_cross_the_seam():
    queue = make_queue(capacity=12, num_streams=2, seed=3)
    fill(queue, 10)  # ring positions wrapped: the seam lies inside the buffer
    batch = queue.sample(256, 4)
    actions = batch["action"]
    stream = actions // 1000
    index = actions % 1000
    assert np.all(stream == stream[:, :1]), "a window spans two streams"
    # Consecutive logical indices, all still stored (4..9): no jump across the seam.
    assert np.all(np.diff(index, axis=1) == 1)
    assert index.min() >= 4 and index.max() <= 9
    # Every valid window (3 per stream) is drawn.
    assert len({(s, i) for s, i in zip(stream[:, 0], index[:, 0], strict=True)}) == 6


def test_queue__windows_cross_episode_boundaries():
    queue = make_queue(capacity=8, num_streams=1, seed=0)
    for index in range(8):
        queue.add(step(0, index, is_first=index in (0, 3, 5)))  # episodes of 3, 2, 3 steps
    batch = queue.sample(64, 6)
    assert batch["is_first"].sum(axis=1).min() >= 1
    assert np.any(batch["is_first"][:, 1:]), "no window crossed an episode boundary"


def test_queue__sample_shapes_and_dtypes():
    queue = make_queue()
    fill(queue, 5)
    batch = queue.sample(3, 2)
    assert batch["frame"].shape == (3, 2, 2, 2, 3) and batch["frame"].dtype == np.uint8
    assert batch["embed"].shape == (3, 2, EMBED) and batch["embed"].dtype == np.float16
    assert batch["action"].shape == (3, 2) and batch["action"].dtype == np.int32
    assert batch["reward"].dtype == np.float32 and batch["is_first"].dtype == np.bool_


def test_queue__sampling_is_deterministic_given_the_seed():
    draws = []
    for seed in (5, 5, 6):
        queue = make_queue(seed=seed)
        fill(queue, 6)
        draws.append([queue.sample(8, 3)["action"] for _ in range(3)])
    np.testing.assert_array_equal(np.stack(draws[0]), np.stack(draws[1]))
    assert not np.array_equal(np.stack(draws[0]), np.stack(draws[2]))


def _with_terminals(queue: TransitionQueue, steps_per_stream: int, terminal: set) -> None:
    """Fills every stream; the (stream, index) pairs in ``terminal`` are terminal steps."""
    for index in range(steps_per_stream):
        for stream in range(queue.num_streams):
            values = step(stream, index)
            values["is_terminal"] = values["is_last"] = (stream, index) in terminal
            queue.add(values, stream)


def test_queue__terminal_fraction_puts_a_terminal_step_in_that_share_of_windows():
    queue = make_queue(capacity=400, num_streams=2, seed=5)
    _with_terminals(queue, 200, {(0, 7), (1, 150)})  # 2 terminal steps of 400
    batch = queue.sample(64, 8, terminal_fraction=0.25)
    holds = batch["is_terminal"].any(axis=1)
    assert holds[:16].all()  # round(0.25 * 64) windows, the first rows
    assert holds[16:].mean() < 0.2  # the rest uniform: about 2 * 8 / 386 of windows
    # Still consecutive steps of one stream; the terminal lands at every position over many draws.
    value = batch["action"]
    np.testing.assert_array_equal(np.diff(value, axis=1), 1)
    positions = set()
    for _ in range(50):
        rows = queue.sample(16, 8, terminal_fraction=1.0)["is_terminal"]
        assert rows.any(axis=1).all()
        positions |= set(np.nonzero(rows)[1].tolist())
    assert positions == set(range(8))


def test_queue__terminal_windows_stay_inside_the_stored_steps_after_eviction():
    queue = make_queue(capacity=20, num_streams=1, seed=1)
    # 30 steps into a ring of 20: indices 10..29 stored; the terminal at 3 was evicted, the one
    # at 11 lies at the oldest edge, the one at 28 near the newest.
    _with_terminals(queue, 30, {(0, 3), (0, 11), (0, 28)})
    for _ in range(100):
        batch = queue.sample(4, 6, terminal_fraction=1.0)
        first = batch["action"][:, 0]
        assert (first >= 10).all() and (first + 5 <= 29).all()
        assert batch["is_terminal"].any(axis=1).all()


def test_queue__terminal_fraction_without_terminals_or_zero_samples_uniformly():
    with_fraction, plain = make_queue(seed=2), make_queue(seed=2)
    fill(with_fraction, 6)
    fill(plain, 6)
    # No terminal stored: every window uniform (no error). Fraction 0: the same draws as before.
    assert with_fraction.sample(5, 3, terminal_fraction=0.5)["action"].shape == (5, 3)
    a, b = make_queue(seed=4), make_queue(seed=4)
    _with_terminals(a, 6, {(0, 2)})
    _with_terminals(b, 6, {(0, 2)})
    np.testing.assert_array_equal(a.sample(7, 3, 0.0)["action"], b.sample(7, 3)["action"])
    with pytest.raises(ValueError, match="terminal_fraction"):
        a.sample(2, 3, terminal_fraction=1.5)


def test_queue__visible_snapshot_samples_as_if_later_steps_were_not_there():
    # Two queues of one seed: ``later`` gets more steps (a terminal among them) after the
    # snapshot; sampling it with the snapshot draws what ``early`` draws with none.
    early, later = make_queue(capacity=200, seed=9), make_queue(capacity=200, seed=9)
    _with_terminals(early, 40, {(0, 5), (1, 30)})
    _with_terminals(later, 40, {(0, 5), (1, 30)})
    snapshot = later.counts()
    np.testing.assert_array_equal(snapshot, [40, 40])
    for index in range(40, 55):  # "in flight": a terminal at (0, 50) the snapshot never saw
        for stream in range(2):
            values = step(stream, index)
            values["is_terminal"] = values["is_last"] = (stream, index) == (0, 50)
            later.add(values, stream)
    for fraction in (0.0, 0.5, 1.0):
        for _ in range(20):
            want = early.sample(8, 6, terminal_fraction=fraction)
            got = later.sample(8, 6, terminal_fraction=fraction, visible=snapshot)
            for key in want:
                np.testing.assert_array_equal(got[key], want[key])
            assert (got["action"] % 1000 < 40).all()
    # Without a snapshot the later steps are drawn: a snapshot of now draws as ``visible=None``.
    a, b = make_queue(seed=3), make_queue(seed=3)
    _with_terminals(a, 6, {(1, 4)})
    _with_terminals(b, 6, {(1, 4)})
    for _ in range(5):
        np.testing.assert_array_equal(
            a.sample(7, 3, terminal_fraction=0.5)["action"],
            b.sample(7, 3, terminal_fraction=0.5, visible=b.counts())["action"],
        )
    with pytest.raises(ValueError, match="not a snapshot of this queue"):
        a.sample(2, 3, visible=np.array([6, 7]))
    with pytest.raises(ValueError, match="counts\\(\\) snapshot of shape"):
        a.sample(2, 3, visible=np.array([6]))


def test_prefetcher__with_visible_draws_the_same_batches_whatever_a_writer_adds():
    # Batch i is drawn from the snapshot taken when batch i - depth was handed out; a writer
    # thread adding steps meanwhile changes nothing.
    def batches(write_while_reading: bool) -> list[np.ndarray]:
        queue = make_queue(capacity=400, num_streams=2, seed=11)
        fill(queue, 20)
        counted = {"counts": queue.counts()}

        def writer() -> None:
            for index in range(20, 150):
                for stream in range(2):
                    queue.add(step(stream, index), stream)

        thread = threading.Thread(target=writer)
        if write_while_reading:
            thread.start()
        out = []
        with Prefetcher(queue, 4, 3, depth=2, visible=lambda: counted["counts"]) as prefetcher:
            for i in range(12):
                out.append(prefetcher.next()["action"])
                if i == 5:  # the learner counts the written steps: batches 8 on may hold them
                    if write_while_reading:
                        thread.join()
                    else:
                        writer()
                    counted["counts"] = queue.counts()
        return out

    quiet, busy = batches(False), batches(True)
    np.testing.assert_array_equal(np.stack(quiet), np.stack(busy))
    assert all((b % 1000 < 20).all() for b in quiet[:8])
    assert any((b % 1000 >= 20).any() for b in quiet[8:])


def test_prefetcher__batches_after_a_close_do_not_depend_on_how_far_the_thread_drew_ahead(
    tmp_path,
):
    # The serial loop opens a prefetcher per update phase and closes it with up to depth + 1
    # batches drawn ahead and dropped; how many depends on thread timing (a busy machine). A
    # phase that ends before the thread refills must leave the next phase's batches unchanged.
    def phases(wait_before_close: bool) -> list[np.ndarray]:
        queue = make_queue(capacity=400, num_streams=2, seed=5)
        fill(queue, 40)
        out = []

        def slow(batch):  # a slow draw: closing at once leaves the thread behind
            time.sleep(0.02)
            return batch

        for _ in range(3):
            with Prefetcher(queue, 4, 3, depth=2, transform=slow) as prefetcher:
                for _ in range(2):
                    out.append(prefetcher.next()["action"])
                if wait_before_close:  # the thread refills its buffer and draws one more
                    deadline = time.monotonic() + 5.0
                    while prefetcher._ready.qsize() < 2 and time.monotonic() < deadline:
                        time.sleep(0.01)
                    time.sleep(0.1)
        assert queue.batches_used == 6
        return out

    np.testing.assert_array_equal(np.stack(phases(False)), np.stack(phases(True)))
    # The count survives a save and load, so a resumed run draws the batches it would have.
    queue = make_queue(capacity=400, num_streams=2, seed=5)
    fill(queue, 40)
    with Prefetcher(queue, 4, 3) as prefetcher:
        prefetcher.next()
    queue.save(tmp_path / "q.npz")
    loaded = TransitionQueue.load(tmp_path / "q.npz")
    assert loaded.batches_used == 1
    with Prefetcher(loaded, 4, 3) as a, Prefetcher(queue, 4, 3) as b:
        np.testing.assert_array_equal(a.next()["action"], b.next()["action"])


def test_queue__too_few_steps_raise_clear_errors():
    queue = make_queue(capacity=12, num_streams=2)
    fill(queue, 2)
    with pytest.raises(ValueError, match="too few steps"):
        queue.sample(2, 3)
    with pytest.raises(ValueError, match="exceeds the per-stream capacity"):
        queue.sample(2, 7)


def test_queue__rejects_bad_steps():
    queue = make_queue()
    bad = step(0, 0)
    del bad["reward"]
    with pytest.raises(ValueError, match="missing \\['reward'\\]"):
        queue.add(bad)
    bad = step(0, 0)
    bad["embed"] = np.zeros(EMBED + 1, np.float16)
    with pytest.raises(ValueError, match="shape"):
        queue.add(bad)
    bad = step(0, 0)
    bad["frame"] = np.zeros((2, 2, 3), np.float32)
    with pytest.raises(ValueError, match="dtype"):
        queue.add(bad)
    with pytest.raises(ValueError, match="stream 2 out of range"):
        queue.add(step(0, 0), stream=2)


def test_queue__add_batch_writes_one_step_per_stream():
    queue = make_queue(capacity=12, num_streams=3)
    steps = [step(stream, 0) for stream in (2, 0)]
    batch = {key: np.stack([s[key] for s in steps]) for key in steps[0]}
    queue.add_batch(batch, streams=[2, 0])
    np.testing.assert_array_equal(queue.stream_sizes(), [1, 0, 1])
    assert queue.read_stream(2)["action"].tolist() == [2000]
    with pytest.raises(ValueError, match="distinct"):
        queue.add_batch(batch, streams=[1, 1])


def test_queue__mark_last_truncates_newest_step():
    queue = make_queue(capacity=12, num_streams=2)
    assert not queue.mark_last(1)
    fill(queue, 3)
    assert queue.mark_last(1)
    stream = queue.read_stream(1)
    assert stream["is_last"].tolist() == [False, False, True]
    assert not stream["is_terminal"].any() and stream["action"][-1] == 0
    assert not queue.read_stream(0)["is_last"].any()


def test_queue__save_load_round_trip_continues_sampling(tmp_path):
    queue = make_queue(capacity=12, num_streams=2, seed=11)
    fill(queue, 8)  # wrapped
    queue.sample(4, 3)  # advance the RNG before saving
    path = tmp_path / "replay.npz"
    queue.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"], "temp file left behind"
    loaded = TransitionQueue.load(path)
    assert len(loaded) == len(queue) and loaded.num_steps_added == queue.num_steps_added
    assert loaded.spec == queue.spec
    for stream in range(2):
        for key, value in queue.read_stream(stream).items():
            np.testing.assert_array_equal(loaded.read_stream(stream)[key], value)
    for _ in range(2):
        expected, got = queue.sample(8, 3), loaded.sample(8, 3)
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key])
    # Writes continue at the same ring positions.
    queue.add(step(0, 99))
    loaded.add(step(0, 99))
    np.testing.assert_array_equal(loaded.read_stream(0)["action"], queue.read_stream(0)["action"])


def test_queue__save_failure_keeps_old_file(tmp_path, monkeypatch):
    queue = make_queue()
    fill(queue, 3)
    path = tmp_path / "replay.npz"
    queue.save(path)
    before = path.read_bytes()
    fill(queue, 2)

    def broken_fsync(fd: int) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk gone"):
        queue.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"]


def test_queue__memory_bytes_counts_all_buffers():
    queue = make_queue(capacity=12, num_streams=2)
    per_step = 2 * 2 * 3 + EMBED * 2 + 4 + 4 + 3  # frame, embed f16, action i32, reward, flags
    assert queue.memory_bytes() == 12 * per_step


def test_queue__writer_and_reader_threads_together():
    queue = make_queue(capacity=64, num_streams=2, seed=1)
    fill(queue, 4)
    errors: list[BaseException] = []
    done = threading.Event()

    def writer() -> None:
        try:
            for index in range(4, 900):
                for stream in range(2):
                    queue.add(step(stream, index), stream)
        except BaseException as error:  # noqa: BLE001 - surfaced by the assertion below
            errors.append(error)
        finally:
            done.set()

    thread = threading.Thread(target=writer)
    thread.start()
    samples = 0
    while not done.is_set() or samples < 20:
        actions = queue.sample(8, 4)["action"]
        # Each window is internally consistent even while the writer overwrites the ring.
        assert np.all(actions // 1000 == actions[:, :1] // 1000)
        assert np.all(np.diff(actions % 1000, axis=1) == 1)
        samples += 1
    thread.join()
    assert not errors
    assert queue.num_steps_added == 1800


def test_prefetcher__delivers_batches():
    queue = make_queue()
    fill(queue, 6)
    with Prefetcher(queue, batch_size=4, length=3, depth=2) as prefetcher:
        batches = [next(prefetcher) for _ in range(5)]
    assert all(batch["embed"].shape == (4, 3, EMBED) for batch in batches)


def test_prefetcher__raises_the_thread_error():
    queue = make_queue()
    fill(queue, 1)  # too few steps for windows of 3
    prefetcher = Prefetcher(queue, batch_size=4, length=3)
    with pytest.raises(ValueError, match="too few steps"):
        prefetcher.next()
    with pytest.raises(RuntimeError, match="failed earlier"):
        prefetcher.next()
    prefetcher.close()


def test_prefetcher__close_stops_thread():
    queue = make_queue()
    fill(queue, 6)
    prefetcher = Prefetcher(queue, batch_size=2, length=2, depth=1)
    next(prefetcher)
    prefetcher.close()
    assert not prefetcher._thread.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        prefetcher.next()
