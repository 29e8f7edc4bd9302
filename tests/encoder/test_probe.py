"""Ridge-regression linear probe."""

from __future__ import annotations

import numpy as np
import pytest

from hanoiworld_jax.encoder import probe


def test_r2_score__hand_value():
    # SSE = 1, SST around mean 2 = 2 -> 1 - 1/2.
    y = np.array([1.0, 2.0, 3.0])
    assert probe.r2_score(y, np.array([1.0, 2.0, 2.0])) == pytest.approx(0.5)
    assert probe.r2_score(y, np.full(3, 2.0)) == pytest.approx(0.0)


def test_ridge_path__small_lambda_matches_least_squares_primal_and_dual():
    rng = np.random.default_rng(0)
    for n, d in ((50, 4), (6, 10)):  # primal (n >= D) and dual (n < D) forms
        x = rng.normal(size=(n, d))
        y = rng.normal(size=(n, 2))
        path = probe.RidgePath(x, y)
        xs = (x - x.mean(0)) / x.std(0)
        lam = 0.7
        expected = np.linalg.solve(xs.T @ xs + lam * np.eye(d), xs.T @ (y - y.mean(0)))
        np.testing.assert_allclose(path.weights(lam), expected, rtol=1e-6, atol=1e-9)


def _labels(x: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "speed": 20.0 + 3.0 * x[:, 0] - x[:, 1],
        "leader_distance": 10.0 + 2.0 * x[:, 2],
        "lane": np.digitize(x[:, 3], [-0.5, 0.5]).astype(np.int32),
    }


def test_linear_probe__recovers_linear_labels_on_held_out_frames():
    rng = np.random.default_rng(1)
    x_train = rng.normal(size=(400, 8))
    x_test = rng.normal(size=(100, 8))
    episode = np.repeat(np.arange(40), 10)
    result = probe.linear_probe(x_train, _labels(x_train), x_test, _labels(x_test), episode)
    assert result["speed_r2"] > 0.99
    assert result["leader_distance_r2"] > 0.99
    # Thresholds of one feature are close to linearly separable by the one-hot ridge.
    assert result["lane_accuracy"] > 0.8 > result["lane_majority_accuracy"]
    assert result["n_train"] == 400 and result["n_test"] == 100
    assert set(result["lambda"]) == {"speed", "leader_distance", "lane"}


def test_linear_probe__noise_features_score_near_zero():
    rng = np.random.default_rng(2)
    x_train, x_test = rng.normal(size=(300, 8)), rng.normal(size=(100, 8))
    labels_train = _labels(rng.normal(size=(300, 8)))
    labels_test = _labels(rng.normal(size=(100, 8)))
    result = probe.linear_probe(x_train, labels_train, x_test, labels_test)
    assert result["speed_r2"] < 0.1


def test_linear_probe__missing_labels_are_named():
    x = np.zeros((10, 2))
    with pytest.raises(ValueError, match="lane"):
        probe.linear_probe(x, {"speed": np.zeros(10)}, x, {"speed": np.zeros(10)})


def test_pixel_features__block_means_of_every_frame_of_a_clip():
    clips = np.zeros((1, 2, 4, 4, 3), np.uint8)
    clips[0, 1, :2, :2] = 255  # top-left 2x2 block of the second frame is white
    feats = probe.pixel_features(clips)
    assert feats.shape == (1, 2 * 2 * 2 * 3)
    grid = feats.reshape(2, 2, 2, 3)
    np.testing.assert_allclose(grid[1, 0, 0], 1.0)
    assert grid.sum() == 3.0  # nothing else lit
    assert probe.pixel_features(clips[:, 0]).shape == (1, 12)  # still frames


def test_mean_scores__averages_the_seeds_and_keeps_each():
    runs = [
        {
            "speed_r2": 0.1,
            "leader_distance_r2": 0.5,
            "lane_accuracy": 1.0,
            "lane_majority_accuracy": 0.3,
            "n_train": 5,
            "n_test": 2,
        },
        {
            "speed_r2": 0.3,
            "leader_distance_r2": 0.7,
            "lane_accuracy": 0.5,
            "lane_majority_accuracy": 0.3,
            "n_train": 5,
            "n_test": 2,
        },
    ]
    out = probe.mean_scores(runs)
    assert out["speed_r2"] == pytest.approx(0.2) and out["lane_accuracy"] == 0.75
    assert out["leader_distance_r2_per_seed"] == [0.5, 0.7]
    assert out["n_test"] == 2


def test_constant_scores__training_mean_and_majority_lane_by_hand():
    train = {
        "speed": np.array([1.0, 3.0]),
        "leader_distance": np.array([0.0, 4.0]),
        "lane": np.array([1, 1, 0])[:2],
    }
    test = {
        "speed": np.array([2.0, 4.0]),
        "leader_distance": np.array([2.0, 2.0 + 1e-9]),
        "lane": np.array([1, 0]),
    }
    out = probe.constant_scores(train, test)
    # speed: predict 2 -> SSE 4, SST around 3 = 2 -> R^2 = -1.
    assert out["speed_r2"] == pytest.approx(-1.0)
    assert out["lane_accuracy"] == 0.5
