"""The state-observation control: the RSSM agent on highway-env's Kinematics vector (device world).

``hanoiworld train --agent dreamerv3 --obs kinematics`` trains the same RSSM, reward and
continue heads and imagined actor-critic as the frame agents
(:mod:`hanoiworld_jax.agents.world_model_agent`, the same ``agent_config`` of the preset) on
the ego's and its nearest vehicles' kinematics (``float32 [D]``, D = 42 on the driving tasks,
:func:`hanoiworld_jax.envs.tasks.kinematics_observation_config`) instead of frames. What it
separates: if this control learns to drive and the frame agents do not, the RL core works and
the encoder is what fails to see; if it does not learn either, the RL core is at fault.

The observation model is DreamerV3's vector path: the encoder is an MLP on symlog(x) (DreamerV3
applies symlog to every vector input, so features of any scale enter alike) whose last hidden
layer is the embedding x_t the posterior reads; the decoder is an MLP from f = (h, z) that
predicts symlog(x), and its term of eq:L_pred is the squared error summed over the D features
(DreamerV3's ``MSEDist(..., "sum")`` on a symlog target; a unit-variance Gaussian's -log p is
half of it plus a constant). Both train end to end with the world model (their parameters
live under ``params["world_model"]["obs"]`` and follow the world-model optimiser).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.agents.config import ActionSpec, AgentConfig
from hanoiworld_jax.agents.world_model_agent import WorldModelAgent
from hanoiworld_jax.losses.extend import LossTerm
from hanoiworld_jax.losses.world_model import symlog_mse
from hanoiworld_jax.nets.dists import symlog
from hanoiworld_jax.nets.heads import EmbeddingDecoder
from hanoiworld_jax.nets.layers import NormedDense

Array = jax.Array


class VectorEncoder(nn.Module):
    """symlog(x) -> ``layers`` Dense -> LayerNorm -> SiLU blocks of width ``units``.

    DreamerV3's MLP encoder: no output layer, the last block's activations are the embedding
    (normalised and bounded below, like the CNN encoder's flattened activations).

    Attributes:
        units: hidden width (and the embedding width).
        layers: number of blocks (>= 1).
    """

    units: int
    layers: int

    @nn.compact
    def __call__(self, obs: Array) -> Array:
        """[..., D] raw state vector -> [..., units] float32."""
        x = symlog(obs.astype(jnp.float32))
        for i in range(self.layers):
            x = NormedDense(self.units, name=f"hidden{i}")(x)
        return x


@dataclasses.dataclass(frozen=True)
class VectorObsModel:
    """Observation model on state vectors: MLP encoder on symlog(x), symlog-MSE MLP decoder.

    Params layout: ``{"encoder": <VectorEncoder params>, "decoder": <EmbeddingDecoder
    params>}``.

    Attributes:
        obs_dim: D, the width of the state vector.
        units: encoder and decoder hidden width; the embedding width.
        layers: encoder and decoder hidden layers (the encoder has at least one).
        obs_key: the Batch key holding the vector (float32 [B, T, D] in replay).
    """

    obs_dim: int
    units: int
    layers: int
    obs_key: str = "vector"

    def __post_init__(self) -> None:
        if self.obs_dim < 1:
            raise ValueError(f"VectorObsModel.obs_dim must be >= 1, got {self.obs_dim}")
        if self.units < 1:
            raise ValueError(f"VectorObsModel.units must be >= 1, got {self.units}")

    @property
    def embed_dim(self) -> int:
        """Width of ``encode``'s output (the encoder's last hidden layer)."""
        return self.units

    @property
    def encoder(self) -> VectorEncoder:
        """The MLP encoder module; at least one layer, so that the embedding is learned even
        with ``layers=0`` (which would make it the bare symlog of the input)."""
        return VectorEncoder(self.units, max(self.layers, 1))

    @property
    def decoder(self) -> EmbeddingDecoder:
        """The MLP decoder module: f -> predicted symlog(x) [..., D]."""
        return EmbeddingDecoder(self.obs_dim, self.units, self.layers)

    def init(self, key: Array, feat_dim: int) -> dict[str, Any]:
        """Encoder and decoder parameters for features of width ``feat_dim``."""
        key_enc, key_dec = jax.random.split(key)
        return {
            "encoder": self.encoder.init(key_enc, jnp.zeros((1, self.obs_dim), jnp.float32)),
            "decoder": self.decoder.init(key_dec, jnp.zeros((1, feat_dim), jnp.float32)),
        }

    def _check_vector(self, obs: Array) -> None:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"state vectors must be [..., {self.obs_dim}], got {tuple(obs.shape)}; the "
                f"kinematics agent reads batch['{self.obs_key}'] (build it with "
                "make_agent(cfg, obs_dim=<the env's observation width>, ...))"
            )

    def encode(self, params: dict[str, Any], obs: Array) -> Array:
        """[..., D] raw state vectors -> [..., units] float32 (symlog inside)."""
        self._check_vector(obs)
        return self.encoder.apply(params["encoder"], obs)

    def decode(self, params: dict[str, Any], feat: Array) -> Array:
        """[..., F] -> [..., D] predicted symlog(x)."""
        return self.decoder.apply(params["decoder"], feat)

    def decoder_loss(self, decoded: Array, obs: Array) -> Array:
        """DreamerV3's vector loss: symlog squared error summed over features.

        Args:
            decoded: [B, T, D] decoder output (symlog space).
            obs: [B, T, D] observed raw state vectors.

        Returns:
            [B, T] sum over D of (decoded - symlog(obs))^2.
        """
        self._check_vector(obs)
        return symlog_mse(decoded, obs.astype(jnp.float32))


def make_agent(
    cfg: AgentConfig,
    obs_dim: int,
    action_spec: ActionSpec,
    *,
    world_model_losses: Mapping[str, LossTerm] | None = None,
    actor_critic_losses: Mapping[str, LossTerm] | None = None,
) -> WorldModelAgent:
    """The state-observation control agent for vectors of width ``obs_dim``.

    Args:
        cfg: agent config (e.g. ``agent_config("quick")``); the same RSSM and actor-critic
            sizes as the frame agents of that preset. The encoder and decoder take the world
            model's ``units`` and ``layers`` (as HanoiWorld's embedding decoder does).
        obs_dim: D of the env's observation (``KINEMATICS_DIM`` = 42 on the driving tasks).
        action_spec: the task's action space (highway-env meta-actions: discrete, 5).
        world_model_losses: user world-model terms ``{name: LossTerm(fn, scale)}``, ``fn`` a
            pure ``WorldModelLossInputs -> [B, T]`` (:mod:`hanoiworld_jax.losses.extend`).
        actor_critic_losses: user actor-critic terms, ``fn`` a pure
            ``ActorCriticLossInputs -> [N, H]``.

    Returns:
        A :class:`WorldModelAgent` whose batches carry ``vector`` [B, T, D] float32 and whose
        act function takes vectors [N, D].

    Raises:
        ValueError: a bad ``obs_dim``, or a user term that is malformed or whose name clashes
            (see :class:`WorldModelAgent`).
    """
    obs_model = VectorObsModel(
        obs_dim=obs_dim, units=cfg.world_model.units, layers=cfg.world_model.layers
    )
    return WorldModelAgent(
        cfg=cfg,
        action_spec=action_spec,
        obs_model=obs_model,
        world_model_losses=world_model_losses or (),
        actor_critic_losses=actor_critic_losses or (),
    )
