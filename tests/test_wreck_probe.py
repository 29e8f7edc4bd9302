"""experiments/wreck_probe.py: labels from the simulator, the agent's clips, the AUC and the
cross-validated ridge probe (known answers), and one collected episode of two views."""

from __future__ import annotations

import importlib.util
import types
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "wreck_probe.py"


@pytest.fixture(scope="module")
def wp():
    spec = importlib.util.spec_from_file_location("wreck_probe", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _vehicle(x, y, crashed=True, heading=0.0):
    return types.SimpleNamespace(position=np.array([x, y]), crashed=crashed, heading=heading)


def test_wreck_labels__distance_cone_and_only_crashed_npcs(wp):
    ego = _vehicle(0.0, 0.0, crashed=True)  # the ego's own crash is not a wreck ahead of it

    def base(*others):
        return types.SimpleNamespace(
            vehicle=ego, road=types.SimpleNamespace(vehicles=[ego, *others])
        )

    assert wp.wreck_labels(base(_vehicle(10, 0)), 20, 25) == (True, True, 10.0)
    assert wp.wreck_labels(base(_vehicle(-10, 0)), 20, 25) == (True, False, 10.0)  # behind
    assert wp.wreck_labels(base(_vehicle(0, 15)), 20, 25) == (True, False, 15.0)  # beside (90°)
    assert wp.wreck_labels(base(_vehicle(22, 0)), 20, 25) == (False, True, 22.0)  # ahead, not near
    assert wp.wreck_labels(base(_vehicle(5, 0, crashed=False)), 20, 25) == (False, False, np.inf)
    ego.heading = np.pi / 2  # facing +y: the car at (0, 15) is now ahead
    assert wp.wreck_labels(base(_vehicle(0, 15)), 20, 25)[1]


def test_agent_clips__pair_each_frame_with_the_one_lag_steps_before_in_its_episode(wp):
    frames = np.arange(9, dtype=np.uint8)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    t = np.array([0, 1, 2, 3, 4, 5, 0, 1, 2])  # two episodes
    clips = wp.agent_clips(frames, t, lag=4)
    assert clips.shape == (9, 2, 2, 2, 3)
    assert clips[:, 0, 0, 0, 0].tolist() == [0, 0, 0, 0, 0, 1, 6, 6, 6]
    assert clips[:, 1, 0, 0, 0].tolist() == list(range(9))


def test_roc_auc__known_values(wp):
    assert wp.roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert wp.roc_auc(np.array([1.0, 2.0, 3.0]), np.array([0, 1, 1])) == 1.0
    assert wp.roc_auc(np.array([3.0, 2.0, 1.0]), np.array([0, 1, 1])) == 0.0
    with pytest.raises(ValueError, match="both classes"):
        wp.roc_auc(np.array([1.0, 2.0]), np.array([1, 1]))


def test_ridge_probe__finds_a_planted_linear_signal_and_not_noise(wp):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1000, 20)) * rng.uniform(0.1, 10, size=20)  # unequal scales
    signal = x[:, 3] / x[:, 3].std() + 0.1 * rng.normal(size=1000) > 1.0
    noise = rng.random(1000) < 0.2
    targets = np.stack([np.where(signal, 1.0, -1.0), np.where(noise, 1.0, -1.0)], 1)
    groups = np.arange(1000) // 10
    scores = wp.ridge_oof_scores(x, targets, groups, lambdas=(10.0,))[10.0]
    assert wp.roc_auc(scores[:, 0], signal) > 0.95
    assert 0.35 < wp.roc_auc(scores[:, 1], noise) < 0.65


def test_collect__one_episode_of_two_views_in_lockstep(wp):
    data = wp.collect(["roundabout-fast", "roundabout-fast-zoom"], 1, 300000, 20.0, 25.0)
    n = len(data["t"])
    assert (
        data["frames_roundabout-fast"].shape
        == data["frames_roundabout-fast-zoom"].shape
        == (n, 64, 64, 3)
    )
    assert data["t"].tolist() == list(range(n)) and set(data["episode"].tolist()) == {0}
    # Two views of one simulation, not one frame twice.
    assert not np.array_equal(data["frames_roundabout-fast"], data["frames_roundabout-fast-zoom"])
    with pytest.raises(SystemExit, match="views of one simulation"):
        wp.collect(["roundabout-fast", "merge-fast"], 1, 0, 20.0, 25.0)
