"""make_env: errors, frames, episode limits, info, the crash penalty and determinism."""

import os

import numpy as np
import pytest

from hanoiworld_jax.envs import TASKS, TERM_NAMES, make_env
from hanoiworld_jax.envs import reward as rw
from hanoiworld_jax.envs.tasks import IDLE, SLOWER
from hanoiworld_jax.floors import VIEW_OF

INFO_KEYS = {
    "crashed", "offroad", "speed", "forward_speed", "progress", "lane_change", "reward_env",
    "reward_paper", "reward_terms", "success", "npc_crashed", "npc_crashed_before",
}  # fmt: skip


def npc_pixels(frame):
    """Pixels of highway-env's NPC blue (100, 200, 255) body colour."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((b > 200) & (g > 150) & (r < 160)).sum())


def ego_pixels(frame):
    """Pixels of the ego's green (50, 200, 0)."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((g > 140) & (r < 110) & (b < 80)).sum())


def test_tasks__ids_limits_and_frequency():
    assert set(TASKS) == {
        "highway", "merge", "roundabout", "highway-fast", "merge-fast", "roundabout-fast",
        "roundabout-fast-zoom",
    }  # fmt: skip
    ids = {name: t.env_id for name, t in TASKS.items()}
    assert ids["highway-fast"] == "highway-fast-v0" and ids["merge-fast"] == "merge-v0"
    limits = {name: t.max_episode_steps for name, t in TASKS.items()}
    assert limits == {
        "highway": 200, "merge": 800, "roundabout": 800,
        "highway-fast": 200, "merge-fast": 800, "roundabout-fast": 800,
        "roundabout-fast-zoom": 800,
    }  # fmt: skip
    assert all(t.policy_frequency == 5 for t in TASKS.values())
    assert TASKS["highway"].env_config == {"vehicles_count": 50, "vehicles_density": 1.5}
    assert TASKS["roundabout-fast"].env_config["simulation_frequency"] == 5


@pytest.mark.parametrize("variant", sorted(VIEW_OF))
def test_view_variant__same_episodes_as_its_base_task_seen_closer(variant):
    """A view variant (its floors are its base task's) differs only in how frames are drawn:
    the same episode step for step under the same actions, a bigger ego in the frame."""
    base = VIEW_OF[variant]
    fields = {f: getattr(TASKS[base], f) for f in ("env_id", "env_config", "max_episode_steps")}
    assert {f: getattr(TASKS[variant], f) for f in fields} == fields
    assert TASKS[variant].render.scaling > TASKS[base].render.scaling
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 5, size=30)
    episodes = {}
    for name in (base, variant):
        env = make_env(name)
        obs, _ = env.reset(seed=7)
        steps, ego = [], [ego_pixels(obs)]
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(int(a))
            steps.append((reward, info["crashed"], info["speed"], terminated, truncated))
            ego.append(ego_pixels(obs))
            if terminated or truncated:
                break
        env.close()
        episodes[name] = (steps, ego)
    assert episodes[variant][0] == episodes[base][0]
    # Pixel area grows with the square of the scale (1.5 px/m against 1.0: 2.25x).
    ratio = np.mean(episodes[variant][1]) / np.mean(episodes[base][1])
    expected = (TASKS[variant].render.scaling / TASKS[base].render.scaling) ** 2
    assert ratio == pytest.approx(expected, rel=0.3)


def test_make_env__unknown_task_lists_valid_tasks():
    with pytest.raises(ValueError, match="unknown task 'highwey'.*'highway'.*'roundabout-fast'"):
        make_env("highwey")


def test_make_env__continuous_on_merge_and_roundabout_rejected():
    for task in ("merge", "roundabout-fast"):
        with pytest.raises(ValueError, match="does not support continuous actions"):
            make_env(task, action="continuous")


