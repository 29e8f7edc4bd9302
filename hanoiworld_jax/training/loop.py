"""The ``hanoiworld train`` loop (host), as named phases.

:func:`train` reads like the pipeline in :mod:`hanoiworld_jax.training`:

1. :func:`open_run`: the run directory, the observation (encoder bundle), the agent, its train
   state (fresh or restored with the transition queue for ``--resume``), the collector.
2. and 3. :func:`collect_phase` then :func:`update_phase`, alternating until the env-step
   budget is spent: collection with the random warm-up policy, then with the agent's exploring
   policy; training up to the number of updates the train ratio allows so far, with a
   checkpoint every ``checkpoint_every`` updates. :meth:`Run.save` at the end (and on Ctrl-C
   or SIGTERM: :mod:`hanoiworld_jax.training.signals`).
   With ``--overlap`` the two run at once (:mod:`hanoiworld_jax.training.overlap`): a collector
   thread steps the envs while this thread trains, under the same train ratio. Every
   ``eval_every`` updates a point of the learning curve
   (:func:`~hanoiworld_jax.training.curves.evaluate_during_training`); with ``--async-eval``
   its episodes run in a background thread on a copy of the train state while this thread
   trains on, and its record lands when it finishes
   (:class:`~hanoiworld_jax.training.curves.AsyncCurveEvaluation`).
4. :func:`evaluate_agent` on held-out seeds and the run report.

The run directory survives damage (README, "Reliability"): one writer at a time
(:class:`~hanoiworld_jax.runlock.RunLock`); every checkpoint is paired with its own queue file
``replay/<update>.npz`` (tagged with the checkpoint's counters, checksummed, pruned with the
checkpoints; ``replay.npz`` is a hard link to the newest); ``--resume`` takes the newest
checkpoint whose state and queue both verify, sets newer damaged ones aside under ``damaged/``
and records that in ``meta.json``; a failed write stops the run with a :class:`RunWriteError`.

A :class:`Run` holds what the phases share (the mutable state of one run); each phase is a
function of it, so a new phase (evaluation during training, another collector backend) is one
more function, not another branch inside one long loop.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import logging
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.evaluation import wreck_fields
from hanoiworld_jax.runlock import RunLock
from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.collection import (
    LocalCollection,
    PolicyHost,
    PolicySpec,
    make_collector,
)
from hanoiworld_jax.training.config import (
    NonFiniteLossError,
    RunPreset,
    RunWriteError,
    TrainConfig,
)
from hanoiworld_jax.training.curves import (
    evaluate_during_training,
    log_collect_actions,
    reward_calibration,
)
from hanoiworld_jax.training.observation import Observation, setup_observation
from hanoiworld_jax.training.run_eval import evaluate_agent, run_keys
from hanoiworld_jax.training.selection import SELECTED_EVAL_DIR, CurveSelection
from hanoiworld_jax.training.signals import terminate_as_interrupt

log = logging.getLogger(__name__)

REPLAY_DIR = "replay"
"""Run-directory folder of the queue files, one per kept checkpoint: ``replay/<update>.npz``."""
LATEST_QUEUE = "replay.npz"
"""The newest queue file (a hard link into ``replay/``); the only queue file of older runs."""
DAMAGED_DIR = "damaged"
"""Where ``--resume`` sets aside checkpoints (and their queue files) newer than the one it
continues from that failed to restore: kept for inspection, never deleted."""
STORAGE_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EFBIG}
)
"""OS errors that mean "this write cannot succeed here": they stop the run with one line."""


@dataclasses.dataclass
class Counters:
    """Host-side progress saved with every checkpoint."""

    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    collect_calls: int = 0
    dropped_episodes: int = 0
    """Episodes cut short because their env, worker or collector actor was lost."""


@dataclasses.dataclass
class Run:
    """Everything the phases of one run share. Built by :func:`open_run`."""

    cfg: TrainConfig
    sched: RunPreset
    run_dir: Path
    obs: Observation
    agent: Any
    state: Any
    """The agent's train state (donated by every train step: read it, never keep it)."""
    train_step: Any
    act_fn: Any
    key_act: Any
    key_train: Any
    key_eval: Any
    counters: Counters
    queue: Any
    queue_path: Path
    """``replay.npz``: the newest queue file (a hard link to ``replay/<update>.npz``)."""
    collector: Any
    checkpointer: Any
    logger: Any
    lock: RunLock | None = None
    """This process's lock on the run directory (held until :func:`train` returns)."""
    bar: Any = None
    selection: Any = None
    """The run's :class:`~hanoiworld_jax.training.selection.CurveSelection` (None when it makes
    no evaluation during training)."""
    curve_eval: Any = None
    """``--async-eval``: the run's
    :class:`~hanoiworld_jax.training.curves.AsyncCurveEvaluation` (None: the evaluations
    during training run in the learner's thread)."""
    timings: dict[str, float] = dataclasses.field(
        default_factory=lambda: {
            "collect": 0.0,
            "train": 0.0,
            "sample": 0.0,
            "checkpoint": 0.0,
            "eval": 0.0,
        }
    )
    last_return: float = float("nan")
    pending: tuple[int, Any] | None = None
    """The last update's metrics, fetched one update late (the host never waits on a step)."""
    agent_policy_key: tuple[int, ...] | None = None
    """The agent collection policy's root key, fixed when it first takes over from the warm-up."""
    chunk_in_flight: bool = False
    """``--overlap``: a collect chunk's steps are (partly) in the queue but not yet in the
    counters (it runs, or it failed). :meth:`save` saves nothing then: the queue file would not
    hold the steps its counters say."""

    @property
    def steps_per_update(self) -> float:
        """Env steps per update: ``B * T / train_ratio``."""
        return self.agent.cfg.batch_size * self.agent.cfg.seq_len / self.sched.train_ratio

    @property
    def done(self) -> bool:
        return self.counters.env_steps >= self.sched.env_steps

    @property
    def replay_dir(self) -> Path:
        return self.run_dir / REPLAY_DIR

    def save(self) -> None:
        """Checkpoint the train state and the transition queue (skipped if this update is
        already on disk, e.g. the final save after a periodic one).

        Raises:
            RunWriteError: a write failed (no space left, permission denied); the previous
                checkpoint and its queue file are untouched.
        """
        step = self.counters.updates
        if self.checkpointer.latest_step() == step:
            return
        if self.chunk_in_flight:
            # Only after a collector failure or a second Ctrl-C while a chunk was finishing:
            # the overlapped loop joins its chunk before every save it makes.
            kept = self.checkpointer.latest_step()
            log.warning(
                "not saving update %d: a collect chunk is in flight, so the queue does not hold "
                "the steps the counters say; the last checkpoint (%s) is the one to resume",
                step,
                kept,
            )
            return
        t0 = time.perf_counter()
        counters = dataclasses.asdict(self.counters)
        queue_file = self.replay_dir / f"{step}.npz"
        # The queue first: a kill between the two leaves an orphan queue file (pruned at the
        # next save), never a checkpoint without its queue.
        try:
            self.queue.save(
                queue_file, checkpoint={"updates": step, "env_steps": self.counters.env_steps}
            )
        except OSError as err:
            raise RunWriteError(
                self._write_failed(f"the transition queue {queue_file}", err)
            ) from err
        try:
            # The seconds so far go with the counters: a resumed run's timings.json then
            # covers the whole run up to this checkpoint, not only its last segment.
            record = {"counters": counters, "timings": dict(self.timings)}
            self.checkpointer.save(step, self.state, record, force=True)
            # Synchronous: the next train step donates (frees) the state buffers being saved.
            self.checkpointer.wait_until_finished()
        except Exception as err:  # orbax wraps OS errors in many types
            raise RunWriteError(
                self._write_failed(f"checkpoint {step} in {self.checkpointer.directory}", err)
            ) from err
        self._prune_queue_files()
        self._link_latest_queue(queue_file)
        self.timings["checkpoint"] += time.perf_counter() - t0

    def _write_failed(self, what: str, err: BaseException, saving: bool = True) -> str:
        """The one-line message of a failed write: what, why, and how to go on."""
        from hanoiworld_jax.checkpoint import error_line

        kept = self.checkpointer.all_steps()
        if saving:  # a checkpoint of this update, if listed, is the one that failed
            kept = [s for s in kept if s != self.counters.updates]
        if kept:
            good = (
                f"the last good checkpoint {kept[-1]} and its queue file "
                f"{self.replay_dir / f'{kept[-1]}.npz'} are intact: free space (or fix the "
                f"permissions), then `hanoiworld train --resume --run-dir {self.run_dir}`"
            )
        else:
            good = "no checkpoint had been saved yet: fix the cause and start the run again"
        return f"could not write {what} ({error_line(err)}); the run stops; {good}"

    def _prune_queue_files(self) -> None:
        """Removes queue files whose checkpoint orbax no longer keeps (and orphans and temp
        files of killed saves): the queue files are kept in pairs with the checkpoints."""
        kept = set(self.checkpointer.all_steps())
        for path in self.replay_dir.iterdir():
            orphan = path.suffix == ".npz" and path.stem.isdigit() and int(path.stem) not in kept
            if orphan or path.name.startswith(".tmp-"):
                path.unlink(missing_ok=True)

    def _link_latest_queue(self, queue_file: Path) -> None:
        """Points ``replay.npz`` at the newest queue file (a hard link: no second copy)."""
        tmp = self.run_dir / f".{LATEST_QUEUE}.link-tmp"
        try:
            tmp.unlink(missing_ok=True)
            os.link(queue_file, tmp)
            os.replace(tmp, self.queue_path)
        except OSError as err:
            # No hard links here: drop the alias rather than leave a stale one.
            self.queue_path.unlink(missing_ok=True)
            tmp.unlink(missing_ok=True)
            log.warning(
                "no %s alias (%s); the queue files are in %s", LATEST_QUEUE, err, self.replay_dir
            )

    def flush_metrics(self) -> None:
        """Writes the pending update's metrics; stops the run on a non-finite loss."""
        if self.pending is None:
            return
        import jax

        update, metrics = self.pending
        self.pending = None
        values = {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}
        if not values.pop("finite", 1.0):
            raise NonFiniteLossError(
                f"non-finite loss at update {update}: {_first_nonfinite(values)}; the run "
                f"stops and keeps its last good checkpoint in {self.run_dir / 'checkpoints'}"
            )
        if update % self.sched.log_every == 0:
            self.logger.write(update, values, kind="train")

    def close(self, quiet: bool = False, collector: bool = True) -> None:
        """Closes the progress bar, collector, checkpointer and logger (timings logged);
        first, with ``--async-eval``, joins the evaluation in flight (its record and selection
        offer land) and ends its env's worker.

        Args:
            quiet: an error is already on its way out (a failed write): failures to close are
                logged, not raised, so they do not hide it.
            collector: close the collection backend too (False: the final evaluation still
                runs on it, e.g. on Ray collector actors; the caller closes it after).
        """
        steps = [
            # First: the evaluation in flight writes its record and offers its state to the
            # selection, which close after it.
            lambda: self.curve_eval is not None and self.curve_eval.close(self),
            lambda: self.bar is not None and self.bar.close(),
            self.collector.close if collector else (lambda: None),
            self.checkpointer.close,
            lambda: self.selection is not None and self.selection.close(),
            lambda: self.logger.write(
                self.counters.updates,
                {f"seconds/{k}": v for k, v in self.timings.items()},
                kind="timing",
            ),
            self.logger.close,
        ]
        for step in steps:
            try:
                step()
            except Exception as err:
                if not quiet:
                    raise
                log.debug("while closing the run: %s", err)


