"""Hand values and round trips of the distribution helpers (symlog, two-hot, categoricals)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hanoiworld_jax.nets import dists


def test_symlog__hand_values_and_symexp_inverts_it():
    x = jnp.array([-100.0, -(math.e - 1.0), 0.0, 0.5, math.e - 1.0, 1e6])
    np.testing.assert_allclose(dists.symlog(x)[1:5], [-1.0, 0.0, math.log(1.5), 1.0], rtol=1e-6)
    np.testing.assert_allclose(dists.symexp(dists.symlog(x)), x, rtol=1e-5)


def test_symlog_bins__rejects_even_count():
    with pytest.raises(ValueError, match="odd"):
        dists.symlog_bins(4)


def test_twohot_encode__hand_values():
    bins = dists.symlog_bins(5, limit=2.0)  # [-2, -1, 0, 1, 2]
    # symlog(symexp(0.25)) = 0.25 lies a quarter of the way from bin 2 (0) to bin 3 (1).
    enc = dists.twohot_encode(dists.symexp(jnp.array([0.25, -1.0, 0.0, 100.0])), bins)
    np.testing.assert_allclose(enc[0], [0, 0, 0.75, 0.25, 0], atol=1e-6)
    np.testing.assert_allclose(enc[1], [0, 1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(enc[2], [0, 0, 1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(enc[3], [0, 0, 0, 0, 1], atol=1e-6)  # clipped to the top bin


def test_twohot__round_trip_through_mean():
    bins = dists.symlog_bins(255)
    values = jnp.asarray(np.random.default_rng(0).normal(size=50) * 30.0, jnp.float32)
    weights = dists.twohot_encode(values, bins)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-6)
    # log of the weights as logits: softmax returns the weights (zeros stay zero).
    decoded = dists.twohot_mean(jnp.log(weights), bins)
    np.testing.assert_allclose(decoded, values, rtol=1e-4, atol=1e-4)


def test_twohot_nll__is_cross_entropy_of_the_encoding():
    bins = dists.symlog_bins(5, limit=2.0)
    logits = jnp.array([0.0, 1.0, 2.0, 3.0, 4.0])
    log_p = logits - jax.scipy.special.logsumexp(logits)
    nll = dists.twohot_nll(logits, dists.symexp(jnp.array(0.25)), bins)
    np.testing.assert_allclose(nll, -(0.75 * log_p[2] + 0.25 * log_p[3]), rtol=1e-6)


def test_unimix_log_probs__floor_and_normalisation():
    logits = jnp.array([[100.0, 0.0, 0.0, 0.0]])
    probs = jnp.exp(dists.unimix_log_probs(logits, 0.01))
    np.testing.assert_allclose(probs.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(probs[0, 1:], 0.0025, rtol=1e-4)  # 1% / 4 classes
    np.testing.assert_allclose(probs[0, 0], 0.9925, rtol=1e-4)


def test_categorical_from_uniform__inverse_cdf_hand_values():
    log_probs = jnp.log(jnp.array([0.2, 0.5, 0.3]))
    u = jnp.array([0.0, 0.19, 0.21, 0.69, 0.71, 0.999999])
    idx = dists.categorical_from_uniform(u, jnp.broadcast_to(log_probs, (6, 3)))
    np.testing.assert_array_equal(idx, [0, 0, 1, 1, 2, 2])


def test_sample_categorical__matches_probabilities():
    log_probs = jnp.broadcast_to(jnp.log(jnp.array([0.1, 0.6, 0.3])), (20000, 3))
    idx = dists.sample_categorical(jax.random.PRNGKey(0), log_probs)
    freq = np.bincount(np.asarray(idx), minlength=3) / 20000
    np.testing.assert_allclose(freq, [0.1, 0.6, 0.3], atol=0.015)


def test_straight_through_onehot__forward_onehot_backward_probs():
    logits = jnp.array([0.3, -0.2, 1.0])

    def f(logits):
        log_probs = jax.nn.log_softmax(logits)
        return jnp.sum(dists.straight_through_onehot(jnp.array(2), log_probs) * jnp.arange(3.0))

    np.testing.assert_allclose(f(logits), 2.0)
    probs = jax.nn.softmax(logits)
    # d/dlogits of sum_k k p_k = p_j (j - E[k]).
    expected = probs * (jnp.arange(3.0) - jnp.sum(probs * jnp.arange(3.0)))
    np.testing.assert_allclose(jax.grad(f)(logits), expected, rtol=1e-5)


def test_categorical_kl__hand_value_and_zero_for_equal():
    q = jnp.log(jnp.array([0.5, 0.5]))
    p = jnp.log(jnp.array([0.25, 0.75]))
    expected = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    np.testing.assert_allclose(dists.categorical_kl(q, p), expected, rtol=1e-6)
    np.testing.assert_allclose(dists.categorical_kl(p, p), 0.0, atol=1e-7)


def test_bounded_normal__bounds_and_log_prob_hand_value():
    mean, std = dists.bounded_normal_params(
        jnp.array([100.0, 0.0]), jnp.array([-100.0, 100.0]), 0.1, 1.0
    )
    np.testing.assert_allclose(mean, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(std, [0.1, 1.0], atol=1e-6)
    x = jnp.array([0.0])
    logp = dists.normal_log_prob(x, jnp.array([1.0]), jnp.array([2.0]))
    np.testing.assert_allclose(
        logp, -0.125 - math.log(2.0) - 0.5 * math.log(2 * math.pi), rtol=1e-6
    )
    np.testing.assert_allclose(
        dists.normal_entropy(jnp.array([1.0, 1.0])), math.log(2 * math.pi * math.e), rtol=1e-6
    )
