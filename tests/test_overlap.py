"""``--overlap`` scheduling (training.overlap) on a fake run: a collector that writes its chunk
into a real transition queue step by step (so a chunk is really half in the queue while it
runs) and a train step that does nothing. Each run takes well under a second, so the serial
loop and the overlapped one are compared on several schedules; the end-to-end runs (Ctrl-C,
a collector error, resume) are in tests/test_reliability.py.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import loop, overlap
from hanoiworld_jax.training.collection import CollectResult
from hanoiworld_jax.training.config import RUN_PRESETS

BATCH, SEQ = 2, 4


class FakeCollection:
    """Writes ``calls * num_envs`` steps into the queue, one call at a time with a short sleep,
    and checks the collector is never more than one chunk ahead of the serial loop."""

    def __init__(
        self,
        queue: TransitionQueue,
        num_envs: int,
        fail_at: int | None = None,
        call_s: float = 0.0005,
    ):
        self.queue, self.num_envs, self.fail_at, self.call_s = queue, num_envs, fail_at, call_s
        self.run: loop.Run | None = None
        self.chunks = 0
        self.threads: set[str] = set()

    def collect(self, spec, params, calls, params_version=0):
        run = self.run
        self.chunks += 1
        self.threads.add(threading.current_thread().name)
        if spec.kind == "agent":
            assert int(params["version"]) == params_version
            if threading.current_thread().name == "collector":
                # A copy, never the train state's own buffers (the next train step donates).
                assert params is not run.state.params
        # Never more than one chunk ahead: the learner has reached the target of the steps
        # counted before the last chunk.
        chunk = run.sched.collect_chunk * run.sched.num_envs
        behind = loop.update_target(
            run,
            env_steps=max(run.counters.env_steps - chunk, 0),
            stored=max(len(self.queue) - chunk, 0),
        )
        assert params_version >= behind
        for i in range(calls):
            if self.fail_at == self.chunks and i == 2:
                raise RuntimeError("env exploded")
            # action: the step's index in its stream (the train step checks it was counted).
            step = {
                "embed": np.zeros((self.num_envs, 3), np.float16),
                "action": self.queue.counts().astype(np.int32),
                "reward": np.zeros(self.num_envs, np.float32),
                "is_first": np.zeros(self.num_envs, bool),
                "is_last": np.zeros(self.num_envs, bool),
                "is_terminal": np.zeros(self.num_envs, bool),
            }
            self.queue.add_batch(step)
            time.sleep(self.call_s)
        return CollectResult([], None)

    def close(self):
        pass


class FakeCheckpointer:
    """Records each save with the queue's steps at that moment."""

    def __init__(self, run_dir: Path):
        self.directory = run_dir / "checkpoints"
        self.saves: list[tuple[int, int, int]] = []
        self.queue: TransitionQueue | None = None

    def latest_step(self):
        return self.saves[-1][0] if self.saves else None

    def all_steps(self):
        return [s[0] for s in self.saves]

    def save(self, step, state, record, force=False):
        counters = record["counters"]
        self.saves.append((step, counters["env_steps"], self.queue.num_steps_added))

    def wait_until_finished(self):
        pass

    def close(self):
        pass


class FakeLogger:
    def __init__(self):
        self.records: list[tuple[int, dict, str]] = []

    def write(self, step, values, kind):
        self.records.append((step, dict(values), kind))

    def close(self):
        pass


def fake_run(
    tmp_path: Path,
    fail_at: int | None = None,
    learner_s: float = 0.0,
    call_s: float = 0.0005,
    **schedule,
) -> loop.Run:
    """A run of the fake collector and train step; ``run.batches`` lists the ``action`` array
    of every batch the train step got, in order."""
    sched = dataclasses.replace(RUN_PRESETS["debug"], **schedule)
    queue = TransitionQueue(
        sched.replay_capacity,
        sched.num_envs,
        {"embed": ((3,), np.float16), "action": ((), np.int32)},
        0,
    )
    collection = FakeCollection(queue, sched.num_envs, fail_at, call_s)
    checkpointer = FakeCheckpointer(tmp_path)
    checkpointer.queue = queue
    (tmp_path / loop.REPLAY_DIR).mkdir(parents=True, exist_ok=True)
    holder: dict = {}

    def train_step(state, batch, key):
        run = holder["run"]
        # The learner never runs ahead of the ratio for the env steps counted.
        assert run.counters.updates < loop.update_target(run, stored=run.counters.env_steps)
        # Every sampled step was counted: none of a chunk still in flight.
        assert batch["action"].max() < run.counters.env_steps // run.sched.num_envs
        run.batches.append(np.array(batch["action"]))
        time.sleep(learner_s)
        return {"version": state["version"] + 1}, {"finite": 1.0}

    run = loop.Run(
        cfg=SimpleNamespace(seed=0, overlap=True),
        sched=sched,
        run_dir=tmp_path,
        obs=SimpleNamespace(to_batch=lambda batch: batch),
        agent=SimpleNamespace(cfg=SimpleNamespace(batch_size=BATCH, seq_len=SEQ)),
        state=SimpleNamespace(params={"version": jnp.zeros((), jnp.int32)}),
        train_step=None,
        act_fn=None,
        key_act=jax.random.PRNGKey(0),
        key_train=jax.random.PRNGKey(1),
        key_eval=jax.random.PRNGKey(2),
        counters=loop.Counters(),
        queue=queue,
        queue_path=tmp_path / loop.LATEST_QUEUE,
        collector=collection,
        checkpointer=checkpointer,
        logger=FakeLogger(),
    )

    def step(state, batch, key):
        params, metrics = train_step(state.params, batch, key)
        return SimpleNamespace(params=params), metrics

    run.train_step = step
    run.batches = []
    holder["run"] = run
    collection.run = run
    return run


