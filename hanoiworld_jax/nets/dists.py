"""Distributions of the world model and the actor (device world: pure, keys passed explicitly).

distrax provides the distributions; this module adds what it lacks and one sampling change.

- Categorical latents and the discrete actor: :class:`Categorical`, :class:`OneHotCategorical`
  and :class:`StraightThroughOneHotCategorical` are ``distrax.Categorical``,
  ``distrax.OneHotCategorical`` and ``distrax.straight_through_wrapper(OneHotCategorical)``;
  log-probabilities, entropy, mode and KL are distrax's. Sampling is overridden
  (``_sample_n``): inverse-CDF sampling with one uniform per categorical instead of distrax's
  ``jax.random.categorical``, which draws one Gumbel per class. The RSSM draws S categoricals
  of K classes for every one of the B*T imagination starts at every step, and generating K
  times fewer random numbers is a measurable share of the step on XLA:CPU; it also keeps the
  samples of a key what they were before distrax (``tests/nets/test_dists_reference.py``).
  ``sample_from_uniform`` takes the uniforms from the caller, so the RSSM can draw the noise
  of a whole scan in one call outside it. ``from_log_probs`` skips distrax's re-normalisation
  of log-probabilities that are normalised already (see :class:`_InverseCdfSampling`).
- Uniform mix ("unimix", DreamerV3's 1%) by hand: :func:`unimix_log_probs` returns the
  mixture's log-probabilities, which the distributions above take as logits. distrax has no
  equivalent (``EpsilonGreedy`` mixes a uniform into the argmax, not into the softmax).
- The continuous actor's diagonal Normal: :func:`bounded_normal` is
  ``distrax.Independent(distrax.Normal(mean, std), 1)``; :func:`bounded_normal_params` (the
  tanh'd mean, the sigmoid-bounded std) stays by hand. No distrax bijector fits: both squash
  network outputs into parameters, while a bijector transforms the random variable (a tanh
  bijector would make a TanhNormal, another distribution with other log-probabilities).
- By hand, with no distrax counterpart: symlog/symexp and the two-hot encoding over evenly
  spaced symlog bins (reward and value heads).

The RSSM and the losses exchange log-probability arrays [..., S, K] (pytrees of arrays at the
boundaries); :func:`categorical_kl` and :func:`categorical_entropy` evaluate distrax on them.
distrax's KL and entropy apply ``log_softmax`` to their logits once more; on the quick preset's
[16, 32, 16, 16] latents that makes the KL terms' forward and backward pass about 1.8x the
hand-written formula's (a few milliseconds of an update that takes about a second on XLA:CPU).
"""

from __future__ import annotations

from typing import Any

import distrax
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


def _inverse_cdf_index(uniform: Array, probs: Array) -> Array:
    """[...] uniforms in [0, 1), [..., K] probabilities -> [...] int32 indices.

    The index is the number of classes whose cumulative probability is <= the uniform.
    """
    cdf = jnp.cumsum(probs, axis=-1)
    index = jnp.sum(cdf <= uniform[..., None], axis=-1)
    # Rounding can leave cdf[-1] slightly below 1; never return an index past the last class.
    return jnp.minimum(index, probs.shape[-1] - 1).astype(jnp.int32)


class _InverseCdfSampling:
    """What :class:`Categorical` and :class:`OneHotCategorical` change in distrax's classes.

    - ``_sample_n`` draws one uniform per categorical and calls ``sample_from_uniform``.
    - :meth:`from_log_probs` builds the distribution from normalised log-probabilities without
      distrax's ``log_softmax`` of its logits, and ``probs`` is ``exp(logits)`` rather than
      ``softmax(logits)``: on normalised logits both are identities up to rounding, and inside
      the imagination scan they cost time (measured on the 2-core CPU: straight-through
      sampling of [512, 16, 16] latents took 1.4-2x as long with them, forward and backward).
    """

    _logits: Array | None
    _probs: Array | None

    @classmethod
    def from_log_probs(cls, log_probs: Array, **kwargs: Any) -> Any:
        """The distribution of normalised ``log_probs`` [..., K] (e.g. :func:`unimix_log_probs`).

        The caller guarantees normalisation; the log-probabilities are used as they are.
        """
        dist = cls(logits=log_probs, **kwargs)
        # distrax normalised them again in __init__; under jit that result is dead code.
        dist._logits = log_probs
        return dist

    @property
    def probs(self) -> Array:
        """[..., K] class probabilities."""
        if self._probs is not None:
            return self._probs
        return jnp.exp(self._logits)  # distrax keeps logits normalised: exp is the softmax

    def sample_from_uniform(self, uniform: Array) -> Array:
        """Samples for given [...] uniforms in [0, 1); each subclass says of which form."""
        raise NotImplementedError

    def _sample_n(self, key: Array, n: int) -> Array:
        # For n == 1 these are the uniforms of jax.random.uniform(key, batch_shape).
        return self.sample_from_uniform(jax.random.uniform(key, (n,) + self.probs.shape[:-1]))


