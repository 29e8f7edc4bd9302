"""Hand values of the world-model losses, free bits, and their stop-gradients."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.losses import world_model as wm
from hanoiworld_jax.nets import dists


def _log_probs(p):
    return jnp.log(jnp.asarray(p, jnp.float32))


def test_continuation_loss__hand_values():
    logit = jnp.array([[0.0, math.log(3.0)]])  # c_hat = 0.5, 0.75
    out = wm.continuation_loss(logit, jnp.array([[1.0, 0.0]]))
    np.testing.assert_allclose(out, [[math.log(2.0), -math.log(0.25)]], rtol=1e-6)


def test_continuation_loss__finite_for_confident_wrong_prediction():
    out = wm.continuation_loss(jnp.array([[200.0]]), jnp.array([[0.0]]))
    np.testing.assert_allclose(out, [[200.0]], rtol=1e-5)


def test_symlog_mse__sums_squared_error_in_symlog_space():
    pred = jnp.array([[[1.0, 0.0]]])
    target = jnp.array([[[math.e - 1.0, -(math.e - 1.0)]]])  # symlog = (1, -1)
    np.testing.assert_allclose(wm.symlog_mse(pred, target), [[1.0]], rtol=1e-6)


def test_kl_free_bits__hand_values():
    # Two categoricals per step: KL 0.1308 (each), summed 0.2616 < 1 -> floored at 1.
    q = _log_probs([[[[0.5, 0.5], [0.5, 0.5]]]])
    p = _log_probs([[[[0.25, 0.75], [0.25, 0.75]]]])
    kl_one = 0.5 * math.log(2.0) + 0.5 * math.log(0.5 / 0.75)
    np.testing.assert_allclose(wm.kl_divergence(q, p), [[2 * kl_one]], rtol=1e-5)
    np.testing.assert_allclose(wm.dynamics_loss(q, p, 1.0), [[1.0]])
    np.testing.assert_allclose(wm.representation_loss(q, p, 0.1), [[2 * kl_one]], rtol=1e-5)
    far = _log_probs([[[[0.01, 0.99], [0.01, 0.99]]]])
    kl_far = 2 * (0.5 * math.log(0.5 / 0.01) + 0.5 * math.log(0.5 / 0.99))
    np.testing.assert_allclose(wm.dynamics_loss(q, far, 1.0), [[kl_far]], rtol=1e-5)


def test_dynamics_loss__no_gradient_into_posterior():
    q = _log_probs([[[[0.5, 0.5]]]])
    p = _log_probs([[[[0.01, 0.99]]]])
    g_q, g_p = jax.grad(lambda a, b: wm.dynamics_loss(a, b, 1.0).sum(), argnums=(0, 1))(q, p)
    np.testing.assert_array_equal(g_q, 0.0)
    assert np.abs(np.asarray(g_p)).max() > 0.1


def test_representation_loss__no_gradient_into_prior():
    q = _log_probs([[[[0.5, 0.5]]]])
    p = _log_probs([[[[0.01, 0.99]]]])
    g_q, g_p = jax.grad(lambda a, b: wm.representation_loss(a, b, 1.0).sum(), argnums=(0, 1))(q, p)
    np.testing.assert_array_equal(g_p, 0.0)
    assert np.abs(np.asarray(g_q)).max() > 0.1


def test_free_bits__no_gradient_below_the_floor():
    q = _log_probs([[[[0.5, 0.5]]]])
    p = _log_probs([[[[0.4, 0.6]]]])
    g_q, g_p = jax.grad(lambda a, b: wm.dynamics_loss(a, b, 1.0).sum(), argnums=(0, 1))(q, p)
    np.testing.assert_array_equal(g_p, 0.0)


def _outputs(post, prior, obs_dim, prior_cont_logit):
    """One step's network outputs [1, 1, ...] with zero logits (5 reward bins)."""
    return {
        "decoded": jnp.zeros((1, 1, obs_dim)),
        "reward_logits": jnp.zeros((1, 1, 5)),
        "cont_logit": jnp.zeros((1, 1)),
        "post_log_probs": post,
        "prior_log_probs": prior,
        "prior_reward_logits": jnp.zeros((1, 1, 5)),
        "prior_cont_logit": prior_cont_logit,
    }


