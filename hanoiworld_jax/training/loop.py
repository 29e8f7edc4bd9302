"""The ``hanoiworld train`` loop (host), as named phases.

:func:`train` reads like the pipeline in :mod:`hanoiworld_jax.training`:

1. :func:`open_run`: the run directory, the observation (encoder bundle), the agent, its train
   state (fresh or restored with the transition queue for ``--resume``), the collector.
2. and 3. :func:`collect_phase` then :func:`update_phase`, alternating until the env-step
   budget is spent: collection with the random warm-up policy, then with the agent's exploring
   policy; training up to the number of updates the train ratio allows so far, with a
   checkpoint every ``checkpoint_every`` updates. :meth:`Run.save` at the end (and on Ctrl-C).
4. :func:`evaluate_agent` on held-out seeds and the run report.

A :class:`Run` holds what the phases share (the mutable state of one run); each phase is a
function of it, so a new phase (evaluation during training, another collector backend) is one
more function, not another branch inside one long loop.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.training.agent import build_agent
from hanoiworld_jax.training.config import NonFiniteLossError, RunPreset, TrainConfig
from hanoiworld_jax.training.observation import Observation, setup_observation
from hanoiworld_jax.training.policies import AgentPolicy, RandomPolicy
from hanoiworld_jax.training.run_eval import evaluate_agent

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Counters:
    """Host-side progress saved with every checkpoint."""

    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    collect_calls: int = 0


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
    collector: Any
    checkpointer: Any
    logger: Any
    bar: Any = None
    timings: dict[str, float] = dataclasses.field(
        default_factory=lambda: {"collect": 0.0, "train": 0.0, "sample": 0.0, "checkpoint": 0.0}
    )
    last_return: float = float("nan")
    pending: tuple[int, Any] | None = None
    """The last update's metrics, fetched one update late (the host never waits on a step)."""
    agent_policy: AgentPolicy | None = None

    @property
    def steps_per_update(self) -> float:
        """Env steps per update: ``B * T / train_ratio``."""
        return self.agent.cfg.batch_size * self.agent.cfg.seq_len / self.sched.train_ratio

    @property
    def done(self) -> bool:
        return self.counters.env_steps >= self.sched.env_steps

    def save(self) -> None:
        """Checkpoint the train state and the transition queue (skipped if this update is
        already on disk, e.g. the final save after a periodic one)."""
        if self.checkpointer.latest_step() == self.counters.updates:
            return
        t0 = time.perf_counter()
        # The queue first: a kill between the two leaves a queue newer than the checkpoint
        # (extra data), never a checkpoint whose counters promise data the queue lacks.
        self.queue.save(self.queue_path)
        self.checkpointer.save(
            self.counters.updates,
            self.state,
            {"counters": dataclasses.asdict(self.counters)},
            force=True,
        )
        # Synchronous: the next train step donates (frees) the state buffers being saved.
        self.checkpointer.wait_until_finished()
        self.timings["checkpoint"] += time.perf_counter() - t0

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

    def close(self) -> None:
        """Closes the progress bar, collector, checkpointer and logger (timings logged)."""
        if self.bar is not None:
            self.bar.close()
        self.collector.close()
        self.checkpointer.close()
        self.logger.write(
            self.counters.updates,
            {f"seconds/{k}": v for k, v in self.timings.items()},
            kind="timing",
        )
        self.logger.close()


def _first_nonfinite(metrics: dict[str, float]) -> str:
    bad = [name for name, value in metrics.items() if not math.isfinite(value)]
    return ", ".join(bad) if bad else "(a gradient or statistic; no logged loss is non-finite)"


def _prepare_run_dir(cfg: TrainConfig) -> Path:
    """The run directory, refusing to overwrite a run unless ``--resume``."""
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
    return run_dir


def open_run(cfg: TrainConfig) -> Run:
    """Phase 1: run directory, observation (encoder bundle), agent, train state, queue, collector.

    A fresh run initialises the train state from ``PRNGKey(seed)``; ``--resume`` restores it and
    the transition queue from the last checkpoint (the episode in flight at the kill is cut).
    """
    import jax

    from hanoiworld_jax.agents.registry import agent_module
    from hanoiworld_jax.checkpoint import Checkpointer
    from hanoiworld_jax.envs import make_env
    from hanoiworld_jax.envs.collector import Collector
    from hanoiworld_jax.logging import MetricsLogger, config_to_dict, run_meta, write_json_atomic
    from hanoiworld_jax.replay import TransitionQueue

    sched = cfg.schedule
    run_dir = _prepare_run_dir(cfg)
    obs = setup_observation(cfg)
    agent = build_agent(cfg, obs)
    api = agent_module(agent)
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
    state = api.init_state(agent, key_init)
    train_step = api.make_train_step(agent)
    act_fn = api.make_act_fn(agent)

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
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=sched.env_steps,
            initial=counters.env_steps,
            unit="step",
            desc=f"{cfg.agent}/{cfg.task}",
        )
    return Run(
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
    )


