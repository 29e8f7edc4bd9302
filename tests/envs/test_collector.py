"""Tests of the collector with a counting fake env (host code)."""

from __future__ import annotations

import functools
import logging
import os
import signal

import numpy as np
import pytest

from hanoiworld_jax.envs.collector import Collector
from hanoiworld_jax.replay import TransitionQueue, transition_spec

from .fake_env import CountingEnv, episode_length, frame_for, transition_reward


def policy(obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
    """Deterministic actions in 1..4 (never 0, so stored zero actions are visible)."""
    return 1 + (obs[:, 0, 0, 0].astype(np.int64) + obs[:, 0, 0, 1]) % 4


def expected_stream(env_index: int, num_envs: int, seed: int, num_steps: int) -> dict:
    """The steps env i should write, derived from the fake env's closed forms.

    Convention (types.py): o_t, the reward that led to o_t, flags, and a_t chosen at o_t; a zero
    action on last steps; after a last step the next stored step is the new episode's first.
    """
    rows = {k: [] for k in ("t", "seed", "action", "reward", "is_first", "is_last", "is_terminal")}
    episode, t, reward, previous = 0, 0, 0.0, 0
    episode_seed = seed + env_index
    for _ in range(num_steps):
        length = episode_length(episode_seed)
        last = t == length
        frame = frame_for(episode_seed, t, previous)
        action = 0 if last else int(policy(frame[None], np.array([t == 0]))[0])
        rows["t"].append(t)
        rows["seed"].append(episode_seed)
        rows["action"].append(action)
        rows["reward"].append(reward)
        rows["is_first"].append(t == 0)
        rows["is_last"].append(last)
        rows["is_terminal"].append(last and episode_seed % 2 == 0)
        if last:
            episode += 1
            episode_seed = seed + env_index + num_envs * episode
            t, reward, previous = 0, 0.0, 0
        else:
            t += 1
            reward = transition_reward(episode_seed, t, action)
            previous = action
    return {k: np.array(v) for k, v in rows.items()}


def assert_stream_matches(queue: TransitionQueue, stream: int, expected: dict) -> None:
    got = queue.read_stream(stream)
    np.testing.assert_array_equal(got["frame"][:, 0, 0, 0], expected["t"])
    np.testing.assert_array_equal(got["frame"][:, 0, 0, 1], expected["seed"] % 256)
    np.testing.assert_array_equal(got["action"], expected["action"])
    np.testing.assert_allclose(got["reward"], expected["reward"], rtol=1e-6)
    for flag in ("is_first", "is_last", "is_terminal"):
        np.testing.assert_array_equal(got[flag], expected[flag], err_msg=flag)


def frame_queue(num_streams: int, capacity: int = 400) -> TransitionQueue:
    return TransitionQueue(capacity, num_streams, transition_spec(), seed=0)


def test_collector__one_env_in_process_writes_the_env_transitions():
    queue = frame_queue(1)
    with Collector(CountingEnv, 1, queue, seed=7) as collector:
        assert collector.worker_pids() == [None]
        episodes = collector.collect(policy, 12)
    expected = expected_stream(0, 1, seed=7, num_steps=12)
    assert_stream_matches(queue, 0, expected)
    got = queue.read_stream(0)
    # Spelled out for the first episode (seed 7, 5 steps): the reward stored with o_t is the
    # one of the transition (o_{t-1}, a_{t-1}) -> o_t.
    for t in range(1, 6):
        assert got["frame"][t, 0, 0, 0] == t
        expected_reward = transition_reward(7, t, int(got["action"][t - 1]))
        assert got["reward"][t] == np.float32(expected_reward)
    assert np.all(got["action"][got["is_last"]] == 0)
    assert np.all(got["is_first"][1:][got["is_last"][:-1]])
    assert np.all(got["reward"][got["is_first"]] == 0)
    # Seeds 7 (5 steps, truncated), 8 (2, terminated) and 9 (3, truncated; its last
    # observation arrives on the 12th step and is stored on the next call) finish.
    assert [(e.seed, e.length, e.terminated, e.crashed) for e in episodes] == [
        (7, 5, False, False),
        (8, 2, True, True),
        (9, 3, False, False),
    ]
    first = episodes[0]
    rewards = expected["reward"][1:6]
    assert first.episode_return == pytest.approx(rewards.sum())
    assert first.reward_paper == pytest.approx(2 * rewards.sum())
    assert collector.stats.policy_steps == 12 and collector.stats.episodes == 3


def test_collector__two_subprocess_workers_write_the_env_transitions():
    queue = frame_queue(2)
    with Collector(CountingEnv, 2, queue, seed=3) as collector:
        pids = collector.worker_pids()
        assert all(pid is not None and pid != os.getpid() for pid in pids)
        episodes = collector.collect(policy, 7)
        episodes += collector.collect(policy, 6)  # the state carries over between calls
    expected = [expected_stream(env_index, 2, 3, 14) for env_index in range(2)]
    for env_index in range(2):
        assert_stream_matches(queue, env_index, {k: v[:13] for k, v in expected[env_index].items()})
    # Episodes are reported when their last observation arrives (the 14th, pending step
    # included); env i's k-th episode resets with seed + i + N * k.
    finished = sorted(
        (i, int(s)) for i in range(2) for s in expected[i]["seed"][expected[i]["is_last"]]
    )
    assert sorted((e.env_index, e.seed) for e in episodes) == finished
    assert finished == [(0, 3), (0, 5), (1, 4), (1, 6), (1, 8)]
    # One env.step per stored step that is not last.
    assert collector.stats.env_steps == sum(int((~e["is_last"][:13]).sum()) for e in expected)


def test_collector__runs_are_reproducible():
    def run(seed: int) -> list:
        queue = frame_queue(3)
        with Collector(CountingEnv, 3, queue, seed=seed, subprocess=False) as collector:
            episodes = collector.collect(policy, 15)
        return [queue.read_stream(s)["frame"] for s in range(3)], [
            (e.env_index, e.seed, e.episode_return) for e in episodes
        ]

    first, again, other = run(1), run(1), run(2)
    assert all(np.array_equal(a, b) for a, b in zip(first[0], again[0], strict=True))
    assert first[1] == again[1]
    assert first[1] != other[1]


def test_collector__killed_worker_is_restarted_and_its_episode_truncated(caplog):
    queue = frame_queue(2)
    caplog.set_level(logging.WARNING, logger="hanoiworld_jax.envs.collector")
    with Collector(CountingEnv, 2, queue, seed=2, max_restarts=2) as collector:
        collector.collect(policy, 2)  # env 1 (seed 3, a 5-step episode) now observes o_2
        pid = collector.worker_pids()[1]
        os.kill(pid, signal.SIGKILL)
        collector.collect(policy, 6)  # stores o_2, then finds the worker dead
        assert collector.stats.worker_restarts == 1
        assert collector.worker_pids()[1] not in (None, pid)
    stream = queue.read_stream(1)
    # o_0..o_2 of seed 3 were stored; o_2, mid-episode, becomes a truncated last step.
    assert stream["frame"][:3, 0, 0, 0].tolist() == [0, 1, 2]
    assert stream["frame"][:3, 0, 0, 1].tolist() == [3, 3, 3]
    assert stream["is_last"].tolist()[:3] == [False, False, True]
    assert not stream["is_terminal"][2] and stream["action"][2] == 0
    # The restarted env begins env 1's next episode: seed 2 + 1 + 2 * 1 = 5 (3 steps long).
    assert stream["is_first"][3] and stream["frame"][3, 0, 0, 1] == 5
    assert stream["frame"][3:, 0, 0, 0].tolist() == [0, 1, 2, 3, 0]  # collection went on
    assert stream["is_first"][3:].tolist() == [True, False, False, False, True]
    # Env 0 is untouched by the failure.
    assert_stream_matches(queue, 0, expected_stream(0, 2, 2, 8))
    assert "restarting it" in caplog.text


def test_collector__env_that_raises_is_restarted_in_process():
    queue = frame_queue(1)
    env_fn = functools.partial(CountingEnv, crash_seed=0, crash_t=1, crash_mode="raise")
    with Collector(env_fn, 1, queue, seed=0, max_restarts=1) as collector:
        episodes = collector.collect(policy, 6)
    stream = queue.read_stream(0)
    assert collector.stats.worker_restarts == 1
    assert stream["frame"][:2, 0, 0, 0].tolist() == [0, 1] and stream["is_last"][1]
    assert stream["is_first"][2] and stream["frame"][2, 0, 0, 1] == 1  # next seed: 0 + 1 * 1
    assert [e.seed for e in episodes] == [1]  # the interrupted episode is not reported


def test_collector__too_many_restarts_raise():
    env_fn = functools.partial(CountingEnv, crash_seed=0, crash_t=0, crash_mode="raise")
    with Collector(env_fn, 1, None, seed=0, max_restarts=0) as collector:
        with pytest.raises(RuntimeError, match="max_restarts=0"):
            collector.collect(policy, 1)


def test_collector__encode_called_once_per_step_and_stored_as_float16():
    calls = []

    def encode(frames: np.ndarray) -> np.ndarray:
        calls.append(frames.shape)
        return np.repeat(frames[:, 0, 0, :1].astype(np.float32), 8, axis=1) + 0.5

    spec = transition_spec(frame_shape=None, embed_dim=8)
    queue = TransitionQueue(100, 3, spec, seed=0)
    with Collector(
        CountingEnv, 3, queue, seed=0, encode=encode, store_frames=False, subprocess=False
    ) as collector:
        collector.collect(policy, 5)
    assert calls == [(3, 64, 64, 3)] * 5
    stream = queue.read_stream(2)
    assert "frame" not in stream and stream["embed"].dtype == np.float16
    np.testing.assert_array_equal(stream["embed"][:, 0], np.arange(5) + 0.5)


def test_collector__rejects_mismatched_queue_and_unpicklable_env_fn():
    with pytest.raises(ValueError, match="do not match what this collector stores"):
        Collector(CountingEnv, 1, frame_queue(1), seed=0, store_frames=False)
    with pytest.raises(ValueError, match="num_streams"):
        Collector(CountingEnv, 2, frame_queue(1), seed=0, subprocess=False)
    with pytest.raises(ValueError, match="picklable"):
        Collector(lambda: CountingEnv(), 2, None, seed=0)


def test_collector__worker_process_that_exits_is_restarted():
    queue = frame_queue(2)
    env_fn = functools.partial(CountingEnv, crash_seed=1, crash_t=0, crash_mode="exit")
    with Collector(env_fn, 2, queue, seed=0, max_restarts=1) as collector:
        collector.collect(policy, 3)  # env 1 (seed 1) exits on its first env.step
        assert collector.stats.worker_restarts == 1
    stream = queue.read_stream(1)
    assert stream["is_last"].tolist() == [True, False, False]
    assert stream["is_first"].tolist() == [True, True, False]
    assert stream["frame"][:, 0, 0, 1].tolist() == [1, 3, 3]  # next seed: 0 + 1 + 2 * 1


def test_collector__policy_on_embed_sees_the_embeddings():
    inputs = []

    def embed_policy(embed: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        inputs.append((embed.shape, is_first.tolist()))
        return np.ones(len(embed), np.int64)

    def encode(frames: np.ndarray) -> np.ndarray:
        return np.zeros((len(frames), 8), np.float32)

    queue = TransitionQueue(20, 2, transition_spec(embed_dim=8), seed=0)
    with Collector(
        CountingEnv, 2, queue, seed=0, encode=encode, subprocess=False, policy_on_embed=True
    ) as collector:
        collector.collect(embed_policy, 2)
    assert inputs == [((2, 8), [True, True]), ((2, 8), [False, False])]
    assert queue.read_stream(0)["frame"].shape == (2, 64, 64, 3)


def test_collector__worker_that_fails_to_start_raises_at_once():
    env_fn = functools.partial(CountingEnv, fail_on_init=True)
    with pytest.raises(RuntimeError, match="failed to start(.|\n)*fail_on_init"):
        Collector(env_fn, 1, None, seed=0, subprocess=True, max_restarts=5)


def test_collector__clip_frames_2_encodes_previous_and_current_frame():
    clips = []

    def encode(frames: np.ndarray) -> np.ndarray:
        clips.append(frames.copy())
        return np.zeros((len(frames), 8), np.float32)

    queue = TransitionQueue(100, 2, transition_spec(embed_dim=8), seed=0)
    with Collector(
        CountingEnv, 2, queue, seed=0, encode=encode, subprocess=False, clip_frames=2
    ) as collector:
        collector.collect(policy, 6)
        collector.collect(policy, 6)  # the history carries over between collect calls
    clips = np.stack(clips)  # [T, N, 2, 64, 64, 3]
    assert clips.shape == (12, 2, 2, 64, 64, 3)
    for stream in range(2):
        got = queue.read_stream(stream)
        t, seed = got["frame"][:, 0, 0, 0], got["frame"][:, 0, 0, 1]
        assert got["is_first"][1:].any(), "the test needs an episode boundary"
        # Current frame = the stored frame; previous = the step before, or itself at a start.
        np.testing.assert_array_equal(clips[:, stream, 1], got["frame"])
        prev_t = np.where(got["is_first"], t, np.roll(t, 1))
        np.testing.assert_array_equal(clips[:, stream, 0, 0, 0, 0], prev_t)
        np.testing.assert_array_equal(clips[:, stream, 0, 0, 0, 1], seed)
