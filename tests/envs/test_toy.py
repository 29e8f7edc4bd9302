"""The known-answer toy tasks and the ``--task`` resolver (host code, no JAX)."""

from __future__ import annotations

import pickle
import sys
import types

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hanoiworld_jax.envs import TOY_TASKS, resolve_task
from hanoiworld_jax.envs.external import SpaceRandomPolicy, make_task_env

TOY_IDS = sorted(TOY_TASKS)


def _rollout_mean(env: gymnasium.Env, act, episodes: int, seed: int = 0) -> tuple[float, float]:
    """Mean return and crash rate of ``act(info, rng) -> action`` over seeded episodes."""
    rng = np.random.default_rng(seed + 12345)
    returns, crashes = [], []
    for i in range(episodes):
        _, info = env.reset(seed=seed + i)
        total, done, crashed = 0.0, False, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(info, rng))
            assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
            total += reward
            crashed |= bool(info.get("crashed", False))
            done = terminated or truncated
        returns.append(total)
        crashes.append(crashed)
    return float(np.mean(returns)), float(np.mean(crashes))


@pytest.mark.parametrize("env_id", TOY_IDS)
def test_toy__passes_gymnasium_env_checker(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    frame = env.unwrapped.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize("env_id", TOY_IDS)
def test_toy__same_seed_same_episode_and_seeds_differ(env_id):
    def episode(seed: int) -> tuple[np.ndarray, list[float]]:
        env = gymnasium.make(env_id)
        obs, _ = env.reset(seed=seed)
        frames, rewards = [obs], []
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(0)
            frames.append(obs)
            rewards.append(reward)
            done = terminated or truncated
        return np.stack(frames), rewards

    a, b = episode(3), episode(3)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    first_frames = {episode(s)[0][0].tobytes() for s in range(8)}
    assert len(first_frames) > 1  # the cue / context depends on the seed


def test_bandit__optimal_and_uniform_returns_are_the_measured_ones():
    env = gymnasium.make("hanoiworld/bandit")
    base = env.unwrapped
    assert (base.optimal_return, base.uniform_return) == (4.0, 4.0 / 3.0)
    optimal, crash = _rollout_mean(env, lambda info, rng: info["context"], 50)
    assert optimal == base.optimal_return and crash == 0.0
    uniform, _ = _rollout_mean(env, lambda info, rng: int(rng.integers(3)), 1000)
    # 1000 episodes of a return with std sqrt(4 * 2/9) = 0.94: standard error 0.03.
    assert abs(uniform - base.uniform_return) < 0.12


def test_delayed__only_the_first_action_matters_and_crashes_are_reported():
    env = gymnasium.make("hanoiworld/delayed")
    base = env.unwrapped
    assert (base.optimal_return, base.uniform_return, base.steps) == (1.0, 0.0, 5)

    def cue_then_other(info, rng):
        # The cue's lane first, then the wrong lane every later step: no effect.
        return info["cue"] if info["choice"] < 0 else 1 - info["cue"]

    optimal, crash = _rollout_mean(env, cue_then_other, 50)
    assert (optimal, crash) == (base.optimal_return, 0.0)
    wrong, crash = _rollout_mean(env, lambda info, rng: 1 - info["cue"], 50)
    assert (wrong, crash) == (-1.0, 1.0)
    uniform, crash = _rollout_mean(env, lambda info, rng: int(rng.integers(2)), 1000)
    assert abs(uniform - base.uniform_return) < 0.13  # std 1, standard error 0.032
    assert abs(crash - 0.5) < 0.065

    # The reward and the crash come on the last step, `delay` steps after the choice.
    _, info = env.reset(seed=0)
    rewards, crashed = [], []
    for _ in range(base.steps):
        _, reward, terminated, _, info = env.step(1 - info["cue"])
        rewards.append(reward)
        crashed.append(info["crashed"])
    assert terminated and rewards == [0.0] * base.delay + [-1.0]
    assert crashed == [False] * base.delay + [True]


def test_delayed__delay_and_actions_are_options():
    env = gymnasium.make("hanoiworld/delayed", delay=6, n_actions=3)
    assert env.unwrapped.steps == 7 and env.action_space.n == 3
    assert env.unwrapped.uniform_return == pytest.approx(-1.0 / 3.0)
    with pytest.raises(ValueError, match="delay must be >= 1"):
        gymnasium.make("hanoiworld/delayed", delay=0)


def test_space_random_policy__is_seeded_and_independent_of_the_env_seed():
    env = gymnasium.make("hanoiworld/delayed")
    policy = SpaceRandomPolicy()
    matches = []
    for seed in range(200):
        _, info = env.reset(seed=seed)
        policy.reset(seed)
        action = policy.act(None, env)
        policy.reset(seed)
        assert policy.act(None, env) == action  # reproducible
        matches.append(action == info["cue"])
    # Seeded from the episode seed, but not with the env's own stream: ~half the cues hit.
    assert 0.35 < np.mean(matches) < 0.65


# ------------------------------------------------------------------------------- resolver


def _install_module(monkeypatch, **attrs) -> str:
    module = types.ModuleType("hw_test_tasks")
    for name, value in attrs.items():
        setattr(module, name, value)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return module.__name__


class _SpaceEnv(gymnasium.Env):
    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space


FRAMES = gymnasium.spaces.Box(0, 255, (64, 64, 3), np.uint8)


def test_resolve_task__driving_tasks_and_their_gymnasium_ids():
    ref = resolve_task("highway-fast")
    assert (ref.kind, ref.driving, ref.scripted, ref.safe_name) == (
        "driving",
        True,
        True,
        "highway-fast",
    )
    assert ref.action_space("discrete") == (True, 5)
    assert ref.action_space("continuous") == (False, 2)
    assert resolve_task("hanoiworld/highway-fast") == ref
    ref.check_options(reward="env", action="continuous")  # make_env checks driving options


def test_resolve_task__gymnasium_id():
    ref = resolve_task("hanoiworld/delayed")
    assert (ref.kind, ref.driving, ref.scripted) == ("gymnasium", False, False)
    assert ref.action_space("discrete") == (True, 2)
    assert ref.safe_name == "hanoiworld-delayed"
    env = make_task_env("hanoiworld/delayed")
    assert env.observation_space == FRAMES
    # Picklable, so a collector's worker process can build it.
    assert pickle.loads(pickle.dumps(ref)) == ref


def test_resolve_task__module_callable_with_a_box_action_space(monkeypatch):
    box = gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32)
    name = _install_module(monkeypatch, make=lambda: _SpaceEnv(FRAMES, box))
    ref = resolve_task(f"{name}:make")
    assert (ref.kind, ref.discrete, ref.action_size) == ("callable", False, 3)
    assert ref.safe_name == "hw_test_tasks-make"
    assert ref.action_space("continuous") == (False, 3)
    with pytest.raises(ValueError, match="Box.3. action space: use action='continuous'"):
        ref.action_space("discrete")
    with pytest.raises(ValueError, match="leave reward .--reward. at its default"):
        ref.check_options(reward="env", action="continuous")
    assert isinstance(ref.make(action="continuous"), _SpaceEnv)


