"""DreamerV3's pixel encoder and decoder (device world: pure Linen modules).

- :class:`ConvEncoder`: ``stages`` stride-2 4x4 convolutions whose channels double from a base
  ``depth`` (depth 32: 32 -> 64 -> 128 -> 256 over 64 -> 32 -> 16 -> 8 -> 4), each followed by a
  layer norm over channels and SiLU, then a flatten: [..., 64, 64, C] -> [..., 16 * 8 * depth].
- :class:`ConvDecoder`: the mirror image. A Dense projection of the feature f = (h, z) to the
  4x4 grid of the encoder's last stage (8 * depth channels), then stride-2 4x4 transposed
  convolutions halving the channels (each with layer norm and SiLU), and a last transposed
  convolution to the 3 colour channels with neither: [..., F] -> [..., 64, 64, 3].

The transposed convolutions are :class:`UpConv`: exactly a stride-2 4x4 transposed convolution
(same [4, 4, in, out] kernel parameter, same output as ``nn.ConvTranspose(..., padding="SAME")``,
tested), computed as a sub-pixel convolution (a 3x3 stride-1 convolution to 4x the channels,
then depth-to-space). Why: XLA:CPU differentiates ``conv_transpose`` very slowly; measured on
the 2-core CPU (load ~6-7), the kernel-and-input gradient of a 32x32 -> 64x64, 64 -> 32
channel layer on 256 frames took 85 s as a transposed convolution and 5.3 s in this form
(and 0.26 s vs 0.012 s for a debug-sized layer under the tests' ``-O0``), although the
sub-pixel form multiplies 2.25x more (structurally zero) kernel taps.

As in DreamerV3 (2023, ``ImageEncoderResnet``/``ImageDecoderResnet`` with no residual blocks)
the convolutions have no bias where a norm follows (the norm's bias replaces it), the norms
use epsilon 1e-3, and the decoder's output is unbounded (no sigmoid): it predicts pixels in
whatever space the caller's loss compares against (the pixel agent uses [-0.5, 0.5]).
Both modules take any number of leading axes (e.g. [B, T]) and fold them into one batch axis
for the convolutions.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.nets.layers import LAYER_NORM_EPS

Array = jax.Array

KERNEL = 4
"""Kernel size of every (transposed) convolution (DreamerV3)."""


def _norm_silu(x: Array, name: str) -> Array:
    """Layer norm over the channel axis, then SiLU."""
    return nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name=name)(x))


# For output parity a (row 2m + a) and 3x3 tap t (input row m + t - 1), the transposed
# convolution's kernel row is k = 2t - a when 0 <= k < 4, else no tap: lax.conv_transpose with
# "SAME" padding sends input row i through kernel row k to output row 2i + 2 - k. Index 4
# points at an appended zero row.
_TAP_INDEX = ((0, 2, 4), (4, 1, 3))


class UpConv(nn.Module):
    """Stride-2 4x4 transposed convolution ("SAME"), computed as a sub-pixel convolution.

    Equal to ``nn.ConvTranspose(features, (4, 4), strides=(2, 2), padding="SAME")`` with the
    same ``kernel`` [4, 4, in, out] (and ``bias``) parameters.

    Attributes:
        features: output channels.
        use_bias: add a learned bias.
    """

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """[N, H, W, in] -> [N, 2H, 2W, features]."""
        n, height, width, channels = x.shape
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (KERNEL, KERNEL, channels, self.features),
        )
        padded = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))
        index = jnp.asarray(_TAP_INDEX)  # [parity 2, tap 3]
        # [a, ty, b, tx, in, out] -> [ty, tx, in, (a, b, out)].
        sub = padded[index[:, :, None, None], index[None, None, :, :]]
        sub = jnp.transpose(sub, (1, 3, 4, 0, 2, 5)).reshape(3, 3, channels, 4 * self.features)
        y = jax.lax.conv_general_dilated(
            x, sub, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        # Depth-to-space: channel (a, b, out) of pixel (m, n) is output pixel (2m + a, 2n + b).
        y = y.reshape(n, height, width, 2, 2, self.features).transpose(0, 1, 3, 2, 4, 5)
        y = y.reshape(n, 2 * height, 2 * width, self.features)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,))
        return y


class ConvEncoder(nn.Module):
    """Stride-2 conv stack -> flat embedding.

    Attributes:
        depth: channels of the first stage; stage i has ``depth * 2**i``.
        stages: number of stride-2 stages (4 takes 64x64 to 4x4).
    """

    depth: int
    stages: int = 4

    @nn.compact
    def __call__(self, frames: Array) -> Array:
        """[..., H, W, C] float -> [..., (H / 2**stages) * (W / 2**stages) * depth * 2**(stages-1)].

        Args:
            frames: images already scaled by the caller (the pixel agent: [-0.5, 0.5]).

        Returns:
            The flattened last-stage activations, float32.
        """
        lead, (height, width, channels) = frames.shape[:-3], frames.shape[-3:]
        x = jnp.reshape(frames, (-1, height, width, channels)).astype(jnp.float32)
        for i in range(self.stages):
            x = nn.Conv(
                self.depth * 2**i,
                (KERNEL, KERNEL),
                strides=(2, 2),
                padding="SAME",
                use_bias=False,
                name=f"conv{i}",
            )(x)
            x = _norm_silu(x, f"norm{i}")
        return jnp.reshape(x, lead + (-1,))


class ConvDecoder(nn.Module):
    """Dense projection -> transposed-conv stack mirroring :class:`ConvEncoder` -> image.

    Attributes:
        depth: the encoder's base depth; the projection has ``depth * 2**(stages-1)`` channels.
        stages: number of stride-2 transposed convolutions (4 takes 4x4 to 64x64).
        out_shape: (H, W, C) of the reconstructed image; H and W divisible by ``2**stages``.
    """

    depth: int
    stages: int = 4
    out_shape: tuple[int, int, int] = (64, 64, 3)

    @nn.compact
    def __call__(self, feat: Array) -> Array:
        """[..., F] -> [..., H, W, C] float32 predicted pixels (unbounded)."""
        height, width, channels = self.out_shape
        scale = 2**self.stages
        if height % scale or width % scale:
            raise ValueError(
                f"ConvDecoder.out_shape {self.out_shape}: H and W must be divisible by "
                f"2**stages = {scale}"
            )
        lead = feat.shape[:-1]
        min_h, min_w = height // scale, width // scale
        top = self.depth * 2 ** (self.stages - 1)
        x = nn.Dense(min_h * min_w * top, name="proj")(feat.astype(jnp.float32))
        x = jnp.reshape(x, (-1, min_h, min_w, top))
        for i in reversed(range(1, self.stages)):
            x = UpConv(self.depth * 2 ** (i - 1), use_bias=False, name=f"deconv{i}")(x)
            x = _norm_silu(x, f"norm{i}")
        x = UpConv(channels, name="deconv0")(x)
        return jnp.reshape(x, lead + (height, width, channels))


def encoder_embed_dim(depth: int, stages: int = 4, frame_shape: tuple[int, int] = (64, 64)) -> int:
    """Width of :class:`ConvEncoder`'s output for ``frame_shape`` (H, W) images."""
    scale = 2**stages
    return (frame_shape[0] // scale) * (frame_shape[1] // scale) * depth * 2 ** (stages - 1)