def _first_nonfinite(metrics: dict[str, float]) -> str:
    bad = [name for name, value in metrics.items() if not math.isfinite(value)]
    return ", ".join(bad) if bad else "(a gradient or statistic; no logged loss is non-finite)"


def _prepare_run_dir(cfg: TrainConfig) -> tuple[Path, RunLock]:
    """The run directory, locked for this process, refusing to overwrite a run unless
    ``--resume``.

    Raises:
        RunLockedError: another live process trains in it.
    """
    run_dir = cfg.out_dir
    if cfg.resume and not (run_dir / "checkpoints").exists():
        raise FileNotFoundError(f"--resume: {run_dir} has no checkpoints/ to continue from")
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = RunLock(run_dir).acquire()
    if not cfg.resume and (run_dir / "checkpoints").exists():
        lock.release()
        raise ValueError(
            f"run directory {run_dir} already holds a run; pass --resume to continue it "
            "or choose another --run-dir"
        )
    return run_dir, lock


def _check_queue_pair(path: Path, queue: Any, step: int, counters: Counters) -> None:
    """Raises ReplayFileError unless ``queue`` was saved with checkpoint ``step``."""
    from hanoiworld_jax.replay import ReplayFileError

    tag = queue.saved_with
    want = {"updates": counters.updates, "env_steps": counters.env_steps}
    if tag is not None and {k: tag.get(k) for k in want} != want:
        raise ReplayFileError(
            f"{path} belongs to another checkpoint: it was saved at update "
            f"{tag.get('updates')}, env step {tag.get('env_steps')}, but checkpoint {step} is "
            f"at update {want['updates']}, env step {want['env_steps']}"
        )


