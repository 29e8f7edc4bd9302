"""The HanoiWorld agent's train step and act function at the debug size.

One train step is compiled per module (compile time dominates on CPU) and shared by the
no-retrace, determinism, overfit and metric tests.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent

E = 8
WORLD_MODEL_METRICS = (
    "continuation",
    "dynamics",
    "kl",
    "model",
    "representation",
    "reward",
    "decoder",
)


def make_batch(cfg, seed, spec=ActionSpec(True, 5), lead=()):
    rng = np.random.default_rng(seed)
    shape = lead + (cfg.batch_size, cfg.seq_len)
    first = np.zeros(shape, bool)
    first[..., 0] = True
    if spec.discrete:
        action = jnp.asarray(rng.integers(0, spec.size, shape), jnp.int32)
    else:
        action = jnp.asarray(rng.uniform(-1, 1, shape + (spec.size,)), jnp.float32)
    return {
        "embed": jnp.asarray(rng.normal(size=shape + (E,)), jnp.float32),
        "action": action,
        "reward": jnp.asarray(rng.normal(size=shape), jnp.float32),
        "is_first": jnp.asarray(first),
        "is_last": jnp.zeros(shape, bool),
        "is_terminal": jnp.asarray(rng.random(shape) < 0.1),
    }


@pytest.fixture(scope="module")
def cfg():
    return agent_config("debug")


@pytest.fixture(scope="module")
def agent(cfg):
    return make_agent(cfg, E, ActionSpec(True, 5))


@pytest.fixture(scope="module")
def train_step(agent):
    # The pure step wrapped in a trace counter, then jitted with the state donated: any
    # retrace on a later batch (same shapes) raises.
    pure = wma.make_train_step(agent, jit=False)
    # chex counts traces per wrapped code object, shared by every agent's `step` closure: start
    # this fixture's count from zero so another test module's compile is not counted here.
    chex.clear_trace_counter()
    return jax.jit(chex.assert_max_traces(pure, n=1), donate_argnums=0)


def test_train_step__compiles_once_and_reports_finite_metrics(agent, cfg, train_step):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    for i in range(3):
        state, metrics = train_step(state, make_batch(cfg, seed=i), jax.random.PRNGKey(i))
    assert int(state.step) == 3
    assert bool(metrics["finite"])
    for name in WORLD_MODEL_METRICS + ("actor", "critic", "slow_critic"):
        assert np.isfinite(float(metrics[f"loss/{name}"])), name
    for name in ("world_model", "actor", "critic"):
        assert float(metrics[f"grad_norm/{name}"]) > 0.0, name


def test_train_step__deterministic_given_key(agent, cfg, train_step):
    batch = make_batch(cfg, seed=7)
    outs = []
    for _ in range(2):
        state = wma.init_state(agent, jax.random.PRNGKey(1))
        outs.append(train_step(state, batch, jax.random.PRNGKey(5)))
    chex.assert_trees_all_equal(outs[0], outs[1])
    state = wma.init_state(agent, jax.random.PRNGKey(1))
    other_state, _ = train_step(state, batch, jax.random.PRNGKey(6))
    assert not np.allclose(
        other_state.params["actor"]["params"]["mlp"]["out"]["kernel"],
        outs[0][0].params["actor"]["params"]["mlp"]["out"]["kernel"],
    )


def test_train_step__world_model_loss_falls_on_a_fixed_batch(agent, cfg, train_step):
    batch = make_batch(cfg, seed=11)
    state = wma.init_state(agent, jax.random.PRNGKey(2))
    losses = []
    for i in range(50):
        state, metrics = train_step(state, batch, jax.random.PRNGKey(100 + i))
        losses.append(float(metrics["loss/model"]))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.9 * first, (first, last)


def test_train_step__non_finite_input_clears_the_finite_flag(agent, cfg, train_step):
    batch = make_batch(cfg, seed=3)
    batch["reward"] = batch["reward"].at[0, 1].set(jnp.nan)
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    _, metrics = train_step(state, batch, jax.random.PRNGKey(0))
    assert not bool(metrics["finite"])


def test_train_step__rejects_batch_without_embed(agent, cfg):
    batch = make_batch(cfg, seed=0)
    del batch["embed"]
    step = wma.make_train_step(agent, jit=False)
    with pytest.raises(ValueError, match="missing keys"):
        step(wma.init_state(agent, jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(0))


def test_actor_critic__no_gradient_into_world_model(agent, cfg):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=0)
    embed = agent.obs_model.encode(None, batch["embed"])
    posts, _, _ = agent.rssm.observe(
        state.params["world_model"]["rssm"],
        embed,
        agent.action_vector(batch["action"]),
        batch["is_first"],
        jax.random.PRNGKey(0),
    )

    def actor_critic_losses(world_model, posts):
        *_, metrics = wma._actor_critic_update(
            agent, state, world_model, posts, batch["is_terminal"], jax.random.PRNGKey(1)
        )
        return metrics["loss/actor"] + metrics["loss/critic"] + metrics["loss/slow_critic"]

    grads = jax.jit(jax.grad(actor_critic_losses, argnums=(0, 1)))(
        state.params["world_model"], posts
    )
    for leaf in jax.tree.leaves(grads):
        np.testing.assert_array_equal(leaf, 0.0)


def test_train_step__continuous_actions_with_two_updates_per_call(cfg):
    spec = ActionSpec(False, 2)
    agent = make_agent(cfg, E, spec)
    step = wma.make_train_step(agent, updates_per_call=2)
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    state, metrics = step(
        state, make_batch(cfg, seed=0, spec=spec, lead=(2,)), jax.random.PRNGKey(1)
    )
    assert int(state.step) == 2
    assert bool(metrics["finite"])
    assert metrics["loss/actor"].shape == ()
    # Continuous entropy of a std in [0.1, 1] per dimension is below that of std 1.
    assert float(metrics["actor/entropy"]) <= 2 * 0.5 * np.log(2 * np.pi * np.e) + 1e-5


def test_act_fn__shapes_reset_and_greedy_determinism(agent):
    act = wma.make_act_fn(agent)
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    carry = wma.initial_carry(agent, 3)
    embed = jnp.asarray(np.random.default_rng(0).normal(size=(3, E)), jnp.float32)
    first = jnp.ones(3, bool)
    carry1, action = act(state.params, carry, embed, first, jax.random.PRNGKey(0), explore=True)
    chex.assert_shape(action, (3,))
    assert action.dtype == jnp.int32
    assert np.all((np.asarray(action) >= 0) & (np.asarray(action) < 5))
    chex.assert_shape(carry1["prev_action"], (3, 5))
    # is_first resets: any carry gives the same result as the initial one.
    scrambled = jax.tree.map(lambda x: x + 1.0, carry1)
    carry2, _ = act(state.params, scrambled, embed, first, jax.random.PRNGKey(0), explore=True)
    chex.assert_trees_all_close(carry1, carry2)
    _, greedy_a = act(state.params, carry1, embed, ~first, jax.random.PRNGKey(1), explore=False)
    _, greedy_b = act(state.params, carry1, embed, ~first, jax.random.PRNGKey(2), explore=False)
    np.testing.assert_array_equal(greedy_a, greedy_b)


def test_strided_starts__every_kth_step_from_the_offset():
    x = jnp.arange(2 * 8).reshape(2, 8)
    flags = x % 2 == 0
    picked, picked_flags = jax.jit(wma.strided_starts, static_argnums=1)((x, flags), 3, 2)
    np.testing.assert_array_equal(picked, [[2, 5], [10, 13]])
    np.testing.assert_array_equal(picked_flags, [[True, False], [True, False]])
    np.testing.assert_array_equal(wma.strided_starts(x, 3, 0), [[0, 3], [8, 11]])
    np.testing.assert_array_equal(wma.strided_starts(x, 1, 0), x)


def test_actor_critic__start_stride_imagines_from_every_kth_posterior(cfg):
    # The strided update is the stride-1 update on the posteriors at the drawn offset: the
    # stride is wired in where the starts are formed, and nothing else changes.
    strided_cfg = dataclasses.replace(
        cfg, actor_critic=dataclasses.replace(cfg.actor_critic, start_stride=2)
    )
    agent, strided = (
        make_agent(cfg, E, ActionSpec(True, 5)),
        make_agent(strided_cfg, E, ActionSpec(True, 5)),
    )
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=3)
    posts, _, _ = agent.rssm.observe(
        state.params["world_model"]["rssm"],
        agent.obs_model.encode(None, batch["embed"]),
        agent.action_vector(batch["action"]),
        batch["is_first"],
        jax.random.PRNGKey(0),
    )
    key = jax.random.PRNGKey(7)
    *_, got = wma._actor_critic_update(
        strided, state, state.params["world_model"], posts, batch["is_terminal"], key
    )
    key_ac, key_offset = jax.random.split(key)
    offset = jax.random.randint(key_offset, (), 0, 2)
    sub_posts, sub_terminal = wma.strided_starts((posts, batch["is_terminal"]), 2, offset)
    assert sub_terminal.shape == (cfg.batch_size, cfg.seq_len // 2)
    *_, want = wma._actor_critic_update(
        agent, state, state.params["world_model"], sub_posts, sub_terminal, key_ac
    )
    *_, full = wma._actor_critic_update(
        agent, state, state.params["world_model"], posts, batch["is_terminal"], key
    )
    for name in ("loss/actor", "loss/critic", "actor/entropy"):
        np.testing.assert_allclose(got[name], want[name], rtol=1e-5, atol=1e-6, err_msg=name)
    assert not np.isclose(float(got["loss/critic"]), float(full["loss/critic"]))


def test_cont_reads_stoch__the_continue_head_ignores_h(cfg):
    """``WorldModelConfig.cont_reads = "stoch"``: the continue logit is a function of z alone
    (changing h leaves it, changing z moves it); the default reads both."""
    rng = np.random.default_rng(0)
    wm = cfg.world_model
    feat = jnp.asarray(rng.normal(size=(3, wm.feat_size)), jnp.float32)
    other_h = feat.at[:, : wm.deter].set(rng.normal(size=(3, wm.deter)))
    other_z = feat.at[:, wm.deter :].set(rng.normal(size=(3, wm.stoch_size)))
    for reads, h_matters in (("stoch", False), ("feat", True)):
        config = dataclasses.replace(cfg, world_model=dataclasses.replace(wm, cont_reads=reads))
        agent = make_agent(config, E, ActionSpec(True, 5))
        params = wma.init_state(agent, jax.random.PRNGKey(0)).params["world_model"]["cont"]
        logit = agent.cont_head.apply(params, feat)
        assert not np.allclose(agent.cont_head.apply(params, other_z), logit), reads
        moved = not np.allclose(agent.cont_head.apply(params, other_h), logit)
        assert moved == h_matters, reads
    with pytest.raises(ValueError, match="cont_reads"):
        dataclasses.replace(wm, cont_reads="deter")
