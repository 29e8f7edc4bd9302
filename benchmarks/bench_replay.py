"""Inserts/s and [16, 64] samples/s of the transition queue, for embeddings and for frames.

Lines (per stored kind: ``embed`` float16 [E = 2048], ``frame`` uint8 [64, 64, 3]):

- ``replay/insert``: ``TransitionQueue.add_batch`` of one step per stream (as the collector
  writes), into an already full queue (every insert evicts: the steady state of a long run).
- ``replay/sample``: ``queue.sample(16, 64)`` from the full queue (host NumPy gather).
- ``replay/sample_to_device``: sample, cast ``embed`` to float32 as the training loop does,
  ``jax.device_put`` and block: what the learner pays per update when the prefetcher cannot
  hide it.

Run: ``PYTHONPATH=. .venv/bin/python -m benchmarks.bench_replay [--capacity 100000]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import jax
import numpy as np

from benchmarks import common
from hanoiworld_jax.replay import TransitionQueue, transition_spec

KINDS = ("embed", "frame")


def _steps(queue: TransitionQueue, n: int, pool: int, seed: int = 0) -> list[dict]:
    """``pool`` distinct step batches of ``n`` rows matching the queue spec (random values)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(pool):
        step = {}
        for key, (shape, dtype) in queue.spec.items():
            if dtype == np.bool_:
                step[key] = rng.random((n, *shape)) < 0.01
            elif np.issubdtype(dtype, np.integer):
                info = np.iinfo(dtype)
                high = min(int(info.max), 255) + 1 if dtype == np.uint8 else 5
                step[key] = rng.integers(0, high, (n, *shape)).astype(dtype)
            else:
                step[key] = rng.normal(0.0, 1.0, (n, *shape)).astype(dtype)
        out.append(step)
    return out


def bench_kind(kind: str, args: argparse.Namespace) -> None:
    if kind == "embed":
        spec = transition_spec(frame_shape=None, embed_dim=args.embed_dim)
    else:
        spec = transition_spec(frame_shape=(64, 64, 3), embed_dim=None)
    queue = TransitionQueue(args.capacity, args.streams, spec, seed=0)
    streams = np.arange(args.streams)
    pool = _steps(queue, args.streams, 16)
    config = {
        "kind": kind,
        "capacity": queue.capacity,
        "streams": args.streams,
        "embed_dim": args.embed_dim if kind == "embed" else None,
        "memory_mb": round(queue.memory_bytes() / 2**20, 1),
    }

    # Fill to capacity (first touch of every page), timed on its own.
    t0 = time.perf_counter()
    for i in range(queue.stream_capacity):
        queue.add_batch(pool[i % len(pool)], streams=streams)
    fill_s = time.perf_counter() - t0

    counter = {"i": 0}

    def insert() -> None:
        for _ in range(args.inserts):
            queue.add_batch(pool[counter["i"] % len(pool)], streams=streams)
            counter["i"] += 1

    first, times, _ = common.time_calls(insert, repeats=args.repeats, warmup=args.warmup)
    inserted = args.inserts * args.streams
    common.emit(
        common.record(
            "replay/insert",
            {**config, "inserts_per_call": args.inserts},
            {"compile_s": None, "first_call_s": first, **common.summarize(times)},
            items=inserted,
            unit="steps/s",
            fill_s=fill_s,
            fill_steps_per_s=queue.capacity / fill_s,
        ),
        args.out,
    )

    b, t = args.batch_size, args.seq_len
    first, times, batch = common.time_calls(
        lambda: queue.sample(b, t), repeats=args.repeats, warmup=args.warmup
    )
    nbytes = sum(v.nbytes for v in batch.values())
    timing = {"compile_s": None, "first_call_s": first, **common.summarize(times)}
    common.emit(
        common.record(
            "replay/sample",
            {**config, "batch_size": b, "seq_len": t},
            timing,
            items=1,
            unit="batches/s",
            steps_per_s=b * t / timing["median_s"],
            batch_mb=round(nbytes / 2**20, 2),
            mb_per_s=nbytes / 2**20 / timing["median_s"],
        ),
        args.out,
    )

    def sample_to_device() -> dict:
        batch = queue.sample(b, t)
        if "embed" in batch:
            batch["embed"] = batch["embed"].astype(np.float32)
        return jax.device_put(batch)

    first, times, _ = common.time_calls(sample_to_device, repeats=args.repeats, warmup=args.warmup)
    timing = {"compile_s": None, "first_call_s": first, **common.summarize(times)}
    common.emit(
        common.record(
            "replay/sample_to_device",
            {**config, "batch_size": b, "seq_len": t},
            timing,
            items=1,
            unit="batches/s",
            steps_per_s=b * t / timing["median_s"],
        ),
        args.out,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--kinds", type=common.csv_list, default=list(KINDS), help="embed, frame (default both)"
    )
    parser.add_argument(
        "--capacity", type=int, default=None, help="queue capacity in steps (default 100000)"
    )
    parser.add_argument("--streams", type=int, default=1, help="streams (collector envs)")
    parser.add_argument("--embed-dim", type=int, default=2048, help="E of the embeddings")
    parser.add_argument(
        "--inserts", type=int, default=None, help="add_batch calls per timed repeat (1000)"
    )
    parser.add_argument("--batch-size", type=int, default=16, help="B of a sample")
    parser.add_argument("--seq-len", type=int, default=64, help="T of a sample")


def main(argv: Sequence[str] | None = None) -> None:
    args = common.parse_args(__doc__.splitlines()[0], argv, add_arguments, repeats=20)
    if args.capacity is None:
        args.capacity = 1024 if args.smoke else 100_000
    if args.inserts is None:
        args.inserts = 16 if args.smoke else 1000
    unknown = [k for k in args.kinds if k not in KINDS]
    if unknown:
        raise SystemExit(f"unknown --kinds {unknown}; choose from {KINDS}")
    for kind in args.kinds:
        bench_kind(kind, args)


if __name__ == "__main__":
    main()
