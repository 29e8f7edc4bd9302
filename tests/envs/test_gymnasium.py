"""gymnasium conventions: registered ids, specs that re-create envs, and check_env on every task."""

import copy
import importlib
import pickle
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import TimeLimit

import hanoiworld_jax.envs as envs
from hanoiworld_jax.envs import TASKS, DrivingEnv, EpisodeEnd, make_env, register_envs
from hanoiworld_jax.envs import reward as rw
from hanoiworld_jax.envs.tasks import SLOWER

# check_env's own advice when it is given a wrapped env. We check the env as make_env returns it
# (frames, paper reward, TimeLimit), not highway-env's raw env, so this warning is expected.
WRAPPED_WARNING = "is different from the unwrapped version"


def wrappers(env):
    """The wrapper stack, outermost first."""
    stack = []
    while isinstance(env, gymnasium.Wrapper):
        stack.append(env)
        env = env.env
    return stack


def rollout(env, seed, actions):
    """[(obs, info)] of the reset, then (obs, reward, terminated, truncated, info) per step."""
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for action in actions:
        out.append(env.step(action))
        if out[-1][2] or out[-1][3]:
            break
    return out


def assert_same_rollouts(a, b):
    assert len(a) == len(b)
    for step_a, step_b in zip(a, b, strict=True):
        np.testing.assert_array_equal(step_a[0], step_b[0])
        assert step_a[1:] == step_b[1:]


def test_register__ids_with_task_limits_and_one_time_limit():
    for name, task in TASKS.items():
        spec = gymnasium.spec(f"hanoiworld/{name}")
        assert spec.id == envs.gymnasium_id(name) == f"hanoiworld/{name}"
        assert spec.max_episode_steps == task.max_episode_steps
        assert spec.kwargs == {"task": name}
        assert [w.name for w in spec.additional_wrappers] == ["EpisodeEnd"]
        env = make_env(name)
        limits = [w for w in wrappers(env) if isinstance(w, TimeLimit)]
        assert [w._max_episode_steps for w in limits] == [task.max_episode_steps]
        assert env.spec.max_episode_steps == task.max_episode_steps
    env = gymnasium.make("hanoiworld/highway-fast", max_episode_steps=9)
    assert [type(w).__name__ for w in wrappers(env)] == [
        "EpisodeEnd", "TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "DrivingEnv",
    ]  # fmt: skip
    assert env.get_wrapper_attr("_max_episode_steps") == 9


def test_register__idempotent_without_warnings():
    before = {name: gymnasium.spec(f"hanoiworld/{name}") for name in TASKS}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        register_envs()
        register_envs()
        importlib.reload(envs)
    assert [str(w.message) for w in caught] == []
    assert all(gymnasium.spec(f"hanoiworld/{name}") is before[name] for name in TASKS)


