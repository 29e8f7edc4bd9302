"""Time to the floor: wall-clock seconds and env steps until a run's held-out greedy evaluation
meets the learning bar on its task, and keeps meeting it at the next evaluation.

For every task and seed it trains through the real code path (``hanoiworld_jax.training.train``
with a ``TrainConfig``: the ``quick`` preset by default, evaluation during training every
``--eval-every`` updates on the preset's ``curve_episodes`` fixed held-out seeds), each run in
a fresh spawned interpreter, then reads the run's ``kind: "eval"`` records (the learning curve)
from its ``metrics.jsonl``.

**The bar** is :func:`hanoiworld_jax.floors.floor_bar`: collision rate <= 0.05 and paper reward
>= 0.95 x the best safe scripted floor's (highway-fast ``slower``, merge-fast ``slower``,
roundabout-fast ``safe``).

**Held** (:func:`time_to_floor`): the curve's evaluations in update order; the floor point is
the first evaluation i that meets the bar *and* whose next evaluation i + 1 meets it too; its
wall time, env steps and update are reported (evaluation i's, the first of the two). One lucky
evaluation is not the time to learn: an evaluation that meets the bar followed by one that does
not is passed over, and one that meets it at the last evaluation only is not held (nothing
confirms it). Not reached is a valid outcome: ``wall_s_to_floor`` is then null, and the line
says how far the best and the last evaluation ended from the bar.

**Wall time** of a run = its encoder stage (``resolve_encoder``: the JEPA bottleneck + spatial
predictor, and the small backbone's pretraining, trained for this task and seed and cached
under the benchmark's directory, as a fresh ``hanoiworld train`` does; 0 with
``--encoder-bundle``, and the line says so) + the ``train`` call. The interpreter's start and
imports are not counted. At a curve point, wall = encoder_s + (the record's ``time`` - the
moment ``train`` was called), and the record's ``seconds/<phase>`` (the loop's cumulative
timings) split it: ``collect_s`` (env steps, frozen encoder, act, queue), ``train_s`` (the
jitted step, its compiles included), ``sample_s`` (waiting on replay batches),
``checkpoint_s``, ``eval_s`` (the evaluations during training, the floor point's included), and
``idle_s`` = wall - all of these (opening the run: bundle load, agent init, collector start;
logging, figures). The whole run's split also has ``final_eval_s``: after the loop (reward
calibration, the final evaluation on ``eval_episodes`` held-out episodes, the selected
checkpoint's, the report).

One line per task and seed, ``time_to_floor/<task>``. Resumable: a finished task/seed
(``<root>/<task>_seed<s>/time_to_floor.json``) is read, not retrained; an unfinished one is
started afresh (a wall time cannot be continued), keeping an encoder stage it had finished.

Run (hours on a CPU): ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_time_to_floor
--out benchmarks/results.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from hanoiworld_jax.floors import time_to_floor

FAST_TASKS = ("highway-fast", "merge-fast", "roundabout-fast")
PHASES = ("collect", "train", "sample", "checkpoint", "eval")
"""The loop's timings (``Run.timings``), as ``seconds/<phase>`` in the curve records."""
STATE_FILE = "time_to_floor.json"
"""Written into ``<root>/<task>_seed<s>/`` when its run has finished."""
ENCODER_FILE = "encoder_stage.json"
"""Written into ``<root>/<task>_seed<s>/`` when its encoder stage has finished."""
RUN_DIR = "run"
"""The training run directory inside ``<root>/<task>_seed<s>/``."""


# ---------------------------------------------------------------------- splitting wall time


def split(wall_s: float, encoder_s: float, seconds: dict[str, float]) -> dict[str, float]:
    """The learner's wall time by phase: ``encoder_s``, ``<phase>_s`` of :data:`PHASES` (from
    ``seconds``, missing ones 0), any further ``<name>_s`` given in ``seconds``, and ``idle_s``
    = wall - all of them.

    ``collect_s`` is what collection cost the learner. Serial, the loop's collect seconds;
    with ``--overlap`` (``seconds`` holds ``learner_wait``) the learner's waits for data, and
    the collector thread's own seconds, spent beside the training, are ``collect_thread_s``;
    ``collector_wait_s`` (the thread's idle time) is off the learner's path too. Neither
    enters the sum."""
    seconds = dict(seconds)
    beside: dict[str, float] = {}
    if "learner_wait" in seconds:
        beside["collect_thread_s"] = float(seconds.pop("collect", 0.0))
        seconds["collect"] = seconds.pop("learner_wait")
    if "collector_wait" in seconds:
        beside["collector_wait_s"] = float(seconds.pop("collector_wait"))
    out = {"encoder_s": encoder_s}
    for name in (*PHASES, *(k for k in seconds if k not in PHASES)):
        out[f"{name}_s"] = float(seconds.get(name, 0.0))
    out["idle_s"] = wall_s - sum(out.values())
    return {**out, **beside}


