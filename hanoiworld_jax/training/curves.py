"""Learning curves and diagnostics of a run (host): what a researcher debugging an agent reads.

- :func:`evaluate_during_training`: every ``eval_every`` updates (and at the final update,
  :func:`~hanoiworld_jax.training.loop.final_curve_point`), the greedy policy on
  ``curve_episodes`` fixed held-out seeds (``curve_seed``, the same every time, so points
  differ by the policy only); one ``kind: "eval"`` record in ``metrics.jsonl`` (and
  TensorBoard ``eval/*``) with the mean returns, collision rate, speed, the fraction of each
  action and the run's cumulative seconds per phase so far (``seconds/collect``,
  ``seconds/train``, ``seconds/sample``, ``seconds/checkpoint``, ``seconds/eval``, this
  evaluation included; the record's ``time`` is the wall clock), and ``learning_curve.png``
  redrawn at once (watch it while the run trains).
- :class:`AsyncCurveEvaluation` (``--async-eval``, opt-in): the same curve points off the
  learner's critical path. At the curve point the learner copies the whole train state
  (:func:`copy_state`: the train step donates its buffers) with the update, env step, key and
  the ``seconds/<phase>`` so far, and a background thread runs the episodes on that copy, on
  an env of its own in a spawned worker process (made once, closed with the run; never the
  run's collector, which the learner or the ``--overlap`` collector thread steps, and pygame
  does not render in two threads). The learner trains on; after each update it collects a
  finished evaluation: the ``eval`` record at the snapshot's update and env step (its
  ``seconds/*`` the snapshot's, so ``seconds/eval`` does not hold this evaluation yet, and
  its ``time`` is when it was written: ``snapshot_time`` is the snapshot's), with ``async``
  (1), ``eval_seconds`` (its episodes' seconds in the background) and ``eval_wait_s`` (what
  the learner waited for it); then the selection offer of the snapshot's state and the
  figure, all in the learner's thread. The same policy on the same parameters and seeds as
  the synchronous evaluation, so the same episodes. One evaluation in flight at most: at the
  next curve point the learner waits for the previous one (logged; ``timings["eval_wait"]``,
  and ``timings["eval"]`` holds the learner's own share: the copy, the record, the selection
  save, the figure). It is joined when the run closes (the end of training, before the final
  and the selected checkpoint's evaluations; an error; Ctrl-C, a second one drops it), but
  not before a checkpoint. An evaluation that raises is logged and dropped; the run goes on.
  One still running when the process is killed is lost (no record, no offer); the
  checkpoints are not affected, so ``--resume`` loses no completed update, and it evaluates
  the point again when it resumes from a checkpoint before it.
- :class:`ActionCounter`: counts the actions the collection policy takes (warm-up and
  exploring), one ``kind: "actions"`` record per collect phase: the stacked histogram of
  actions over training (``actions.png``).
- :func:`reward_calibration`: at the end of training, the reward head's mean and the continue
  probability at the posterior state of the newest replayed steps against the observed rewards
  and terminations (``reward_calibration.npz`` and ``.png``; RSSM agents).

Figures: :func:`plot_learning_curve`, :func:`plot_actions`, :func:`plot_reward_calibration`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from hanoiworld_jax.envs.worker_env import WorkerEnv

log = logging.getLogger(__name__)

CURVE_DIR = "curve"
"""Run-directory folder of the evaluations during training: ``curve/update_<n>/``."""
CALIBRATION_STEPS = 2048
"""Newest replayed steps per stream the reward calibration reads."""


class ActionCounter:
    """Wraps a collection policy ``(obs [N, ...], is_first [N]) -> actions [N]`` and counts
    the discrete actions it returns (nothing for continuous actions)."""

    def __init__(self, policy: Any, num_actions: int) -> None:
        self.policy = policy
        self.counts = np.zeros(num_actions, np.int64)

    def __call__(self, obs: np.ndarray, is_first: np.ndarray) -> np.ndarray:
        return self._count(self.policy(obs, is_first))

    @property
    def encodes(self) -> bool:
        """Whether the wrapped policy runs the frozen encoder itself (``encode_and_act``)."""
        return bool(getattr(self.policy, "encodes", False))

    def encode_and_act(self, frames: np.ndarray, is_first: np.ndarray) -> tuple[Any, Any]:
        """The wrapped policy's ``encode_and_act``, its actions counted."""
        actions, embed = self.policy.encode_and_act(frames, is_first)
        return self._count(actions), embed

    def _count(self, actions: Any) -> Any:
        if np.issubdtype(np.asarray(actions).dtype, np.integer):
            self.counts += np.bincount(np.asarray(actions).ravel(), minlength=self.counts.size)[
                : self.counts.size
            ]
        return actions


