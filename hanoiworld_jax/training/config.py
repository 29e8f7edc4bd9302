"""The run's configuration (host): the agents, the run presets and ``TrainConfig``.

``TrainConfig`` is what ``hanoiworld train`` parses (every field's docstring is its ``--help``);
``RunPreset`` is a budget and schedule (env steps, warm-up, train ratio, checkpoint and log
intervals), and :attr:`TrainConfig.schedule` is the preset with the command line's overrides.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from hanoiworld_jax.runlock import RunDirectoryError

AGENTS = ("hanoiworld", "dreamerv3", "vqvae")
"""Agents ``hanoiworld train --agent`` knows: HanoiWorld (frozen-encoder embeddings), the
DreamerV3 pixel baseline (same RSSM and actor-critic, CNN encoder/decoder on the frames) and
the VQ-VAE + ConvLSTM + PPO baseline (after Robine et al. 2020, frames)."""
PIXEL_AGENTS = ("dreamerv3", "vqvae")
"""Agents that read the 64x64 frames themselves (replay stores frames, no frozen encoder)."""


@dataclasses.dataclass(frozen=True)
class RunPreset:
    """Budget and schedule of a run; the agent's network sizes come from ``agent_size``."""

    agent_size: str
    """Agent size preset (hanoiworld_jax.agents.config.PRESETS)."""
    encoder_preset: str
    """Encoder-stage preset used when no --encoder is given (hanoiworld_jax.encoder PRESETS)."""
    env_steps: int
    """Total env steps (warm-up included), summed over the parallel envs."""
    warmup_steps: int
    """Env steps with a random policy before the first update."""
    train_ratio: float
    """Replayed steps per env step (B*T per update)."""
    num_envs: int
    """Parallel envs (subprocess workers when > 1)."""
    collect_chunk: int
    """Policy calls between training phases."""
    replay_capacity: int
    """Transition queue capacity in steps."""
    eval_episodes: int
    """Evaluation episodes at the end (held-out seeds)."""
    checkpoint_every: int
    """Save a checkpoint every this many updates."""
    log_every: int
    """Write train metrics every this many updates."""
    video_episodes: int = 1
    """Evaluation episodes recorded as video."""


