"""V-JEPA 2 in Flax: encoder, JEPA predictor, named configs, checkpoint conversion, bundles.

Device code: `VisionTransformer`, `Predictor`, `grid_shape` (pure JAX, no torch).
Host code: `save`, `load`, `load_with_predictor` (msgpack + JSON bundles) and
`convert_checkpoint` / `convert_main` (torch, safetensors and transformers are imported lazily
inside those functions only, from the `convert` extra). Importing this package imports none of
torch, transformers or safetensors.

Example::

    module, params = hanoiworld_jax.vjepa2.load("runs/vitl")
    tokens = module.apply({"params": params}, video)  # video [B, T, H, W, 3] -> [B, N, D]
"""

from hanoiworld_jax.vjepa2.configs import (
    CONFIGS,
    DEFAULT_CPU_CONFIG,
    VJEPA2Config,
    get_config,
    rope_axis_dim,
)
from hanoiworld_jax.vjepa2.convert import ConversionError, convert_checkpoint, convert_main
from hanoiworld_jax.vjepa2.io import BundleError, load, load_config, load_with_predictor, save
from hanoiworld_jax.vjepa2.model import (
    Predictor,
    VisionTransformer,
    count_params,
    grid_shape,
    param_shapes,
    predictor_param_shapes,
)

__all__ = [
    "CONFIGS",
    "DEFAULT_CPU_CONFIG",
    "BundleError",
    "ConversionError",
    "Predictor",
    "VJEPA2Config",
    "VisionTransformer",
    "convert_checkpoint",
    "convert_main",
    "count_params",
    "get_config",
    "grid_shape",
    "load",
    "load_config",
    "load_with_predictor",
    "param_shapes",
    "predictor_param_shapes",
    "rope_axis_dim",
    "save",
]