def evaluate_during_training(run: Any) -> dict[str, Any]:
    """One point of the learning curve: the greedy policy on the fixed held-out seeds.

    Writes ``curve/update_<n>/`` (episodes.jsonl, summary.json; no video), one ``eval`` record
    at the current env step, and redraws ``learning_curve.png``.

    Returns:
        The evaluation summary.
    """
    import jax

    cfg, sched, counters = run.cfg, run.sched, run.counters
    t0 = time.perf_counter()
    summary = _curve_episodes(
        cfg,
        run.agent,
        run.act_fn,
        run.state.params,
        run.obs,
        jax.random.fold_in(run.key_eval, counters.updates),
        out=run.run_dir / CURVE_DIR / f"update_{counters.updates:07d}",
        episodes=sched.curve_episodes,
        collection=run.collector,
        version=counters.updates,
    )
    record = _curve_record(counters.updates, summary)
    # The run's cumulative seconds per phase at this point (timings.json's keys, this
    # evaluation included): with the record's wall-clock "time", where the time went by then.
    record.update({f"seconds/{k}": v for k, v in run.timings.items()})
    record["seconds/eval"] = run.timings.get("eval", 0.0) + time.perf_counter() - t0
    # Saved before the next train step donates the state's buffers.
    _write_and_offer(run, record, counters.env_steps, run.state)
    seconds = time.perf_counter() - t0
    run.timings["eval"] = run.timings.get("eval", 0.0) + seconds
    _redraw(run)
    log.info(
        "update %d, env step %d: held-out return %.2f (%.1f s)",
        counters.updates,
        counters.env_steps,
        record.get("reward", float("nan")),
        seconds,
    )
    return summary


def _curve_episodes(
    cfg: Any,
    agent: Any,
    act_fn: Any,
    params: Any,
    obs: Any,
    key: Any,
    *,
    out: Path,
    episodes: int,
    collection: Any,
    version: int,
    env_factory: Any = None,
) -> dict[str, Any]:
    """The curve point's episodes on the curve seeds (``curve/update_<n>/``): their summary
    (with ``action_fractions``, from the episodes' own action counts). Reads nothing of the
    run but what it is given, so it may run in a thread beside the learner."""
    from hanoiworld_jax.training.run_eval import evaluate_agent

    return evaluate_agent(
        cfg,
        agent,
        act_fn,
        params,
        obs,
        key,
        out=out,
        episodes=episodes,
        seed=cfg.curve_seed,
        video_episodes=0,
        collection=collection,
        params_version=version,
        env_factory=env_factory,
    )


def _curve_record(updates: int, summary: dict[str, Any]) -> dict[str, Any]:
    """The ``eval`` record of a curve point, without its ``seconds/<phase>`` fields: the
    summary's means and ``action/<name>``, the share of each action among the greedy
    policy's decisions (discrete actions; counted per episode by ``run_episode``)."""
    record: dict[str, Any] = {"updates": updates, "episodes": summary["episodes"]}
    for key in ("reward", "reward_paper", "reward_env", "collision_rate", "mean_speed", "length"):
        stat = summary.get(key)
        if isinstance(stat, dict):
            record[key] = stat["mean"]
    fractions = summary.get("action_fractions")
    if fractions:
        record.update({f"action/{name}": share for name, share in fractions.items()})
    return record


def _write_and_offer(run: Any, record: dict[str, Any], env_steps: int, state: Any) -> None:
    """Writes the ``eval`` record at ``env_steps`` and offers ``state`` (the train state the
    curve point evaluated) to the run's checkpoint selection."""
    run.logger.write(env_steps, record, kind="eval")
    if getattr(run, "selection", None) is not None:
        run.selection.offer(state, {**record, "env_steps": env_steps})


def _redraw(run: Any) -> None:
    try:
        plot_learning_curve(run.run_dir)
    except Exception as err:  # a figure must never stop a run
        log.warning("could not draw the learning curve: %s", err)


# ---- asynchronous evaluation during training (--async-eval) ----------------------------------


