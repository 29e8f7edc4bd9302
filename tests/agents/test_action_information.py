"""The prior learns what the action does, and the report's diagnostic measures it.

A synthetic world where o_t shows a_{t-1} (its embedding is that action's one-hot plus noise):
a world model that uses the action predicts o_t one step ahead far better under the replayed
action than under another one. The diagnostic (``make_reward_predictor``'s ``pred_replayed`` /
``pred_other``) measures it on replay in every run's report.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.diagnostics import make_reward_predictor
from hanoiworld_jax.agents.hanoiworld import make_agent

A, E, B, T = 4, 8, 8, 8


def _batch(rng: np.random.Generator) -> dict[str, np.ndarray]:
    action = rng.integers(0, A, (B, T)).astype(np.int32)
    embed = rng.normal(0.0, 0.1, (B, T, E)).astype(np.float32)
    embed[:, 1:, :A] += np.eye(A, dtype=np.float32)[action[:, :-1]]  # o_t shows a_{t-1}
    is_first = np.zeros((B, T), bool)
    is_first[:, 0] = True
    return {
        "embed": embed,
        "action": action,
        "reward": np.zeros((B, T), np.float32),
        "is_first": is_first,
        "is_terminal": np.zeros((B, T), bool),
    }


def _action_gain(agent, params, batch) -> float:
    """Mean one-step prediction error under another action over that under the replayed."""
    out = make_reward_predictor(agent)(params, batch, jax.random.PRNGKey(1))
    valid = np.asarray(out["valid"])
    assert not valid[:, 0].any() and valid[:, 1:].all()
    err, other = np.asarray(out["pred_replayed"]), np.asarray(out["pred_other"])
    assert np.all(err[~valid] == 0.0) and np.all(np.isfinite(err)) and np.all(err >= 0.0)
    return float(other[valid].mean() / err[valid].mean())


def _trained_gain(action_input: str, updates: int = 100) -> tuple[float, float]:
    """The action gain on held-out sequences before and after ``updates`` train steps."""
    cfg = agent_config("debug")
    cfg = dataclasses.replace(
        cfg,
        world_model=dataclasses.replace(cfg.world_model, lr=1e-3, action_input=action_input),
        batch_size=B,
        seq_len=T,
    )
    agent = make_agent(cfg, E, ActionSpec(discrete=True, size=A))
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    step = wma.make_train_step(agent)
    rng = np.random.default_rng(0)
    held_out = _batch(np.random.default_rng(99))
    before = _action_gain(agent, state.params, held_out)
    for i in range(updates):
        state, _ = step(state, _batch(rng), jax.random.PRNGKey(i))
    return before, _action_gain(agent, state.params, held_out)


def test_prior__learns_what_the_action_does__faster_with_its_own_input_layer():
    # Measured over seeds 0..2: at 100 updates separate 2.4-3.4, concat 1.2-1.4; at 200
    # 7.2-10.7 and 2.0-2.9; both reach 10-15 by 400. Untrained: about 1.
    before, separate = _trained_gain("separate")
    _, concat = _trained_gain("concat")
    assert before < 1.3, before
    # The action decides o_t: a model that uses it predicts o_t worse under the wrong action.
    assert separate > 2.0, (separate, concat)
    assert concat < separate, (separate, concat)
