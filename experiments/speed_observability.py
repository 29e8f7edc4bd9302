"""Can ego speed be seen at all in one frame, or in two? A supervised upper bound.

The linear probe asks whether a frozen encoder's embedding holds the ego's speed. Before blaming
an encoder, check that the input shows it: this trains a small CNN *supervised* on the speed
labels, from a single frame and from the clip (o_{t-1}, o_t), and scores R^2 on held-out
episodes. In an ego-centred bird's-eye view the camera moves with the car, so a still frame
should not show speed; two frames 0.2 s apart show lane markings and other cars moving.

Frames come from ``pretrain-encoder``'s cache (``<run>/frames.npz``, or collected now).

Run: ``python experiments/speed_observability.py --frames runs/encoder_highway-fast/frames.npz``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from hanoiworld_jax.encoder.frames import FrameSet, collect_frames
from hanoiworld_jax.encoder.probe import r2_score


class SpeedCNN(nn.Module):
    """Four stride-2 3x3 convs (32-64-64-64, GELU), a 128-unit layer, one output."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for channels in (32, 64, 64, 64):
            x = nn.gelu(nn.Conv(channels, (3, 3), strides=2)(x))
        x = x.reshape(x.shape[0], -1)
        return nn.Dense(1)(nn.gelu(nn.Dense(128)(x)))[:, 0]


def inputs(frames: FrameSet, clip_frames: int) -> np.ndarray:
    """``[N, 64, 64, 3]`` (one frame) or ``[N, 64, 64, 6]`` (o_t and o_t - o_{t-1}) in [0, 1]."""
    clips = frames.clips(2).astype(np.float32) / 255.0
    current = clips[:, 1]
    if clip_frames == 1:
        return current
    return np.concatenate([current, current - clips[:, 0]], axis=-1)


def fit(train: FrameSet, test: FrameSet, clip_frames: int, epochs: int, seed: int) -> list[dict]:
    """Trains the CNN on standardised speed; returns held-out R^2 every 5 epochs."""
    x_train, x_test = inputs(train, clip_frames), inputs(test, clip_frames)
    mean, std = train.labels["speed"].mean(), train.labels["speed"].std()
    y_train = (train.labels["speed"] - mean) / std
    net = SpeedCNN()
    params = net.init(jax.random.key(seed), x_train[:2])
    optimizer = optax.adam(1e-3)
    opt_state = optimizer.init(params)

    @jax.jit
    def step(params, opt_state, x, y):
        loss, grads = jax.value_and_grad(lambda p: jnp.mean((net.apply(p, x) - y) ** 2))(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    predict = jax.jit(net.apply)
    rng = np.random.default_rng(seed)
    rows = []
    for epoch in range(1, epochs + 1):
        order = rng.permutation(len(x_train))
        for start in range(0, len(order) - 63, 64):
            batch = order[start : start + 64]
            params, opt_state, loss = step(params, opt_state, x_train[batch], y_train[batch])
        if epoch % 5 == 0 or epoch == epochs:
            pred = np.concatenate(
                [predict(params, x_test[i : i + 256]) for i in range(0, len(x_test), 256)]
            )
            r2 = r2_score(test.labels["speed"], pred * std + mean)
            rows.append({"epoch": epoch, "train_mse": float(loss), "test_r2": r2})
            print(f"clip_frames={clip_frames} epoch {epoch}: held-out R^2 {r2:.3f}", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=Path, default=None, help="frames.npz (else collect)")
    parser.add_argument("--task", default="highway-fast", help="task when collecting")
    parser.add_argument("--num-frames", type=int, default=4000, help="frames when collecting")
    parser.add_argument("--epochs", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/speed_observability.json"))
    args = parser.parse_args()
    if args.frames is not None:
        frames = FrameSet.load(args.frames)
    else:
        frames = collect_frames(args.task, args.num_frames, seed=args.seed, progress=True)
    if "speed" not in frames.labels:
        raise SystemExit(f"{args.frames} has no speed labels; collect frames with labels")
    # The same episode-wise split as pretrain-encoder's probe (holdout 0.2, same seed).
    train, test = frames.split_episodes(0.2, args.seed)
    result = {"train_frames": len(train), "test_frames": len(test)}
    for clip_frames in (1, 2):
        t0 = time.perf_counter()
        result[f"clip_frames_{clip_frames}"] = fit(train, test, clip_frames, args.epochs, args.seed)
        result[f"clip_frames_{clip_frames}_s"] = round(time.perf_counter() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
