"""``hanoiworld train``: the whole pipeline of one run (host).

1. Encoder bundle: ``--encoder PATH`` (a bundle from ``hanoiworld pretrain-encoder``), or one
   trained now with the preset's encoder-stage config (cached under ``runs/encoders/``).
2. Warm-up: ``warmup_steps`` env steps with a uniformly random policy.
3. Alternating collection (the agent's exploring policy, ``collect_chunk`` policy calls) and
   training (``train_ratio`` replayed steps per env step, i.e. one update per
   ``B * T / train_ratio`` env steps), checkpoints every ``checkpoint_every`` updates.
4. Evaluation on held-out seeds (``eval_seed``, +1, ...) with the agent's greedy policy, through
   the same harness as the scripted floors; then the report (tables, curves, video).

The frozen encoder runs once per env step inside the collector; the policy acts on the same
embedding (rounded to float16, as the world model sees it in replay), so no frame is encoded
twice and replayed samples are never re-encoded.

Resume (``--resume``): the complete train state (parameters, optimiser states, slow critic,
return normalisation, counters, RNG key) comes from the last orbax checkpoint; the transition
queue is saved beside every checkpoint and reloaded, so no completed work is lost. Episodes in
flight at the kill are cut: their last stored step is marked truncated. Ctrl-C saves first. A
non-finite loss stops the run naming the loss, and the last good checkpoint is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

log = logging.getLogger(__name__)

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
    """Continue the run in run_dir from its last checkpoint."""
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


# --------------------------------------------------------------------------------------------
# Pieces


def resolve_encoder(cfg: TrainConfig) -> Path:
    """The bundle path: ``cfg.encoder``, a cached one, or one trained now.

    ``cfg.encoder`` may be an encoder bundle (used as it is) or a converted V-JEPA 2 checkpoint
    (``hanoiworld convert-vjepa2`` OUT): then the frozen backbone is that checkpoint and only the
    bottleneck + spatial predictor stage runs now (no backbone pretraining), cached like any
    other bundle.
    """
    from hanoiworld_jax.vjepa2.io import is_bundle as is_vjepa2_checkpoint

    checkpoint = None
    if cfg.encoder is not None:
        if not is_vjepa2_checkpoint(cfg.encoder):
            return Path(cfg.encoder)
        checkpoint = Path(cfg.encoder)
    from hanoiworld_jax.encoder import PRESETS as ENCODER_PRESETS
    from hanoiworld_jax.encoder import pretrain_encoder

    preset_name = RUN_PRESETS[cfg.preset].encoder_preset
    tag = f"_on_{checkpoint.resolve().name}" if checkpoint is not None else ""
    clip = ENCODER_PRESETS["default" if preset_name == "quick" else preset_name].clip_frames
    # The clip length is in the name: bundles cached before two-frame clips (still frames)
    # must not be picked up by a run that expects clips.
    name = f"{cfg.task}_{preset_name}{tag}_clip{clip}_seed{cfg.seed}"
    out_dir = Path("runs") / "encoders" / name
    bundle = out_dir / "bundle"
    if (bundle / "bundle.json").exists():
        log.info("reusing the encoder bundle %s", bundle)
        return bundle
    if preset_name == "quick":
        # The README's default run must fit 30 minutes end to end: a shorter encoder stage
        # than `pretrain-encoder`'s default (same architecture, fewer frames and steps, no
        # probe). Run `hanoiworld pretrain-encoder` and pass --encoder for the full one.
        base = dataclasses.replace(
            ENCODER_PRESETS["default"], frames=2000, backbone_steps=100, head_steps=150, probe=False
        )
    else:
        base = ENCODER_PRESETS[preset_name]
    pretrain_cfg = dataclasses.replace(
        base,
        task=cfg.task,
        out_dir=out_dir,
        seed=cfg.seed,
        progress=cfg.progress,
        backbone_checkpoint=checkpoint,
    )
    return Path(pretrain_encoder(pretrain_cfg))


def make_action_spec(task: str, action: str):
    """The agent's ActionSpec for a task's action space."""
    from hanoiworld_jax.agents.config import ActionSpec

    return ActionSpec(discrete=True, size=5) if action == "discrete" else ActionSpec(False, 2)


@dataclasses.dataclass(frozen=True)
class Observation:
    """What an agent reads, what replay stores, and how frames become it (host side)."""

    key: str
    """Batch key of the observation: "embed" (HanoiWorld) or "frame" (DreamerV3)."""
    spec: tuple[tuple[int, ...], Any]
    """Replay shape and dtype of one step's observation."""
    encode: Any
    """The collector's ``frames [N, 64, 64, 3] -> [N, E]`` (the frozen encoder), or None."""
    bundle_path: str | None
    """The encoder bundle (HanoiWorld), recorded in config.json."""
    clip_frames: int = 1
    """Frames per encoder input (the bundle's): with 2, ``encode`` takes clips
    ``[N, 2, 64, 64, 3]`` (previous, current frame) built by a ``FrameHistory``."""

    def frames_to_obs(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames [N, 64, 64, 3] (clips [N, 2, 64, 64, 3] when ``clip_frames`` is 2)
        -> what the act function reads (as replay holds it)."""
        if self.encode is None:
            return frames
        # Round to float16 as replay stores it, so acting sees what the world model learned on.
        return np.asarray(self.encode(frames), np.float16).astype(np.float32)

    def policy_obs(self, collected: np.ndarray) -> np.ndarray:
        """The collector's policy input (encode's output, or frames) -> act function input."""
        if self.encode is None:
            return collected
        return np.asarray(collected, np.float16).astype(np.float32)

    def to_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Replayed float16 embeddings become float32; pixel frames stay uint8 (scaled on
        device, a quarter of the transfer)."""
        if self.key == "embed":
            batch["embed"] = batch["embed"].astype(np.float32)
        return batch


