"""Frame preprocessing and the pure embedding function (device world).

``embed(clips uint8 [N, H, W, 3] or [N, 2, H, W, 3]) -> float32 [N, E]`` is: scale to [0, 1],
normalise with the ImageNet mean/std (what V-JEPA 2 was trained with), resize to the backbone's
input size when it differs, encode with the frozen backbone (a still frame is repeated to fill
a tubelet; a two-frame clip ``(o_{t-1}, o_t)`` is one real tubelet, see
:mod:`~hanoiworld_jax.encoder.clips`), project with the student bottleneck, run the spatial
predictor on the full (unmasked) token grid and pool.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from hanoiworld_jax.encoder.config import HeadConfig
from hanoiworld_jax.nets.jepa_head import JEPAHead, pool_embedding
from hanoiworld_jax.vjepa2.configs import VJEPA2Config
from hanoiworld_jax.vjepa2.model import VisionTransformer, grid_shape

Array = jax.Array
Params = Any

IMAGENET_MEAN = (0.485, 0.456, 0.406)
"""Per-channel RGB mean of V-JEPA 2's input normalisation."""
IMAGENET_STD = (0.229, 0.224, 0.225)
"""Per-channel RGB std of V-JEPA 2's input normalisation."""


def preprocess_frames(frames: Array, image_size: int) -> Array:
    """uint8 frames or clips -> normalised video for the backbone.

    Args:
        frames: ``[B, H, W, 3]`` uint8 RGB still frames, or ``[B, T, H, W, 3]`` clips.
        image_size: backbone input side S; frames are bilinearly resized to S x S if needed.

    Returns:
        ``[B, T, S, S, 3]`` float32 (T = 1 for still frames), ``((x / 255) - mean) / std`` per
        channel.
    """
    if frames.ndim not in (4, 5) or frames.shape[-1] != 3:
        raise ValueError(
            f"frames must be [B, H, W, 3] or clips [B, T, H, W, 3] RGB, got shape {frames.shape}"
        )
    x = frames.astype(jnp.float32) / 255.0
    x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    if x.ndim == 4:
        x = x[:, None]
    batch, time, height, width, _ = x.shape
    if (height, width) != (image_size, image_size):
        # Resize after normalisation: it is linear per channel, so the order does not matter.
        x = jax.image.resize(x, (batch, time, image_size, image_size, 3), method="bilinear")
    return x


def token_grid(backbone_config: VJEPA2Config, image_size: int) -> tuple[int, int]:
    """``(h, w)`` token grid of one frame at ``image_size`` (8x8 for tiny at 64 px)."""
    _, h, w = grid_shape(backbone_config, 1, image_size, image_size)
    return h, w


def check_pooling(head: HeadConfig, grid: tuple[int, int]) -> None:
    """Raises ValueError if grid pooling cannot tile the token grid."""
    if head.pooling == "grid" and (grid[0] % head.pool_grid[0] or grid[1] % head.pool_grid[1]):
        raise ValueError(
            f"pool_grid={head.pool_grid} does not divide the {grid[0]}x{grid[1]} token grid; "
            "choose a divisor (e.g. (4, 4) for an 8x8 grid) or pooling='mean'"
        )


def make_embed_fn(
    backbone_config: VJEPA2Config, head: HeadConfig, image_size: int
) -> Callable[[Params, Array], Array]:
    """Builds the pure embedding function (jit it; params are an argument, not constants).

    Args:
        backbone_config: architecture of the frozen backbone.
        head: head architecture and pooling.
        image_size: backbone input side in pixels.

    Returns:
        ``embed(params, frames) -> [B, E] float32`` with ``params = {"backbone": ...,
        "head": ...}`` and ``frames`` uint8 still frames ``[B, H, W, 3]`` or clips
        ``[B, T, H, W, 3]`` (T = 1 or the tubelet size: one temporal token).
    """
    grid = token_grid(backbone_config, image_size)
    check_pooling(head, grid)
    backbone = VisionTransformer(backbone_config)
    jepa_head = head.module()

    def embed(params: Params, frames: Array) -> Array:
        video = preprocess_frames(frames, image_size)
        tokens = backbone.apply({"params": params["backbone"]}, video)
        out = jepa_head.apply({"params": params["head"]}, tokens, grid, method=JEPAHead.embed)
        return pool_embedding(out, head.pooling, head.pool_grid)

    return embed


def make_token_features_fn(
    backbone_config: VJEPA2Config, head: HeadConfig, image_size: int
) -> Callable[[Params, Array], Array]:
    """The backbone's own tokens, pooled as the embedding is (a probe diagnostic, no head).

    Separates what backbone pretraining learned from what the head stage does: the probe scores
    these for the trained and the random backbones as well as the full embeddings.

    Returns:
        ``features(backbone_params, frames) -> [B, cells * width] float32`` (``[B, width]`` for
        "mean" pooling), frames as :func:`make_embed_fn` takes them.
    """
    grid = token_grid(backbone_config, image_size)
    check_pooling(head, grid)
    backbone = VisionTransformer(backbone_config)

    def features(backbone_params: Params, frames: Array) -> Array:
        tokens = backbone.apply({"params": backbone_params}, preprocess_frames(frames, image_size))
        tokens = tokens.reshape(tokens.shape[0], *grid, -1)
        return pool_embedding(tokens, head.pooling, head.pool_grid)

    return features
