"""HanoiWorld encoder head: bottleneck, student spatial predictor, EMA teacher (device world).

Paper, "V-JEPA 2 Based Encoder": a frozen V-JEPA 2 backbone gives ``width``-channel tokens on
an ``h x w`` grid per frame. A trainable **bottleneck** Linear(width -> D=128) projects every
token. The **student** sees a masked view: the bottleneck tokens of the masked patches are
replaced by a learnable mask token Delta_y, and a 2D CNN **spatial predictor** over the token
grid (3x3 conv, GELU, 3x3 conv, GELU, 1x1 conv, 128 channels) predicts every token. The
**teacher** is an EMA copy of the bottleneck (eq:ema_update, tau = 0.996) applied to the
backbone tokens of the full frame; it receives no gradient.

Parameter layout (what the encoder bundle stores as the head)::

    {"bottleneck": {"Dense_0": {...}},
     "spatial_predictor": {"conv1": ..., "conv2": ..., "conv3": ...},
     "mask_token": [D]}

The teacher's parameters are ``{"bottleneck": ...}`` only (:func:`init_teacher`).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array
Params = Any

EMA_TAU = 0.996
"""The paper's EMA momentum for the teacher bottleneck (eq:ema_update)."""


class Bottleneck(nn.Module):
    """Per-token Linear projection ``[..., width] -> [..., features]``."""

    features: int = 128
    """D, the bottleneck width (128 in the paper)."""

    @nn.compact
    def __call__(self, tokens: Array) -> Array:
        """Projects tokens.

        Args:
            tokens: ``[..., width]`` float32 backbone tokens.

        Returns:
            ``[..., features]`` float32.
        """
        return nn.Dense(self.features)(tokens)


class SpatialPredictor(nn.Module):
    """Student 2D CNN over the token grid: 3x3 conv, GELU, 3x3 conv, GELU, 1x1 conv."""

    features: int = 128
    """Output channels (D)."""
    hidden: int = 128
    """Channels of the two 3x3 convolutions."""
    residual: bool = False
    """Add the input grid to the output (``grid + convs(grid)``; needs ``D == features``), so
    each visible token keeps its own content and the convolutions add context; masked cells
    start from the mask token."""

    @nn.compact
    def __call__(self, grid: Array) -> Array:
        """Predicts every token from its neighbourhood.

        Args:
            grid: ``[B, h, w, D]`` float32 token grid (mask tokens at masked patches).

        Returns:
            ``[B, h, w, features]`` float32.
        """
        # SAME padding keeps the grid size; two 3x3 convs give a 5x5 receptive field, enough
        # to fill a masked patch from its neighbours on an 8x8 (or 16x16) grid.
        x = nn.Conv(self.hidden, (3, 3), padding="SAME", name="conv1")(grid)
        x = nn.gelu(x, approximate=False)
        x = nn.Conv(self.hidden, (3, 3), padding="SAME", name="conv2")(x)
        x = nn.gelu(x, approximate=False)
        out = nn.Conv(self.features, (1, 1), name="conv3")(x)
        return grid + out if self.residual else out