@pytest.mark.parametrize(
    ("obs", "act", "match"),
    [
        (gymnasium.spaces.Box(0, 1, (4,), np.float32), gymnasium.spaces.Discrete(2), "64x64x3"),
        (
            gymnasium.spaces.Box(0, 255, (64, 64, 3), np.float32),
            gymnasium.spaces.Discrete(2),
            "uint8",
        ),
        (FRAMES, gymnasium.spaces.Box(-2.0, 2.0, (2,), np.float32), "RescaleAction"),
        (FRAMES, gymnasium.spaces.Box(-1.0, 1.0, (2, 2), np.float32), "not 1-D"),
        (FRAMES, gymnasium.spaces.MultiDiscrete([2, 3]), "neither Discrete"),
        (FRAMES, gymnasium.spaces.Discrete(3, start=1), "starts at 1"),
    ],
)
def test_resolve_task__refuses_spaces_the_agents_cannot_use(monkeypatch, obs, act, match):
    name = _install_module(monkeypatch, bad=lambda: _SpaceEnv(obs, act))
    resolve_task.cache_clear()
    with pytest.raises(ValueError, match=match):
        resolve_task(f"{name}:bad")


@pytest.mark.parametrize(
    ("task", "match"),
    [
        ("CartPole-v1", "observation space Box.shape=.4,.* is not 64x64x3 uint8"),
        ("moon", "unknown task 'moon'"),
        ("nope/Thing-v0", "unknown task 'nope/Thing-v0'"),
        ("no_such_module_xyz:make", "cannot import module 'no_such_module_xyz'"),
        ("os:no_such_attr", "has no callable 'no_such_attr'"),
        ("os:getcwd", r"getcwd\(\) returned str, not a gymnasium.Env"),
    ],
)
def test_resolve_task__bad_names_are_clear_value_errors(task, match):
    with pytest.raises(ValueError, match=match):
        resolve_task(task)