def test_world_model_loss__weighted_sum_and_metric_names():
    bins = dists.symlog_bins(5, limit=2.0)
    registry = wm.make_world_model_losses(bins=bins, free_bits=1.0)
    assert set(registry) == {f.name for f in dataclasses.fields(wm.WorldModelLossScales)}
    q = _log_probs([[[[0.5, 0.5]]]])
    p = _log_probs([[[[0.01, 0.99]]]])
    outputs = _outputs(q, p, obs_dim=2, prior_cont_logit=jnp.full((1, 1), 2.0))
    targets = {
        "obs": jnp.full((1, 1, 2), math.e - 1.0),
        "reward": jnp.zeros((1, 1)),
        "cont": jnp.ones((1, 1)),
    }
    total, metrics = wm.world_model_loss(registry, wm.WorldModelLossScales(), outputs, targets)
    kl = 0.5 * math.log(0.5 / 0.01) + 0.5 * math.log(0.5 / 0.99)
    expected = {
        "decoder": 2.0,
        "reward": math.log(5.0),
        "continuation": math.log(2.0),
        "dynamics": kl,
        "representation": kl,
        "reward_prior": math.log(5.0),
        "continuation_prior": math.log1p(math.exp(-2.0)),
    }
    for name, value in expected.items():
        np.testing.assert_allclose(metrics[f"loss/{name}"], value, rtol=1e-5, err_msg=name)
    # The prior-feature terms are reported but weigh 0 by default (the paper's loss).
    model = 2.0 + math.log(5.0) + math.log(2.0) + 0.5 * kl + 0.1 * kl
    np.testing.assert_allclose(total, [[model]], rtol=1e-5)
    np.testing.assert_allclose(metrics["loss/model"], model, rtol=1e-5)
    np.testing.assert_allclose(metrics["loss/kl"], kl, rtol=1e-5)
    scales = wm.WorldModelLossScales(reward_prior=1.0, continuation_prior=0.5)
    total, _ = wm.world_model_loss(registry, scales, outputs, targets)
    with_prior = model + math.log(5.0) + 0.5 * math.log1p(math.exp(-2.0))
    np.testing.assert_allclose(total, [[with_prior]], rtol=1e-5)


def test_world_model_loss__a_zero_scale_term_has_no_gradient():
    """Scale 0 stops the term's gradient (a term that weighs nothing costs no backward pass);
    a positive scale passes it."""
    bins = dists.symlog_bins(5, limit=2.0)
    registry = wm.make_world_model_losses(bins=bins, free_bits=1.0)
    log_probs = jnp.log(jnp.full((1, 1, 1, 2), 0.5))
    targets = {"obs": jnp.zeros((1, 1, 1)), "reward": jnp.ones((1, 1)), "cont": jnp.ones((1, 1))}

    def total(prior_cont_logit, scales):
        outputs = _outputs(log_probs, log_probs, obs_dim=1, prior_cont_logit=prior_cont_logit)
        return wm.world_model_loss(registry, scales, outputs, targets)[0].sum()

    logit = jnp.zeros((1, 1))
    assert float(jax.grad(total)(logit, wm.WorldModelLossScales())[0, 0]) == 0.0
    on = jax.grad(total)(logit, wm.WorldModelLossScales(continuation_prior=1.0))
    np.testing.assert_allclose(on, [[-0.5]], rtol=1e-6)  # d/dx -log sigmoid(x) at 0


def test_world_model_loss__registry_scale_mismatch_is_an_error():
    registry = wm.make_world_model_losses(bins=dists.symlog_bins(5), free_bits=1.0)
    del registry["reward"]
    with pytest.raises(ValueError, match="do not match"):
        wm.world_model_loss(registry, wm.WorldModelLossScales(), {}, {})


def test_world_model_loss_scales__rejects_negative():
    with pytest.raises(ValueError, match="dynamics"):
        wm.WorldModelLossScales(dynamics=-0.5)
