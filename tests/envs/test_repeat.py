"""``--action-repeat``: the ActionRepeat wrapper, the agent's env factory and the config."""

from __future__ import annotations

import dataclasses
import functools
import pickle

import gymnasium
import numpy as np
import pytest

from hanoiworld_jax.envs import ActionRepeat, make_agent_env
from hanoiworld_jax.evaluation import run_episode
from hanoiworld_jax.training import TrainConfig


class _Counter(gymnasium.Env):
    """Reward = the action + 10 x the step index; ends (terminated) after 5 steps."""

    observation_space = gymnasium.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    action_space = gymnasium.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((64, 64, 3), np.uint8), {}

    def step(self, action):
        self.t += 1
        reward = float(action) + 10.0 * self.t
        info = {"reward_paper": reward, "reward_env": 1.0, "progress": 0.5, "speed": self.t}
        obs = np.full((64, 64, 3), self.t, np.uint8)
        return obs, reward, self.t == 5, False, info


def test_action_repeat__sums_rewards_and_episode_fields_and_stops_at_the_end():
    env = ActionRepeat(_Counter(), 2)
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(1)
    assert reward == 11.0 + 21.0 and info["reward_paper"] == 32.0
    assert info["reward_env"] == 2.0 and info["progress"] == 1.0 and info["task_steps"] == 2
    assert info["speed"] == 2 and obs[0, 0, 0] == 2  # the last step's, not summed
    env.step(1)
    obs, reward, terminated, truncated, info = env.step(2)  # step 5 ends the episode
    assert terminated and info["task_steps"] == 1 and reward == 52.0 and obs[0, 0, 0] == 5


@pytest.mark.parametrize("repeat", [0, -1, 1.5, True])
def test_action_repeat__refuses_a_repeat_that_is_not_a_positive_integer(repeat):
    with pytest.raises(ValueError, match="integer >= 1"):
        ActionRepeat(_Counter(), repeat)


class _Always:
    def __init__(self, action):
        self.action = action

    def reset(self, seed):
        pass

    def act(self, obs, env):
        return self.action


def test_action_repeat__an_always_x_episode_is_the_tasks_own():
    """The scripted floors compare with a repeat run: always-SLOWER on roundabout-fast is the
    same 56-step episode under K = 4, with the same paper and env returns and final frame."""
    plain = make_agent_env("roundabout-fast")
    repeated = make_agent_env("roundabout-fast", action_repeat=4)
    assert isinstance(repeated, ActionRepeat) and not isinstance(plain, ActionRepeat)
    frames_plain: list[np.ndarray] = []
    frames_repeated: list[np.ndarray] = []
    a = run_episode(plain, _Always(4), seed=100_001, frames=frames_plain)
    b = run_episode(repeated, _Always(4), seed=100_001, frames=frames_repeated)
    assert a.length == b.length == 56 and len(frames_repeated) == 1 + 14
    assert b.reward_paper == pytest.approx(a.reward_paper, abs=1e-9)
    assert b.reward_env == pytest.approx(a.reward_env, abs=1e-9)
    assert a.crashed is b.crashed is False
    np.testing.assert_array_equal(frames_plain[-1], frames_repeated[-1])
    # The factory travels to collector workers: picklable as a partial.
    pickle.dumps(functools.partial(make_agent_env, "roundabout-fast", action_repeat=4))


def test_make_agent_env__kinematics_with_a_repeat():
    env = make_agent_env("merge-fast", obs="kinematics", render=False, action_repeat=3)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (42,) and obs.dtype == np.float32
    _, _, _, _, info = env.step(1)
    assert info["task_steps"] == 3


def test_train_config__action_repeat_keeps_task_steps_and_updates_and_names_the_run():
    plain, x4 = TrainConfig(), TrainConfig(action_repeat=4)
    a, b = plain.schedule, x4.schedule
    assert b.env_steps * 4 == a.env_steps and b.warmup_steps * 4 == a.warmup_steps
    assert b.train_ratio == a.train_ratio * 4
    # The number of updates: replayed steps per agent step x agent steps after the warm-up.
    updates = (a.env_steps - a.warmup_steps) * a.train_ratio
    assert (b.env_steps - b.warmup_steps) * b.train_ratio == updates
    given = TrainConfig(action_repeat=4, env_steps=300, train_ratio=64.0).schedule
    assert given.env_steps == 300 and given.train_ratio == 64.0  # taken as given
    assert str(x4.out_dir).endswith("hanoiworld_highway-fast_quick_x4_seed0")
    assert str(plain.out_dir).endswith("hanoiworld_highway-fast_quick_seed0")


def test_train_config__refuses_a_bad_action_repeat_and_the_ray_collector():
    with pytest.raises(ValueError, match="action_repeat must be an integer >= 1"):
        TrainConfig(action_repeat=0)
    with pytest.raises(ValueError, match="--collector subprocess"):
        TrainConfig(action_repeat=2, collector="ray")


def test_long_x4_preset__is_the_roundabout_recipe_under_one_name():
    """``--preset long-x4`` is the command line the roundabout row was measured with (README,
    "Current results"): long, --action-repeat 4 --env-steps 8000 --train-ratio 256
    --curve-episodes 20, and both prior-feature head losses at 1."""
    named = TrainConfig(task="roundabout-fast-zoom", preset="long-x4")
    recipe = TrainConfig(
        task="roundabout-fast-zoom",
        preset="long",
        action_repeat=4,
        env_steps=8000,
        train_ratio=256.0,
        curve_episodes=20,
    )
    assert named.action_repeat == 4
    assert named.schedule == dataclasses.replace(recipe.schedule, agent_size="long-x4")
    scales = named.agent_settings().world_model.scales
    assert (scales.reward_prior, scales.continuation_prior) == (1.0, 1.0)
    long_agent = recipe.agent_settings()
    assert long_agent.world_model.scales.reward_prior == 0.0
    prior_scales = dataclasses.replace(
        long_agent.world_model.scales, reward_prior=1.0, continuation_prior=1.0
    )
    assert named.agent_settings() == dataclasses.replace(
        long_agent, world_model=dataclasses.replace(long_agent.world_model, scales=prior_scales)
    )
    # The preset's own repeat leaves the run name alone; another one is named, 1 included.
    assert str(named.out_dir).endswith("hanoiworld_roundabout-fast-zoom_long-x4_seed0")
    every_step = TrainConfig(task="roundabout-fast-zoom", preset="long-x4", action_repeat=1)
    assert str(every_step.out_dir).endswith("_long-x4_x1_seed0")
    # At repeat 1 the preset's task steps are agent steps: the same 3937 updates.
    a, b = every_step.schedule, named.schedule
    assert (a.env_steps, a.train_ratio, a.action_repeat) == (32_000, 64.0, 1)
    assert (a.env_steps - a.warmup_steps) * a.train_ratio == (
        b.env_steps - b.warmup_steps
    ) * b.train_ratio
