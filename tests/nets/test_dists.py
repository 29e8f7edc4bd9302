"""Hand values and round trips of the distribution helpers (symlog, two-hot, categoricals,
the bounded normal); the distrax-backed ones against the old numbers: test_dists_reference."""

from __future__ import annotations

import math

import distrax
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


def test_categorical__inverse_cdf_hand_values():
    log_probs = jnp.log(jnp.array([0.2, 0.5, 0.3]))
    u = jnp.array([0.0, 0.19, 0.21, 0.69, 0.71, 0.999999])
    dist = dists.Categorical(logits=jnp.broadcast_to(log_probs, (6, 3)), dtype=jnp.int32)
    idx = dist.sample_from_uniform(u)
    assert idx.dtype == jnp.int32
    np.testing.assert_array_equal(idx, [0, 0, 1, 1, 2, 2])
    onehot = dists.OneHotCategorical(logits=jnp.broadcast_to(log_probs, (6, 3)))
    np.testing.assert_array_equal(onehot.sample_from_uniform(u), jax.nn.one_hot(idx, 3))


def test_categorical__sample_uses_one_uniform_per_categorical():
    log_probs = jnp.log(jnp.full((4, 5, 3), 1.0 / 3.0))
    key = jax.random.PRNGKey(4)
    dist = dists.Categorical(logits=log_probs, dtype=jnp.int32)
    np.testing.assert_array_equal(
        dist.sample(seed=key), dist.sample_from_uniform(jax.random.uniform(key, (4, 5)))
    )
    assert dist.sample(seed=key, sample_shape=(2,)).shape == (2, 4, 5)
    assert dists.OneHotCategorical(logits=log_probs).sample(seed=key).shape == (4, 5, 3)


def test_categorical__from_log_probs_is_the_distrax_distribution():
    log_probs = dists.unimix_log_probs(
        jnp.asarray(np.random.default_rng(2).normal(size=(4, 6)), jnp.float32), 0.01
    )
    other = jnp.roll(log_probs, 1, axis=0)
    ours = dists.Categorical.from_log_probs(log_probs, dtype=jnp.int32)
    plain = distrax.Categorical(logits=log_probs, dtype=jnp.int32)
    index = jnp.array([0, 5, 2, 3], jnp.int32)
    np.testing.assert_allclose(ours.probs, plain.probs, rtol=1e-6)
    np.testing.assert_allclose(ours.log_prob(index), plain.log_prob(index), rtol=1e-6)
    np.testing.assert_allclose(ours.entropy(), plain.entropy(), rtol=1e-6)
    np.testing.assert_array_equal(ours.mode(), plain.mode())
    np.testing.assert_allclose(
        dists.categorical_kl(log_probs, other),
        plain.kl_divergence(distrax.Categorical(logits=other)),
        rtol=1e-5,
        atol=1e-7,
    )


def test_categorical__sample_matches_probabilities():
    log_probs = jnp.broadcast_to(jnp.log(jnp.array([0.1, 0.6, 0.3])), (20000, 3))
    idx = dists.Categorical(logits=log_probs).sample(seed=jax.random.PRNGKey(0))
    freq = np.bincount(np.asarray(idx), minlength=3) / 20000
    np.testing.assert_allclose(freq, [0.1, 0.6, 0.3], atol=0.015)


def test_straight_through_onehot__forward_onehot_backward_probs():
    logits = jnp.array([0.3, -0.2, 1.0])
    uniform = jnp.array(0.99)  # class 2 for these probabilities (p_2 = 0.49)

    def f(logits):
        log_probs = jax.nn.log_softmax(logits)
        dist = dists.StraightThroughOneHotCategorical(logits=log_probs)
        return jnp.sum(dist.sample_from_uniform(uniform) * jnp.arange(3.0))

    np.testing.assert_array_equal(f(logits), 2.0)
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


def test_categorical_entropy__hand_value():
    log_probs = jnp.log(jnp.array([[0.5, 0.25, 0.25], [1.0, 0.0, 0.0]]))
    # 0 * log 0 counts as 0 (a one-hot has zero entropy).
    np.testing.assert_allclose(
        dists.categorical_entropy(log_probs), [1.5 * math.log(2.0), 0.0], rtol=1e-6, atol=1e-7
    )


def test_bounded_normal__bounds_and_log_prob_hand_value():
    mean, std = dists.bounded_normal_params(
        jnp.array([100.0, 0.0]), jnp.array([-100.0, 100.0]), 0.1, 1.0
    )
    np.testing.assert_allclose(mean, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(std, [0.1, 1.0], atol=1e-6)
    # raw (atanh 0.5, big) -> mean 0.5, std max_std = 2: log N(0; 0.5, 2) by hand.
    dist = dists.bounded_normal(jnp.array([math.atanh(0.5)]), jnp.array([100.0]), 0.1, 2.0)
    assert dist.event_shape == (1,) and dist.batch_shape == ()
    np.testing.assert_allclose(
        dist.log_prob(jnp.array([0.0])),
        -0.5 * 0.25**2 - math.log(2.0) - 0.5 * math.log(2 * math.pi),
        rtol=1e-6,
    )
    two_dims = dists.bounded_normal(jnp.zeros(2), jnp.full(2, 100.0), 0.1, 1.0)
    # Summed over the action axis: 2 * 0.5 * log(2 pi e) for std 1.
    np.testing.assert_allclose(two_dims.entropy(), math.log(2 * math.pi * math.e), rtol=1e-6)