def _load_queue_for(run_dir: Path, step: int, counters: Counters) -> tuple[Any, bool]:
    """The queue file paired with checkpoint ``step``, checked; (queue, unpaired).

    ``replay/<step>.npz`` first; else ``replay.npz`` when it is tagged with this checkpoint,
    or untagged (a run written before queue files were paired: assumed to belong to the newest
    checkpoint, as resumes did then, with a warning).

    Raises:
        ReplayFileError: the file is damaged, missing, or belongs to another checkpoint.
    """
    from hanoiworld_jax.replay import ReplayFileError, TransitionQueue

    paired = run_dir / REPLAY_DIR / f"{step}.npz"
    latest = run_dir / LATEST_QUEUE
    if paired.exists():
        queue = TransitionQueue.load(paired)
        _check_queue_pair(paired, queue, step, counters)
        return queue, False
    if latest.exists():
        queue = TransitionQueue.load(latest)
        _check_queue_pair(latest, queue, step, counters)
        if queue.saved_with is None:
            log.warning(
                "%s predates paired queue files: assuming it belongs to checkpoint %d",
                latest,
                step,
            )
        return queue, queue.saved_with is None
    raise ReplayFileError(f"{paired}, the queue file of checkpoint {step}, is missing")


def _resume(
    cfg: TrainConfig, run_dir: Path, checkpointer: Any, template: Any
) -> tuple[Any, Counters, dict[str, float], Any, dict[str, Any] | None]:
    """Restores the newest checkpoint whose state and queue file both verify.

    Newer ones that fail are named in one warning line each and moved to ``damaged/``.

    Returns:
        (state, counters, the seconds per phase up to the checkpoint (empty for checkpoints
        written before they were saved), queue or None with ``--fresh-replay``, the recovery
        record for ``meta.json`` or None when the newest checkpoint resumed as it was).

    Raises:
        CheckpointError: no checkpoint's state restores.
        ReplayFileError: states restore but no queue file pairs with them (the message gives
            the ways forward, ``--fresh-replay`` among them).
    """
    from hanoiworld_jax.checkpoint import CheckpointError
    from hanoiworld_jax.replay import ReplayFileError

    restorable: list[int] = []

    def accept(step: int, _state: Any, record: dict[str, Any]) -> Any:
        try:
            counters = Counters(**record["counters"])
        except (KeyError, TypeError) as err:
            raise CheckpointError(
                f"{checkpointer.step_directory(step)} has no valid counters in its record "
                f"({err!r}); it was not written by `hanoiworld train`"
            ) from None
        timings = {k: float(v) for k, v in record.get("timings", {}).items()}
        restorable.append(step)
        if cfg.fresh_replay:
            return counters, timings, None, False
        queue, unpaired = _load_queue_for(run_dir, step, counters)
        return counters, timings, queue, unpaired

    try:
        restored = checkpointer.restore_newest(template, accept)
    except CheckpointError as err:
        if not restorable:
            raise CheckpointError(f"--resume: {err}") from None
        raise ReplayFileError(
            f"--resume: no checkpoint in {checkpointer.directory} has a usable transition "
            f"queue ({str(err).split(' restores: ', 1)[-1]}). Ways forward: `--resume "
            f"--fresh-replay` continues from checkpoint {restorable[0]} with an empty queue "
            "(its replayed experience is lost, its updates kept; recorded in meta.json and "
            f"report.md), or put back intact copies of the files in {run_dir / REPLAY_DIR}"
        ) from None
    if restored is None:
        raise FileNotFoundError(f"--resume: {run_dir / 'checkpoints'} holds no checkpoint")
    step, state, _, (counters, timings, queue, unpaired), skipped = restored
    set_aside = []
    for bad_step, reason in skipped:
        dest = checkpointer.set_aside(bad_step, run_dir / DAMAGED_DIR)
        bad_queue = run_dir / REPLAY_DIR / f"{bad_step}.npz"
        if bad_queue.exists():
            os.replace(bad_queue, dest / f"replay-{bad_step}.npz")
        set_aside.append({"step": bad_step, "reason": reason, "moved_to": str(dest)})
    if skipped:
        log.warning(
            "resuming from checkpoint %d: the %d update(s) after it are redone; the newer "
            "checkpoint(s) that could not be resumed are kept in %s",
            step,
            skipped[0][0] - step,
            run_dir / DAMAGED_DIR,
        )
    if cfg.fresh_replay:
        log.warning(
            "--fresh-replay: continuing from checkpoint %d with an empty transition queue", step
        )
    recovery = None
    if skipped or cfg.fresh_replay or unpaired:
        recovery = {
            "time": time.time(),
            "resumed_from_update": step,
            "env_steps": counters.env_steps,
            "skipped_checkpoints": set_aside,
            "fresh_replay": cfg.fresh_replay,
            "unpaired_replay": unpaired,
        }
    return state, counters, timings, queue, recovery


