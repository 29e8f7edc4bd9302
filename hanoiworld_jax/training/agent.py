"""The agent of a run (host): its action spec and its networks + config from a ``TrainConfig``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hanoiworld_jax.training.config import TrainConfig
from hanoiworld_jax.training.observation import Observation


def make_action_spec(task: str, action: str):
    """The agent's ActionSpec for a task's action space under the ``action`` option.

    Driving tasks: 5 discrete meta-actions, or a 2-D box [acceleration, steering]. Any other
    task: its env's own ``Discrete(n)`` or ``Box(-1, 1, (d,))``
    (:func:`hanoiworld_jax.envs.resolve_task`).

    Raises:
        ValueError: an unknown task, or an ``action`` that does not name an external task's
            action space.
    """
    from hanoiworld_jax.agents.config import ActionSpec
    from hanoiworld_jax.envs import resolve_task

    discrete, size = resolve_task(task).action_space(action)
    return ActionSpec(discrete=discrete, size=size)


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
        obs: the run's observation (HanoiWorld's embedding width and the kinematics
            control's state width come from it).
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}`` for the RSSM
            agents (:mod:`hanoiworld_jax.losses.extend`); None: the built-ins only.
        actor_critic_losses: user actor-critic terms, likewise.

    Raises:
        ValueError: user loss terms for the VQ-VAE agent (it has no loss registry), or a
            malformed or clashing term.
    """
    spec = make_action_spec(cfg.task, cfg.action)
    losses = {
        "world_model_losses": world_model_losses or None,
        "actor_critic_losses": actor_critic_losses or None,
    }
    if cfg.obs == "kinematics":
        from hanoiworld_jax.agents import kinematics

        # The kinematics control (``--agent dreamerv3 --obs kinematics``): the RSSM agent of the
        # preset (with --agent-config) on the env's state vector; no CNN, so no pixel config.
        settings = cfg.agent_settings()
        agent_cfg = settings[0] if isinstance(settings, tuple) else settings
        return kinematics.make_agent(agent_cfg, obs.spec[0][0], spec, **losses)
    if cfg.agent == "vqvae":
        from hanoiworld_jax.agents import vqvae

        if any(losses.values()):
            raise ValueError(
                "the vqvae agent has no loss registry: user loss terms are for the hanoiworld "
                "and dreamerv3 agents"
            )
        return vqvae.make_agent(cfg.agent_settings(), spec)
    if cfg.agent == "dreamerv3":
        from hanoiworld_jax.agents import dreamerv3

        agent_cfg, pixel = cfg.agent_settings()
        return dreamerv3.make_agent(agent_cfg, spec, depth=pixel.depth, **losses)
    agent_cfg = cfg.agent_settings()
    from hanoiworld_jax.agents.hanoiworld import make_agent

    return make_agent(agent_cfg, obs.spec[0][0], spec, **losses)