def test_gymnasium_make__module_prefix_in_a_fresh_interpreter():
    code = (
        "import sys, gymnasium\n"
        "assert 'hanoiworld_jax.envs' not in sys.modules\n"
        "env = gymnasium.make('hanoiworld_jax.envs:hanoiworld/highway-fast', render=False)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, obs.shape, obs.dtype, info['task'])\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["HighwayEnvFast", "(64,", "64,", "3)", "uint8", "highway-fast"]
    assert "WARN" not in result.stderr


def test_gymnasium_make__kwargs_pass_through_and_are_checked():
    env = gymnasium.make(
        "hanoiworld/highway-fast", reward="env", action="continuous", render=False, vehicles_count=5
    )
    assert env.action_space.shape == (2,)
    obs, _ = env.reset(seed=0)
    assert not obs.any()  # render=False
    assert len(env.unwrapped.road.vehicles) == 6  # ego + 5
    _, r, _, _, info = env.step(np.zeros(2, np.float32))
    assert r == info["reward_env"] != info["reward_paper"]
    with pytest.raises(ValueError, match="does not support continuous actions"):
        gymnasium.make("hanoiworld/merge", action="continuous")
    with pytest.raises(ValueError, match="unknown reward mode 'shaped'"):
        gymnasium.make("hanoiworld/highway-fast", reward="shaped")
    with (
        pytest.warns(UserWarning, match="not in the possible render_modes"),  # gymnasium's
        pytest.raises(ValueError, match="unknown render_mode 'ansi'"),
    ):
        make_env("highway-fast", render_mode="ansi")


def test_make_env__same_as_gymnasium_make():
    actions = [int(a) for a in np.random.default_rng(0).integers(5, size=10)]
    runs = [
        rollout(make_env("highway-fast"), 13, actions),
        rollout(gymnasium.make("hanoiworld/highway-fast"), 13, actions),
        rollout(gymnasium.make("hanoiworld_jax.envs:hanoiworld/highway-fast"), 13, actions),
    ]
    assert len(runs[0]) == 11  # reset + 10 steps, no episode end
    assert_same_rollouts(runs[0], runs[1])
    assert_same_rollouts(runs[0], runs[2])
    # The TimeLimit's last step too (EpisodeEnd pays the success bonus).
    limited = [
        rollout(make_env("highway-fast", render=False, max_episode_steps=4), 2, [SLOWER] * 9),
        rollout(gymnasium.make("hanoiworld/highway-fast", render=False, max_episode_steps=4), 2,
                [SLOWER] * 9),
    ]  # fmt: skip
    assert_same_rollouts(*limited)
    assert len(limited[0]) == 5 and limited[0][-1][3]


def test_time_limit__episode_end_matches_a_limit_inside_driving_env():
    # EpisodeEnd(TimeLimit(DrivingEnv(base))) against DrivingEnv(TimeLimit(base)), where
    # DrivingEnv sees the truncation itself (the layout make_env built before the registration).
    new = make_env("highway-fast", render=False, max_episode_steps=4)
    base = make_env("highway-fast", render=False).unwrapped
    old = DrivingEnv(TimeLimit(base, max_episode_steps=4), "highway-fast", render=False)
    runs = [rollout(env, 0, [SLOWER] * 9) for env in (new, old)]
    assert_same_rollouts(*runs)
    bonus = [step[4]["reward_terms"]["success_bonus"] for step in runs[0][1:]]
    assert bonus == [0.0, 0.0, 0.0, rw.HIGHWAY_REWARD.success_bonus]
    obs, r, term, trunc, info = runs[0][-1]
    assert trunc and not term and info["success"] and r == info["reward_paper"]
    with pytest.raises(ValueError, match="needs a DrivingEnv"):
        EpisodeEnd(TimeLimit(base, max_episode_steps=4))


@pytest.mark.parametrize(
    "build",
    [
        lambda: make_env("highway-fast"),
        lambda: gymnasium.make("hanoiworld/highway-fast"),
        lambda: make_env(
            "highway-fast",
            reward="env",
            max_episode_steps=30,
            vehicles_count=8,
            reward_params=rw.RewardParams(collision_penalty=2.5),
        ),
    ],
    ids=["make_env", "gymnasium.make", "make_env_with_options"],
)
def test_spec__gymnasium_make_of_spec_recreates_the_env(build):
    env = build()
    again = gymnasium.make(env.spec)
    assert str(again) == str(env) and again.spec == env.spec
    actions = [3, 1, 0]
    assert_same_rollouts(rollout(env, 5, actions), rollout(again, 5, actions))
    if env.spec.kwargs.get("reward_params") is None:  # RewardParams are not JSON
        from_json = gymnasium.make(EnvSpec.from_json(env.spec.to_json()))
        assert from_json.spec == env.spec
        assert_same_rollouts(rollout(env, 5, actions), rollout(from_json, 5, actions))
    else:
        assert again.get_wrapper_attr("_max_episode_steps") == 30
        assert len(again.unwrapped.road.vehicles) == 9


def test_spec__driving_env_wrapped_by_hand_records_its_arguments():
    # Around an env gymnasium made, DrivingEnv is an additional wrapper of the spec (with a
    # TaskSpec argument, deep-copied by gymnasium).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*out of date.*")  # the -v0 id
        base = gymnasium.make("highway-fast-v0", config={"policy_frequency": 5})
    env = DrivingEnv(base, TASKS["highway-fast"], reward="env", render=False)
    (wrapper,) = env.spec.additional_wrappers
    assert wrapper.name == "DrivingEnv" and wrapper.kwargs["task"] == TASKS["highway-fast"]
    assert wrapper.kwargs["reward"] == "env"
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*out of date.*")
        again = gymnasium.make(env.spec)
    assert str(again) == str(env)
    assert_same_rollouts(rollout(env, 3, [1, 4]), rollout(again, 3, [1, 4]))


def test_task_spec__deepcopy_and_pickle_keep_it_read_only():
    for task in TASKS.values():
        for clone in (copy.deepcopy(task), pickle.loads(pickle.dumps(task))):
            assert clone == task
            with pytest.raises(TypeError):
                clone.env_config["vehicles_count"] = 1


def test_render_mode__rgb_array_draws_the_observation_frame():
    env = make_env("merge-fast", render_mode="rgb_array")
    assert env.render_mode == "rgb_array" and env.metadata["render_fps"] == 5
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), obs)
    obs = env.step(SLOWER)[0]
    np.testing.assert_array_equal(env.render(), obs)
    blank = make_env("merge-fast", render=False, render_mode="rgb_array")
    obs, _ = blank.reset(seed=0)
    frame = blank.render()
    assert not obs.any() and frame.dtype == np.uint8 and frame.std() > 10  # real even so
    quiet = make_env("merge-fast", render=False)
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert quiet.render() is None


@pytest.mark.parametrize("task", list(TASKS))
def test_check_env__every_task(task, monkeypatch):
    # check_env also re-makes the env from its spec for each render mode ("rgb_array") and
    # renders it, and re-makes it once more to close it twice.
    rendered = []
    render = DrivingEnv.render

    def counting_render(self):
        frame = render(self)
        rendered.append(frame)
        return frame

    monkeypatch.setattr(DrivingEnv, "render", counting_render)
    env = make_env(task)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and WRAPPED_WARNING in messages[0], messages
    assert len(rendered) == 1 and rendered[0].shape == (64, 64, 3) and rendered[0].std() > 10
    env.close()