def setup_observation(cfg: TrainConfig, bundle_path: str | Path | None = None) -> Observation:
    """The run's observation pipeline; HanoiWorld loads (or trains) its encoder bundle."""
    if cfg.agent in PIXEL_AGENTS:
        return Observation("frame", ((64, 64, 3), np.uint8), None, None)
    from hanoiworld_jax.encoder import load_bundle

    path = Path(bundle_path) if bundle_path is not None else resolve_encoder(cfg)
    bundle = load_bundle(path)
    return Observation(
        "embed",
        ((bundle.embed_dim,), np.float16),
        bundle.embed,
        str(path),
        clip_frames=bundle.clip_frames,
    )


def build_agent(cfg: TrainConfig, obs: Observation):
    """The agent (networks + config) for this run."""
    from hanoiworld_jax.agents.config import agent_config

    spec = make_action_spec(cfg.task, cfg.action)
    if cfg.agent == "vqvae":
        from hanoiworld_jax.agents import vqvae

        return vqvae.make_agent(vqvae.vq_config(cfg.schedule.agent_size), spec)
    agent_cfg = agent_config(cfg.schedule.agent_size)
    if cfg.agent == "dreamerv3":
        from hanoiworld_jax.agents import dreamerv3

        depth = dreamerv3.pixel_config(cfg.schedule.agent_size).depth
        return dreamerv3.make_agent(agent_cfg, spec, depth=depth)
    from hanoiworld_jax.agents.hanoiworld import make_agent

    return make_agent(agent_cfg, obs.spec[0][0], spec)


class RandomPolicy:
    """Uniformly random actions for N envs (warm-up), seeded."""

    def __init__(self, action: str, num_envs: int, seed: int) -> None:
        self.action, self.num_envs = action, num_envs
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self.action == "discrete":
            return self.rng.integers(0, 5, size=self.num_envs).astype(np.int32)
        return self.rng.uniform(-1.0, 1.0, size=(self.num_envs, 2)).astype(np.float32)


class AgentPolicy:
    """The agent's act function as a host policy on observations ``[N, ...]`` (embeddings
    ``[N, E]`` for HanoiWorld, frames ``[N, 64, 64, 3]`` for DreamerV3).

    Keeps the RSSM carry between calls; row i resets when ``is_first[i]``. Keys are
    ``fold_in(root, call index)`` so a policy is reproducible given its seed. ``convert`` maps
    the collector's input to what the act function reads (:meth:`Observation.policy_obs`).
    """

    def __init__(
        self,
        agent: Any,
        act_fn: Any,
        params: Any,
        num_envs: int,
        key: Any,
        *,
        explore: bool,
        convert: Any = None,
    ) -> None:
        import jax

        from hanoiworld_jax.agents.registry import agent_module

        self.jax = jax
        self.act_fn, self.params, self.explore = act_fn, params, explore
        self.carry = agent_module(agent).initial_carry(agent, num_envs)
        self.key = key
        self.calls = 0
        self.convert = convert

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        if self.calls == 0:
            # A policy may take over mid-episode (after warm-up): start every row afresh.
            is_first = np.ones_like(is_first, dtype=bool)
        if self.convert is not None:
            obs = self.convert(obs)
        key = self.jax.random.fold_in(self.key, self.calls)
        self.calls += 1
        self.carry, action = self.act_fn(
            self.params, self.carry, obs, np.asarray(is_first, bool), key, explore=self.explore
        )
        return np.asarray(action)