def copy_state(state: Any) -> Any:
    """A copy of a train state in device buffers of its own, complete when this returns (the
    next train step donates the state's buffers). One jitted call for all its arrays; other
    leaves are kept as they are."""
    import jax

    leaves, treedef = jax.tree.flatten(state)
    index = [i for i, leaf in enumerate(leaves) if isinstance(leaf, jax.Array)]
    copies = _copy_arrays()([leaves[i] for i in index])
    for i, leaf in zip(index, copies, strict=True):
        leaves[i] = leaf
    return jax.block_until_ready(jax.tree.unflatten(treedef, leaves))


@functools.cache
def _copy_arrays() -> Any:
    import jax
    import jax.numpy as jnp

    return jax.jit(lambda arrays: [jnp.copy(a) for a in arrays])


@dataclasses.dataclass
class CurveSnapshot:
    """What an asynchronous curve point evaluates and records, taken on the learner thread
    at the curve point."""

    updates: int
    env_steps: int
    state: Any
    """A copy of the whole train state (:func:`copy_state`): evaluated, then offered to the
    checkpoint selection."""
    key: Any
    """The evaluation policy's key, ``fold_in(key_eval, updates)`` (the synchronous one's)."""
    timings: dict[str, float]
    """The run's cumulative seconds per phase at the snapshot (the record's ``seconds/*``)."""
    wall_time: float
    """``time.time()`` at the snapshot (the record's ``snapshot_time``)."""


@dataclasses.dataclass
class _Job:
    snapshot: CurveSnapshot
    thread: threading.Thread | None = None
    summary: dict[str, Any] | None = None
    error: BaseException | None = None
    traceback: str = ""
    seconds: float = 0.0
    """The evaluation's own wall seconds, in its thread."""
    waited: float = 0.0
    """Seconds the learner waited for it."""


