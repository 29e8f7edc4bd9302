"""Token masks for JEPA training (device world: pure JAX, keys passed explicitly).

Two kinds:

- :func:`random_patch_mask`: each sample masks a fixed number ``round(ratio * N)`` of tokens
  chosen uniformly at random (the paper's "patch-mask with random-masking" for the head stage).
- :func:`multiblock_mask`: V-JEPA's multi-block masks for backbone pretraining. Each generator
  (:class:`MultiBlockSpec`) draws ``num_blocks`` rectangles on the spatial token grid that span
  the full temporal extent (tubes); their union is the prediction target and the rest is the
  context the encoder sees. Block size is drawn once per batch, block positions per sample.

Deviation from V-JEPA, for a single compile: V-JEPA truncates the index lists to the batch
minimum, so shapes change every step. Here the target count is fixed per generator
(:func:`multiblock_target_count`, the expected union size); tokens inside the union are chosen
first, in random order, so a union larger than the count leaves a few of its tokens in the
context and a smaller one is topped up with random tokens. Shapes never change, so the train
step compiles once.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


def num_masked_tokens(num_tokens: int, mask_ratio: float) -> int:
    """``round(mask_ratio * num_tokens)``, checked to leave at least one token on each side.

    Raises:
        ValueError: if the ratio masks nothing or everything.
    """
    if not 0.0 < mask_ratio < 1.0:
        raise ValueError(f"mask_ratio must be in (0, 1), got {mask_ratio}")
    masked = int(round(mask_ratio * num_tokens))
    if not 1 <= masked <= num_tokens - 1:
        raise ValueError(
            f"mask_ratio={mask_ratio} masks {masked} of {num_tokens} tokens; it must mask at "
            "least one and keep at least one"
        )
    return masked


class PatchMask(NamedTuple):
    """A random patch mask with a fixed number of kept tokens per sample."""

    keep_ids: Array
    """``[B, K]`` int32, sorted ascending: the visible tokens (what the student's backbone sees)."""
    mask: Array
    """``[B, N]`` bool, True where the token is masked (``N - K`` per row)."""


def random_patch_mask(key: Array, batch: int, num_tokens: int, mask_ratio: float) -> PatchMask:
    """Masks ``round(mask_ratio * N)`` uniformly random tokens per sample.

    Args:
        key: PRNG key.
        batch: B.
        num_tokens: N, tokens per sample.
        mask_ratio: fraction of tokens masked, in (0, 1).

    Returns:
        :class:`PatchMask` with ``keep_ids [B, N - M]`` and ``mask [B, N]``.
    """
    masked = num_masked_tokens(num_tokens, mask_ratio)
    noise = jax.random.uniform(key, (batch, num_tokens))
    order = jnp.argsort(noise, axis=1)  # a uniformly random permutation per row
    keep_ids = jnp.sort(order[:, masked:], axis=1).astype(jnp.int32)
    mask = jnp.ones((batch, num_tokens), bool)
    mask = mask.at[jnp.arange(batch)[:, None], keep_ids].set(False)
    return PatchMask(keep_ids=keep_ids, mask=mask)


@dataclasses.dataclass(frozen=True)
class FutureSpec:
    """Predict the clip's last tubelet from the tubelets before it (all of their tokens).

    Needs at least two tubelets (e.g. 4-frame clips with tubelet 2). Spatial multi-block tubes
    hide the same patch at every time step, so whatever is in a hidden patch that its
    neighbours do not show (another car) cannot be predicted, and the encoder gains by not
    representing it. Across time it can be: a car and the lane markings are where the previous
    tubelet and the motion put them, which rewards representing them and their motion.
    """


@dataclasses.dataclass(frozen=True)
class MultiBlockSpec:
    """One V-JEPA multi-block mask generator."""

    num_blocks: int = 8
    """Rectangles per sample whose union is the target (8 short-range, 2 long-range in V-JEPA)."""
    spatial_scale: tuple[float, float] = (0.15, 0.15)
    """Range of a block's area as a fraction of the spatial grid (V-JEPA: 0.15 or 0.7)."""
    aspect_ratio: tuple[float, float] = (0.75, 1.5)
    """Range of a block's height / width, sampled log-uniformly."""

    def __post_init__(self) -> None:
        if self.num_blocks < 1:
            raise ValueError(f"MultiBlockSpec.num_blocks must be >= 1, got {self.num_blocks}")
        lo, hi = self.spatial_scale
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(
                f"MultiBlockSpec.spatial_scale must satisfy 0 < lo <= hi < 1, got "
                f"{self.spatial_scale}"
            )
        lo, hi = self.aspect_ratio
        if not 0.0 < lo <= hi:
            raise ValueError(
                f"MultiBlockSpec.aspect_ratio must satisfy 0 < lo <= hi, got {self.aspect_ratio}"
            )


SHORT_RANGE = MultiBlockSpec(num_blocks=8, spatial_scale=(0.15, 0.15))
"""V-JEPA 2's first generator: 8 blocks of 15 % of the area each."""
LONG_RANGE = MultiBlockSpec(num_blocks=2, spatial_scale=(0.7, 0.7))
"""V-JEPA 2's second generator: 2 blocks of 70 % of the area each."""


def _block_side(area: float | Array, aspect: float | Array, limit: int) -> Array:
    """V-JEPA block side: ``round(sqrt(area * aspect))`` clipped to ``[1, limit - 1]``."""
    side = jnp.round(jnp.sqrt(area * aspect))
    return jnp.clip(side, 1, limit - 1).astype(jnp.int32)


def multiblock_target_count(spec: MultiBlockSpec, grid: tuple[int, int, int]) -> int:
    """Fixed number of target tokens for a generator: the expected size of the block union.

    Uses the nominal block (mid-range scale, aspect 1) of area fraction ``a`` and treats block
    positions as independent: ``E[union] = (1 - (1 - a)^num_blocks) * h * w`` per time step.

    Args:
        spec: the generator.
        grid: ``(t, h, w)`` token grid; every block spans all ``t``.

    Returns:
        Target tokens per sample, in ``[t, t * (h * w - 1)]``.
    """
    t, h, w = grid
    if h < 2 or w < 2:
        raise ValueError(f"multi-block masks need a spatial grid of at least 2x2, got {(h, w)}")
    area = 0.5 * (spec.spatial_scale[0] + spec.spatial_scale[1]) * h * w
    side_h = min(max(round(math.sqrt(area)), 1), h - 1)
    side_w = min(max(round(math.sqrt(area)), 1), w - 1)
    fraction = side_h * side_w / (h * w)
    covered = (1.0 - (1.0 - fraction) ** spec.num_blocks) * h * w
    per_frame = min(max(int(round(covered)), 1), h * w - 1)
    return t * per_frame


FUTURE = FutureSpec()
"""The future-tubelet generator."""


class BlockMask(NamedTuple):
    """Context and target token ids of a multi-block mask (flat ids in t, row, col order)."""

    context_ids: Array
    """``[B, Nc]`` int32, sorted: tokens the student encoder sees."""
    target_ids: Array
    """``[B, Nt]`` int32, sorted: tokens the predictor must predict."""


def multiblock_mask(
    key: Array, batch: int, grid: tuple[int, int, int], spec: MultiBlockSpec
) -> BlockMask:
    """V-JEPA multi-block mask with fixed context/target counts (see the module docstring).

    Args:
        key: PRNG key.
        batch: B.
        grid: ``(t, h, w)`` token grid of one clip.
        spec: the generator.

    Returns:
        :class:`BlockMask` with ``Nt = multiblock_target_count(spec, grid)`` and
        ``Nc = t * h * w - Nt``; context and target are disjoint and cover every token.
    """
    t, h, w = grid
    num_targets = multiblock_target_count(spec, grid)
    key_scale, key_aspect, key_top, key_left, key_order = jax.random.split(key, 5)
    # Block size once per batch (as V-JEPA's collator), positions per sample and block.
    scale = jax.random.uniform(
        key_scale, minval=spec.spatial_scale[0], maxval=spec.spatial_scale[1]
    )
    log_aspect = jax.random.uniform(
        key_aspect,
        minval=math.log(spec.aspect_ratio[0]),
        maxval=math.log(spec.aspect_ratio[1]),
    )
    area = scale * h * w
    block_h = _block_side(area, jnp.exp(log_aspect), h)
    block_w = _block_side(area, jnp.exp(-log_aspect), w)
    shape = (batch, spec.num_blocks)
    top = jax.random.randint(key_top, shape, 0, h - block_h + 1)
    left = jax.random.randint(key_left, shape, 0, w - block_w + 1)
    rows = jnp.arange(h)
    cols = jnp.arange(w)
    in_rows = (rows >= top[..., None]) & (rows < (top + block_h)[..., None])  # [B, n, h]
    in_cols = (cols >= left[..., None]) & (cols < (left + block_w)[..., None])  # [B, n, w]
    union = jnp.any(in_rows[..., :, None] & in_cols[..., None, :], axis=1)  # [B, h, w]
    # Tubes: the same spatial mask at every time step, flattened t-major like the tokens.
    union = jnp.broadcast_to(union[:, None], (batch, t, h, w)).reshape(batch, t * h * w)
    # Union tokens first (priority >= 1), each group in random order; take the top Nt.
    priority = union.astype(jnp.float32) + jax.random.uniform(key_order, union.shape)
    order = jnp.argsort(-priority, axis=1)
    target_ids = jnp.sort(order[:, :num_targets], axis=1).astype(jnp.int32)
    context_ids = jnp.sort(order[:, num_targets:], axis=1).astype(jnp.int32)
    return BlockMask(context_ids=context_ids, target_ids=target_ids)


def future_mask(batch: int, grid: tuple[int, int, int]) -> BlockMask:
    """Context = every token of the first ``t - 1`` tubelets, target = the last tubelet.

    Args:
        batch: B.
        grid: ``(t, h, w)`` with ``t >= 2``.

    Returns:
        :class:`BlockMask` with ``Nc = (t - 1) * h * w`` and ``Nt = h * w`` (same every row).
    """
    t, h, w = grid
    if t < 2:
        raise ValueError(
            f"the 'future' mask needs clips of at least two tubelets, got a token grid {grid}; "
            "use longer pretraining clips (backbone_clip_frames=4 with tubelet 2)"
        )
    split = (t - 1) * h * w
    ids = jnp.arange(t * h * w, dtype=jnp.int32)
    context = jnp.broadcast_to(ids[:split], (batch, split))
    target = jnp.broadcast_to(ids[split:], (batch, h * w))
    return BlockMask(context_ids=context, target_ids=target)


def sample_mask(
    key: Array, batch: int, grid: tuple[int, int, int], spec: MultiBlockSpec | FutureSpec
) -> BlockMask:
    """The mask of one generator: :func:`multiblock_mask` or :func:`future_mask`."""
    if isinstance(spec, FutureSpec):
        return future_mask(batch, grid)
    return multiblock_mask(key, batch, grid, spec)