def test_resolve_task__a_constructor_error_is_a_value_error(monkeypatch):
    def broken():
        raise RuntimeError("no display")

    name = _install_module(monkeypatch, broken=broken)
    with pytest.raises(ValueError, match="building the env failed: RuntimeError..no display"):
        resolve_task(f"{name}:broken")


# ----------------------------------------------------------------------------- evaluation


def test_evaluate__external_task_random_policy_and_fields_it_lacks(tmp_path):
    from hanoiworld_jax.evaluation import EvalConfig, markdown_table, run_evaluation

    cfg = EvalConfig(task="hanoiworld/bandit", policy="random", episodes=6, out=tmp_path / "b")
    summary = run_evaluation(cfg)
    # No crashed / speed / paper reward in the bandit's info: left out, not made up.
    for field in ("collision_rate", "reward_paper", "reward_env", "mean_speed", "success_rate"):
        assert summary[field] is None
    assert summary["length"]["mean"] == 4.0
    assert 0.0 <= summary["reward"]["mean"] <= 4.0
    row = markdown_table([(cfg.task, "random", summary)]).splitlines()[-1]
    assert row.startswith("| hanoiworld/bandit | random | 6 | n/a | ")

    delayed = run_evaluation(
        EvalConfig(task="hanoiworld/delayed", policy="random", episodes=20, out=tmp_path / "d")
    )
    # A crash is the -1 outcome: the collision rate is reported and matches the returns.
    rate = delayed["collision_rate"]["mean"]
    assert delayed["reward"]["mean"] == pytest.approx(1.0 - 2.0 * rate)
    assert 0.0 < rate < 1.0


def test_evaluate__scripted_policies_are_refused_on_external_tasks(tmp_path):
    from hanoiworld_jax.evaluation import EvalConfig, run_evaluation

    cfg = EvalConfig(task="hanoiworld/delayed", policy="slower", episodes=1, out=tmp_path)
    with pytest.raises(ValueError, match="'slower' drives the driving tasks only"):
        run_evaluation(cfg)
    with pytest.raises(ValueError, match="leave reward"):
        run_evaluation(EvalConfig(task="hanoiworld/delayed", reward="env", policy="random"))
    assert EvalConfig(task="hanoiworld/delayed", policy="random").out_dir.name == (
        "hanoiworld-delayed_random_seed0"
    )


def test_collect_frames__external_task_uses_a_random_policy_and_no_labels():
    from hanoiworld_jax.encoder.frames import collect_frames

    frames = collect_frames("hanoiworld/delayed", 40, seed=1)
    assert frames.frames.shape == (40, 64, 64, 3) and frames.labels == {}
    assert len(np.unique(frames.episode)) == 7  # 6 frames per episode: reset + 5 steps
    # Varied enough for the encoder stage: cues, choices, progress and outcomes differ.
    assert len({f.tobytes() for f in frames.frames}) >= 10
    # Both outcomes occur (the random choice is not tied to the episode seed's cue).
    last = frames.frames[5::6]
    assert len({f[30, 32].tobytes() for f in last}) == 2