class AsyncCurveEvaluation:
    """``--async-eval``: each curve point's episodes run in a background thread on a snapshot
    of the train state while the learner trains (the module docstring's rules).

    The thread only runs the episodes (:func:`_curve_episodes`, on an env of its own in a
    worker process: never the run's collector); the learner thread, after each train update
    (:meth:`poll`), at the next curve point (:meth:`start`) and at the run's close
    (:meth:`close`), collects a finished one: it writes its ``eval`` record, offers the
    snapshot's state to the checkpoint selection and redraws the learning curve, so all the
    run's state changes on one thread.

    Args:
        run: the opened run (``timings["eval_wait"]`` is added to its timings).
    """

    def __init__(self, run: Any) -> None:
        self._job: _Job | None = None
        self._env: WorkerEnv | None = None
        self._env_args: tuple[Any, ...] | None = None
        self._obs = run.obs
        self._action_repeat = run.cfg.action_repeat
        run.timings.setdefault("eval_wait", 0.0)

    @property
    def in_flight(self) -> int | None:
        """The update of the evaluation not yet collected (running or finished), or None."""
        return None if self._job is None else self._job.snapshot.updates

    def start(self, run: Any) -> None:
        """The curve point of the run's current update: waits for (and collects) the one in
        flight if there is one, snapshots the state and starts its episodes in a thread."""
        import jax

        counters = run.counters
        if self._job is not None:
            self._wait(
                run,
                f"update {counters.updates}: the evaluation of update "
                f"{self._job.snapshot.updates} still runs; the learner waits for it (one "
                "evaluation at a time: an --eval-every longer than an evaluation avoids this)",
            )
        t0 = time.perf_counter()
        snapshot = CurveSnapshot(
            updates=counters.updates,
            env_steps=counters.env_steps,
            state=None,
            key=jax.random.fold_in(run.key_eval, counters.updates),
            timings=dict(run.timings),
            wall_time=time.time(),
        )
        snapshot.state = copy_state(run.state)
        job = _Job(snapshot)
        work = functools.partial(
            self._work,
            job,
            run.cfg,
            run.agent,
            run.act_fn,
            run.obs,
            run.run_dir / CURVE_DIR / f"update_{counters.updates:07d}",
            run.sched.curve_episodes,
        )
        job.thread = threading.Thread(target=work, name="curve-eval", daemon=True)
        job.thread.start()
        self._job = job
        run.timings["eval"] = run.timings.get("eval", 0.0) + time.perf_counter() - t0

    def _work(
        self,
        job: _Job,
        cfg: Any,
        agent: Any,
        act_fn: Any,
        obs: Any,
        out: Path,
        episodes: int,
    ) -> None:
        """The thread: the episodes only (nothing of the run is written or changed here)."""
        t0 = time.perf_counter()
        snapshot = job.snapshot
        try:
            job.summary = _curve_episodes(
                cfg,
                agent,
                act_fn,
                snapshot.state.params,
                obs,
                snapshot.key,
                out=out,
                episodes=episodes,
                collection=None,
                version=snapshot.updates,
                env_factory=self._env_factory,
            )
        except BaseException as err:  # noqa: BLE001 - handed to the learner, logged there
            job.error = err
            job.traceback = traceback.format_exc()
        finally:
            job.seconds = time.perf_counter() - t0

    def _env_factory(self, task: str, *, reward: str, action: str, render: bool) -> WorkerEnv:
        """The evaluation env, as ``make_task_env`` is called: made once in a worker process
        (the first evaluation pays its start) and kept for the next ones."""
        args = (task, reward, action, render)
        if self._env is not None and self._env_args != args:
            self._close_env()
        if self._env is None:
            from hanoiworld_jax.envs import make_task_env
            from hanoiworld_jax.training.run_eval import eval_env_factory

            base = eval_env_factory(self._obs, self._action_repeat)[0] or make_task_env
            self._env = WorkerEnv(
                functools.partial(base, task, reward=reward, action=action, render=render)
            )
            self._env_args = args
        return self._env

    def poll(self, run: Any) -> None:
        """Collects the evaluation in flight if it has finished (never waits)."""
        job = self._job
        if job is not None and job.thread is not None and not job.thread.is_alive():
            self._collect(run)

    def join(self, run: Any) -> None:
        """Waits for the evaluation in flight and collects it; a Ctrl-C while waiting drops
        it (logged)."""
        if self._job is None:
            return
        try:
            self._wait(
                run,
                f"waiting for the evaluation during training of update "
                f"{self._job.snapshot.updates} in flight before closing the run",
            )
        except KeyboardInterrupt:
            log.warning(
                "interrupted: the evaluation during training of update %d in flight is "
                "dropped (no eval record, no selection offer)",
                self._job.snapshot.updates,
            )
            self._job = None
            self._close_env()  # its thread fails on the closed env, and ends

    def close(self, run: Any) -> None:
        """At the run's close: :meth:`join`, then ends the evaluation env's worker."""
        try:
            self.join(run)
        finally:
            self._close_env()

    def _wait(self, run: Any, message: str) -> None:
        job = self._job
        assert job is not None and job.thread is not None
        if job.thread.is_alive():
            log.info(message)
            t0 = time.perf_counter()
            try:
                while job.thread.is_alive():
                    job.thread.join(timeout=0.1)  # a timeout, so that Ctrl-C interrupts
            finally:
                waited = time.perf_counter() - t0
                job.waited += waited
                run.timings["eval_wait"] = run.timings.get("eval_wait", 0.0) + waited
        self._collect(run)

    def _collect(self, run: Any) -> None:
        """The finished evaluation's record, selection offer and figure (learner thread)."""
        job, self._job = self._job, None
        assert job is not None
        snapshot = job.snapshot
        if job.error is not None:
            log.error(
                "the evaluation during training of update %d failed and is dropped (no eval "
                "record, no selection offer; the run goes on): %r\n%s",
                snapshot.updates,
                job.error,
                job.traceback,
            )
            self._close_env()  # the next evaluation starts a fresh env
            return
        t0 = time.perf_counter()
        assert job.summary is not None
        record = _curve_record(snapshot.updates, job.summary)
        # The seconds per phase as they were at the snapshot, its update and env step: the
        # point is the state's, not the moment its evaluation finished.
        record.update({f"seconds/{k}": v for k, v in snapshot.timings.items()})
        record.update(
            {
                "async": True,
                "eval_seconds": job.seconds,
                "eval_wait_s": job.waited,
                "snapshot_time": snapshot.wall_time,
            }
        )
        _write_and_offer(run, record, snapshot.env_steps, snapshot.state)
        _redraw(run)
        run.timings["eval"] = run.timings.get("eval", 0.0) + time.perf_counter() - t0
        log.info(
            "update %d, env step %d: held-out return %.2f (%.1f s in the background, the "
            "learner waited %.1f s; collected at update %d)",
            snapshot.updates,
            snapshot.env_steps,
            record.get("reward", float("nan")),
            job.seconds,
            job.waited,
            run.counters.updates,
        )

    def _close_env(self) -> None:
        env, self._env, self._env_args = self._env, None, None
        if env is not None:
            try:
                env.shutdown()
            except Exception as err:  # noqa: BLE001 - a broken worker may fail to close
                log.debug("while closing the evaluation env: %s", err)


