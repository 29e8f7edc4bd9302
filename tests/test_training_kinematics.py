"""The kinematics control through the real `train` path at the debug size, then re-evaluated."""

from __future__ import annotations

import json

import pytest

from hanoiworld_jax.evaluation import EvalConfig
from hanoiworld_jax.logging import read_metrics
from hanoiworld_jax.replay import TransitionQueue
from hanoiworld_jax.training import TrainConfig, evaluate_run, train


def test_train__kinematics_debug_run_replays_vectors_and_reevaluates(tmp_path):
    run_dir = tmp_path / "run"
    cfg = TrainConfig(
        agent="dreamerv3",
        obs="kinematics",
        preset="debug",
        task="highway-fast",
        run_dir=run_dir,
        env_steps=40,
        warmup_steps=20,
        eval_episodes=1,
        progress=False,
    )
    summary = train(cfg)
    queue = TransitionQueue.load(run_dir / "replay.npz")
    assert "vector" in queue.spec and "frame" not in queue.spec and "embed" not in queue.spec
    assert queue.spec["vector"][0] == (42,)
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["train"]["obs"] == "kinematics" and saved["encoder_bundle"] is None
    assert summary["policy"] == "dreamerv3-kinematics" and summary["episodes"] == 1
    records = read_metrics(run_dir / "metrics.jsonl", kind="train")
    assert records and records[-1]["loss/decoder"] is not None
    # The video still shows the road: the frames come from info["frame"].
    assert list((run_dir / "eval").glob("episode_000.*"))

    again = evaluate_run(
        EvalConfig(task="highway-fast", run_dir=run_dir, episodes=1, seed=5, video_episodes=1)
    )
    assert again["policy"] == "dreamerv3-kinematics" and again["seeds"] == [5]
    assert list((run_dir / "eval_seed5").glob("episode_000.*"))


@pytest.mark.parametrize("agent", ["hanoiworld", "vqvae"])
def test_train_config__kinematics_is_the_dreamerv3_control_only(agent):
    with pytest.raises(ValueError, match="--obs kinematics is not for --agent"):
        TrainConfig(agent=agent, obs="kinematics")
    assert TrainConfig(agent="dreamerv3", obs="kinematics", preset="debug").out_dir.name == (
        "dreamerv3-kinematics_highway-fast_debug_seed0"
    )