RUN_PRESETS: dict[str, RunPreset] = {
    "debug": RunPreset(
        agent_size="debug",
        encoder_preset="debug",
        env_steps=120,
        warmup_steps=40,
        train_ratio=8.0,
        num_envs=1,
        collect_chunk=10,
        replay_capacity=1000,
        eval_episodes=2,
        checkpoint_every=5,
        log_every=1,
    ),
    "quick": RunPreset(
        agent_size="quick",
        encoder_preset="quick",
        env_steps=4000,
        warmup_steps=500,
        train_ratio=128.0,
        num_envs=1,
        collect_chunk=32,
        replay_capacity=100_000,
        eval_episodes=50,
        checkpoint_every=200,
        log_every=10,
    ),
    "paper": RunPreset(
        agent_size="paper",
        encoder_preset="default",
        env_steps=5000,
        warmup_steps=1000,
        # The paper: one update of B16 x T64 per env step.
        train_ratio=1024.0,
        num_envs=1,
        collect_chunk=16,
        replay_capacity=1_000_000,
        eval_episodes=100,
        checkpoint_every=500,
        log_every=20,
    ),
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train an agent end to end: encoder bundle, warm-up, collect/train, evaluate, report."""

    agent: Literal["hanoiworld", "dreamerv3", "vqvae"] = "hanoiworld"
    """Agent to train: hanoiworld (frozen JEPA encoder), dreamerv3 (pixel reconstruction) or
    vqvae (VQ-VAE + ConvLSTM world model, PPO in imagination; discrete actions)."""
    task: str = "highway-fast"
    """Task: highway, merge, roundabout, highway-fast, merge-fast, roundabout-fast."""
    preset: Literal["debug", "quick", "paper"] = "quick"
    """Budget and sizes: debug (seconds, tests), quick (<= 30 min on 2 CPU cores), paper."""
    seed: int = 0
    """Root seed: network init, collection seeds (seed*1000 + ...), RNG keys."""
    encoder: Path | None = None
    """Encoder bundle directory (from `hanoiworld pretrain-encoder`), or a converted V-JEPA 2
    checkpoint (`hanoiworld convert-vjepa2` OUT: its head stage is trained now); default: train
    a bundle now with the preset's encoder config, or reuse the one cached under runs/encoders/."""
    run_dir: Path | None = None
    """Run directory (default: runs/<agent>_<task>_<preset>_seed<seed>)."""
    resume: bool = False
    """Continue the run in run_dir from its newest checkpoint that restores (with its paired
    transition-queue file)."""
    fresh_replay: bool = False
    """With --resume: continue from the newest checkpoint that restores with an EMPTY transition
    queue, ignoring its queue file (the way forward when that file is damaged or missing; the
    replayed experience is lost, the updates are kept; recorded in meta.json and report.md)."""
    reward: Literal["paper", "env"] = "paper"
    """Reward the agent trains on (both are recorded)."""
    action: Literal["discrete", "continuous"] = "discrete"
    """Action space (continuous only on the highway tasks)."""
    env_steps: int | None = None
    """Override the preset's total env steps."""
    warmup_steps: int | None = None
    """Override the preset's random warm-up env steps."""
    train_ratio: float | None = None
    """Override the preset's replayed steps per env step."""
    num_envs: int | None = None
    """Override the preset's number of parallel envs."""
    eval_episodes: int | None = None
    """Override the preset's evaluation episodes."""
    eval_seed: int = 100_000
    """First seed of the held-out evaluation episodes (training uses seeds < 100000)."""
    checkpoint_every: int | None = None
    """Override the preset's checkpoint interval (updates)."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk (the newest)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {AGENTS}, got {self.agent!r}")
        if self.preset not in RUN_PRESETS:
            raise ValueError(f"preset must be one of {sorted(RUN_PRESETS)}, got {self.preset!r}")
        from hanoiworld_jax.envs import TASKS

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {sorted(TASKS)}")
        for name in ("env_steps", "num_envs", "eval_episodes", "checkpoint_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.train_ratio is not None and not self.train_ratio > 0:
            raise ValueError(f"train_ratio must be > 0, got {self.train_ratio}")
        if self.keep_checkpoints < 1:
            raise ValueError(f"keep_checkpoints must be >= 1, got {self.keep_checkpoints}")
        if self.resume and self.run_dir is None:
            raise ValueError("--resume needs --run-dir: the run directory to continue")
        if self.fresh_replay and not self.resume:
            raise ValueError("--fresh-replay only applies with --resume (a new run starts empty)")
        if self.agent == "vqvae" and self.action != "discrete":
            raise ValueError(
                "--agent vqvae takes discrete actions only (PPO with a categorical policy); "
                "use --action discrete"
            )
        if self.encoder is not None and self.agent != "hanoiworld":
            raise ValueError(f"--encoder is for the hanoiworld agent; {self.agent} reads pixels")
        if self.encoder is not None and not Path(self.encoder).exists():
            raise FileNotFoundError(
                f"encoder bundle {self.encoder} does not exist; train one with "
                "`hanoiworld pretrain-encoder` or leave --encoder out to train one now"
            )

    @property
    def schedule(self) -> RunPreset:
        """The preset with this config's overrides applied."""
        base = RUN_PRESETS[self.preset]
        overrides = {
            name: getattr(self, name)
            for name in (
                "env_steps",
                "warmup_steps",
                "train_ratio",
                "num_envs",
                "eval_episodes",
                "checkpoint_every",
            )
            if getattr(self, name) is not None
        }
        return dataclasses.replace(base, **overrides)

    @property
    def out_dir(self) -> Path:
        if self.run_dir is not None:
            return Path(self.run_dir)
        return Path("runs") / f"{self.agent}_{self.task}_{self.preset}_seed{self.seed}"


class NonFiniteLossError(RuntimeError):
    """A loss or gradient became NaN or infinite; the run stops, keeping its last checkpoint."""


class RunWriteError(RunDirectoryError):
    """A checkpoint, queue or log write failed (no space left, permission denied): the run
    stops, and its last good checkpoint and queue file stay readable for ``--resume``."""
