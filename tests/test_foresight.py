"""experiments/foresight.py: the heads rolled k prior steps ahead, against a hand-built loop."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.agents.world_model_agent import init_state
from hanoiworld_jax.nets.rssm import RSSM
from hanoiworld_jax.training.imagine import _heads, _mode_step, _posterior_features

E, T = 8, 7


def _load():
    path = Path(__file__).parents[1] / "experiments" / "foresight.py"
    spec = importlib.util.spec_from_file_location("foresight", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def setup():
    agent = make_agent(agent_config("debug"), E, ActionSpec(True, 5))
    world_model = init_state(agent, jax.random.PRNGKey(0)).params["world_model"]
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(1, T, E)), jnp.float32)
    action = rng.integers(0, 5, T).astype(np.int32)
    states, feat = _posterior_features(
        agent, world_model, obs, jnp.asarray(action)[None], jax.random.PRNGKey(1)
    )
    return agent, world_model, states, feat, action


def test_rolled_heads__k_steps_of_the_prior_under_the_real_actions(setup):
    agent, world_model, states, feat, action = setup
    foresight = _load()
    cont0, reward0 = foresight.rolled_heads(agent, world_model, states, action, 0)
    reward, cont = _heads(agent, world_model, feat[0])
    np.testing.assert_allclose(cont0, cont, rtol=1e-6)
    np.testing.assert_allclose(reward0, reward, rtol=1e-6)
    k = 2
    cont_k, reward_k = foresight.rolled_heads(agent, world_model, states, action, k)
    assert cont_k.shape == reward_k.shape == (T - k,)
    for t in range(k, T):  # step t from the posterior at t - k, by hand
        state = jax.tree.map(lambda x, t=t: x[:, t - k], states)
        for j in range(t - k, t):
            state = _mode_step(agent, world_model, state, agent.action_vector(action[j : j + 1]))
        want_reward, want_cont = _heads(agent, world_model, RSSM.features(state))
        np.testing.assert_allclose(cont_k[t - k], want_cont[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(reward_k[t - k], want_reward[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="k must be in"):
        foresight.rolled_heads(agent, world_model, states, action, T)