def _seconds(record: dict[str, Any]) -> dict[str, float]:
    return {
        k.split("/", 1)[1]: float(v)
        for k, v in record.items()
        if k.startswith("seconds/") and v is not None
    }


# --------------------------------------------------------------------------------- the runs


def task_dir(root: Path, task: str, seed: int) -> Path:
    return Path(root) / f"{task}_seed{seed}"


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run_config(args: dict[str, Any], task: str, seed: int) -> dict[str, Any]:
    """What identifies a task/seed's run (a finished one is reused only if this matches)."""
    keys = (
        "agent",
        "preset",
        "eval_every",
        "curve_episodes",
        "env_steps",
        "warmup_steps",
        "train_ratio",
        "eval_episodes",
        "overlap",
        "async_eval",
    )
    bundles = args["encoder_bundle"]
    return {
        "task": task,
        "seed": seed,
        **{k: args[k] for k in keys},
        "encoder_bundle": bundles.get(task) or bundles.get("*"),
    }


def _encoder_stage(args: dict[str, Any], task: str, seed: int, out: Path) -> dict[str, Any]:
    """The encoder bundle of a run and the seconds its stage took (cached in ``out``)."""
    from hanoiworld_jax.training import TrainConfig, resolve_encoder
    from hanoiworld_jax.training.config import PIXEL_AGENTS

    if args["agent"] in PIXEL_AGENTS:
        return {"encoder_s": 0.0, "encoder_source": "none (pixel agent)", "bundle": None}
    given = run_config(args, task, seed)["encoder_bundle"]
    if given:
        return {"encoder_s": 0.0, "encoder_source": "given (cached)", "bundle": str(given)}
    done = _read_json(out / ENCODER_FILE)
    if done is not None and Path(done["bundle"], "bundle.json").exists():
        return done  # measured by an earlier, unfinished invocation of this benchmark
    cfg = TrainConfig(
        agent=args["agent"], task=task, preset=args["preset"], seed=seed, progress=False
    )
    started = time.time()
    t0 = time.perf_counter()
    bundle = Path(resolve_encoder(cfg)).resolve()
    encoder_s = time.perf_counter() - t0
    cached = (bundle / "bundle.json").stat().st_mtime < started
    stage = {
        "encoder_s": encoder_s,
        "encoder_source": "cache under the benchmark's directory" if cached else "trained",
        "bundle": str(bundle),
    }
    _write_json(out / ENCODER_FILE, stage)
    return stage


def run_one(args: dict[str, Any], task: str, seed: int) -> dict[str, Any]:
    """Worker (a fresh spawned process): one task/seed's encoder stage and run; never raises.

    Returns:
        ``{"task", "seed", "ok", "error"?}``; the run's facts are in ``STATE_FILE``.
    """
    import logging

    from hanoiworld_jax.runlock import RunLock, RunLockedError
    from hanoiworld_jax.training import TrainConfig, train

    root = Path(args["root"]).resolve()
    out = task_dir(root, task, seed)
    run_dir = out / RUN_DIR
    status: dict[str, Any] = {"task": task, "seed": seed}
    try:
        if run_dir.exists():
            # Unfinished (a finished one is never submitted): a wall time cannot be continued.
            with RunLock(run_dir):
                shutil.rmtree(run_dir)
        out.mkdir(parents=True, exist_ok=True)
        logging.basicConfig(filename=out / "bench.log", level=logging.INFO)
        logging.getLogger("absl").setLevel(logging.WARNING)
        # resolve_encoder caches bundles under ./runs/encoders/: this benchmark's own cache.
        os.chdir(root)
        stage = _encoder_stage(args, task, seed, out)
        cfg = TrainConfig(
            agent=args["agent"],
            task=task,
            preset=args["preset"],
            seed=seed,
            encoder=Path(stage["bundle"]) if stage["bundle"] else None,
            run_dir=run_dir,
            eval_every=args["eval_every"],
            curve_episodes=args["curve_episodes"],
            env_steps=args["env_steps"],
            warmup_steps=args["warmup_steps"],
            train_ratio=args["train_ratio"],
            eval_episodes=args["eval_episodes"],
            overlap=args["overlap"],
            async_eval=args["async_eval"],
            progress=False,
        )
        load_start = _load()
        train_start = time.time()
        train(cfg)
        train_end = time.time()
        _write_json(
            out / STATE_FILE,
            {
                "config": run_config(args, task, seed),
                **stage,
                "train_start": train_start,
                "train_end": train_end,
                "load_avg_start": load_start,
                "load_avg_end": _load(),
            },
        )
        return {**status, "ok": True}
    except RunLockedError as err:
        return {**status, "ok": False, "error": str(err)}
    except Exception as err:  # a failing run is reported; the others go on
        out.mkdir(parents=True, exist_ok=True)
        (out / "error.txt").write_text(traceback.format_exc())
        return {**status, "ok": False, "error": f"{type(err).__name__}: {err}"}


