"""The real ``hanoiworld train`` loop on highway-fast for a fixed number of updates.

Calls ``hanoiworld_jax.training.train(TrainConfig(...))`` (warm-up, alternating collection and
training, checkpoints, then a one-episode evaluation and the report) with an encoder bundle of
random parameters (``tiny`` backbone, E = 2048, built and saved to a temporary directory; or
``--encoder PATH``) and reads the run's ``timings.json``: seconds in ``collect`` (env steps,
the frozen encoder once per env step, the act function, queue writes), ``train`` (the jitted
step, including fetching the previous update's metrics, which blocks on it), ``sample``
(waiting on the prefetcher, the float16 -> float32 cast) and ``checkpoint``.

The train step's compile is measured apart: the benchmark wraps ``make_train_step`` so that
the loop's step is compiled ahead of time on its first call (timed: ``compile_s``; XLA cost
analysis: ``flops`` per update) and then runs that executable, so ``train_s`` excludes the
compile. Without the wrapper (if training imports it differently) compile stays in
``train_s`` and ``compile_s`` is None.

One line ``train_loop/<preset>`` with ``env_steps_per_s`` (collection), ``updates_per_s``
(learner), the shares of the loop's wall time, ``learner_step_share`` = train / (train +
sample) (the issue's target: >= 0.9) and ``median_s`` = learner seconds per update.

``--overlap`` runs the loop with collection in a thread (``hanoiworld_jax.training.overlap``):
``loop_s`` is then the learner's wall time (train + sample + checkpoint + its waits for data,
``learner_wait_s``), and ``share_collect`` overlaps the other shares.

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_train_loop [--updates 200]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import json
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from benchmarks import common

LOOP_KEYS = ("collect", "train", "sample", "checkpoint")


class _StepProbe:
    """Wraps ``make_train_step``: AOT-compiles the step on its first call, timed."""

    def __init__(self, make_train_step: Any) -> None:
        self.make_train_step = make_train_step
        self.compile_s: float | None = None
        self.setup_s: float | None = None
        self.flops: float | None = None
        self.flops_jaxpr: float | None = None
        self.calls = 0

    def __call__(self, agent: Any, **kwargs: Any) -> Any:
        jitted = self.make_train_step(agent, **kwargs)
        if not hasattr(jitted, "lower"):
            return jitted
        compiled: dict[str, Any] = {}

        def step(state: Any, batch: Any, key: Any) -> Any:
            if "fn" not in compiled:
                start = time.perf_counter()
                self.flops_jaxpr = common.jaxpr_flops(jax.make_jaxpr(jitted)(state, batch, key))
                t0 = time.perf_counter()
                compiled["fn"] = jitted.lower(state, batch, key).compile()
                self.compile_s = time.perf_counter() - t0
                self.flops = common.cost_flops(compiled["fn"])
                self.setup_s = time.perf_counter() - start
            self.calls += 1
            return compiled["fn"](state, batch, key)

        return step


def _install_probe() -> tuple[_StepProbe, list[tuple[Any, str, Any]]]:
    """Patches ``make_train_step`` where ``train`` looks it up; returns the undo list."""
    wma = importlib.import_module("hanoiworld_jax.agents.world_model_agent")
    training = importlib.import_module("hanoiworld_jax.training")
    probe = _StepProbe(wma.make_train_step)
    undo = []
    for module in (wma, training):
        if hasattr(module, "make_train_step"):
            undo.append((module, "make_train_step", module.make_train_step))
            module.make_train_step = probe
    return probe, undo


def _make_bundle(path: Path, backbone: str, smoke: bool) -> Path:
    from benchmarks.bench_encoder import random_bundle
    from hanoiworld_jax.encoder.bundle import save_bundle
    from hanoiworld_jax.encoder.config import HeadConfig

    head = HeadConfig(features=16, hidden=16, pool_grid=(2, 2)) if smoke else HeadConfig()
    bundle = random_bundle(backbone, head)
    return save_bundle(
        path,
        bundle.backbone_config,
        bundle.params["backbone"],
        bundle.head,
        bundle.params["head"],
        bundle.image_size,
        metadata={"random": True, "benchmark": "bench_train_loop"},
        clip_frames=bundle.clip_frames,
    )


def run_once(args: argparse.Namespace, encoder: Path, run_dir: Path) -> dict[str, Any]:
    from hanoiworld_jax.agents.config import agent_config
    from hanoiworld_jax.training import RUN_PRESETS, TrainConfig, train

    preset = RUN_PRESETS[args.preset]
    agent_cfg = agent_config(preset.agent_size)
    train_ratio = args.train_ratio or preset.train_ratio
    steps_per_update = agent_cfg.batch_size * agent_cfg.seq_len / train_ratio
    warmup = preset.warmup_steps if args.warmup_steps is None else args.warmup_steps
    warmup = max(warmup, agent_cfg.seq_len)
    env_steps = warmup + math.ceil(args.updates * steps_per_update)
    cfg = TrainConfig(
        task=args.task,
        preset=args.preset,
        seed=0,
        encoder=encoder,
        run_dir=run_dir,
        env_steps=env_steps,
        warmup_steps=warmup,
        train_ratio=args.train_ratio,
        num_envs=args.num_envs,
        eval_episodes=1,
        checkpoint_every=args.checkpoint_every,
        overlap=args.overlap,
        progress=False,
    )
    probe, undo = _install_probe() if args.probe else (None, [])
    try:
        t0 = time.perf_counter()
        train(cfg)
        wall_s = time.perf_counter() - t0
    finally:
        for module, name, value in undo:
            setattr(module, name, value)
    timings = json.loads((run_dir / "timings.json").read_text())
    measured = probe is not None and probe.calls > 0
    compile_s = probe.compile_s if measured else None
    return {
        "cfg": cfg,
        "schedule": cfg.schedule,
        "agent_cfg": agent_cfg,
        "timings": timings,
        "wall_s": wall_s,
        "compile_s": compile_s,
        # Trace (for the jaxpr FLOP count) + lower + compile, all inside the loop's train_s.
        "setup_s": probe.setup_s if measured else None,
        "flops": probe.flops if compile_s is not None else None,
        "flops_jaxpr": probe.flops_jaxpr if compile_s is not None else None,
    }


def summarize_run(run: dict[str, Any]) -> dict[str, Any]:
    """Rates and shares of one run from its timings."""
    t = run["timings"]
    setup_s = run["setup_s"] or 0.0
    train_s = max(t["train"] - setup_s, 1e-12)
    loop_s = sum(t[k] for k in LOOP_KEYS) - setup_s
    if "learner_wait" in t:
        # --overlap: collection ran in its own thread; the loop's wall time is the learner's
        # (its steps, sampling, checkpoints and its waits for data).
        loop_s = t["train"] + t["sample"] + t["checkpoint"] + t["learner_wait"] - setup_s
    updates = t["updates"]
    return {
        "updates": updates,
        "env_steps": t["env_steps"],
        "episodes": t["episodes"],
        "collect_s": t["collect"],
        "train_s": train_s,
        "sample_s": t["sample"],
        "checkpoint_s": t["checkpoint"],
        "loop_s": loop_s,
        "wall_s": run["wall_s"],
        "step_setup_s": setup_s,
        "outside_loop_s": run["wall_s"] - loop_s - setup_s,
        "env_steps_per_s": t["env_steps"] / t["collect"] if t["collect"] else None,
        "env_steps_per_loop_s": t["env_steps"] / loop_s if loop_s else None,
        "updates_per_s": updates / train_s if updates else None,
        "share_train": train_s / loop_s,
        "share_collect": t["collect"] / loop_s,
        "share_sample": t["sample"] / loop_s,
        "share_checkpoint": t["checkpoint"] / loop_s,
        "learner_step_share": train_s / (train_s + t["sample"]),
        "s_per_update": train_s / updates if updates else None,
        "learner_wait_s": t.get("learner_wait"),
        "collector_wait_s": t.get("collector_wait"),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default=None, help="run preset (default quick; smoke debug)")
    parser.add_argument("--task", default="highway-fast", help="task (default highway-fast)")
    parser.add_argument(
        "--updates", type=int, default=None, help="updates to run (default 200; smoke 4)"
    )
    parser.add_argument(
        "--warmup-steps", type=int, default=None, help="random warm-up env steps (preset's)"
    )
    parser.add_argument(
        "--train-ratio", type=float, default=None, help="replayed steps per env step (preset's)"
    )
    parser.add_argument("--num-envs", type=int, default=None, help="parallel envs (preset's)")
    parser.add_argument(
        "--checkpoint-every", type=int, default=None, help="updates between saves (preset's)"
    )
    parser.add_argument(
        "--encoder", type=Path, default=None, help="encoder bundle (default: random tiny)"
    )
    parser.add_argument(
        "--bundle-backbone", default=None, help="backbone of the random bundle (default tiny)"
    )
    parser.add_argument(
        "--keep-run-dir", type=Path, default=None, help="keep the run directories under here"
    )
    parser.add_argument(
        "--overlap", action="store_true", help="collect in a thread while training (--overlap)"
    )
    parser.add_argument(
        "--no-probe",
        dest="probe",
        action="store_false",
        help="do not wrap make_train_step (compile then stays inside train_s)",
    )


def main(argv: Sequence[str] | None = None) -> None:
    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=1, warmup=0)
    args.preset = args.preset or ("debug" if args.smoke else "quick")
    args.updates = args.updates or (4 if args.smoke else 200)
    args.bundle_backbone = args.bundle_backbone or ("debug" if args.smoke else "tiny")
    name = f"train_loop/{args.preset}"
    base_config = {
        "task": args.task,
        "preset": args.preset,
        "updates": args.updates,
        "overlap": args.overlap,
    }
    if importlib.util.find_spec("hanoiworld_jax.training") is None:
        common.emit(common.skipped(name, base_config, "hanoiworld_jax.training is missing"))
        return
    training = importlib.import_module("hanoiworld_jax.training")
    if not hasattr(training, "train") or not hasattr(training, "TrainConfig"):
        common.emit(
            common.skipped(name, base_config, "hanoiworld_jax.training has no train/TrainConfig"),
            args.out,
        )
        return
    with tempfile.TemporaryDirectory(prefix="bench_train_loop_") as tmp:
        tmp_path = Path(tmp)
        encoder = args.encoder or _make_bundle(
            tmp_path / "bundle", args.bundle_backbone, args.smoke
        )
        root = args.keep_run_dir or tmp_path
        runs = []
        for i in range(args.warmup + args.repeats):
            run_dir = root / f"run{i}_{time.strftime('%Y%m%d-%H%M%S')}"
            run = run_once(args, encoder, run_dir)
            if i >= args.warmup:
                runs.append(run)
    summaries = [summarize_run(r) for r in runs]
    last, run = summaries[-1], runs[-1]
    schedule = dataclasses.asdict(run["schedule"])
    config = {
        **base_config,
        "encoder": str(args.encoder) if args.encoder else f"random {args.bundle_backbone}",
        "batch_size": run["agent_cfg"].batch_size,
        "seq_len": run["agent_cfg"].seq_len,
        **{k: schedule[k] for k in ("env_steps", "warmup_steps", "train_ratio", "num_envs")},
        "checkpoint_every": schedule["checkpoint_every"],
        "log_every": schedule["log_every"],
    }
    per_update = [s["s_per_update"] for s in summaries if s["s_per_update"] is not None]
    timing = {
        "compile_s": run["compile_s"],
        **(common.summarize(per_update) if per_update else {}),
        "flops": run["flops"],
        "flops_jaxpr": run["flops_jaxpr"],
    }
    line = common.record(
        name,
        config,
        timing,
        items=1.0,
        unit="updates/s",
        runs=len(runs),
        **last,
        note="median_s: learner seconds per update (train_s / updates, compile and trace excluded)",
    )
    common.emit(line, args.out)


if __name__ == "__main__":
    main()