def log_collect_actions(run: Any, counts: np.ndarray, source: str) -> None:
    """One ``actions`` record: the counts [A] the collection policy took in one collect phase
    (``source``: "warmup" or "agent")."""
    counts = np.asarray(counts)
    if not run.agent.action_spec.discrete or counts.sum() == 0:
        return
    from hanoiworld_jax.envs import action_names

    names = action_names(counts.size, run.cfg.task)
    record = {f"count/{n}": float(c) for n, c in zip(names, counts, strict=True)}
    record["warmup"] = float(source == "warmup")
    run.logger.write(run.counters.env_steps, record, kind="actions")


def reward_calibration(run: Any) -> Path | None:
    """The reward head's prediction on the newest replayed steps against the observed reward.

    Reads up to :data:`CALIBRATION_STEPS` newest steps of each stream of the queue (no
    sampling: the queue's RNG is left alone), runs the world model's posterior over them and
    writes ``reward_calibration.npz`` (``predicted``, ``observed``, ``cont``, ``is_terminal``;
    the one-step prior prediction error of o_t under the replayed and another action,
    ``pred_replayed``, ``pred_other``, on the steps marked ``pred_valid``) and
    ``reward_calibration.png``. None for agents without a reward predictor (VQ-VAE).
    """
    import jax

    from hanoiworld_jax.agents.diagnostics import make_reward_predictor

    predict = make_reward_predictor(run.agent)
    if predict is None or len(run.queue) == 0:
        return None
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("pred", "obs", "cont", "term", "pred_replayed", "pred_other", "pred_valid")
    }
    for stream in range(run.queue.num_streams):
        steps = run.queue.read_stream(stream)
        n = min(len(steps["reward"]), CALIBRATION_STEPS)
        if n == 0:
            continue
        window = {k: v[-n:][None] for k, v in steps.items()}
        window["is_first"] = window["is_first"].copy()
        window["is_first"][0, 0] = True  # the window may start mid-episode
        batch = run.obs.to_batch(window)
        out = jax.device_get(predict(run.state.params, batch, jax.random.fold_in(run.key_eval, 7)))
        parts["pred"].append(np.asarray(out["reward"][0], np.float32))
        parts["cont"].append(np.asarray(out["cont"][0], np.float32))
        parts["obs"].append(np.asarray(steps["reward"][-n:], np.float32))
        parts["term"].append(np.asarray(steps["is_terminal"][-n:], bool))
        for name in ("pred_replayed", "pred_other"):
            parts[name].append(np.asarray(out[name][0], np.float32))
        parts["pred_valid"].append(np.asarray(out["valid"][0], bool))
    if not parts["pred"]:
        return None
    data = {
        "predicted": np.concatenate(parts["pred"]),
        "observed": np.concatenate(parts["obs"]),
        "cont": np.concatenate(parts["cont"]),
        "is_terminal": np.concatenate(parts["term"]),
        **{k: np.concatenate(parts[k]) for k in ("pred_replayed", "pred_other", "pred_valid")},
    }
    path = run.run_dir / "reward_calibration.npz"
    tmp = path.with_name(".reward_calibration.tmp.npz")
    np.savez(tmp, **data)
    tmp.replace(path)
    plot_reward_calibration(data, run.run_dir / "reward_calibration.png", task=run.cfg.task)
    return path


