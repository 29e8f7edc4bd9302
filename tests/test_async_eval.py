"""``--async-eval`` (training.curves.AsyncCurveEvaluation): the evaluations during training in a
background thread on a snapshot of the train state.

End to end at the debug size on highway-fast with the kinematics control (no encoder stage, no
frames to draw: the cheapest real run), one synchronous and one asynchronous run of the same
seed, compared; then the scheduling rules (one evaluation in flight, the wait, a failed one
dropped) on a fake run whose episodes wait for the test.
"""

from __future__ import annotations

import collections
import json
import logging
import shutil
import threading
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.training import TrainConfig, curves, train
from hanoiworld_jax.training.selection import CurveSelection

# One worker for the module (pyproject's --dist loadgroup): its two training runs are a module
# fixture, which each xdist worker would otherwise train again.
pytestmark = pytest.mark.xdist_group("async_eval")

EVAL_EVERY = 4
"""Curve points at updates 4 and 8 of 10, and at the final update 10 (the schedule does not
divide it): the last one is still in flight when training ends."""
COMPARED = ("updates", "step", "episodes", "reward", "reward_paper", "reward_env",
            "collision_rate", "mean_speed", "length")  # fmt: skip


def config(run_dir: Path, **kwargs) -> TrainConfig:
    return TrainConfig(
        agent="dreamerv3",
        obs="kinematics",
        preset="debug",
        task="highway-fast",
        run_dir=run_dir,
        env_steps=40,
        warmup_steps=20,
        eval_episodes=1,
        eval_every=EVAL_EVERY,
        curve_episodes=1,
        progress=False,
        **kwargs,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same run (same seed) with the evaluations in the learner's thread and in the
    background."""
    root = tmp_path_factory.mktemp("async_eval")
    train(config(root / "sync"))
    train(config(root / "async", async_eval=True))
    return SimpleNamespace(sync=root / "sync", async_=root / "async")


def evals(run_dir: Path) -> list[dict]:
    return read_metrics(run_dir / "metrics.jsonl", kind="eval")


def test_async_eval__same_curve_points_and_updates_as_the_synchronous_run(runs):
    sync, async_ = evals(runs.sync), evals(runs.async_)
    # The same curve points, at the snapshot's update and env step (not where it finished).
    assert [(r["updates"], r["step"]) for r in sync] == [(4, 30), (8, 40), (10, 40)]
    assert [(r["updates"], r["step"]) for r in async_] == [(4, 30), (8, 40), (10, 40)]
    # The same updates for the same env steps.
    steps = {name: [r["step"] for r in read_metrics(d / "metrics.jsonl", kind="train")]
             for name, d in (("sync", runs.sync), ("async", runs.async_))}  # fmt: skip
    assert steps["sync"] == steps["async"] == list(range(1, 11))
    timings = {name: json.loads((d / "timings.json").read_text())
               for name, d in (("sync", runs.sync), ("async", runs.async_))}  # fmt: skip
    for key in ("updates", "env_steps", "episodes"):
        assert timings["sync"][key] == timings["async"][key], key
    # What the learner waited is in the records and the timings, and nothing else is async.
    assert all(r["async"] == 1.0 and r["eval_seconds"] > 0 for r in async_)
    assert all("async" not in r for r in sync)
    assert timings["async"]["eval_wait"] == pytest.approx(sum(r["eval_wait_s"] for r in async_))
    assert "eval_wait" not in timings["sync"]
    # seconds/<phase> are the snapshot's: below the run's final timings, growing point by point;
    # seconds/eval of the first point holds no evaluation yet.
    assert async_[0]["seconds/eval"] < async_[1]["seconds/eval"] <= timings["async"]["eval"]
    assert async_[0]["seconds/train"] < async_[1]["seconds/train"] < timings["async"]["train"]
    assert async_[0]["snapshot_time"] < async_[0]["time"]
    # The final update's evaluation, in flight when training ended, joined at the close.
    for update in (4, 8, 10):
        assert (runs.async_ / "curve" / f"update_{update:07d}" / "summary.json").exists()
    assert (runs.async_ / "learning_curve.png").exists()


def test_async_eval__the_same_episodes_as_the_synchronous_run(runs):
    # The greedy policy on the same parameters (the snapshot of the same update of the same
    # training), the same key and the same curve seeds: the same episodes, exactly.
    sync, async_ = evals(runs.sync), evals(runs.async_)
    for a, b in zip(sync, async_, strict=True):
        assert {k: a.get(k) for k in COMPARED} == {k: b.get(k) for k in COMPARED}
        shares = [{k: v for k, v in r.items() if k.startswith("action/")} for r in (a, b)]
        assert shares[0] == shares[1] and sum(shares[1].values()) == pytest.approx(1.0)
        update = int(a["updates"])
        episodes = [
            (d / "curve" / f"update_{update:07d}" / "episodes.jsonl").read_text()
            for d in (runs.sync, runs.async_)
        ]
        assert episodes[0] == episodes[1]


def test_async_eval__selects_a_curve_point_with_the_state_of_its_update(runs):
    points = {int(r["updates"]) for r in evals(runs.async_)}
    selected = {}
    for name, run_dir in (("sync", runs.sync), ("async", runs.async_)):
        selection = CurveSelection(run_dir, read_only=True)
        try:
            assert selection.update is not None
            template = _template(run_dir)
            selected[name] = selection.restore(template)
        finally:
            selection.close()
    (sync_state, sync_point), (state, point) = selected["sync"], selected["async"]
    assert point["updates"] in points and point["updates"] == sync_point["updates"]
    assert point["env_steps"] == sync_point["env_steps"]
    # The snapshot's state, the one the synchronous run offered at that update: equal leaves.
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(sync_state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Its final evaluation ran after the join; none when the final state (update 10, the
    # last curve point) is the selected one: eval/ is its evaluation then.
    if point["updates"] == 10:
        assert not (runs.async_ / "eval_selected").exists()
    else:
        summary = json.loads((runs.async_ / "eval_selected" / "summary.json").read_text())
        assert summary["selected_update"] == point["updates"]


def _template(run_dir: Path):
    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.training.agent import build_agent
    from hanoiworld_jax.training.observation import setup_observation
    from hanoiworld_jax.training.run_eval import train_config_from_json

    saved = json.loads((run_dir / "config.json").read_text())
    cfg = train_config_from_json(saved["train"])
    agent = build_agent(cfg, setup_observation(cfg, saved["encoder_bundle"]))
    return agent_module(agent).init_state(agent, jax.random.PRNGKey(0))


def test_train_config__async_eval_refuses_what_cannot_work():
    with pytest.raises(ValueError, match="--eval-every N"):
        TrainConfig(preset="debug", async_eval=True)  # debug: eval_every 0
    with pytest.raises(ValueError, match="--collector subprocess with --async-eval"):
        TrainConfig(preset="quick", async_eval=True, collector="ray")
    assert TrainConfig(preset="debug", eval_every=3, async_eval=True, overlap=True).async_eval


# ---- the scheduling rules on a fake run -----------------------------------------------------

State = collections.namedtuple("State", "params")


class FakeLogger:
    def __init__(self):
        self.records: list[tuple[int, dict, str, str]] = []

    def write(self, step, values, kind):
        self.records.append((step, dict(values), kind, threading.current_thread().name))


class FakeSelection:
    def __init__(self):
        self.offers: list[tuple[float, dict]] = []

    def offer(self, state, point):
        self.offers.append((float(state.params["w"]), point))


def fake_run(tmp_path: Path) -> SimpleNamespace:
    return SimpleNamespace(
        cfg=SimpleNamespace(task="highway-fast", curve_seed=200_000, action_repeat=1),
        sched=SimpleNamespace(curve_episodes=1),
        run_dir=tmp_path,
        obs=SimpleNamespace(key="vector"),
        agent=SimpleNamespace(action_spec=SimpleNamespace(discrete=True, size=5)),
        act_fn=None,
        state=State({"w": jnp.asarray(0.0)}),
        counters=SimpleNamespace(updates=0, env_steps=0),
        key_eval=jax.random.PRNGKey(2),
        timings={"train": 0.0, "eval": 0.0},
        logger=FakeLogger(),
        selection=FakeSelection(),
    )


def advance(run, updates: int) -> None:
    """Train steps that donate the state: the old buffers are deleted, as XLA frees them."""
    for _ in range(updates):
        old = run.state.params["w"]
        run.state = State({"w": old + 1.0})
        old.delete()
        run.counters.updates += 1
        run.counters.env_steps += 10
        run.timings["train"] += 1.0


@pytest.fixture
def fake_episodes(monkeypatch):
    """Episodes that finish when the test releases them (or raise), returning the parameter."""
    gates: list[threading.Event] = []
    calls: list[dict] = []

    def episodes(cfg, agent, act_fn, params, obs, key, *, out, episodes, collection, version,
                 env_factory):  # fmt: skip
        assert threading.current_thread().name == "curve-eval" and collection is None
        calls.append({"version": version, "key": key})
        gate = threading.Event()
        gates.append(gate)
        assert gate.wait(10)
        if float(params["w"]) < 0:
            raise RuntimeError("env exploded")
        summary = {"episodes": 1, "reward": {"mean": float(params["w"]), "std": 0.0}}
        return {**summary, "action_fractions": {"LANE_LEFT": 1.0, "IDLE": 0.0}}

    monkeypatch.setattr(curves, "_curve_episodes", episodes)
    monkeypatch.setattr(curves, "plot_learning_curve", lambda run_dir: None)
    return SimpleNamespace(gates=gates, calls=calls)


def wait_for(predicate) -> None:
    for _ in range(1000):
        if predicate():
            return
        threading.Event().wait(0.01)
    raise AssertionError("timed out")


def test_async_curve_evaluation__one_in_flight_waits_and_records_the_snapshot(
    tmp_path, fake_episodes, caplog
):
    run = fake_run(tmp_path)
    evaluation = curves.AsyncCurveEvaluation(run)
    advance(run, 3)
    evaluation.start(run)  # update 3, w = 3
    advance(run, 2)  # the snapshot's buffers are its own: these steps delete the old ones
    evaluation.poll(run)
    assert evaluation.in_flight == 3 and run.logger.records == []  # still running
    advance(run, 1)
    wait_for(lambda: len(fake_episodes.gates) == 1)
    threading.Timer(0.3, fake_episodes.gates[0].set).start()
    with caplog.at_level(logging.INFO, logger="hanoiworld_jax.training.curves"):
        evaluation.start(run)  # update 6: waits for update 3's first
    assert "the evaluation of update 3 still runs; the learner waits" in caplog.text
    assert run.timings["eval_wait"] >= 0.25
    step, record, kind, thread = run.logger.records[0]
    assert (step, kind, thread) == (30, "eval", "MainThread")
    assert record["updates"] == 3 and record["reward"] == 3.0 and record["async"]
    assert record["seconds/train"] == 3.0 and record["eval_wait_s"] >= 0.25
    assert run.selection.offers == [(3.0, {**record, "env_steps": 30})]
    assert fake_episodes.calls[0]["version"] == 3
    np.testing.assert_array_equal(
        fake_episodes.calls[0]["key"], jax.random.fold_in(run.key_eval, 3)
    )
    # A finished one is collected after the next update, without waiting.
    wait_for(lambda: len(fake_episodes.gates) == 2)
    fake_episodes.gates[1].set()
    wait_for(lambda: not evaluation._job.thread.is_alive())
    wait = run.timings["eval_wait"]
    advance(run, 1)
    evaluation.poll(run)
    assert evaluation.in_flight is None and run.timings["eval_wait"] == wait
    # One in flight at the run's close is joined: its record and offer land.
    advance(run, 1)
    evaluation.start(run)  # update 8
    wait_for(lambda: len(fake_episodes.gates) == 3)
    threading.Timer(0.2, fake_episodes.gates[2].set).start()
    with caplog.at_level(logging.INFO, logger="hanoiworld_jax.training.curves"):
        evaluation.close(run)
    assert "update 8 in flight before closing the run" in caplog.text
    assert [(s, r["updates"], r["reward"]) for s, r, _, _ in run.logger.records] == [
        (30, 3, 3.0),
        (60, 6, 6.0),
        (80, 8, 8.0),
    ]
    assert [w for w, _ in run.selection.offers] == [3.0, 6.0, 8.0]


def test_async_curve_evaluation__a_failed_evaluation_is_logged_and_dropped(
    tmp_path, fake_episodes, caplog
):
    run = fake_run(tmp_path)
    run.state = State({"w": jnp.asarray(-5.0)})
    evaluation = curves.AsyncCurveEvaluation(run)
    evaluation.start(run)
    wait_for(lambda: len(fake_episodes.gates) == 1)
    fake_episodes.gates[0].set()
    with caplog.at_level(logging.ERROR, logger="hanoiworld_jax.training.curves"):
        evaluation.join(run)
    assert "update 0 failed and is dropped" in caplog.text and "env exploded" in caplog.text
    assert run.logger.records == [] and run.selection.offers == []
    # The run goes on: the next curve point is evaluated.
    run.state = State({"w": jnp.asarray(2.0)})
    evaluation.start(run)
    wait_for(lambda: len(fake_episodes.gates) == 2)
    fake_episodes.gates[1].set()
    evaluation.close(run)
    assert [r["reward"] for _, r, _, _ in run.logger.records] == [2.0]


class Interrupted:
    """A thread whose join is interrupted, as by a Ctrl-C while the learner waits."""

    def __init__(self, thread: threading.Thread):
        self.thread = thread

    def is_alive(self) -> bool:
        return self.thread.is_alive()

    def join(self, timeout=None):
        raise KeyboardInterrupt


def test_async_curve_evaluation__ctrl_c_while_closing_drops_the_one_in_flight(
    tmp_path, fake_episodes, caplog
):
    run = fake_run(tmp_path)
    evaluation = curves.AsyncCurveEvaluation(run)
    evaluation.start(run)
    wait_for(lambda: len(fake_episodes.gates) == 1)
    evaluation._job.thread = Interrupted(evaluation._job.thread)
    with caplog.at_level(logging.WARNING, logger="hanoiworld_jax.training.curves"):
        evaluation.close(run)  # returns: the rest of the run's close goes on
    assert "update 0 in flight is dropped" in caplog.text
    assert evaluation.in_flight is None and run.logger.records == []
    fake_episodes.gates[0].set()


def test_final_curve_point__not_evaluated_again_when_a_finished_run_is_reopened(runs, tmp_path):
    # Last in the module: a copy of the synchronous run, opened again with --resume at the same
    # budget, trains nothing and makes no second curve point at the final update.
    run_dir = tmp_path / "sync"
    shutil.copytree(runs.sync, run_dir)
    before = [(r["updates"], r["step"]) for r in evals(run_dir)]
    train(config(run_dir, resume=True))
    assert (
        [(r["updates"], r["step"]) for r in evals(run_dir)]
        == before
        == [
            (4, 30),
            (8, 40),
            (10, 40),
        ]
    )
