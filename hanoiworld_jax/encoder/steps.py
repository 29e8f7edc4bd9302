"""Train steps of the encoder stage (device world: pure functions, explicit keys).

Two factories, each returning ``(init, step)`` pure functions to be jitted by the caller:

- :func:`make_backbone_step`: V-JEPA pretraining of a backbone from scratch. Per step, each
  multi-block generator gives context/target ids; the student encoder sees only the context
  tokens, the predictor predicts the target tokens, and the loss is the L1 to the layer-normed
  tokens of the EMA target encoder on the full frame (``losses.jepa.vjepa_l1_loss``).
- :func:`make_head_step`: the HanoiWorld head on the frozen backbone. The student's backbone
  sees only the visible tokens of a random patch mask, the student bottleneck projects them, the
  mask token Delta_y fills the masked cells and the spatial predictor predicts every token; the
  teacher (EMA bottleneck) projects the backbone tokens of the full frame. Loss L_encoder.
  With ``HeadTrainConfig.objective = "next"`` (not the paper's) the student instead sees o_t
  whole and predicts the teacher's tokens of the next frame o_{t+1} (:func:`next_head_loss`).

The head step's L_encoder terms can be extended or replaced by user terms
(``make_head_step(..., losses={name: LossTerm(fn, scale)})``, each ``fn`` a pure function of an
:class:`~hanoiworld_jax.losses.jepa.EncoderLossInputs`; :mod:`hanoiworld_jax.losses.extend`).

Steps take uint8 still frames ``[B, H, W, 3]`` or two-frame clips ``[B, 2, H, W, 3]``
(:mod:`~hanoiworld_jax.encoder.clips`; either way one tubelet, one temporal token row) and
preprocess them on device, and derive per-step
randomness from ``fold_in(key, step)`` so a resumed run reproduces its masks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from hanoiworld_jax.encoder.config import BackboneTrainConfig, HeadConfig, HeadTrainConfig
from hanoiworld_jax.encoder.embed import check_pooling, preprocess_frames, token_grid
from hanoiworld_jax.encoder.masking import PatchMask, random_patch_mask, sample_mask
from hanoiworld_jax.losses import extend
from hanoiworld_jax.losses.jepa import (
    ENCODER_LOSSES,
    EncoderLossInputs,
    EncoderLossScales,
    encoder_loss,
    vjepa_l1_loss,
)
from hanoiworld_jax.nets.jepa_head import ema_update, init_teacher, teacher_tokens
from hanoiworld_jax.vjepa2.configs import VJEPA2Config
from hanoiworld_jax.vjepa2.model import Predictor, VisionTransformer

Array = jax.Array
Params = Any
Metrics = dict[str, Array]


def _optimizer(
    lr: float, steps: int, warmup: int, weight_decay: float, clip: float
) -> optax.GradientTransformation:
    warmup = min(warmup, steps - 1) if steps > 1 else 0
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup else lr,
        peak_value=lr,
        warmup_steps=warmup,
        decay_steps=max(steps, warmup + 1),
        end_value=0.01 * lr,
    )
    return optax.chain(
        optax.clip_by_global_norm(clip),
        # As I-JEPA / V-JEPA: no weight decay on biases and norm scales (1-D parameters); decay
        # would pull LayerNorm gains toward zero for no benefit.
        optax.adamw(schedule, weight_decay=weight_decay, mask=_decay_mask),
    )


def _decay_mask(params: Params) -> Any:
    """True for the parameters weight decay applies to: matrices and kernels, not vectors."""
    return jax.tree.map(lambda x: x.ndim > 1, params)


@flax.struct.dataclass
class BackboneState:
    """State of backbone pretraining (a pytree; orbax saves it as is)."""

    step: Array
    """``[]`` int32, optimizer steps taken."""
    params: Params
    """``{"encoder": ..., "predictor": ...}`` trained parameters."""
    target: Params
    """EMA target encoder parameters (same tree as ``params["encoder"]``)."""
    opt_state: Any
    """optax state."""


def make_backbone_step(
    config: VJEPA2Config, train: BackboneTrainConfig, image_size: int
) -> tuple[Callable[[Array], BackboneState], Callable[..., tuple[BackboneState, Metrics]]]:
    """V-JEPA pretraining step factory.

    Args:
        config: backbone (and predictor) architecture.
        train: optimisation and masking settings.
        image_size: input side in pixels.

    Returns:
        ``init(key) -> BackboneState`` (jitted) and
        ``step(state, frames [B, H, W, 3] or [B, 2, H, W, 3] uint8, key) -> (state, metrics)``
        with metrics
        ``loss/vjepa_l1`` (mean over generators), ``loss/vjepa_l1_<i>``, ``grad_norm``, ``ema``
        (the momentum used) and ``target_std`` (a collapse monitor: the mean over channels of
        the per-channel std of the target tokens across the batch).
    """
    encoder = VisionTransformer(config)
    predictor = Predictor(config)
    # Clips of C frames give C / tubelet temporal token rows (a still frame or one pair: 1).
    grid = (max(train.clip_frames // config.tubelet_size, 1), *token_grid(config, image_size))
    if train.clip_frames > 1 and train.clip_frames % config.tubelet_size:
        raise ValueError(
            f"backbone pretraining clips of {train.clip_frames} frames do not fill whole "
            f"tubelets of {config.tubelet_size}; use 1 or a multiple of {config.tubelet_size}"
        )
    optimizer = _optimizer(
        train.lr, train.steps, train.warmup_steps, train.weight_decay, train.grad_clip
    )

    def init(key: Array) -> BackboneState:
        key_enc, key_pred = jax.random.split(key)
        video = jnp.zeros((1, train.clip_frames, image_size, image_size, 3), jnp.float32)
        enc_params = encoder.init(key_enc, video)["params"]
        ids = jnp.arange(2, dtype=jnp.int32)[None]
        tokens = jnp.zeros((1, 1, config.width), jnp.float32)
        pred_params = predictor.init(key_pred, tokens, ids[:, :1], ids[:, 1:], grid)["params"]
        params = {"encoder": enc_params, "predictor": pred_params}
        return BackboneState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            target=jax.tree.map(jnp.array, enc_params),
            opt_state=optimizer.init(params),
        )

    def loss_fn(params: Params, target: Params, video: Array, key: Array) -> tuple[Array, Metrics]:
        batch = video.shape[0]
        # The target encoder is updated only by EMA: no gradient flows into it.
        target_tokens = jax.lax.stop_gradient(encoder.apply({"params": target}, video))
        metrics = {"target_std": jnp.mean(jnp.std(target_tokens, axis=0))}
        losses = []
        for index, spec in enumerate(train.mask_specs):
            block = sample_mask(jax.random.fold_in(key, index), batch, grid, spec)
            context = encoder.apply({"params": params["encoder"]}, video, block.context_ids)
            prediction = predictor.apply(
                {"params": params["predictor"]},
                context,
                block.context_ids,
                block.target_ids,
                grid,
                mask_index=index,
            )
            targets = jnp.take_along_axis(target_tokens, block.target_ids[..., None], axis=1)
            loss = vjepa_l1_loss(prediction, targets, normalize_target=True)
            metrics[f"loss/vjepa_l1_{index}"] = loss
            losses.append(loss)
        total = jnp.mean(jnp.stack(losses))
        metrics["loss/vjepa_l1"] = total
        return total, metrics

    def step(state: BackboneState, frames: Array, key: Array) -> tuple[BackboneState, Metrics]:
        video = preprocess_frames(frames, image_size)
        step_key = jax.random.fold_in(key, state.step)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(
            state.params, state.target, video, step_key
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        progress = jnp.minimum(state.step.astype(jnp.float32) / train.steps, 1.0)
        momentum = train.ema_start + (train.ema_end - train.ema_start) * progress
        target = ema_update(state.target, params["encoder"], momentum)
        metrics = {**metrics, "grad_norm": optax.global_norm(grads), "ema": momentum}
        new_state = BackboneState(
            step=state.step + 1, params=params, target=target, opt_state=opt_state
        )
        return new_state, metrics

    # init is jitted: op-by-op initialisation compiles every primitive separately and costs
    # seconds of CPU even for a one-block ViT; one compiled program is far cheaper.
    return jax.jit(init), step


@flax.struct.dataclass
class HeadState:
    """State of the head stage (a pytree; orbax saves it as is)."""

    step: Array
    """``[]`` int32, optimizer steps taken."""
    params: Params
    """Student :class:`~hanoiworld_jax.nets.jepa_head.JEPAHead` parameters."""
    teacher: Params
    """``{"bottleneck": ...}``: the EMA teacher."""
    opt_state: Any
    """optax state."""


def scatter_tokens(visible: Array, keep_ids: Array, num_tokens: int) -> Array:
    """Places the visible tokens back on the full grid (zeros at masked positions).

    Args:
        visible: ``[B, K, C]`` tokens of the visible positions.
        keep_ids: ``[B, K]`` int their flat positions.
        num_tokens: N.

    Returns:
        ``[B, N, C]``.
    """
    batch, _, channels = visible.shape
    full = jnp.zeros((batch, num_tokens, channels), visible.dtype)
    return full.at[jnp.arange(batch)[:, None], keep_ids].set(visible)


def head_loss(
    student: Params,
    teacher: Params,
    full_tokens: Array,
    visible_tokens: Array,
    patch_mask: PatchMask,
    grid: tuple[int, int],
    head: HeadConfig,
    scales: EncoderLossScales = EncoderLossScales(),
    losses: Mapping[str, extend.LossTerm] | extend.LossTerms | None = None,
) -> tuple[Array, Metrics]:
    """L_encoder of the head stage from backbone tokens (pure; differentiate w.r.t. `student`).

    Args:
        student: :class:`JEPAHead` parameters.
        teacher: ``{"bottleneck": ...}`` EMA teacher parameters (receive no gradient).
        full_tokens: ``[B, N, C]`` frozen-backbone tokens of the full frame (teacher's view).
        visible_tokens: ``[B, K, C]`` frozen-backbone tokens of the masked view (student's).
        patch_mask: the mask that produced ``visible_tokens``.
        grid: ``(h, w)`` with ``h * w = N``.
        head: head architecture.
        scales: L_encoder weights.
        losses: user terms ``{name: LossTerm}`` added to (or, with ``replace=True``,
            replacing) ``align``, ``var`` and ``cov``; see :func:`head_loss_terms`.

    Returns:
        ``(loss, metrics)``; metrics as :func:`~hanoiworld_jax.losses.jepa.encoder_loss` plus
        ``embed_std`` (mean per-channel std of the student's predictions) and ``loss/<name>``
        of every user term.
    """
    num_tokens = full_tokens.shape[1]
    tokens = scatter_tokens(visible_tokens, patch_mask.keep_ids, num_tokens)
    prediction = head.module().apply({"params": student}, tokens, patch_mask.mask, grid)
    target = teacher_tokens(teacher, full_tokens, head.features)
    return _encoder_loss(
        prediction, target, patch_mask.mask, tokens, full_tokens, grid, scales, losses
    )


def next_head_loss(
    student: Params,
    teacher: Params,
    tokens: Array,
    next_tokens: Array,
    grid: tuple[int, int],
    head: HeadConfig,
    scales: EncoderLossScales = EncoderLossScales(),
    losses: Mapping[str, extend.LossTerm] | extend.LossTerms | None = None,
) -> tuple[Array, Metrics]:
    """L_encoder of the "next" head objective (NOT the paper's): predict o_{t+1} from o_t.

    The student sees o_t's tokens whole and predicts the EMA teacher bottleneck's tokens of the
    next frame o_{t+1} of the same episode; L1 on every cell plus the same VICReg terms on the
    student's prediction (eq:jepa_loss with y = o_{t+1}, action-free future prediction as in
    V-JEPA, applied to the head).

    Args:
        student: :class:`JEPAHead` parameters.
        teacher: ``{"bottleneck": ...}`` EMA teacher parameters (receive no gradient).
        tokens: ``[B, N, C]`` frozen-backbone tokens of o_t (the student's view).
        next_tokens: ``[B, N, C]`` frozen-backbone tokens of o_{t+1} (the teacher's view).
        grid: ``(h, w)`` with ``h * w = N``.
        head: head architecture.
        scales: L_encoder weights.
        losses: user terms, as :func:`head_loss`; their :class:`EncoderLossInputs` hold
            ``mask`` all True (every cell scored), ``tokens`` = o_t's and ``full_tokens`` =
            o_{t+1}'s backbone tokens.

    Returns:
        ``(loss, metrics)`` with the keys of :func:`head_loss`.
    """
    batch, num_tokens, _ = tokens.shape
    # No input mask: the student runs exactly the path of the agent's embedding of o_t
    # (JEPAHead.embed: bottleneck + spatial predictor on the whole frame), so what it learns
    # is what the bundle computes; hiding cells too would add a second corruption the
    # embedding never sees, and o_{t+1} is already unknown to the student without it.
    visible = jnp.zeros((batch, num_tokens), bool)
    prediction = head.module().apply({"params": student}, tokens, visible, grid)
    target = teacher_tokens(teacher, next_tokens, head.features)
    # Every cell is scored: each one of o_{t+1} is a prediction (none was seen).
    scored = jnp.ones((batch, num_tokens), bool)
    return _encoder_loss(prediction, target, scored, tokens, next_tokens, grid, scales, losses)


def _encoder_loss(
    prediction: Array,
    target: Array,
    mask: Array,
    tokens: Array,
    full_tokens: Array,
    grid: tuple[int, int],
    scales: EncoderLossScales,
    losses: Mapping[str, extend.LossTerm] | extend.LossTerms | None,
) -> tuple[Array, Metrics]:
    """L_encoder with the user terms, and ``embed_std``: the part both objectives share.

    ``mask`` ``[B, N]`` marks the cells the L1 alignment scores."""
    terms = head_loss_terms(losses)
    if terms:
        inputs = EncoderLossInputs(
            prediction=prediction,
            target=target,
            mask=mask,
            tokens=tokens,
            full_tokens=full_tokens,
            grid=tuple(grid),
        )
        batch = prediction.shape[0]

        def adapt(name: str, term: extend.LossTerm) -> Callable[[Array, Array, Array], Array]:
            def fn(prediction: Array, target: Array, mask: Array) -> Array:
                del prediction, target, mask  # The term reads them from `inputs`.
                value = extend.check_term_output(
                    "encoder-head", name, term.fn(inputs), [(), (batch,)]
                )
                return jnp.mean(value)

            return fn

        registry, weights = extend.extend_registry(ENCODER_LOSSES, scales, terms, adapt)
        loss, metrics = encoder_loss(prediction, target, mask, weights, registry)
    else:
        loss, metrics = encoder_loss(prediction, target, mask, scales)
    flat = prediction.reshape(-1, prediction.shape[-1])
    metrics["embed_std"] = jnp.mean(jnp.std(flat, axis=0))
    return loss, metrics


def head_loss_terms(
    losses: Mapping[str, extend.LossTerm] | extend.LossTerms | None,
) -> extend.LossTerms:
    """Checks user encoder-head terms (build time): see :mod:`hanoiworld_jax.losses.extend`.

    Names must differ from the built-ins ``align``, ``var``, ``cov`` (unless the term has
    ``replace=True``) and from ``total`` (the metric ``loss/total``).
    """
    return extend.resolve_loss_terms(
        losses,
        registry="encoder-head",
        argument="losses",
        builtin=extend.scale_names(EncoderLossScales),
        reserved={"total": "the metric loss/total (the weighted L_encoder)"},
    )


def make_head_step(
    backbone_config: VJEPA2Config,
    head: HeadConfig,
    train: HeadTrainConfig,
    image_size: int,
    *,
    losses: Mapping[str, extend.LossTerm] | None = None,
) -> tuple[Callable[[Array], HeadState], Callable[..., tuple[HeadState, Metrics]]]:
    """Head stage step factory.

    Args:
        backbone_config: architecture of the frozen backbone.
        head: head architecture.
        train: optimisation and masking settings.
        image_size: backbone input side in pixels.
        losses: user L_encoder terms ``{name: LossTerm(fn, scale)}``, ``fn`` a pure function
            of an :class:`~hanoiworld_jax.losses.jepa.EncoderLossInputs` returning ``[]`` or
            ``[B]``; a built-in's name needs ``replace=True``. Logged as ``loss/<name>``.
            Checked here (ValueError), not when the step is traced.

    Returns:
        ``init(key) -> HeadState`` (jitted) and
        ``step(state, backbone_params, frames, key) -> (state, metrics)`` with ``frames``
        uint8 ``[B, H, W, 3]`` or clips ``[B, 2, H, W, 3]``; with ``train.objective ==
        "next"``, ``frames`` is a pair ``(frames_t, frames_t+1)`` of such arrays (the next
        frame of the same episode: :meth:`FrameSet.sample` with ``next_frame=True``) and
        ``key`` is unused (no mask is drawn).
        The backbone parameters are an argument (frozen, never updated or differentiated).
    """
    terms = head_loss_terms(losses)
    backbone = VisionTransformer(backbone_config)
    grid = token_grid(backbone_config, image_size)
    check_pooling(head, grid)
    num_tokens = grid[0] * grid[1]
    jepa_head = head.module()
    optimizer = _optimizer(
        train.lr, train.steps, train.warmup_steps, train.weight_decay, train.grad_clip
    )

    def init(key: Array) -> HeadState:
        tokens = jnp.zeros((1, num_tokens, backbone_config.width), jnp.float32)
        mask = jnp.zeros((1, num_tokens), bool)
        params = jepa_head.init(key, tokens, mask, grid)["params"]
        return HeadState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            teacher=init_teacher(params),
            opt_state=optimizer.init(params),
        )

    def check_frames(frames: Any) -> None:
        # Trace-time check: a pair fed to the masked step (or one array to the next-frame
        # step) would otherwise fail deep inside preprocessing with a shape error.
        if isinstance(frames, tuple | list) != (train.objective == "next"):
            raise ValueError(
                f"head objective {train.objective!r} steps take "
                + ("a pair (frames_t, frames_t+1)" if train.objective == "next" else "one array")
                + f" of frames, got {type(frames).__name__}"
            )

    def step(
        state: HeadState, backbone_params: Params, frames: Any, key: Array
    ) -> tuple[HeadState, Metrics]:
        check_frames(frames)
        # The backbone is frozen: stop_gradient makes that explicit (and prunes its backward).
        variables = {"params": jax.lax.stop_gradient(backbone_params)}
        if train.objective == "next":
            del key  # nothing random: no mask is drawn
            current, following = frames
            tokens = backbone.apply(variables, preprocess_frames(current, image_size))
            next_tokens = backbone.apply(variables, preprocess_frames(following, image_size))
            grads, metrics = jax.grad(next_head_loss, has_aux=True)(
                state.params,
                state.teacher,
                tokens,
                next_tokens,
                grid,
                head,
                train.loss_scales,
                terms,
            )
            return apply_update(state, grads, metrics)
        video = preprocess_frames(frames, image_size)
        patch_mask = random_patch_mask(
            jax.random.fold_in(key, state.step), video.shape[0], num_tokens, train.mask_ratio
        )
        full_tokens = backbone.apply(variables, video)
        visible_tokens = backbone.apply(variables, video, patch_mask.keep_ids)
        grads, metrics = jax.grad(head_loss, has_aux=True)(
            state.params,
            state.teacher,
            full_tokens,
            visible_tokens,
            patch_mask,
            grid,
            head,
            train.loss_scales,
            terms,
        )
        return apply_update(state, grads, metrics)

    def apply_update(
        state: HeadState, grads: Params, metrics: Metrics
    ) -> tuple[HeadState, Metrics]:
        """AdamW on the student, then the teacher's EMA (eq:ema_update); both objectives."""
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        teacher = ema_update(state.teacher, {"bottleneck": params["bottleneck"]}, train.ema_tau)
        metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
        new_state = HeadState(
            step=state.step + 1, params=params, teacher=teacher, opt_state=opt_state
        )
        return new_state, metrics

    # init is jitted: op-by-op initialisation compiles every primitive separately and costs
    # seconds of CPU even for a one-block ViT; one compiled program is far cheaper.
    return jax.jit(init), step
