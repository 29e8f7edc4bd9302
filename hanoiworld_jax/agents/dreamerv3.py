"""The DreamerV3 pixel baseline: the RSSM agent on 64x64x3 frames (device world).

The observation model is the only part that differs from HanoiWorld
(:mod:`hanoiworld_jax.agents.hanoiworld`): a CNN encoder (:class:`~hanoiworld_jax.nets.conv.
ConvEncoder`) maps the frame to the embedding x_t the posterior reads, and a transposed-CNN
decoder (:class:`~hanoiworld_jax.nets.conv.ConvDecoder`) reconstructs the frame from
f = (h, z). Both train end to end with the world model (their parameters live under
``params["world_model"]["obs"]`` and follow the world-model optimiser); the RSSM, heads,
actor-critic, losses and train step are :mod:`hanoiworld_jax.agents.world_model_agent`'s.

Pixel scaling: ``encode`` and ``decoder_loss`` both map frames to ``x / 255 - 0.5`` in
[-0.5, 0.5] (DreamerV3 2023 feeds the encoder ``x / 255 - 0.5``; we also decode in that
space rather than adding 0.5 to the decoder's output, which is the same model). Frames may be
uint8 (replay, collector) or float already in [0, 255]. The decoder's term of eq:L_pred is
DreamerV3's image loss: the squared error summed over all H*W*C pixels (``MSEDist(..., 3,
"sum")``), i.e. -log p(x|h,z) of a unit-variance Gaussian up to a factor 2 and a constant.

Sizes (:data:`PIXEL_PRESETS`, named like :func:`hanoiworld_jax.agents.config.agent_config`):
``debug`` depth 4 (tests), ``quick`` depth 8 (2-core CPU), ``paper`` depth 32 (DreamerV3
2023's size S, which pairs a 512-wide GRU state, as the paper's world model has, with CNN
multiplier 32: 32 -> 64 -> 128 -> 256 channels, a 4096-wide embedding).

Measured on the 2-core CPU at B16 x T64 (load 4-5; 2048^2 matmul at 100-145 GFLOP/s; XLA
cost analysis, scan bodies counted once): the quick world model with depth 8 is 66 GFLOP and
3.3-3.7 s per update, with depth 16 157 GFLOP and 6.0-6.2 s (hence depth 8 for quick); paper
626 GFLOP and 18-20 s. The convolutions, not the RSSM, dominate at these sizes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from hanoiworld_jax.agents.config import ActionSpec, AgentConfig
from hanoiworld_jax.agents.world_model_agent import WorldModelAgent
from hanoiworld_jax.losses.extend import LossTerm
from hanoiworld_jax.nets.conv import ConvDecoder, ConvEncoder, encoder_embed_dim

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class PixelConfig:
    """The CNN observation model's size."""

    depth: int = 32
    """Channels of the encoder's first stage (doubling per stage); DreamerV3's CNN depth."""
    frame_size: int = 64
    """Height and width of the square RGB frames (the tasks render 64x64)."""
    min_res: int = 4
    """Spatial size of the encoder's last stage; stages = log2(frame_size / min_res)."""

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError(f"PixelConfig.depth must be >= 1, got {self.depth}")
        if self.min_res < 1:
            raise ValueError(f"PixelConfig.min_res must be >= 1, got {self.min_res}")
        ratio = self.frame_size // self.min_res
        if self.frame_size % self.min_res or ratio < 2 or ratio & (ratio - 1):
            raise ValueError(
                f"PixelConfig.frame_size: {self.frame_size} / min_res {self.min_res} must be a "
                "power of two >= 2"
            )

    @property
    def stages(self) -> int:
        """Number of stride-2 stages of encoder and decoder."""
        return (self.frame_size // self.min_res).bit_length() - 1

    @property
    def embed_dim(self) -> int:
        """Width of the encoder's flat output (min_res^2 * depth * 2^(stages-1))."""
        return encoder_embed_dim(self.depth, self.stages, (self.frame_size, self.frame_size))


PIXEL_PRESETS: dict[str, PixelConfig] = {
    "debug": PixelConfig(depth=4),
    "quick": PixelConfig(depth=8),
    "long": PixelConfig(depth=8),  # the long run preset changes the schedule only
    "long-x4": PixelConfig(depth=8),  # so does long-x4 (and the world model's loss scales)
    "paper": PixelConfig(depth=32),
}
"""CNN sizes matching :data:`hanoiworld_jax.agents.config.PRESETS` by name."""


def pixel_config(name: str) -> PixelConfig:
    """The named CNN size ("debug", "quick" or "paper")."""
    if name not in PIXEL_PRESETS:
        raise ValueError(f"unknown pixel preset {name!r}; choose one of {sorted(PIXEL_PRESETS)}")
    return PIXEL_PRESETS[name]


def scale_frames(frames: Array) -> Array:
    """uint8 (or float in [0, 255]) [..., H, W, C] -> float32 in [-0.5, 0.5]."""
    return frames.astype(jnp.float32) / 255.0 - 0.5


@dataclasses.dataclass(frozen=True)
class PixelObsModel:
    """Observation model on raw frames: CNN encoder, transposed-CNN decoder, pixel MSE.

    Params layout: ``{"encoder": <ConvEncoder params>, "decoder": <ConvDecoder params>}``.

    Attributes:
        pixel: the CNN size.
        obs_key: the Batch key holding the frames (uint8 [B, T, H, W, 3] in replay).
    """

    pixel: PixelConfig = PixelConfig()
    obs_key: str = "frame"

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(H, W, 3) of the frames."""
        return (self.pixel.frame_size, self.pixel.frame_size, 3)

    @property
    def embed_dim(self) -> int:
        """Width of ``encode``'s output."""
        return self.pixel.embed_dim

    @property
    def encoder(self) -> ConvEncoder:
        """The CNN encoder module."""
        return ConvEncoder(self.pixel.depth, self.pixel.stages)

    @property
    def decoder(self) -> ConvDecoder:
        """The transposed-CNN decoder module."""
        return ConvDecoder(self.pixel.depth, self.pixel.stages, self.frame_shape)

    def init(self, key: Array, feat_dim: int) -> dict[str, Any]:
        """Encoder and decoder parameters for features of width ``feat_dim``."""
        key_enc, key_dec = jax.random.split(key)
        return {
            "encoder": self.encoder.init(key_enc, jnp.zeros((1,) + self.frame_shape)),
            "decoder": self.decoder.init(key_dec, jnp.zeros((1, feat_dim), jnp.float32)),
        }

    def _check_frames(self, obs: Array) -> None:
        if tuple(obs.shape[-3:]) != self.frame_shape:
            raise ValueError(
                f"frames must be [..., {', '.join(map(str, self.frame_shape))}], got "
                f"{tuple(obs.shape)}; the pixel agent reads batch['{self.obs_key}'] (uint8)"
            )

    def encode(self, params: dict[str, Any], obs: Array) -> Array:
        """[..., H, W, 3] uint8 or float in [0, 255] -> [..., embed_dim] float32.

        Scaling to [-0.5, 0.5] happens here, so replay and the collector pass raw frames.
        """
        self._check_frames(obs)
        return self.encoder.apply(params["encoder"], scale_frames(obs))

    def decode(self, params: dict[str, Any], feat: Array) -> Array:
        """[..., F] -> [..., H, W, 3] predicted frame in [-0.5, 0.5] space (unbounded)."""
        return self.decoder.apply(params["decoder"], feat)

    def decoder_loss(self, decoded: Array, obs: Array) -> Array:
        """DreamerV3's image loss: squared error summed over pixels.

        Args:
            decoded: [B, T, H, W, 3] decoder output (the [-0.5, 0.5] space).
            obs: [B, T, H, W, 3] observed frames, uint8 or float in [0, 255].

        Returns:
            [B, T] sum over H, W, C of (decoded - (obs / 255 - 0.5))^2.
        """
        self._check_frames(obs)
        return jnp.sum((decoded - scale_frames(obs)) ** 2, axis=(-3, -2, -1))


def make_agent(
    cfg: AgentConfig,
    action_spec: ActionSpec,
    *,
    depth: int = PixelConfig().depth,
    world_model_losses: Mapping[str, LossTerm] | None = None,
    actor_critic_losses: Mapping[str, LossTerm] | None = None,
) -> WorldModelAgent:
    """The DreamerV3 pixel agent.

    Args:
        cfg: agent config (e.g. ``agent_config("quick")``); the same RSSM and actor-critic
            sizes as HanoiWorld's agent of that preset.
        action_spec: the task's action space (highway-env meta-actions: discrete, 5).
        depth: the CNN's base depth, e.g. ``pixel_config("quick").depth``.
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}``, ``fn`` a
            pure ``WorldModelLossInputs -> [B, T]`` (:mod:`hanoiworld_jax.losses.extend`).
        actor_critic_losses: user actor-critic terms, ``fn`` a pure
            ``ActorCriticLossInputs -> [N, H]``.

    Returns:
        A :class:`WorldModelAgent` whose batches carry ``frame`` [B, T, 64, 64, 3] uint8 and
        whose act function takes frames [N, 64, 64, 3].
    """
    obs_model = PixelObsModel(pixel=PixelConfig(depth=depth))
    return WorldModelAgent(
        cfg=cfg,
        action_spec=action_spec,
        obs_model=obs_model,
        world_model_losses=world_model_losses or (),
        actor_critic_losses=actor_critic_losses or (),
    )
