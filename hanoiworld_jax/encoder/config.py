"""Configuration of the encoder stage (frozen dataclasses; pure data, no I/O).

:class:`PretrainConfig` is the flat, CLI-facing config of ``hanoiworld pretrain-encoder``
(each field's docstring becomes ``--help`` text through tyro). The parts the device code needs
are derived from it as properties: :class:`BackboneTrainConfig` (V-JEPA pretraining of a small
backbone), :class:`HeadConfig` (bottleneck + spatial predictor + pooling: stored in the bundle)
and :class:`HeadTrainConfig` (the JEPA head stage). Presets: :data:`PRESETS` ("default" sized
for < 30 min on 2 CPU cores end to end on highway-fast, "debug" for tests, seconds).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

from hanoiworld_jax.encoder.clips import check_clip_frames
from hanoiworld_jax.encoder.masking import (
    FUTURE,
    LONG_RANGE,
    SHORT_RANGE,
    FutureSpec,
    MultiBlockSpec,
)
from hanoiworld_jax.losses.jepa import EncoderLossScales
from hanoiworld_jax.nets.jepa_head import JEPAHead
from hanoiworld_jax.vjepa2.configs import CONFIGS, VJEPA2Config, get_config

DEBUG_BACKBONE = VJEPA2Config(
    width=32,
    depth=1,
    heads=1,
    patch_size=8,
    pred_width=32,
    pred_depth=1,
    pred_heads=1,
    pred_num_mask_tokens=2,
)
"""A one-block ViT (64x64, patch 8) for tests: compiles and trains in about a second."""


MASK_GENERATORS: dict[str, MultiBlockSpec | FutureSpec] = {
    "short": SHORT_RANGE,
    "long": LONG_RANGE,
    "future": FUTURE,
}
"""Named mask generators: V-JEPA 2's two multi-block generators and the future tubelet."""

HEAD_OBJECTIVES = ("masked", "next")
"""Objectives of the head stage: "masked" (the paper's: predict the EMA teacher's tokens of the
same frame from a patch-masked view) and "next" (not the paper's: predict the teacher's tokens
of the next frame o_{t+1} of the same episode from o_t's whole view)."""


def check_head_objective(owner: str, field: str, value: object) -> str:
    """Validates a head objective name.

    Raises:
        ValueError: naming ``owner.field`` and :data:`HEAD_OBJECTIVES`.
    """
    if value not in HEAD_OBJECTIVES:
        raise ValueError(f"{owner}.{field} must be one of {HEAD_OBJECTIVES}, got {value!r}")
    return str(value)


def resolve_backbone_config(name: str) -> VJEPA2Config:
    """Backbone architecture by name: "debug" (:data:`DEBUG_BACKBONE`) or a V-JEPA 2 config.

    Raises:
        ValueError: for an unknown name, listing the known ones.
    """
    if name == "debug":
        return DEBUG_BACKBONE
    if name not in CONFIGS:
        raise ValueError(f"unknown backbone {name!r}; choose 'debug' or one of {sorted(CONFIGS)}")
    return get_config(name)


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not value > 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {value!r}")