def summarize(out: Path, bar: Any) -> dict[str, Any]:
    """The fields of one finished task/seed from its directory (state file, run records)."""
    from hanoiworld_jax.logging import read_metrics

    state = json.loads((out / STATE_FILE).read_text())
    run_dir = out / RUN_DIR
    metrics = read_metrics(run_dir / "metrics.jsonl")
    start, encoder_s = state["train_start"], float(state["encoder_s"])
    # An --async-eval record is written when its evaluation finished, after the state it
    # evaluated existed: its wall time is the snapshot's (snapshot_time), the driver's own.
    curve = [
        {**r, "wall_s": encoder_s + r.get("snapshot_time", r["time"]) - start}
        for r in metrics
        if r["kind"] == "eval"
    ]
    found = time_to_floor(curve, bar)
    floor = next(
        (
            r
            for r in reversed(curve)  # the record time_to_floor kept (the later of an update's)
            if found["reached"] and int(r["updates"]) == found["update_to_floor"]
        ),
        None,
    )
    at_floor = None
    if floor is not None:
        at_floor = split(floor["wall_s"], encoder_s, _seconds(floor))
    # The loop's totals: the last "timing" record, written when the loop closed; after it, the
    # final evaluation(s) and the report, until train returned.
    closing = [r for r in metrics if r["kind"] == "timing"]
    wall_s = encoder_s + state["train_end"] - start
    total = None
    if closing:
        seconds = _seconds(closing[-1])
        seconds["final_eval"] = state["train_end"] - closing[-1]["time"]
        total = split(wall_s, encoder_s, seconds)
    timings = _read_json(run_dir / "timings.json") or {}
    final = _read_json(run_dir / "eval" / "summary.json") or {}

    def mean(key: str) -> float | None:
        stat = final.get(key)
        return stat.get("mean") if isinstance(stat, dict) else None

    return {
        **found,
        "wall_s_to_floor_without_eval": (
            None if at_floor is None else found["wall_s_to_floor"] - at_floor["eval_s"]
        ),
        "at_floor": at_floor,
        "wall_s": wall_s,
        **(total or dict.fromkeys(("encoder_s", *(f"{k}_s" for k in PHASES), "idle_s"))),
        "encoder_source": state["encoder_source"],
        "encoder_bundle": state["bundle"],
        "env_steps": timings.get("env_steps"),
        "updates": timings.get("updates"),
        "final_eval_episodes": final.get("episodes"),
        "final_eval_collision_rate": mean("collision_rate"),
        "final_eval_reward_paper": mean("reward_paper"),
        "bar": {
            "policy": bar.policy,
            "collision_rate": bar.collision_rate,
            "reward_paper": bar.reward_paper,
        },
        "load_avg_start": state.get("load_avg_start"),
        "load_avg_end": state.get("load_avg_end"),
        "run_dir": str(run_dir),
    }


# ------------------------------------------------------------------------------------- CLI


