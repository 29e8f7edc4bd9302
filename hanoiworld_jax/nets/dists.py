"""Distributions as plain functions on arrays (device world: pure, keys passed explicitly).

DreamerV3's distribution toolkit, written out: symlog/symexp squashing, two-hot encodings over
evenly spaced symlog bins (reward and value heads), categoricals with a uniform mix
("unimix") and straight-through one-hot samples (RSSM latents, discrete actor), and the
bounded normal of the continuous actor.

Categorical samples use inverse-CDF sampling with one uniform per categorical instead of one
Gumbel per class: the RSSM draws 32 categoricals of 32 classes for every one of the B*T
imagination starts at every step, and generating 32x fewer random numbers is a measurable
share of the step on XLA:CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def symlog(x: Array) -> Array:
    """sign(x) * log(1 + |x|), the DreamerV3 squashing; elementwise, any shape."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: Array) -> Array:
    """sign(x) * (exp(|x|) - 1), the inverse of :func:`symlog`; elementwise, any shape."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def symlog_bins(num_bins: int, limit: float = 20.0) -> Array:
    """Evenly spaced bin centres in symlog space.

    Args:
        num_bins: K, odd so that 0 is a bin centre (a zero-initialised head predicts 0).
        limit: the outermost centres are -limit and +limit in symlog space (symexp(20) ~ 4.9e8).

    Returns:
        [K] float32 bin centres, in symlog space.
    """
    if num_bins < 3 or num_bins % 2 == 0:
        raise ValueError(f"num_bins must be odd and >= 3 (0 must be a bin), got {num_bins}")
    return jnp.linspace(-limit, limit, num_bins, dtype=jnp.float32)


def twohot_encode(value: Array, bins: Array) -> Array:
    """Two-hot encoding of ``symlog(value)`` over evenly spaced ``bins``.

    The weights of the two neighbouring bins are linear in symlog space, so
    ``symexp(twohot_encode(v) @ bins) == v`` for every v inside the bin range (values outside are
    clipped to the outermost bin).

    Args:
        value: [...] float32 raw (not symlog'd) targets.
        bins: [K] evenly spaced centres in symlog space (:func:`symlog_bins`).

    Returns:
        [..., K] float32 weights summing to 1.
    """
    num_bins = bins.shape[0]
    lo, hi = bins[0], bins[-1]
    x = jnp.clip(symlog(value), lo, hi)
    # Evenly spaced bins: the lower neighbour's index is a floor, no search needed.
    pos = (x - lo) / (hi - lo) * (num_bins - 1)
    below = jnp.clip(jnp.floor(pos), 0, num_bins - 2)
    weight_above = pos - below
    below = below.astype(jnp.int32)
    return (
        jax.nn.one_hot(below, num_bins) * (1.0 - weight_above)[..., None]
        + jax.nn.one_hot(below + 1, num_bins) * weight_above[..., None]
    )


def twohot_mean(logits: Array, bins: Array) -> Array:
    """The prediction of a two-hot head: symexp of the expected bin under softmax(logits).

    Args:
        logits: [..., K] unnormalised log-probabilities.
        bins: [K] centres in symlog space.

    Returns:
        [...] float32 predictions in raw value space.
    """
    return symexp(jax.nn.softmax(logits, axis=-1) @ bins)


def twohot_nll(logits: Array, target: Array, bins: Array) -> Array:
    """-log p(target) of a two-hot head: cross-entropy between two-hot(symlog(target)) and logits.

    Args:
        logits: [..., K] unnormalised log-probabilities.
        target: [...] raw targets (gradients are not stopped here; callers stop them).
        bins: [K] centres in symlog space.

    Returns:
        [...] float32 negative log-likelihoods.
    """
    return -jnp.sum(twohot_encode(target, bins) * jax.nn.log_softmax(logits, axis=-1), axis=-1)


def unimix_log_probs(logits: Array, unimix: float) -> Array:
    """Log-probabilities of ``(1 - unimix) * softmax(logits) + unimix / K`` over the last axis.

    The uniform mix keeps every class probability >= unimix / K, which bounds KL terms and
    log-probabilities (DreamerV3, 1%).

    Args:
        logits: [..., K] unnormalised log-probabilities.
        unimix: mixing weight in [0, 1).

    Returns:
        [..., K] float32 normalised log-probabilities.
    """
    if unimix == 0.0:
        return jax.nn.log_softmax(logits, axis=-1)
    probs = jax.nn.softmax(logits, axis=-1)
    probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return jnp.log(probs)


def sample_categorical(key: Array, log_probs: Array) -> Array:
    """Class indices drawn from normalised categoricals by inverse-CDF sampling.

    Args:
        key: PRNG key.
        log_probs: [..., K] normalised log-probabilities.

    Returns:
        [...] int32 indices.
    """
    uniform = jax.random.uniform(key, log_probs.shape[:-1])
    return categorical_from_uniform(uniform, log_probs)


def categorical_from_uniform(uniform: Array, log_probs: Array) -> Array:
    """Inverse-CDF categorical sample from given uniforms (so a sampler can batch its noise).

    Args:
        uniform: [...] float32 in [0, 1).
        log_probs: [..., K] normalised log-probabilities.

    Returns:
        [...] int32 indices: the number of classes whose cumulative probability is <= uniform.
    """
    cdf = jnp.cumsum(jnp.exp(log_probs), axis=-1)
    index = jnp.sum(cdf <= uniform[..., None], axis=-1)
    # Rounding can leave cdf[-1] slightly below 1; never return an index past the last class.
    return jnp.minimum(index, log_probs.shape[-1] - 1).astype(jnp.int32)


def straight_through_onehot(index: Array, log_probs: Array) -> Array:
    """One-hot of a sample whose gradient is that of the probabilities (straight-through).

    Args:
        index: [...] int32 sampled classes.
        log_probs: [..., K] normalised log-probabilities the sample was drawn from.

    Returns:
        [..., K] float32: the one-hot forward, d/dprobs backward.
    """
    onehot = jax.nn.one_hot(index, log_probs.shape[-1], dtype=log_probs.dtype)
    probs = jnp.exp(log_probs)
    return onehot + probs - jax.lax.stop_gradient(probs)


def categorical_kl(log_probs_q: Array, log_probs_p: Array) -> Array:
    """KL(q || p) of categoricals, summed over the last axis.

    Args:
        log_probs_q: [..., K] normalised log-probabilities of q.
        log_probs_p: [..., K] normalised log-probabilities of p.

    Returns:
        [...] float32 KL divergences in nats.
    """
    return jnp.sum(jnp.exp(log_probs_q) * (log_probs_q - log_probs_p), axis=-1)


def categorical_entropy(log_probs: Array) -> Array:
    """Entropy of normalised categoricals over the last axis: [..., K] -> [...]."""
    return -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)


def bounded_normal_params(
    raw_mean: Array, raw_std: Array, min_std: float, max_std: float
) -> tuple[Array, Array]:
    """The continuous actor's Normal: tanh'd mean in [-1, 1], std in [min_std, max_std].

    Args:
        raw_mean: [..., A] network outputs.
        raw_std: [..., A] network outputs; std = (max - min) * sigmoid(raw + 2) + min, so a
            zero output starts near the top of the range (exploratory).
        min_std: lower std bound (DreamerV3: 0.1).
        max_std: upper std bound (DreamerV3: 1.0).

    Returns:
        (mean, std), both [..., A].
    """
    mean = jnp.tanh(raw_mean)
    std = (max_std - min_std) * jax.nn.sigmoid(raw_std + 2.0) + min_std
    return mean, std


def normal_log_prob(x: Array, mean: Array, std: Array) -> Array:
    """log N(x; mean, std) summed over the last (action) axis: [..., A] -> [...]."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def normal_entropy(std: Array) -> Array:
    """Entropy of a diagonal Normal summed over the last axis: [..., A] -> [...]."""
    return jnp.sum(0.5 * jnp.log(2.0 * jnp.pi * jnp.e) + jnp.log(std), axis=-1)