def _collect_policy(run: Run) -> Any:
    """The random warm-up policy until ``warmup_steps``, then the agent's exploring policy
    acting with the current parameters."""
    import jax

    cfg, sched, counters = run.cfg, run.sched, run.counters
    if counters.env_steps < sched.warmup_steps:
        return RandomPolicy(cfg.action, sched.num_envs, cfg.seed * 7919 + counters.collect_calls)
    if run.agent_policy is None:
        run.agent_policy = AgentPolicy(
            run.agent,
            run.act_fn,
            run.state.params,
            sched.num_envs,
            jax.random.fold_in(run.key_act, counters.updates),
            explore=True,
            convert=run.obs.policy_obs,
        )
    # The train step donates the state: always act with the current params.
    run.agent_policy.params = run.state.params
    return run.agent_policy


def collect_phase(run: Run) -> None:
    """Phases 2 and 3, collection: ``collect_chunk`` policy calls (fewer at the end of the
    budget) into the queue; finished episodes are logged."""
    sched, counters = run.sched, run.counters
    t0 = time.perf_counter()
    policy = _collect_policy(run)
    remaining = math.ceil((sched.env_steps - counters.env_steps) / sched.num_envs)
    calls = min(sched.collect_chunk, remaining)
    episodes = run.collector.collect(policy, calls)
    counters.collect_calls += 1
    counters.env_steps += calls * sched.num_envs
    run.timings["collect"] += time.perf_counter() - t0
    for ep in episodes:
        counters.episodes += 1
        run.last_return = ep.episode_return
        run.logger.write(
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
    if run.bar is not None:
        run.bar.update(calls * sched.num_envs)


def update_target(run: Run) -> int:
    """The number of updates the train ratio allows after the env steps so far (0 during the
    warm-up and while the queue holds less than one sequence)."""
    sched, counters = run.sched, run.counters
    if counters.env_steps < sched.warmup_steps or len(run.queue) < run.agent.cfg.seq_len:
        return 0
    return int((counters.env_steps - sched.warmup_steps) / run.steps_per_update)


def update_phase(run: Run) -> None:
    """Phase 3, training: train steps on prefetched replay batches up to :func:`update_target`,
    a checkpoint every ``checkpoint_every`` updates."""
    import jax

    from hanoiworld_jax.replay import Prefetcher

    target = update_target(run)
    if target <= run.counters.updates:
        return
    counters, timings = run.counters, run.timings
    batch_size, seq_len = run.agent.cfg.batch_size, run.agent.cfg.seq_len
    t0 = time.perf_counter()
    with Prefetcher(run.queue, batch_size, seq_len, depth=2) as prefetch:
        timings["sample"] += time.perf_counter() - t0
        while counters.updates < target:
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
                run.flush_metrics()
                run.save()
    if run.bar is not None:
        run.bar.set_postfix(
            updates=counters.updates,
            ret=f"{run.last_return:.2f}",
            sps=f"{counters.env_steps / max(sum(timings.values()), 1e-9):.0f}",
        )


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Runs the whole pipeline; returns the evaluation summary (also in the run directory)."""
    from hanoiworld_jax.logging import write_json_atomic
    from hanoiworld_jax.training.report import write_run_report

    run = open_run(cfg)
    interrupted = False
    try:
        while not run.done:
            collect_phase(run)
            update_phase(run)
        run.flush_metrics()
        run.save()
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: saving a checkpoint before exiting")
        run.flush_metrics()
        run.save()
    finally:
        run.close()
    if interrupted:
        raise KeyboardInterrupt

    summary = evaluate_agent(
        cfg,
        run.agent,
        run.act_fn,
        run.state.params,
        run.obs,
        run.key_eval,
        out=run.run_dir / "eval",
    )
    write_json_atomic(
        run.run_dir / "timings.json", {**run.timings, **dataclasses.asdict(run.counters)}
    )
    write_run_report(run.run_dir, summary)
    return summary
