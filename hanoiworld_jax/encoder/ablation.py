"""The encoders of the agent-level ablation, written as bundles the agent loads (host world).

Training HanoiWorld on three frozen encoders of one architecture separates what each encoder
stage gives the agent:

- ``bundle/`` (variant "trained"): the trained backbone and the trained head, what
  ``pretrain_encoder`` always writes;
- ``bundle_random/`` ("random"): a randomly initialised backbone and a randomly initialised head;
- ``bundle_random_head/`` ("random_head"): the trained backbone with that same random head.

Each is a complete bundle (``hanoiworld train --agent hanoiworld --encoder PATH`` takes any of
them as it is) whose embedding statistics are its own: :func:`embedding_statistics` of *its*
raw embeddings of the run's training frames, so every variant's embedding reaches the agent
standardised, as the trained one's does (a random encoder's raw embedding has another offset
and scale, and the trained bundle's statistics would leave it far from mean 0, std 1).
``bundle.json`` metadata says which variant a bundle is (``"variant"``; bundles written before
the field are "trained", :func:`bundle_variant`).

The random parts are the probe's first random encoder: ``pretrain_encoder``'s ``key_random``
folded with 0, built by the stages' own initialisers, so probe.json's ``random_seeds[0]`` scores
the embedding of ``bundle_random/``. Written by ``pretrain_encoder`` with
``PretrainConfig.ablation_bundles``, or afterwards from a finished run directory with
:func:`write_ablation_bundles` (``python experiments/ablation_bundles.py --run RUN_DIR``):
the same bundles either way.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hanoiworld_jax.encoder.bundle import (
    EncoderBundle,
    embedding_statistics,
    load_bundle,
    save_bundle,
)
from hanoiworld_jax.encoder.config import PretrainConfig
from hanoiworld_jax.encoder.frames import FrameSet, load_frame_dir
from hanoiworld_jax.vjepa2.model import VisionTransformer

VARIANT_DIRS = {"trained": "bundle", "random": "bundle_random", "random_head": "bundle_random_head"}
"""Variant -> bundle directory name inside an encoder run directory."""


def bundle_variant(encoder: EncoderBundle) -> str:
    """The bundle's variant ("trained", "random" or "random_head"); "trained" for bundles
    written before the field."""
    return str(encoder.metadata.get("variant", "trained"))


def random_encoder(
    cfg: PretrainConfig,
    backbone_config: Any,
    init_head: Callable[[jax.Array], Any],
    init_backbone: Callable[[jax.Array], Any] | None,
    key: jax.Array,
) -> EncoderBundle:
    """Same architecture, randomly initialised backbone and head: the probe's baseline and the
    ablation's random encoder (unnormalised embedding).

    Args:
        cfg: the run's config (head, image size, clip frames).
        backbone_config: the backbone architecture.
        init_head: the head stage's ``init(key) -> HeadState``.
        init_backbone: backbone pretraining's ``init(key) -> BackboneState``, or None (a
            converted checkpoint: the ViT is initialised directly).
        key: split into the backbone's and the head's keys.

    Reuses the stages' (already compiled) initialisers where there are some.
    """
    key_backbone, key_head = jax.random.split(key)
    if init_backbone is not None:
        backbone_params = init_backbone(key_backbone).params["encoder"]
    else:
        video = np.zeros((1, 1, cfg.image_size, cfg.image_size, 3), np.float32)
        init = jax.jit(VisionTransformer(backbone_config).init)
        backbone_params = init(key_backbone, video)["params"]
    head_params = init_head(key_head).params
    return EncoderBundle(
        backbone_config,
        backbone_params,
        cfg.head,
        head_params,
        cfg.image_size,
        clip_frames=cfg.clip_frames,
    )


def _save_variant(
    path: Path,
    encoder: EncoderBundle,
    train_clips: np.ndarray,
    metadata: Mapping[str, Any],
) -> Path:
    """Writes ``encoder`` as a bundle standardised with its own training-frame statistics."""
    raw = encoder.with_embed_norm(None)
    return save_bundle(
        path,
        raw.backbone_config,
        raw.params["backbone"],
        raw.head,
        raw.params["head"],
        raw.image_size,
        metadata=metadata,
        clip_frames=raw.clip_frames,
        embed_norm=embedding_statistics(raw.embed_many(train_clips)),
    )


def write_variant_bundles(
    out_dir: str | Path,
    trained: EncoderBundle,
    random: EncoderBundle,
    train_clips: np.ndarray,
    metadata: Mapping[str, Any],
) -> dict[str, Path]:
    """Writes ``bundle_random/`` (``random`` as it is) and ``bundle_random_head/`` (the trained
    backbone with ``random``'s head) into ``out_dir``, each atomically.

    Args:
        out_dir: the encoder run directory (beside its ``bundle/``).
        trained: the trained encoder (its backbone is reused).
        random: a randomly initialised encoder of the same architecture.
        train_clips: the training frames' encoder inputs ``[N, ...]`` the statistics are
            computed on (what ``embed`` takes).
        metadata: common metadata (task, seed, ...); "variant", "backbone", "head" added.

    Returns:
        ``{"random": path, "random_head": path}``.
    """
    if (trained.backbone_config, trained.head, trained.image_size, trained.clip_frames) != (
        random.backbone_config,
        random.head,
        random.image_size,
        random.clip_frames,
    ):
        raise ValueError("the random encoder's architecture differs from the trained one's")
    out_dir = Path(out_dir)
    random_head = EncoderBundle(
        trained.backbone_config,
        trained.params["backbone"],
        trained.head,
        random.params["head"],
        trained.image_size,
        clip_frames=trained.clip_frames,
    )
    parts = {
        "random": (random, "random initialisation", "random initialisation"),
        "random_head": (random_head, "trained (as in bundle/)", "random initialisation"),
    }
    return {
        variant: _save_variant(
            out_dir / VARIANT_DIRS[variant],
            encoder,
            train_clips,
            {**metadata, "variant": variant, "backbone": backbone, "head": head},
        )
        for variant, (encoder, backbone, head) in parts.items()
    }


def ablation_metadata(
    cfg: PretrainConfig, run_dir: str | Path, seed: int, train_frames: int
) -> dict[str, Any]:
    """The ablation bundles' common metadata (both ways of writing them give the same)."""
    return {
        "task": cfg.task,
        "derived_from": str(Path(run_dir) / VARIANT_DIRS["trained"]),
        "random_seed": int(seed),
        "random_encoder": "the probe's random encoder 0 (key_random folded with 0)",
        "train_frames": int(train_frames),
        "seed": cfg.seed,
    }


def load_run_config(run_dir: str | Path) -> PretrainConfig:
    """The :class:`PretrainConfig` a run wrote to ``config.json`` (fields this version does not
    know are ignored, missing ones take their defaults)."""
    fields = json.loads((Path(run_dir) / "config.json").read_text())
    known = {f.name for f in dataclasses.fields(PretrainConfig)}
    kwargs: dict[str, Any] = {}
    for key, value in fields.items():
        if key not in known:
            continue
        if isinstance(value, list):
            value = tuple(value)
        if key in ("out_dir", "frame_dir", "backbone_checkpoint") and value is not None:
            value = Path(value)
        kwargs[key] = value
    return PretrainConfig(**kwargs)


def load_run_frames(run_dir: str | Path, cfg: PretrainConfig) -> FrameSet:
    """A run's frames: its config's ``frame_dir``, else its cached ``frames.npz``.

    Raises:
        FileNotFoundError: neither exists.
    """
    run_dir = Path(run_dir)
    if cfg.frame_dir is not None:
        return load_frame_dir(cfg.frame_dir)
    if (run_dir / "frames.npz").exists():
        return FrameSet.load(run_dir / "frames.npz")
    raise FileNotFoundError(f"{run_dir} has no frames.npz and its config names no frame_dir")


def load_encoder_run(run_dir: str | Path) -> tuple[PretrainConfig, FrameSet]:
    """A finished ``pretrain-encoder`` run's config and frames (its ``bundle/`` checked).

    Raises:
        FileNotFoundError: ``run_dir`` lacks config.json, bundle/ or its frames; the message
            names what is missing and what to pass.
    """
    run_dir = Path(run_dir)
    for name in ("config.json", "bundle"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(
                f"{run_dir} has no {name}: pass the out_dir of a finished `hanoiworld "
                "pretrain-encoder` run"
            )
    cfg = load_run_config(run_dir)
    return cfg, load_run_frames(run_dir, cfg)


def write_ablation_bundles(
    run_dir: str | Path, seed: int | None = None, out_dir: str | Path | None = None
) -> dict[str, Path]:
    """Writes the ablation bundles of a finished ``pretrain-encoder`` run.

    Args:
        run_dir: the run's ``out_dir`` (``config.json``, ``bundle/`` and ``frames.npz`` or
            the config's ``frame_dir``).
        seed: root seed of the random encoder (None: the run's seed, which gives the probe's
            first random encoder, the same one ``ablation_bundles=True`` writes).
        out_dir: where the bundles go (None: ``run_dir``, beside ``bundle/``).

    Returns:
        ``{"trained": run_dir/bundle, "random": ..., "random_head": ...}``.

    Raises:
        FileNotFoundError: ``run_dir`` lacks config.json, bundle/ or its frames.
    """
    from hanoiworld_jax.encoder.steps import make_backbone_step, make_head_step

    run_dir = Path(run_dir)
    cfg, frames = load_encoder_run(run_dir)
    train, _ = frames.split_episodes(cfg.holdout_fraction, cfg.seed)
    trained = load_bundle(run_dir / VARIANT_DIRS["trained"])
    seed = cfg.seed if seed is None else int(seed)
    # pretrain_encoder's split of its root key: (backbone, head, random, steps).
    key_random = jax.random.split(jax.random.key(seed), 4)[2]
    config = trained.backbone_config
    init_head = make_head_step(config, cfg.head, cfg.head_train, cfg.image_size)[0]
    init_bb = None
    if cfg.backbone_checkpoint is None:
        init_bb = make_backbone_step(config, cfg.backbone_train, cfg.image_size)[0]
    random = random_encoder(cfg, config, init_head, init_bb, jax.random.fold_in(key_random, 0))
    paths = write_variant_bundles(
        run_dir if out_dir is None else out_dir,
        trained,
        random,
        train.clips(cfg.clip_frames),
        ablation_metadata(cfg, run_dir, seed, len(train)),
    )
    return {"trained": run_dir / VARIANT_DIRS["trained"], **paths}
