"""experiments/reward_fit.py: world-model-only fits on a run's replay, measured on held-out steps.

One debug kinematics run on highway-fast gives the replay (no encoder stage, small MLPs).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import TrainConfig, train

pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "reward_fit.py"


def _script():
    spec = importlib.util.spec_from_file_location("reward_fit", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("fit") / "run"
    train(
        TrainConfig(
            preset="debug",
            agent="dreamerv3",
            obs="kinematics",
            task="highway-fast",
            run_dir=run_dir,
            env_steps=200,
            warmup_steps=100,
            eval_episodes=1,
            progress=False,
        )
    )
    return run_dir


def test_split_by_time__holds_out_each_streams_last_steps_from_a_fresh_start(run_dir):
    queue = TransitionQueue.load(run_dir / "replay.npz")
    train_part, heldout = _script().split_by_time(queue, 0.25)
    whole = queue.read_stream(0)
    n = len(whole["reward"])
    first, last = train_part.read_stream(0), heldout.read_stream(0)
    assert len(first["reward"]) == n - n // 4 and len(first["reward"]) + len(last["reward"]) == n
    np.testing.assert_array_equal(
        np.concatenate([first["vector"], last["vector"]]), whole["vector"]
    )
    np.testing.assert_array_equal(
        np.concatenate([first["reward"], last["reward"]]), whole["reward"]
    )
    assert last["is_first"][0]  # the RSSM starts afresh at the split


def test_reward_fit__a_learning_rate_fits_the_reward_and_a_dead_one_does_not(run_dir, tmp_path):
    out = tmp_path / "fit.json"
    args = ["--run-dir", str(run_dir), "--lr", "1e-12", "1e-2", "--updates", "60", "--every", "30"]
    assert _script().main([*args, "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    dead = [r for r in rows if r["lr"] == 1e-12]
    live = [r for r in rows if r["lr"] == 1e-2]
    assert [r["update"] for r in dead] == [r["update"] for r in live] == [30, 60]
    # The zero-initialised reward head predicts 0 until it learns: a dead learner stays there.
    assert all(abs(r["other"]) < 1e-3 and abs(r["terminal"]) < 1e-3 for r in dead)
    # ln(31 bins) = 3.43 at the debug size's uniform start; a learner leaves it.
    assert dead[-1]["train_reward_loss"] > 3.0
    assert live[-1]["train_reward_loss"] < 0.5 * dead[-1]["train_reward_loss"]
    assert live[-1]["other"] > 0.1  # the mean reward of highway-fast's non-crash steps is ~0.6


def test_reward_fit__refuses_a_directory_without_a_replay(tmp_path):
    with pytest.raises(SystemExit, match="no config.json"):
        _script().main(["--run-dir", str(tmp_path)])


def test_reward_fit__refuses_a_heldout_run_of_another_observation(run_dir, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "replay.npz").symlink_to(run_dir / "replay.npz")
    saved = json.loads((run_dir / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**saved, "encoder_bundle": "elsewhere"}))
    with pytest.raises(SystemExit, match="observes differently"):
        _script().main(["--run-dir", str(run_dir), "--heldout-run", str(other)])
