"""The ``hanoiworld`` command (host): each subcommand parses a config and calls a library function.

Bad input (an unknown task or policy, a bad config value, a missing file, a wrong checkpoint) ends
with a one-line ``error: ...`` naming the problem and exit status 2, not a stack trace; so does a
run directory that cannot be used (locked by another live ``train``, no checkpoint that
restores, a damaged queue file, a failed write: a full disk, a permission).
"""

from __future__ import annotations

import dataclasses
import errno
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import tyro

from hanoiworld_jax.evaluation import EvalConfig
from hanoiworld_jax.runlock import RunDirectoryError

USER_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    FileNotFoundError,
    NotADirectoryError,
    RunDirectoryError,
)
STORAGE_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}
)
"""OS errors reported as one ``error:`` line (a full disk, a permission): the fix is outside."""


def evaluate(cfg: EvalConfig) -> int:
    """Runs ``hanoiworld evaluate`` and prints the summary table."""
    from tqdm import tqdm

    from hanoiworld_jax.evaluation import markdown_table, run_evaluation

    if cfg.run_dir is not None:
        from hanoiworld_jax.training import evaluate_run

        summary = evaluate_run(cfg)
    else:
        bar = tqdm(total=cfg.episodes, desc=f"{cfg.task}/{cfg.policy}", unit="ep")

        def on_episode(_: int, record: Any) -> None:
            bar.update(1)
            crash = "n/a" if record.crashed is None else int(record.crashed)  # env without it
            bar.set_postfix(ret=f"{record.reward:.2f}", crash=crash)

        try:
            summary = run_evaluation(cfg, progress=on_episode)
        finally:
            bar.close()
    print(markdown_table([(summary["task"], summary["policy"], summary)]), end="")
    print(f"written to {cfg.out_dir}")
    return 0


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
    """Convert a V-JEPA 2 checkpoint (official .pt, transformers directory or .safetensors) to
    Flax parameters + config that `hanoiworld_jax.vjepa2.load(OUT)` reads."""

    src: tyro.conf.Positional[Path]
    """Source checkpoint: an official V-JEPA 2 .pt, a transformers VJEPA2Model directory, or a
    .safetensors file."""
    out: tyro.conf.Positional[Path]
    """Output directory (replaced atomically)."""
    checkpoint_key: str = "target_encoder"
    """Entry of an official .pt that holds the encoder (the EMA `target_encoder` by default)."""
    num_heads: int | None = None
    """Attention heads, when neither a config.json nor the released sizes give them."""


def convert(cfg: ConvertConfig) -> int:
    """Runs ``hanoiworld convert-vjepa2``."""
    from hanoiworld_jax.vjepa2.convert import convert_main

    return convert_main(
        cfg.src, cfg.out, checkpoint_key=cfg.checkpoint_key, num_heads=cfg.num_heads
    )


def pretrain(cfg: Any) -> int:
    """Runs ``hanoiworld pretrain-encoder`` and prints where the bundle is."""
    from hanoiworld_jax.encoder import pretrain_encoder

    bundle = pretrain_encoder(cfg)
    print(f"encoder bundle written to {bundle}")
    return 0


def train(cfg: Any) -> int:
    """Runs ``hanoiworld train`` and prints the evaluation table."""
    from hanoiworld_jax.evaluation import markdown_table
    from hanoiworld_jax.training import NonFiniteLossError
    from hanoiworld_jax.training import train as run_training

    try:
        summary = run_training(cfg)
    except NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    print(markdown_table([(cfg.task, summary["policy"], summary)]), end="")
    print(f"run directory: {cfg.out_dir} (report.md, curves, checkpoints)")
    return 0


def imagine(cfg: Any) -> int:
    """Runs ``hanoiworld imagine`` and prints the horizon errors and where the videos are."""
    from hanoiworld_jax.training.imagine import run_imagine

    summary = run_imagine(cfg)
    print(
        f"{summary['agent']} on {summary['task']}, {summary['restarts']} restarts "
        f"({summary['decoder']}):"
    )
    print("| k | frame MSE | nothing moves | abs reward error | restarts |\n|---|---|---|---|---|")
    for k, count in enumerate(summary["counts"]):
        print(f"| {k} | {summary['frame_mse'][k]:.4f} | {summary['still_mse'][k]:.4f} | "
              f"{summary['reward_abs'][k]:.3f} | {count} |")  # fmt: skip
    print(f"videos and imagination_error.png written to {cfg.out_dir}")
    return 0


def _commands() -> dict[str, tuple[type, Callable[[Any], int]]]:
    """Subcommand name -> (config dataclass, runner)."""
    from hanoiworld_jax.encoder.config import PretrainConfig
    from hanoiworld_jax.training import TrainConfig
    from hanoiworld_jax.training.imagine import ImagineConfig

    return {
        "train": (TrainConfig, train),
        "evaluate": (EvalConfig, evaluate),
        "imagine": (ImagineConfig, imagine),
        "pretrain-encoder": (PretrainConfig, pretrain),
        "convert-vjepa2": (ConvertConfig, convert),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hanoiworld`` console script."""
    commands = _commands()
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = tyro.extras.subcommand_cli_from_dict(
            {name: config_type for name, (config_type, _) in commands.items()},
            prog="hanoiworld",
            description="HanoiWorld: a V-JEPA 2 world model for highway-env driving, in JAX.",
            args=args,
        )
        for config_type, runner in commands.values():
            if isinstance(cfg, config_type):
                return runner(cfg)
        raise AssertionError(f"no runner for {type(cfg).__name__}")
    except USER_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno not in STORAGE_ERRNOS:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
