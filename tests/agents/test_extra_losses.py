"""User loss terms on the RSSM agent: extra and replacement terms, their errors and metrics.

Two train steps are compiled (a plain agent and one with user terms), both at the debug size,
and shared by the tests that compare them; everything else checks build-time errors and needs
no compile. The README's example (experiments/extend_losses.py) runs in a subprocess.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.agents import world_model_agent as wma
from hanoiworld_jax.agents.config import ActionSpec, agent_config
from hanoiworld_jax.agents.hanoiworld import make_agent
from hanoiworld_jax.losses import ActorCriticLossInputs, LossTerm, WorldModelLossInputs
from hanoiworld_jax.losses import world_model as wm_losses

E = 8
SPEC = ActionSpec(True, 5)
KL_SCALE = 0.5
BC_SCALE = 0.1

# One step of the debug agent without user terms, from init_state(PRNGKey(0)) on
# make_batch(cfg, 0) with key PRNGKey(1), computed with the code before the registries took
# user terms (commit 4c343e5). Without user terms the step must still give these numbers.
REFERENCE = {
    "actor/entropy": 1.609437346458435,
    "grad_norm/actor": 7.256320714077447e-06,
    "grad_norm/critic": 1.8401139974594116,
    "grad_norm/world_model": 16.434450149536133,
    "imagine/cont_mean": 0.4275740087032318,
    "imagine/reward_mean": 1.5873662050580606e-05,
    "imagine/weight_mean": 0.40189608931541443,
    "loss/actor": -0.0001781260798452422,
    "loss/continuation": 0.8473655581474304,
    "loss/critic": 1.3801054954528809,
    "loss/decoder": 7.934295654296875,
    "loss/dynamics": 1.1385095119476318,
    "loss/kl": 0.9132897853851318,
    "loss/model": 12.898755073547363,
    "loss/representation": 1.1385095119476318,
    "loss/reward": 3.4339871406555176,
    "loss/slow_critic": 1.3801054954528809,
    "return/mean": 2.2494850782095455e-05,
    "return/scale": 4.951233449901338e-07,
    "value/mean": 9.536745437799254e-07,
    "world_model/post_entropy": 4.972891330718994,
    "world_model/prior_entropy": 5.239437103271484,
}


def make_batch(cfg, seed):
    rng = np.random.default_rng(seed)
    shape = (cfg.batch_size, cfg.seq_len)
    first = np.zeros(shape, bool)
    first[:, 0] = True
    return {
        "embed": jnp.asarray(rng.normal(size=shape + (E,)), jnp.float32),
        "action": jnp.asarray(rng.integers(0, SPEC.size, shape), jnp.int32),
        "reward": jnp.asarray(rng.normal(size=shape), jnp.float32),
        "is_first": jnp.asarray(first),
        "is_last": jnp.zeros(shape, bool),
        "is_terminal": jnp.asarray(rng.random(shape) < 0.1),
    }


def kl_without_free_bits(x: WorldModelLossInputs) -> jax.Array:
    """KL(q || p) per step with no floor: [B, T]; its gradient reaches the RSSM everywhere."""
    return wm_losses.kl_divergence(x.post_log_probs, x.prior_log_probs)


def reward_plus_one(x: WorldModelLossInputs) -> jax.Array:
    """The built-in reward NLL plus 1: the same gradient, a value 1 higher."""
    return wm_losses.reward_loss(x.reward_logits, x.reward, x.bins) + 1.0


def behaviour_cloning(x: ActorCriticLossInputs) -> jax.Array:
    """-log pi(a_t|f_t) of the imagined actions: [N, H]."""
    return -x.log_prob


def _zero(x):
    return jnp.zeros_like(x.cont_logit)


@pytest.fixture(scope="module")
def cfg():
    # The RSSM of the reference numbers (4c343e5) fed the action through the concatenated
    # input layer; what these tests check is that the registries leave a step unchanged.
    debug = agent_config("debug")
    return dataclasses.replace(
        debug, world_model=dataclasses.replace(debug.world_model, action_input="concat")
    )


@pytest.fixture(scope="module")
def steps(cfg):
    """One step of a plain agent and of one with user terms, from the same state."""
    plain = make_agent(cfg, E, SPEC)
    extended = make_agent(
        cfg,
        E,
        SPEC,
        world_model_losses={
            "kl_raw": LossTerm(kl_without_free_bits, KL_SCALE),
            "reward": LossTerm(reward_plus_one, 1.0, replace=True),
        },
        actor_critic_losses={"bc": LossTerm(behaviour_cloning, BC_SCALE)},
    )
    # Same parameter structure: one initial state serves both agents (no second init compile).
    state = wma.init_state(plain, jax.random.PRNGKey(0))
    batch, key = make_batch(cfg, 0), jax.random.PRNGKey(1)
    out = {}
    for name, agent in (("plain", plain), ("extended", extended)):
        new_state, metrics = jax.jit(wma.make_train_step(agent, jit=False))(state, batch, key)
        out[name] = (new_state, jax.device_get(metrics))
    return state, out


def test_train_step__without_user_terms_gives_the_numbers_from_before(steps):
    _, out = steps
    _, metrics = out["plain"]
    # The prior-feature terms (scale 0 by default) are reported and leave the rest unchanged.
    new_metrics = {"finite", "loss/reward_prior", "loss/continuation_prior"}
    assert set(metrics) == set(REFERENCE) | new_metrics
    for name, value in REFERENCE.items():
        np.testing.assert_allclose(metrics[name], value, rtol=1e-5, atol=1e-6, err_msg=name)


def test_world_model_term__is_logged_with_its_value_and_summed_with_its_scale(steps):
    _, out = steps
    _, plain = out["plain"]
    _, ext = out["extended"]
    assert bool(ext["finite"])
    # The unfloored KL term's mean is the raw KL the world model already logs.
    np.testing.assert_allclose(ext["loss/kl_raw"], ext["loss/kl"], rtol=1e-6)
    for name in ("decoder", "continuation", "dynamics", "representation", "kl"):
        np.testing.assert_allclose(ext[f"loss/{name}"], plain[f"loss/{name}"], rtol=1e-6)
    # The replacement took the built-in's place (its value, not both terms).
    np.testing.assert_allclose(ext["loss/reward"], plain["loss/reward"] + 1.0, rtol=1e-6)
    expected_model = plain["loss/model"] + 1.0 + KL_SCALE * ext["loss/kl_raw"]
    np.testing.assert_allclose(ext["loss/model"], expected_model, rtol=1e-6)


def test_world_model_term__changes_only_the_gradients_it_reaches(steps):
    state, out = steps
    plain = out["plain"][0].params["world_model"]
    ext = out["extended"][0].params["world_model"]
    assert out["extended"][1]["grad_norm/world_model"] != out["plain"][1]["grad_norm/world_model"]
    # The KL term's gradient reaches the RSSM: its parameters move differently.
    diff = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ext["rssm"], plain["rssm"])
    assert max(jax.tree.leaves(diff)) > 1e-6
    # It does not reach the heads, and the reward replacement has the built-in's gradient, so
    # the heads take the same update (a second copy of the reward NLL would double it).
    for group in ("reward", "cont", "obs"):
        jax.tree.map(
            lambda a, b, group=group: np.testing.assert_allclose(a, b, atol=1e-7, err_msg=group),
            ext[group],
            plain[group],
        )
    before = state.params["world_model"]["reward"]
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ext["reward"], before)
    assert max(jax.tree.leaves(moved)) > 0.0


def test_actor_critic_term__is_logged_and_drives_the_actor(steps):
    _, out = steps
    _, plain = out["plain"]
    _, ext = out["extended"]
    # The actor starts uniform over 5 actions (zero output layer): -log pi = log 5 exactly.
    np.testing.assert_allclose(ext["loss/bc"], math.log(5.0), rtol=1e-5)
    # Without the term the actor's gradient is tiny (advantages ~0 at init); with it, large.
    assert plain["grad_norm/actor"] < 1e-4
    assert ext["grad_norm/actor"] > 1e3 * plain["grad_norm/actor"]
    assert {"loss/actor", "loss/critic", "loss/slow_critic"} <= set(ext)


def test_user_terms__are_stored_hashable_in_order(cfg):
    term = LossTerm(kl_without_free_bits, 0.5)
    agent = make_agent(cfg, E, SPEC, world_model_losses={"b": term, "a": term})
    assert agent.world_model_losses == (("b", term), ("a", term))
    assert agent.actor_critic_losses == ()
    hash(agent)  # the agent is a static jit argument
    again = dataclasses.replace(agent)
    assert again == agent


def test_name_clash_with_a_builtin__is_an_error_that_says_how_to_replace(cfg):
    with pytest.raises(ValueError, match=r"'reward'.*replace=True"):
        make_agent(cfg, E, SPEC, world_model_losses={"reward": LossTerm(_zero, 1.0)})
    with pytest.raises(ValueError, match=r"actor-critic loss 'critic'.*replace=True"):
        make_agent(cfg, E, SPEC, actor_critic_losses={"critic": LossTerm(behaviour_cloning, 1.0)})
    # dataclasses.replace re-runs the checks.
    agent = make_agent(cfg, E, SPEC)
    with pytest.raises(ValueError, match="'dynamics'"):
        dataclasses.replace(agent, world_model_losses={"dynamics": LossTerm(_zero, 1.0)})


@pytest.mark.parametrize(
    "wm, ac, match",
    [
        ({"actor": LossTerm(_zero, 1.0)}, {}, r"world-model loss 'actor'.*actor-critic"),
        ({"kl": LossTerm(_zero, 1.0)}, {}, r"'kl'.*loss/kl"),
        ({}, {"model": LossTerm(_zero, 1.0)}, r"'model'.*loss/model"),
        ({"aux": LossTerm(_zero, 1.0)}, {"aux": LossTerm(_zero, 1.0)}, r"'aux'.*world-model"),
        ({}, {"decoder": LossTerm(_zero, 1.0)}, r"actor-critic loss 'decoder'"),
    ],
)
def test_name_clash_across_registries__is_an_error(cfg, wm, ac, match):
    # Both registries log into one metrics dict: loss/<name> must be unique across them.
    with pytest.raises(ValueError, match=match):
        make_agent(cfg, E, SPEC, world_model_losses=wm, actor_critic_losses=ac)


def test_replace_without_a_builtin__is_an_error(cfg):
    with pytest.raises(ValueError, match=r"'smooth'.*no built-in"):
        make_agent(cfg, E, SPEC, world_model_losses={"smooth": LossTerm(_zero, 1.0, replace=True)})


def test_missing_scale__is_a_clear_error(cfg):
    with pytest.raises(TypeError, match="scale"):
        LossTerm(_zero)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match=r"LossTerm.scale is required"):
        LossTerm(_zero, None)  # type: ignore[arg-type]
    # A bare function in the mapping has no scale either.
    with pytest.raises(ValueError, match=r"'smooth'.*must be a LossTerm\(fn, scale\)"):
        make_agent(cfg, E, SPEC, world_model_losses={"smooth": _zero})


@pytest.mark.parametrize("scale", [-0.1, float("nan"), float("inf"), "0.1x", True])
def test_invalid_scale__is_a_clear_error(scale):
    with pytest.raises(ValueError, match="LossTerm.scale"):
        LossTerm(_zero, scale)


def test_invalid_term__is_a_clear_error(cfg):
    with pytest.raises(ValueError, match="LossTerm.fn"):
        LossTerm("not a function", 1.0)  # type: ignore[arg-type]

    class Unhashable:
        __hash__ = None

        def __call__(self, x):
            return _zero(x)

    with pytest.raises(ValueError, match="LossTerm.fn must be hashable"):
        LossTerm(Unhashable(), 1.0)
    with pytest.raises(ValueError, match="loss/<name>"):
        make_agent(cfg, E, SPEC, world_model_losses={"a/b": LossTerm(_zero, 1.0)})
    with pytest.raises(ValueError, match="loss/<name>"):
        make_agent(cfg, E, SPEC, world_model_losses={"": LossTerm(_zero, 1.0)})


def test_term_with_the_wrong_shape__fails_when_traced_naming_it(cfg):
    agent = make_agent(
        cfg, E, SPEC, world_model_losses={"scalar": LossTerm(lambda x: jnp.mean(x.feat), 1.0)}
    )
    state = wma.init_state(make_agent(cfg, E, SPEC), jax.random.PRNGKey(0))
    batch, key = make_batch(cfg, 0), jax.random.PRNGKey(1)
    with pytest.raises(ValueError, match=r"world-model loss 'scalar' returned shape \[\]"):
        jax.eval_shape(
            lambda p: wma._world_model_loss(agent, p, batch, key), state.params["world_model"]
        )


EXAMPLE = Path(__file__).resolve().parents[2] / "experiments" / "extend_losses.py"


def _run_example(*args):
    result = subprocess.run(
        [sys.executable, str(EXAMPLE), *args],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


@pytest.mark.slow
def test_extend_losses_example__runs_and_logs_its_term():
    assert "--scale" in _run_example("--help")
    history = json.loads(_run_example("--steps", "2", "--json").strip().splitlines()[-1])
    assert [row["step"] for row in history] == [1, 2]
    for row in history:
        assert row["finite"]
        assert np.isfinite(row["loss/latent_smoothness"]) and row["loss/latent_smoothness"] > 0.0
        assert "loss/model" in row and "loss/decoder" in row
