"""Nested config overrides: parsed from the command line, applied to a preset, checked,
written to and read back from config.json."""

from __future__ import annotations

import dataclasses

import pytest

from hanoiworld_jax.agents.config import AgentConfig, agent_config
from hanoiworld_jax.config_overrides import (
    apply_overrides,
    given,
    overrides_class,
    overrides_from_dict,
)
from hanoiworld_jax.logging import config_to_dict
from hanoiworld_jax.training import TrainConfig
from hanoiworld_jax.training.run_eval import train_config_from_json


def parse_train(args: list[str]) -> TrainConfig:
    import tyro

    return tyro.cli(TrainConfig, args=args)


def test_cli__nested_agent_overrides_reach_the_agent_config():
    cfg = parse_train(
        [
            "--preset", "quick",
            "--agent-config.actor-critic.actor-lr", "3e-4",
            "--agent-config.world-model.scales.reward", "2.0",
            "--agent-config.batch-size", "8",
        ]
    )  # fmt: skip
    assert given(cfg.agent_config) == {
        "actor_critic.actor_lr": 3e-4,
        "world_model.scales.reward": 2.0,
        "batch_size": 8,
    }
    agent = cfg.agent_settings()
    quick = agent_config("quick")
    assert agent.actor_critic.actor_lr == 3e-4 and agent.batch_size == 8
    assert agent.world_model.scales.reward == 2.0
    # Everything not given is the preset's.
    assert agent.actor_critic.critic_lr == quick.actor_critic.critic_lr
    assert agent.world_model.deter == quick.world_model.deter
    assert (
        dataclasses.replace(
            agent,
            actor_critic=quick.actor_critic,
            world_model=quick.world_model,
            batch_size=quick.batch_size,
        )
        == quick
    )


def test_overrides__nothing_given_is_the_preset_itself():
    base = agent_config("debug")
    assert apply_overrides(base, overrides_class(AgentConfig)()) is base


def refused(args: list[str], capsys) -> str:
    """The command line's error text (tyro prints a config's ValueError and exits 2)."""
    with pytest.raises(SystemExit) as exit_info:
        parse_train(args)
    assert exit_info.value.code == 2
    return " ".join(capsys.readouterr().err.replace("│", " ").split())


def test_overrides__bad_value_names_the_field(capsys):
    text = refused(["--agent-config.actor-critic.actor-lr", "-1"], capsys)
    assert "ActorCriticConfig.actor_lr: must be > 0, got -1.0" in text


def test_overrides__for_another_agent_are_refused(capsys):
    text = refused(["--agent", "vqvae", "--agent-config.actor-critic.actor-lr", "1e-3"], capsys)
    assert "--agent-config.actor-critic.actor-lr: --agent-config.* is for --agent" in text
    with pytest.raises(ValueError, match="--vqvae-config.policy-lr"):
        TrainConfig(
            vqvae_config=parse_train(
                ["--agent", "vqvae", "--vqvae-config.policy-lr", "1e-3"]
            ).vqvae_config
        )
    cfg = parse_train(["--agent", "vqvae", "--vqvae-config.policy-lr", "1e-3"])
    assert cfg.agent_settings().policy_lr == 1e-3
    cfg = parse_train(["--agent", "dreamerv3", "--pixel-config.depth", "16"])
    assert cfg.agent_settings()[1].depth == 16


def test_overrides__round_trip_through_config_json():
    cfg = parse_train(
        ["--agent-config.actor-critic.actor-lr", "3e-4", "--agent-config.world-model.deter", "64"]
    )
    again = train_config_from_json(config_to_dict(cfg))
    assert again == cfg
    assert overrides_from_dict(AgentConfig, None) == overrides_class(AgentConfig)()
    with pytest.raises(ValueError, match="no field"):
        overrides_from_dict(AgentConfig, {"not_a_field": 1})


def test_overrides__help_names_the_flags_with_their_docstrings(capsys):
    with pytest.raises(SystemExit):
        parse_train(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--agent-config.actor-critic.actor-lr" in text
    assert "Actor Adam learning rate. (default: the preset's value)" in text