class EvalAgentPolicy:
    """A trained agent in the evaluation protocol: ``reset(seed)``, ``act(obs, env)``.

    Greedy (the policy's mode); each episode starts from the RSSM's initial state.
    """

    def __init__(self, agent: Any, act_fn: Any, params: Any, obs: Observation, key: Any) -> None:
        from hanoiworld_jax.encoder.clips import FrameHistory

        self.agent, self.act_fn, self.params, self.obs = agent, act_fn, params, obs
        self.key = key
        self.history = FrameHistory(obs.clip_frames)
        self.policy: AgentPolicy | None = None
        self.first = True

    def reset(self, seed: int) -> None:
        import jax

        self.policy = AgentPolicy(
            self.agent,
            self.act_fn,
            self.params,
            1,
            jax.random.fold_in(self.key, seed),
            explore=False,
        )
        self.first = True
        self.history.reset()

    def act(self, frame: np.ndarray, env: Any) -> Any:
        assert self.policy is not None, "reset() before act()"
        clip = self.history.clips(np.asarray(frame)[None], np.array([self.first]))
        obs = self.obs.frames_to_obs(clip)
        action = self.policy(obs, np.array([self.first]))[0]
        self.first = False
        return int(action) if np.ndim(action) == 0 else np.asarray(action, np.float32)


def _first_nonfinite(metrics: dict[str, float]) -> str:
    bad = [name for name, value in metrics.items() if not math.isfinite(value)]
    return ", ".join(bad) if bad else "(a gradient or statistic; no logged loss is non-finite)"


# --------------------------------------------------------------------------------------------
# The run


