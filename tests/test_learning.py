"""Known-answer learning tests: each agent must learn the toy tasks through the real train path.

``hanoiworld_jax.training.train`` (encoder stage for HanoiWorld, warm-up, collect/train,
greedy evaluation on held-out seeds) on :mod:`hanoiworld_jax.envs.toy`'s tasks, whose optimal
and uniform-policy returns are known: the greedy evaluation return must reach a stated fraction
of the optimum and beat the uniform policy by a margin. Nothing is mocked, so a test fails when
an agent does not learn (e.g. an actor that stays uniform, a sign error in the returns, actions
misaligned with the frames in replay).

The runs are :mod:`hanoiworld_jax.training.known_answer`'s: the ``debug`` sizes with its
overrides (higher learning rates than the paper's 3e-5, B16 for the RSSM agents), one update per
env step, one checkpoint at the end, and chdir into ``tmp_path`` (the HanoiWorld encoder bundle
is cached under ``./runs/encoders/``). ``experiments/known_answer.py`` runs the same
configurations for every agent and toy task as command lines.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium
import pytest

from hanoiworld_jax.training import known_answer, train

pytestmark = pytest.mark.slow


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
    summary = train(known_answer.train_config(agent, task, run_dir))
    env = gymnasium.make(task).unwrapped
    optimal, uniform = env.optimal_return, env.uniform_return
    achieved = summary["reward"]["mean"]
    want = known_answer.bar(task)
    assert achieved >= want, (
        f"{agent} on {task}: greedy return {achieved:.2f} < {want:.2f} (optimal {optimal}, "
        f"uniform {uniform:.2f}); {_observed(run_dir)}"
    )
    if task == "hanoiworld/delayed":  # crashes are what the wrong choice gives
        assert summary["collision_rate"]["mean"] <= 1.0 - known_answer.FRACTION
    else:
        assert summary["collision_rate"] is None  # the bandit's info has no "crashed"


def test_vqvae_learns_the_delayed_consequence(tmp_path, monkeypatch):
    _learns("vqvae", "hanoiworld/delayed", tmp_path, monkeypatch)


def test_hanoiworld_learns_the_delayed_consequence(tmp_path, monkeypatch):
    _learns("hanoiworld", "hanoiworld/delayed", tmp_path, monkeypatch)


def test_hanoiworld_learns_the_contextual_bandit(tmp_path, monkeypatch):
    _learns("hanoiworld", "hanoiworld/bandit", tmp_path, monkeypatch)


@pytest.mark.expensive
def test_dreamerv3_learns_the_delayed_consequence(tmp_path, monkeypatch):
    # Not in CI (`pytest -m expensive`): the pixel agent's debug update costs about 0.25 s
    # alone (its CNN), and this test took 521 s in a fresh-clone CI run (2 workers), which put
    # .ci/run at 1649 s of its 1800.
    _learns("dreamerv3", "hanoiworld/delayed", tmp_path, monkeypatch)


# dreamerv3 on the bandit has no test (another 1200-step pixel run); `python
# experiments/known_answer.py --agents dreamerv3` runs both tasks through the same configuration.
