"""Frame sets: simulator collection with labels, folders of PNG/npz, episode-wise splits."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from hanoiworld_jax.encoder import frames as frames_lib


def _set(n: int = 12, episodes: int = 4, seed: int = 0) -> frames_lib.FrameSet:
    rng = np.random.default_rng(seed)
    return frames_lib.FrameSet(
        frames=rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8),
        episode=np.repeat(np.arange(episodes), n // episodes),
        labels={
            "speed": rng.random(n).astype(np.float32),
            "lane": rng.integers(0, 3, n).astype(np.int32),
            "leader_distance": rng.random(n).astype(np.float32),
        },
    )


def test_collect_frames__records_labelled_frames_from_the_simulator():
    out = frames_lib.collect_frames(
        "highway-fast", 12, policies=("idle", "random"), seed=3, max_episode_frames=5
    )
    assert out.frames.shape == (12, 64, 64, 3) and out.frames.dtype == np.uint8
    # 5 frames per episode at most: episodes 0, 0, ..., 1, ..., 2.
    np.testing.assert_array_equal(out.episode, np.repeat([0, 1, 2], [5, 5, 2]))
    assert out.frames.std() > 0  # rendered, not blank
    assert np.all(out.labels["speed"] > 0)
    assert set(np.unique(out.labels["lane"])) <= {0, 1, 2}
    distance = out.labels["leader_distance"]
    assert np.all((distance >= 0) & (distance <= frames_lib.LEADER_RANGE))


def test_split_episodes__keeps_episodes_whole():
    train, held = _set(n=40, episodes=10).split_episodes(0.2, seed=0)
    assert len(train) == 32 and len(held) == 8
    assert not set(train.episode) & set(held.episode)


def test_split_episodes__single_episode_splits_in_time():
    train, held = _set(n=10, episodes=1).split_episodes(0.3, seed=0)
    assert (len(train), len(held)) == (7, 3)


def test_load_frame_dir__reads_npz_with_labels(tmp_path):
    original = _set()
    original.save(tmp_path / "a.npz")
    loaded = frames_lib.load_frame_dir(tmp_path)
    np.testing.assert_array_equal(loaded.frames, original.frames)
    np.testing.assert_array_equal(loaded.labels["lane"], original.labels["lane"])
    np.testing.assert_array_equal(loaded.episode, original.episode)


def test_load_frame_dir__mixes_png_and_npz_and_drops_partial_labels(tmp_path):
    _set(n=4, episodes=2).save(tmp_path / "a.npz")
    image = np.full((64, 64, 4), 200, np.uint8)  # RGBA: alpha is dropped
    iio.imwrite(tmp_path / "b.png", image)
    loaded = frames_lib.load_frame_dir(tmp_path)
    assert loaded.frames.shape == (5, 64, 64, 3)
    np.testing.assert_array_equal(loaded.frames[4], 200)
    assert loaded.labels == {}
    assert len(np.unique(loaded.episode)) == 3  # PNG frames are their own episode


def test_load_frame_dir__errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        frames_lib.load_frame_dir(tmp_path / "missing")
    with pytest.raises(ValueError, match="no .npz or .png"):
        frames_lib.load_frame_dir(tmp_path)
    np.savez(tmp_path / "bad.npz", images=np.zeros((2, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="no 'frames' array"):
        frames_lib.load_frame_dir(tmp_path)


def test_frame_set__rejects_float_frames():
    with pytest.raises(ValueError, match="uint8"):
        frames_lib.FrameSet(frames=np.zeros((2, 64, 64, 3)), episode=np.zeros(2))
