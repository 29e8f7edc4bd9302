"""The driving tasks with obs="kinematics": highway-env's Kinematics vector as the observation."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hanoiworld_jax.envs import make_env
from hanoiworld_jax.envs.collector import Collector
from hanoiworld_jax.envs.tasks import (
    KINEMATICS_DIM,
    KINEMATICS_FEATURES,
    KINEMATICS_VEHICLES,
    SLOWER,
    kinematics_observation_config,
)
from hanoiworld_jax.replay import TransitionQueue


def test_kinematics__a_flat_float32_vector_in_its_box_and_frames_only_in_info():
    assert KINEMATICS_DIM == KINEMATICS_VEHICLES * len(KINEMATICS_FEATURES) == 42
    env = make_env("highway-fast", obs="kinematics", render=False)
    space = env.observation_space
    assert isinstance(space, gymnasium.spaces.Box) and space.dtype == np.float32
    assert space.shape == (42,) and np.all(space.low == -1.0) and np.all(space.high == 1.0)
    obs, info = env.reset(seed=3)
    assert obs.shape == (42,) and obs.dtype == np.float32 and space.contains(obs)
    assert "frame" not in info  # render=False draws nothing
    rows = obs.reshape(KINEMATICS_VEHICLES, len(KINEMATICS_FEATURES))
    assert rows[0, 0] == 1.0  # the ego is present, first
    # The ego drives along the lane at 20-30 m/s: cos_h 1, vx = v / 40 m/s in [0.5, 0.75].
    assert rows[0, 5] == pytest.approx(1.0) and 0.5 <= rows[0, 3] <= 0.75
    obs2, _, _, _, _ = env.step(SLOWER)
    assert space.contains(obs2)
    # The same seed gives the same vector; render=True adds the frame to info only.
    drawn = make_env("highway-fast", obs="kinematics")
    obs3, info3 = drawn.reset(seed=3)
    np.testing.assert_array_equal(obs3, obs)
    assert info3["frame"].shape == (64, 64, 3) and info3["frame"].dtype == np.uint8
    assert info3["frame"].any()
    _, _, _, _, info4 = drawn.step(SLOWER)
    assert info4["frame"].shape == (64, 64, 3)


def test_kinematics__config_per_road_and_bad_modes_refused():
    highway = kinematics_observation_config("highway-fast")
    roundabout = kinematics_observation_config("roundabout-fast")
    for cfg in (highway, roundabout):
        assert cfg["type"] == "Kinematics" and cfg["absolute"] is False
        assert cfg["features"] == list(KINEMATICS_FEATURES) and cfg["see_behind"] is True
    assert highway["features_range"]["y"] == [-16.0, 16.0]
    assert roundabout["features_range"]["y"] == [-100.0, 100.0]
    with pytest.raises(ValueError, match="unknown obs mode 'pixels'"):
        make_env("highway-fast", obs="pixels")


def test_kinematics__check_env_passes_and_spec_recreates_it():
    env = make_env("roundabout-fast", obs="kinematics", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env's advice about wrapped envs
        check_env(env)
    again = gymnasium.make(env.spec)
    assert again.observation_space == env.observation_space
    a, _ = env.reset(seed=1)
    b, _ = again.reset(seed=1)
    np.testing.assert_array_equal(a, b)


def test_collector__stores_kinematics_vectors_under_vector():
    spec = {"vector": ((KINEMATICS_DIM,), np.float32), "action": ((), np.int32)}
    queue = TransitionQueue(100, 1, spec, seed=0)
    env_fn = lambda: make_env("highway-fast", obs="kinematics", render=False)  # noqa: E731
    seen = []

    def policy(obs, is_first):
        seen.append(obs)
        return np.full(1, SLOWER, np.int32)

    # store_vector is inferred from the queue's spec (the train loop builds it from obs.key).
    with Collector(env_fn, 1, queue, seed=0, store_frames=False) as collector:
        assert collector.store_vector and not collector.store_frames
        collector.collect(policy, 5)
    assert seen[0].shape == (1, KINEMATICS_DIM) and seen[0].dtype == np.float32
    assert len(queue) == 5
    with pytest.raises(ValueError, match="store_vector needs float"):
        Collector(lambda: make_env("highway-fast", render=False), 1, queue, seed=0)
