"""Write a randomly initialised V-JEPA 2 checkpoint in the official `.pt` layout (no download).

Used to show that `hanoiworld convert-vjepa2` handles release-sized checkpoints (ViT-L is about
1.2 GB in float32, plus 88 MB of predictor). The file mimics the released one: top-level
``encoder``, ``target_encoder``, ``predictor`` and ``epoch``; tensor keys prefixed
``module.backbone.``; unused ``pos_embed``/``predictor_pos_embed`` tables included. Key names
and shapes are written out here from the official layout, independently of the converter.

    python experiments/make_random_vitl_checkpoint.py --out /tmp/vitl_random.pt
    hanoiworld convert-vjepa2 /tmp/vitl_random.pt /tmp/vitl_bundle

Host script: needs torch (the `convert` extra).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hanoiworld_jax.vjepa2 import VJEPA2Config, get_config


def official_shapes(config: VJEPA2Config) -> tuple[dict, dict]:
    """Official (encoder, predictor) tensor names -> torch shapes, without wrapper prefixes."""
    d, p, t, c = config.width, config.patch_size, config.tubelet_size, config.in_chans

    def block(prefix: str, width: int, hidden: int) -> dict:
        shapes = {
            f"{prefix}.norm1.weight": (width,),
            f"{prefix}.norm1.bias": (width,),
            f"{prefix}.attn.qkv.weight": (3 * width, width),
            f"{prefix}.attn.proj.weight": (width, width),
            f"{prefix}.attn.proj.bias": (width,),
            f"{prefix}.norm2.weight": (width,),
            f"{prefix}.norm2.bias": (width,),
            f"{prefix}.mlp.fc1.weight": (hidden, width),
            f"{prefix}.mlp.fc1.bias": (hidden,),
            f"{prefix}.mlp.fc2.weight": (width, hidden),
            f"{prefix}.mlp.fc2.bias": (width,),
        }
        if config.qkv_bias:
            shapes[f"{prefix}.attn.qkv.bias"] = (3 * width,)
        return shapes

    encoder = {"patch_embed.proj.weight": (d, c, t, p, p), "patch_embed.proj.bias": (d,)}
    for i in range(config.depth):
        encoder.update(block(f"blocks.{i}", d, config.mlp_hidden))
    encoder.update({"norm.weight": (d,), "norm.bias": (d,)})

    pw = config.pred_width
    predictor = {"predictor_embed.weight": (pw, d), "predictor_embed.bias": (pw,)}
    predictor.update({f"mask_tokens.{k}": (1, 1, pw) for k in range(config.pred_num_mask_tokens)})
    for i in range(config.pred_depth):
        predictor.update(block(f"predictor_blocks.{i}", pw, config.pred_mlp_hidden))
    predictor.update(
        {
            "predictor_norm.weight": (pw,),
            "predictor_norm.bias": (pw,),
            "predictor_proj.weight": (d, pw),
            "predictor_proj.bias": (d,),
        }
    )
    return encoder, predictor


def write_random_checkpoint(
    config: VJEPA2Config, out: str | Path, *, seed: int = 0, with_predictor: bool = True
) -> Path:
    """Writes random weights (std 0.02, norms at 1/0) in the official layout to `out`."""
    import torch

    generator = torch.Generator().manual_seed(seed)

    def tensors(shapes: dict, extra: dict) -> dict:
        out_sd = {}
        for name, shape in shapes.items():
            module = name.rsplit(".", 2)[-2]
            if module in ("norm", "norm1", "norm2", "predictor_norm") and name.endswith(".weight"):
                value = torch.ones(shape)
            elif name.endswith(".bias"):
                value = torch.zeros(shape)
            else:
                value = torch.randn(shape, generator=generator) * 0.02
            out_sd[f"module.backbone.{name}"] = value
        for name, shape in extra.items():  # unused sin-cos tables of the release files
            out_sd[f"module.backbone.{name}"] = torch.zeros(shape)
        return out_sd

    encoder_shapes, predictor_shapes = official_shapes(config)
    n_tokens = 32 * (256 // config.patch_size) ** 2  # 64 frames at 256 px, as the hub default
    encoder = tensors(encoder_shapes, {"pos_embed": (1, n_tokens, config.width)})
    checkpoint = {"encoder": encoder, "target_encoder": encoder, "epoch": 0}  # shared storage
    if with_predictor:
        checkpoint["predictor"] = tensors(
            predictor_shapes, {"predictor_pos_embed": (1, n_tokens, config.pred_width)}
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="vitl", help="named config (vitl, vith, vitg, tiny)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/vitl_random.pt"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-predictor", action="store_true")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    path = write_random_checkpoint(
        get_config(args.config), args.out, seed=args.seed, with_predictor=not args.no_predictor
    )
    size = path.stat().st_size / 2**20
    print(f"wrote {path} ({size:.0f} MiB) in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
