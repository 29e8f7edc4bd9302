"""Heads on the RSSM feature f = (h, z), and the actor's distributions (device world: pure).

- :class:`TwoHotHead`: reward and critic, logits over symlog-spaced bins (zero-initialised
  output, so both start by predicting 0).
- :class:`ContinueHead`: a Bernoulli logit for c_t (``eq:continue_predictor``).
- :class:`EmbeddingDecoder`: HanoiWorld's decoder of the frozen encoder's embedding (predicts
  symlog(x); the loss is ``losses.world_model.symlog_mse``).
- :class:`Actor`: raw policy outputs; :func:`policy_distribution` turns them into a distrax
  distribution, the discrete categorical (1% unimix) or the continuous bounded normal (tanh
  mean, std in [min_std, max_std]); :func:`policy_sample`, :func:`policy_log_prob`,
  :func:`policy_entropy` and :func:`policy_mode` evaluate it.
"""

from __future__ import annotations

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.agents.config import ActionSpec, ActorCriticConfig
from hanoiworld_jax.nets import dists
from hanoiworld_jax.nets.layers import MLP

Array = jax.Array


class TwoHotHead(nn.Module):
    """MLP -> logits over ``bins`` two-hot bins.

    Attributes:
        bins: number of bins K.
        units: hidden width.
        layers: hidden layers.
    """

    bins: int
    units: int
    layers: int

    @nn.compact
    def __call__(self, feat: Array) -> Array:
        """[..., F] -> [..., K] logits."""
        return MLP(self.bins, self.units, self.layers, zero_init_output=True, name="mlp")(feat)


class ContinueHead(nn.Module):
    """MLP -> one logit of p(c_t = 1 | h_t, z_t).

    Attributes:
        units: hidden width.
        layers: hidden layers.
        skip: leading features left out (``WorldModelConfig.cont_reads = "stoch"`` passes D:
            the head then reads z_t alone, not h_t).
    """

    units: int
    layers: int
    skip: int = 0

    @nn.compact
    def __call__(self, feat: Array) -> Array:
        """[..., F] -> [...] logits."""
        return MLP(1, self.units, self.layers, name="mlp")(feat[..., self.skip :])[..., 0]


class EmbeddingDecoder(nn.Module):
    """MLP -> the predicted symlog(embedding).

    Attributes:
        embed_dim: E.
        units: hidden width.
        layers: hidden layers.
    """

    embed_dim: int
    units: int
    layers: int

    @nn.compact
    def __call__(self, feat: Array) -> Array:
        """[..., F] -> [..., E]."""
        return MLP(self.embed_dim, self.units, self.layers, name="mlp")(feat)


class Actor(nn.Module):
    """MLP -> raw policy outputs: [..., A] logits (discrete) or [..., 2A] (continuous).

    The output layer starts at zero: a uniform (discrete) or zero-mean, wide (continuous)
    policy, and no early gradient spikes (DreamerV3 scales it to 1%).

    Attributes:
        spec: the action space.
        units: hidden width.
        layers: hidden layers.
    """

    spec: ActionSpec
    units: int
    layers: int

    @nn.compact
    def __call__(self, feat: Array) -> Array:
        """[..., F] -> [..., A] or [..., 2A]."""
        out_dim = self.spec.size if self.spec.discrete else 2 * self.spec.size
        return MLP(out_dim, self.units, self.layers, zero_init_output=True, name="mlp")(feat)


def policy_distribution(
    raw: Array, spec: ActionSpec, cfg: ActorCriticConfig
) -> distrax.Distribution:
    """pi(.|f) as a distrax distribution: raw [..., A] or [..., 2A] -> batch shape [...].

    Discrete: :class:`dists.Categorical` of int32 indices over the unimix'd logits (samples by
    inverse CDF). Continuous: :func:`dists.bounded_normal`, events over the A dimensions.
    """
    if spec.discrete:
        log_probs = dists.unimix_log_probs(raw, cfg.unimix)
        return dists.Categorical.from_log_probs(log_probs, dtype=jnp.int32)
    raw_mean, raw_std = jnp.split(raw, 2, axis=-1)
    return dists.bounded_normal(raw_mean, raw_std, cfg.min_std, cfg.max_std)


def policy_sample(
    raw: Array, key: Array, spec: ActionSpec, cfg: ActorCriticConfig
) -> tuple[Array, Array]:
    """Sample actions from the actor's outputs.

    Args:
        raw: [N, A] (discrete) or [N, 2A] (continuous) :class:`Actor` outputs.
        key: PRNG key.
        spec: action space.
        cfg: actor settings (unimix, std bounds).

    Returns:
        (action vector [N, A] for the dynamics: one-hot, or the sample clipped to [-1, 1];
        the sample itself for :func:`policy_log_prob`: int32 [N] or float32 [N, A] unclipped).
    """
    sample = policy_distribution(raw, spec, cfg).sample(seed=key)
    if spec.discrete:
        return jax.nn.one_hot(sample, spec.size, dtype=jnp.float32), sample
    return jnp.clip(sample, -1.0, 1.0), sample


def policy_mode(raw: Array, spec: ActionSpec, cfg: ActorCriticConfig) -> tuple[Array, Array]:
    """The greedy action, in the same ``(vector, sample)`` form as :func:`policy_sample`."""
    mode = policy_distribution(raw, spec, cfg).mode()
    if spec.discrete:
        return jax.nn.one_hot(mode, spec.size, dtype=jnp.float32), mode
    return mode, mode


def policy_log_prob(raw: Array, sample: Array, spec: ActionSpec, cfg: ActorCriticConfig) -> Array:
    """log pi(a|f): raw [..., A or 2A], sample [...] int32 or [..., A] -> [...]."""
    return policy_distribution(raw, spec, cfg).log_prob(sample)


def policy_entropy(raw: Array, spec: ActionSpec, cfg: ActorCriticConfig) -> Array:
    """H(pi(.|f)): raw [..., A or 2A] -> [...]."""
    return policy_distribution(raw, spec, cfg).entropy()
