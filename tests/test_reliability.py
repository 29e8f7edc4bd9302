"""A run directory that survives damage (issue #15): unreadable checkpoints, damaged or
mismatched queue files, failed writes, two writers.

One debug run is trained once (module fixture: DreamerV3 at the debug size, no encoder stage,
20 updates, checkpoints 15 and 20 kept); each case damages a copy of its directory. Most cases
stop at :func:`open_run` (what ``--resume`` restores) and close it; a few run ``train`` to the
end to show the run really continues. To keep CI cheap, the runs of this module share one
compiled train step and act function (the same pure functions; compiling them again for every
run would only cost time), and after the base run the final evaluation returns the base run's
summary (evaluation is not what these tests check).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hanoiworld_jax.checkpoint import Checkpointer, CheckpointError
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.replay import ReplayFileError, TransitionQueue
from hanoiworld_jax.runlock import RunLock, RunLockedError
from hanoiworld_jax.training import TrainConfig, train
from hanoiworld_jax.training.config import RunWriteError
from hanoiworld_jax.training.loop import open_run

# Restoring a damaged checkpoint leaves orbax coroutines that are collected later with an
# "exception ignored" note (harmless; the CLI prints nothing of it).
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def config(run_dir: Path, **kwargs) -> TrainConfig:
    defaults = dict(
        agent="dreamerv3",
        preset="debug",
        task="highway-fast",
        run_dir=run_dir,
        env_steps=60,
        warmup_steps=20,
        eval_episodes=1,
        checkpoint_every=5,
        progress=False,
    )
    defaults.update(kwargs)
    return TrainConfig(**defaults)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A finished debug run: 60 env steps, 20 updates, checkpoints 15 and 20 with their queues."""
    from hanoiworld_jax.agents import world_model_agent
    from hanoiworld_jax.training import loop

    compiled: dict = {}

    def compile_once(name, make):
        def cached(agent, **kwargs):
            key = (name, repr(agent.cfg), repr(sorted(kwargs.items())))
            if key not in compiled:
                compiled[key] = make(agent, **kwargs)
            return compiled[key]

        return cached

    run_dir = tmp_path_factory.mktemp("base") / "run"
    with pytest.MonkeyPatch.context() as patch:
        for name in ("make_train_step", "make_act_fn"):
            patch.setattr(
                world_model_agent, name, compile_once(name, getattr(world_model_agent, name))
            )
        train(config(run_dir))
        summary = json.loads((run_dir / "eval" / "summary.json").read_text())
        patch.setattr(loop, "evaluate_agent", lambda *args, **kwargs: dict(summary))
        yield run_dir


