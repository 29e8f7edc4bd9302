"""PPO losses: GAE and the clipped objective by hand."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.losses import ppo


def test_gae__hand_values_with_termination():
    reward = jnp.asarray([[1.0], [2.0]])
    cont = jnp.asarray([[1.0], [0.0]])  # the episode ends after the second step
    value = jnp.asarray([[0.5], [1.0]])
    adv, ret = ppo.gae(reward, cont, value, jnp.asarray([3.0]), discount=0.9, lam=0.5)
    # delta_1 = 2 + 0.9*0*3 - 1 = 1; delta_0 = 1 + 0.9*1*1 - 0.5 = 1.4; A_0 = 1.4 + 0.45*1
    np.testing.assert_allclose(adv[:, 0], [1.85, 1.0], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [2.35, 2.0], rtol=1e-6)


def test_gae__lambda_one_is_discounted_return_minus_value():
    reward = jnp.asarray([[1.0], [1.0], [1.0]])
    cont = jnp.ones((3, 1))
    value = jnp.asarray([[0.2], [0.4], [0.6]])
    _, ret = ppo.gae(reward, cont, value, jnp.asarray([10.0]), discount=0.5, lam=1.0)
    np.testing.assert_allclose(ret[0, 0], 1 + 0.5 + 0.25 + 0.125 * 10, rtol=1e-6)


def test_normalize_advantages__weighted():
    adv = jnp.asarray([1.0, 3.0, 100.0])
    out = ppo.normalize_advantages(adv, jnp.asarray([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(out[:2], [-1.0, 1.0], rtol=1e-5)


def test_ppo_loss__clipping_entropy_and_value_by_hand():
    cfg = ppo.PPOLossConfig(clip=0.1, value_coef=0.5, entropy_coef=0.01)
    logits = jnp.log(jnp.asarray([[0.5, 0.5], [0.5, 0.5]]))
    old = jnp.log(jnp.asarray([0.25, 0.5]))  # ratios 2.0 and 1.0
    loss, metrics = ppo.ppo_loss(
        logits,
        value=jnp.asarray([1.0, 0.0]),
        action=jnp.asarray([0, 1]),
        old_log_prob=old,
        advantage=jnp.asarray([1.0, -2.0]),
        returns=jnp.asarray([3.0, 0.0]),
        weight=jnp.ones(2),
        cfg=cfg,
    )
    # surrogate: min(2*1, 1.1*1) = 1.1; min(1*-2, 1*-2) = -2 -> mean -0.45, loss +0.45
    np.testing.assert_allclose(metrics["ppo/policy_loss"], 0.45, rtol=1e-5)
    np.testing.assert_allclose(metrics["ppo/value_loss"], 0.5 * (4.0 + 0.0) / 2, rtol=1e-5)
    np.testing.assert_allclose(metrics["ppo/entropy"], np.log(2.0), rtol=1e-5)
    np.testing.assert_allclose(metrics["ppo/clip_fraction"], 0.5)
    np.testing.assert_allclose(loss, 0.45 + 0.5 * 1.0 - 0.01 * np.log(2.0), rtol=1e-5)