def _non_negative(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not value >= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be >= 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class BackboneTrainConfig:
    """V-JEPA pretraining of a backbone from scratch (multi-block masks, EMA target, predictor)."""

    steps: int = 500
    """Optimizer steps."""
    batch_size: int = 32
    """Frames per step."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warmup, cosine decay to 1 % of it)."""
    warmup_steps: int = 50
    """Linear warmup steps (clipped to `steps`)."""
    weight_decay: float = 0.04
    """AdamW weight decay (V-JEPA's value)."""
    grad_clip: float = 1.0
    """Global-norm gradient clipping."""
    ema_start: float = 0.99
    """Target-encoder EMA momentum at step 0; it rises linearly to `ema_end`."""
    ema_end: float = 0.999
    """Target-encoder EMA momentum at the last step."""
    mask_specs: tuple[MultiBlockSpec | FutureSpec, ...] = (SHORT_RANGE, LONG_RANGE)
    """Mask generators applied to every clip (V-JEPA 2: 8x15 % and 2x70 % multi-block tubes;
    FUTURE: the last tubelet from the others); generator i uses the predictor's mask token i."""
    clip_frames: int = 1
    """Frames per training clip (1: still frames; 2: one tubelet; 4: two, for FUTURE)."""

    def __post_init__(self) -> None:
        _positive(self, "steps", "batch_size", "lr", "grad_clip")
        _non_negative(self, "warmup_steps", "weight_decay")
        for name in ("ema_start", "ema_end"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"BackboneTrainConfig.{name} must be in [0, 1), got {value}")
        if not self.mask_specs:
            raise ValueError("BackboneTrainConfig.mask_specs needs at least one generator")
        _positive(self, "clip_frames")


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Architecture of the HanoiWorld head and of the embedding it gives the world model."""

    features: int = 128
    """D: bottleneck width and spatial-predictor output channels (128 in the paper)."""
    hidden: int = 128
    """Channels of the spatial predictor's 3x3 convolutions."""
    residual: bool = False
    """Residual spatial predictor: output = bottleneck tokens + convolutions (the paper's plain
    conv stack when False)."""
    pooling: Literal["grid", "mean"] = "grid"
    """How the spatial predictor's [h, w, D] output becomes one vector: "grid" average-pools
    to `pool_grid` cells and flattens, "mean" averages all tokens (E = D)."""
    pool_grid: tuple[int, int] = (4, 4)
    """Cells (rows, cols) of "grid" pooling; must divide the token grid (8x8 for tiny)."""

    def __post_init__(self) -> None:
        _positive(self, "features", "hidden")
        if self.pooling not in ("grid", "mean"):
            raise ValueError(f"HeadConfig.pooling must be 'grid' or 'mean', got {self.pooling!r}")
        if len(self.pool_grid) != 2 or any(int(g) < 1 for g in self.pool_grid):
            raise ValueError(f"HeadConfig.pool_grid must be two ints >= 1, got {self.pool_grid}")

    def module(self) -> JEPAHead:
        """The student head module of this architecture."""
        return JEPAHead(features=self.features, hidden=self.hidden, residual=self.residual)

    def embed_dim(self) -> int:
        """E, the length of one frame's embedding."""
        if self.pooling == "mean":
            return self.features
        return self.pool_grid[0] * self.pool_grid[1] * self.features

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields."""
        return {**dataclasses.asdict(self), "pool_grid": list(self.pool_grid)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HeadConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"HeadConfig: unknown fields {unknown}; known: {sorted(names)}")
        data = dict(data)
        if "pool_grid" in data:
            data["pool_grid"] = tuple(int(g) for g in data["pool_grid"])
        return cls(**data)


@dataclasses.dataclass(frozen=True)
class HeadTrainConfig:
    """The JEPA head stage on the frozen backbone (paper: "Encoder Training")."""

    steps: int = 400
    """Optimizer steps."""
    batch_size: int = 32
    """Frames per step."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warmup, cosine decay to 1 % of it)."""
    warmup_steps: int = 20
    """Linear warmup steps (clipped to `steps`)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Global-norm gradient clipping."""
    mask_ratio: float = 0.5
    """Fraction of tokens masked in the student's view (random patch masking)."""
    ema_tau: float = 0.996
    """Teacher bottleneck EMA momentum (eq:ema_update; 0.996 in the paper)."""
    loss_scales: EncoderLossScales = EncoderLossScales()
    """(alpha, beta, gamma) of L_encoder; the paper uses (1.0, 1.0, 0.1)."""
    objective: Literal["masked", "next"] = "masked"
    """What the student predicts (:data:`HEAD_OBJECTIVES`): "masked", the paper's, the teacher's
    tokens of the same frame from a `mask_ratio`-masked view, L1 on the masked cells; "next"
    (not the paper's), the teacher's tokens of the next frame of the episode from the whole
    current frame, L1 on every cell (`mask_ratio` unused). The step then takes frame pairs."""

    def __post_init__(self) -> None:
        _positive(self, "steps", "batch_size", "lr", "grad_clip")
        _non_negative(self, "warmup_steps", "weight_decay")
        check_head_objective("HeadTrainConfig", "objective", self.objective)
        if not 0.0 < self.mask_ratio < 1.0:
            raise ValueError(f"HeadTrainConfig.mask_ratio must be in (0, 1), got {self.mask_ratio}")
        if not 0.0 <= self.ema_tau < 1.0:
            raise ValueError(f"HeadTrainConfig.ema_tau must be in [0, 1), got {self.ema_tau}")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """The HanoiWorld encoder stage: collect frames, JEPA-pretrain a backbone, train the bottleneck
    and spatial predictor against an EMA teacher, write the bundle, curves and a linear probe."""

    task: str = "highway-fast"
    """Task whose frames train the encoder: a key of hanoiworld_jax.envs.TASKS, or any --task
    `hanoiworld train` takes (a gymnasium id, package.module:callable), whose frames are then
    collected with a uniformly random policy (it has no scripted ones) and carry no probe
    labels."""
    frames: int = 4000
    """Frames to collect with scripted policies (ignored when `frame_dir` is given)."""
    frame_dir: Path | None = None
    """Read frames from this folder (PNG files and/or .npz files with a uint8 `frames` array
    [N, 64, 64, 3]) instead of collecting them. Probe labels come from .npz keys `speed`,
    `lane`, `leader_distance`, `episode` when present."""
    policies: tuple[str, ...] = ("random", "idle", "slower", "safe")
    """Scripted policies that drive while frames are collected (cycled per episode)."""
    backbone: str = "tiny"
    """Backbone architecture trained from scratch: "debug", or a V-JEPA 2 config name."""
    backbone_checkpoint: Path | None = None
    """A converted V-JEPA 2 checkpoint (hanoiworld convert-vjepa2 OUT). Skips backbone
    pretraining; the frozen backbone is loaded from here."""
    image_size: int = 64
    """Backbone input resolution in pixels; frames are resized to it when they differ
    (e.g. 256 for released V-JEPA 2 weights)."""
    clip_frames: int = 2
    """Frames per encoder input: 2 encodes each frame with the one before it, (o_{t-1}, o_t), as
    one V-JEPA 2 tubelet, so motion (ego speed) is visible in the embedding; 1 repeats the frame
    in time (a still image: speed is invisible in an ego-centred view)."""
    backbone_steps: int = 200
    """Optimizer steps of V-JEPA backbone pretraining (0 keeps the random initialisation)."""
    head_steps: int = 200
    """Optimizer steps of the bottleneck + spatial predictor stage."""
    batch_size: int = 32
    """Frames per step in both stages."""
    backbone_lr: float = 5e-4
    """Peak learning rate of backbone pretraining."""
    backbone_masks: tuple[Literal["short", "long", "future"], ...] = ("short", "long")
    """Mask generators of backbone pretraining: "short" (8 blocks of 15 %) and/or "long" (2
    blocks of 70 %), V-JEPA 2's multi-block tubes, and/or "future" (the clip's last tubelet from
    the earlier ones; needs backbone_clip_frames >= 4); each costs one student encoder pass per
    step."""
    backbone_clip_frames: int | None = None
    """Frames per clip in backbone pretraining (None: `clip_frames`). 4 = two tubelets
    (o_{t-3}, o_{t-2}), (o_{t-1}, o_t), which the "future" mask generator needs; the bundle
    still encodes `clip_frames` frames per step."""
    head_lr: float = 1e-3
    """Peak learning rate of the head stage."""
    mask_ratio: float = 0.5
    """Fraction of tokens masked in the head student's view (head_objective "masked")."""
    head_objective: Literal["masked", "next"] = "masked"
    """Head-stage objective. "masked" (the paper's): the student sees a patch-masked view of
    o_t and predicts the EMA teacher's bottleneck tokens of o_t on the masked cells. "next"
    (NOT the paper's; V-JEPA's future prediction applied to the head, action-free): the
    student sees o_t whole and predicts the teacher's tokens of o_{t+1}, the next frame of the
    same episode, on every cell (mask_ratio unused). Same VICReg terms; the bundle's
    embedding is still the student's output on o_t."""
    ema_tau: float = 0.996
    """Teacher bottleneck EMA momentum of the head stage (paper: 0.996)."""
    features: int = 128
    """Bottleneck width D."""
    residual_head: bool = False
    """Residual spatial predictor (bottleneck tokens + convolutions) instead of the paper's
    plain 3x3-3x3-1x1 conv stack."""
    pooling: Literal["grid", "mean"] = "grid"
    """Embedding pooling: "grid" (average-pool to `pool_grid`, flatten) or "mean"."""
    pool_grid: tuple[int, int] = (4, 4)
    """Pooled grid for "grid" pooling (4x4x128 -> E = 2048)."""
    probe: bool = True
    """Fit a ridge-regression probe (speed, lane, leader distance) and write probe.json."""
    probe_random_encoders: int = 3
    """Randomly initialised encoders (seeds) the trained one is compared with in the probe;
    probe.json reports each and their mean."""
    mlp_probe: bool = True
    """Fit a 2-layer MLP probe beside the ridge one (hanoiworld_jax.encoder.mlp_probe; a few
    seconds per feature set): probe.json holds its scores under "mlp" next to each linear
    result, probe.md shows both."""
    ablation_bundles: bool = False
    """Also write the agent-level ablation's encoders beside bundle/: bundle_random/ (random
    backbone and random head, the probe's first random encoder) and bundle_random_head/ (the
    trained backbone with that random head), each with embedding statistics of its own
    embeddings of the training frames (hanoiworld_jax.encoder.ablation)."""
    holdout_fraction: float = 0.2
    """Fraction of episodes held out from encoder training and probe fitting (probe test set)."""
    checkpoint_every: int = 100
    """Save an orbax checkpoint every this many steps of each stage (and at the end)."""
    log_every: int = 10
    """Write a metrics.jsonl row every this many steps."""
    out_dir: Path = Path("runs/encoder_highway-fast")
    """Run directory: frames.npz, checkpoints/, metrics.jsonl, curves, probe.json, bundle/."""
    seed: int = 0
    """Root seed (collection seeds, initialisation, masks)."""
    resume: bool = True
    """Continue a stage from its latest checkpoint in `out_dir` and reuse frames.npz."""
    progress: bool = True
    """Show tqdm progress bars."""

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "backbone_lr", "head_lr", "features", "image_size")
        _positive(self, "checkpoint_every", "log_every", "probe_random_encoders")
        _non_negative(self, "backbone_steps")
        _positive(self, "head_steps")
        if self.frame_dir is None and self.frames < 2 * self.batch_size:
            raise ValueError(
                f"PretrainConfig.frames={self.frames} must be at least 2 * batch_size "
                f"({2 * self.batch_size}) so both the training and held-out sets are non-empty"
            )
        if self.backbone_clip_frames is not None:
            _positive(self, "backbone_clip_frames")
        if "future" in self.backbone_masks and self.pretrain_clip_frames < 4:
            raise ValueError(
                "PretrainConfig.backbone_masks 'future' predicts a clip's last tubelet from the "
                "one before it: it needs backbone_clip_frames >= 4, got "
                f"{self.pretrain_clip_frames}"
            )
        unknown = [m for m in self.backbone_masks if m not in MASK_GENERATORS]
        if unknown or not self.backbone_masks:
            raise ValueError(
                f"PretrainConfig.backbone_masks must be a non-empty subset of "
                f"{sorted(MASK_GENERATORS)}, got {self.backbone_masks}"
            )
        check_clip_frames(self.clip_frames)
        check_head_objective("PretrainConfig", "head_objective", self.head_objective)
        if not self.policies:
            raise ValueError("PretrainConfig.policies needs at least one scripted policy name")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(
                f"PretrainConfig.holdout_fraction must be in (0, 1), got {self.holdout_fraction}"
            )
        if self.backbone_checkpoint is None:
            resolve_backbone_config(self.backbone)  # raises ValueError naming the choices
        # Validate the derived parts now so a bad value fails before frames are collected.
        _ = self.head, self.head_train, self.backbone_train

    @property
    def pretrain_clip_frames(self) -> int:
        """Frames per clip of backbone pretraining (`backbone_clip_frames`, else `clip_frames`)."""
        return self.clip_frames if self.backbone_clip_frames is None else self.backbone_clip_frames

    @property
    def head(self) -> HeadConfig:
        """Head architecture + pooling (stored in bundle.json)."""
        # The paper's predictor convolutions are as wide as the bottleneck (128 and 128).
        return HeadConfig(
            features=self.features,
            hidden=self.features,
            residual=self.residual_head,
            pooling=self.pooling,
            pool_grid=self.pool_grid,
        )

    @property
    def head_train(self) -> HeadTrainConfig:
        """Head stage training settings."""
        return HeadTrainConfig(
            steps=self.head_steps,
            batch_size=self.batch_size,
            lr=self.head_lr,
            warmup_steps=min(20, self.head_steps // 10),
            mask_ratio=self.mask_ratio,
            ema_tau=self.ema_tau,
            objective=self.head_objective,
        )

    @property
    def backbone_train(self) -> BackboneTrainConfig:
        """Backbone pretraining settings."""
        return BackboneTrainConfig(
            steps=max(self.backbone_steps, 1),
            batch_size=self.batch_size,
            lr=self.backbone_lr,
            warmup_steps=min(50, self.backbone_steps // 10),
            mask_specs=tuple(MASK_GENERATORS[name] for name in self.backbone_masks),
            clip_frames=self.pretrain_clip_frames,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields (paths as strings)."""
        out = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, Path):
                value = str(value)
            elif isinstance(value, tuple):
                value = list(value)
            out[field.name] = value
        return out


PRESETS: dict[str, PretrainConfig] = {
    "default": PretrainConfig(),
    "debug": PretrainConfig(
        frames=96,
        backbone="debug",
        backbone_steps=4,
        backbone_masks=("short",),
        head_steps=4,
        batch_size=8,
        features=16,
        pool_grid=(2, 2),
        checkpoint_every=2,
        log_every=1,
        out_dir=Path("runs/encoder_debug"),
        progress=False,
    ),
}
"""Named configs: "default" (< 30 min on 2 CPU cores, highway-fast) and "debug" (seconds)."""
