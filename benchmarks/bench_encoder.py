"""Frames/s of the V-JEPA 2 encoders and of the encoder bundle's embed as the collector calls it.

Lines:

- ``encoder/vjepa2``: ``VisionTransformer(config).apply`` jitted, on float32 single-frame
  videos ``[B, 1, S, S, 3]`` with random weights (speed does not depend on their values):
  ``tiny`` and ``small`` at 64x64, ViT-L shapes (``vitl``) at 64x64 and 256x256, batch 1 and
  32. On a CPU, ViT-L at 256x256 runs batch 1 only (batch 32 is ~5 TFLOP per call) unless
  ``--allow-large-cpu``; the dropped combination is printed as a ``skipped`` line.
- ``encoder/embed``: ``EncoderBundle.embed`` on uint8 clips ``[N, 2, 64, 64, 3]`` (previous +
  current frame; still frames ``[N, 64, 64, 3]`` for a bundle with ``clip_frames`` 1, the same
  cost since a still frame is repeated to fill the tubelet) with the result fetched to the host
  (``np.asarray``), exactly as the collector calls it once per env step, at N = 1 and 2. The
  bundle is ``--bundle PATH`` or one built in memory with random parameters
  (``--bundle-backbone``, default ``tiny``, and the default head: E = 2048).

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_encoder [--configs tiny,small,vitl]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from hanoiworld_jax.encoder.bundle import EncoderBundle, jitted_embed_fn, load_bundle
from hanoiworld_jax.encoder.config import HeadConfig, resolve_backbone_config
from hanoiworld_jax.encoder.embed import token_grid
from hanoiworld_jax.vjepa2.configs import VJEPA2Config
from hanoiworld_jax.vjepa2.model import VisionTransformer, count_params

RELEASE_CONFIGS = ("vitl", "vith", "vitg")
LARGE_CPU_FLOPS = 1e12
"""On a CPU, skip (unless --allow-large-cpu) release-size configurations above ~1 TFLOP/call."""


def random_backbone(config: VJEPA2Config, seed: int = 0) -> Any:
    """Random ``VisionTransformer`` parameters (jitted init: one compile, no eager op storm)."""
    p = config.patch_size
    video = jnp.zeros((1, 1, p, p, config.in_chans), jnp.float32)
    init = jax.jit(lambda key: VisionTransformer(config).init(key, video)["params"])
    return init(jax.random.PRNGKey(seed))


def random_bundle(
    backbone: str, head: HeadConfig, image_size: int = 64, clip_frames: int = 2
) -> EncoderBundle:
    """An in-memory encoder bundle with random backbone and head parameters (two-frame clips
    by default, as ``pretrain-encoder`` writes them)."""
    config = resolve_backbone_config(backbone)
    params = random_backbone(config)
    grid = token_grid(config, image_size)
    tokens = jnp.zeros((1, grid[0] * grid[1], config.width), jnp.float32)
    mask = jnp.zeros((1, grid[0] * grid[1]), bool)
    module = head.module()
    head_params = jax.jit(lambda key: module.init(key, tokens, mask, grid)["params"])(
        jax.random.PRNGKey(1)
    )
    return EncoderBundle(
        config,
        params,
        head,
        head_params,
        image_size,
        metadata={"random": True, "name": backbone},
        clip_frames=clip_frames,
    )


def _sizes(name: str, args: argparse.Namespace) -> list[int]:
    return list(args.vit_sizes) if name in RELEASE_CONFIGS else [64]


def bench_backbones(args: argparse.Namespace) -> None:
    backend = jax.default_backend()
    for name in args.configs:
        config = resolve_backbone_config(name)
        params = None
        n_params = None
        for size in _sizes(name, args):
            for batch in args.batches:
                line_config = {
                    "backbone": name,
                    "image_size": size,
                    "batch": batch,
                    "width": config.width,
                    "depth": config.depth,
                    "patch": config.patch_size,
                    "tokens_per_frame": (size // config.patch_size) ** 2,
                }
                # ~2 FLOPs per parameter per token (the matmuls; attention adds a little).
                estimate = 2.0 * 12 * config.depth * config.width**2
                estimate *= line_config["tokens_per_frame"] * batch
                if (
                    backend == "cpu"
                    and name in RELEASE_CONFIGS
                    and estimate > LARGE_CPU_FLOPS
                    and not args.allow_large_cpu
                ):
                    common.emit(
                        common.skipped(
                            "encoder/vjepa2",
                            line_config,
                            f"~{estimate / 1e12:.1f} TFLOP per call is too slow for a CPU run; "
                            "pass --allow-large-cpu or run it on a GPU",
                        ),
                        args.out,
                    )
                    continue
                if params is None:
                    params = random_backbone(config)
                    n_params = count_params(params)
                line_config["params"] = n_params
                video = jax.random.normal(
                    jax.random.PRNGKey(2), (batch, 1, size, size, config.in_chans), jnp.float32
                )
                module = VisionTransformer(config)
                encode = jax.jit(lambda p, v, m=module: m.apply({"params": p}, v))
                timing = common.time_jitted(
                    encode, (params, video), repeats=args.repeats, warmup=args.warmup
                )
                common.emit(
                    common.record(
                        "encoder/vjepa2", line_config, timing, items=batch, unit="frames/s"
                    ),
                    args.out,
                )


def bench_embed(args: argparse.Namespace) -> None:
    if args.bundle is not None:
        bundle = load_bundle(args.bundle)
        source = str(args.bundle)
    else:
        head = HeadConfig(features=16, hidden=16, pool_grid=(2, 2)) if args.smoke else HeadConfig()
        bundle = random_bundle(args.bundle_backbone, head)
        source = f"random {args.bundle_backbone}"
    jitted = jitted_embed_fn(bundle.backbone_config, bundle.head, bundle.image_size)
    rng = np.random.default_rng(0)
    for n in args.embed_batches:
        clip = (2,) if bundle.clip_frames == 2 else ()
        frames = rng.integers(0, 256, (n, *clip, 64, 64, 3), dtype=np.uint8)
        config = {
            "bundle": source,
            "backbone_width": bundle.backbone_config.width,
            "backbone_depth": bundle.backbone_config.depth,
            "image_size": bundle.image_size,
            "embed_dim": bundle.embed_dim,
            "clip_frames": bundle.clip_frames,
            "n": n,
        }
        flops_jaxpr = common.jaxpr_flops(jax.make_jaxpr(jitted)(bundle.params, frames))
        t0 = time.perf_counter()
        compiled = jitted.lower(bundle.params, frames).compile()
        compile_s = time.perf_counter() - t0
        # The collector's call: numpy frames in, embedding fetched back to the host. (JAX
        # reuses the executable compiled just above, so the first call does not recompile.)
        first, times, _ = common.time_calls(
            lambda f=frames: np.asarray(bundle.embed(f)), repeats=args.repeats, warmup=args.warmup
        )
        timing = {
            "compile_s": compile_s,
            "first_call_s": first,
            **common.summarize(times),
            "flops": common.cost_flops(compiled),
            "flops_jaxpr": flops_jaxpr,
        }
        common.emit(
            common.record(
                "encoder/embed",
                config,
                timing,
                items=n,
                unit="frames/s",
            ),
            args.out,
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--configs",
        type=common.csv_list,
        default=None,
        help="backbones: tiny, small, vitl, vith, vitg, debug (default tiny,small,vitl; "
        "smoke: debug); 'none' skips the backbone lines",
    )
    parser.add_argument(
        "--batches", type=common.int_list, default=None, help="batch sizes (default 1,32)"
    )
    parser.add_argument(
        "--vit-sizes",
        type=common.int_list,
        default=[64, 256],
        help="image sides of the release configs (default 64,256)",
    )
    parser.add_argument(
        "--allow-large-cpu",
        action="store_true",
        help="run release configs above ~1 TFLOP per call on a CPU too",
    )
    parser.add_argument(
        "--embed-batches",
        type=common.int_list,
        default=None,
        help="N of the bundle embed lines (default 1,2; smoke 1); 0 skips them",
    )
    parser.add_argument(
        "--bundle", type=Path, default=None, help="an encoder bundle directory to time"
    )
    parser.add_argument(
        "--bundle-backbone",
        default=None,
        help="backbone of the random bundle when no --bundle is given (default tiny; smoke debug)",
    )


def main(argv: Sequence[str] | None = None) -> None:
    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=5, warmup=1)
    if args.configs is None:
        args.configs = ["debug"] if args.smoke else ["tiny", "small", "vitl"]
    args.configs = [c for c in args.configs if c != "none"]
    if args.batches is None:
        args.batches = [1] if args.smoke else [1, 32]
    if args.embed_batches is None:
        args.embed_batches = [1] if args.smoke else [1, 2]
    args.embed_batches = [n for n in args.embed_batches if n > 0]
    if args.bundle_backbone is None:
        args.bundle_backbone = "debug" if args.smoke else "tiny"
    bench_backbones(args)
    if args.embed_batches:
        bench_embed(args)


if __name__ == "__main__":
    main()
