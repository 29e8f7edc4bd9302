"""RSSM: observe equals a chain of obs_step, resets on is_first, shapes, imagine."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents.config import agent_config
from hanoiworld_jax.nets.rssm import RSSM

E, A = 6, 3


@pytest.fixture(scope="module")
def rssm():
    return RSSM(agent_config("debug").world_model, A)


@pytest.fixture(scope="module")
def params(rssm):
    params = jax.jit(rssm.init, static_argnums=1)(jax.random.PRNGKey(0), E)
    # Non-zero initial vector so that the learned initial state is not trivially zero.
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: (
            jnp.asarray(rng.normal(size=x.shape), jnp.float32)
            if "initial_deter" in jax.tree_util.keystr(path)
            else x
        ),
        params,
    )
    return params


@pytest.fixture(scope="module")
def observe(rssm):
    return jax.jit(rssm.observe)


def _inputs(batch, steps, seed=0):
    rng = np.random.default_rng(seed)
    embed = jnp.asarray(rng.normal(size=(batch, steps, E)), jnp.float32)
    action = jax.nn.one_hot(rng.integers(0, A, (batch, steps)), A)
    is_first = np.zeros((batch, steps), bool)
    is_first[:, 0] = True
    return embed, action, is_first


def test_rssm__observe_equals_obs_step_chain(rssm, params, observe):
    embed, action, is_first = _inputs(2, 5)
    is_first[1, 3] = True  # a reset inside the sequence takes the same path in both
    key = jax.random.PRNGKey(3)
    post_states, post, prior = observe(params, embed, action, jnp.asarray(is_first), key)
    obs_step = jax.jit(rssm.obs_step)
    state = rssm.initial(params, 2)
    prev_action = jnp.zeros((2, A))
    for t, key_t in enumerate(jax.random.split(key, 5)):
        state, post_t, prior_t = obs_step(
            params, state, prev_action, embed[:, t], jnp.asarray(is_first[:, t]), key_t
        )
        prev_action = action[:, t]
        np.testing.assert_allclose(post_states["deter"][:, t], state["deter"], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(post_states["stoch"][:, t], state["stoch"])
        np.testing.assert_allclose(post[:, t], post_t, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(prior[:, t], prior_t, rtol=1e-5, atol=1e-5)


def test_rssm__resets_on_is_first(params, observe):
    embed_a, action_a, is_first = _inputs(2, 5, seed=0)
    embed_b, action_b, _ = _inputs(2, 5, seed=1)
    is_first[:, 2] = True
    # Same data from the reset on, different history before it.
    embed_b = embed_b.at[:, 2:].set(embed_a[:, 2:])
    action_b = action_b.at[:, 2:].set(action_a[:, 2:])
    key = jax.random.PRNGKey(4)
    out_a = observe(params, embed_a, action_a, jnp.asarray(is_first), key)
    out_b = observe(params, embed_b, action_b, jnp.asarray(is_first), key)
    assert not np.allclose(out_a[0]["deter"][:, 1], out_b[0]["deter"][:, 1])
    for x, y in zip(jax.tree.leaves(out_a), jax.tree.leaves(out_b), strict=True):
        np.testing.assert_allclose(x[:, 2:], y[:, 2:], rtol=1e-5, atol=1e-6)


def test_rssm__learned_and_zero_initial_state(rssm, params):
    init = rssm.initial(params, 3)
    chex.assert_shape(init["deter"], (3, rssm.cfg.deter))
    chex.assert_shape(init["stoch"], (3, rssm.cfg.stoch, rssm.cfg.classes))
    np.testing.assert_allclose(init["deter"][0], jnp.tanh(params["params"]["initial_deter"]))
    np.testing.assert_allclose(init["stoch"].sum(-1), 1.0)  # one-hot mode of the prior
    zero = RSSM(dataclasses.replace(rssm.cfg, initial="zero"), A)
    zero_init = zero.initial(jax.jit(zero.init, static_argnums=1)(jax.random.PRNGKey(0), E), 1)
    np.testing.assert_array_equal(zero_init["deter"], 0.0)
    np.testing.assert_array_equal(zero_init["stoch"], 0.0)


def test_rssm__observe_shapes_with_batch_and_time_of_one(rssm, params, observe):
    embed, action, is_first = _inputs(1, 1)
    states, post, prior = observe(
        params, embed, action, jnp.asarray(is_first), jax.random.PRNGKey(0)
    )
    cfg = rssm.cfg
    chex.assert_shape(states["deter"], (1, 1, cfg.deter))
    chex.assert_shape([states["stoch"], post, prior], (1, 1, cfg.stoch, cfg.classes))
    chex.assert_shape(RSSM.features(states), (1, 1, cfg.feat_size))
    np.testing.assert_allclose(jnp.exp(post).sum(-1), 1.0, rtol=1e-5)


def test_rssm__observe_rejects_mismatched_shapes(rssm, params):
    embed, action, is_first = _inputs(2, 4)
    with pytest.raises(ValueError, match="observe wants"):
        rssm.observe(params, embed[:, :3], action, jnp.asarray(is_first), jax.random.PRNGKey(0))


def test_rssm__imagine_shapes_and_policy_records(rssm, params):
    start = rssm.initial(params, 4)

    def policy(feat, key):
        index = jax.random.randint(key, feat.shape[:1], 0, A)
        return jax.nn.one_hot(index, A), index

    states, records = jax.jit(rssm.imagine, static_argnums=(1, 3))(
        params, policy, start, 3, jax.random.PRNGKey(0)
    )
    chex.assert_shape(states["deter"], (4, 4, rssm.cfg.deter))
    chex.assert_shape(records, (3, 4))
    np.testing.assert_array_equal(states["deter"][0], start["deter"])
    np.testing.assert_allclose(states["stoch"].sum(-1), 1.0, rtol=1e-6)
