"""N-episode evaluation on fixed seeds: per-episode records, the paper's two tables (host).

Every policy, scripted or learned, meets the same scenarios: episode ``i`` is reset with seed
``seed + i``. An episode record holds the return under both reward modes (the shaped ``paper``
reward and highway-env's own ``env`` reward, read from ``info`` on every step), its length, whether
it ended in a crash or off the road, mean speed, progress and success. The summary is the mean ±
std over episodes of the episode reward and of the collision indicator (the paper's
``tab:avg_reward`` and ``tab:collision_rate``: "collision rate 0.20 ± 0.40" is the mean ± std of a
0/1 variable over episodes).

A policy is anything with ``reset(seed)`` and ``act(obs, env)`` (see
:func:`hanoiworld_jax.envs.scripted.make_scripted_policy`); learned agents are wrapped to the same
protocol.

Any ``--task`` works (:func:`hanoiworld_jax.envs.resolve_task`: a gymnasium id or
``module:callable``, not only a driving task). A task that is not a driving task has only the
``random`` policy (uniform over its action space) and may lack the driving fields of ``info``: a
field its ``info`` does not have on every step (``crashed``, ``reward_paper``, ``speed``, ...) is
None in the records and the summary and ``n/a`` in the table; ``reward`` is then the sum of the
rewards ``step`` returned.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

log = logging.getLogger(__name__)


class Policy(Protocol):
    """What :func:`run_evaluation` needs from a policy."""

    def reset(self, seed: int) -> None:
        """Called before each episode with that episode's seed."""

    def act(self, obs: np.ndarray, env: Any) -> Any:
        """Returns the action for observation ``obs`` ([64, 64, 3] uint8)."""


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode."""

    index: int
    seed: int
    reward: float
    """Undiscounted return under the reward mode the evaluation was run with (an external
    task's: the sum of the rewards ``step`` returned)."""
    reward_paper: float | None
    """Undiscounted return under the paper's shaped reward (None: not in the env's info)."""
    reward_env: float | None
    """Undiscounted return under highway-env's own reward (None: not in the env's info)."""
    length: int
    crashed: bool | None
    """The last step's ``info["crashed"]`` (None: the env does not report crashes)."""
    offroad: bool | None
    """The ego was off the road on the last step (None: not in the env's info)."""
    mean_speed: float | None
    progress: float | None
    """Metres travelled along the route."""
    success: bool | None
    """The episode ended without a crash (``info["success"]`` where the env reports it)."""
    truncated: bool
    """The episode was cut by the time limit (not by a crash or the task's own end)."""
    npc_crashed: bool | None = None
    """Another vehicle had crashed by the episode's end, into another NPC or into the ego
    (``info["npc_crashed"]``; None: the env does not report it)."""
    crashed_after_npc_crash: bool | None = None
    """The ego crashed on a step that began with a crashed NPC already on the road (a wreck
    somewhere, not necessarily the car it hit; ``info["npc_crashed_before"]``)."""
    action_counts: list[int] | None = None
    """[n] how often the policy chose each of a ``Discrete(n)`` action space's actions, one
    count per decision (a decision with an action repeat spans several steps); None for any
    other action space."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluate a policy for N episodes on fixed seeds and write the paper's two tables."""

    task: str | None = None
    """Task name: highway, merge, roundabout, highway-fast, merge-fast, roundabout-fast; or a
    gymnasium id / package.module:callable with 64x64x3 uint8 frames (e.g. hanoiworld/bandit).
    Default: with --run-dir the task the run trained on, otherwise merge."""
    policy: str = "slower"
    """Scripted policy (random, idle, slower, safe, and the constant faster, lane_left,
    lane_right; circle for continuous highway; only random on a task that is not a driving
    task)."""
    episodes: int = 100
    """Number of episodes; episode i is reset with seed `seed + i`."""
    seed: int = 0
    """Seed of the first episode."""
    reward: Literal["paper", "env"] = "paper"
    """Reward mode that `reward` in the tables refers to (both returns are always recorded)."""
    action: Literal["discrete", "continuous"] | None = None
    """Action space (continuous only on the highway tasks). Default: with --run-dir the run's,
    otherwise discrete."""
    out: Path | None = None
    """Output directory (default: runs/eval/<task>_<policy>_seed<seed>)."""
    video_episodes: int = 0
    """Record a video of the first this-many episodes."""
    video_format: Literal["mp4", "gif"] = "mp4"
    """Video container."""
    render: bool | None = None
    """Render frames; default: only when the policy needs them or a video is recorded."""
    run_dir: Path | None = None
    """Evaluate the trained agent of this run directory instead of a scripted policy."""
    sample: bool = False
    """With --run-dir: draw the agent's actions from its policy (DreamerV3's own evaluation)
    instead of taking the mode (greedy, the default and what training's evaluations use);
    seeded per episode. Records go to <run-dir>/eval_sample_seed<S>."""
    checkpoint: Literal["final", "selected"] = "final"
    """With --run-dir: which agent: final (the newest checkpoint that restores) or selected
    (the best evaluation during training, lowest collision rate then highest return on the
    curve's seeds: <run-dir>/selected/). Records of selected go to
    <run-dir>/eval_selected_seed<S>."""
    backend: Literal["local", "ray"] = "local"
    """Where the episodes run: local (one env in this process) or ray (spread over
    --ray-workers actors, the same records; needs pip install -e '.[ray]')."""
    ray_address: str | None = None
    """With --backend ray: a running cluster's address; default: start a local one."""
    ray_workers: int = 2
    """With --backend ray: evaluation actors (one CPU each)."""
    workers: int = 1
    """With --backend local and --run-dir: worker processes that step the episodes' envs (each
    its own env; the agent acts for each in a thread of this process), so N episodes run at
    once on N cores; the same records as 1 (one env in this process). Scripted policies read
    the simulator and run with 1 only."""

    def __post_init__(self) -> None:
        # Without a run directory the defaults are fixed here; with one, evaluate_run fills
        # them from the run's config.json (evaluating on another task is allowed, and warned).
        if self.run_dir is None:
            if self.task is None:
                object.__setattr__(self, "task", "merge")
            if self.action is None:
                object.__setattr__(self, "action", "discrete")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.video_episodes < 0:
            raise ValueError(f"video_episodes must be >= 0, got {self.video_episodes}")
        if self.reward not in ("paper", "env"):
            raise ValueError(f"reward must be 'paper' or 'env', got {self.reward!r}")
        if self.action not in ("discrete", "continuous", None):
            raise ValueError(f"action must be 'discrete' or 'continuous', got {self.action!r}")
        if self.video_format not in ("mp4", "gif"):
            raise ValueError(f"video_format must be 'mp4' or 'gif', got {self.video_format!r}")
        if self.sample and self.run_dir is None:
            raise ValueError("--sample is for a trained agent: give --run-dir")
        if self.checkpoint not in ("final", "selected"):
            raise ValueError(f"checkpoint must be 'final' or 'selected', got {self.checkpoint!r}")
        if self.checkpoint != "final" and self.run_dir is None:
            raise ValueError("--checkpoint is for a trained agent: give --run-dir")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {self.backend!r}")
        if self.backend != "ray" and self.ray_address is not None:
            raise ValueError("--ray-address needs --backend ray")
        if self.ray_workers < 1:
            raise ValueError(f"ray_workers must be >= 1, got {self.ray_workers}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.workers > 1 and self.backend != "local":
            raise ValueError(
                "--workers is for --backend local (worker processes here); with --backend ray "
                "give --ray-workers"
            )

    @property
    def out_dir(self) -> Path:
        """Where the records go: ``--out``; else ``<run-dir>/eval_seed<seed>`` for a trained
        agent, ``runs/eval/<task>_<policy>_seed<seed>`` for a scripted policy."""
        if self.out is not None:
            return Path(self.out)
        if self.run_dir is not None:
            which = "selected_" if self.checkpoint == "selected" else ""
            mode = "sample_" if self.sample else ""
            return Path(self.run_dir) / f"eval_{which}{mode}seed{self.seed}"
        from hanoiworld_jax.envs import resolve_task

        task = resolve_task(self.task).safe_name  # gymnasium ids hold "/" and ":"
        return Path("runs") / "eval" / f"{task}_{self.policy}_seed{self.seed}"


def run_episode(
    env: Any,
    policy: Policy,
    *,
    seed: int,
    index: int = 0,
    reward_mode: str = "paper",
    frames: list[np.ndarray] | None = None,
) -> EpisodeRecord:
    """Runs one episode with ``env.reset(seed=seed)``; appends frames if a list is given."""
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    if frames is not None:
        # A state-observation env (obs="kinematics") puts its frame in info; others return it.
        frames.append(np.asarray(info.get("frame", obs)))
    # Sums of the numeric info fields over the steps; a field is kept only if every step's
    # info has it (the driving tasks' always do; another env's may have none of them).
    summed = {"reward_paper": 0.0, "reward_env": 0.0, "progress": 0.0}
    present = {*summed, "speed"}
    step_return = 0.0
    speeds: list[float] = []
    discrete = _discrete_actions(getattr(env, "action_space", None))
    counts = None if discrete is None else np.zeros(discrete[0], np.int64)
    length = 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = policy.act(obs, env)
        if counts is not None:
            # Checked here: numpy would count a negative index at the far end, silently.
            value = np.asarray(action).item()
            slot = int(value) - discrete[1]
            if not 0 <= slot < counts.size:
                raise ValueError(
                    f"the policy returned action {value!r}, outside the "
                    f"env's action space Discrete({counts.size}, start={discrete[1]}) "
                    f"(episode seed {seed}): a policy of this env must return an integer in "
                    f"[{discrete[1]}, {discrete[1] + counts.size - 1}]"
                )
            counts[slot] += 1
        obs, reward, terminated, truncated, info = env.step(action)
        # An agent with an action repeat (envs.repeat) takes several task steps per call.
        length += int(info.get("task_steps", 1))
        step_return += float(reward)
        present &= set(info)
        for key in summed.keys() & present:
            summed[key] += float(info[key])
        if "speed" in present:
            speeds.append(float(info["speed"]))
        if frames is not None:
            frames.append(np.asarray(info.get("frame", obs)))
    totals = {k: (v if k in present else None) for k, v in summed.items()}
    crashed = bool(info["crashed"]) if "crashed" in info else None
    success = info.get("success", None if crashed is None else not crashed)
    returned = totals.get(f"reward_{reward_mode}")
    return EpisodeRecord(
        index=index,
        seed=seed,
        reward=returned if returned is not None else step_return,
        reward_paper=totals["reward_paper"],
        reward_env=totals["reward_env"],
        length=length,
        crashed=crashed,
        offroad=bool(info["offroad"]) if "offroad" in info else None,
        mean_speed=(float(np.mean(speeds)) if speeds else 0.0) if "speed" in present else None,
        progress=totals["progress"],
        success=None if success is None else bool(success),
        truncated=bool(truncated and not terminated),
        **wreck_fields(info, crashed),
        action_counts=None if counts is None else [int(c) for c in counts],
    )


def wreck_fields(info: Mapping[str, Any], crashed: bool | None) -> dict[str, bool | None]:
    """An episode's NPC-wreck fields from its last step's info (the driving tasks' ``npc_crashed``
    and ``npc_crashed_before`` counts, ``envs.tasks``): ``npc_crashed`` (another vehicle had
    crashed by the end) and ``crashed_after_npc_crash`` (the ego crashed with one already on the
    road); None where the env does not report them."""
    return {
        "npc_crashed": bool(info["npc_crashed"]) if "npc_crashed" in info else None,
        "crashed_after_npc_crash": (
            bool(crashed and info["npc_crashed_before"])
            if crashed is not None and "npc_crashed_before" in info
            else None
        ),
    }


def _discrete_actions(space: Any) -> tuple[int, int] | None:
    """``(n, start)`` of a ``gymnasium.spaces.Discrete`` action space; None for any other."""
    import gymnasium

    if not isinstance(space, gymnasium.spaces.Discrete):
        return None
    return int(space.n), int(space.start)


def action_fractions(
    records: Sequence[EpisodeRecord], names: Sequence[str] | None = None
) -> dict[str, float] | None:
    """The share of each action among all the records' decisions, ``{name: fraction}`` (names
    default ``a0..``); None when a record has no counts or the records disagree on the number
    of actions."""
    counts = [r.action_counts for r in records]
    if not counts or any(c is None for c in counts) or len({len(c) for c in counts}) != 1:
        return None
    total = np.sum(np.asarray(counts, np.int64), axis=0)
    names = list(names) if names is not None else [f"a{i}" for i in range(total.size)]
    if len(names) != total.size:
        raise ValueError(f"{len(names)} action names for {total.size} actions")
    return {n: float(c) / max(1, int(total.sum())) for n, c in zip(names, total, strict=True)}


def format_actions(fractions: dict[str, float] | None) -> str:
    """``{name: fraction}`` as ``"SLOWER 0.98, IDLE 0.02"`` (largest first, zeros left out);
    ``"n/a"`` for None."""
    if fractions is None:
        return "n/a"
    shown = sorted(((f, n) for n, f in fractions.items() if f > 0), reverse=True)
    return ", ".join(f"{n} {f:.2f}" for f, n in shown) or "none"


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    # Population std over episodes, as the paper's "0.200 ± 0.400" for a 0/1 variable.
    return float(array.mean()), float(array.std())


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Mean ± std over episodes of each numeric field of the records; None for a field some
    record lacks (an env whose info has no ``crashed``: no collision rate)."""
    if not records:
        raise ValueError("summarize needs at least one episode record")
    summary: dict[str, Any] = {"episodes": len(records), "seeds": [r.seed for r in records]}
    fields = {
        "reward": [r.reward for r in records],
        "reward_paper": [r.reward_paper for r in records],
        "reward_env": [r.reward_env for r in records],
        "collision_rate": [r.crashed for r in records],
        "offroad_rate": [r.offroad for r in records],
        "success_rate": [r.success for r in records],
        "length": [r.length for r in records],
        "mean_speed": [r.mean_speed for r in records],
        "progress": [r.progress for r in records],
        "npc_crash_rate": [r.npc_crashed for r in records],
        "crash_after_npc_crash_rate": [r.crashed_after_npc_crash for r in records],
    }
    for name, values in fields.items():
        if any(v is None for v in values):
            summary[name] = None
            continue
        mean, std = _mean_std([float(v) for v in values])
        summary[name] = {"mean": mean, "std": std}
    return summary


def format_pm(stat: dict[str, float] | None, digits: int = 3) -> str:
    """``{"mean": m, "std": s}`` as ``"m ± s"``; None (a field the env does not report) as
    ``"n/a"``."""
    if stat is None:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


SUMMARY_COLUMNS = (
    ("collision_rate", "collision rate", 3),
    ("reward", "return", 2),
    ("reward_paper", "reward (paper)", 2),
    ("reward_env", "reward (env)", 2),
    ("success_rate", "success", 2),
    ("mean_speed", "speed m/s", 1),
    ("length", "length", 1),
    ("crash_after_npc_crash_rate", "crashed after an NPC crash", 3),
)


def markdown_table(rows: Sequence[tuple[str, str, dict[str, Any]]]) -> str:
    """Rows of ``(task, policy, summary)`` as a markdown table, mean ± std over episodes."""
    header = "| task | policy | episodes | " + " | ".join(c[1] for c in SUMMARY_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (3 + len(SUMMARY_COLUMNS))]
    for task, policy, summary in rows:
        cells = [format_pm(summary.get(key), digits) for key, _, digits in SUMMARY_COLUMNS]
        lines.append(f"| {task} | {policy} | {summary['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_video(frames: Sequence[np.ndarray], path: Path, *, fps: int = 5, scale: int = 4) -> Path:
    """Writes uint8 [H, W, 3] frames as an mp4 or gif, upscaled ``scale``x (nearest)."""
    import imageio.v2 as imageio

    big = [np.repeat(np.repeat(f, scale, axis=0), scale, axis=1) for f in frames]
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with subprocess; JAX warns on any fork of a process that
        # runs its threads. The child execs ffmpeg at once, so the deadlock it warns of cannot
        # happen here.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        if path.suffix == ".gif":
            imageio.mimsave(path, big, duration=1.0 / fps, loop=0)
        else:
            imageio.mimsave(path, big, fps=fps, macro_block_size=1)
    return path


def run_evaluation(
    cfg: EvalConfig,
    *,
    policy: Policy | None = None,
    policy_name: str | None = None,
    needs_frames: bool = False,
    progress: Callable[[int, EpisodeRecord], None] | None = None,
    env_factory: Callable[..., Any] | None = None,
    episode_runner: Callable[..., Iterable[tuple[EpisodeRecord, Any]]] | None = None,
    policy_factory: Callable[[], Policy] | None = None,
) -> dict[str, Any]:
    """Runs ``cfg.episodes`` episodes and writes episodes.jsonl, summary.json, summary.md.

    Args:
        cfg: the evaluation config.
        policy: a policy object; default: the scripted policy ``cfg.policy``.
        policy_name: the name written into the tables (default ``cfg.policy``).
        needs_frames: the policy reads the rendered frames (learned agents do).
        progress: called after each episode with ``(index, record)``.
        env_factory: builds the env as ``make_task_env`` does (tests pass a fake); default: any
            ``--task`` (:func:`hanoiworld_jax.envs.make_task_env`).
        episode_runner: runs the episodes elsewhere (the Ray backend):
            ``(items [(index, seed, video)], render) -> [(record, frames or None)]`` in index
            order, each record what :func:`run_episode` gives for that seed; ``policy`` and
            ``env_factory`` are then only checked here, not used.
        policy_factory: with ``cfg.workers > 1``: a fresh policy like ``policy`` for each
            worker thread (a policy keeps its episode's state); the envs are built by
            ``env_factory`` in the worker processes (it must pickle).

    Returns:
        The summary dict (also written to ``out_dir/summary.json``).

    Raises:
        ValueError: an unknown task, options the task refuses, or a scripted policy other than
            ``random`` on a task that is not a driving task.
    """
    scripted = True
    custom_env = env_factory
    built_here = policy is None
    if env_factory is None:
        from hanoiworld_jax.envs import make_task_env as env_factory
        from hanoiworld_jax.envs import resolve_task

        ref = resolve_task(cfg.task)
        ref.check_options(reward=cfg.reward, action=cfg.action)
        scripted = ref.scripted
    if policy is None and not scripted:
        from hanoiworld_jax.envs.external import SpaceRandomPolicy

        if cfg.policy != "random":
            raise ValueError(
                f"scripted policy {cfg.policy!r} drives the driving tasks only; task "
                f"{cfg.task!r} has the policy 'random' (uniform over its action space), or "
                "evaluate a trained agent with --run-dir"
            )
        policy = SpaceRandomPolicy(cfg.seed)
    if policy is None:
        from hanoiworld_jax.envs.scripted import make_scripted_policy

        policy = make_scripted_policy(cfg.policy, action=cfg.action, seed=cfg.seed)
    if episode_runner is None and cfg.backend == "ray":
        if not built_here:
            raise ValueError(
                "backend 'ray' builds its policy in each actor: give a scripted policy by name "
                "(or --run-dir for a trained agent), not a policy object"
            )
        from hanoiworld_jax.distributed.evaluation import (
            ray_episode_runner,
            scripted_policy_factory,
        )

        factory = scripted_policy_factory(
            cfg.policy, action=cfg.action, seed=cfg.seed, scripted=scripted
        )
        episode_runner = ray_episode_runner(
            cfg,
            factory,
            env_factory=custom_env,
            workers=cfg.ray_workers,
            address=cfg.ray_address,
        )
    name = policy_name or cfg.policy
    render = cfg.render if cfg.render is not None else (needs_frames or cfg.video_episodes > 0)
    if needs_frames and not render:
        raise ValueError("this policy reads frames: evaluate with render=True")
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    items = [(i, cfg.seed + i, i < cfg.video_episodes) for i in range(cfg.episodes)]
    if episode_runner is None and cfg.workers > 1:
        if policy_factory is None:
            raise ValueError(
                f"workers={cfg.workers} runs each worker's policy in a thread here, with its "
                "env in a worker process: a scripted policy reads the simulator, so it runs "
                "with --workers 1 (or --backend ray); a learned agent needs --run-dir"
            )
        episodes = _worker_episodes(cfg, env_factory, policy_factory, render, items)
    elif episode_runner is None:
        episodes = _local_episodes(cfg, env_factory, policy, render, items)
    else:
        episodes = iter(episode_runner(items, render))
    records: list[EpisodeRecord] = []
    start = time.perf_counter()
    with open(out / "episodes.jsonl.tmp", "w") as fh:
        for record, frames in episodes:
            records.append(record)
            fh.write(json.dumps(dataclasses.asdict(record)) + "\n")
            fh.flush()
            if frames:
                write_video(frames, out / f"episode_{record.index:03d}.{cfg.video_format}")
            if progress is not None:
                progress(record.index, record)
    os.replace(out / "episodes.jsonl.tmp", out / "episodes.jsonl")
    if [r.index for r in records] != [i for i, _, _ in items]:
        raise RuntimeError(
            f"evaluation returned episodes {[r.index for r in records]}, expected "
            f"0..{cfg.episodes - 1}"
        )
    summary = summarize(records)
    from hanoiworld_jax.envs import action_names

    counted = records[0].action_counts
    summary.update(
        action_fractions=action_fractions(
            records, None if counted is None else action_names(len(counted), str(cfg.task))
        ),
        task=cfg.task,
        policy=name,
        reward_mode=cfg.reward,
        action=cfg.action,
        action_choice="sample" if cfg.sample else "mode",
        **({"checkpoint": cfg.checkpoint} if cfg.run_dir is not None else {}),
        first_seed=cfg.seed,
        # Local envs at once (worker processes when > 1); None: another runner ran them.
        workers=cfg.workers if episode_runner is None else None,
        wall_seconds=time.perf_counter() - start,
        env_steps=int(sum(r.length for r in records)),
    )
    _write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    _write_atomic(
        out / "summary.md",
        markdown_table([(cfg.task, name, summary)])
        + f"\nActions (share of all decisions): {format_actions(summary['action_fractions'])}\n",
    )
    return summary


EpisodeItem = tuple[int, int, bool]
"""One evaluation episode to run: (index, seed, record a video)."""


def _local_episodes(
    cfg: EvalConfig,
    env_factory: Callable[..., Any],
    policy: Policy,
    render: bool,
    items: Sequence[EpisodeItem],
) -> Iterator[tuple[EpisodeRecord, list[np.ndarray] | None]]:
    """The episodes one after the other on one env in this process (the default runner)."""
    env = env_factory(cfg.task, reward=cfg.reward, action=cfg.action, render=render)
    try:
        for item in items:
            yield _episode(cfg, env, policy, item)
    finally:
        env.close()


def _episode(
    cfg: EvalConfig, env: Any, policy: Policy, item: EpisodeItem
) -> tuple[EpisodeRecord, list[np.ndarray] | None]:
    """One item's episode: its record, and its frames when the item asks for a video."""
    index, seed, video = item
    frames: list[np.ndarray] | None = [] if video else None
    record = run_episode(env, policy, seed=seed, index=index, reward_mode=cfg.reward, frames=frames)
    return record, frames


def _worker_episodes(
    cfg: EvalConfig,
    env_factory: Callable[..., Any],
    policy_factory: Callable[[], Policy],
    render: bool,
    items: Sequence[EpisodeItem],
) -> Iterator[tuple[EpisodeRecord, list[np.ndarray] | None]]:
    """The episodes on ``cfg.workers`` envs in spawned worker processes, in index order.

    Each worker thread owns one :class:`~hanoiworld_jax.envs.worker_env.WorkerEnv` and one
    policy from ``policy_factory`` and takes the next episode from a shared queue (a long
    episode does not hold the others back); the generator yields the records in ``items``'
    order as they finish. Each episode is reset by its own seed (env and policy), so its record
    is the one :func:`_local_episodes` gives, whichever worker ran it. The first error in a
    worker is raised here; the other workers stop after their current episode, and every
    worker process is ended when the generator finishes or is closed.
    """
    import functools
    import queue
    import threading

    from hanoiworld_jax.envs.worker_env import WorkerEnv

    env_fn = functools.partial(
        env_factory, cfg.task, reward=cfg.reward, action=cfg.action, render=render
    )
    todo: queue.SimpleQueue[EpisodeItem] = queue.SimpleQueue()
    for item in items:
        todo.put(item)
    done: dict[int, tuple[EpisodeRecord, list[np.ndarray] | None]] = {}
    errors: list[BaseException] = []
    stop = threading.Event()
    changed = threading.Condition()

    def work() -> None:
        env = None
        try:
            env = WorkerEnv(env_fn)
            policy = policy_factory()
            while not stop.is_set():
                try:
                    item = todo.get_nowait()
                except queue.Empty:
                    return
                result = _episode(cfg, env, policy, item)
                with changed:
                    done[item[0]] = result
                    changed.notify_all()
        except BaseException as err:  # noqa: BLE001 - raised in the consumer's thread
            with changed:
                errors.append(err)
                changed.notify_all()
        finally:
            if env is not None:
                env.shutdown()

    threads = [
        threading.Thread(target=work, name=f"eval-worker-{k}", daemon=True)
        for k in range(min(cfg.workers, len(items)))
    ]
    for thread in threads:
        thread.start()
    try:
        for index, _, _ in items:
            with changed:
                while index not in done and not errors:
                    if not any(t.is_alive() for t in threads):
                        raise RuntimeError(f"the evaluation workers ended before episode {index}")
                    changed.wait(timeout=1.0)
                if errors:
                    raise errors[0]
                result = done.pop(index)
            yield result
    finally:
        stop.set()
        for thread in threads:
            thread.join()


def collision_std_error(summary: dict[str, Any]) -> float:
    """Standard error of the collision rate (std / sqrt(episodes))."""
    return summary["collision_rate"]["std"] / math.sqrt(summary["episodes"])
