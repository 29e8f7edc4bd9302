"""Actor-critic losses in imagination (device world): data to data, per step ``[N, H]``.

The paper's Algorithm 1 (``alg:actor_critic``), following DreamerV3:

- :func:`lambda_return`: G_t = r_{t+1} + gamma c_{t+1} ((1 - lam) V_{t+1} + lam G_{t+1}),
  G_H = V_H ("Compute lambda-return targets").
- :func:`critic_loss`: -log p_psi(G_t | f_t), two-hot ("Critic update"), and
  :func:`slow_critic_loss`: the same NLL toward the slow (EMA) critic's prediction, DreamerV3's
  regulariser.
- :func:`actor_loss`: REINFORCE, -log pi(a_t|f_t) sg((G_t - V_t) / max(1, S)) - beta H(pi)
  ("Actor update"), with S the return scale of :func:`update_return_scale`.

N is the number of imagination starts (B*T; B*(T//k) with ``start_stride`` k), H the
horizon. Every term is multiplied by a per-step weight (the cumulative predicted continue,
DreamerV3) that callers pass in with its gradient stopped.

Users extend or replace these terms without editing the package: a
:class:`~hanoiworld_jax.losses.extend.LossTerm` receives an :class:`ActorCriticLossInputs` and
returns ``[N, H]`` (see :mod:`hanoiworld_jax.losses.extend`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import flax.struct
import jax
import jax.numpy as jnp

from hanoiworld_jax.losses.extend import scale_names, scale_values
from hanoiworld_jax.nets import dists

Array = jax.Array
LossFn = Callable[[Mapping[str, Array]], Array]
"""``(inputs) -> [N, H]`` per-step loss."""


@flax.struct.dataclass
class ActorCriticLossInputs:
    """What a user actor-critic term (``LossTerm.fn``) receives: batch-major ``[N, H, ...]``.

    N = B*T imagination starts (one per replayed step, row-major over [B, T]; B*(T//k), every
    k-th step, with ``ActorCriticConfig.start_stride`` k), H the horizon;
    index t is imagined step t. Built inside the actor-critic gradient: fields marked "grad
    actor" carry gradients to ``params["actor"]``, "grad critic" to ``params["critic"]``; the
    rest (the world model's predictions included: it is frozen for this update) are constants.

    Attributes:
        feat: [N, H+1, F] imagined features f_0 .. f_H (f_0: the posterior state of the start).
        action: [N, H] int32 (discrete) or [N, H, A] float32 (continuous) imagined actions a_t.
        actor_out: [N, H, A] logits (discrete) or [N, H, 2A] mean and std pre-activations
            (continuous) of the actor at f_0 .. f_{H-1} (grad actor).
        log_prob: [N, H] log pi(a_t|f_t) (grad actor).
        entropy: [N, H] H(pi(.|f_t)) (grad actor).
        critic_logits: [N, H, K] two-hot critic logits at f_0 .. f_{H-1} (grad critic).
        value: [N, H] the critic's mean V(f_t) (constant).
        slow_value: [N, H] the slow (EMA) critic's mean at f_t.
        returns: [N, H] lambda-returns G_t.
        reward: [N, H] predicted r_{t+1} of the state after step t.
        cont: [N, H] predicted continue probability c_{t+1}.
        weight: [N, H] cumulative predicted continue of step t (0 for a terminal start); the
            built-in terms multiply by it, so should a term that ignores steps past an
            imagined termination.
        return_scale: [] S, this update's EMA of the returns' 5th-95th percentile range.
        bins: [K] symlog-space bin centres of the critic.
    """

    feat: Array
    action: Array
    actor_out: Array
    log_prob: Array
    entropy: Array
    critic_logits: Array
    value: Array
    slow_value: Array
    returns: Array
    reward: Array
    cont: Array
    weight: Array
    return_scale: Array
    bins: Array


@dataclasses.dataclass(frozen=True)
class ActorCriticLossScales:
    """Weights of the actor-critic loss terms; field names equal the registry's keys."""

    actor: float = 1.0
    """REINFORCE policy loss with its entropy bonus (alg:actor_critic, "Actor update")."""
    critic: float = 1.0
    """Two-hot NLL of the lambda-returns (alg:actor_critic, "Critic update")."""
    slow_critic: float = 1.0
    """Regulariser toward the slow EMA critic's prediction (DreamerV3, weight 1)."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not value >= 0.0:
                raise ValueError(f"ActorCriticLossScales.{field.name} must be >= 0, got {value}")


def lambda_return(
    reward: Array, cont: Array, value: Array, *, discount: float, lam: float
) -> Array:
    """lambda-returns of alg:actor_critic, computed backwards with ``lax.scan``.

    G_t = r_{t+1} + discount * c_{t+1} * ((1 - lam) * V_{t+1} + lam * G_{t+1}), G_H = V_H.

    Args:
        reward: [B, H]; index t holds r_{t+1}, the reward predicted for the state after step t.
        cont: [B, H]; index t holds c_{t+1}, the continue probability of that state.
        value: [B, H + 1]; V_0 .. V_H.
        discount: gamma (0.997).
        lam: lambda (0.95).

    Returns:
        [B, H] returns G_0 .. G_{H-1}.
    """
    if reward.shape != cont.shape or value.shape[:-1] != reward.shape[:-1]:
        raise ValueError(
            f"lambda_return wants reward, cont [B, H] and value [B, H+1]; got reward "
            f"{reward.shape}, cont {cont.shape}, value {value.shape}"
        )
    if value.shape[-1] != reward.shape[-1] + 1:
        raise ValueError(
            f"value must have one more step than reward (bootstrap V_H): got value "
            f"{value.shape} for reward {reward.shape}"
        )
    disc = discount * cont
    # Everything that does not depend on G_{t+1} is computed in one vectorised pass.
    base = reward + disc * (1.0 - lam) * value[:, 1:]

    def step(next_return, inputs):
        base_t, disc_t = inputs
        ret = base_t + disc_t * lam * next_return
        return ret, ret

    _, returns = jax.lax.scan(
        step, value[:, -1], (jnp.swapaxes(base, 0, 1), jnp.swapaxes(disc, 0, 1)), reverse=True
    )
    return jnp.swapaxes(returns, 0, 1)


def update_return_scale(
    scale: Array, returns: Array, *, rate: float, low: float, high: float
) -> Array:
    """EMA of the returns' percentile range (DreamerV3 return normalisation).

    Args:
        scale: [] the current EMA of P_high(G) - P_low(G) (starts at 0).
        returns: [N, H] lambda-returns of this update.
        rate: EMA rate (0.01).
        low: lower percentile in [0, 100] (5).
        high: upper percentile in [0, 100] (95).

    Returns:
        [] the updated EMA; divide advantages by max(1, it) (:func:`actor_loss`).
    """
    flat = jax.lax.stop_gradient(returns).reshape(-1)
    quantiles = jnp.quantile(flat, jnp.array([low / 100.0, high / 100.0]))
    return (1.0 - rate) * scale + rate * (quantiles[1] - quantiles[0])


def actor_loss(
    log_prob: Array,
    entropy: Array,
    returns: Array,
    value: Array,
    return_scale: Array,
    weight: Array,
    *,
    entropy_coef: float,
) -> Array:
    """REINFORCE loss of alg:actor_critic: -(log pi(a_t|f_t) A_t + beta H(pi(.|f_t))).

    A_t = sg((G_t - V_t) / max(1, S)): the advantage with the critic as baseline, scaled by
    DreamerV3's return normalisation (the floor at 1 avoids amplifying noise in sparse-reward
    tasks). Returns, values and weights carry no gradient.

    Args:
        log_prob: [N, H] log pi(a_t|f_t) of the imagined actions (the only gradient path).
        entropy: [N, H] H(pi(.|f_t)).
        returns: [N, H] lambda-returns G_t.
        value: [N, H] critic predictions V_t.
        return_scale: [] S, the EMA of the returns' 5th-95th percentile range.
        weight: [N, H] cumulative predicted continue of each imagined step.
        entropy_coef: beta (3e-4).

    Returns:
        [N, H] per-step loss.
    """
    advantage = (returns - value) / jnp.maximum(1.0, return_scale)
    advantage = jax.lax.stop_gradient(advantage)
    loss = -(log_prob * advantage + entropy_coef * entropy)
    return jax.lax.stop_gradient(weight) * loss


def critic_loss(logits: Array, returns: Array, weight: Array, bins: Array) -> Array:
    """Two-hot NLL of the lambda-returns, -log p_psi(G_t|f_t) (alg:actor_critic).

    Args:
        logits: [N, H, K] critic outputs at f_0 .. f_{H-1}.
        returns: [N, H] lambda-returns (targets; gradient stopped).
        weight: [N, H] cumulative predicted continue.
        bins: [K] symlog-space bins.

    Returns:
        [N, H] per-step loss.
    """
    nll = dists.twohot_nll(logits, jax.lax.stop_gradient(returns), bins)
    return jax.lax.stop_gradient(weight) * nll


def slow_critic_loss(logits: Array, slow_value: Array, weight: Array, bins: Array) -> Array:
    """Two-hot NLL toward the slow EMA critic's prediction (DreamerV3's critic regulariser).

    Args:
        logits: [N, H, K] fast critic outputs.
        slow_value: [N, H] the slow critic's predicted values (targets; gradient stopped).
        weight: [N, H] cumulative predicted continue.
        bins: [K] symlog-space bins.

    Returns:
        [N, H] per-step loss.
    """
    nll = dists.twohot_nll(logits, jax.lax.stop_gradient(slow_value), bins)
    return jax.lax.stop_gradient(weight) * nll


def make_actor_critic_losses(*, bins: Array, entropy_coef: float) -> dict[str, LossFn]:
    """The registry of named actor-critic losses.

    Each entry maps ``inputs`` to an ``[N, H]`` loss; ``inputs`` holds ``log_prob``,
    ``entropy``, ``returns``, ``value``, ``slow_value``, ``weight`` [N, H], ``critic_logits``
    [N, H, K] and ``return_scale`` [].
    (The RSSM agent passes these time-major, [H, N]: every built-in term is elementwise and
    then averaged, so the order does not matter. User terms get a batch-major
    :class:`ActorCriticLossInputs`.)

    Args:
        bins: [K] value bins (symlog space).
        entropy_coef: beta of the actor's entropy bonus.

    Returns:
        ``{name: loss_fn}`` with the field names of :class:`ActorCriticLossScales`.
    """
    return {
        "actor": lambda x: actor_loss(
            x["log_prob"],
            x["entropy"],
            x["returns"],
            x["value"],
            x["return_scale"],
            x["weight"],
            entropy_coef=entropy_coef,
        ),
        "critic": lambda x: critic_loss(x["critic_logits"], x["returns"], x["weight"], bins),
        "slow_critic": lambda x: slow_critic_loss(
            x["critic_logits"], x["slow_value"], x["weight"], bins
        ),
    }


def actor_critic_loss(
    losses: Mapping[str, LossFn],
    scales: ActorCriticLossScales | Mapping[str, float],
    inputs: Mapping[str, Array],
) -> tuple[Array, dict[str, Array]]:
    """Weighted sum of the actor-critic losses, mean over steps, and ``loss/<name>`` metrics.

    The actor term depends only on actor parameters and the critic terms only on critic
    parameters, so one gradient of this scalar gives both networks their own gradients.

    Args:
        losses: the registry (:func:`make_actor_critic_losses`, possibly extended by
            :func:`~hanoiworld_jax.losses.extend.extend_registry`).
        scales: weights; fields (or, for a mapping, keys) must equal the registry keys.
        inputs: see :func:`make_actor_critic_losses`.

    Returns:
        (scalar total, metrics).
    """
    names = set(scale_names(scales))
    if set(losses) != names:
        raise ValueError(
            f"loss registry keys {sorted(losses)} do not match ActorCriticLossScales fields "
            f"{sorted(names)}"
        )
    weights = scale_values(scales)
    total = jnp.zeros(())
    metrics: dict[str, Array] = {}
    for name, fn in losses.items():
        value = jnp.mean(fn(inputs))
        metrics[f"loss/{name}"] = value
        total = total + weights[name] * value
    return total, metrics


__all__ = [
    "ActorCriticLossInputs",
    "ActorCriticLossScales",
    "actor_critic_loss",
    "actor_loss",
    "critic_loss",
    "lambda_return",
    "make_actor_critic_losses",
    "slow_critic_loss",
    "update_return_scale",
]
