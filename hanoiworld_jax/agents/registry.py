"""Which module implements an agent's train state, train step and act function.

Every agent module exposes the same four functions, so the training loop is one loop:
``init_state(agent, key)``, ``make_train_step(agent)`` -> jitted ``(state, batch, key) ->
(state, metrics)``, ``make_act_fn(agent)`` -> jitted ``(params, carry, obs, is_first, key,
explore) -> (carry, action)`` and ``initial_carry(agent, n)``.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any


def agent_module(agent: Any) -> ModuleType:
    """The module of ``agent``: :mod:`~hanoiworld_jax.agents.vqvae` for a ``VQAgent``, else
    :mod:`~hanoiworld_jax.agents.world_model_agent` (HanoiWorld, DreamerV3 and the kinematics
    control of :mod:`~hanoiworld_jax.agents.kinematics`: all ``WorldModelAgent``s that differ
    only in their observation model)."""
    from hanoiworld_jax.agents import vqvae, world_model_agent

    return vqvae if isinstance(agent, vqvae.VQAgent) else world_model_agent