def _previous_recoveries(run_dir: Path) -> list[dict[str, Any]]:
    try:
        meta = json.loads((run_dir / "meta.json").read_text())
    except (OSError, ValueError):
        return []
    recoveries = meta.get("recoveries") if isinstance(meta, dict) else None
    return list(recoveries) if isinstance(recoveries, list) else []


def open_run(cfg: TrainConfig, losses: Mapping[str, Any] | None = None) -> Run:
    """Phase 1: run directory, observation (encoder bundle), agent, train state, queue, collector.

    A fresh run initialises the train state from ``PRNGKey(seed)``; ``--resume`` restores it and
    the transition queue from the newest checkpoint that restores with its queue file (the
    episode in flight at the kill is cut). The run directory stays locked until
    :func:`train` releases ``run.lock``. ``losses``: user loss terms for :func:`build_agent`
    (``world_model_losses``, ``actor_critic_losses``).
    """
    run_dir, lock = _prepare_run_dir(cfg)
    try:
        run = _open_locked(cfg, run_dir, losses or {})
    except BaseException:
        lock.release()
        raise
    run.lock = lock
    return run


def _open_locked(cfg: TrainConfig, run_dir: Path, losses: Mapping[str, Any]) -> Run:
    """:func:`open_run` once the run directory is locked."""
    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.checkpoint import Checkpointer
    from hanoiworld_jax.config_overrides import given
    from hanoiworld_jax.envs import make_agent_env
    from hanoiworld_jax.logging import MetricsLogger, config_to_dict, run_meta, write_json_atomic
    from hanoiworld_jax.replay import TransitionQueue

    sched = cfg.schedule
    recoveries = _previous_recoveries(run_dir) if cfg.resume else []
    owns_ray = False
    if cfg.collector == "ray":
        from hanoiworld_jax.distributed.runtime import init_ray

        # Before JAX starts its threads: starting Ray forks its daemons from this process.
        owns_ray = init_ray(cfg.ray_address)
    obs = setup_observation(cfg)
    agent = build_agent(cfg, obs, **losses)
    api = agent_module(agent)
    write_json_atomic(
        run_dir / "config.json",
        {
            "train": config_to_dict(cfg),
            "schedule": config_to_dict(sched),
            "agent": config_to_dict(agent.cfg),
            "agent_overrides": {
                **{f"agent_config.{k}": v for k, v in given(cfg.agent_config).items()},
                **{f"pixel_config.{k}": v for k, v in given(cfg.pixel_config).items()},
                **{f"vqvae_config.{k}": v for k, v in given(cfg.vqvae_config).items()},
            },
            "encoder_bundle": obs.bundle_path,
        },
    )
    meta = run_meta()
    if recoveries:
        meta["recoveries"] = recoveries
    write_json_atomic(run_dir / "meta.json", meta)

    key_init, key_act, key_train, key_eval = run_keys(cfg.seed)
    state = api.init_state(agent, key_init)
    train_step = api.make_train_step(agent)
    act_fn = api.make_act_fn(agent)

    # The agent's action spec is the task's (5 meta-actions, a 2-D box, or an external env's).
    discrete = agent.action_spec.discrete
    action_shape: tuple[int, ...] = () if discrete else (agent.action_spec.size,)
    action_dtype = np.int32 if discrete else np.float32
    spec = {obs.key: obs.spec, "action": (action_shape, action_dtype)}
    checkpointer = Checkpointer(run_dir / "checkpoints", keep=cfg.keep_checkpoints)
    counters = Counters()
    timings: dict[str, float] = {}
    queue_path = run_dir / LATEST_QUEUE
    queue = None
    if cfg.resume:
        try:
            state, counters, timings, queue, recovery = _resume(cfg, run_dir, checkpointer, state)
        except BaseException:
            checkpointer.close()
            raise
        if queue is not None:
            for stream in range(queue.num_streams):
                queue.mark_last(stream)  # the episode in flight at the kill is cut
        if recovery is not None:
            meta["recoveries"] = [*recoveries, recovery]
            write_json_atomic(run_dir / "meta.json", meta)
        _say(
            f"resuming {run_dir} at update {counters.updates}, env step {counters.env_steps} "
            f"(episode {counters.episodes}) of {sched.env_steps} env steps"
        )
    if queue is None:
        queue = TransitionQueue(sched.replay_capacity, sched.num_envs, spec, seed=cfg.seed)

    # The state vector is the kinematics control's observation (stored as "vector"): its
    # training draws no frames. --action-repeat wraps the task (envs.repeat.ActionRepeat).
    env_fn = functools.partial(
        make_agent_env,
        cfg.task,
        reward=cfg.reward,
        action=cfg.action,
        obs=cfg.obs,
        render=cfg.obs != "kinematics",
        action_repeat=cfg.action_repeat,
    )
    collector = make_collection(
        cfg,
        obs,
        agent,
        act_fn,
        queue,
        env_fn,
        # Distinct seeds per collect epoch so a resumed run does not replay old scenarios.
        seed=cfg.seed * 1000 + counters.collect_calls,
        owns_ray=owns_ray,
    )
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=sched.env_steps,
            initial=counters.env_steps,
            unit="step",
            desc=f"{cfg.agent}/{cfg.task}",
        )
    run = Run(
        cfg=cfg,
        sched=sched,
        run_dir=run_dir,
        obs=obs,
        agent=agent,
        state=state,
        train_step=train_step,
        act_fn=act_fn,
        key_act=key_act,
        key_train=key_train,
        key_eval=key_eval,
        counters=counters,
        queue=queue,
        queue_path=queue_path,
        collector=collector,
        checkpointer=checkpointer,
        logger=MetricsLogger(run_dir),
        bar=bar,
        selection=CurveSelection(run_dir) if sched.eval_every else None,
    )
    run.timings.update(timings)  # a resumed run's seconds so far (empty for a fresh one)
    if cfg.async_eval and sched.eval_every:
        from hanoiworld_jax.training.curves import AsyncCurveEvaluation

        run.curve_eval = AsyncCurveEvaluation(run)
    return run


