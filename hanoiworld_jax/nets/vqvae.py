"""VQ-VAE of the VQ-VAE + ConvLSTM + PPO baseline (after Robine et al. 2020; device world).

- :class:`VQEncoder`: three stride-2 4x4 convolutions (layer norm, SiLU) and a 1x1 projection:
  [..., 64, 64, 3] -> [..., 8, 8, code_dim] continuous latents z_e.
- :func:`quantize`: nearest codebook vector per grid cell, the straight-through estimator and
  the commitment term; :func:`ema_update` moves the codebook towards the latents assigned to
  it (exponential moving averages of cluster sizes and sums, Laplace-smoothed, as in van den
  Oord et al. 2017, appendix A.1). The codebook has no gradient: it lives outside ``params``.
- :class:`VQDecoder`: 3x3 convolution at 8x8, then stride-2 4x4 transposed convolutions
  (:class:`~hanoiworld_jax.nets.conv.UpConv`) back to [..., 64, 64, 3].

Grid: 8x8 at 64x64 input (three downsamplings; Robine et al. had 6x6 at 96x96 with four). An
8x8-pixel cell is 6.4 m at the tasks' 1.25 px/m: about one car length, so a car sits in one or
two cells; 6x6 would need a resize, since 64 is not a multiple of 6.
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from hanoiworld_jax.nets.conv import KERNEL, UpConv
from hanoiworld_jax.nets.layers import LAYER_NORM_EPS

Array = jax.Array


def _norm_silu(x: Array, name: str) -> Array:
    return nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name=name)(x))


class VQEncoder(nn.Module):
    """Frames -> continuous latents on the code grid.

    Attributes:
        depth: channels of the first stage (stages: depth, 2 depth, 2 depth).
        code_dim: D, width of a code vector.
        stages: stride-2 stages (3: 64x64 -> 8x8).
    """

    depth: int
    code_dim: int
    stages: int = 3

    @nn.compact
    def __call__(self, frames: Array) -> Array:
        """[..., H, W, 3] float (scaled by the caller) -> [..., H/8, W/8, code_dim] float32."""
        lead, shape = frames.shape[:-3], frames.shape[-3:]
        x = jnp.reshape(frames, (-1,) + shape).astype(jnp.float32)
        for i in range(self.stages):
            width = self.depth * min(2**i, 2)
            x = nn.Conv(width, (KERNEL, KERNEL), (2, 2), "SAME", use_bias=False, name=f"conv{i}")(x)
            x = _norm_silu(x, f"norm{i}")
        x = nn.Conv(self.code_dim, (1, 1), name="proj")(x)
        return jnp.reshape(x, lead + x.shape[1:])


class VQDecoder(nn.Module):
    """Code vectors on the grid -> frame (unbounded, in the caller's pixel space).

    Attributes:
        depth: the encoder's base depth.
        stages: stride-2 upsamplings (3: 8x8 -> 64x64).
        channels: output colour channels.
    """

    depth: int
    stages: int = 3
    channels: int = 3

    @nn.compact
    def __call__(self, codes: Array) -> Array:
        """[..., h, w, D] -> [..., h * 2**stages, w * 2**stages, channels] float32."""
        lead, shape = codes.shape[:-3], codes.shape[-3:]
        x = jnp.reshape(codes, (-1,) + shape).astype(jnp.float32)
        x = nn.Conv(self.depth * 2, (3, 3), padding="SAME", use_bias=False, name="conv_in")(x)
        x = _norm_silu(x, "norm_in")
        for i in reversed(range(1, self.stages)):
            x = UpConv(self.depth * min(2 ** (i - 1), 2), use_bias=False, name=f"deconv{i}")(x)
            x = _norm_silu(x, f"norm{i}")
        x = UpConv(self.channels, name="deconv0")(x)
        return jnp.reshape(x, lead + x.shape[1:])


class Codebook(flax.struct.PyTreeNode):
    """The EMA codebook's state (no gradients; updated by :func:`ema_update`).

    Attributes:
        embedding: [K, D] code vectors e_k.
        cluster_size: [K] EMA of how many latents chose each code per batch.
        embed_sum: [K, D] EMA of the sum of the latents that chose each code.
    """

    embedding: Array
    cluster_size: Array
    embed_sum: Array


def init_codebook(key: Array, num_codes: int, code_dim: int) -> Codebook:
    """K random unit-scale vectors; the EMA statistics start as if each code had one latent."""
    embedding = jax.random.normal(key, (num_codes, code_dim), jnp.float32)
    return Codebook(embedding, jnp.ones((num_codes,), jnp.float32), embedding)


def nearest_code(embedding: Array, latents: Array) -> Array:
    """Index of the nearest code (squared Euclidean distance) per latent.

    Args:
        embedding: [K, D].
        latents: [..., D].

    Returns:
        int32 [...] indices in [0, K).
    """
    flat = latents.reshape(-1, latents.shape[-1])
    distances = (
        jnp.sum(flat**2, axis=-1, keepdims=True)
        - 2.0 * flat @ embedding.T
        + jnp.sum(embedding**2, axis=-1)[None]
    )
    return jnp.argmin(distances, axis=-1).astype(jnp.int32).reshape(latents.shape[:-1])


def quantize(embedding: Array, latents: Array) -> tuple[Array, Array, Array]:
    """Vector quantisation with the straight-through estimator.

    Args:
        embedding: [K, D] codebook (treated as a constant).
        latents: [..., D] encoder outputs z_e.

    Returns:
        (quantized, indices, commitment): quantized [..., D] equals e_{k(z)} in the forward pass
        and passes gradients to ``latents`` unchanged (z_e + sg(e - z_e)); indices int32 [...];
        commitment [] = mean over latents and dims of (z_e - sg(e))^2 (multiply by beta).
    """
    embedding = jax.lax.stop_gradient(embedding)
    indices = nearest_code(embedding, latents)
    codes = embedding[indices]
    commitment = jnp.mean((latents - codes) ** 2)
    quantized = latents + jax.lax.stop_gradient(codes - latents)
    return quantized, indices, commitment


def ema_update(
    codebook: Codebook, latents: Array, indices: Array, *, decay: float, eps: float = 1e-5
) -> Codebook:
    """One EMA step of the codebook towards the latents assigned to each code.

    n_k <- decay n_k + (1 - decay) |{i: k_i = k}|;  m_k <- decay m_k + (1 - decay) sum z_i;
    e_k = m_k / n~_k with Laplace smoothing n~_k = (n_k + eps) / (n + K eps) * n, n = sum n_k
    (so an unused code keeps its vector instead of dividing by zero).

    Args:
        codebook: the current state.
        latents: [..., D] encoder outputs (gradients are stopped here).
        indices: [...] their nearest codes.
        decay: EMA decay (0.99).
        eps: smoothing.
    """
    latents = jax.lax.stop_gradient(latents).reshape(-1, latents.shape[-1])
    num_codes = codebook.embedding.shape[0]
    onehot = jax.nn.one_hot(indices.reshape(-1), num_codes, dtype=jnp.float32)  # [N, K]
    cluster_size = decay * codebook.cluster_size + (1.0 - decay) * jnp.sum(onehot, axis=0)
    embed_sum = decay * codebook.embed_sum + (1.0 - decay) * onehot.T @ latents
    total = jnp.sum(cluster_size)
    smoothed = (cluster_size + eps) / (total + num_codes * eps) * total
    return Codebook(embed_sum / smoothed[:, None], cluster_size, embed_sum)


def perplexity(indices: Array, num_codes: int) -> Array:
    """exp(entropy) of the codes' usage in a batch: 1 (one code) to K (uniform)."""
    usage = jnp.mean(jax.nn.one_hot(indices.reshape(-1), num_codes, dtype=jnp.float32), axis=0)
    return jnp.exp(-jnp.sum(usage * jnp.log(usage + 1e-10)))