@dataclasses.dataclass
class Counters:
    """Host-side progress saved with every checkpoint."""

    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    collect_calls: int = 0


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Runs the whole pipeline; returns the evaluation summary (also in the run directory)."""
    import jax

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.checkpoint import Checkpointer
    from hanoiworld_jax.envs import make_env
    from hanoiworld_jax.envs.collector import Collector
    from hanoiworld_jax.logging import MetricsLogger, config_to_dict, run_meta, write_json_atomic
    from hanoiworld_jax.replay import Prefetcher, TransitionQueue

    sched = cfg.schedule
    run_dir = cfg.out_dir
    if run_dir.exists() and any(run_dir.iterdir()) and not cfg.resume:
        if (run_dir / "checkpoints").exists():
            raise ValueError(
                f"run directory {run_dir} already holds a run; pass --resume to continue it "
                "or choose another --run-dir"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.resume and not (run_dir / "checkpoints").exists():
        raise FileNotFoundError(f"--resume: {run_dir} has no checkpoints/ to continue from")

    obs = setup_observation(cfg)
    agent = build_agent(cfg, obs)
    api = agent_module(agent)
    init_state, make_train_step, make_act_fn = api.init_state, api.make_train_step, api.make_act_fn
    batch_size, seq_len = agent.cfg.batch_size, agent.cfg.seq_len
    write_json_atomic(
        run_dir / "config.json",
        {
            "train": config_to_dict(cfg),
            "schedule": config_to_dict(sched),
            "agent": config_to_dict(agent.cfg),
            "encoder_bundle": obs.bundle_path,
        },
    )
    write_json_atomic(run_dir / "meta.json", run_meta())

    root_key = jax.random.PRNGKey(cfg.seed)
    key_init, key_act, key_train, key_eval = jax.random.split(root_key, 4)
    state = init_state(agent, key_init)
    train_step = make_train_step(agent)
    act_fn = make_act_fn(agent)

    action_shape: tuple[int, ...] = () if cfg.action == "discrete" else (2,)
    action_dtype = np.int32 if cfg.action == "discrete" else np.float32
    spec = {obs.key: obs.spec, "action": (action_shape, action_dtype)}
    checkpointer = Checkpointer(run_dir / "checkpoints", keep=cfg.keep_checkpoints)
    counters = Counters()
    queue_path = run_dir / "replay.npz"
    if cfg.resume:
        restored = checkpointer.restore(state)
        if restored is None:
            raise FileNotFoundError(f"--resume: {run_dir / 'checkpoints'} holds no checkpoint")
        state, record = restored
        counters = Counters(**record["counters"])
        queue = TransitionQueue.load(queue_path)
        for stream in range(queue.num_streams):
            queue.mark_last(stream)  # the episode in flight at the kill is cut
        log.info("resumed at update %d, env step %d", counters.updates, counters.env_steps)
    else:
        queue = TransitionQueue(sched.replay_capacity, sched.num_envs, spec, seed=cfg.seed)

    env_fn = functools.partial(make_env, cfg.task, reward=cfg.reward, action=cfg.action)
    collector = Collector(
        env_fn,
        sched.num_envs,
        queue,
        # Distinct seeds per collect epoch so a resumed run does not replay old scenarios.
        seed=cfg.seed * 1000 + counters.collect_calls,
        encode=obs.encode,
        store_frames=obs.key == "frame",
        policy_on_embed=obs.encode is not None,
        clip_frames=obs.clip_frames,
    )
    logger = MetricsLogger(run_dir)
    steps_per_update = batch_size * seq_len / sched.train_ratio
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=sched.env_steps,
            initial=counters.env_steps,
            unit="step",
            desc=f"{cfg.agent}/{cfg.task}",
        )
    timings = {"collect": 0.0, "train": 0.0, "sample": 0.0, "checkpoint": 0.0}
    last_return = float("nan")
    pending: tuple[int, Any] | None = None  # metrics fetched one update late

    def save() -> None:
        if checkpointer.latest_step() == counters.updates:
            return  # this update is already on disk (e.g. the final save after a periodic one)
        t0 = time.perf_counter()
        # The queue first: a kill between the two leaves a queue newer than the checkpoint
        # (extra data), never a checkpoint whose counters promise data the queue lacks.
        queue.save(queue_path)
        checkpointer.save(
            counters.updates, state, {"counters": dataclasses.asdict(counters)}, force=True
        )
        # Synchronous: the next train step donates (frees) the state buffers being saved.
        checkpointer.wait_until_finished()
        timings["checkpoint"] += time.perf_counter() - t0

    def flush_metrics(item: tuple[int, Any] | None) -> None:
        if item is None:
            return
        update, metrics = item
        values = {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}
        if not values.pop("finite", 1.0):
            raise NonFiniteLossError(
                f"non-finite loss at update {update}: {_first_nonfinite(values)}; the run "
                f"stops and keeps its last good checkpoint in {run_dir / 'checkpoints'}"
            )
        if update % sched.log_every == 0:
            logger.write(update, values, kind="train")

    interrupted = False
    agent_policy: AgentPolicy | None = None
    try:
        while counters.env_steps < sched.env_steps:
            t0 = time.perf_counter()
            if counters.env_steps < sched.warmup_steps:
                policy: Any = RandomPolicy(
                    cfg.action, sched.num_envs, cfg.seed * 7919 + counters.collect_calls
                )
            else:
                if agent_policy is None:
                    agent_policy = AgentPolicy(
                        agent,
                        act_fn,
                        state.params,
                        sched.num_envs,
                        jax.random.fold_in(key_act, counters.updates),
                        explore=True,
                        convert=obs.policy_obs,
                    )
                # The train step donates the state: always act with the current params.
                agent_policy.params = state.params
                policy = agent_policy
            remaining = math.ceil((sched.env_steps - counters.env_steps) / sched.num_envs)
            calls = min(sched.collect_chunk, remaining)
            episodes = collector.collect(policy, calls)
            counters.collect_calls += 1
            counters.env_steps += calls * sched.num_envs
            timings["collect"] += time.perf_counter() - t0
            for ep in episodes:
                counters.episodes += 1
                last_return = ep.episode_return
                logger.write(
                    counters.env_steps,
                    {
                        "return": ep.episode_return,
                        "length": ep.length,
                        "crashed": float(bool(ep.crashed)),
                        "reward_paper": ep.reward_paper,
                        "reward_env": ep.reward_env,
                    },
                    kind="episode",
                )
            if bar is not None:
                bar.update(calls * sched.num_envs)
            if counters.env_steps < sched.warmup_steps or len(queue) < seq_len:
                continue
            target = int((counters.env_steps - sched.warmup_steps) / steps_per_update)
            if target <= counters.updates:
                continue
            t0 = time.perf_counter()
            with Prefetcher(queue, batch_size, seq_len, depth=2) as prefetch:
                timings["sample"] += time.perf_counter() - t0
                while counters.updates < target:
                    t1 = time.perf_counter()
                    batch = prefetch.next()
                    batch = obs.to_batch(batch)
                    timings["sample"] += time.perf_counter() - t1
                    t1 = time.perf_counter()
                    key = jax.random.fold_in(key_train, counters.updates)
                    state, metrics = train_step(state, batch, key)
                    counters.updates += 1
                    flush_metrics(pending)
                    pending = (counters.updates, metrics)
                    timings["train"] += time.perf_counter() - t1
                    if counters.updates % sched.checkpoint_every == 0:
                        flush_metrics(pending)
                        pending = None
                        save()
            if bar is not None:
                bar.set_postfix(
                    updates=counters.updates,
                    ret=f"{last_return:.2f}",
                    sps=f"{counters.env_steps / max(sum(timings.values()), 1e-9):.0f}",
                )
        flush_metrics(pending)
        pending = None
        save()
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: saving a checkpoint before exiting")
        flush_metrics(pending)
        save()
    finally:
        if bar is not None:
            bar.close()
        collector.close()
        checkpointer.close()
        logger.write(
            counters.updates, {f"seconds/{k}": v for k, v in timings.items()}, kind="timing"
        )
        logger.close()
    if interrupted:
        raise KeyboardInterrupt

    summary = evaluate_agent(cfg, agent, act_fn, state.params, obs, key_eval, out=run_dir / "eval")
    write_json_atomic(run_dir / "timings.json", {**timings, **dataclasses.asdict(counters)})
    from hanoiworld_jax.training_report import write_run_report

    write_run_report(run_dir, summary)
    return summary


def evaluate_agent(
    cfg: TrainConfig,
    agent: Any,
    act_fn: Any,
    params: Any,
    obs: Observation,
    key: Any,
    *,
    out: Path,
    episodes: int | None = None,
) -> dict[str, Any]:
    """Greedy-policy evaluation on held-out seeds through the common harness."""
    from hanoiworld_jax.evaluation import EvalConfig, run_evaluation

    sched = cfg.schedule
    eval_cfg = EvalConfig(
        task=cfg.task,
        policy=cfg.agent,
        episodes=episodes or sched.eval_episodes,
        seed=cfg.eval_seed,
        reward=cfg.reward,
        action=cfg.action,
        out=out,
        video_episodes=sched.video_episodes,
        render=True,
    )
    policy = EvalAgentPolicy(agent, act_fn, params, obs, key)
    return run_evaluation(eval_cfg, policy=policy, policy_name=cfg.agent, needs_frames=True)


def evaluate_run(eval_cfg: Any) -> dict[str, Any]:
    """``hanoiworld evaluate --run-dir DIR``: the trained agent of a run on the given seeds."""
    import jax

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.checkpoint import Checkpointer
    from hanoiworld_jax.evaluation import run_evaluation

    run_dir = Path(eval_cfg.run_dir)
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    saved = json.loads(config_path.read_text())
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train_cfg = TrainConfig(
        **{
            k: (Path(v) if k in ("encoder", "run_dir") and v is not None else v)
            for k, v in saved["train"].items()
            if k in train_fields and k != "resume"
        }
    )
    if eval_cfg.task != train_cfg.task:
        log.warning("evaluating an agent trained on %s on %s", train_cfg.task, eval_cfg.task)
    obs = setup_observation(train_cfg, saved["encoder_bundle"])
    agent = build_agent(train_cfg, obs)
    api = agent_module(agent)
    state = api.init_state(agent, jax.random.PRNGKey(0))
    checkpointer = Checkpointer(run_dir / "checkpoints", keep=train_cfg.keep_checkpoints)
    try:
        restored = checkpointer.restore(state)
    finally:
        checkpointer.close()
    if restored is None:
        raise FileNotFoundError(f"{run_dir / 'checkpoints'} holds no checkpoint to evaluate")
    state, _ = restored
    policy = EvalAgentPolicy(
        agent, api.make_act_fn(agent), state.params, obs, jax.random.PRNGKey(eval_cfg.seed)
    )
    cfg = dataclasses.replace(eval_cfg, out=eval_cfg.out or run_dir / f"eval_seed{eval_cfg.seed}")
    return run_evaluation(cfg, policy=policy, policy_name=train_cfg.agent, needs_frames=True)
