"""Linear and MLP probes of the encoders the agent-level ablation's agents read.

``pretrain-encoder``'s own probe scores the trained encoder against random ones on the raw
embedding, and the grid's quick encoder stages skip it (to fit the quick budget). This scores
the ablation's bundles themselves, as the agents read them (standardised with each bundle's
embedding statistics), on the encoder run's held-out episodes: the run's ``bundle/``
(trained), ``bundle_random/`` and ``bundle_random_head/`` when present, any other bundle of the
same task given with ``--bundle NAME=PATH`` (e.g. the predictive head's), pixels and the
constant floor. Each row has the ridge probe and the 2-layer MLP probe side by side, so the
probe can be read next to the agent-level result.

Run: ``python experiments/probe_bundles.py --run runs/encoders/highway-fast_quick_clip2_std_seed0
--bundle next=runs/encoders/highway-fast_quick_clip2_next_std_seed0/bundle --out DIR``
(writes ``DIR/probe_bundles.json`` and ``DIR/probe_bundles.md``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hanoiworld_jax.encoder.ablation import load_encoder_run
from hanoiworld_jax.encoder.bundle import load_bundle
from hanoiworld_jax.encoder.mlp_probe import mlp_probe
from hanoiworld_jax.encoder.probe import (
    constant_scores,
    linear_probe,
    pixel_features,
    probe_markdown,
)

RUN_BUNDLES = (
    ("trained", "bundle"),
    ("random", "bundle_random"),
    ("random_head", "bundle_random_head"),
)
"""The encoder run's own bundles: (row name, folder), those present are probed."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def parse_bundle_arg(text: str) -> tuple[str, Path]:
    """``NAME=PATH`` -> (name, path); argparse's type for ``--bundle``."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--bundle takes NAME=PATH (got {text!r})")
    return name, Path(path)


def probe_bundles(
    run: str | Path, extra: Sequence[tuple[str, str | Path]] = (), mlp: bool = True
) -> dict:
    """Probes the run's bundles (and ``extra``) on the run's held-out episodes.

    Args:
        run: a finished ``pretrain-encoder`` out_dir (``config.json``, ``bundle/``, its frames).
        extra: (row name, bundle path) pairs of other bundles of the run's task.
        mlp: also fit the MLP probe (seconds per row).

    Returns:
        ``{row: linear probe result with "mlp" beside it, ..., "pixels", "constant",
        "held_out_episodes", "embed_dim", "rows", "bundles": {row: path, same_frames}}``.

    Raises:
        SystemExit: the run lacks its files, a bundle is missing or of another task or clip
            length, or two rows share a name.
    """
    run = Path(run)
    try:
        cfg, frames = load_encoder_run(run)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    train, test = frames.split_episodes(cfg.holdout_fraction, cfg.seed)
    train_clips, test_clips = train.clips(cfg.clip_frames), test.clips(cfg.clip_frames)
    run_frames = run / "frames.npz"
    run_hash = _sha256(run_frames) if run_frames.exists() else None

    bundles = [(name, run / folder) for name, folder in RUN_BUNDLES if (run / folder).exists()]
    bundles += [(name, Path(path)) for name, path in extra]
    names = [name for name, _ in bundles]
    if len(set(names)) != len(names):
        raise SystemExit(f"row names must differ: {names}")

    def score(train_x: np.ndarray, test_x: np.ndarray) -> dict:
        args = (train_x, train.labels, test_x, test.labels)
        result = linear_probe(*args, train_episode=train.episode, seed=cfg.seed)
        if mlp:
            result["mlp"] = mlp_probe(*args, train_episode=train.episode, seed=cfg.seed)
        return result

    out: dict = {"run": str(run), "task": cfg.task, "bundles": {}}
    for name, path in bundles:
        if not (path / "bundle.json").exists():
            raise SystemExit(f"{path} is not an encoder bundle (no bundle.json)")
        bundle = load_bundle(path)
        task = bundle.metadata.get("task")
        if task is not None and task != cfg.task:
            raise SystemExit(f"{path} is a bundle of {task!r}, the run's task is {cfg.task!r}")
        if bundle.clip_frames != cfg.clip_frames:
            raise SystemExit(
                f"{path} takes {bundle.clip_frames}-frame inputs, the run's frames are "
                f"{cfg.clip_frames}-frame clips"
            )
        # Another run's bundle is probed fairly only if it held out the same episodes: the
        # same frames (same collection) split with the same seed.
        other = path.parent / "frames.npz"
        same = None if run_hash is None or not other.exists() else _sha256(other) == run_hash
        t0 = time.perf_counter()
        out[name] = score(bundle.embed_many(train_clips), bundle.embed_many(test_clips))
        out[name]["seconds"] = round(time.perf_counter() - t0, 1)
        out["bundles"][name] = {"path": str(path), "same_frames": same}
        out["embed_dim"] = bundle.embed_dim
    out["pixels"] = score(pixel_features(train_clips), pixel_features(test_clips))
    out["constant"] = constant_scores(train.labels, test.labels)
    out["held_out_episodes"] = int(len(np.unique(test.episode)))
    out["rows"] = names
    return out


def markdown(result: dict) -> str:
    """probe_bundles.md: one row per bundle, then pixels and the constant floor."""
    rows = tuple(((name,), name) for name in result["rows"])
    rows += ((("pixels",), "pixels (2x2 block means)"), (("constant",), "constant floor"))
    table = probe_markdown({**result, "trained": result[result["rows"][0]]}, rows)
    notes = [
        f"- {name}: `{info['path']}`"
        + (
            ""
            if info["same_frames"] in (None, True)
            else " (NOT the run's frames: its training frames may include these held-out episodes)"
        )
        for name, info in result["bundles"].items()
    ]
    return table.replace(
        "# Probe on held-out episodes", f"# Probe of {result['task']}'s bundles"
    ) + ("\n" + "\n".join(notes) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretrain-encoder out_dir")
    parser.add_argument(
        "--bundle",
        type=parse_bundle_arg,
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="another bundle of the same task to probe (repeatable)",
    )
    parser.add_argument("--no-mlp", action="store_true", help="the linear probe only")
    parser.add_argument("--out", type=Path, default=None, help="default: the run directory")
    args = parser.parse_args(argv)
    result = probe_bundles(args.run, args.bundle, mlp=not args.no_mlp)
    out = args.out or args.run
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe_bundles.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (out / "probe_bundles.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