def calibration_summary(data: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean absolute error and correlation of predicted vs observed reward, the mean
    predicted continue probability on terminal and non-terminal steps, and (where the data
    has them) the mean one-step prediction error of o_t under the replayed action and under
    another one (``action_gain``: the second over the first; 1 means the world model's
    prediction ignores the action)."""
    pred, obs, term, cont = (
        data["predicted"],
        data["observed"],
        data["is_terminal"].astype(bool),
        data["cont"],
    )
    out = {"steps": float(pred.size), "mae": float(np.mean(np.abs(pred - obs)))}
    out["corr"] = float(np.corrcoef(pred, obs)[0, 1]) if pred.size > 1 and obs.std() > 0 else 0.0
    out["terminal_steps"] = float(term.sum())
    out["cont_at_terminal"] = float(cont[term].mean()) if term.any() else float("nan")
    out["cont_elsewhere"] = float(cont[~term].mean()) if (~term).any() else float("nan")
    out["pred_at_terminal"] = float(pred[term].mean()) if term.any() else float("nan")
    out["obs_at_terminal"] = float(obs[term].mean()) if term.any() else float("nan")
    if "pred_valid" in data and np.any(data["pred_valid"]):
        valid = data["pred_valid"].astype(bool)
        out["pred_replayed"] = float(data["pred_replayed"][valid].mean())
        out["pred_other"] = float(data["pred_other"][valid].mean())
        out["action_gain"] = out["pred_other"] / max(out["pred_replayed"], 1e-12)
    return out


# ---- figures ---------------------------------------------------------------------------------


def _floors(task: str, reward_key: str) -> dict[str, tuple[float, float]]:
    """``{policy: (reward, collision_rate)}`` of the task's scripted floors (paper reward
    mode: the floors table is in it; env reward: its env column)."""
    from hanoiworld_jax.floors import task_floors

    field = "reward_env" if reward_key == "reward_env" else "reward_paper"
    return {
        name: (getattr(floor, field), floor.collision_rate)
        for name, floor in task_floors(task).items()
    }


def _final_evaluation(run_dir: Path, *, default_step: int) -> dict[str, Any] | None:
    """The run's final held-out evaluation (``eval/summary.json``) and the env step it was
    made at (``timings.json``'s, written with it; ``default_step`` without it); None before."""
    import json

    try:
        summary = json.loads((run_dir / "eval" / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    try:
        step = int(json.loads((run_dir / "timings.json").read_text())["env_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        step = default_step
    return {"summary": summary, "step": step}


def _selected_evaluation(run_dir: Path) -> dict[str, Any] | None:
    """The selected checkpoint's final evaluation (``eval_selected/summary.json``) and the env
    step of its curve point; None without one."""
    import json

    from hanoiworld_jax.training.selection import SELECTED_EVAL_DIR

    try:
        summary = json.loads((run_dir / SELECTED_EVAL_DIR / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    step = summary.get("selected_env_steps")
    return None if step is None else {"summary": summary, "step": int(step)}


def plot_learning_curve(run_dir: str | Path) -> Path | None:
    """``learning_curve.png``: held-out greedy return (paper and env reward) and collision rate
    against env steps, with the task's scripted floors as horizontal lines and the learning
    bar where the task has one. None when the run has no ``eval`` records yet."""
    import json

    from hanoiworld_jax.floors import floor_bar
    from hanoiworld_jax.logging import read_metrics
    from hanoiworld_jax.report import _pyplot

    run_dir = Path(run_dir)
    records = read_metrics(run_dir / "metrics.jsonl", kind="eval")
    if not records:
        return None
    try:
        task = json.loads((run_dir / "config.json").read_text())["train"]["task"]
    except (OSError, ValueError, KeyError):
        task = ""
    plt = _pyplot()
    has_cr = any(r.get("collision_rate") is not None for r in records)
    panels = ["reward_paper", "reward_env"] if records[0].get("reward_paper") is not None else []
    panels = panels or ["reward"]
    if has_cr:
        panels.append("collision_rate")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    xs = [r["step"] for r in records]
    bar = floor_bar(task)
    final = _final_evaluation(run_dir, default_step=xs[-1])
    selected = _selected_evaluation(run_dir)
    for ax, key in zip(axes.flat, panels, strict=True):
        ys = [r.get(key) for r in records]
        ax.plot(xs, ys, "o-", lw=1.6, color="C0", label="agent (greedy)")
        if final is not None and final["summary"].get(key) is not None:
            stat, n = final["summary"][key], final["summary"]["episodes"]
            ax.errorbar(
                final["step"], stat["mean"], yerr=stat["std"] / max(n, 1) ** 0.5, fmt="*",
                ms=11, color="C0", mec="k", capsize=3, label=f"final ({n} episodes, ± s.e.)",
            )  # fmt: skip
        if selected is not None and selected["summary"].get(key) is not None:
            stat, n = selected["summary"][key], selected["summary"]["episodes"]
            ax.errorbar(
                selected["step"], stat["mean"], yerr=stat["std"] / max(n, 1) ** 0.5, fmt="D",
                ms=8, color="C3", mec="k", capsize=3,
                label=f"selected, update {selected['summary']['selected_update']} ({n} ep.)",
            )  # fmt: skip
        floors = _floors(task, key)
        for i, (name, (reward, cr)) in enumerate(sorted(floors.items())):
            value = cr if key == "collision_rate" else reward
            ax.axhline(value, ls="--", lw=1, color=f"C{i + 1}", label=name)
        if bar is not None and key == "reward_paper":
            ax.axhline(bar.reward_paper, ls=":", lw=1.5, color="k", label="bar (0.95 best)")
        if bar is not None and key == "collision_rate":
            ax.axhline(bar.collision_rate, ls=":", lw=1.5, color="k", label="bar (0.05)")
        ax.set_title({"collision_rate": "collision rate"}.get(key, f"return ({key})"))
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    n = records[-1].get("updates")
    title = f"held-out greedy evaluation during training ({task}; last curve point: update "
    title += f"{int(n) if n is not None else '?'}"
    title += "; star: the final evaluation" if final is not None else ""
    title += "; diamond: the selected checkpoint's)" if selected is not None else ")"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    tmp = run_dir / ".learning_curve.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def plot_actions(run_dir: str | Path) -> Path | None:
    """``actions.png``: the fraction of each action against env steps, stacked, for the
    collection policy (the end of the random warm-up marked) and for the greedy policy of each
    evaluation."""
    from hanoiworld_jax.logging import read_metrics
    from hanoiworld_jax.report import _pyplot

    run_dir = Path(run_dir)
    collect = read_metrics(run_dir / "metrics.jsonl", kind="actions")
    evals = read_metrics(run_dir / "metrics.jsonl", kind="eval")
    evals = [r for r in evals if any(k.startswith("action/") for k in r)]
    if not collect and not evals:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), squeeze=False)
    panels = (
        (axes[0, 0], collect, "count/", "collection policy (per collect phase)"),
        (axes[0, 1], evals, "action/", "greedy policy (held-out evaluations)"),
    )
    for ax, records, prefix, title in panels:
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylabel("fraction of actions")
        ax.grid(alpha=0.3)
        if not records:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            continue
        names = [k[len(prefix) :] for k in records[0] if k.startswith(prefix)]
        counts = np.array([[r.get(prefix + n) or 0.0 for n in names] for r in records])
        fractions = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1e-9)
        xs = [r["step"] for r in records]
        if len(xs) == 1:
            xs = [xs[0] - 0.5, xs[0] + 0.5]
            fractions = np.repeat(fractions, 2, axis=0)
        ax.stackplot(xs, fractions.T, labels=names, alpha=0.85)
        warm = [r["step"] for r in records if r.get("warmup")]
        if warm:
            ax.axvline(max(warm), color="k", ls="--", lw=1.2, label="end of random warm-up")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path = run_dir / "actions.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_reward_calibration(data: dict[str, np.ndarray], path: str | Path, *, task: str) -> Path:
    """Predicted against observed reward per replayed step (terminal steps marked), and the
    continue probability on terminal and other steps."""
    from hanoiworld_jax.report import _pyplot

    plt = _pyplot()
    pred, obs = data["predicted"], data["observed"]
    term = data["is_terminal"].astype(bool)
    stats = calibration_summary(data)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    ax = axes[0]
    ax.scatter(obs[~term], pred[~term], s=4, alpha=0.3, label="steps")
    ax.scatter(obs[term], pred[term], s=22, marker="x", color="C3", label="terminal (crash/end)")
    lo = float(min(obs.min(), pred.min()))
    hi = float(max(obs.max(), pred.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="y = x")
    ax.set_xlabel("observed reward")
    ax.set_ylabel("reward head's mean")
    ax.set_title(
        f"reward calibration ({task}): MAE {stats['mae']:.3f}, corr {stats['corr']:.2f}",
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    bins = np.linspace(0.0, 1.0, 21)
    ax.hist(data["cont"][~term], bins=bins, alpha=0.6, density=True, label="non-terminal")
    if term.any():
        ax.hist(data["cont"][term], bins=bins, alpha=0.6, density=True, label="terminal")
    ax.set_xlabel("predicted continue probability")
    ax.set_title(f"continue head ({int(term.sum())} terminal of {term.size} steps)", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = [
    "ActionCounter",
    "calibration_summary",
    "evaluate_during_training",
    "log_collect_actions",
    "plot_actions",
    "plot_learning_curve",
    "plot_reward_calibration",
    "reward_calibration",
]
