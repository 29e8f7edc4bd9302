"""The agent of a run (host): its action spec and its networks + config from a ``TrainConfig``."""

from __future__ import annotations

from hanoiworld_jax.training.config import TrainConfig
from hanoiworld_jax.training.observation import Observation


def make_action_spec(task: str, action: str):
    """The agent's ActionSpec for a task's action space."""
    from hanoiworld_jax.agents.config import ActionSpec

    return ActionSpec(discrete=True, size=5) if action == "discrete" else ActionSpec(False, 2)


def build_agent(cfg: TrainConfig, obs: Observation):
    """The agent (networks + config) for this run."""
    from hanoiworld_jax.agents.config import agent_config

    spec = make_action_spec(cfg.task, cfg.action)
    if cfg.agent == "vqvae":
        from hanoiworld_jax.agents import vqvae

        return vqvae.make_agent(vqvae.vq_config(cfg.schedule.agent_size), spec)
    agent_cfg = agent_config(cfg.schedule.agent_size)
    if cfg.agent == "dreamerv3":
        from hanoiworld_jax.agents import dreamerv3

        depth = dreamerv3.pixel_config(cfg.schedule.agent_size).depth
        return dreamerv3.make_agent(agent_cfg, spec, depth=depth)
    from hanoiworld_jax.agents.hanoiworld import make_agent

    return make_agent(agent_cfg, obs.spec[0][0], spec)
