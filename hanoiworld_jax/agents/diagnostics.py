"""What the world model predicts on replayed data, for the run report (device world).

:func:`make_reward_predictor` gives the RSSM agents' reward head and continue head on the
posterior states of replayed sequences: the report plots them against the observed rewards
(the reward head's calibration). It also gives how much the world model's one-step prediction
of the next observation depends on the action (its error under the replayed action and under
another one). The VQ-VAE agent has no such function here (its reward head reads the ConvLSTM
state; the report says "n/a").
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from hanoiworld_jax.agents.world_model_agent import WorldModelAgent
from hanoiworld_jax.nets import dists
from hanoiworld_jax.nets.rssm import RSSM

Array = jax.Array


def make_reward_predictor(agent: Any) -> Callable[..., dict[str, Array]] | None:
    """A jitted ``(params, batch, key) -> dict`` of [B, T] arrays, or None for an agent that
    is not an RSSM agent:

    - ``reward``, ``cont``: the reward head's mean and the continue probability at the
      posterior state of each replayed step (index t: the prediction of r_t, c_t for the step
      that observed o_t);
    - ``pred_replayed``, ``pred_other``: the decoder's loss on o_t predicted one step ahead by
      the prior: h'_t the GRU step from the posterior state at t-1 under the replayed a_{t-1}
      or under another action (discrete: the next index, ``(a + 1) mod A``; continuous:
      ``-a``), z'_t the mode of p(z | h'_t). Their gap is what the world model's prediction
      of the next observation owes to the action (through h and z alike): a model that
      ignores the action predicts as well under the wrong one, and imagination then holds no
      consequence of the actor's choice. 0 at t = 0 and where ``is_first`` (no previous
      step); ``valid`` marks the other steps."""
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
    pred_replayed, pred_other, valid = _one_step_error_by_action(
        agent, world_model, post_states, batch
    )
    return {
        "reward": reward,
        "cont": cont,
        "pred_replayed": pred_replayed,
        "pred_other": pred_other,
        "valid": valid,
    }


def _other_action(agent: WorldModelAgent, action: Array) -> Array:
    """Another action than the replayed one, as a vector: the next index, or the negation."""
    if agent.action_spec.discrete:
        return agent.action_vector((action + 1) % agent.action_spec.size)
    return -agent.action_vector(action)


def _one_step_error_by_action(
    agent: WorldModelAgent,
    world_model: Any,
    post_states: dict[str, Array],
    batch: dict[str, Array],
) -> tuple[Array, Array, Array]:
    """[B, T] one-step prior prediction error of o_t under the replayed / another action, and
    the [B, T] mask of steps that have a previous step."""
    obs = batch[agent.obs_model.obs_key][:, 1:]
    batch_size, steps = obs.shape[:2]
    # The states at t-1 as N = B * (T-1) rows for img_step.
    prev_states = jax.tree.map(lambda x: x[:, :-1].reshape((-1,) + x.shape[2:]), post_states)
    key = jax.random.PRNGKey(0)  # img_step's sampled z is not used: the prior's mode is

    def error(action: Array) -> Array:
        flat = action.reshape((-1,) + action.shape[2:])
        state, prior = agent.rssm.img_step(world_model["rssm"], prev_states, flat, key)
        mode = jax.nn.one_hot(jnp.argmax(prior, -1), prior.shape[-1], dtype=jnp.float32)
        feat = RSSM.features({"deter": state["deter"], "stoch": mode})
        feat = feat.reshape((batch_size, steps) + feat.shape[1:])
        decoded = agent.obs_model.decode(world_model["obs"], feat)
        return agent.obs_model.decoder_loss(decoded, obs)

    prev = batch["action"][:, :-1]
    valid = ~jnp.asarray(batch["is_first"][:, 1:], bool)
    pad = jnp.zeros_like(valid[:, :1], jnp.float32)
    out = [
        jnp.concatenate([pad, jnp.where(valid, error(a), 0.0)], axis=1)
        for a in (agent.action_vector(prev), _other_action(agent, prev))
    ]
    return out[0], out[1], jnp.concatenate([pad.astype(bool), valid], axis=1)


__all__ = ["make_reward_predictor"]