def make_collection(
    cfg: TrainConfig,
    obs: Observation,
    agent: Any,
    act_fn: Any,
    queue: Any,
    env_fn: Any,
    *,
    seed: int,
    owns_ray: bool = False,
) -> Any:
    """The run's collection backend (:mod:`hanoiworld_jax.training.collection`): local
    workers, or Ray collector actors with ``--collector ray`` (``owns_ray``: this run started
    the cluster and the backend shuts it down when it closes)."""
    sched = cfg.schedule
    if cfg.collector == "ray":
        from hanoiworld_jax.distributed.collectors import RayCollection

        return RayCollection(
            cfg,
            obs,
            env_fn,
            queue,
            seed=seed,
            num_envs=sched.num_envs,
            envs_per_actor=cfg.ray_envs_per_actor,
            address=cfg.ray_address,
            shutdown=owns_ray,
        )
    collector = make_collector(obs, env_fn, sched.num_envs, queue, seed=seed)
    policies = PolicyHost(agent, act_fn, sched.num_envs, convert=obs.policy_obs, encoder=obs.bundle)
    return LocalCollection(collector, policies)


def _say(message: str) -> None:
    """A line for the person at the terminal (stderr, beside the progress bar), and the log."""
    import sys

    log.info(message)
    print(message, file=sys.stderr, flush=True)


