"""The HanoiWorld agent: the RSSM agent on a frozen encoder's embeddings (device world).

Its observation model is the identity on the frozen V-JEPA 2 encoder's embedding x_t (the
bundle from the encoder stage runs once per env step, at collection time; replay holds its
float16 output, cast to float32 by the caller) plus an MLP decoder of that embedding whose
symlog squared error is the -log p(x|h,z) term of eq:L_pred.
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
from hanoiworld_jax.losses.world_model import symlog_mse
from hanoiworld_jax.nets.heads import EmbeddingDecoder

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class EmbeddingObsModel:
    """Observation model on precomputed embeddings: encode = identity, decode = MLP.

    Attributes:
        embed_dim: E, the frozen encoder's embedding width.
        units: decoder hidden width.
        layers: decoder hidden layers.
        obs_key: the Batch key holding the embedding.
    """

    embed_dim: int
    units: int
    layers: int
    obs_key: str = "embed"

    def __post_init__(self) -> None:
        if self.embed_dim < 1:
            raise ValueError(f"EmbeddingObsModel.embed_dim must be >= 1, got {self.embed_dim}")

    @property
    def decoder(self) -> EmbeddingDecoder:
        """The embedding decoder module."""
        return EmbeddingDecoder(self.embed_dim, self.units, self.layers)

    def init(self, key: Array, feat_dim: int) -> dict[str, Any]:
        """Decoder parameters (the encoder is frozen and lives outside the agent)."""
        return self.decoder.init(key, jnp.zeros((1, feat_dim), jnp.float32))

    def encode(self, params: dict[str, Any], obs: Array) -> Array:
        """[..., E] embeddings -> [..., E] float32 (identity)."""
        del params  # The encoder is frozen and ran at collection time.
        if obs.shape[-1] != self.embed_dim:
            raise ValueError(
                f"embedding width {obs.shape[-1]} != the agent's embed_dim {self.embed_dim}: "
                "build the agent with make_agent(cfg, embed_dim=<the encoder bundle's width>)"
            )
        return obs.astype(jnp.float32)

    def decode(self, params: dict[str, Any], feat: Array) -> Array:
        """[..., F] -> [..., E] predicted symlog(embedding)."""
        return self.decoder.apply(params, feat)

    def decoder_loss(self, decoded: Array, obs: Array) -> Array:
        """Symlog squared error summed over E: [B, T, E] x 2 -> [B, T]."""
        return symlog_mse(decoded, obs.astype(jnp.float32))


def make_agent(
    cfg: AgentConfig,
    embed_dim: int,
    action_spec: ActionSpec,
    *,
    world_model_losses: Mapping[str, LossTerm] | None = None,
    actor_critic_losses: Mapping[str, LossTerm] | None = None,
) -> WorldModelAgent:
    """The HanoiWorld agent for embeddings of width ``embed_dim``.

    Args:
        cfg: agent config (e.g. ``agent_config("quick")``).
        embed_dim: E of the frozen encoder bundle's output.
        action_spec: the task's action space (highway-env meta-actions: discrete, 5).
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}``, ``fn`` a
            pure ``WorldModelLossInputs -> [B, T]`` (:mod:`hanoiworld_jax.losses.extend`).
        actor_critic_losses: user actor-critic terms, ``fn`` a pure
            ``ActorCriticLossInputs -> [N, H]``.

    Returns:
        A :class:`WorldModelAgent` whose batches carry ``embed`` [B, T, E] float32.

    Raises:
        ValueError: a user term is malformed or its name clashes (see
            :class:`WorldModelAgent`).
    """
    obs_model = EmbeddingObsModel(
        embed_dim=embed_dim, units=cfg.world_model.units, layers=cfg.world_model.layers
    )
    return WorldModelAgent(
        cfg=cfg,
        action_spec=action_spec,
        obs_model=obs_model,
        world_model_losses=world_model_losses or (),
        actor_critic_losses=actor_critic_losses or (),
    )
