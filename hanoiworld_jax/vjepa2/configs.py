"""Named V-JEPA 2 architecture configs (device-side data; no I/O, no torch).

A `VJEPA2Config` fixes the shapes of the vision transformer (encoder) and of the JEPA
predictor. The release sizes (`vitl`, `vith`, `vitg`) match the published checkpoints; the
small ones (`tiny`, `small`) keep the same architecture (3D tubelets, 3-axis RoPE, pre-norm
blocks) at a size a 2-core CPU embeds a 64x64 frame with in milliseconds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

__all__ = [
    "CONFIGS",
    "DEFAULT_CPU_CONFIG",
    "VJEPA2Config",
    "get_config",
    "rope_axis_dim",
]


def rope_axis_dim(head_dim: int) -> int:
    """Channels each RoPE axis (time, height, width) rotates in one head.

    The official formula is ``2 * floor(floor(head_dim / 3) / 2)``: an even share of a third of
    the head; the remaining ``head_dim - 3 * s`` channels are left unrotated.

    Args:
        head_dim: channels per attention head.

    Returns:
        s, the number of channels per axis (even, possibly 0 for head_dim < 6).
    """
    return 2 * ((head_dim // 3) // 2)


@dataclass(frozen=True)
class VJEPA2Config:
    """Shapes of a V-JEPA 2 encoder and its JEPA predictor."""

    width: int = 1024
    """Encoder embedding width D (channels per token)."""
    depth: int = 24
    """Number of encoder transformer blocks."""
    heads: int = 16
    """Encoder attention heads; must divide `width`."""
    mlp_ratio: float = 4.0
    """Encoder MLP hidden size / width (48/11 for ViT-g)."""
    patch_size: int = 16
    """Spatial patch size in pixels (square patches); input H and W must be multiples of it."""
    tubelet_size: int = 2
    """Frames per tubelet (temporal patch size); a single frame is repeated to fill one."""
    in_chans: int = 3
    """Input channels (RGB)."""
    layer_norm_eps: float = 1e-6
    """Epsilon of every LayerNorm."""
    qkv_bias: bool = True
    """Whether the fused qkv projection has a bias (True in every release)."""
    pred_width: int = 384
    """Predictor width (its tokens are projected from and back to `width`)."""
    pred_depth: int = 12
    """Number of predictor transformer blocks."""
    pred_heads: int = 12
    """Predictor attention heads; must divide `pred_width`."""
    pred_mlp_ratio: float = 4.0
    """Predictor MLP hidden size / pred_width."""
    pred_num_mask_tokens: int = 10
    """Number of learned mask tokens in the predictor's bank (picked by `mask_index`)."""

    def __post_init__(self) -> None:
        positive_ints = (
            "width",
            "depth",
            "heads",
            "patch_size",
            "tubelet_size",
            "in_chans",
            "pred_width",
            "pred_depth",
            "pred_heads",
            "pred_num_mask_tokens",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"VJEPA2Config.{name} must be a positive int, got {value!r}")
        for name in ("mlp_ratio", "pred_mlp_ratio"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
                raise ValueError(f"VJEPA2Config.{name} must be a positive number, got {value!r}")
        if not isinstance(self.layer_norm_eps, int | float) or not self.layer_norm_eps > 0:
            raise ValueError(
                f"VJEPA2Config.layer_norm_eps must be > 0, got {self.layer_norm_eps!r}"
            )
        if not isinstance(self.qkv_bias, bool):
            raise ValueError(f"VJEPA2Config.qkv_bias must be a bool, got {self.qkv_bias!r}")
        if self.width % self.heads:
            raise ValueError(f"VJEPA2Config.heads={self.heads} must divide width={self.width}")
        if self.pred_width % self.pred_heads:
            raise ValueError(
                f"VJEPA2Config.pred_heads={self.pred_heads} must divide "
                f"pred_width={self.pred_width}"
            )
        if self.head_dim % 2 or self.pred_head_dim % 2:
            # Attention itself would work, but every release has even heads and the
            # converter/tests assume it; an odd head is almost certainly a typo.
            raise ValueError(
                f"VJEPA2Config.heads: head_dim={self.head_dim} and pred_head_dim="
                f"{self.pred_head_dim} must be even"
            )
        if self.mlp_hidden < 1 or self.pred_mlp_hidden < 1:
            raise ValueError("VJEPA2Config.mlp_ratio/pred_mlp_ratio give an empty MLP")

    @property
    def head_dim(self) -> int:
        """Channels per encoder attention head."""
        return self.width // self.heads

    @property
    def pred_head_dim(self) -> int:
        """Channels per predictor attention head."""
        return self.pred_width // self.pred_heads

    @property
    def mlp_hidden(self) -> int:
        """Encoder MLP hidden size, ``round(width * mlp_ratio)`` (6144 for ViT-g).

        Rounded rather than truncated so a ratio inferred from a checkpoint (hidden / width)
        always reproduces the checkpoint's hidden size exactly.
        """
        return int(round(self.width * self.mlp_ratio))

    @property
    def pred_mlp_hidden(self) -> int:
        """Predictor MLP hidden size, ``round(pred_width * pred_mlp_ratio)``."""
        return int(round(self.pred_width * self.pred_mlp_ratio))

    @property
    def rope_axis_dim(self) -> int:
        """Encoder RoPE channels per axis (time, height, width) in each head."""
        return rope_axis_dim(self.head_dim)

    def replace(self, **changes: Any) -> VJEPA2Config:
        """Returns a copy with `changes` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict of the fields."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VJEPA2Config:
        """Builds a config from `to_dict` output; unknown keys raise ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(
                f"VJEPA2Config.from_dict: unknown fields {unknown}; known fields: {sorted(names)}"
            )
        return cls(**data)


# Release sizes (V-JEPA 2, patch 16, tubelet 2). The release predictor is 384 wide, 12 deep,
# 12 heads, with 10 mask tokens, for all three encoders.
CONFIGS: dict[str, VJEPA2Config] = {
    "vitl": VJEPA2Config(width=1024, depth=24, heads=16),
    "vith": VJEPA2Config(width=1280, depth=32, heads=16),
    "vitg": VJEPA2Config(width=1408, depth=40, heads=22, mlp_ratio=48 / 11),
    # CPU configs: same architecture at 64x64 with patch 8 -> 8x8 = 64 tokens per tubelet.
    # head_dim 64 as in ViT-L/g, so RoPE splits 20/20/20 + 4 unrotated like the releases.
    "tiny": VJEPA2Config(
        width=192,
        depth=6,
        heads=3,
        patch_size=8,
        pred_width=96,
        pred_depth=2,
        pred_heads=3,
        pred_num_mask_tokens=2,
    ),
    "small": VJEPA2Config(
        width=384,
        depth=12,
        heads=6,
        patch_size=8,
        pred_width=192,
        pred_depth=4,
        pred_heads=3,
        pred_num_mask_tokens=2,
    ),
}

DEFAULT_CPU_CONFIG = "tiny"
"""Name of the config used when no converted checkpoint is supplied (CPU default)."""


def get_config(name: str) -> VJEPA2Config:
    """Looks up a named config.

    Args:
        name: one of `CONFIGS` ("vitl", "vith", "vitg", "tiny", "small").

    Returns:
        The frozen config.

    Raises:
        ValueError: if `name` is unknown; the message lists the known names.
    """
    try:
        return CONFIGS[name]
    except KeyError:
        raise ValueError(
            f"unknown V-JEPA 2 config {name!r}; choose one of {sorted(CONFIGS)}"
        ) from None
