"""Agent config presets and validation."""

from __future__ import annotations

import dataclasses

import pytest

from hanoiworld_jax.agents.config import (
    ActionSpec,
    ActorCriticConfig,
    AgentConfig,
    WorldModelConfig,
    agent_config,
)


def test_agent_config__paper_preset_matches_the_paper():
    cfg = agent_config("paper")
    wm, ac = cfg.world_model, cfg.actor_critic
    assert (wm.deter, wm.stoch, wm.classes) == (512, 32, 32)
    assert (cfg.batch_size, cfg.seq_len, ac.horizon) == (16, 64, 15)
    assert (ac.discount, ac.lam, ac.entropy) == (0.997, 0.95, 3e-4)
    assert (wm.lr, wm.eps, ac.actor_lr, ac.critic_lr) == (1e-4, 1e-8, 3e-5, 3e-5)
    assert (wm.scales.dynamics, wm.scales.representation) == (0.5, 0.1)
    assert wm.feat_size == 512 + 32 * 32


def test_agent_config__presets_exist_and_unknown_name_is_an_error():
    for name in ("debug", "quick", "paper"):
        assert isinstance(agent_config(name), AgentConfig)
    with pytest.raises(ValueError, match="unknown agent preset"):
        agent_config("huge")


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: WorldModelConfig(initial="random"), "WorldModelConfig.initial"),
        (lambda: WorldModelConfig(reward_bins=254), "WorldModelConfig.reward_bins"),
        (lambda: WorldModelConfig(unimix=1.0), "WorldModelConfig.unimix"),
        (lambda: ActorCriticConfig(min_std=2.0), "ActorCriticConfig.min_std"),
        (lambda: ActorCriticConfig(horizon=0), "ActorCriticConfig.horizon"),
        (lambda: AgentConfig(batch_size=0), "AgentConfig.batch_size"),
        (lambda: ActionSpec(discrete=True, size=0), "ActionSpec.size"),
    ],
)
def test_config__validation_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_config__is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        agent_config("debug").batch_size = 3  # type: ignore[misc]


def test_actor_critic_config__start_stride_must_fit_the_window():
    base = agent_config("debug")
    with pytest.raises(ValueError, match="start_stride"):
        dataclasses.replace(base.actor_critic, start_stride=0)
    with pytest.raises(ValueError, match="exceeds seq_len"):
        dataclasses.replace(
            base,
            actor_critic=dataclasses.replace(base.actor_critic, start_stride=base.seq_len + 1),
        )
