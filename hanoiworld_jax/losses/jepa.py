"""JEPA losses for the HanoiWorld encoder stage and V-JEPA backbone pretraining (device world).

Pure functions, data to data: they receive network outputs and targets and never call a
network. Equation labels refer to the paper's LaTeX source ("Encoder Training" and
"V-JEPA 2 Based Encoder"):

- ``eq:jepa_loss``  L_align = || P_phi(Delta_y, E_theta(x)) - sg(E_theta_bar(y)) ||_1 on the
  masked patches (:func:`masked_l1_loss`).
- ``eq:var``        L_var = 1/D sum_d max(0, 1 - sqrt(Var(z_:,d) + eps)) (:func:`variance_loss`).
- ``eq:covar``      L_cov = 1/D sum_{i != j} Cov(z)_ij^2 (:func:`covariance_loss`).
- ``eq:covar_mat``  Cov(z) = 1/(BN - 1) (z - z_bar)^T (z - z_bar) (:func:`covariance_matrix`).
- L_encoder = alpha L_align + beta L_var + gamma L_cov with (alpha, beta, gamma) = (1.0, 1.0, 0.1)
  (:func:`encoder_loss`, :class:`EncoderLossScales`).

:func:`vjepa_l1_loss` is the V-JEPA pretraining objective (L1 between the predictor's outputs
and layer-normed target-encoder tokens at the target positions).

Users extend or replace the L_encoder terms of the head stage without editing the package: a
:class:`~hanoiworld_jax.losses.extend.LossTerm` receives an :class:`EncoderLossInputs` and
returns ``[]`` or ``[B]`` (see :mod:`hanoiworld_jax.losses.extend`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import flax.struct
import jax
import jax.numpy as jnp

from hanoiworld_jax.losses.extend import scale_names, scale_values

Array = jax.Array

VARIANCE_EPS = 1e-4
"""eps in ``eq:var`` (the paper sets 1e-4)."""


def masked_l1_loss(prediction: Array, target: Array, mask: Array) -> Array:
    """L1 alignment on masked patches (``eq:jepa_loss``).

    The norm is averaged, as V-JEPA does, over the masked tokens and the channels so that the
    scale does not depend on the mask ratio or on D: ``sum(|p - t| * m) / (sum(m) * D)``.
    The caller passes ``target`` already stop-gradiented (the teacher's tokens); this function
    applies ``stop_gradient`` again so the teacher can never receive a gradient through it.

    Args:
        prediction: ``[B, N, D]`` float, the student's predicted tokens.
        target: ``[B, N, D]`` float, the teacher's tokens of the full frame.
        mask: ``[B, N]`` bool or float, True (1) where the patch was masked in the student's
            view. Only these positions enter the loss.

    Returns:
        Scalar float32 loss. Zero when no token is masked.
    """
    if prediction.shape != target.shape:
        raise ValueError(
            f"prediction {prediction.shape} and target {target.shape} must have the same shape"
        )
    if mask.shape != prediction.shape[:-1]:
        raise ValueError(
            f"mask {mask.shape} must be prediction.shape[:-1] = {prediction.shape[:-1]}"
        )
    # sg(E_theta_bar(y)) in eq:jepa_loss: the teacher is updated only by EMA.
    target = jax.lax.stop_gradient(target)
    weight = mask.astype(prediction.dtype)[..., None]
    total = jnp.sum(jnp.abs(prediction - target) * weight)
    count = jnp.sum(weight) * prediction.shape[-1]
    return total / jnp.maximum(count, 1.0)


def _flatten_embeddings(embeddings: Array) -> Array:
    """``[..., D] -> [M, D]`` (the paper's z-tilde: batch and token axes flattened)."""
    if embeddings.ndim < 2:
        raise ValueError(f"embeddings need shape [..., M, D], got {embeddings.shape}")
    flat = embeddings.reshape(-1, embeddings.shape[-1])
    if flat.shape[0] < 2:
        raise ValueError(
            f"variance/covariance need at least 2 samples after flattening, got {flat.shape[0]}"
        )
    return flat


def variance_loss(embeddings: Array, eps: float = VARIANCE_EPS) -> Array:
    """VICReg variance hinge (``eq:var``).

    ``1/D sum_d max(0, 1 - sqrt(Var(z_:,d) + eps))`` with the unbiased variance (``1/(M-1)``,
    the same normalisation as ``eq:covar_mat``) over all ``M = B*N`` flattened embeddings.

    Args:
        embeddings: ``[..., D]`` float, e.g. ``[B, N, D]`` student embeddings; all leading axes
            are flattened into samples.
        eps: the stability constant inside the square root.

    Returns:
        Scalar float32 loss in ``[0, 1 - sqrt(eps)]``.
    """
    z = _flatten_embeddings(embeddings)
    std = jnp.sqrt(jnp.var(z, axis=0, ddof=1) + eps)
    return jnp.mean(jax.nn.relu(1.0 - std))


def covariance_matrix(embeddings: Array) -> Array:
    """Sample covariance of flattened embeddings (``eq:covar_mat``).

    ``Cov = 1/(M - 1) (z - z_bar)^T (z - z_bar)`` with ``M = B*N`` and ``z_bar`` the mean
    over the M samples.

    Args:
        embeddings: ``[..., D]`` float; leading axes are flattened into M samples.

    Returns:
        ``[D, D]`` float32 covariance matrix.
    """
    z = _flatten_embeddings(embeddings)
    centred = z - jnp.mean(z, axis=0, keepdims=True)
    return centred.T @ centred / (z.shape[0] - 1)


def covariance_loss(embeddings: Array) -> Array:
    """VICReg covariance penalty (``eq:covar``): off-diagonal squares of Cov divided by D.

    Args:
        embeddings: ``[..., D]`` float; leading axes are flattened into samples.

    Returns:
        Scalar float32 loss ``1/D sum_{i != j} Cov_ij^2``.
    """
    cov = covariance_matrix(embeddings)
    dim = cov.shape[0]
    off_diagonal = cov * (1.0 - jnp.eye(dim, dtype=cov.dtype))
    return jnp.sum(off_diagonal**2) / dim


@dataclasses.dataclass(frozen=True)
class EncoderLossScales:
    """Weights (alpha, beta, gamma) of L_encoder; keys match :data:`ENCODER_LOSSES`."""

    align: float = 1.0
    """alpha: weight of the L1 alignment on masked patches (eq:jepa_loss)."""
    var: float = 1.0
    """beta: weight of the VICReg variance hinge (eq:var)."""
    cov: float = 0.1
    """gamma: weight of the VICReg covariance penalty (eq:covar)."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not value >= 0.0:
                raise ValueError(f"EncoderLossScales.{field.name} must be >= 0, got {value}")


@flax.struct.dataclass
class EncoderLossInputs:
    """What a user encoder-head term (``LossTerm.fn``) receives (the head stage's L_encoder).

    Built inside the head's gradient: ``prediction`` carries gradients to the student head
    (bottleneck, mask token, spatial predictor); the teacher and the frozen backbone's tokens
    are constants. The built-in terms are batch statistics (scalars); a user term returns a
    scalar ``[]`` or a per-frame ``[B]``, which is averaged.

    Attributes:
        prediction: [B, N, D] the student's predicted tokens at every position (grad).
        target: [B, N, D] the EMA teacher bottleneck's tokens of the full frame.
        mask: [B, N] bool, True where the patch was masked in the student's view (the cells
            the L1 alignment scores).
        tokens: [B, N, C] the student's input: frozen-backbone tokens of the visible patches
            (zeros at masked positions).
        full_tokens: [B, N, C] frozen-backbone tokens of the full frame (the teacher's view).
        grid: ``(h, w)`` token grid, ``h * w = N`` (static).

    With the head objective "next" (``HeadTrainConfig.objective``, not the paper's) the
    teacher's view is the next frame: ``target`` and ``full_tokens`` are o_{t+1}'s, ``tokens``
    are o_t's whole tokens, and ``mask`` is all True (every cell is scored).
    """

    prediction: Array
    target: Array
    mask: Array
    tokens: Array
    full_tokens: Array
    grid: tuple[int, int] = flax.struct.field(pytree_node=False, default=(0, 0))


def _align_term(prediction: Array, target: Array, mask: Array) -> Array:
    return masked_l1_loss(prediction, target, mask)


def _var_term(prediction: Array, target: Array, mask: Array) -> Array:
    del target, mask  # VICReg terms regularise the student's embeddings only.
    return variance_loss(prediction)


def _cov_term(prediction: Array, target: Array, mask: Array) -> Array:
    del target, mask
    return covariance_loss(prediction)


ENCODER_LOSSES: dict[str, Callable[[Array, Array, Array], Array]] = {
    "align": _align_term,
    "var": _var_term,
    "cov": _cov_term,
}
"""Named terms of L_encoder, each ``(prediction, target, mask) -> scalar``."""


def encoder_loss(
    prediction: Array,
    target: Array,
    mask: Array,
    scales: EncoderLossScales | Mapping[str, float] = EncoderLossScales(),
    losses: Mapping[str, Callable[[Array, Array, Array], Array]] | None = None,
) -> tuple[Array, dict[str, Array]]:
    """L_encoder = alpha L_align + beta L_var + gamma L_cov ("Encoder Training").

    Args:
        prediction: ``[B, N, D]`` the student spatial predictor's output for every token.
        target: ``[B, N, D]`` the EMA teacher bottleneck's tokens of the full frame.
        mask: ``[B, N]`` bool, True where the student's view was masked.
        scales: the term weights; defaults are the paper's (1.0, 1.0, 0.1). With ``losses``
            extended by user terms, a ``{name: scale}`` mapping with the same keys.
        losses: the registry, ``{name: (prediction, target, mask) -> scalar}``; None is
            :data:`ENCODER_LOSSES` (extended by
            :func:`~hanoiworld_jax.losses.extend.extend_registry` for user terms).

    Returns:
        ``(total, metrics)``: scalar total loss and ``{"loss/align", "loss/var", "loss/cov",
        "loss/total"}`` scalars (unweighted terms, weighted total), plus ``loss/<name>`` of
        every further registry entry.
    """
    losses = ENCODER_LOSSES if losses is None else losses
    if set(losses) != set(scale_names(scales)):
        raise ValueError(
            f"encoder loss registry keys {sorted(losses)} do not match the scales "
            f"{sorted(scale_names(scales))}: every registered loss needs a scale"
        )
    weights = scale_values(scales)
    metrics = {}
    total = jnp.zeros((), jnp.float32)
    for name, term in losses.items():
        value = term(prediction, target, mask)
        metrics[f"loss/{name}"] = value
        total = total + weights[name] * value
    metrics["loss/total"] = total
    return total, metrics


def layer_norm_targets(tokens: Array, eps: float = 1e-6) -> Array:
    """Non-affine layer norm over the last axis (V-JEPA normalises its targets this way).

    Args:
        tokens: ``[..., C]`` float.
        eps: variance floor.

    Returns:
        ``[..., C]`` float with zero mean and unit (biased) variance per token.
    """
    mean = jnp.mean(tokens, axis=-1, keepdims=True)
    var = jnp.var(tokens, axis=-1, keepdims=True)
    return (tokens - mean) * jax.lax.rsqrt(var + eps)


def vjepa_l1_loss(prediction: Array, target: Array, normalize_target: bool = True) -> Array:
    """V-JEPA pretraining loss: mean L1 between predicted and target tokens.

    The target comes from the EMA target encoder of the full clip, gathered at the target
    positions; it is stop-gradiented here and, as in V-JEPA, layer-normed without affine
    parameters first.

    Args:
        prediction: ``[B, Nt, C]`` the predictor's outputs at the target positions.
        target: ``[B, Nt, C]`` the target encoder's tokens at the same positions.
        normalize_target: apply :func:`layer_norm_targets` to the target.

    Returns:
        Scalar float32 ``mean(|prediction - target|)``.
    """
    if prediction.shape != target.shape:
        raise ValueError(
            f"prediction {prediction.shape} and target {target.shape} must have the same shape"
        )
    target = jax.lax.stop_gradient(target)
    if normalize_target:
        target = layer_norm_targets(target)
    return jnp.mean(jnp.abs(prediction - target))
