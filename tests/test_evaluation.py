"""Evaluation harness wiring, on a counting fake env (no highway-env)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hanoiworld_jax.evaluation import (
    EvalConfig,
    markdown_table,
    run_evaluation,
    summarize,
)


class CountingEnv:
    """Episode with seed s lasts 3 + s % 4 steps; crashes when s is odd. Rewards are step counts."""

    def __init__(self) -> None:
        self.resets: list[int] = []
        self.closed = False

    def reset(self, *, seed: int):
        self.resets.append(seed)
        self.seed, self.t = seed, 0
        return np.full((64, 64, 3), seed % 255, np.uint8), {}

    def step(self, action):
        self.t += 1
        last = self.t == 3 + self.seed % 4
        crashed = last and self.seed % 2 == 1
        info = {
            "reward_paper": float(self.t),
            "reward_env": 0.5,
            "speed": 20.0 + action,
            "progress": 4.0,
            "crashed": crashed,
            "offroad": False,
            "success": last and not crashed,
        }
        obs = np.full((64, 64, 3), self.t, np.uint8)
        return obs, info["reward_paper"], crashed, last and not crashed, info

    def close(self):
        self.closed = True


class ConstantPolicy:
    def __init__(self) -> None:
        self.seeds: list[int] = []

    def reset(self, seed: int) -> None:
        self.seeds.append(seed)

    def act(self, obs, env):
        return 1


def _evaluate(tmp_path, **kwargs):
    env = CountingEnv()
    policy = ConstantPolicy()
    cfg = EvalConfig(task="fake", policy="constant", out=tmp_path, **kwargs)
    summary = run_evaluation(cfg, policy=policy, env_factory=lambda *a, **k: env)
    return env, policy, summary


def test_run_evaluation__seeds_are_consecutive_and_shared_with_policy(tmp_path):
    env, policy, _ = _evaluate(tmp_path, episodes=5, seed=10)
    assert env.resets == [10, 11, 12, 13, 14]
    assert policy.seeds == env.resets
    assert env.closed


def test_run_evaluation__records_and_summary_match_hand_values(tmp_path):
    _, _, summary = _evaluate(tmp_path, episodes=2, seed=0)
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    # seed 0: 3 steps, rewards 1+2+3; seed 1: 4 steps, crash, rewards 1+2+3+4.
    assert [r["length"] for r in records] == [3, 4]
    assert [r["reward_paper"] for r in records] == [6.0, 10.0]
    assert [r["reward_env"] for r in records] == [1.5, 2.0]
    assert [r["crashed"] for r in records] == [False, True]
    assert [r["truncated"] for r in records] == [True, False]
    assert records[0]["mean_speed"] == pytest.approx(21.0)
    assert records[1]["progress"] == pytest.approx(16.0)
    assert summary["collision_rate"] == {"mean": 0.5, "std": 0.5}
    assert summary["reward"]["mean"] == pytest.approx(8.0)
    assert summary["reward"]["std"] == pytest.approx(2.0)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["collision_rate"]["mean"] == 0.5
    assert "0.500 ± 0.500" in (tmp_path / "summary.md").read_text()


class WreckEnv:
    """Four steps; an NPC crashes at step seed // 10 (never when that is past 4), the ego at
    step 4 when the seed is odd (seed 11: the NPC crashes three steps before the ego; 41: on
    the ego's step)."""

    def reset(self, *, seed: int):
        self.seed, self.t, self.npcs = seed, 0, 0
        return np.zeros((64, 64, 3), np.uint8), {"npc_crashed": 0, "npc_crashed_before": 0}

    def step(self, action):
        self.t += 1
        before = self.npcs
        self.npcs += int(self.t == self.seed // 10)
        crashed = self.t == 4 and self.seed % 2 == 1
        info = {"crashed": crashed, "npc_crashed": self.npcs, "npc_crashed_before": before}
        return np.zeros((64, 64, 3), np.uint8), 1.0, crashed, self.t == 4 and not crashed, info

    def close(self):
        pass


def test_run_evaluation__npc_crashes_and_the_ego_crashes_after_one(tmp_path):
    from hanoiworld_jax.evaluation import run_episode

    env, policy = WreckEnv(), ConstantPolicy()
    records = {s: run_episode(env, policy, seed=s) for s in (10, 11, 41, 50, 51)}
    assert [r.npc_crashed for r in records.values()] == [True, True, True, False, False]
    # Only 11's crash came after a wreck was on the road; 41's NPC crashed on the ego's step.
    assert [r.crashed_after_npc_crash for r in records.values()] == [
        False, True, False, False, False
    ]  # fmt: skip
    summary = summarize(list(records.values()))
    assert summary["npc_crash_rate"]["mean"] == pytest.approx(0.6)
    assert summary["crash_after_npc_crash_rate"]["mean"] == pytest.approx(0.2)
    # An env without the fields (CountingEnv) has neither rate.
    _, _, plain = _evaluate(tmp_path, episodes=2, seed=0)
    assert plain["npc_crash_rate"] is None and plain["crash_after_npc_crash_rate"] is None
    assert "crashed after an NPC crash" in markdown_table([("fake", "constant", summary)])


class SeedPolicy(ConstantPolicy):
    """Action (seed + step) % 3 at each step of the episode."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.t = 0

    def act(self, obs, env):
        self.t += 1
        return np.int64((self.seeds[-1] + self.t) % 3)


def test_run_evaluation__counts_the_discrete_actions_of_each_episode(tmp_path):
    import gymnasium

    env = CountingEnv()
    cfg = EvalConfig(task="fake", policy="seeded", out=tmp_path, episodes=2, seed=0)
    factory = lambda *a, **k: env  # noqa: E731
    # Without an action space there is nothing to count.
    assert run_evaluation(cfg, policy=SeedPolicy(), env_factory=factory)["action_fractions"] is None
    env.action_space = gymnasium.spaces.Discrete(3, start=0)
    summary = run_evaluation(cfg, policy=SeedPolicy(), env_factory=factory)
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    # seed 0: 3 steps, actions 1, 2, 0; seed 1: 4 steps, actions 2, 0, 1, 2.
    assert [r["action_counts"] for r in records] == [[1, 1, 1], [1, 1, 2]]
    assert summary["action_fractions"] == pytest.approx({"a0": 2 / 7, "a1": 2 / 7, "a2": 3 / 7})
    assert (
        "Actions (share of all decisions): a2 0.43, a1 0.29, a0 0.29"
        in (tmp_path / "summary.md").read_text()
    )


def test_run_episode__an_action_outside_the_discrete_space_is_named(tmp_path):
    import gymnasium

    from hanoiworld_jax.evaluation import run_episode

    class Minus(SeedPolicy):
        """(seed + step) % 3 - 1: on seed 1, action 1, then -1."""

        def act(self, obs, env):
            return super().act(obs, env) - 1

    env = CountingEnv()
    # numpy would count the -1 as the last action, silently; it is named instead.
    for start, allowed in ((0, r"\[0, 2\]"), (1, r"\[1, 3\]")):
        env.action_space = gymnasium.spaces.Discrete(3, start=start)
        message = rf"action -1, outside .*Discrete\(3, start={start}\).* integer in {allowed}"
        with pytest.raises(ValueError, match=message):
            run_episode(env, Minus(), seed=1)
    env.action_space = gymnasium.spaces.Discrete(3, start=0)
    assert run_episode(env, SeedPolicy(), seed=1).action_counts == [1, 1, 2]


def counting_env_in_a_worker(*args, **kwargs):
    """A CountingEnv with a Discrete(3) space, built in a spawned worker (module level: it
    pickles). Even seeds step slowly, so the episodes finish out of index order."""
    import time

    import gymnasium

    class SlowEvenSeeds(CountingEnv):
        def step(self, action):
            if self.seed % 2 == 0:
                time.sleep(0.02)
            return super().step(action)

    env = SlowEvenSeeds()
    env.action_space = gymnasium.spaces.Discrete(3)
    return env


class BoomAtSeed13(SeedPolicy):
    def act(self, obs, env):
        if self.seeds[-1] == 13:
            raise RuntimeError("boom at seed 13")
        return super().act(obs, env)


def test_run_evaluation__worker_processes_give_the_records_of_one_env(tmp_path):
    import multiprocessing

    kwargs = dict(task="fake", policy="seeded", episodes=7, seed=10)
    one = EvalConfig(out=tmp_path / "one", **kwargs)
    run_evaluation(one, policy=SeedPolicy(), env_factory=counting_env_in_a_worker)
    two = EvalConfig(out=tmp_path / "two", workers=2, **kwargs)
    summary = run_evaluation(
        two, policy=SeedPolicy(), env_factory=counting_env_in_a_worker, policy_factory=SeedPolicy
    )
    # Each episode is reset by its seed in its own worker and policy: the same records, in
    # index order (the action counts and speeds depend on every action taken).
    assert (tmp_path / "two" / "episodes.jsonl").read_text() == (
        tmp_path / "one" / "episodes.jsonl"
    ).read_text()
    assert summary["seeds"] == list(range(10, 17))
    assert summary["action_fractions"] is not None
    assert not multiprocessing.active_children()  # every worker process ended

    # A worker's error reaches the caller; the other worker stops, its process ends.
    boom = EvalConfig(out=tmp_path / "boom", workers=2, **kwargs)
    with pytest.raises(RuntimeError, match="boom at seed 13"):
        run_evaluation(
            boom,
            policy=SeedPolicy(),
            env_factory=counting_env_in_a_worker,
            policy_factory=BoomAtSeed13,
        )
    assert not multiprocessing.active_children()
    # A scripted policy reads the simulator here: it cannot act for a worker's env.
    with pytest.raises(ValueError, match="scripted policy reads the simulator"):
        run_evaluation(boom, policy=SeedPolicy(), env_factory=counting_env_in_a_worker)


def test_action_fractions__driving_names_and_mismatched_counts():
    from hanoiworld_jax.envs import action_names
    from hanoiworld_jax.evaluation import EpisodeRecord, action_fractions

    def record(counts):
        return EpisodeRecord(0, 0, 0.0, None, None, 1, None, None, None, None, None, False,
                             action_counts=counts)  # fmt: skip

    names = action_names(5, "merge-fast")
    assert names == ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
    assert action_names(5, "hanoiworld/bandit") == ["a0", "a1", "a2", "a3", "a4"]
    fractions = action_fractions([record([0, 0, 0, 0, 3]), record([0, 1, 0, 0, 0])], names)
    assert fractions == {"LANE_LEFT": 0, "IDLE": 0.25, "LANE_RIGHT": 0, "FASTER": 0, "SLOWER": 0.75}
    assert action_fractions([record([1, 0]), record(None)]) is None
    assert action_fractions([record([1, 0]), record([1, 0, 0])]) is None


def test_run_evaluation__env_reward_mode_selects_env_return(tmp_path):
    _, _, summary = _evaluate(tmp_path, episodes=2, reward="env")
    assert summary["reward"]["mean"] == pytest.approx(1.75)


def test_run_evaluation__writes_video_of_first_episodes(tmp_path):
    _evaluate(tmp_path, episodes=3, video_episodes=1, video_format="gif", render=True)
    assert (tmp_path / "episode_000.gif").stat().st_size > 0
    assert not (tmp_path / "episode_001.gif").exists()


def test_eval_config__rejects_bad_values():
    with pytest.raises(ValueError, match="episodes"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="reward"):
        EvalConfig(reward="shaped")
    with pytest.raises(ValueError, match="--sample is for a trained agent"):
        EvalConfig(sample=True)
    with pytest.raises(ValueError, match="workers must be >= 1"):
        EvalConfig(workers=0)
    with pytest.raises(ValueError, match="give --ray-workers"):
        EvalConfig(workers=2, backend="ray")


def test_summarize__empty_is_an_error():
    with pytest.raises(ValueError, match="at least one"):
        summarize([])


def test_markdown_table__has_one_row_per_summary(tmp_path):
    _, _, summary = _evaluate(tmp_path, episodes=2)
    table = markdown_table([("fake", "a", summary), ("fake", "b", summary)])
    assert len(table.strip().splitlines()) == 4