@pytest.fixture
def run_copy(base_run, tmp_path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(base_run, dest)
    return dest


def open_and_close(cfg: TrainConfig):
    """What ``--resume`` restores: (counters, queue length, run) with the run closed."""
    run = open_run(cfg)
    try:
        return run.counters, len(run.queue), run
    finally:
        run.close()
        run.lock.release()


def biggest_array_file(checkpoint: Path) -> Path:
    files = [p for p in (checkpoint / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    return max(files, key=lambda p: p.stat().st_size)


def recoveries(run_dir: Path) -> list[dict]:
    return json.loads((run_dir / "meta.json").read_text()).get("recoveries", [])


def test_base_run__pairs_each_checkpoint_with_a_tagged_queue_file(base_run):
    assert sorted(int(p.name) for p in (base_run / "checkpoints").iterdir()) == [15, 20]
    assert sorted(p.name for p in (base_run / "replay").iterdir()) == ["15.npz", "20.npz"]
    queue = TransitionQueue.load(base_run / "replay" / "20.npz")
    assert queue.saved_with == {"updates": 20, "env_steps": 60}
    # replay.npz (the file runs wrote before) is the newest queue file, not a second copy.
    assert os.path.samefile(base_run / "replay.npz", base_run / "replay" / "20.npz")
    assert recoveries(base_run) == []
    assert "Recoveries" not in (base_run / "report.md").read_text()
    assert json.loads((base_run / ".lock").read_text() or "{}") == {}  # released


@pytest.mark.parametrize("damage", ["truncate", "bit_flip"])
def test_resume__damaged_newest_checkpoint_falls_back_to_the_older_one(run_copy, damage, caplog):
    target = biggest_array_file(run_copy / "checkpoints" / "20")
    data = bytearray(target.read_bytes())
    if damage == "truncate":
        target.write_bytes(data[: len(data) // 2])
    else:  # one bit in each of three places: inside array data, whatever the layout
        for fraction in (0.25, 0.5, 0.75):
            data[int(len(data) * fraction)] ^= 0x10
        target.write_bytes(data)
    with caplog.at_level(logging.WARNING):
        counters, queue_len, _ = open_and_close(config(run_copy, resume=True))
    assert counters.updates == 15  # checkpoint 15, not a fresh start
    skipped = [r.getMessage() for r in caplog.records if "skipping checkpoint 20" in r.message]
    assert len(skipped) == 1 and str(run_copy / "checkpoints" / "20") in skipped[0]
    # Set aside, never deleted; recorded in meta.json.
    assert sorted(p.name for p in (run_copy / "checkpoints").iterdir()) == ["15"]
    (kept,) = (run_copy / "damaged").iterdir()
    assert kept.name.startswith("20-") and (kept / "state").is_dir()
    assert (kept / "replay-20.npz").exists()
    (event,) = recoveries(run_copy)
    assert event["resumed_from_update"] == 15 and event["skipped_checkpoints"][0]["step"] == 20
    assert queue_len == TransitionQueue.load(run_copy / "replay" / "15.npz").__len__()


def test_resume__after_fallback_no_update_beyond_the_older_checkpoint_is_lost(run_copy):
    target = biggest_array_file(run_copy / "checkpoints" / "20")
    target.write_bytes(target.read_bytes()[:100])
    train(config(run_copy, resume=True))
    steps = [r["step"] for r in read_metrics(run_copy / "metrics.jsonl", kind="train")]
    # Updates 16..20 of the first attempt are logged, then redone from checkpoint 15.
    assert steps == list(range(1, 21)) + list(range(16, 21))
    assert json.loads((run_copy / "timings.json").read_text())["updates"] == 20
    assert sorted(p.name for p in (run_copy / "checkpoints").iterdir()) == ["15", "20"]
    assert "skipping damaged checkpoint(s) 20" in (run_copy / "report.md").read_text()


def test_resume__no_checkpoint_restores_is_one_error_naming_the_directory(run_copy, capsys):
    from hanoiworld_jax.cli import main

    for step in ("15", "20"):
        target = biggest_array_file(run_copy / "checkpoints" / step)
        target.write_bytes(b"")
    with pytest.raises(CheckpointError, match="no checkpoint in .*checkpoints restores"):
        open_run(config(run_copy, resume=True))
    assert main(cli_args(run_copy, 60)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --resume: no checkpoint in ")
    assert not (run_copy / "damaged").exists()  # nothing moved when nothing restores


def test_checkpointer__checksum_catches_a_value_changed_on_disk(tmp_path):
    import jax.numpy as jnp

    state = {"w": jnp.arange(4.0), "step": jnp.asarray(3, jnp.int32)}
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        ckpt.save(1, state, {"note": "x"})
    # A flipped bit that still decodes: rewrite the saved checksum of one leaf instead.
    record = tmp_path / "ckpt" / "1" / "record" / "metadata"
    meta = json.loads(record.read_text())
    leaf = next(iter(meta["integrity"]["state_sha256"]))
    meta["integrity"]["state_sha256"][leaf] = "0" * 64
    record.write_text(json.dumps(meta))
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        with pytest.raises(CheckpointError, match=re.escape(f"fails its checksum: leaf {leaf}")):
            ckpt.restore(state, 1)


@pytest.mark.parametrize("damage", ["truncate", "mismatch"])
def test_resume__damaged_or_mismatched_queue_files_are_a_clear_error(run_copy, damage):
    replay = run_copy / "replay"
    if damage == "truncate":
        for name in ("15.npz", "20.npz"):
            (replay / name).write_bytes((replay / name).read_bytes()[:1000])
        (run_copy / "replay.npz").unlink()  # the hard link shares the truncated file
        match = r"20\.npz is damaged \(BadZipFile"
    else:  # the two files swapped: each belongs to the other checkpoint
        os.rename(replay / "15.npz", replay / "tmp")
        os.rename(replay / "20.npz", replay / "15.npz")
        os.rename(replay / "tmp", replay / "20.npz")
        match = r"20\.npz belongs to another checkpoint: it was saved at update 15"
    with pytest.raises(ReplayFileError, match=match) as info:
        open_run(config(run_copy, resume=True))
    assert "--fresh-replay" in str(info.value) and "\n" not in str(info.value)
    assert not (run_copy / "damaged").exists()
    # The explicit way forward: the newest checkpoint with an empty queue, recorded.
    counters, queue_len, _ = open_and_close(config(run_copy, resume=True, fresh_replay=True))
    assert counters.updates == 20 and queue_len == 0
    (event,) = recoveries(run_copy)
    assert event["fresh_replay"] and event["resumed_from_update"] == 20


def test_resume__damaged_newest_queue_file_falls_back_to_the_older_pair(run_copy, caplog):
    (run_copy / "replay" / "20.npz").write_bytes(b"PK\x03\x04 not a zip")
    with caplog.at_level(logging.WARNING):
        counters, _, _ = open_and_close(config(run_copy, resume=True))
    assert counters.updates == 15
    assert any("20.npz is damaged" in r.message for r in caplog.records)


def test_queue__bit_flip_fails_the_checksum(tmp_path, base_run):
    path = tmp_path / "q.npz"
    shutil.copy(base_run / "replay" / "20.npz", path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(data)
    with pytest.raises(ReplayFileError, match=str(path)):
        TransitionQueue.load(path)  # caught by the zip member's CRC-32
    # A changed value in a well-formed file (a member rewritten: its CRC is right again).
    with np.load(base_run / "replay" / "20.npz") as file:
        members = {name: file[name] for name in file.files}
    members["data/reward"] = members["data/reward"] + 1.0
    np.savez(path, **members)
    with pytest.raises(ReplayFileError, match="fails its sha256 checksum"):
        TransitionQueue.load(path)


def test_train__fresh_replay_continues_and_the_report_says_so(run_copy):
    train(config(run_copy, env_steps=70, resume=True, fresh_replay=True))
    timings = json.loads((run_copy / "timings.json").read_text())
    assert timings["updates"] == 25 and timings["env_steps"] == 70
    assert "empty transition queue (`--fresh-replay`" in (run_copy / "report.md").read_text()
    assert TransitionQueue.load(run_copy / "replay" / "25.npz").num_steps_added == 10


def cli_args(run_dir: Path, env_steps: int) -> list[str]:
    args = ["train", "--agent", "dreamerv3", "--preset", "debug", "--task", "highway-fast"]
    args += ["--env-steps", str(env_steps), "--warmup-steps", "20", "--checkpoint-every", "5"]
    return [*args, "--eval-episodes", "1", "--run-dir", str(run_dir), "--resume", "--no-progress"]


def no_space_at_call(n: int, real):
    """``real`` that raises ``OSError(ENOSPC)`` on its n-th call (1-based)."""
    calls = {"n": 0}

    def save(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kwargs)

    return save


def assert_intact_pair(run_dir: Path, steps: list[int]) -> None:
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir()) == steps
    assert not [p for p in (run_dir / "replay").iterdir() if p.name.startswith(".tmp-")]
    queue = TransitionQueue.load(run_dir / "replay" / f"{steps[-1]}.npz")
    assert queue.saved_with["updates"] == steps[-1]


def test_cli__queue_save_without_space_is_one_error_then_resume_works(
    run_copy, monkeypatch, capsys
):
    from hanoiworld_jax.cli import main

    monkeypatch.setattr(TransitionQueue, "save", no_space_at_call(1, TransitionQueue.save))
    assert main(cli_args(run_copy, 70)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: could not write the transition queue ")
    assert "No space left on device" in err[-1] and "last good checkpoint 20" in err[-1]
    assert_intact_pair(run_copy, [15, 20])
    monkeypatch.undo()
    counters, _, _ = open_and_close(config(run_copy, env_steps=70, resume=True))
    assert counters.updates == 20  # the lock was released; the pair restores


def test_train__checkpoint_save_without_space_stops_cleanly_then_resume_works(
    run_copy, monkeypatch
):
    # The second save of the resumed run fails: checkpoint 25 is written, 30 is not.
    monkeypatch.setattr(Checkpointer, "save", no_space_at_call(2, Checkpointer.save))
    with pytest.raises(RunWriteError, match="No space left on device") as info:
        train(config(run_copy, env_steps=80, resume=True))
    message = str(info.value)
    assert "could not write checkpoint 30" in message and "\n" not in message
    assert "the last good checkpoint 25" in message and "--resume" in message
    assert_intact_pair(run_copy, [20, 25])
    monkeypatch.undo()
    train(config(run_copy, env_steps=80, resume=True))
    assert json.loads((run_copy / "timings.json").read_text())["updates"] == 30
    steps = [r["step"] for r in read_metrics(run_copy / "metrics.jsonl", kind="train")]
    assert steps[-5:] == [26, 27, 28, 29, 30]


def test_train__overlap_ctrl_c_saves_a_paired_queue_and_resume_makes_the_serial_updates(
    run_copy, monkeypatch
):
    from hanoiworld_jax.agents import world_model_agent

    compiled = world_model_agent.make_train_step  # the module fixture's shared compile
    calls = {"n": 0}

    def interrupt_at_update_28(agent, **kwargs):
        step = compiled(agent, **kwargs)

        def interrupting(state, batch, key):
            calls["n"] += 1
            if calls["n"] == 8:  # resumed at 20; the chunk of env steps 80-90 is in flight
                raise KeyboardInterrupt
            return step(state, batch, key)

        return interrupting

    monkeypatch.setattr(world_model_agent, "make_train_step", interrupt_at_update_28)
    with pytest.raises(KeyboardInterrupt):
        train(config(run_copy, env_steps=100, resume=True, overlap=True))
    # Saved at update 27 after joining the chunk in flight: the queue holds what it says.
    queue = TransitionQueue.load(run_copy / "replay" / "27.npz")
    assert queue.saved_with == {"updates": 27, "env_steps": 90}
    assert queue.num_steps_added == 90
    monkeypatch.undo()
    # The end-of-run diagnostics compile functions of their own and are not what this checks.
    from hanoiworld_jax.training import loop, report

    monkeypatch.setattr(loop, "reward_calibration", lambda run: None)
    monkeypatch.setattr(report, "write_run_report", lambda *args: None)
    train(config(run_copy, env_steps=100, resume=True, overlap=True))
    timings = json.loads((run_copy / "timings.json").read_text())
    # The serial loop's count for 100 env steps: (100 - 20 warm-up) / (B2 x T8 / ratio 8).
    assert timings["updates"] == 40 and timings["env_steps"] == 100
    assert timings["learner_wait"] > 0
    steps = [r["step"] for r in read_metrics(run_copy / "metrics.jsonl", kind="train")]
    assert steps == list(range(1, 41))  # across the serial base run, Ctrl-C and resume
    records = read_metrics(run_copy / "metrics.jsonl", kind="overlap")
    assert records[-1]["replay_ratio"] == 8.0 and records[-1]["train_ratio"] == 8.0
    assert max(r["params_lag"] for r in records) <= 5  # one chunk: 10 env steps, 5 updates
    for step in (35, 40):
        queue = TransitionQueue.load(run_copy / "replay" / f"{step}.npz")
        assert queue.num_steps_added == queue.saved_with["env_steps"]


def test_train__overlap_collector_error_stops_the_run_and_its_last_checkpoint_resumes(
    run_copy, monkeypatch
):
    from hanoiworld_jax.envs.collector import Collector

    real = Collector.collect
    calls = {"n": 0}

    def exploding(self, policy, num_steps):
        calls["n"] += 1
        if calls["n"] == 3:  # env steps 80-90, after checkpoint 25
            real(self, policy, 3)  # part of the chunk reaches the queue
            raise RuntimeError("env exploded")
        return real(self, policy, num_steps)

    monkeypatch.setattr(Collector, "collect", exploding)
    with pytest.raises(RuntimeError, match="env exploded"):
        train(config(run_copy, env_steps=100, resume=True, overlap=True))
    monkeypatch.undo()
    # Nothing was saved after the error: checkpoint 25 restores with a queue of its 80 steps.
    counters, stored, _ = open_and_close(config(run_copy, env_steps=100, resume=True))
    assert (counters.updates, counters.env_steps, stored) == (25, 80, 80)


HOLD_LOCK = textwrap.dedent(
    """
    import sys, time
    from hanoiworld_jax.runlock import RunLock
    lock = RunLock(sys.argv[1]).acquire()
    print("locked", flush=True)
    time.sleep(120)
    """
)


def hold_lock(run_dir: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(run_dir)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_lock__a_second_live_writer_is_refused(run_copy):
    proc = hold_lock(run_copy)
    try:
        with pytest.raises(RunLockedError, match=f"being trained by pid {proc.pid} on "):
            open_run(config(run_copy, resume=True))
        with pytest.raises(RunLockedError):  # without --resume too: the lock comes first
            open_run(config(run_copy))
    finally:
        proc.kill()
        proc.wait()


def test_lock__a_killed_writer_leaves_no_stuck_lock(run_copy, caplog):
    proc = hold_lock(run_copy)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert json.loads((run_copy / ".lock").read_text())["pid"] == proc.pid  # stale record
    with caplog.at_level(logging.WARNING):
        counters, _, _ = open_and_close(config(run_copy, resume=True))
    assert counters.updates == 20
    assert any(f"taking over the lock of pid {proc.pid}" in r.message for r in caplog.records)


def test_lock__is_exclusive_and_released(tmp_path):
    with RunLock(tmp_path) as lock:
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
            RunLock(tmp_path).acquire()
    RunLock(tmp_path).acquire().release()
    assert lock.path.read_text() == ""


def test_queue__old_untagged_file_still_loads(tmp_path):
    # A version-1 file, as queues were saved before the checksum and the checkpoint tag.
    spec = {"embed": ((2,), np.float16), "action": ((), np.int32)}
    queue = TransitionQueue(8, 1, spec, seed=0)
    meta = {
        "format_version": 1,
        "capacity": 8,
        "num_streams": 1,
        "seed": 0,
        "spec": {k: [list(s), d.str] for k, (s, d) in queue.spec.items()},
        "rng_state": queue._rng.bit_generator.state,
    }
    arrays = {f"data/{k}": v[:, :0] for k, v in queue._data.items()}
    np.savez(tmp_path / "old.npz", **arrays, count=queue._count, meta=np.array(json.dumps(meta)))
    loaded = TransitionQueue.load(tmp_path / "old.npz")
    assert len(loaded) == 0 and loaded.saved_with is None


def _after_add_batch(monkeypatch, call: int, action) -> None:
    """Runs ``action()`` right after the ``call``-th ``TransitionQueue.add_batch`` (from 1)."""
    added = {"n": 0}
    add_batch = TransitionQueue.add_batch

    def wrapped(self, steps, streams=None):
        add_batch(self, steps, streams)
        added["n"] += 1
        if added["n"] == call:
            action()

    monkeypatch.setattr(TransitionQueue, "add_batch", wrapped)


def _ctrl_c() -> None:
    raise KeyboardInterrupt


def test_train__serial_ctrl_c_in_a_collect_chunk_saves_a_queue_that_holds_its_counted_steps(
    run_copy, monkeypatch
):
    # Resumed at env step 60: after the 13th add, the chunk 70-80 has stored 3 steps.
    _after_add_batch(monkeypatch, 13, _ctrl_c)
    # checkpoint_every 3: update 25 (after the chunk 60-70) is not on disk when Ctrl-C comes.
    with pytest.raises(KeyboardInterrupt):
        train(config(run_copy, env_steps=100, checkpoint_every=3, resume=True))
    queue = TransitionQueue.load(run_copy / "replay" / "25.npz")
    assert queue.saved_with == {"updates": 25, "env_steps": 73}
    assert queue.num_steps_added == 73  # without the count: 73 stored against 70 counted
    monkeypatch.undo()
    from hanoiworld_jax.training import loop, report

    monkeypatch.setattr(loop, "reward_calibration", lambda run: None)
    monkeypatch.setattr(report, "write_run_report", lambda *args: None)
    train(config(run_copy, env_steps=100, checkpoint_every=3, resume=True))
    timings = json.loads((run_copy / "timings.json").read_text())
    assert timings["updates"] == 40 and timings["env_steps"] == 100
    steps = [r["step"] for r in read_metrics(run_copy / "metrics.jsonl", kind="train")]
    assert steps == list(range(1, 41))


def test_train__sigterm_saves_like_ctrl_c_and_the_handler_is_restored(run_copy, monkeypatch):
    """`kill PID` (SIGTERM) in the middle of a collect chunk saves the paired checkpoint and
    queue as Ctrl-C does (the Ctrl-C test above), then puts the previous handler back."""
    seen = []
    # A handler that does not raise: if train did not install its own, the signal would only be
    # recorded here and pytest.raises below would fail (instead of SIGTERM ending pytest).
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append(signum))
    # The same moment as the Ctrl-C test's: the chunk 70-80 has stored 3 steps.
    _after_add_batch(monkeypatch, 13, lambda: os.kill(os.getpid(), signal.SIGTERM))
    try:
        with pytest.raises(KeyboardInterrupt):
            train(config(run_copy, env_steps=100, checkpoint_every=3, resume=True))
        assert seen == []  # train's handler took the signal
        os.kill(os.getpid(), signal.SIGTERM)  # the test's own handler again, not train's
        assert seen == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, previous)
    queue = TransitionQueue.load(run_copy / "replay" / "25.npz")
    assert queue.saved_with == {"updates": 25, "env_steps": 73}
    assert queue.num_steps_added == 73
