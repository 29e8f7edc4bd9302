"""Scripted reference policies: names, seeding, and the floors they must show."""

import numpy as np
import pytest

from hanoiworld_jax.envs import SCRIPTED_POLICIES, make_env, make_scripted_policy
from hanoiworld_jax.envs.tasks import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER


def run_episode(task, name, seed, action="discrete", **env_kwargs):
    """(return, length, crashed) of one episode with render=False."""
    env = make_env(task, action=action, render=False, **env_kwargs)
    policy = make_scripted_policy(name, action=action)
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    total, n, done = 0.0, 0, False
    while not done:
        obs, r, term, trunc, info = env.step(policy.act(obs, env))
        total, n, done = total + r, n + 1, term or trunc
    return total, n, info["crashed"]


def test_make_scripted_policy__unknown_names_list_valid_ones():
    with pytest.raises(
        ValueError, match="'careful'.*random, idle, slower, safe, faster, lane_left, lane_right"
    ):
        make_scripted_policy("careful")
    with pytest.raises(ValueError, match="needs action='continuous'"):
        make_scripted_policy("circle")
    with pytest.raises(ValueError, match="continuous scripted policy 'safe'.*random, idle, circle"):
        make_scripted_policy("safe", action="continuous")
    with pytest.raises(ValueError, match="unknown action mode"):
        make_scripted_policy("idle", action="meta")
    assert set(SCRIPTED_POLICIES) == {
        "random", "idle", "slower", "safe", "faster", "lane_left", "lane_right", "circle"
    }  # fmt: skip


def test_constant_policies__fixed_actions():
    obs = np.zeros((64, 64, 3), np.uint8)
    assert make_scripted_policy("idle").act(obs, None) == IDLE
    assert make_scripted_policy("slower").act(obs, None) == SLOWER
    assert make_scripted_policy("faster").act(obs, None) == FASTER
    assert make_scripted_policy("lane_left").act(obs, None) == LANE_LEFT
    assert make_scripted_policy("lane_right").act(obs, None) == LANE_RIGHT
    np.testing.assert_array_equal(
        make_scripted_policy("idle", action="continuous").act(obs, None), [0.0, 0.0]
    )
    np.testing.assert_array_equal(
        make_scripted_policy("circle", action="continuous").act(obs, None), [0.0, 1.0]
    )


def test_random_policy__reset_seeds_the_sequence():
    obs = np.zeros((64, 64, 3), np.uint8)
    for action in ("discrete", "continuous"):
        policy = make_scripted_policy("random", action=action, seed=0)
        policy.reset(7)
        first = [np.asarray(policy.act(obs, None)) for _ in range(20)]
        policy.reset(7)
        again = [np.asarray(policy.act(obs, None)) for _ in range(20)]
        policy.reset(8)
        other = [np.asarray(policy.act(obs, None)) for _ in range(20)]
        np.testing.assert_array_equal(first, again)
        assert not np.array_equal(first, other)
    discrete = make_scripted_policy("random")
    discrete.reset(0)
    assert {discrete.act(obs, None) for _ in range(100)} == {0, 1, 2, 3, 4}
    cont = make_scripted_policy("random", action="continuous")
    cont.reset(0)
    samples = np.stack([cont.act(obs, None) for _ in range(100)])
    assert samples.shape == (100, 2) and samples.min() >= -1 and samples.max() <= 1


def test_safe_policy__crashes_less_than_idle_on_highway_fast():
    # Measured: always-IDLE crashes on all of these seeds (steps 77, 68, 50); safe on none.
    seeds = (0, 1, 2)
    idle = [run_episode("highway-fast", "idle", s)[2] for s in seeds]
    safe = [run_episode("highway-fast", "safe", s)[2] for s in seeds]
    assert sum(safe) < sum(idle)
    assert sum(safe) == 0


def test_circling__scores_below_idle_on_highway_fast():
    # The published code's reward paid for circling; with the paper's table the car leaves the
    # 3-lane road (-0.5 per step) and makes no progress, so it scores below always-IDLE even
    # though IDLE crashes (-5) on these seeds.
    for seed in (0, 1):
        idle, _, _ = run_episode("highway-fast", "idle", seed, action="continuous")
        circle, n, crashed = run_episode("highway-fast", "circle", seed, action="continuous")
        assert circle < idle, (seed, circle, idle)
        assert n == 151 and not crashed  # circles until highway-fast's 30 s end


def test_scripted_policies__two_runs_same_result():
    assert run_episode("merge-fast", "random", 3) == run_episode("merge-fast", "random", 3)
    assert run_episode("roundabout-fast", "safe", 1) == run_episode("roundabout-fast", "safe", 1)
