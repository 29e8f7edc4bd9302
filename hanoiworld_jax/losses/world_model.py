"""World-model losses (device world): data to data, per step ``[B, T]``.

The paper's "RSSM-dynamic model training" (DreamerV3):

- ``eq:L_pred``  L_pred = -log p(x_t|z_t,h_t) - log p(r_t|z_t,h_t) - log p(c_t|z_t,h_t): the
  registry's ``decoder``, ``reward`` and ``continuation`` terms.
- ``eq:continuation_loss`` the continue term is a binary cross-entropy.
- ``eq:L_dyn``  L_dyn = max(1, KL(sg(q(z_t|h_t,x_t)) || p(z_t|h_t))): ``dynamics``.
- ``eq:L_rep``  L_rep = max(1, KL(q(z_t|h_t,x_t) || sg(p(z_t|h_t)))): ``representation``.
- L_model = L_pred + 0.5 L_dyn + 0.1 L_rep (:class:`WorldModelLossScales`).

NOT the paper's, off by default (scale 0): ``reward_prior`` and ``continuation_prior``, the
reward and continue terms again from the prior's features (h_t, z_t ~ p(z_t|h_t)), the
features imagination gives the heads. The paper's heads learn only from the posterior, which
has seen o_t: a crash that is plain in o_t can stay unforeseen by the prior that the
actor-critic imagines with. At scale 0 they are still reported (``loss/reward_prior``: how well
imagination one step ahead knows the reward) and get no gradient.

Every loss here receives network outputs and targets and never calls a network. A registry of
named losses (:func:`make_world_model_losses`) pairs with :class:`WorldModelLossScales`, whose
field names must equal the registry keys; :func:`world_model_loss` reports ``loss/<name>`` plus
``loss/kl`` (the raw KL(q || p), no free bits) and ``loss/model`` (the weighted total): the six
curves of the paper's appendix and the embedding decoder's.

Users extend or replace these terms without editing the package: a
:class:`~hanoiworld_jax.losses.extend.LossTerm` receives a :class:`WorldModelLossInputs` and
returns ``[B, T]`` (see :mod:`hanoiworld_jax.losses.extend`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from hanoiworld_jax.losses.extend import scale_names, scale_values
from hanoiworld_jax.nets import dists

Array = jax.Array
LossFn = Callable[[Mapping[str, Array], Mapping[str, Array]], Array]
"""``(outputs, targets) -> [B, T]`` per-step loss."""


@flax.struct.dataclass
class WorldModelLossInputs:
    """What a user world-model term (``LossTerm.fn``) receives: batch-major ``[B, T, ...]``.

    Built once per world-model loss evaluation, inside the world model's gradient: the fields
    marked "grad" carry gradients to the world-model parameters (``params["world_model"]``:
    the observation model, the RSSM, the reward and continue heads); the rest are data.

    Attributes:
        batch: the replayed :class:`~hanoiworld_jax.types.Batch` as passed to the train step
            (``action``, ``reward``, ``is_first``, ``is_last``, ``is_terminal`` [B, T], the
            observation under the observation model's key, and any extra keys).
        obs: [B, T, *obs_shape] the observation (HanoiWorld: the embedding [B, T, E]; pixels:
            uint8 frames [B, T, 64, 64, 3]); the decoder's target.
        embed: [B, T, E'] float32, the observation model's encoding the posterior reads
            (identity on HanoiWorld's embedding; the CNN's output for pixels: grad).
        deter: [B, T, D] posterior GRU states h_t (grad).
        stoch: [B, T, S, K] straight-through one-hot posterior samples z_t (grad).
        feat: [B, T, D + S*K] features f_t = (h_t, z_t) the heads read (grad).
        post_log_probs: [B, T, S, K] log q(z_t|h_t, x_t) (grad).
        prior_log_probs: [B, T, S, K] log p(z_t|h_t) (grad).
        decoded: the decoder's prediction from f_t (HanoiWorld: [B, T, E] symlog embedding;
            pixels: [B, T, 64, 64, 3] in [-0.5, 0.5] space) (grad).
        reward_logits: [B, T, K_r] two-hot reward logits over ``bins`` (grad).
        cont_logit: [B, T] continue logit (grad).
        prior_feat: [B, T, D + S*K] features (h_t, z_t) with z_t a straight-through one-hot
            sample of the prior p(z_t|h_t): what imagination feeds the heads (grad).
        prior_reward_logits: [B, T, K_r] the reward head on ``prior_feat`` (grad).
        prior_cont_logit: [B, T] the continue head on ``prior_feat`` (grad).
        reward: [B, T] float32 observed rewards r_t (the reward term's target).
        cont: [B, T] float32 targets c_t = 1 - is_terminal_t.
        is_first: [B, T] bool, o_t starts an episode (the RSSM state was reset there).
        bins: [K_r] symlog-space bin centres of the reward head.
    """

    batch: Mapping[str, Array]
    obs: Array
    embed: Array
    deter: Array
    stoch: Array
    feat: Array
    post_log_probs: Array
    prior_log_probs: Array
    decoded: Any
    reward_logits: Array
    cont_logit: Array
    prior_feat: Array
    prior_reward_logits: Array
    prior_cont_logit: Array
    reward: Array
    cont: Array
    is_first: Array
    bins: Array


@dataclasses.dataclass(frozen=True)
class WorldModelLossScales:
    """Weights of the world-model loss terms; field names equal the registry's keys."""

    decoder: float = 1.0
    """-log p(x|h,z), the observation (embedding or pixel) term of eq:L_pred."""
    reward: float = 1.0
    """-log p(r|h,z), two-hot reward term of eq:L_pred."""
    continuation: float = 1.0
    """-log p(c|h,z), eq:continuation_loss (BCE), the continue term of eq:L_pred."""
    dynamics: float = 0.5
    """eq:L_dyn (DreamerV3 2023 and the paper: 0.5)."""
    representation: float = 0.1
    """eq:L_rep (0.1)."""
    reward_prior: float = 0.0
    """NOT the paper's (0: reported, no gradient): the reward term from the prior's features
    (h_t, z_t ~ p(z_t|h_t)), so that imagination foresees the reward of o_t from o_{<t}."""
    continuation_prior: float = 0.0
    """NOT the paper's (0: reported, no gradient): the continue term from the prior's features,
    so that imagination foresees a crash one step before the posterior sees it."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not value >= 0.0:
                raise ValueError(f"WorldModelLossScales.{field.name} must be >= 0, got {value}")


def symlog_mse(prediction: Array, target: Array) -> Array:
    """Symlog squared error summed over the feature axis: -log p(x|h,z) up to constants.

    The embedding decoder's term of eq:L_pred for HanoiWorld: the decoder predicts symlog(x)
    and the squared error is summed over the E embedding features (DreamerV3 sums over vector
    dimensions; a unit-variance Gaussian's -log p is half of it plus a constant).

    Args:
        prediction: [B, T, E] decoder outputs (in symlog space).
        target: [B, T, E] observed embeddings (raw).

    Returns:
        [B, T] per-step loss.
    """
    return jnp.sum((prediction - dists.symlog(target)) ** 2, axis=-1)


def reward_loss(logits: Array, reward: Array, bins: Array) -> Array:
    """Two-hot NLL of the reward, -log p(r_t|z_t,h_t) in eq:L_pred.

    Args:
        logits: [B, T, K] reward head outputs.
        reward: [B, T] observed rewards r_t.
        bins: [K] symlog-space bin centres.

    Returns:
        [B, T] per-step loss.
    """
    return dists.twohot_nll(logits, reward, bins)


def continuation_loss(logit: Array, cont: Array) -> Array:
    """eq:continuation_loss: -[c log c_hat + (1 - c) log(1 - c_hat)], c_hat = sigmoid(logit).

    Computed from the logit (log-sigmoid) so that confident predictions stay finite.

    Args:
        logit: [B, T] continue head outputs.
        cont: [B, T] targets c_t = 1 - is_terminal_t in {0, 1}.

    Returns:
        [B, T] per-step loss.
    """
    return -(cont * jax.nn.log_sigmoid(logit) + (1.0 - cont) * jax.nn.log_sigmoid(-logit))


def kl_divergence(post_log_probs: Array, prior_log_probs: Array) -> Array:
    """KL(q || p) of the stochastic state, summed over its S categoricals.

    Args:
        post_log_probs: [B, T, S, K] log q(z_t|h_t,x_t).
        prior_log_probs: [B, T, S, K] log p(z_t|h_t).

    Returns:
        [B, T] KL in nats.
    """
    return jnp.sum(dists.categorical_kl(post_log_probs, prior_log_probs), axis=-1)


def dynamics_loss(post_log_probs: Array, prior_log_probs: Array, free_bits: float) -> Array:
    """eq:L_dyn: max(free_bits, KL(sg(q) || p)); trains the prior toward the posterior only.

    Args:
        post_log_probs: [B, T, S, K] posterior log-probabilities (gradient stopped here).
        prior_log_probs: [B, T, S, K] prior log-probabilities.
        free_bits: the floor (1 nat in the paper); below it the term has no gradient.

    Returns:
        [B, T] per-step loss.
    """
    kl = kl_divergence(jax.lax.stop_gradient(post_log_probs), prior_log_probs)
    return jnp.maximum(kl, free_bits)


def representation_loss(post_log_probs: Array, prior_log_probs: Array, free_bits: float) -> Array:
    """eq:L_rep: max(free_bits, KL(q || sg(p))); trains the posterior toward the prior only.

    Args:
        post_log_probs: [B, T, S, K] posterior log-probabilities.
        prior_log_probs: [B, T, S, K] prior log-probabilities (gradient stopped here).
        free_bits: the floor (1 nat in the paper).

    Returns:
        [B, T] per-step loss.
    """
    kl = kl_divergence(post_log_probs, jax.lax.stop_gradient(prior_log_probs))
    return jnp.maximum(kl, free_bits)


def make_world_model_losses(
    *,
    bins: Array,
    free_bits: float,
    decoder_loss: Callable[[Array, Array], Array] = symlog_mse,
) -> dict[str, LossFn]:
    """The registry of named world-model losses.

    Each entry maps ``(outputs, targets)`` to a ``[B, T]`` loss. ``outputs`` holds
    ``decoded`` (whatever the observation model's decoder emits), ``reward_logits`` [B,T,K],
    ``cont_logit`` [B,T], ``post_log_probs`` and ``prior_log_probs`` [B,T,S,K],
    ``prior_reward_logits`` [B,T,K] and ``prior_cont_logit`` [B,T] (the heads on the prior's
    features); ``targets``
    holds ``obs`` (the observation model's target), ``reward`` [B,T] and ``cont`` [B,T].

    Args:
        bins: [K] reward bins (symlog space).
        free_bits: KL floor of eq:L_dyn and eq:L_rep.
        decoder_loss: the observation model's ``(decoded, obs) -> [B, T]`` -log p(x|h,z)
            (:func:`symlog_mse` for HanoiWorld's embeddings; a pixel model passes its own).

    Returns:
        ``{name: loss_fn}`` with the field names of :class:`WorldModelLossScales`.
    """
    return {
        "decoder": lambda out, tgt: decoder_loss(out["decoded"], tgt["obs"]),
        "reward": lambda out, tgt: reward_loss(out["reward_logits"], tgt["reward"], bins),
        "continuation": lambda out, tgt: continuation_loss(out["cont_logit"], tgt["cont"]),
        "dynamics": lambda out, tgt: dynamics_loss(
            out["post_log_probs"], out["prior_log_probs"], free_bits
        ),
        "representation": lambda out, tgt: representation_loss(
            out["post_log_probs"], out["prior_log_probs"], free_bits
        ),
        "reward_prior": lambda out, tgt: reward_loss(
            out["prior_reward_logits"], tgt["reward"], bins
        ),
        "continuation_prior": lambda out, tgt: continuation_loss(
            out["prior_cont_logit"], tgt["cont"]
        ),
    }


def check_scales_match(losses: Mapping[str, LossFn], scales: object) -> None:
    """Raise ValueError unless the registry keys equal the scales' names.

    ``scales`` is the scales dataclass (its field names) or, for a registry extended with user
    terms, a ``{name: scale}`` mapping (its keys).
    """
    names = set(scale_names(scales))
    if set(losses) != names:
        raise ValueError(
            f"loss registry keys {sorted(losses)} do not match {type(scales).__name__} fields "
            f"{sorted(names)}: add a scale for every registered loss (and a loss for every scale)"
        )


def world_model_loss(
    losses: Mapping[str, LossFn],
    scales: WorldModelLossScales | Mapping[str, float],
    outputs: Mapping[str, Array],
    targets: Mapping[str, Array],
) -> tuple[Array, dict[str, Array]]:
    """L_model = sum_name scale_name * loss_name per step, and its metrics.

    A term of scale 0 is reported and stopped from the gradient, so that it costs no backward
    pass and leaves the gradients exactly those of the other terms.

    Args:
        losses: the registry (:func:`make_world_model_losses`, possibly extended by
            :func:`~hanoiworld_jax.losses.extend.extend_registry`).
        scales: weights; fields (or, for a mapping, keys) must equal the registry keys.
        outputs: network outputs, see :func:`make_world_model_losses`.
        targets: targets, see :func:`make_world_model_losses`.

    Returns:
        (total [B, T], metrics) with scalar means ``loss/<name>``, ``loss/kl`` (raw KL(q||p)) and
        ``loss/model`` (mean of total).
    """
    check_scales_match(losses, scales)
    weights = scale_values(scales)
    total = None
    metrics: dict[str, Array] = {}
    for name, fn in losses.items():
        value = fn(outputs, targets)
        if isinstance(weights[name], (int, float)) and weights[name] == 0.0:
            value = jax.lax.stop_gradient(value)
        metrics[f"loss/{name}"] = jnp.mean(value)
        weighted = weights[name] * value
        total = weighted if total is None else total + weighted
    metrics["loss/kl"] = jnp.mean(
        kl_divergence(outputs["post_log_probs"], outputs["prior_log_probs"])
    )
    metrics["loss/model"] = jnp.mean(total)
    return total, metrics


def default_world_model_losses(bins: Array, free_bits: float) -> dict[str, LossFn]:
    """HanoiWorld's registry: :func:`make_world_model_losses` with the symlog-MSE decoder."""
    return make_world_model_losses(bins=bins, free_bits=free_bits, decoder_loss=symlog_mse)


__all__ = [
    "LossFn",
    "WorldModelLossInputs",
    "WorldModelLossScales",
    "check_scales_match",
    "continuation_loss",
    "default_world_model_losses",
    "dynamics_loss",
    "kl_divergence",
    "make_world_model_losses",
    "representation_loss",
    "reward_loss",
    "symlog_mse",
    "world_model_loss",
]