def test_make_env__bad_reward_action_and_config_key():
    with pytest.raises(ValueError, match="unknown reward mode 'shaped'.*'paper', 'env'"):
        make_env("highway-fast", reward="shaped")
    with pytest.raises(ValueError, match="unknown action mode"):
        make_env("highway-fast", action="meta")
    with pytest.raises(
        ValueError, match=r"unknown highway-fast-v0 config keys \['vehicle_count'\]"
    ):
        make_env("highway-fast", vehicle_count=10)
    with pytest.raises(ValueError, match="set by make_env"):
        make_env("highway-fast", observation={"type": "Kinematics"})
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_env("highway-fast", max_episode_steps=0)


def test_frames__real_change_and_show_vehicles():
    env = make_env("highway-fast")
    assert env.observation_space.shape == (64, 64, 3)
    frame0, _ = env.reset(seed=3)
    assert frame0.dtype == np.uint8 and frame0.shape == (64, 64, 3)
    assert frame0.std() > 10  # not blank: road, markings, cars
    frames = [frame0] + [env.step(IDLE)[0] for _ in range(5)]
    # Frames change from step to step (other vehicles move relative to the ego).
    assert all(
        np.abs(a.astype(int) - b).sum() > 0 for a, b in zip(frames[:-1], frames[1:], strict=True)
    )
    # The ego and other vehicles are visible in their colours.
    assert ego_pixels(frame0) >= 4
    assert max(npc_pixels(f) for f in frames) >= 4
    other, _ = env.reset(seed=4)
    assert np.abs(other.astype(int) - frame0).sum() > 0  # seeds give different scenes
    env.close()


@pytest.mark.parametrize("task", ["merge-fast", "roundabout-fast"])
def test_frames__other_tasks_show_road_and_ego(task):
    env = make_env(task)
    frame, _ = env.reset(seed=0)
    assert frame.std() > 10 and ego_pixels(frame) >= 4
    assert max(npc_pixels(env.step(IDLE)[0]) for _ in range(10)) >= 2
    env.close()


def test_render_false__zero_frames_same_dynamics():
    infos = {}
    for render in (True, False):
        env = make_env("merge-fast", render=render)
        obs, _ = env.reset(seed=5)
        seq = []
        for t in range(15):
            obs, r, term, trunc, info = env.step([IDLE, SLOWER][t % 2])
            seq.append((r, term, trunc, info["position"], info["speed"]))
        infos[render] = seq
        if not render:
            assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and not obs.any()
    assert infos[True] == infos[False]


def test_episode_limits__time_limit_truncates_and_env_ends():
    # An explicit limit truncates (not terminates) and counts as a success.
    env = make_env("highway-fast", render=False, max_episode_steps=4)
    env.reset(seed=0)
    flags = [env.step(SLOWER)[2:] for _ in range(4)]
    assert [(te, tr) for te, tr, _ in flags] == [(False, False)] * 3 + [(False, True)]
    assert flags[-1][2]["success"] and not flags[-2][2]["success"]
    # The env's own end: roundabout-v0 stops after 11 s = 56 steps of 0.2 s (time accumulates
    # in floating point) well before the 800-step limit; always-SLOWER stops and never crashes.
    env = make_env("roundabout-fast", render=False)
    env.reset(seed=0)
    n, done = 0, False
    while not done:
        _, _, term, trunc, info = env.step(SLOWER)
        n, done = n + 1, term or trunc
    assert n == 56 and trunc and not term and info["success"]


def test_info__keys_on_reset_and_every_step():
    env = make_env("merge-fast", render=False)
    _, info = env.reset(seed=1)
    assert INFO_KEYS <= set(info) and set(info["reward_terms"]) == set(TERM_NAMES)
    assert info["progress"] == 0.0 and not info["success"]
    done = False
    while not done:
        _, r, term, trunc, info = env.step(IDLE)
        done = term or trunc
        assert INFO_KEYS <= set(info) and set(info["reward_terms"]) == set(TERM_NAMES)
        assert r == info["reward_paper"]
        assert isinstance(info["crashed"], bool) and isinstance(info["offroad"], bool)
        assert info["success"] == (done and not info["crashed"])
    assert info["crashed"]  # always-IDLE at 30 m/s runs into the merge traffic on seed 1


