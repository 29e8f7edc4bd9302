"""The 2-layer MLP probe beside the linear one, and how probe.json and probe.md hold both."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hanoiworld_jax.encoder import probe
from hanoiworld_jax.encoder.frames import FrameSet
from hanoiworld_jax.encoder.mlp_probe import MLPProbeConfig, mlp_probe

# Every test fits on [320 fitting frames, 8 features] (400 frames, 40 episodes, 8 of them the
# validation split), so the jitted fit compiles once for the module.
N_TRAIN, N_TEST, DIM = 400, 100, 8


def _nonlinear_labels(x: np.ndarray) -> dict[str, np.ndarray]:
    """Even functions of the features: uncorrelated with every feature, so no linear map of
    them (the ridge) predicts better than the mean, while one hidden layer can."""
    return {
        "speed": x[:, 0] ** 2,
        "leader_distance": 10.0 + 3.0 * np.abs(x[:, 1]),
        "lane": (np.abs(x[:, 2]) > 0.8).astype(np.int32),  # outer band vs inner band
    }


def _data(seed: int, labels=_nonlinear_labels):
    rng = np.random.default_rng(seed)
    x_train, x_test = rng.normal(size=(N_TRAIN, DIM)), rng.normal(size=(N_TEST, DIM))
    episode = np.repeat(np.arange(N_TRAIN // 10), 10)
    return x_train, labels(x_train), x_test, labels(x_test), episode


def test_mlp_probe__recovers_even_functions_the_linear_probe_cannot():
    x_train, y_train, x_test, y_test, episode = _data(0)
    mlp = mlp_probe(x_train, y_train, x_test, y_test, episode)
    ridge = probe.linear_probe(x_train, y_train, x_test, y_test, episode)
    assert mlp["speed_r2"] > 0.8 and ridge["speed_r2"] < 0.1
    assert mlp["leader_distance_r2"] > 0.8 and ridge["leader_distance_r2"] < 0.1
    # |x2| > 0.8 splits the classes by two thresholds of one feature: separable, not linearly.
    assert mlp["lane_accuracy"] > 0.85 and ridge["lane_accuracy"] < 0.7
    assert mlp["lane_majority_accuracy"] == ridge["lane_majority_accuracy"]
    assert (mlp["n_train"], mlp["n_test"], mlp["hidden"]) == (N_TRAIN, N_TEST, 256)
    assert set(mlp["steps"]) == {"speed", "leader_distance", "lane"}


def test_mlp_probe__noise_features_stay_at_the_constant_floor():
    # Labels independent of the features: early stopping must keep (nearly) the untrained probe,
    # which predicts the training mean, not a fitted function that scores far below it.
    x_train, _, x_test, _, episode = _data(1)
    _, y_train, _, y_test, _ = _data(2)
    result = mlp_probe(x_train, y_train, x_test, y_test, episode)
    assert result["speed_r2"] > -0.1 and result["leader_distance_r2"] > -0.1


def test_mlp_probe__deterministic_given_the_seed():
    x_train, y_train, x_test, y_test, episode = _data(3)
    first = mlp_probe(x_train, y_train, x_test, y_test, episode, seed=5)
    assert mlp_probe(x_train, y_train, x_test, y_test, episode, seed=5) == first
    other = mlp_probe(x_train, y_train, x_test, y_test, episode, seed=6)
    assert other["speed_r2"] != first["speed_r2"]


def test_mlp_probe__bad_config_and_missing_labels_are_named():
    with pytest.raises(ValueError, match="eval_every"):
        MLPProbeConfig(steps=30, eval_every=20)
    with pytest.raises(ValueError, match="hidden"):
        MLPProbeConfig(hidden=0)
    x = np.zeros((10, 2))
    with pytest.raises(ValueError, match="lane"):
        mlp_probe(x, {"speed": np.zeros(10)}, x, {"speed": np.zeros(10)})


def _scores(value: float) -> dict:
    return {
        "speed_r2": value,
        "leader_distance_r2": value,
        "lane_accuracy": value,
        "lane_majority_accuracy": 0.5,
        "n_train": 4,
        "n_test": 2,
    }


def test_mean_scores__averages_the_mlp_entries_too():
    runs = [dict(_scores(0.2), mlp=_scores(0.4)), dict(_scores(0.4), mlp=_scores(0.8))]
    out = probe.mean_scores(runs)
    assert out["speed_r2"] == pytest.approx(0.3)
    assert out["mlp"]["speed_r2"] == pytest.approx(0.6)
    assert out["mlp"]["lane_accuracy_per_seed"] == [0.4, 0.8]
    assert "mlp" not in probe.mean_scores([_scores(0.2), dict(_scores(0.4), mlp=_scores(0.8))])


class _PixelEncoder:
    """Stands in for an EncoderBundle in the pipeline's probe: pixels as the embedding."""

    embed_dim = 2 * 4 * 4 * 3

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def embed_many(self, clips: np.ndarray) -> np.ndarray:
        return probe.pixel_features(clips) * self.scale

    def backbone_features_many(self, clips: np.ndarray) -> np.ndarray:
        return probe.pixel_features(clips) + self.scale


def test_pipeline_probe__reports_the_mlp_beside_each_linear_result_and_the_table():
    from hanoiworld_jax.encoder import PRESETS
    from hanoiworld_jax.encoder.pipeline import _probe

    rng = np.random.default_rng(4)
    n = 120
    lane = rng.integers(0, 3, n).astype(np.int32)
    frames = np.zeros((n, 8, 8, 3), np.uint8)
    frames[np.arange(n), 2 * lane + 1, 2] = 255  # the lane lights one pixel row
    labels = {
        "speed": rng.normal(size=n),
        "lane": lane,
        "leader_distance": lane + 0.1 * rng.normal(size=n),
    }
    frames_set = FrameSet(frames=frames, episode=np.arange(n) // 6, labels=labels)
    train, test = frames_set.split_episodes(0.2, seed=0)
    cfg = dataclasses.replace(PRESETS["debug"], mlp_probe=True)
    result = _probe(cfg, _PixelEncoder(1.0), [_PixelEncoder(2.0), _PixelEncoder(3.0)], train, test)
    entries = [
        result["trained"],
        *result["random_seeds"],
        result["backbone_tokens"]["trained"],
        result["pixels"],
    ]
    for entry in entries:
        assert set(probe.RANDOM_KEYS) <= set(entry["mlp"]) and "lambda" in entry  # linear kept
        assert entry["mlp"]["lane_accuracy"] > 0.9  # one lit pixel row per lane
    for mean in (result["random"], result["backbone_tokens"]["random"]):
        assert len(mean["mlp"]["speed_r2_per_seed"]) == 2
    table = probe.probe_markdown(result)
    row = next(line for line in table.splitlines() if line.startswith("| trained encoder"))
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    trained = result["trained"]
    expected = [
        f"{value:.3f}" for key in probe.RANDOM_KEYS for value in (trained[key], trained["mlp"][key])
    ]
    assert cells[1:] == expected  # linear, MLP per label
    off = _probe(
        dataclasses.replace(cfg, mlp_probe=False),
        _PixelEncoder(1.0),
        [_PixelEncoder(2.0)],
        train,
        test,
    )
    assert "mlp" not in off["trained"] and "| - |" in probe.probe_markdown(off)
