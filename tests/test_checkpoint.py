"""Checkpointer: round trip of the whole train state, keep-k, save-every, side record."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.checkpoint import Checkpointer


@pytest.fixture(scope="module")
def agent():
    return make_agent(agent_config("debug"), 8, ActionSpec(True, 5))


def test_checkpointer__round_trip_of_the_whole_train_state(agent, tmp_path):
    state = wma.init_state(agent, jax.random.PRNGKey(0))
    # Make every kind of leaf non-trivial: counters, statistics, optimiser moments.
    state = state.replace(
        step=jnp.asarray(17, jnp.int32),
        return_scale=jnp.asarray(3.5, jnp.float32),
        opt_state=jax.tree.map(
            lambda x: x + 1 if jnp.issubdtype(x.dtype, jnp.floating) else x, state.opt_state
        ),
    )
    target = wma.init_state(agent, jax.random.PRNGKey(1))
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        assert ckpt.restore(target) is None
        assert ckpt.save(17, state, {"env_steps": 1234, "note": "x"})
        ckpt.wait_until_finished()
        restored, record = ckpt.restore(target)
    assert record == {"env_steps": 1234, "note": "x"}
    chex.assert_trees_all_equal_structs(restored, state)
    chex.assert_trees_all_equal(restored, state)
    chex.assert_trees_all_equal_dtypes(restored, state)


def test_checkpointer__keeps_last_k_and_saves_every_n(tmp_path):
    state = {"w": jnp.arange(3.0), "step": jnp.asarray(0, jnp.int32)}
    ckpt = Checkpointer(tmp_path / "ckpt", save_every=2, keep=2)
    saved = [
        ckpt.save(step, {"w": state["w"] + step, "step": jnp.asarray(step, jnp.int32)})
        for step in range(1, 8)
    ]
    ckpt.close()
    assert saved == [False, True, False, True, False, True, False]
    reopened = Checkpointer(tmp_path / "ckpt", save_every=2, keep=2)
    assert reopened.all_steps() == [4, 6]
    latest, record = reopened.restore(state)
    assert record == {}
    assert int(latest["step"]) == 6
    chex.assert_trees_all_close(latest["w"], jnp.arange(3.0) + 6)
    older, _ = reopened.restore(state, step=4)
    assert int(older["step"]) == 4
    assert reopened.save(7, state, force=True)
    reopened.close()


def test_checkpointer__rejects_bad_options(tmp_path):
    with pytest.raises(ValueError, match="keep"):
        Checkpointer(tmp_path, keep=0)
