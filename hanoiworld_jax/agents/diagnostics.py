"""What the world model predicts on replayed data, for the run report (device world).

:func:`make_reward_predictor` gives the RSSM agents' reward head and continue head on the
posterior states of replayed sequences: the report plots them against the observed rewards
(the reward head's calibration). The VQ-VAE agent has no such function here (its reward head
reads the ConvLSTM state; the report says "n/a").
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax

from hanoiworld_jax.agents.world_model_agent import WorldModelAgent
from hanoiworld_jax.nets import dists
from hanoiworld_jax.nets.rssm import RSSM

Array = jax.Array


def make_reward_predictor(agent: Any) -> Callable[..., dict[str, Array]] | None:
    """A jitted ``(params, batch, key) -> {"reward": [B, T], "cont": [B, T]}``: the reward
    head's mean and the continue probability at the posterior state of each replayed step
    (index t: the prediction of r_t, c_t for the step that observed o_t), or None for an agent
    that is not an RSSM agent."""
    if not isinstance(agent, WorldModelAgent):
        return None
    return functools.partial(_predict, agent)


@functools.partial(jax.jit, static_argnums=0)
def _predict(
    agent: WorldModelAgent, params: Any, batch: dict[str, Array], key: Array
) -> dict[str, Array]:
    world_model = params["world_model"]
    embed = agent.obs_model.encode(world_model["obs"], batch[agent.obs_model.obs_key])
    post_states, _, _ = agent.rssm.observe(
        world_model["rssm"],
        embed,
        agent.action_vector(batch["action"]),
        batch["is_first"],
        key,
    )
    feat = RSSM.features(post_states)
    reward = dists.twohot_mean(agent.reward_head.apply(world_model["reward"], feat), agent.bins)
    cont = jax.nn.sigmoid(agent.cont_head.apply(world_model["cont"], feat))
    return {"reward": reward, "cont": cont}


__all__ = ["make_reward_predictor"]
