"""The run's configuration (host): the agents, the run presets and ``TrainConfig``.

``TrainConfig`` is what ``hanoiworld train`` parses (every field's docstring is its ``--help``);
``RunPreset`` is a budget and schedule (env steps, warm-up, train ratio, checkpoint and log
intervals), and :attr:`TrainConfig.schedule` is the preset with the command line's overrides.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

from hanoiworld_jax.agents.config import AgentConfig
from hanoiworld_jax.agents.dreamerv3 import PixelConfig
from hanoiworld_jax.agents.vqvae import VQAgentConfig
from hanoiworld_jax.config_overrides import overrides_class
from hanoiworld_jax.runlock import RunDirectoryError

AgentConfigOverrides = overrides_class(AgentConfig)
"""``--agent-config.*``: overrides of the RSSM agents' nested config."""
PixelConfigOverrides = overrides_class(PixelConfig)
"""``--pixel-config.*``: overrides of the DreamerV3 CNN's size."""
VQAgentConfigOverrides = overrides_class(VQAgentConfig)
"""``--vqvae-config.*``: overrides of the VQ-VAE + ConvLSTM + PPO agent's config."""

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
    eval_every: int = 0
    """Held-out greedy evaluation every this many updates during training (0: none): the
    learning curve (``kind: "eval"`` records in metrics.jsonl, ``learning_curve.png``)."""
    curve_episodes: int = 4
    """Episodes of each evaluation during training (fixed seeds from ``curve_seed``)."""
    terminal_fraction: float = 0.0
    """Share of each replayed batch's windows drawn among those holding a terminal step (a
    crash); 0 is DreamerV3's uniform replay (``TransitionQueue.sample``)."""
    eval_workers: int = 1
    """Episodes at once in the final and the selected checkpoint's evaluations (each env in a
    worker process, the agent acting in a thread per worker; ``EvalConfig.workers``): the
    same records as 1, in about 1/N of the time on N free cores once training has ended."""
    action_repeat: int = 1
    """Task steps per agent decision the preset was measured at (``TrainConfig.action_repeat``
    when that is not given). In a preset ``env_steps``, ``warmup_steps`` and ``train_ratio``
    count task steps; ``TrainConfig.schedule`` turns them into agent steps and holds the run's
    repeat here."""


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
        eval_every=250,
        curve_episodes=5,
        # 2 x 50 final episodes took 7 min of a 15 min run in one process (highway-fast, 34
        # env steps/s); the learner is done by then, so both cores step envs.
        eval_workers=2,
        # Half of each batch's windows hold a crash: with the world model at lr 1e-3 the heads
        # then know the crash when it happens (highway-fast seed 0: reward -5 -> -4.85, continue
        # 0.01 at crash steps) where uniform windows left the continue head at 0.42 there and
        # the actor drove into the car ahead (README, "Deviations from the paper").
        terminal_fraction=0.5,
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
        eval_workers=2,
    ),
}
# Twice quick's env steps at twice its train ratio (3750 updates against 875), quick's networks
# and encoder stage, world model at lr 3e-4 (agents.config PRESETS["long"]). Measured: 115 min
# for highway-fast with one or two other runs on the 2 cores; alone not measured (about 40 min
# by the 27 min of quick at --train-ratio 512, 3500 updates, plus the extra env steps and evals).
# 10 curve episodes, not 5: the curve selects the checkpoint (training.selection), and 5
# episodes tell a collision rate of 0 from 0.2 only.
# Uniform replay (terminal_fraction 0), as long was measured.
RUN_PRESETS["long"] = dataclasses.replace(
    RUN_PRESETS["quick"],
    agent_size="long",
    env_steps=8000,
    train_ratio=256.0,
    curve_episodes=10,
    terminal_fraction=0.0,
)
# The roundabout recipe (README, "Current results", the thirtieth and thirty-first sessions):
# long's schedule with 4x its task steps (32000: about 580 roundabout episodes) at a quarter of
# its train ratio per task step, so the same 3937 updates; the agent decides every 4 task steps
# (0.8 s, as DreamerV3 repeats actions 4x on Atari), and the world model's reward and
# continue losses also on the prior's features (agents.config PRESETS["long-x4"]; NOT the
# paper's). 20 curve episodes per point. Measured on roundabout-fast-zoom with HanoiWorld, seeds
# 0-2: 75-78 min each three at once (40-56 min two at a time), final checkpoints pooled 0.047 /
# 34.59 (collision rate / paper reward, 150 held-out episodes).
RUN_PRESETS["long-x4"] = dataclasses.replace(
    RUN_PRESETS["long"],
    agent_size="long-x4",
    env_steps=32_000,
    train_ratio=64.0,
    curve_episodes=20,
    action_repeat=4,
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train an agent end to end: encoder bundle, warm-up, collect/train, evaluate, report."""

    agent: Literal["hanoiworld", "dreamerv3", "vqvae"] = "hanoiworld"
    """Agent to train: hanoiworld (frozen JEPA encoder), dreamerv3 (pixel reconstruction) or
    vqvae (VQ-VAE + ConvLSTM world model, PPO in imagination; discrete actions)."""
    task: str = "highway-fast"
    """Task: highway, merge, roundabout, highway-fast, merge-fast, roundabout-fast; or any
    gymnasium task with 64x64x3 uint8 frames and Discrete(n) or Box(-1, 1, (d,)) actions: a
    registered id (the toy tasks hanoiworld/bandit, hanoiworld/delayed) or
    package.module:callable returning a gymnasium.Env (such a task trains on its env's reward;
    --action must name its action space)."""
    preset: Literal["debug", "quick", "long", "long-x4", "paper"] = "quick"
    """Budget and sizes: debug (seconds, tests), quick (<= 30 min on 2 CPU cores), long (quick's
    networks, 8000 env steps, 3750 updates), long-x4 (the roundabout recipe: long's updates on
    4x its task steps, action repeat 4, the prior-feature head losses; 40-56 min two runs at
    a time on 2 cores), paper."""
    seed: int = 0
    """Root seed: network init, collection seeds (seed*1000 + ...), RNG keys."""
    encoder: Path | None = None
    """Encoder bundle directory (from `hanoiworld pretrain-encoder`), or a converted V-JEPA 2
    checkpoint (`hanoiworld convert-vjepa2` OUT: its head stage is trained now); default: train
    a bundle now with the preset's encoder config, or reuse the one cached under runs/encoders/."""
    encoder_head_objective: Literal["masked", "next"] = "masked"
    """HanoiWorld's encoder head objective (`hanoiworld pretrain-encoder --head-objective`):
    masked (the paper's) or next (NOT the paper's: the head predicts the EMA teacher's tokens of
    the next frame of the episode). Applies when the encoder is trained now (cached apart from
    masked bundles); an --encoder bundle must have been trained with it (checked). Run
    directory runs/hanoiworld-next_<task>_..."""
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
    obs: Literal["frames", "kinematics"] = "frames"
    """Observation: frames (64x64 RGB), or kinematics, the state-observation control:
    highway-env's Kinematics vector (ego + 5 nearest vehicles x presence, x, y, vx, vy, cos_h,
    sin_h) into the same RSSM and actor-critic through an MLP encoder and a symlog-MSE decoder;
    --agent dreamerv3 and driving tasks only; run directory runs/dreamerv3-kinematics_<task>_..."""
    env_steps: int | None = None
    """Override the preset's total env steps."""
    warmup_steps: int | None = None
    """Override the preset's random warm-up env steps."""
    train_ratio: float | None = None
    """Override the preset's replayed steps per env step."""
    terminal_fraction: float | None = None
    """Override the preset's share of each replayed batch's windows that hold a terminal
    step (crash-window oversampling, in [0, 1])."""
    action_repeat: int | None = None
    """Task steps per agent decision (envs.repeat.ActionRepeat; 1: the agent acts on every 5 Hz
    step); default: the preset's (4 for long-x4, 1 for the others). With K > 1 the preset's
    env steps and warm-up steps are divided by K and its train ratio multiplied by K, so the
    run takes the same task steps and makes the same updates as with 1; --env-steps,
    --warmup-steps and --train-ratio count agent steps and are taken as given. Run directory
    runs/<agent>_<task>_<preset>_x<K>_seed<seed> when K is not the preset's."""
    num_envs: int | None = None
    """Override the preset's number of parallel envs."""
    eval_episodes: int | None = None
    """Override the preset's evaluation episodes."""
    eval_seed: int = 100_000
    """First seed of the held-out evaluation episodes (training uses seeds < 100000)."""
    checkpoint_every: int | None = None
    """Override the preset's checkpoint interval (updates)."""
    eval_every: int | None = None
    """Override the preset's interval (updates) of the evaluation during training; 0: none."""
    curve_episodes: int | None = None
    """Override the preset's episodes per evaluation during training."""
    eval_workers: int | None = None
    """Override the preset's episodes at once in the final and selected evaluations (worker
    processes; 1: one env in this process, as the evaluations during training). With
    --collector ray the collector actors run them instead."""
    curve_seed: int = 200_000
    """First seed of the evaluation episodes during training (the same seeds every time, and
    neither training's (< 100000) nor the final evaluation's)."""
    agent_config: AgentConfigOverrides = AgentConfigOverrides()
    """The hanoiworld/dreamerv3 agent's nested config on top of the preset's (sizes, learning
    rates, loss weights, imagination), e.g. ``--agent-config.actor-critic.actor-lr 3e-4``; the
    result is written to config.json."""
    pixel_config: PixelConfigOverrides = PixelConfigOverrides()
    """The dreamerv3 agent's CNN on top of the preset's, e.g. ``--pixel-config.depth 16``."""
    vqvae_config: VQAgentConfigOverrides = VQAgentConfigOverrides()
    """The vqvae agent's config on top of the preset's, e.g. ``--vqvae-config.policy-lr 1e-3``."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk (the newest)."""
    collector: Literal["subprocess", "ray"] = "subprocess"
    """Who steps the envs: subprocess (local worker processes, the default) or ray (collector
    actors that each own --ray-envs-per-actor envs, the frozen encoder and the act function;
    the evaluations run on them too). Needs the extra: pip install -e '.[ray]'."""
    ray_address: str | None = None
    """With --collector ray: the address of a running Ray cluster (`ray start --head` prints
    it); default: start a local one on this machine's cores."""
    ray_envs_per_actor: int = 1
    """With --collector ray: envs each collector actor owns (--num-envs N makes ceil(N / this)
    actors of one CPU each)."""
    overlap: bool = False
    """Collect and train at once: a collector thread steps the envs, acting with parameters at
    most one collect chunk old, while the learner trains (it waits when it would run ahead of
    the train ratio). The same number of updates for the same env steps as the serial loop;
    the params lag and both sides' idle time are logged (kind "overlap"). Local (subprocess)
    collection only."""
    async_eval: bool = False
    """Run each evaluation during training (every eval_every updates) in a background thread
    on a copy of the train state, while the learner goes on training: its episodes step an env
    of their own in a worker process; its eval record (at the copy's update and env step),
    its offer to the selected checkpoint and the learning curve land when it finishes. One at
    a time: the learner waits at the next curve point if it still runs (logged, timings
    "eval_wait"). An evaluation still running when the run is killed is lost. Needs
    eval_every > 0; local (subprocess) collection only."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {AGENTS}, got {self.agent!r}")
        if self.preset not in RUN_PRESETS:
            raise ValueError(f"preset must be one of {sorted(RUN_PRESETS)}, got {self.preset!r}")
        if self.action_repeat is None:
            # Resolved once here, so every reader (and config.json) sees the int in use.
            object.__setattr__(self, "action_repeat", RUN_PRESETS[self.preset].action_repeat)
        from hanoiworld_jax.envs.repeat import check_action_repeat

        check_action_repeat(self.action_repeat, "action_repeat")
        from hanoiworld_jax.envs import resolve_task

        # A driving task, a gymnasium id or module:callable, its spaces checked; refuses the
        # reward/action options an external task cannot honour (ValueError naming the fix).
        resolve_task(self.task).check_options(reward=self.reward, action=self.action)
        for name in (
            "env_steps",
            "num_envs",
            "eval_episodes",
            "checkpoint_every",
            "curve_episodes",
            "eval_workers",
        ):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.eval_every is not None and self.eval_every < 0:
            raise ValueError(
                f"eval_every must be >= 0 (0: no evaluation during training), got {self.eval_every}"
            )
        self._check_agent_overrides()
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.train_ratio is not None and not self.train_ratio > 0:
            raise ValueError(f"train_ratio must be > 0, got {self.train_ratio}")
        if self.terminal_fraction is not None and not 0.0 <= self.terminal_fraction <= 1.0:
            raise ValueError(
                f"terminal_fraction must be in [0, 1] (a share of the batch), got "
                f"{self.terminal_fraction}"
            )
        if self.action_repeat > 1 and self.collector == "ray":
            raise ValueError(
                "action_repeat: --action-repeat is applied by the local collector's envs; the "
                "Ray collector actors build their own: use --collector subprocess with it"
            )
        if self.collector not in ("subprocess", "ray"):
            raise ValueError(f"collector must be 'subprocess' or 'ray', got {self.collector!r}")
        if self.collector != "ray" and self.ray_address is not None:
            raise ValueError("--ray-address needs --collector ray")
        if self.overlap and self.collector == "ray":
            raise ValueError(
                "overlap: --overlap runs the local collector in a thread beside the learner; "
                "it is not supported with --collector ray (the actors' collection and "
                "evaluation are not paused for each other): use --collector subprocess with "
                "--overlap, or --collector ray without it"
            )
        if self.async_eval and not self.schedule.eval_every:
            raise ValueError(
                "async_eval: --async-eval runs the evaluations during training in a background "
                f"thread, but this run makes none (eval_every is 0 for preset {self.preset!r}): "
                "pass --eval-every N (N > 0) with it, or leave --async-eval out"
            )
        if self.async_eval and self.collector == "ray":
            raise ValueError(
                "async_eval: --async-eval runs the evaluation during training beside the "
                "learner's collection; with --collector ray the evaluation runs on the same "
                "collector actors, which would then collect and evaluate at once: use "
                "--collector subprocess with --async-eval, or --collector ray without it"
            )
        if self.ray_envs_per_actor < 1:
            raise ValueError(f"ray_envs_per_actor must be >= 1, got {self.ray_envs_per_actor}")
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
        if self.obs not in ("frames", "kinematics"):
            raise ValueError(f"obs must be 'frames' or 'kinematics', got {self.obs!r}")
        if self.obs == "kinematics":
            self._check_kinematics()
        if self.encoder is not None and self.agent != "hanoiworld":
            raise ValueError(f"--encoder is for the hanoiworld agent; {self.agent} reads pixels")
        if self.encoder is not None and not Path(self.encoder).exists():
            raise FileNotFoundError(
                f"encoder bundle {self.encoder} does not exist; train one with "
                "`hanoiworld pretrain-encoder` or leave --encoder out to train one now"
            )
        self._check_encoder_head_objective()

    @property
    def schedule(self) -> RunPreset:
        """The preset with this config's overrides applied: env steps, warm-up steps and the
        train ratio count agent steps (the preset's task steps / ``action_repeat``), and
        ``action_repeat`` is the run's."""
        base = RUN_PRESETS[self.preset]
        repeat = self.action_repeat
        if repeat > 1:
            # The same task steps and updates as without the repeat (the field's docstring).
            base = dataclasses.replace(
                base,
                env_steps=max(1, round(base.env_steps / repeat)),
                warmup_steps=round(base.warmup_steps / repeat),
                train_ratio=base.train_ratio * repeat,
            )
        base = dataclasses.replace(base, action_repeat=repeat)
        overrides = {
            name: getattr(self, name)
            for name in (
                "env_steps",
                "warmup_steps",
                "train_ratio",
                "num_envs",
                "eval_episodes",
                "checkpoint_every",
                "eval_every",
                "curve_episodes",
                "terminal_fraction",
                "eval_workers",
            )
            if getattr(self, name) is not None
        }
        return dataclasses.replace(base, **overrides)

    def _check_agent_overrides(self) -> None:
        """Overrides for another agent's config are refused (they would be silently ignored);
        the overridden config is built once, so a bad value fails here, before any work."""
        from hanoiworld_jax.config_overrides import given

        sets = {
            "--agent-config": (given(self.agent_config), ("hanoiworld", "dreamerv3")),
            "--pixel-config": (given(self.pixel_config), ("dreamerv3",)),
            "--vqvae-config": (given(self.vqvae_config), ("vqvae",)),
        }
        for flag, (values, agents) in sets.items():
            if values and self.agent not in agents:
                names = ", ".join(f"{flag}.{k.replace('_', '-')}" for k in values)
                raise ValueError(
                    f"{names}: {flag}.* is for --agent {'/'.join(agents)}, not {self.agent}"
                )
        self.agent_settings()

    def agent_settings(self) -> Any:
        """The agent's config: the preset's size with this config's overrides applied
        (``AgentConfig`` for hanoiworld, ``(AgentConfig, PixelConfig)`` for dreamerv3,
        ``VQAgentConfig`` for vqvae).

        Raises:
            ValueError: an overridden value fails the config's checks (named in the message).
        """
        from hanoiworld_jax.agents.config import agent_config
        from hanoiworld_jax.agents.dreamerv3 import pixel_config
        from hanoiworld_jax.agents.vqvae import vq_config
        from hanoiworld_jax.config_overrides import apply_overrides

        size = self.schedule.agent_size
        if self.agent == "vqvae":
            return apply_overrides(vq_config(size), self.vqvae_config)
        base = apply_overrides(agent_config(size), self.agent_config)
        if self.agent == "dreamerv3":
            return base, apply_overrides(pixel_config(size), self.pixel_config)
        return base

    def _check_encoder_head_objective(self) -> None:
        """A valid name, for the agent with a frozen encoder, and the one an --encoder bundle
        was trained with: a flag that would be silently ignored is refused instead."""
        from hanoiworld_jax.encoder.bundle import bundle_head_objective
        from hanoiworld_jax.encoder.config import check_head_objective

        objective = self.encoder_head_objective
        check_head_objective("TrainConfig", "encoder_head_objective", objective)
        if objective != "masked" and self.agent != "hanoiworld":
            raise ValueError(
                f"--encoder-head-objective {objective} is for the hanoiworld agent's frozen "
                f"encoder; --agent {self.agent} has none"
            )
        # None for a converted V-JEPA 2 checkpoint: its head stage runs now, with `objective`.
        recorded = None if self.encoder is None else bundle_head_objective(self.encoder)
        if recorded is not None and recorded != objective:
            raise ValueError(
                f"encoder bundle {self.encoder} was trained with head objective {recorded!r}, "
                f"but encoder_head_objective is {objective!r}: pass --encoder-head-objective "
                f"{recorded} (or another bundle)"
            )

    def _check_kinematics(self) -> None:
        """``--obs kinematics`` is the DreamerV3 agent's own vector path (its encoder trains
        with the world model), on a highway-env task; anything else is refused by name."""
        from hanoiworld_jax.config_overrides import given
        from hanoiworld_jax.envs import TASKS

        if self.agent != "dreamerv3":
            why = {
                "hanoiworld": "hanoiworld's observation is the frozen JEPA encoder's embedding "
                "of frames, and a state vector has no such encoder",
                "vqvae": "the VQ-VAE agent's world model is built on image codes",
            }[self.agent]
            raise ValueError(
                f"--obs kinematics is not for --agent {self.agent} ({why}); the kinematics "
                "control is --agent dreamerv3 --obs kinematics (the same RSSM, heads and "
                "actor-critic, with an MLP encoder and a symlog-MSE decoder)"
            )
        if self.task not in TASKS:
            raise ValueError(
                f"--obs kinematics reads highway-env's Kinematics observation: task "
                f"{self.task!r} is not a driving task; choose one of {sorted(TASKS)}"
            )
        pixel = given(self.pixel_config)
        if pixel:
            names = ", ".join(f"--pixel-config.{k.replace('_', '-')}" for k in pixel)
            raise ValueError(f"{names}: --obs kinematics has no CNN; size it with --agent-config")

    @property
    def agent_name(self) -> str:
        """The agent as run directories and tables name it: ``<agent>-kinematics`` for the
        kinematics control, ``hanoiworld-next`` for the next-frame encoder head, else
        ``agent``."""
        if self.obs != "frames":
            return f"{self.agent}-{self.obs}"
        if self.encoder_head_objective != "masked":
            return f"{self.agent}-{self.encoder_head_objective}"
        return self.agent

    @property
    def out_dir(self) -> Path:
        if self.run_dir is not None:
            return Path(self.run_dir)
        from hanoiworld_jax.envs import resolve_task

        # Gymnasium ids and module:callable names hold "/" and ":"; driving names are kept.
        task = resolve_task(self.task).safe_name
        # Named when not the preset's own (so long-x4 at --action-repeat 1 is _x1).
        own = self.action_repeat == RUN_PRESETS[self.preset].action_repeat
        repeat = "" if own else f"_x{self.action_repeat}"
        return Path("runs") / f"{self.agent_name}_{task}_{self.preset}{repeat}_seed{self.seed}"


class NonFiniteLossError(RuntimeError):
    """A loss or gradient became NaN or infinite; the run stops, keeping its last checkpoint."""


class RunWriteError(RunDirectoryError):
    """A checkpoint, queue or log write failed (no space left, permission denied): the run
    stops, and its last good checkpoint and queue file stay readable for ``--resume``."""