def serial(run: loop.Run) -> None:
    while not run.done:
        loop.collect_phase(run)
        loop.update_phase(run)


SCHEDULES = [
    # A partial last chunk, a fractional number of env steps per update, several envs,
    # checkpoints inside chunks; a learner slower than the collector (seconds per update, so
    # checkpoints join a finished chunk and the collector waits) and one faster (it waits).
    (dict(env_steps=120, warmup_steps=40, train_ratio=8.0, collect_chunk=10), 0.003),
    (dict(env_steps=97, warmup_steps=13, train_ratio=3.0, collect_chunk=7), 0.0),
    (dict(env_steps=90, warmup_steps=20, train_ratio=16.0, collect_chunk=5, num_envs=3), 0.0),
]


@pytest.mark.parametrize(("schedule", "learner_s"), SCHEDULES)
@pytest.mark.parametrize("checkpoint_every", [3, 1000])
def test_overlap__same_updates_as_serial_and_every_checkpoint_pairs_its_queue(
    tmp_path, schedule, learner_s, checkpoint_every
):
    schedule = dict(schedule, checkpoint_every=checkpoint_every)
    plain = fake_run(tmp_path / "serial", **schedule)
    serial(plain)
    run = fake_run(tmp_path / "overlap", learner_s=learner_s, **schedule)
    overlap.train_overlapped(run)
    assert (run.counters.updates, run.counters.env_steps) == (
        plain.counters.updates,
        plain.counters.env_steps,
    )
    assert run.counters.updates == loop.update_target(run) > 0
    assert run.collector.threads == {"collector"} and not run.chunk_in_flight
    # Each checkpoint's queue held exactly the steps its counters say (nothing in flight).
    saves = run.checkpointer.saves
    assert [s[0] for s in saves] == [s[0] for s in plain.checkpointer.saves]
    assert all(env_steps == stored for _, env_steps, stored in saves)
    records = [r for _, r, kind in run.logger.records if kind == "overlap"]
    assert len(records) == run.counters.collect_calls + 1
    assert records[-1]["replay_ratio"] == pytest.approx(
        run.counters.updates * BATCH * SEQ / (run.counters.env_steps - run.sched.warmup_steps)
    )
    chunk_updates = run.sched.collect_chunk * run.sched.num_envs / run.steps_per_update
    assert max(r["params_lag"] for r in records) <= np.ceil(chunk_updates)
    assert run.timings["learner_wait"] > 0
    if learner_s:
        assert run.timings["collector_wait"] > 0 and max(r["params_lag"] for r in records) > 0


@pytest.mark.parametrize(("schedule", "learner_s"), SCHEDULES[:1] + SCHEDULES[2:])
def test_overlap__the_same_batches_whatever_the_threads_timing(tmp_path, schedule, learner_s):
    # A learner slower than the collector, then one faster with a slower collector: the joins
    # fall at the same updates, and every batch is drawn from the steps counted, so the runs
    # train on the same batches (before the counted snapshot, batches held whatever part of
    # the chunk in flight the collector had written: two runs of a seed differed).
    runs = []
    for i, (learner, call) in enumerate([(learner_s, 0.0005), (0.0, 0.002)]):
        run = fake_run(tmp_path / str(i), learner_s=learner, call_s=call, **schedule)
        overlap.train_overlapped(run)
        runs.append(run)
    first, second = runs
    assert len(first.batches) == len(second.batches) == first.counters.updates > 0
    for a, b in zip(first.batches, second.batches, strict=True):
        np.testing.assert_array_equal(a, b)


def test_overlap__collector_error_stops_the_run_and_nothing_is_saved_after_it(tmp_path):
    run = fake_run(
        tmp_path,
        fail_at=8,
        env_steps=120,
        warmup_steps=40,
        train_ratio=8.0,
        collect_chunk=10,
        checkpoint_every=5,
    )
    with pytest.raises(RuntimeError, match="env exploded"):
        overlap.train_overlapped(run)
    # Chunk 8 (env steps 70-80) wrote 2 steps before it failed: in the queue, not counted.
    assert run.queue.num_steps_added == run.counters.env_steps + 2 and run.chunk_in_flight
    saves = list(run.checkpointer.saves)
    # Update 25 would join the failed chunk: the error, not a save (updates 21-24 are lost
    # with the run, as after any crash; checkpoint 20 resumes them).
    assert [s[0] for s in saves] == [5, 10, 15, 20]
    assert all(env_steps == stored for _, env_steps, stored in saves)
    run.counters.updates += 1
    run.save()  # what a Ctrl-C handler would try: refused, the last checkpoint stays
    assert run.checkpointer.saves == saves


def test_train_config__overlap_with_ray_collectors_is_refused_naming_the_fix():
    from hanoiworld_jax.training import TrainConfig

    with pytest.raises(ValueError, match="--collector subprocess with --overlap"):
        TrainConfig(agent="dreamerv3", preset="debug", collector="ray", overlap=True)
