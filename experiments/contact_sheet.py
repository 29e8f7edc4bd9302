"""Saves a PNG grid of observation frames for every task (a visual check of the renderer).

Usage::

    python experiments/contact_sheet.py --out docs/contact_sheet.png

One row per (task, seed), one column per step; frames come from the scripted ``safe`` policy
(or ``--policy``). An episode that ends early shows its last frame in the later columns (the
title says so).
"""

from __future__ import annotations

import dataclasses
import pathlib

import matplotlib
import tyro

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hanoiworld_jax.envs import TASKS, make_env, make_scripted_policy  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    """Contact sheet of 64x64 observation frames."""

    out: pathlib.Path = pathlib.Path("docs/contact_sheet.png")
    """Where to write the PNG."""
    tasks: tuple[str, ...] = tuple(TASKS)
    """Tasks, one pair of rows each."""
    seeds: tuple[int, ...] = (0, 1)
    """Reset seeds, one row each."""
    steps: tuple[int, ...] = (0, 5, 10, 20, 30, 45)
    """Policy steps at which frames are shown."""
    policy: str = "safe"
    """Scripted policy that drives (discrete)."""

    def __post_init__(self) -> None:
        if not self.steps or sorted(self.steps) != list(self.steps) or self.steps[0] < 0:
            raise ValueError(f"steps must be non-empty, increasing and >= 0, got {self.steps}")


def collect(task: str, seed: int, steps: tuple[int, ...], policy: str) -> list[tuple]:
    """[(step shown, frame [64, 64, 3] uint8, ended early)] for one episode."""
    env = make_env(task)
    pol = make_scripted_policy(policy, seed=seed)
    obs, _ = env.reset(seed=seed)
    pol.reset(seed)
    shown, t, done = [], 0, False
    for target in steps:
        while t < target and not done:
            obs, _, terminated, truncated, _ = env.step(pol.act(obs, env))
            t += 1
            done = terminated or truncated
        shown.append((t, obs, t < target))
    env.close()
    return shown


def main(args: Args) -> None:
    """Renders the grid and writes ``args.out``."""
    rows = [(task, seed) for task in args.tasks for seed in args.seeds]
    fig, axes = plt.subplots(
        len(rows),
        len(args.steps),
        figsize=(1.6 * len(args.steps), 1.75 * len(rows)),
        squeeze=False,
    )
    for r, (task, seed) in enumerate(rows):
        for c, (t, frame, ended) in enumerate(collect(task, seed, args.steps, args.policy)):
            ax = axes[r][c]
            ax.imshow(frame, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"t={t}" + (" (end)" if ended else ""), fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{task}\nseed {seed}", fontsize=7)
    fig.suptitle(f"64x64 observations, policy '{args.policy}'", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main(tyro.cli(Args))
