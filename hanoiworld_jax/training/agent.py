"""The agent of a run (host): its action spec and its networks + config from a ``TrainConfig``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hanoiworld_jax.training.config import TrainConfig
from hanoiworld_jax.training.observation import Observation


def make_action_spec(task: str, action: str):
    """The agent's ActionSpec for a task's action space."""
    from hanoiworld_jax.agents.config import ActionSpec

    return ActionSpec(discrete=True, size=5) if action == "discrete" else ActionSpec(False, 2)


def build_agent(
    cfg: TrainConfig,
    obs: Observation,
    *,
    world_model_losses: Mapping[str, Any] | None = None,
    actor_critic_losses: Mapping[str, Any] | None = None,
):
    """The agent (networks + config) for this run.

    Args:
        cfg: the run's config.
        obs: the run's observation (HanoiWorld's embedding width comes from it).
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}`` for the RSSM
            agents (:mod:`hanoiworld_jax.losses.extend`); None: the built-ins only.
        actor_critic_losses: user actor-critic terms, likewise.

    Raises:
        ValueError: user loss terms for the VQ-VAE agent (it has no loss registry), or a
            malformed or clashing term.
    """
    from hanoiworld_jax.agents.config import agent_config

    spec = make_action_spec(cfg.task, cfg.action)
    losses = {
        "world_model_losses": world_model_losses or None,
        "actor_critic_losses": actor_critic_losses or None,
    }
    if cfg.agent == "vqvae":
        from hanoiworld_jax.agents import vqvae

        if any(losses.values()):
            raise ValueError(
                "the vqvae agent has no loss registry: user loss terms are for the hanoiworld "
                "and dreamerv3 agents"
            )
        return vqvae.make_agent(vqvae.vq_config(cfg.schedule.agent_size), spec)
    agent_cfg = agent_config(cfg.schedule.agent_size)
    if cfg.agent == "dreamerv3":
        from hanoiworld_jax.agents import dreamerv3

        depth = dreamerv3.pixel_config(cfg.schedule.agent_size).depth
        return dreamerv3.make_agent(agent_cfg, spec, depth=depth, **losses)
    from hanoiworld_jax.agents.hanoiworld import make_agent

    return make_agent(agent_cfg, obs.spec[0][0], spec, **losses)
