"""V-JEPA 2 vision transformer (encoder) and JEPA predictor in Flax Linen (device code).

Pure JAX: no torch, no I/O, PRNG keys only through `Module.init`. The parameter tree mirrors
the official PyTorch key names (``patch_embed.proj``, ``blocks_{i}.attn.qkv``, ``norm``,
``predictor_embed``, ``predictor_blocks_{i}``, ...) so conversion is a rename plus transposes.

Architecture (see /work/shared/reference/vjepa2.md):

- 3D tubelet patch embedding: Conv with kernel = stride = (tubelet, patch, patch); tokens are
  ordered time-major, then row, then column. A single frame is repeated to fill a tubelet.
- 3-axis RoPE on queries and keys. Each head gives ``s = 2*floor(floor(hd/3)/2)`` channels to
  each of time, height and width (in that order, at the start of the head) and leaves the rest
  unrotated. The frequency table is tiled twice while channels rotate in adjacent pairs, so the
  two channels of a pair use different angles: a bug of the released code that the released
  weights were trained with, kept on purpose.
- Pre-norm blocks with fused qkv (bias), exact erf GELU MLP, final LayerNorm (eps 1e-6), no CLS
  token, no pooling.

Shapes: B batch, T frames, H/W pixels, N = T'·H'·W' tokens, D = config.width.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.vjepa2.configs import VJEPA2Config, rope_axis_dim

__all__ = [
    "Predictor",
    "VisionTransformer",
    "apply_rope",
    "count_params",
    "grid_shape",
    "param_shapes",
    "predictor_param_shapes",
    "rope_positions",
    "rope_tables",
]

Array = jax.Array
Dtype = Any

# Truncated normal (std 0.02) for every kernel, as in the official training code. Only matters
# when training from scratch; converted checkpoints overwrite it.
_INIT_STD = 0.02
_ROPE_THETA = 10000.0


def grid_shape(config: VJEPA2Config, T: int, H: int, W: int) -> tuple[int, int, int]:
    """Token grid (T', H', W') the encoder produces for a T x H x W input.

    Args:
        config: the model config (patch and tubelet sizes).
        T: number of input frames; 1 (repeated to fill a tubelet) or a multiple of
            `config.tubelet_size`.
        H: input height in pixels, a multiple of `config.patch_size`.
        W: input width in pixels, a multiple of `config.patch_size`.

    Returns:
        (T', H', W') = (max(T // tubelet, 1), H // patch, W // patch).

    Raises:
        ValueError: naming the offending dimension and what would be accepted.
    """
    p, tub = config.patch_size, config.tubelet_size
    if T < 1:
        raise ValueError(f"video has T={T} frames; need at least 1")
    if T != 1 and T % tub:
        raise ValueError(
            f"video has T={T} frames; use 1 frame (repeated to fill a tubelet) or a multiple "
            f"of tubelet_size={tub} (e.g. {tub * (T // tub + 1)})"
        )
    for name, size in (("H", H), ("W", W)):
        if size < p or size % p:
            raise ValueError(
                f"video {name}={size} is not a positive multiple of patch_size={p}; "
                f"resize or crop it to e.g. {max(p, size // p * p)}"
            )
    return (1 if T == 1 else T // tub, H // p, W // p)


def rope_positions(ids: Array, grid: Sequence[int]) -> tuple[Array, Array, Array]:
    """Decodes flat token indices into integer (time, row, column) grid coordinates.

    Args:
        ids: [..., N] int flat indices into a T' x H' x W' grid (time-major raster order).
        grid: (T', H', W'); only H' and W' are used, so indices past T' keep working.

    Returns:
        (t, h, w), each [..., N] int32.
    """
    _, grid_h, grid_w = (int(g) for g in grid)
    ids = jnp.asarray(ids, jnp.int32)
    per_frame = grid_h * grid_w
    t = ids // per_frame
    rem = ids % per_frame
    return t, rem // grid_w, rem % grid_w


def rope_tables(ids: Array, grid: Sequence[int], head_dim: int) -> tuple[Array, Array]:
    """Cosine and sine tables for the 3-axis RoPE of tokens at flat positions `ids`.

    Each of the three axis chunks of size s uses ``omega_j = 10000^(-j/(s/2))`` for
    ``j < s/2``, tiled twice over the chunk (channel e uses ``omega_(e mod s/2)``); this is
    the released weights' quirk, see the module docstring.

    Args:
        ids: [B or 1, N] int flat token indices.
        grid: (T', H', W') used to decode the indices.
        head_dim: channels per head.

    Returns:
        (cos, sin), each [B or 1, N, 1, 3*s] float32 (broadcast over heads).
    """
    s = rope_axis_dim(head_dim)
    half = s // 2
    omega = 1.0 / (_ROPE_THETA ** (jnp.arange(half, dtype=jnp.float32) / half))
    chunks = []
    for pos in rope_positions(ids, grid):
        angle = pos.astype(jnp.float32)[..., None] * omega  # [B, N, s/2]
        chunks.append(jnp.concatenate([angle, angle], axis=-1))  # tiled, not interleaved
    angles = jnp.concatenate(chunks, axis=-1)[:, :, None, :]
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: Array, cos: Array, sin: Array) -> Array:
    """Rotates the first 3*s channels of each head in adjacent pairs; the rest pass through.

    For the pair (2i, 2i+1): ``out_2i = x_2i cos_2i - x_2i+1 sin_2i`` and
    ``out_2i+1 = x_2i+1 cos_2i+1 + x_2i sin_2i+1`` (different angles within a pair: the quirk).
    Pairs never straddle axis chunks because s is even.

    Args:
        x: [B, N, heads, head_dim] queries or keys.
        cos: [B or 1, N, 1, 3*s] from `rope_tables`.
        sin: same shape as `cos`.

    Returns:
        [B, N, heads, head_dim], same dtype as `x`.
    """
    rot = cos.shape[-1]
    if rot == 0:
        return x
    dtype = x.dtype
    # RoPE in float32 even for bf16 activations: angles up to ~100 rad lose all precision
    # in bf16.
    xr = x[..., :rot].astype(jnp.float32)
    x_even, x_odd = xr[..., 0::2], xr[..., 1::2]
    partner = jnp.stack([-x_odd, x_even], axis=-1).reshape(xr.shape)
    rotated = (xr * cos + partner * sin).astype(dtype)
    return jnp.concatenate([rotated, x[..., rot:]], axis=-1)


def count_params(params: Any) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(leaf.size for leaf in jax.tree_util.tree_leaves(params)))


def _kernel_init(scale: float = 1.0) -> nn.initializers.Initializer:
    return nn.initializers.truncated_normal(stddev=_INIT_STD * scale)


def _layer_norm(config: VJEPA2Config, name: str, dtype: Dtype) -> nn.LayerNorm:
    # use_fast_variance=False: E[(x-mean)^2] like torch, not E[x^2]-mean^2, which loses
    # precision on the large-mean activations of deep ViTs.
    return nn.LayerNorm(
        epsilon=config.layer_norm_eps, use_fast_variance=False, dtype=dtype, name=name
    )


class _Attention(nn.Module):
    """Multi-head self-attention with fused qkv and 3-axis RoPE on q and k."""

    width: int
    heads: int
    qkv_bias: bool
    proj_init_scale: float
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array, cos: Array, sin: Array) -> Array:
        B, N, _ = x.shape
        head_dim = self.width // self.heads
        qkv = nn.Dense(
            3 * self.width,
            use_bias=self.qkv_bias,
            kernel_init=_kernel_init(),
            dtype=self.dtype,
            name="qkv",
        )(x)
        # Rows of the torch weight are [q; k; v] with heads contiguous inside each.
        qkv = qkv.reshape(B, N, 3, self.heads, head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        q = apply_rope(q, cos, sin)
        k = apply_rope(k, cos, sin)
        out = jax.nn.dot_product_attention(q, k, v)  # scale head_dim**-0.5, no mask
        out = out.reshape(B, N, self.width)
        return nn.Dense(
            self.width,
            kernel_init=_kernel_init(self.proj_init_scale),
            dtype=self.dtype,
            name="proj",
        )(out)


class _Mlp(nn.Module):
    hidden: int
    width: int
    proj_init_scale: float
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = nn.Dense(self.hidden, kernel_init=_kernel_init(), dtype=self.dtype, name="fc1")(x)
        x = nn.gelu(x, approximate=False)  # exact erf GELU, as released
        return nn.Dense(
            self.width,
            kernel_init=_kernel_init(self.proj_init_scale),
            dtype=self.dtype,
            name="fc2",
        )(x)


class _Block(nn.Module):
    """Pre-norm transformer block: x + Attn(LN1(x)), then x + MLP(LN2(x))."""

    config: VJEPA2Config
    width: int
    heads: int
    mlp_hidden: int
    layer_id: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array, cos: Array, sin: Array) -> Array:
        # Official init divides attn.proj and mlp.fc2 weights by sqrt(2 * layer_id), 1-based.
        rescale = (2.0 * self.layer_id) ** -0.5
        y = _layer_norm(self.config, "norm1", self.dtype)(x)
        y = _Attention(
            self.width, self.heads, self.config.qkv_bias, rescale, self.dtype, name="attn"
        )(y, cos, sin)
        x = x + y
        y = _layer_norm(self.config, "norm2", self.dtype)(x)
        y = _Mlp(self.mlp_hidden, self.width, rescale, self.dtype, name="mlp")(y)
        return x + y


class _PatchEmbed(nn.Module):
    config: VJEPA2Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, video: Array) -> Array:
        cfg = self.config
        window = (cfg.tubelet_size, cfg.patch_size, cfg.patch_size)
        x = nn.Conv(
            cfg.width,
            kernel_size=window,
            strides=window,
            padding="VALID",
            kernel_init=_kernel_init(),
            dtype=self.dtype,
            name="proj",
        )(video)  # [B, T', H', W', D]
        B = x.shape[0]
        return x.reshape(B, -1, cfg.width)  # raster order: time, row, column


def _check_ids(ids: Array, name: str, batch: int, fix: str) -> None:
    if ids.ndim != 2 or ids.shape[0] != batch:
        raise ValueError(f"{name} must be [B={batch}, K] int indices, got shape {ids.shape}; {fix}")
    if not jnp.issubdtype(ids.dtype, jnp.integer):
        raise ValueError(f"{name} must have an integer dtype, got {ids.dtype}; cast to int32")


class VisionTransformer(nn.Module):
    """The V-JEPA 2 encoder.

    Attributes:
        config: architecture shapes.
        dtype: compute dtype (parameters stay float32). float32 on CPU.
    """

    config: VJEPA2Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, video: Array, keep_ids: Array | None = None) -> Array:
        """Encodes a video (or single frames) into tokens.

        Args:
            video: [B, T, H, W, C] float, already normalised, channels last. T = 1 (the frame
                is repeated to fill a tubelet) or a multiple of `tubelet_size`; H and W are
                multiples of `patch_size` (non-square allowed).
            keep_ids: optional [B, K] int flat token indices in [0, N) to keep (masked input):
                tokens are gathered right after the patch embedding and keep their true RoPE
                positions. Indices are not range-checked inside jit; out-of-range ones give
                garbage rows.

        Returns:
            [B, N, width] (or [B, K, width] with keep_ids) tokens after the final LayerNorm.

        Raises:
            ValueError: for a video of the wrong rank, channels or size, or bad keep_ids.
        """
        cfg = self.config
        if video.ndim != 5:
            raise ValueError(
                f"video must be [B, T, H, W, {cfg.in_chans}] channels-last, got shape "
                f"{video.shape}; add a time axis with video[:, None] for single frames"
            )
        B, T, H, W, C = video.shape
        if C != cfg.in_chans:
            raise ValueError(
                f"video has {C} channels in its last axis, config expects in_chans="
                f"{cfg.in_chans}; pass channels-last [B, T, H, W, C] (transpose NCHW inputs)"
            )
        grid = grid_shape(cfg, T, H, W)
        if T == 1:
            video = jnp.repeat(video, cfg.tubelet_size, axis=1)
        x = _PatchEmbed(cfg, self.dtype, name="patch_embed")(video.astype(self.dtype))
        if keep_ids is None:
            ids = jnp.arange(x.shape[1], dtype=jnp.int32)[None]
        else:
            keep_ids = jnp.asarray(keep_ids)
            _check_ids(keep_ids, "keep_ids", B, "pass one row of token indices per sample")
            ids = keep_ids.astype(jnp.int32)
            x = jnp.take_along_axis(x, ids[..., None], axis=1)
        cos, sin = rope_tables(ids, grid, cfg.head_dim)
        for i in range(cfg.depth):
            x = _Block(
                cfg,
                cfg.width,
                cfg.heads,
                cfg.mlp_hidden,
                layer_id=i + 1,
                dtype=self.dtype,
                name=f"blocks_{i}",
            )(x, cos, sin)
        return _layer_norm(cfg, "norm", self.dtype)(x)


class Predictor(nn.Module):
    """The V-JEPA 2 JEPA predictor: predicts encoder tokens at target positions.

    Attributes:
        config: architecture shapes (the `pred_*` fields and `width`).
        dtype: compute dtype (parameters stay float32).
    """

    config: VJEPA2Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        context_tokens: Array,
        context_ids: Array,
        target_ids: Array,
        grid: tuple[int, int, int],
        mask_index: int = 0,
    ) -> Array:
        """Predicts the tokens at `target_ids` from the context tokens.

        Context tokens are embedded to pred_width, learned mask tokens are placed at the target
        positions, all are sorted by flat index (as the official code does: attention is
        permutation-equivariant, so this only fixes the summation order), run through RoPE
        blocks with positions decoded from `grid`, normalised, projected back to `width` and
        returned at the targets in `target_ids` order.

        Args:
            context_tokens: [B, Nc, width] encoder outputs at the context positions.
            context_ids: [B, Nc] int flat indices of the context tokens.
            target_ids: [B, Nt] int flat indices to predict.
            grid: (T', H', W') token grid of the clip, used to decode the indices (the
                official code uses the config crop; here the actual grid).
            mask_index: which learned mask token to use (taken modulo the bank size).

        Returns:
            [B, Nt, width] predictions.

        Raises:
            ValueError: for inconsistent shapes or a malformed grid.
        """
        cfg = self.config
        if context_tokens.ndim != 3 or context_tokens.shape[-1] != cfg.width:
            raise ValueError(
                f"context_tokens must be [B, Nc, width={cfg.width}], got {context_tokens.shape}"
            )
        B, Nc, _ = context_tokens.shape
        context_ids = jnp.asarray(context_ids)
        target_ids = jnp.asarray(target_ids)
        _check_ids(context_ids, "context_ids", B, "give one index per context token")
        if context_ids.shape[1] != Nc:
            raise ValueError(
                f"context_ids has {context_ids.shape[1]} indices per sample but "
                f"context_tokens has {Nc} tokens; they must match"
            )
        _check_ids(target_ids, "target_ids", B, "give the indices to predict per sample")
        if len(grid) != 3 or any(int(g) < 1 for g in grid):
            raise ValueError(f"grid must be three positive ints (T', H', W'), got {grid!r}")
        Nt = target_ids.shape[1]

        x = nn.Dense(
            cfg.pred_width, kernel_init=_kernel_init(), dtype=self.dtype, name="predictor_embed"
        )(context_tokens.astype(self.dtype))
        # Zero init as in the release (pred_zero_init_mask_tokens=True).
        mask_tokens = self.param(
            "mask_tokens", nn.initializers.zeros, (cfg.pred_num_mask_tokens, cfg.pred_width)
        )
        target = jnp.broadcast_to(
            mask_tokens[mask_index % cfg.pred_num_mask_tokens].astype(self.dtype),
            (B, Nt, cfg.pred_width),
        )
        x = jnp.concatenate([x, target], axis=1)
        ids = jnp.concatenate([context_ids, target_ids], axis=1).astype(jnp.int32)

        order = jnp.argsort(ids, axis=1, stable=True)
        x = jnp.take_along_axis(x, order[..., None], axis=1)
        ids = jnp.take_along_axis(ids, order, axis=1)
        cos, sin = rope_tables(ids, grid, cfg.pred_head_dim)
        for i in range(cfg.pred_depth):
            x = _Block(
                cfg,
                cfg.pred_width,
                cfg.pred_heads,
                cfg.pred_mlp_hidden,
                layer_id=i + 1,
                dtype=self.dtype,
                name=f"predictor_blocks_{i}",
            )(x, cos, sin)
        x = _layer_norm(cfg, "predictor_norm", self.dtype)(x)
        unsort = jnp.argsort(order, axis=1)
        x = jnp.take_along_axis(x, unsort[..., None], axis=1)[:, Nc:]
        return nn.Dense(
            cfg.width, kernel_init=_kernel_init(), dtype=self.dtype, name="predictor_proj"
        )(x)


def param_shapes(config: VJEPA2Config) -> dict[str, Any]:
    """Shape/dtype tree (`jax.ShapeDtypeStruct` leaves) of `VisionTransformer(config)` params.

    Computed with `jax.eval_shape`, so nothing is allocated even for ViT-g.
    """
    p = config.patch_size
    video = jax.ShapeDtypeStruct((1, 1, p, p, config.in_chans), jnp.float32)
    variables = jax.eval_shape(
        lambda v: VisionTransformer(config).init(jax.random.key(0), v), video
    )
    return variables["params"]


def predictor_param_shapes(config: VJEPA2Config) -> dict[str, Any]:
    """Shape/dtype tree of `Predictor(config)` params (see `param_shapes`)."""
    tokens = jax.ShapeDtypeStruct((1, 1, config.width), jnp.float32)
    ids = jax.ShapeDtypeStruct((1, 1), jnp.int32)
    variables = jax.eval_shape(
        lambda c, i, t: Predictor(config).init(jax.random.key(0), c, i, t, (1, 1, 2)),
        tokens,
        ids,
        ids,
    )
    return variables["params"]