class Categorical(_InverseCdfSampling, distrax.Categorical):
    """``distrax.Categorical`` whose samples use one uniform per categorical (inverse CDF).

    Build it as distrax (``logits`` or ``probs`` [..., K], and the samples' ``dtype``: pass
    ``jnp.int32`` for class indices, distrax's default is ``int``) or with
    :meth:`from_log_probs`.
    """

    def sample_from_uniform(self, uniform: Array) -> Array:
        """Class indices for given uniforms: [...] float32 in [0, 1) -> [...] ``dtype``."""
        return _inverse_cdf_index(uniform, self.probs).astype(self._dtype)


class OneHotCategorical(_InverseCdfSampling, distrax.OneHotCategorical):
    """``distrax.OneHotCategorical`` sampled like :class:`Categorical`; float32 one-hots.

    Build it as distrax (``logits`` or ``probs`` [..., K], and ``dtype``: float32 here by
    default, so that a straight-through gradient can be added to the samples) or with
    :meth:`from_log_probs`.
    """

    def __init__(
        self, logits: Array | None = None, probs: Array | None = None, dtype: Any = jnp.float32
    ):
        super().__init__(logits=logits, probs=probs, dtype=dtype)

    def sample_from_uniform(self, uniform: Array) -> Array:
        """One-hot samples for given uniforms: [...] float32 in [0, 1) -> [..., K] ``dtype``."""
        index = _inverse_cdf_index(uniform, self.probs)
        return jax.nn.one_hot(index, self.num_categories, dtype=self._dtype)


class StraightThroughOneHotCategorical(distrax.straight_through_wrapper(OneHotCategorical)):
    """One-hot samples whose gradient is that of the probabilities (straight-through).

    ``sample(seed=...)`` is distrax's ``straight_through_wrapper`` around
    :class:`OneHotCategorical`. :meth:`sample_from_uniform` applies the same estimator,
    ``sample + (probs - stop_gradient(probs))``, to caller-drawn uniforms, which the wrapper
    cannot take; a test checks that both give the same values and gradients for one key.
    """

    def sample_from_uniform(self, uniform: Array) -> Array:
        """[...] float32 uniforms -> [..., K] float32: the one-hot forward, d/dprobs backward."""
        sample = super().sample_from_uniform(uniform)
        probs = self.probs
        # As distrax: the bracket is exactly 0 forward, so the forward value is the one-hot.
        return sample + (probs - jax.lax.stop_gradient(probs))


def categorical_kl(log_probs_q: Array, log_probs_p: Array) -> Array:
    """KL(q || p) of categoricals given as [..., K] log-probabilities -> [...] nats (distrax)."""
    q, p = Categorical.from_log_probs(log_probs_q), Categorical.from_log_probs(log_probs_p)
    return q.kl_divergence(p)


def categorical_entropy(log_probs: Array) -> Array:
    """Entropy of categoricals given as [..., K] log-probabilities -> [...] nats (distrax)."""
    return Categorical.from_log_probs(log_probs).entropy()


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


def bounded_normal(
    raw_mean: Array, raw_std: Array, min_std: float, max_std: float
) -> distrax.Independent:
    """The diagonal Normal of :func:`bounded_normal_params`, events over the last axis.

    Args:
        raw_mean: [..., A] network outputs.
        raw_std: [..., A] network outputs.
        min_std: lower std bound.
        max_std: upper std bound.

    Returns:
        A distribution with batch shape [...] and event shape [A]: ``log_prob`` and
        ``entropy`` sum over the A action dimensions.
    """
    mean, std = bounded_normal_params(raw_mean, raw_std, min_std, max_std)
    return distrax.Independent(distrax.Normal(mean, std), reinterpreted_batch_ndims=1)