def _collect_spec(run: Run) -> PolicySpec:
    """The random warm-up policy until ``warmup_steps``, then the agent's exploring policy
    (its root key fixed when it first takes over, so its RSSM carry follows the episodes)."""
    import jax

    cfg, sched, counters = run.cfg, run.sched, run.counters
    if counters.env_steps < sched.warmup_steps:
        return PolicySpec("random", seed=cfg.seed * 7919 + counters.collect_calls)
    if run.agent_policy_key is None:
        key = jax.random.fold_in(run.key_act, counters.updates)
        run.agent_policy_key = tuple(int(k) for k in np.asarray(key))
    return PolicySpec("agent", key=run.agent_policy_key, explore=True)


def collect_phase(run: Run) -> None:
    """Phases 2 and 3, collection: ``collect_chunk`` policy calls (fewer at the end of the
    budget) into the queue, through the run's collection backend; finished episodes are
    logged, and so are episodes lost with an env, a worker or a collector actor."""
    t0 = time.perf_counter()
    spec, calls = chunk_plan(run)
    try:
        result = run.collector.collect(
            spec, run.state.params, calls, params_version=run.counters.updates
        )
    except KeyboardInterrupt:
        count_interrupted_chunk(run, time.perf_counter() - t0)
        raise
    record_chunk(run, spec, calls, result, time.perf_counter() - t0)


def count_interrupted_chunk(run: Run, seconds: float) -> None:
    """Ctrl-C in the middle of a serial collect chunk: the steps it already put into the queue
    are counted (``env_steps`` = the queue's ``num_steps_added``), so that the checkpoint saved
    on the way out pairs with a queue that holds exactly the steps its counters say. The
    chunk's unfinished episodes are not logged (as at any chunk boundary, the resumed run
    starts new ones)."""
    stored = run.queue.num_steps_added
    extra = stored - run.counters.env_steps
    if extra > 0:
        run.counters.env_steps = stored
        run.timings["collect"] += seconds
        log.warning(
            "interrupted during a collect chunk: counting the %d env steps it stored", extra
        )


def chunk_plan(run: Run) -> tuple[PolicySpec, int]:
    """The next collect chunk: its policy and its number of policy calls (``collect_chunk``,
    fewer at the end of the budget)."""
    sched, counters = run.sched, run.counters
    spec = _collect_spec(run)
    remaining = math.ceil((sched.env_steps - counters.env_steps) / sched.num_envs)
    return spec, min(sched.collect_chunk, remaining)


def record_chunk(run: Run, spec: PolicySpec, calls: int, result: Any, seconds: float) -> None:
    """Counts a finished collect chunk (``calls`` policy calls of every env, ``seconds`` of
    collection) into the counters and logs its episodes, its action counts and the episodes
    it lost."""
    sched, counters = run.sched, run.counters
    counters.collect_calls += 1
    counters.env_steps += calls * sched.num_envs
    run.timings["collect"] += seconds
    if result.action_counts is not None:
        source = "warmup" if spec.kind == "random" else "agent"
        log_collect_actions(run, result.action_counts, source)
    if result.dropped_episodes:
        counters.dropped_episodes += result.dropped_episodes
        log.warning(
            "%d episode(s) in flight were lost with their env or collector (%d so far)",
            result.dropped_episodes,
            counters.dropped_episodes,
        )
        run.logger.write(
            counters.env_steps,
            {"dropped_episodes": float(counters.dropped_episodes)},
            kind="collector",
        )
    for ep in result.episodes:
        counters.episodes += 1
        run.last_return = ep.episode_return
        record = {
            "return": ep.episode_return,
            "length": ep.length,
            "crashed": float(bool(ep.crashed)),
            "reward_paper": ep.reward_paper,
            "reward_env": ep.reward_env,
        }
        # The driving tasks' wreck fields, as the evaluation's: how much of the experience holds
        # an NPC wreck, and how often the ego hit one (the roundabout's main crash).
        for name, value in wreck_fields(ep.info, ep.crashed).items():
            if value is not None:
                record[name] = float(value)
        run.logger.write(counters.env_steps, record, kind="episode")
    if run.bar is not None:
        run.bar.update(calls * sched.num_envs)


