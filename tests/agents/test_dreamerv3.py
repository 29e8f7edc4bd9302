"""The DreamerV3 pixel agent at the debug size: the shared RSSM agent with a CNN obs model.

One train step is compiled per module (compile time dominates on CPU) and shared by the
no-retrace and overfit tests.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.dreamerv3 import (
    PixelConfig,
    PixelObsModel,
    make_agent,
    pixel_config,
)

SPEC = ActionSpec(True, 5)


def make_frames(rng, shape):
    """uint8 [*shape, 64, 64, 3]: a grey road with a bright square that moves along T."""
    frames = np.full(shape + (64, 64, 3), 90, np.uint8)
    rows = rng.integers(8, 48, shape[:-1])
    for index in np.ndindex(*shape):
        row, col = rows[index[:-1]], 4 + 6 * index[-1] % 48
        frames[index + (slice(row, row + 10), slice(col, col + 10))] = (230, 200, 40)
    return frames


def make_batch(cfg, seed):
    rng = np.random.default_rng(seed)
    shape = (cfg.batch_size, cfg.seq_len)
    first = np.zeros(shape, bool)
    first[:, 0] = True
    return {
        "frame": jnp.asarray(make_frames(rng, shape)),
        "action": jnp.asarray(rng.integers(0, SPEC.size, shape), jnp.int32),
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
    return make_agent(cfg, SPEC, depth=pixel_config("debug").depth)


@pytest.fixture(scope="module")
def train_step(agent):
    # Pure step wrapped in a trace counter, then jitted with the state donated: a retrace on a
    # later batch of the same shapes raises.
    pure = wma.make_train_step(agent, jit=False)
    # chex counts traces per wrapped code object, shared by every agent's `step` closure: start
    # this fixture's count from zero so another test module's compile is not counted here.
    chex.clear_trace_counter()
    return jax.jit(chex.assert_max_traces(pure, n=1), donate_argnums=0)


def test_pixel_config__presets_and_validation():
    assert pixel_config("debug").depth == 4
    assert pixel_config("quick").depth == 8
    assert pixel_config("paper").depth == 32
    assert pixel_config("paper").stages == 4
    assert pixel_config("paper").embed_dim == 4 * 4 * 256
    with pytest.raises(ValueError, match="PixelConfig.depth"):
        PixelConfig(depth=0)
    with pytest.raises(ValueError, match="PixelConfig.frame_size"):
        PixelConfig(frame_size=48, min_res=5)
    with pytest.raises(ValueError, match="unknown pixel preset"):
        pixel_config("huge")


def test_make_agent__only_the_obs_model_differs_from_hanoiworld(agent, cfg):
    assert isinstance(agent, wma.WorldModelAgent)
    assert agent.cfg is cfg
    assert isinstance(agent.obs_model, PixelObsModel)
    assert agent.obs_model.obs_key == "frame"
    assert agent.obs_model.embed_dim == 4 * 4 * 8 * 4


def test_decoder_loss__hand_value():
    model = PixelObsModel(PixelConfig(depth=4))
    obs = np.zeros((1, 2, 64, 64, 3), np.uint8)
    obs[0, 0] = 255  # scaled to +0.5 everywhere
    obs[0, 1, 0, 0, 0] = 51  # scaled to 51/255 - 0.5 = -0.3 at one pixel, -0.5 elsewhere
    decoded = np.zeros((1, 2, 64, 64, 3), np.float32)
    decoded[0, 1, 0, 0, 0] = 0.2
    loss = model.decoder_loss(jnp.asarray(decoded), jnp.asarray(obs))
    chex.assert_shape(loss, (1, 2))
    pixels = 64 * 64 * 3
    expected = [pixels * 0.25, (pixels - 1) * 0.25 + 0.5**2]
    np.testing.assert_allclose(loss[0], expected, rtol=1e-5)
    # uint8 and float frames in [0, 255] give the same loss.
    np.testing.assert_allclose(
        model.decoder_loss(jnp.asarray(decoded), jnp.asarray(obs, jnp.float32)), loss, rtol=1e-6
    )


def test_obs_model__encode_decode_shapes_and_rejects_wrong_frames(agent):
    model = agent.obs_model
    feat_dim = agent.cfg.world_model.feat_size
    # Jitted: op-by-op convolutions are slow to dispatch on CPU.
    params = jax.jit(model.init, static_argnums=1)(jax.random.PRNGKey(0), feat_dim)
    frames = jnp.asarray(make_frames(np.random.default_rng(0), (1, 1)))
    embed = jax.jit(model.encode)(params, frames)
    chex.assert_shape(embed, (1, 1, model.embed_dim))
    decoded = jax.jit(model.decode)(params, jnp.zeros((1, 1, feat_dim)))
    chex.assert_shape(decoded, (1, 1, 64, 64, 3))
    with pytest.raises(ValueError, match="frames must be"):
        model.encode(params, jnp.zeros((1, 1, 32, 32, 3), jnp.uint8))


def test_train_step__compiles_once_on_uint8_frames(agent, cfg, train_step):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=0)
    assert batch["frame"].dtype == jnp.uint8
    for i in range(2):
        state, metrics = train_step(state, make_batch(cfg, seed=i), jax.random.PRNGKey(i))
    assert int(state.step) == 2
    assert bool(metrics["finite"])
    for name in ("decoder", "reward", "continuation", "dynamics", "model", "actor", "critic"):
        assert np.isfinite(float(metrics[f"loss/{name}"])), name
    assert float(metrics["grad_norm/world_model"]) > 0.0


def test_train_step__world_model_loss_falls_on_a_fixed_batch(agent, cfg, train_step):
    batch = make_batch(cfg, seed=11)
    state = wma.init_state(agent, jax.random.PRNGKey(2))
    enc0 = state.params["world_model"]["obs"]["encoder"]["params"]["conv0"]["kernel"].copy()
    model, decoder = [], []
    for i in range(50):
        state, metrics = train_step(state, batch, jax.random.PRNGKey(100 + i))
        model.append(float(metrics["loss/model"]))
        decoder.append(float(metrics["loss/decoder"]))
    for name, losses in (("model", model), ("decoder", decoder)):
        first, last = np.mean(losses[:5]), np.mean(losses[-5:])
        assert last < 0.9 * first, (name, first, last)
    # The CNN encoder trains end to end with the world model.
    enc = state.params["world_model"]["obs"]["encoder"]["params"]["conv0"]["kernel"]
    assert not np.allclose(enc, enc0)


def test_actor_critic__no_gradient_into_the_cnn_encoder(agent, cfg):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=0)

    def actor_critic_losses(world_model):
        # The encoder runs inside the differentiated function, so any gradient the actor or
        # critic sent through the start states would reach the CNN's parameters.
        embed = agent.obs_model.encode(world_model["obs"], batch["frame"])
        posts, _, _ = agent.rssm.observe(
            world_model["rssm"],
            embed,
            agent.action_vector(batch["action"]),
            batch["is_first"],
            jax.random.PRNGKey(0),
        )
        *_, metrics = wma._actor_critic_update(
            agent, state, world_model, posts, batch["is_terminal"], jax.random.PRNGKey(1)
        )
        return metrics["loss/actor"] + metrics["loss/critic"] + metrics["loss/slow_critic"]

    grads = jax.jit(jax.grad(actor_critic_losses))(state.params["world_model"])
    assert jax.tree.leaves(grads["obs"]["encoder"])
    for leaf in jax.tree.leaves(grads):
        np.testing.assert_array_equal(leaf, 0.0)


def test_act_fn__returns_actions_for_frames(agent):
    act = wma.make_act_fn(agent)
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    carry = wma.initial_carry(agent, 3)
    frames = jnp.asarray(make_frames(np.random.default_rng(1), (3, 1))[:, 0])
    chex.assert_shape(frames, (3, 64, 64, 3))
    first = jnp.ones(3, bool)
    carry, action = act(state.params, carry, frames, first, jax.random.PRNGKey(0), explore=True)
    chex.assert_shape(action, (3,))
    assert action.dtype == jnp.int32
    assert np.all((np.asarray(action) >= 0) & (np.asarray(action) < SPEC.size))
    _, greedy = act(state.params, carry, frames, ~first, jax.random.PRNGKey(1), explore=False)
    chex.assert_shape(greedy, (3,))
