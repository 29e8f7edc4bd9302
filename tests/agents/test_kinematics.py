"""The kinematics control at the debug size: the shared RSSM agent with a vector obs model.

The train step and act function on vectors run in the end-to-end debug run
(tests/test_training_kinematics.py), which compiles them once.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.kinematics import VectorObsModel, make_agent
from hanoiworld_jax.agents.registry import agent_module
from hanoiworld_jax.nets.layers import NormedDense

SPEC = ActionSpec(True, 5)
D = 42  # KINEMATICS_DIM of the driving tasks


def make_batch(cfg, seed):
    rng = np.random.default_rng(seed)
    shape = (cfg.batch_size, cfg.seq_len)
    first = np.zeros(shape, bool)
    first[:, 0] = True
    return {
        "vector": jnp.asarray(rng.uniform(-1, 1, shape + (D,)), jnp.float32),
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
    return make_agent(cfg, D, SPEC)


def test_make_agent__a_world_model_agent_with_the_vector_obs_model(agent, cfg):
    assert isinstance(agent, wma.WorldModelAgent) and agent.cfg is cfg
    assert agent_module(agent) is wma
    model = agent.obs_model
    assert isinstance(model, VectorObsModel)
    assert (model.obs_key, model.obs_dim, model.embed_dim) == ("vector", D, cfg.world_model.units)
    with pytest.raises(ValueError, match="obs_dim"):
        VectorObsModel(obs_dim=0, units=8, layers=1)


def test_obs_model__encode_decode_shapes_and_rejects_a_wrong_width(agent):
    model = agent.obs_model
    feat_dim = agent.cfg.world_model.feat_size
    params = model.init(jax.random.PRNGKey(0), feat_dim)
    # B=1 and T=1 as well as [B, T].
    for lead in ((1, 1), (2, 3)):
        embed = model.encode(params, jnp.zeros(lead + (D,)))
        chex.assert_shape(embed, lead + (model.embed_dim,))
        chex.assert_shape(model.decode(params, jnp.zeros(lead + (feat_dim,))), lead + (D,))
    with pytest.raises(ValueError, match=r"state vectors must be \[\.\.\., 42\]"):
        model.encode(params, jnp.zeros((1, 1, D + 1)))


def test_decoder_loss__symlog_squared_error_summed_over_features():
    model = VectorObsModel(obs_dim=3, units=4, layers=1)
    obs = jnp.asarray([[[0.0, np.e - 1.0, -(np.e**2 - 1.0)], [1.0, 0.0, 0.0]]])  # [1, 2, 3]
    # symlog(obs[0, 0]) = [0, 1, -2]; a prediction of [0.5, 1, 0] misses by 0.5 and 2.
    decoded = jnp.asarray([[[0.5, 1.0, 0.0], [0.0, 0.0, 0.0]]])
    loss = model.decoder_loss(decoded, obs)
    chex.assert_shape(loss, (1, 2))
    np.testing.assert_allclose(loss[0], [0.5**2 + 2.0**2, np.log(2.0) ** 2], rtol=1e-6)


def test_encoder__reads_symlog_and_the_world_model_loss_reaches_it(agent, cfg):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    batch = make_batch(cfg, seed=0)
    model, params = agent.obs_model, state.params["world_model"]["obs"]
    # symlog inside: the encoder (one block at the debug size) is its block on symlog(x).
    assert agent.cfg.world_model.layers == 1
    x = jnp.asarray(np.random.default_rng(5).normal(0, 30, (2, D)), jnp.float32)
    block = {"params": params["encoder"]["params"]["hidden0"]}
    np.testing.assert_allclose(
        model.encode(params, x),
        NormedDense(model.units).apply(block, jnp.sign(x) * jnp.log1p(jnp.abs(x))),
        rtol=1e-5,
        atol=1e-6,
    )

    def loss(world_model):
        total, _ = wma._world_model_loss(agent, world_model, batch, jax.random.PRNGKey(1))
        return total

    grads = jax.jit(jax.grad(loss))(state.params["world_model"])
    encoder_norm = optax_norm(grads["obs"]["encoder"])
    decoder_norm = optax_norm(grads["obs"]["decoder"])
    assert encoder_norm > 0.0 and decoder_norm > 0.0


def optax_norm(tree) -> float:
    return float(jnp.sqrt(sum(jnp.sum(leaf**2) for leaf in jax.tree.leaves(tree))))
