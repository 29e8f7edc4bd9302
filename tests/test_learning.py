"""Known-answer learning tests: each agent must learn the toy tasks through the real train path.

``hanoiworld_jax.training.train`` (encoder stage for HanoiWorld, warm-up, collect/train,
greedy evaluation on held-out seeds) on :mod:`hanoiworld_jax.envs.toy`'s tasks, whose optimal
and uniform-policy returns are known: the greedy evaluation return must reach a stated fraction
of the optimum and beat the uniform policy by a margin. Nothing is mocked, so a test fails when
an agent does not learn (e.g. an actor that stays uniform, a sign error in the returns, actions
misaligned with the frames in replay).

The runs use the ``debug`` sizes with the overrides in :data:`LEARNING` (higher learning rates
than the paper's 3e-5 so that a few hundred updates suffice), one checkpoint at the end, and
chdir into ``tmp_path`` (the HanoiWorld encoder bundle is cached under ``./runs/encoders/``).
``experiments/known_answer.py`` runs the same configurations for every agent and toy task.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium
import pytest

from hanoiworld_jax.agents.config import AgentConfig
from hanoiworld_jax.agents.vqvae import VQAgentConfig
from hanoiworld_jax.config_overrides import overrides_from_dict
from hanoiworld_jax.training import TrainConfig, train

pytestmark = pytest.mark.slow


LEARNING: dict[str, dict[str, Any]] = {
    "hanoiworld": {
        "agent_config": {
            "world_model": {"lr": 1e-3},
            "actor_critic": {"actor_lr": 1e-3, "critic_lr": 1e-3},
        }
    },
    "dreamerv3": {
        "agent_config": {
            "world_model": {"lr": 1e-3},
            "actor_critic": {"actor_lr": 1e-3, "critic_lr": 1e-3},
        }
    },
    # policy_lr 1e-3 collapses PPO's entropy to ~0.05 within 100 updates (one action whatever
    # the cue); 3e-4 keeps it near 0.6 and learns the task.
    "vqvae": {"vqvae_config": {"wm_lr": 1e-3, "policy_lr": 3e-4}},
}
"""Per agent: config overrides of the debug preset (``TrainConfig`` fields)."""

ENV_STEPS = 800
"""Env steps per run (debug preset: 40 random warm-up steps)."""
TRAIN_RATIO = 16.0
"""Replayed steps per env step: with the debug preset's B2 x T8, one update per env step
(760 updates): the updates, not the env steps, are what the agents lack at this size."""
EVAL_EPISODES = 20
"""Greedy episodes on held-out seeds 100000.. (the toy episodes are 4-5 steps)."""
FRACTION = 0.75
"""The greedy return must reach this fraction of the optimal return ..."""
MARGIN = {"hanoiworld/delayed": 0.5, "hanoiworld/bandit": 1.0}
"""... and beat the uniform policy's return by this much (delayed: optimal 1, uniform 0;
bandit: optimal 4, uniform 4/3)."""


def _config(agent: str, task: str, run_dir: Path, **overrides: Any) -> TrainConfig:
    kwargs: dict[str, Any] = {}
    for field, values in {**LEARNING[agent], **overrides}.items():
        cls = VQAgentConfig if field == "vqvae_config" else AgentConfig
        kwargs[field] = overrides_from_dict(cls, values)
    return TrainConfig(
        agent=agent,
        task=task,
        preset="debug",
        env_steps=ENV_STEPS,
        train_ratio=TRAIN_RATIO,
        eval_episodes=EVAL_EPISODES,
        checkpoint_every=100_000,  # one checkpoint, at the end: saves cost seconds each
        run_dir=run_dir,
        progress=False,
        **kwargs,
    )


def _observed(run_dir: Path) -> str:
    """What the run did, for the failure message: returns per episode, the actor's entropy."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r.get("kind") == "train"]
    keys = sorted({k for r in train_rows for k in r if "entropy" in k and "actor" in k})
    entropy = {
        k: [round(r[k], 3) for r in train_rows[:: max(1, len(train_rows) // 6)]] for k in keys
    }
    episodes = (run_dir / "eval" / "episodes.jsonl").read_text().splitlines()
    returns = [json.loads(line)["reward"] for line in episodes]
    return f"greedy returns {returns}; actor entropy over training {entropy}"


def _learns(agent: str, task: str, tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "run"
    summary = train(_config(agent, task, run_dir))
    env = gymnasium.make(task).unwrapped
    optimal, uniform = env.optimal_return, env.uniform_return
    achieved = summary["reward"]["mean"]
    want = max(FRACTION * optimal, uniform + MARGIN[task])
    assert achieved >= want, (
        f"{agent} on {task}: greedy return {achieved:.2f} < {want:.2f} (optimal {optimal}, "
        f"uniform {uniform:.2f}); {_observed(run_dir)}"
    )
    if task == "hanoiworld/delayed":  # crashes are what the wrong choice gives
        assert summary["collision_rate"]["mean"] <= 1.0 - FRACTION
    else:
        assert summary["collision_rate"] is None  # the bandit's info has no "crashed"


def test_vqvae_learns_the_delayed_consequence(tmp_path, monkeypatch):
    _learns("vqvae", "hanoiworld/delayed", tmp_path, monkeypatch)


# The same test for the RSSM agents (hanoiworld, dreamerv3) does not pass yet (issue 16: at
# the debug sizes and 760 updates their actor collapses to one action whatever the cue; greedy
# return -0.1 to 0.0 on the delayed task, uniform 0). It is not in CI as an expected failure
# (minutes of CI for a known answer); `python experiments/known_answer.py` runs every agent on
# both toy tasks through this same configuration and prints which learn.
