"""The world model's prior-feature terms (``reward_prior``, ``continuation_prior``).

Known answer: in a synthetic embedding world a "warning" embedding at step t is followed by a
"crash" embedding at t + 1 with reward -1 that ends the episode. The prior p(z_t|h_t) has seen
the warning (through z_{t-1}), so it can foresee the crash; the posterior sees the crash itself.
With the KL terms off (dynamics and representation scale 0), nothing but the prior-feature terms
trains the prior: with them the heads on the prior's features foresee the crash (reward near
-1, continue near 0 at crash steps); without them they do not. That is what the terms are for:
the actor-critic imagines with the prior's features.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.nets import dists
from hanoiworld_jax.nets.rssm import RSSM

E = 8
UPDATES = 300


def warning_world(batch_size: int, seq_len: int, rng: np.random.Generator):
    """A batch of the warning -> crash world and its crash mask [B, T] bool."""
    shape = (batch_size, seq_len)
    embed = rng.normal(scale=0.3, size=shape + (E,)).astype(np.float32)
    warn = rng.random(shape) < 0.15
    warn[:, -1] = False
    crash = np.zeros(shape, bool)
    crash[:, 1:] = warn[:, :-1]
    warn &= ~crash  # a crash step is not also a warning
    crash[:, 1:] = warn[:, :-1]
    first = np.zeros(shape, bool)
    first[:, 0] = True
    first[:, 1:] = crash[:, :-1]  # a new episode after each crash
    embed[warn, 0] += 3.0
    embed[crash, 1] += 3.0
    batch = {
        "embed": jnp.asarray(embed),
        "action": jnp.asarray(rng.integers(0, 5, shape), jnp.int32),
        "reward": jnp.asarray(np.where(crash, -1.0, 0.0), jnp.float32),
        "is_first": jnp.asarray(first),
        "is_last": jnp.asarray(crash),
        "is_terminal": jnp.asarray(crash),
    }
    return batch, crash


def prior_heads(agent, world_model, batch, key):
    """The reward (two-hot mean) and continue probability from the prior's features [B, T]."""
    post_states, _, prior = agent.rssm.observe(
        world_model["rssm"],
        batch["embed"],
        agent.action_vector(batch["action"]),
        batch["is_first"],
        key,
    )
    uniform = jax.random.uniform(jax.random.fold_in(key, 1), prior.shape[:-1])
    feat = RSSM.features({"deter": post_states["deter"], "stoch": RSSM.sample(uniform, prior)})
    reward = dists.twohot_mean(agent.reward_head.apply(world_model["reward"], feat), agent.bins)
    cont = jax.nn.sigmoid(agent.cont_head.apply(world_model["cont"], feat))
    return reward, cont


def train_and_read_the_prior(prior_scale: float):
    """UPDATES train steps of the debug agent (world model lr 3e-3, KL terms off), then the
    prior's mean reward and continue at the crash steps of a held-out batch."""
    cfg = agent_config("debug")
    scales = dataclasses.replace(
        cfg.world_model.scales,
        dynamics=0.0,
        representation=0.0,
        reward_prior=prior_scale,
        continuation_prior=prior_scale,
    )
    cfg = dataclasses.replace(
        cfg, world_model=dataclasses.replace(cfg.world_model, lr=3e-3, scales=scales)
    )
    agent = make_agent(cfg, E, ActionSpec(True, 5))
    step = wma.make_train_step(agent)
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    for i in range(UPDATES):
        batch, _ = warning_world(cfg.batch_size, cfg.seq_len, rng)
        state, _ = step(state, batch, jax.random.PRNGKey(i))
    held_out, crash = warning_world(64, cfg.seq_len, np.random.default_rng(99))
    reward, cont = jax.jit(lambda wm, b, k: prior_heads(agent, wm, b, k))(
        state.params["world_model"], held_out, jax.random.PRNGKey(7)
    )
    reward, cont = np.asarray(reward), np.asarray(cont)
    return {
        "reward_crash": float(reward[crash].mean()),
        "reward_else": float(reward[~crash].mean()),
        "cont_crash": float(cont[crash].mean()),
        "cont_else": float(cont[~crash].mean()),
    }


def test_prior_terms__the_prior_foresees_the_crash_one_step_ahead():
    with_terms = train_and_read_the_prior(1.0)
    assert with_terms["reward_crash"] < -0.7, with_terms
    assert abs(with_terms["reward_else"]) < 0.1, with_terms
    assert with_terms["cont_crash"] < 0.3, with_terms
    assert with_terms["cont_else"] > 0.9, with_terms


def test_prior_terms__without_them_nothing_here_teaches_the_prior():
    """The control that makes the test above mean something: with the terms at 0 (and the KL
    terms off) the prior's features do not tell a crash step."""
    without = train_and_read_the_prior(0.0)
    assert without["reward_crash"] > -0.4, without
    assert without["cont_crash"] > 0.5, without
