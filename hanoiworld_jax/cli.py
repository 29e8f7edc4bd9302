"""The ``hanoiworld`` command (host). Each subcommand parses a config and calls one library function.

Bad input (an unknown task or policy, a bad config value, a missing file, a wrong checkpoint) ends
with a one-line ``error: ...`` naming the problem and exit status 2, not a stack trace.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

import tyro

from hanoiworld_jax.evaluation import EvalConfig

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, NotADirectoryError)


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
            bar.set_postfix(ret=f"{record.reward:.2f}", crash=int(record.crashed))

        try:
            summary = run_evaluation(cfg, progress=on_episode)
        finally:
            bar.close()
    print(markdown_table([(cfg.task, summary["policy"], summary)]), end="")
    print(f"written to {cfg.out_dir}")
    return 0


def _commands() -> dict[str, tuple[type, Callable[[Any], int]]]:
    """Subcommand name -> (config dataclass, runner)."""
    commands: dict[str, tuple[type, Callable[[Any], int]]] = {"evaluate": (EvalConfig, evaluate)}
    return commands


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
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
