"""Encoder input clips (o_{t-1}, o_t): the dataset builder and the streaming one agree."""

from __future__ import annotations

import numpy as np
import pytest

from hanoiworld_jax.encoder.clips import (
    FrameHistory,
    check_clip_frames,
    clip_batch,
    next_pair_index,
    previous_index,
)
from hanoiworld_jax.encoder.frames import FrameSet


def _numbered(n: int) -> np.ndarray:
    """Frame i is filled with the value i, so a clip's content names its frames."""
    return np.broadcast_to(np.arange(n, dtype=np.uint8)[:, None, None, None], (n, 4, 4, 3)).copy()


def test_previous_index__is_the_frame_itself_at_episode_starts():
    episode = np.array([0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(previous_index(episode), [0, 0, 1, 3, 3, 5])


def test_clip_batch__pairs_previous_and_current_frame_within_episodes():
    frames, episode = _numbered(6), np.array([0, 0, 0, 1, 1, 2])
    clips = clip_batch(frames, episode, 2)
    assert clips.shape == (6, 2, 4, 4, 3)
    np.testing.assert_array_equal(clips[:, 0, 0, 0, 0], [0, 0, 1, 3, 3, 5])
    np.testing.assert_array_equal(clips[:, 1, 0, 0, 0], [0, 1, 2, 3, 4, 5])
    picked = clip_batch(frames, episode, 2, index=np.array([4, 1]))
    np.testing.assert_array_equal(picked[:, :, 0, 0, 0], [[3, 4], [0, 1]])
    np.testing.assert_array_equal(clip_batch(frames, episode, 1, np.array([2])), frames[[2]])
    fs = FrameSet(frames=frames, episode=episode)
    np.testing.assert_array_equal(fs.clips(2), clips)


def test_frame_history__matches_the_dataset_builder_on_the_same_stream():
    # Two streams; stream 0 restarts at step 3, stream 1 at step 2.
    steps = 5
    frames = np.stack([_numbered(10)[s * 2 : s * 2 + 2] for s in range(steps)])  # [T, 2, ...]
    is_first = np.zeros((steps, 2), bool)
    is_first[0] = True
    is_first[3, 0] = is_first[2, 1] = True
    history = FrameHistory(2)
    got = np.stack([history.clips(frames[t], is_first[t]) for t in range(steps)])
    for row in range(2):
        episode = np.cumsum(is_first[:, row])
        want = clip_batch(frames[:, row], episode, 2)
        np.testing.assert_array_equal(got[:, row], want)
    history.reset()
    again = history.clips(frames[4], np.zeros(2, bool))  # no memory after reset: repeated
    np.testing.assert_array_equal(again[:, 0], again[:, 1])
    assert FrameHistory(1).clips(frames[0]) is not None
    np.testing.assert_array_equal(FrameHistory(1).clips(frames[0]), frames[0])


@pytest.mark.parametrize("bad", [0, 3, True, 2.5])
def test_check_clip_frames__rejects_other_lengths(bad):
    with pytest.raises(ValueError, match="clip_frames must be 1"):
        check_clip_frames(bad)


def test_check_clip_frames__two_needs_a_two_frame_tubelet():
    with pytest.raises(ValueError, match="tubelet_size 2"):
        check_clip_frames(2, tubelet_size=1)
    assert check_clip_frames(2, tubelet_size=2) == 2


def test_clip_batch__longer_clips_reach_back_and_repeat_the_episode_start():
    frames, episode = _numbered(6), np.array([0, 0, 0, 1, 1, 2])
    clips = clip_batch(frames, episode, 4)
    assert clips.shape == (6, 4, 4, 4, 3)
    np.testing.assert_array_equal(clips[2, :, 0, 0, 0], [0, 0, 1, 2])  # oldest first
    np.testing.assert_array_equal(clips[4, :, 0, 0, 0], [3, 3, 3, 4])
    with pytest.raises(ValueError, match=">= 1"):
        clip_batch(frames, episode, 0)


def test_next_pair_index__never_pairs_an_episodes_last_frame():
    episode = np.array([0, 0, 0, 1, 1, 2, 3, 3])
    # Frames 2, 4, 5 and 7 end their episodes (5 is a one-frame episode): never a t.
    np.testing.assert_array_equal(next_pair_index(episode), [0, 1, 3, 6])
    np.testing.assert_array_equal(next_pair_index(np.array([4])), np.zeros(0, np.int64))


def test_frame_set_sample__next_frame_pairs_stay_in_their_episode():
    # Episode 1 is held out (as split_episodes would): episodes 0 and 2 become neighbours in
    # the training set, and frame 1 (episode 0's last) must not be paired with frame 4.
    fs = FrameSet(frames=_numbered(7), episode=np.array([0, 0, 1, 1, 2, 2, 2]))
    train = fs.subset(np.isin(fs.episode, [0, 2]))
    np.testing.assert_array_equal(train.next_pair_index(), [0, 2, 3])
    current, following = train.sample(np.random.default_rng(0), 64, 2, next_frame=True)
    assert current.shape == following.shape == (64, 2, 4, 4, 3)
    now, nxt = current[:, 1, 0, 0, 0], following[:, 1, 0, 0, 0]  # o_t and o_{t+1} ids
    assert set(zip(now.tolist(), nxt.tolist(), strict=True)) == {(0, 1), (4, 5), (5, 6)}
    # Clips of two: (o_{t-1}, o_t) then (o_t, o_{t+1}); an episode start repeats its frame.
    np.testing.assert_array_equal(following[:, 0], current[:, 1])
    with pytest.raises(ValueError, match=r"\[1\] are the last of their episodes"):
        train.next_clips(1, np.array([0, 1]))
    single = FrameSet(frames=_numbered(3), episode=np.arange(3))
    with pytest.raises(ValueError, match="head_objective 'next' needs episodes"):
        single.sample(np.random.default_rng(0), 4, 1, next_frame=True)


def test_frame_set_sample__default_draws_the_frames_as_before():
    fs = FrameSet(frames=_numbered(6), episode=np.array([0, 0, 0, 1, 1, 2]))
    got = fs.sample(np.random.default_rng((0, 1, 5)), 8, 2)
    index = np.random.default_rng((0, 1, 5)).integers(0, 6, size=8)
    np.testing.assert_array_equal(got, fs.clips(2, index))
