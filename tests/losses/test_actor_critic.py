"""Hand values of lambda_return and the actor-critic losses."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax import losses
from hanoiworld_jax.losses import actor_critic as ac
from hanoiworld_jax.nets import dists


def test_lambda_return__hand_computed_three_steps():
    reward = jnp.array([[1.0, 2.0, 3.0]])
    cont = jnp.array([[1.0, 0.5, 1.0]])
    value = jnp.array([[10.0, 4.0, 6.0, 8.0]])
    g, lam = 0.9, 0.5
    # Backwards by hand: G_3 = V_3 = 8.
    g2 = 3.0 + g * 1.0 * ((1 - lam) * 8.0 + lam * 8.0)  # 10.2
    g1 = 2.0 + g * 0.5 * ((1 - lam) * 6.0 + lam * g2)  # 2 + 0.45 * 8.1 = 5.645
    g0 = 1.0 + g * 1.0 * ((1 - lam) * 4.0 + lam * g1)  # 1 + 0.9 * 4.8225 = 5.34025
    out = losses.lambda_return(reward, cont, value, discount=g, lam=lam)
    np.testing.assert_allclose(out, [[g0, g1, g2]], rtol=1e-6)
    np.testing.assert_allclose(out, [[5.34025, 5.645, 10.2]], rtol=1e-6)


def test_lambda_return__lambda_limits_are_td0_and_monte_carlo():
    rng = np.random.default_rng(0)
    reward = jnp.asarray(rng.normal(size=(2, 4)), jnp.float32)
    cont = jnp.asarray(rng.random((2, 4)), jnp.float32)
    value = jnp.asarray(rng.normal(size=(2, 5)), jnp.float32)
    td0 = losses.lambda_return(reward, cont, value, discount=0.99, lam=0.0)
    np.testing.assert_allclose(td0, reward + 0.99 * cont * value[:, 1:], rtol=1e-5)
    mc = losses.lambda_return(reward, cont, value, discount=0.99, lam=1.0)
    expected = np.array(value[:, -1])
    for t in reversed(range(4)):
        expected = np.array(reward[:, t]) + 0.99 * np.array(cont[:, t]) * expected
    np.testing.assert_allclose(mc[:, 0], expected, rtol=1e-5)


def test_lambda_return__rejects_value_without_bootstrap():
    with pytest.raises(ValueError, match="one more step"):
        losses.lambda_return(
            jnp.zeros((1, 3)), jnp.zeros((1, 3)), jnp.zeros((1, 3)), discount=0.9, lam=0.9
        )


def test_update_return_scale__ema_of_percentile_range():
    returns = jnp.arange(101.0).reshape(1, 101)  # 5th percentile 5, 95th 95
    out = ac.update_return_scale(jnp.array(10.0), returns, rate=0.1, low=5.0, high=95.0)
    np.testing.assert_allclose(out, 0.9 * 10.0 + 0.1 * 90.0, rtol=1e-6)


def test_actor_loss__hand_value_scale_floor_and_weight():
    log_prob = jnp.array([[-1.0, -2.0]])
    entropy = jnp.array([[0.5, 0.5]])
    returns = jnp.array([[3.0, 1.0]])
    value = jnp.array([[1.0, 2.0]])
    weight = jnp.array([[1.0, 0.5]])
    # Scale 0.5 is floored at 1: advantages (2, -1).
    out = ac.actor_loss(log_prob, entropy, returns, value, jnp.array(0.5), weight, entropy_coef=0.1)
    np.testing.assert_allclose(out, [[-(-2.0 + 0.05), 0.5 * -(2.0 + 0.05)]], rtol=1e-6)
    # Scale 4 divides the advantages.
    out = ac.actor_loss(log_prob, entropy, returns, value, jnp.array(4.0), weight, entropy_coef=0.0)
    np.testing.assert_allclose(out, [[0.5, 0.5 * -0.5]], rtol=1e-6)  # A = (0.5, -0.25)


def test_actor_loss__gradient_only_through_log_prob_and_entropy():
    args = (
        jnp.array([[-1.0]]),
        jnp.array([[0.3]]),
        jnp.array([[3.0]]),
        jnp.array([[1.0]]),
        jnp.array(1.0),
        jnp.array([[1.0]]),
    )
    grads = jax.grad(lambda *a: ac.actor_loss(*a, entropy_coef=0.1).sum(), argnums=range(6))(*args)
    np.testing.assert_allclose(grads[0], [[-2.0]])  # -A
    np.testing.assert_allclose(grads[1], [[-0.1]])  # -beta
    for g in grads[2:]:
        np.testing.assert_array_equal(g, 0.0)


def test_critic_losses__are_weighted_twohot_nll():
    bins = dists.symlog_bins(5, limit=2.0)
    logits = jnp.array([[[0.0, 1.0, 0.0, 0.0, 0.0]]])
    target = dists.symexp(jnp.array([[1.0]]))
    log_p1 = 1.0 - jnp.log(4.0 + jnp.e)
    np.testing.assert_allclose(
        ac.critic_loss(logits, target, jnp.array([[0.5]]), bins),
        [[-0.5 * 0.0 - 0.5 * (0.0 - jnp.log(4.0 + jnp.e))]],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        ac.slow_critic_loss(logits, dists.symexp(jnp.array([[-1.0]])), jnp.array([[1.0]]), bins),
        [[-log_p1]],
        rtol=1e-6,
    )


def test_actor_critic_loss__registry_matches_scales_and_sums():
    bins = dists.symlog_bins(5, limit=2.0)
    registry = ac.make_actor_critic_losses(bins=bins, entropy_coef=0.0)
    assert set(registry) == {f.name for f in dataclasses.fields(ac.ActorCriticLossScales)}
    inputs = {
        "log_prob": jnp.array([[-1.0]]),
        "entropy": jnp.array([[0.0]]),
        "returns": jnp.array([[2.0]]),
        "value": jnp.array([[0.0]]),
        "slow_value": jnp.array([[0.0]]),
        "weight": jnp.array([[1.0]]),
        "critic_logits": jnp.zeros((1, 1, 5)),
        "return_scale": jnp.array(0.0),
    }
    scales = ac.ActorCriticLossScales(actor=2.0, critic=0.0, slow_critic=1.0)
    total, metrics = ac.actor_critic_loss(registry, scales, inputs)
    np.testing.assert_allclose(metrics["loss/actor"], 2.0, rtol=1e-6)
    np.testing.assert_allclose(metrics["loss/slow_critic"], np.log(5.0), rtol=1e-6)
    np.testing.assert_allclose(total, 4.0 + np.log(5.0), rtol=1e-6)
    with pytest.raises(ValueError, match="do not match"):
        ac.actor_critic_loss({"actor": registry["actor"]}, scales, inputs)


def test_actor_critic_loss_scales__rejects_negative():
    with pytest.raises(ValueError, match="critic"):
        ac.ActorCriticLossScales(critic=-1.0)