class JEPAHead(nn.Module):
    """Student branch of the encoder head: bottleneck + mask token + spatial predictor.

    Tokens are in the backbone's raster order (row-major over the ``h x w`` grid), one frame
    (one tubelet) per batch element.
    """

    features: int = 128
    """D, the bottleneck width and the predictor's output channels."""
    hidden: int = 128
    """Channels of the spatial predictor's 3x3 convolutions."""
    residual: bool = False
    """Residual spatial predictor (see :class:`SpatialPredictor`)."""

    def setup(self) -> None:
        self.bottleneck = Bottleneck(self.features)
        self.spatial_predictor = SpatialPredictor(self.features, self.hidden, self.residual)
        # Delta_y: one learnable token shared by all masked positions. Zero init as V-JEPA's
        # predictor mask tokens: the predictor first sees "nothing here" and learns from there.
        self.mask_token = self.param("mask_token", nn.initializers.zeros, (self.features,))

    def __call__(self, tokens: Array, mask: Array, grid: tuple[int, int]) -> Array:
        """Student prediction from a masked view of the tokens.

        Args:
            tokens: ``[B, N, width]`` backbone tokens with ``N = h * w``. Rows at masked
                positions are ignored (replaced by the mask token), so they may hold anything,
                e.g. zeros scattered around the backbone's output for the visible tokens.
            mask: ``[B, N]`` bool, True where the patch is masked.
            grid: ``(h, w)`` token grid.

        Returns:
            ``[B, N, D]`` float32 predicted tokens for every position.
        """
        projected = self.bottleneck(tokens)
        masked_view = jnp.where(mask[..., None], self.mask_token, projected)
        return self._predict(masked_view, grid)

    def embed(self, tokens: Array, grid: tuple[int, int]) -> Array:
        """Full-view student output (what the world model consumes, before pooling).

        Args:
            tokens: ``[B, N, width]`` backbone tokens of the full frame.
            grid: ``(h, w)``.

        Returns:
            ``[B, h, w, D]`` float32.
        """
        projected = self.bottleneck(tokens)
        h, w = grid
        return self.spatial_predictor(projected.reshape(projected.shape[0], h, w, -1))

    def _predict(self, projected: Array, grid: tuple[int, int]) -> Array:
        batch, num_tokens, _ = projected.shape
        h, w = grid
        if h * w != num_tokens:
            raise ValueError(f"grid {grid} has {h * w} cells but tokens have N={num_tokens}")
        out = self.spatial_predictor(projected.reshape(batch, h, w, -1))
        return out.reshape(batch, num_tokens, -1)


def teacher_tokens(teacher_params: Params, tokens: Array, features: int) -> Array:
    """The EMA teacher E_theta_bar(y): the bottleneck on the full frame, stop-gradiented.

    Args:
        teacher_params: ``{"bottleneck": ...}`` from :func:`init_teacher`/:func:`ema_update`.
        tokens: ``[B, N, width]`` backbone tokens of the full frame.
        features: D.

    Returns:
        ``[B, N, D]`` float32, with ``stop_gradient`` applied: the teacher only moves by EMA.
    """
    out = Bottleneck(features).apply({"params": teacher_params["bottleneck"]}, tokens)
    return jax.lax.stop_gradient(out)


def init_teacher(student_params: Params) -> Params:
    """The teacher starts as an exact copy of the student's bottleneck.

    Args:
        student_params: the :class:`JEPAHead` params.

    Returns:
        ``{"bottleneck": copy of student_params["bottleneck"]}``.
    """
    return {"bottleneck": jax.tree.map(jnp.array, student_params["bottleneck"])}


def ema_update(teacher: Params, student: Params, tau: float | Array) -> Params:
    """eq:ema_update: ``teacher <- tau * teacher + (1 - tau) * student``, leaf by leaf.

    Args:
        teacher: pytree of teacher parameters.
        student: pytree with the same structure (the matching student parameters).
        tau: momentum in ``[0, 1)``; 0.996 in the paper for the head.

    Returns:
        The updated teacher pytree (``stop_gradient`` applied: the EMA is not differentiated).
    """
    return jax.tree.map(
        lambda t, s: jax.lax.stop_gradient(tau * t + (1.0 - tau) * s), teacher, student
    )


def pool_embedding(grid: Array, pooling: str, pool_grid: tuple[int, int]) -> Array:
    """One vector per frame from the spatial predictor's output.

    Args:
        grid: ``[B, h, w, D]`` float32.
        pooling: "grid" (average-pool to ``pool_grid`` cells and flatten) or "mean" (average
            over all tokens).
        pool_grid: ``(ph, pw)`` target grid for "grid"; ``h`` and ``w`` must be multiples.

    Returns:
        ``[B, ph * pw * D]`` for "grid" (2048 for 4x4x128), ``[B, D]`` for "mean".
    """
    batch, h, w, d = grid.shape
    if pooling == "mean":
        return jnp.mean(grid, axis=(1, 2))
    if pooling != "grid":
        raise ValueError(f"pooling must be 'grid' or 'mean', got {pooling!r}")
    ph, pw = pool_grid
    if h % ph or w % pw:
        raise ValueError(f"token grid {(h, w)} is not divisible by pool_grid {pool_grid}")
    # Non-overlapping average pooling: [B, ph, h/ph, pw, w/pw, D] -> mean over the cell.
    cells = grid.reshape(batch, ph, h // ph, pw, w // pw, d).mean(axis=(2, 4))
    return cells.reshape(batch, ph * pw * d)
