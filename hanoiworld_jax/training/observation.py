"""What the agent reads (host): the encoder bundle of a run and the observation adaptor.

HanoiWorld reads the frozen encoder's embeddings (the bundle is given with ``--encoder``, found
in the cache under ``runs/encoders/`` or trained now); the pixel agents read the 64x64 frames.
:class:`Observation` says which, what replay stores, and how frames become the act function's
input.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.training.config import PIXEL_AGENTS, RUN_PRESETS, TrainConfig

log = logging.getLogger(__name__)


def resolve_encoder(cfg: TrainConfig) -> Path:
    """The bundle path: ``cfg.encoder``, a cached one, or one trained now.

    ``cfg.encoder`` may be an encoder bundle (used as it is) or a converted V-JEPA 2 checkpoint
    (``hanoiworld convert-vjepa2`` OUT): then the frozen backbone is that checkpoint and only the
    bottleneck + spatial predictor stage runs now (no backbone pretraining), cached like any
    other bundle.
    """
    from hanoiworld_jax.vjepa2.io import is_bundle as is_vjepa2_checkpoint

    checkpoint = None
    if cfg.encoder is not None:
        if not is_vjepa2_checkpoint(cfg.encoder):
            return Path(cfg.encoder)
        checkpoint = Path(cfg.encoder)
    from hanoiworld_jax.encoder import PRESETS as ENCODER_PRESETS
    from hanoiworld_jax.encoder import pretrain_encoder

    preset_name = RUN_PRESETS[cfg.preset].encoder_preset
    tag = f"_on_{checkpoint.resolve().name}" if checkpoint is not None else ""
    clip = ENCODER_PRESETS["default" if preset_name == "quick" else preset_name].clip_frames
    # The clip length is in the name: bundles cached before two-frame clips (still frames)
    # must not be picked up by a run that expects clips.
    # A filesystem-safe task name: gymnasium ids and module:callable hold "/" and ":".
    from hanoiworld_jax.envs import resolve_task

    task = resolve_task(cfg.task).safe_name
    # "_std": bundles that standardise their embedding (encoder.bundle.embedding_statistics);
    # the ones cached before are not reused for new runs (old runs keep reading theirs).
    # The non-paper head objective is in the name too (masked bundles keep their old names).
    objective = "" if cfg.encoder_head_objective == "masked" else f"_{cfg.encoder_head_objective}"
    name = f"{task}_{preset_name}{tag}_clip{clip}{objective}_std_seed{cfg.seed}"
    out_dir = Path("runs") / "encoders" / name
    bundle = out_dir / "bundle"
    if (bundle / "bundle.json").exists():
        log.info("reusing the encoder bundle %s", bundle)
        return bundle
    if preset_name == "quick":
        # The README's default run must fit 30 minutes end to end: a shorter encoder stage
        # than `pretrain-encoder`'s default (same architecture, fewer frames and steps, no
        # probe). Run `hanoiworld pretrain-encoder` and pass --encoder for the full one.
        base = dataclasses.replace(
            ENCODER_PRESETS["default"], frames=2000, backbone_steps=100, head_steps=150, probe=False
        )
    else:
        base = ENCODER_PRESETS[preset_name]
    pretrain_cfg = dataclasses.replace(
        base,
        task=cfg.task,
        out_dir=out_dir,
        seed=cfg.seed,
        progress=cfg.progress,
        backbone_checkpoint=checkpoint,
        head_objective=cfg.encoder_head_objective,
    )
    return Path(pretrain_encoder(pretrain_cfg))


@dataclasses.dataclass(frozen=True)
class Observation:
    """What an agent reads, what replay stores, and how frames become it (host side)."""

    key: str
    """Batch key of the observation: "embed" (HanoiWorld), "frame" (DreamerV3) or "vector"
    (the kinematics control: the env's state vector, as the collector and act function see it)."""
    spec: tuple[tuple[int, ...], Any]
    """Replay shape and dtype of one step's observation."""
    encode: Any
    """The collector's ``frames [N, 64, 64, 3] -> [N, E]`` (the frozen encoder), or None."""
    bundle_path: str | None
    """The encoder bundle (HanoiWorld), recorded in config.json."""
    clip_frames: int = 1
    """Frames per encoder input (the bundle's): with 2, ``encode`` takes clips
    ``[N, 2, 64, 64, 3]`` (previous, current frame) built by a ``FrameHistory``."""
    bundle: Any = None
    """The loaded encoder bundle whose ``embed`` is ``encode`` (HanoiWorld), or None: the
    collector's act path runs it inside the act function's jitted call."""

    def frames_to_obs(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames [N, 64, 64, 3] (clips [N, 2, 64, 64, 3] when ``clip_frames`` is 2)
        -> what the act function reads (as replay holds it)."""
        if self.encode is None:
            return frames
        # Round to float16 as replay stores it, so acting sees what the world model learned on.
        return np.asarray(self.encode(frames), np.float16).astype(np.float32)

    def policy_obs(self, collected: np.ndarray) -> np.ndarray:
        """The collector's policy input (encode's output, or frames) -> act function input."""
        if self.encode is None:
            return collected
        return np.asarray(collected, np.float16).astype(np.float32)

    def to_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Replayed float16 embeddings become float32; pixel frames stay uint8 (scaled on
        device, a quarter of the transfer)."""
        if self.key == "embed":
            batch["embed"] = batch["embed"].astype(np.float32)
        return batch


def setup_observation(cfg: TrainConfig, bundle_path: str | Path | None = None) -> Observation:
    """The run's observation pipeline; HanoiWorld loads (or trains) its encoder bundle."""
    if cfg.obs == "kinematics":
        from hanoiworld_jax.envs.tasks import KINEMATICS_DIM

        # highway-env's Kinematics vector as the env returns it: float32 in replay (42 floats
        # a step, so no float16 rounding is worth it), no encoder (the agent's MLP trains).
        return Observation("vector", ((KINEMATICS_DIM,), np.float32), None, None)
    if cfg.agent in PIXEL_AGENTS:
        return Observation("frame", ((64, 64, 3), np.uint8), None, None)
    from hanoiworld_jax.encoder import load_bundle

    path = Path(bundle_path) if bundle_path is not None else resolve_encoder(cfg)
    bundle = load_bundle(path)
    if bundle.embed_norm is None and bundle_path is None and cfg.encoder is not None:
        log.warning(
            "the encoder bundle %s has no embedding statistics (embed_norm.msgpack): the agent "
            "reads its raw embedding, whose dimensions barely vary between frames; train a new one "
            "with `hanoiworld pretrain-encoder` (README, 'Deviations from the paper')",
            path,
        )
    return Observation(
        "embed",
        ((bundle.embed_dim,), np.float16),
        bundle.embed,
        str(path),
        clip_frames=bundle.clip_frames,
        bundle=bundle,
    )