def update_target(run: Run, env_steps: int | None = None, stored: int | None = None) -> int:
    """The number of updates the train ratio allows after the env steps so far (0 during the
    warm-up and while the queue holds less than one sequence).

    Args:
        env_steps: the env steps to count (default: the counters').
        stored: the steps the queue holds (default: its length now). The overlapped loop
            passes the length when its last chunk was counted: the queue already holds part of
            the chunk in flight, which the counters do not count yet.
    """
    sched = run.sched
    env_steps = run.counters.env_steps if env_steps is None else env_steps
    stored = len(run.queue) if stored is None else stored
    if env_steps < sched.warmup_steps or stored < run.agent.cfg.seq_len:
        return 0
    return int((env_steps - sched.warmup_steps) / run.steps_per_update)


def update_phase(run: Run) -> None:
    """Phase 3, training: train steps on prefetched replay batches up to :func:`update_target`,
    a checkpoint every ``checkpoint_every`` updates and an evaluation (a point of the learning
    curve) every ``eval_every``."""
    target = update_target(run)
    if target <= run.counters.updates:
        return
    t0 = time.perf_counter()
    with open_prefetcher(run) as prefetch:
        run.timings["sample"] += time.perf_counter() - t0
        while run.counters.updates < target:
            train_update(run, prefetch)
    show_progress(run)


def open_prefetcher(run: Run, visible: Any = None) -> Any:
    """A :class:`~hanoiworld_jax.replay.Prefetcher` of the run's replay batches ``[B, T]``.

    Args:
        visible: the prefetcher's ``visible`` (the overlapped loop's counted steps); None in
            the serial loop, where nothing writes to the queue while it trains.
    """
    from hanoiworld_jax.replay import Prefetcher

    return Prefetcher(
        run.queue,
        run.agent.cfg.batch_size,
        run.agent.cfg.seq_len,
        depth=2,
        terminal_fraction=run.sched.terminal_fraction,
        visible=visible,
    )


def train_update(
    run: Run,
    prefetch: Any,
    before_checkpoint: Any = None,
    before_eval: Any = None,
) -> None:
    """One train step on the next prefetched batch, then the checkpoint and the evaluation
    during training that its update count is due.

    Args:
        prefetch: the run's :func:`open_prefetcher`.
        before_checkpoint, before_eval: called (no arguments) before a checkpoint and before
            an evaluation during training: the overlapped loop joins its collect chunk there,
            so that the saved queue holds exactly the counted steps.
    """
    import jax

    counters, timings = run.counters, run.timings
    t1 = time.perf_counter()
    batch = run.obs.to_batch(prefetch.next())
    timings["sample"] += time.perf_counter() - t1
    t1 = time.perf_counter()
    key = jax.random.fold_in(run.key_train, counters.updates)
    run.state, metrics = run.train_step(run.state, batch, key)
    counters.updates += 1
    run.flush_metrics()
    run.pending = (counters.updates, metrics)
    timings["train"] += time.perf_counter() - t1
    if counters.updates % run.sched.checkpoint_every == 0:
        if before_checkpoint is not None:
            before_checkpoint()
        run.flush_metrics()
        run.save()
    if run.sched.eval_every and counters.updates % run.sched.eval_every == 0:
        if before_eval is not None:
            before_eval()
        run.flush_metrics()
        if run.curve_eval is not None:
            run.curve_eval.start(run)  # --async-eval: a snapshot, its episodes in a thread
        else:
            evaluate_during_training(run)
    elif run.curve_eval is not None:
        run.curve_eval.poll(run)  # the one in flight, if it has finished


def final_curve_point(run: Run) -> None:
    """The learning curve's last point at the final update, where ``eval_every`` does not
    divide it (quick: 250, 500, 750, then 875). Without it the curve and the checkpoint
    selection never see the state the run ends with (HanoiWorld on merge-fast had collision
    rate 0.40 at its last point, update 750 of 937, and 0.10 at the end). The same evaluation as
    every curve point (synchronous, or ``--async-eval``'s, joined when the run closes), so the
    final state can be the selected one. Skipped when the run already holds an ``eval`` record
    of this update (a finished run opened again with ``--resume``)."""
    from hanoiworld_jax.logging import read_metrics

    sched, updates = run.sched, run.counters.updates
    if not sched.eval_every or updates == 0 or updates % sched.eval_every == 0:
        return
    records = read_metrics(run.logger.path, kind="eval")
    if any(int(record.get("updates", -1)) == updates for record in records):
        return
    run.flush_metrics()
    if run.curve_eval is not None:
        run.curve_eval.start(run)
    else:
        evaluate_during_training(run)


def show_progress(run: Run) -> None:
    """The progress bar's updates, last return and env steps per second."""
    if run.bar is None:
        return
    timings = run.timings
    seconds = sum(timings.values())
    if "learner_wait" in timings:  # --overlap: collection ran beside the rest, in a thread
        seconds -= timings["collect"] + timings["collector_wait"]
    run.bar.set_postfix(
        updates=run.counters.updates,
        ret=f"{run.last_return:.2f}",
        sps=f"{run.counters.env_steps / max(seconds, 1e-9):.0f}",
    )