def _encoder_arg(values: Sequence[str]) -> dict[str, str]:
    """``["PATH"]`` -> ``{"*": PATH}``; ``["highway-fast=PATH", ...]`` -> per task."""
    out = {}
    for value in values:
        task, sep, path = value.partition("=")
        if not sep:
            task, path = "*", value
        out[task] = str(Path(path).resolve())
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    from benchmarks.common import csv_list, int_list

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--tasks",
        type=csv_list,
        default=list(FAST_TASKS),
        help=f"comma-separated tasks (default {','.join(FAST_TASKS)})",
    )
    parser.add_argument("--seeds", type=int_list, default=[0, 1, 2], help="default 0,1,2")
    parser.add_argument("--preset", default="quick", help="run preset (default quick)")
    parser.add_argument("--agent", default="hanoiworld", help="agent (default hanoiworld)")
    parser.add_argument(
        "--eval-every",
        type=int,
        default=125,
        help="updates between the evaluations during training: the measurement's resolution "
        "(default 125: 7 evaluations in quick's 875 updates; the preset's own is 250)",
    )
    parser.add_argument(
        "--curve-episodes", type=int, default=None, help="episodes per evaluation (preset's)"
    )
    parser.add_argument("--env-steps", type=int, default=None, help="env steps (preset's)")
    parser.add_argument("--warmup-steps", type=int, default=None, help="warm-up (preset's)")
    parser.add_argument("--train-ratio", type=float, default=None, help="train ratio (preset's)")
    parser.add_argument(
        "--eval-episodes", type=int, default=None, help="final evaluation episodes (preset's)"
    )
    parser.add_argument(
        "--overlap",
        action="store_true",
        help="train while a collector thread steps the envs (train's --overlap)",
    )
    parser.add_argument(
        "--async-eval",
        action="store_true",
        help="run the evaluations during training beside the learner (train's --async-eval)",
    )
    parser.add_argument(
        "--encoder-bundle",
        action="append",
        default=[],
        metavar="[TASK=]PATH",
        help="a cached encoder bundle (then the encoder stage is 0 s and the line says so): "
        "PATH for every task, or TASK=PATH, repeated",
    )
    parser.add_argument(
        "--root",
        type=Path,
        default=None,
        help="run directories (default runs/time_to_floor/<agent>_<preset>_every<N>"
        "[_overlap][_async])",
    )
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time (default 1)")
    parser.add_argument(
        "--out", type=Path, default=None, help="also append the JSON lines to this file"
    )
    args = parser.parse_args(argv)
    if args.eval_every < 1:
        parser.error(f"--eval-every must be >= 1, got {args.eval_every}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    args.encoder_bundle = _encoder_arg(args.encoder_bundle)
    if args.root is None:
        mode = "_overlap" * args.overlap + "_async" * args.async_eval
        args.root = (
            Path("runs/time_to_floor") / f"{args.agent}_{args.preset}_every{args.eval_every}{mode}"
        )
    return args


def _line(args: argparse.Namespace, task: str, seed: int, bar: Any, error: str | None):
    from benchmarks import common

    name = f"time_to_floor/{task}"
    config = {**run_config(vars(args), task, seed), "jobs": args.jobs}
    if bar is None:
        reason = f"no learning bar for {task} (no scripted floors)"
        return {**common.skipped(name, config, reason), "seed": seed, "wall_s_to_floor": None}
    if error is not None:
        return {**common.skipped(name, config, error), "seed": seed, "wall_s_to_floor": None}
    fields = summarize(task_dir(args.root, task, seed), bar)
    # No matmul peak: nothing here is a FLOP rate (NaN is written as null).
    return common.record(name, config, None, peak=math.nan, seed=seed, **fields)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Runs the unfinished task/seeds, ``--jobs`` at a time; emits one line per task/seed."""
    from benchmarks import common
    from hanoiworld_jax.floors import floor_bar

    args = parse_args(argv)
    args.root = args.root.resolve()
    args.root.mkdir(parents=True, exist_ok=True)
    worker_args = {**vars(args), "root": str(args.root)}
    cells = [(t, s) for t in args.tasks for s in args.seeds]
    bars = {t: floor_bar(t) for t in args.tasks}
    lines = []
    todo = []
    for task, seed in cells:
        state = _read_json(task_dir(args.root, task, seed) / STATE_FILE)
        if bars[task] is None:
            lines.append(common.emit(_line(args, task, seed, None, None), args.out))
        elif state is None:
            todo.append((task, seed))
        elif state.get("config") != run_config(worker_args, task, seed):
            raise SystemExit(
                f"{task_dir(args.root, task, seed)} holds a run of another configuration "
                f"({state.get('config')}); choose another --root"
            )
        else:
            lines.append(common.emit(_line(args, task, seed, bars[task], None), args.out))
    # A fresh interpreter per run (spawn, one task per worker): JAX state is not fork-safe, and
    # every run starts from the same cold state.
    context = get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=context, max_tasks_per_child=1) as pool:
        futures = [pool.submit(run_one, worker_args, task, seed) for task, seed in todo]
        for future in as_completed(futures):
            status = future.result()
            task, seed = status["task"], status["seed"]
            error = None if status["ok"] else status["error"]
            lines.append(common.emit(_line(args, task, seed, bars[task], error), args.out))
    return lines


__all__ = ["FAST_TASKS", "main", "run_one", "split", "summarize", "time_to_floor"]

if __name__ == "__main__":
    main()
