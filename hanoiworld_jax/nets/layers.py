"""Basic Linen layers shared by the RSSM and its heads (device world: pure).

DreamerV3's building block is Dense -> LayerNorm -> SiLU; layer norm keeps activations in range
without tuning, SiLU is its activation. Layer-norm epsilon 1e-3 as in DreamerV3.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array

LAYER_NORM_EPS = 1e-3
"""Layer-norm epsilon (DreamerV3)."""


class NormedDense(nn.Module):
    """Dense (no bias: the norm's bias replaces it) -> LayerNorm -> SiLU.

    Attributes:
        features: output width.
    """

    features: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """[..., in] -> [..., features]."""
        x = nn.Dense(self.features, use_bias=False, name="dense")(x)
        x = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm")(x)
        return nn.silu(x)


class MLP(nn.Module):
    """``layers`` NormedDense blocks of width ``units``, then a plain Dense output layer.

    Attributes:
        out_dim: output width.
        units: hidden width.
        layers: number of hidden NormedDense blocks (0 makes it a single Dense).
        zero_init_output: start the output layer at zero (DreamerV3 does this for the reward and
            value heads so that they predict 0 and do not emit large early gradients).
    """

    out_dim: int
    units: int
    layers: int
    zero_init_output: bool = False

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """[..., in] -> [..., out_dim]."""
        for i in range(self.layers):
            x = NormedDense(self.units, name=f"hidden{i}")(x)
        init: Callable = (
            nn.initializers.zeros if self.zero_init_output else nn.initializers.lecun_normal()
        )
        return nn.Dense(self.out_dim, kernel_init=init, name="out")(x)


def flatten_trailing(x: Array, num: int) -> Array:
    """Merge the last ``num`` axes: e.g. stoch [..., S, K] -> [..., S*K]."""
    return jnp.reshape(x, x.shape[: x.ndim - num] + (-1,))