def evaluate_selected(run: Run) -> dict[str, Any] | None:
    """The final evaluation of the selected checkpoint (the best curve point), on the final
    evaluation's seeds, into ``eval_selected/``; None when the run made no evaluation during
    training or the selected checkpoint is the final one (``eval/`` is its evaluation).
    The summary gains ``selected_update`` and ``selected_env_steps``."""
    if not run.sched.eval_every:
        return None
    selection = CurveSelection(run.run_dir, read_only=True)
    try:
        if selection.update is None or selection.update == run.counters.updates:
            return None
        state, point = selection.restore(run.state)
    finally:
        selection.close()
    t0 = time.perf_counter()
    summary = evaluate_agent(
        run.cfg,
        run.agent,
        run.act_fn,
        state.params,
        run.obs,
        run.key_eval,
        out=run.run_dir / SELECTED_EVAL_DIR,
        video_episodes=0,
        collection=run.collector,
        params_version=int(point["updates"]),
        workers=run.sched.eval_workers,
    )
    run.timings["eval"] = run.timings.get("eval", 0.0) + time.perf_counter() - t0
    summary["selected_update"] = int(point["updates"])
    summary["selected_env_steps"] = point.get("env_steps")
    from hanoiworld_jax.logging import write_json_atomic

    write_json_atomic(run.run_dir / SELECTED_EVAL_DIR / "summary.json", summary)
    return summary


def _storage_failure(run: Run, err: OSError) -> RunWriteError | None:
    """A write error outside the saves (metrics, TensorBoard, report) as a clean stop."""
    if err.errno not in STORAGE_ERRNOS:
        return None
    where = err.filename or run.run_dir
    return RunWriteError(run._write_failed(f"to {where}", err, saving=False))


def train(
    cfg: TrainConfig,
    *,
    world_model_losses: Mapping[str, Any] | None = None,
    actor_critic_losses: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Runs the whole pipeline; returns the evaluation summary (also in the run directory).

    Args:
        cfg: the run's config.
        world_model_losses: user world-model loss terms ``{name: LossTerm(fn, scale)}`` for the
            RSSM agents (README, "Extending the losses"); logged as ``loss/<name>``. A resumed
            run must be given the same terms (they are not saved with it).
        actor_critic_losses: user actor-critic loss terms, likewise.

    Raises:
        RunLockedError: another live process trains in the run directory.
        CheckpointError, ReplayFileError: ``--resume`` found nothing it can continue from.
        RunWriteError: a checkpoint, queue or log write failed; the last good checkpoint and
            its queue file stay readable.
        NonFiniteLossError: a loss became NaN or infinite.
    """
    losses = {
        "world_model_losses": world_model_losses,
        "actor_critic_losses": actor_critic_losses,
    }
    # SIGTERM (`kill PID`, a scheduler's preemption) saves first, as Ctrl-C does.
    with terminate_as_interrupt():
        run = open_run(cfg, losses)
        try:
            return _train_opened(run)
        finally:
            if run.lock is not None:
                run.lock.release()


def _train_opened(run: Run) -> dict[str, Any]:
    from hanoiworld_jax.logging import write_json_atomic
    from hanoiworld_jax.training.report import write_run_report

    cfg = run.cfg
    interrupted = False
    try:
        try:
            if cfg.overlap:
                from hanoiworld_jax.training.overlap import train_overlapped

                train_overlapped(run)
            else:
                while not run.done:
                    collect_phase(run)
                    update_phase(run)
            run.flush_metrics()
            run.save()
            final_curve_point(run)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: saving a checkpoint before exiting")
            run.flush_metrics()
            run.save()
            if run.curve_eval is not None and run.curve_eval.in_flight is not None:
                _say(
                    "interrupted: finishing the evaluation during training of update "
                    f"{run.curve_eval.in_flight} in flight before exiting; Ctrl-C again to "
                    "drop it"
                )
    except BaseException as err:
        run.close(quiet=True)
        failure = _storage_failure(run, err) if isinstance(err, OSError) else None
        if failure is not None:
            raise failure from err
        raise
    run.close(collector=interrupted)
    if interrupted:
        raise KeyboardInterrupt

    try:
        try:
            reward_calibration(run)
        except Exception as err:  # a diagnostic must never cost the run its evaluation
            log.warning("could not compute the reward calibration: %s", err)
        summary = evaluate_agent(
            cfg,
            run.agent,
            run.act_fn,
            run.state.params,
            run.obs,
            run.key_eval,
            out=run.run_dir / "eval",
            collection=run.collector,
            params_version=run.counters.updates,
            workers=run.sched.eval_workers,
        )
        selected = evaluate_selected(run)
        write_json_atomic(
            run.run_dir / "timings.json", {**run.timings, **dataclasses.asdict(run.counters)}
        )
        write_run_report(run.run_dir, summary, selected)
    except OSError as err:
        failure = _storage_failure(run, err)
        if failure is None:
            raise
        raise failure from err
    finally:
        run.collector.close()
    return summary
