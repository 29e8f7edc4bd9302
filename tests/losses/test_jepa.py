"""Hand-computed values for the JEPA losses (eq:jepa_loss, eq:var, eq:covar, eq:covar_mat)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.losses import jepa


def test_masked_l1_loss__hand_value_on_masked_tokens_only():
    prediction = jnp.array([[[1.0, -2.0], [3.0, 4.0], [0.5, 0.5]]])  # [B=1, N=3, D=2]
    target = jnp.array([[[0.0, 0.0], [100.0, 100.0], [0.0, 1.5]]])
    mask = jnp.array([[True, False, True]])
    # masked tokens 0 and 2: |1| + |-2| + |0.5| + |-1| = 4.5 over 2 tokens * 2 channels.
    assert float(jepa.masked_l1_loss(prediction, target, mask)) == pytest.approx(4.5 / 4)


def test_masked_l1_loss__no_gradient_reaches_target():
    prediction = jnp.ones((2, 3, 4))
    target = jnp.zeros((2, 3, 4))
    mask = jnp.array([[True, False, True], [False, True, False]])
    grad_target = jax.grad(lambda t: jepa.masked_l1_loss(prediction, t, mask))(target)
    grad_pred = jax.grad(lambda p: jepa.masked_l1_loss(p, target, mask))(prediction)
    np.testing.assert_array_equal(grad_target, 0.0)
    # d/dp mean|p - t| over 3 masked tokens * 4 channels = 1/12 at masked entries only.
    expected = np.broadcast_to(np.asarray(mask)[..., None] / 12.0, (2, 3, 4))
    np.testing.assert_allclose(grad_pred, expected, rtol=1e-6)


def test_masked_l1_loss__rejects_mismatched_mask():
    with pytest.raises(ValueError, match="mask"):
        jepa.masked_l1_loss(jnp.zeros((1, 3, 2)), jnp.zeros((1, 3, 2)), jnp.ones((1, 2), bool))


def test_variance_loss__hand_value_with_eps():
    z = jnp.array([[0.0, 0.0], [2.0, 0.0]])  # [M=2, D=2]
    # dim 0: unbiased var = ((-1)^2 + 1^2) / 1 = 2 -> std sqrt(2 + 1e-4) > 1 -> hinge 0.
    # dim 1: var 0 -> std sqrt(1e-4) = 0.01 -> hinge 0.99. Mean over D = 0.495.
    assert float(jepa.variance_loss(z)) == pytest.approx(0.495, abs=1e-6)


def test_variance_loss__flattens_batch_and_tokens():
    z = jax.random.normal(jax.random.key(0), (2, 5, 3)) * 0.3
    flat = z.reshape(10, 3)
    assert float(jepa.variance_loss(z)) == pytest.approx(float(jepa.variance_loss(flat)))
    expected = np.mean(np.maximum(0.0, 1.0 - np.sqrt(np.var(flat, axis=0, ddof=1) + 1e-4)))
    assert float(jepa.variance_loss(z)) == pytest.approx(float(expected), rel=1e-5)


def test_covariance_matrix__uses_one_over_bn_minus_one():
    z = jnp.array([[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]])  # centred: [-2,0,2], [-4,0,4]
    cov = jepa.covariance_matrix(z)
    # (4 + 0 + 4) / (3 - 1) = 4; (16 + 16) / 2 = 16; (8 + 8) / 2 = 8.
    np.testing.assert_allclose(cov, [[4.0, 8.0], [8.0, 16.0]], rtol=1e-6)


def test_covariance_loss__off_diagonal_squares_over_d():
    z = jnp.array([[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]])
    # off-diagonal entries 8 and 8: (64 + 64) / D=2 = 64.
    assert float(jepa.covariance_loss(z)) == pytest.approx(64.0, rel=1e-6)


def test_covariance_loss__zero_for_decorrelated_dims():
    z = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    assert float(jepa.covariance_loss(z)) == pytest.approx(0.0, abs=1e-7)


def test_covariance_loss__flattens_batch_and_tokens():
    z = jax.random.normal(jax.random.key(1), (3, 4, 5))
    assert float(jepa.covariance_loss(z)) == pytest.approx(
        float(jepa.covariance_loss(z.reshape(12, 5))), rel=1e-6
    )


def test_encoder_loss__is_one_one_point_one_weighted_sum():
    prediction = jnp.array([[[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]]])  # [1, 3, 2]
    target = jnp.zeros_like(prediction)
    mask = jnp.array([[True, False, False]])
    total, metrics = jepa.encoder_loss(prediction, target, mask)
    align = (1.0 + 2.0) / 2  # token 0 only
    # var: dim stds sqrt(4 + 1e-4), sqrt(16 + 1e-4) are both > 1 -> 0. cov: 64 (see above).
    assert float(metrics["loss/align"]) == pytest.approx(align)
    assert float(metrics["loss/var"]) == pytest.approx(0.0)
    assert float(metrics["loss/cov"]) == pytest.approx(64.0, rel=1e-6)
    assert float(total) == pytest.approx(1.0 * align + 1.0 * 0.0 + 0.1 * 64.0, rel=1e-6)
    assert float(metrics["loss/total"]) == pytest.approx(float(total))


def test_encoder_loss__custom_scales():
    prediction = jnp.array([[[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]]])
    mask = jnp.array([[True, False, False]])
    scales = jepa.EncoderLossScales(align=2.0, var=0.0, cov=0.0)
    total, _ = jepa.encoder_loss(prediction, jnp.zeros_like(prediction), mask, scales)
    assert float(total) == pytest.approx(3.0)


def test_encoder_loss_scales__rejects_negative_weight():
    with pytest.raises(ValueError, match="cov"):
        jepa.EncoderLossScales(cov=-0.1)


def test_encoder_losses__registry_keys_match_scales():
    import dataclasses

    names = {f.name for f in dataclasses.fields(jepa.EncoderLossScales)}
    assert set(jepa.ENCODER_LOSSES) == names


def test_vjepa_l1_loss__layer_norms_the_target():
    target = jnp.array([[[1.0, 3.0], [0.0, -4.0]]])  # per token: mean 2 var 1; mean -2 var 4
    prediction = jnp.array([[[-1.0, 1.0], [0.0, 0.0]]])
    # normalised target: [-1, 1] (matches) and [1, -1] (|1| + |1| off): mean |.| = 2 / 4.
    loss = jepa.vjepa_l1_loss(prediction, target)
    assert float(loss) == pytest.approx(0.5, abs=1e-5)
    raw = jepa.vjepa_l1_loss(prediction, target, normalize_target=False)
    assert float(raw) == pytest.approx((2 + 2 + 0 + 4) / 4)


def test_vjepa_l1_loss__no_gradient_reaches_target():
    target = jax.random.normal(jax.random.key(2), (2, 3, 4))
    grad = jax.grad(lambda t: jepa.vjepa_l1_loss(jnp.zeros((2, 3, 4)), t))(target)
    np.testing.assert_array_equal(grad, 0.0)
