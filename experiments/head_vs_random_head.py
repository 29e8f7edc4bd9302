"""Does the head stage help or hurt? Trained head vs random heads on one frozen backbone.

``pretrain-encoder``'s probe compares the whole trained encoder with whole random encoders, and
``probe.json``'s ``backbone_tokens`` compares the backbones alone. This isolates the third
part: it takes the backbone of an existing encoder run, trains the HanoiWorld head on it
(bottleneck + spatial predictor against the EMA teacher, the run's head settings unless
overridden) and probes that head's embedding against the embeddings of randomly initialised
heads *on the same backbone*, on the run's held-out episodes.

Run: ``python experiments/head_vs_random_head.py --run runs/encoder_highway-fast``
(add ``--residual-head``, ``--head-steps N``, ``--mask-ratio R`` to try variants).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from hanoiworld_jax.encoder.ablation import load_encoder_run
from hanoiworld_jax.encoder.bundle import EncoderBundle, load_bundle
from hanoiworld_jax.encoder.config import PretrainConfig
from hanoiworld_jax.encoder.frames import FrameSet
from hanoiworld_jax.encoder.probe import RANDOM_KEYS, linear_probe, mean_scores
from hanoiworld_jax.encoder.steps import make_head_step


def load_run(run: Path) -> tuple[PretrainConfig, EncoderBundle, FrameSet]:
    """The run's config (as written in config.json), its bundle and its frames (the cached
    frames.npz, or the run's frame folder)."""
    try:
        cfg, frames = load_encoder_run(run)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    return cfg, load_bundle(run / "bundle"), frames


def train_head(cfg: PretrainConfig, bundle: EncoderBundle, train: FrameSet, log_every: int):
    """The head stage as ``pretrain_encoder`` runs it (same batches, keys and settings)."""
    init, step = make_head_step(bundle.backbone_config, cfg.head, cfg.head_train, cfg.image_size)
    root = jax.random.key(cfg.seed)
    _, key_head, _, key_steps = jax.random.split(root, 4)
    key_head_steps = jax.random.fold_in(key_steps, 1)
    jit_step = jax.jit(step)
    state = init(key_head)
    backbone = bundle.params["backbone"]
    t0 = time.perf_counter()
    for index in range(cfg.head_steps):
        rng = np.random.default_rng((cfg.seed, 1, index))
        next_frame = cfg.head_objective == "next"
        batch = train.sample(rng, cfg.batch_size, cfg.clip_frames, next_frame=next_frame)
        state, metrics = jit_step(state, backbone, batch, key_head_steps)
        if (index + 1) % log_every == 0 or index + 1 == cfg.head_steps:
            loss = float(metrics["loss/total"])
            print(f"head step {index + 1}: loss {loss:.4f} ({time.perf_counter() - t0:.0f} s)")
    return init, state.params


def compare(
    run: Path,
    residual_head: bool = False,
    head_steps: int | None = None,
    mask_ratio: float | None = None,
    random_heads: int = 3,
) -> dict:
    """Trains the run's head stage again (with the overrides) and probes it against random heads
    on the run's backbone. Returns ``{"trained_head": probe, "random_heads": mean_scores, ...}``.
    """
    cfg, bundle, frames = load_run(run)
    overrides: dict = {"residual_head": residual_head or cfg.residual_head}
    if head_steps is not None:
        overrides["head_steps"] = head_steps
    if mask_ratio is not None:
        overrides["mask_ratio"] = mask_ratio
    cfg = dataclasses.replace(cfg, **overrides)
    train, test = frames.split_episodes(cfg.holdout_fraction, cfg.seed)
    init, trained_params = train_head(cfg, bundle, train, log_every=50)
    train_clips, test_clips = train.clips(cfg.clip_frames), test.clips(cfg.clip_frames)

    def probe(head_params) -> dict:
        encoder = EncoderBundle(
            bundle.backbone_config,
            bundle.params["backbone"],
            cfg.head,
            head_params,
            cfg.image_size,
            clip_frames=cfg.clip_frames,
        )
        train_x, test_x = encoder.embed_many(train_clips), encoder.embed_many(test_clips)
        return linear_probe(
            train_x, train.labels, test_x, test.labels, train_episode=train.episode, seed=cfg.seed
        )

    # Random heads from seeds no stage of the run used.
    heads = [init(jax.random.key(1000 + i)).params for i in range(random_heads)]
    return {
        "run": str(run),
        "head": cfg.head.to_dict(),
        "head_steps": cfg.head_steps,
        "mask_ratio": cfg.mask_ratio,
        "trained_head": probe(trained_params),
        "random_heads": mean_scores([probe(params) for params in heads]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretrain-encoder out_dir")
    parser.add_argument("--residual-head", action="store_true", help="residual spatial predictor")
    parser.add_argument("--head-steps", type=int, default=None, help="default: the run's")
    parser.add_argument("--mask-ratio", type=float, default=None, help="default: the run's")
    parser.add_argument("--random-heads", type=int, default=3, help="random heads compared")
    parser.add_argument("--out", type=Path, default=None, help="JSON result (default: print)")
    args = parser.parse_args()
    result = compare(
        args.run, args.residual_head, args.head_steps, args.mask_ratio, args.random_heads
    )
    text = json.dumps(result, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    for name in ("trained_head", "random_heads"):
        print(name, {k: round(result[name][k], 3) for k in RANDOM_KEYS})
    if args.out is None:
        print(text)


if __name__ == "__main__":
    main()
