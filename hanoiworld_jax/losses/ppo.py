"""PPO on imagined rollouts (pure functions; device world).

Time-major arrays throughout: index t of ``reward``/``cont`` is the transition t -> t+1.

- :func:`gae`: generalised advantage estimation with a per-step continue probability
  (the world model's 1 - p(terminal)) multiplying the discount.
- :func:`normalize_advantages`: weighted mean/std normalisation.
- :func:`ppo_loss`: the clipped surrogate, value regression and entropy bonus, each averaged
  with per-sample weights (imagined steps after a predicted termination weigh less).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Array = jax.Array


def gae(
    reward: Array, cont: Array, value: Array, bootstrap: Array, *, discount: float, lam: float
) -> tuple[Array, Array]:
    """Advantages and returns.

    delta_t = r_t + gamma c_t V_{t+1} - V_t;  A_t = delta_t + gamma lambda c_t A_{t+1};
    returns R_t = A_t + V_t (the critic's target).

    Args:
        reward: [H, N] r_t of the step t -> t+1.
        cont: [H, N] continue probability of that step (0: the episode ended at t+1).
        value: [H, N] V(s_t).
        bootstrap: [N] V(s_H).
        discount: gamma.
        lam: lambda.

    Returns:
        (advantages [H, N], returns [H, N]).
    """
    next_value = jnp.concatenate([value[1:], bootstrap[None]], axis=0)
    delta = reward + discount * cont * next_value - value

    def body(carry: Array, inputs: tuple[Array, Array]) -> tuple[Array, Array]:
        delta_t, cont_t = inputs
        adv = delta_t + discount * lam * cont_t * carry
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(bootstrap), (delta, cont), reverse=True)
    return adv, adv + value


def normalize_advantages(adv: Array, weight: Array, eps: float = 1e-8) -> Array:
    """(A - mean) / (std + eps) under weights ``weight`` (same shape)."""
    total = jnp.maximum(jnp.sum(weight), eps)
    mean = jnp.sum(weight * adv) / total
    var = jnp.sum(weight * (adv - mean) ** 2) / total
    return (adv - mean) / (jnp.sqrt(var) + eps)


@dataclasses.dataclass(frozen=True)
class PPOLossConfig:
    """Coefficients of the PPO objective (Robine et al. 2020 / Schulman et al. 2017)."""

    clip: float = 0.1
    """epsilon of the clipped ratio."""
    value_coef: float = 0.5
    """Weight of the value regression."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus."""


def ppo_loss(
    logits: Array,
    value: Array,
    action: Array,
    old_log_prob: Array,
    advantage: Array,
    returns: Array,
    weight: Array,
    cfg: PPOLossConfig,
) -> tuple[Array, dict[str, Array]]:
    """The PPO loss on one minibatch (flat samples).

    Args:
        logits: [M, A] the current policy's logits.
        value: [M] the current critic's values.
        action: [M] int actions taken in the rollout.
        old_log_prob: [M] their log-probabilities under the rollout's policy.
        advantage: [M] (normalised) advantages.
        returns: [M] value targets.
        weight: [M] sample weights (e.g. the predicted probability of still being alive).
        cfg: coefficients.

    Returns:
        (loss [], metrics): loss = -surrogate + value_coef * 0.5 (V - R)^2 - entropy_coef * H,
        each term a weighted mean.
    """
    log_probs = jax.nn.log_softmax(logits)
    log_prob = jnp.take_along_axis(log_probs, action[:, None].astype(jnp.int32), axis=-1)[:, 0]
    ratio = jnp.exp(log_prob - old_log_prob)
    surrogate = jnp.minimum(
        ratio * advantage, jnp.clip(ratio, 1.0 - cfg.clip, 1.0 + cfg.clip) * advantage
    )
    entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)
    total = jnp.maximum(jnp.sum(weight), 1e-8)

    def mean(x: Array) -> Array:
        return jnp.sum(weight * x) / total

    policy_loss = -mean(surrogate)
    value_loss = mean(0.5 * (value - returns) ** 2)
    entropy_mean = mean(entropy)
    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy_mean
    metrics = {
        "ppo/policy_loss": policy_loss,
        "ppo/value_loss": value_loss,
        "ppo/entropy": entropy_mean,
        "ppo/clip_fraction": mean((jnp.abs(ratio - 1.0) > cfg.clip).astype(jnp.float32)),
        "ppo/approx_kl": mean(old_log_prob - log_prob),
    }
    return loss, metrics