def test_info__counts_npcs_that_crashed_into_each_other():
    # Roundabout-fast seed 100000 under `safe`: two NPCs collide in the ring while the ego
    # waits (measured); the ego never crashes.
    from hanoiworld_jax.envs.scripted import make_scripted_policy

    env = make_env("roundabout-fast", render=False)
    policy = make_scripted_policy("safe")
    obs, info = env.reset(seed=100_000)
    assert info["npc_crashed"] == info["npc_crashed_before"] == 0
    counts, done = [0], False
    while not done:
        obs, _, term, trunc, info = env.step(policy.act(obs, env))
        done = term or trunc
        assert isinstance(info["npc_crashed"], int)
        assert info["npc_crashed_before"] == counts[-1]  # the count when the step began
        counts.append(info["npc_crashed"])
    assert not info["crashed"] and max(counts) >= 2
    assert counts == sorted(counts)  # wrecks stay on the road


def test_crash__gives_minus_collision_penalty():
    # Always-IDLE on highway-fast seed 0 rear-ends its leader (measured: step 77).
    for params, expected in ((None, -5.0), (rw.RewardParams(collision_penalty=2.5), -2.5)):
        env = make_env("highway-fast", render=False, reward_params=params)
        env.reset(seed=0)
        done = False
        while not done:
            _, r, term, trunc, info = env.step(IDLE)
            done = term or trunc
        assert info["crashed"] and term and not trunc
        assert r == expected and info["reward_terms"]["collision"] == expected
        assert not info["success"]


def test_reward_env_mode__returns_highway_env_reward():
    env = make_env("highway-fast", reward="env", render=False)
    env.reset(seed=2)
    for _ in range(3):
        _, r, _, _, info = env.step(IDLE)
        assert r == info["reward_env"] and r != info["reward_paper"]
        assert 0.0 <= r <= 1.0


def test_make_env__same_seed_same_episode():
    runs = []
    for _ in range(2):
        env = make_env("highway-fast")
        obs, _ = env.reset(seed=11)
        rng = np.random.default_rng(0)
        frames, rewards = [obs], []
        for _ in range(12):
            obs, r, term, trunc, _ = env.step(int(rng.integers(5)))
            frames.append(obs)
            rewards.append(r)
            if term or trunc:
                break
        runs.append((np.stack(frames), rewards))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


def test_continuous__actions_and_overrides():
    env = make_env("highway-fast", action="continuous", render=False, vehicles_count=5)
    assert env.action_space.shape == (2,)
    env.reset(seed=0)
    assert len(env.unwrapped.road.vehicles) == 6  # ego + 5
    _, _, _, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert info["speed"] == pytest.approx(25.0)


def test_ensure_offscreen_video__replaces_dummy_with_warning(monkeypatch):
    from hanoiworld_jax.envs.render import ensure_offscreen_video

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    with pytest.warns(RuntimeWarning, match="black frames"):
        ensure_offscreen_video()
    assert os.environ["SDL_VIDEODRIVER"] == "offscreen"
    monkeypatch.delenv("SDL_VIDEODRIVER")
    ensure_offscreen_video()
    assert os.environ["SDL_VIDEODRIVER"] == "offscreen"
    monkeypatch.setenv("SDL_VIDEODRIVER", "x11")  # a real driver the user chose is kept
    ensure_offscreen_video()
    assert os.environ["SDL_VIDEODRIVER"] == "x11"


_RENDER_THEN_WAIT = """
import sys, time
from hanoiworld_jax.envs import make_env
env = make_env("highway-fast", render=True)
env.reset(seed=0)
env.step(1)
print("rendered", flush=True)
time.sleep(60)
"""


def test_rendering_process__still_dies_on_sigterm():
    # SDL's init catches SIGTERM (it queues an SDL_QUIT event nobody reads): before
    # SDL_NO_SIGNAL_HANDLERS a training run that had rendered one frame ignored `kill`.
    import signal
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    proc = subprocess.Popen(
        [sys.executable, "-c", _RENDER_THEN_WAIT], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout.readline().strip() == "rendered"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == -signal.SIGTERM
    finally:
        proc.kill()
        proc.wait()
