"""Runs the benchmark suite (or a subset) and appends every JSON line to one results file.

Examples::

    PYTHONPATH=. .venv/bin/python -m benchmarks.run_all                      # everything
    PYTHONPATH=. .venv/bin/python -m benchmarks.run_all --only train_step,replay
    PYTHONPATH=. .venv/bin/python -m benchmarks.run_all --extra "encoder=--configs vitl"
    PYTHONPATH=. .venv/bin/python -m benchmarks.run_all --smoke --in-process  # seconds, tests
    PYTHONPATH=. .venv/bin/python -m benchmarks.run_all --table benchmarks/results.jsonl

By default each benchmark runs in a fresh interpreter (``python -m benchmarks.bench_<name>``),
so one benchmark's memory, threads and compile caches cannot disturb the next one's numbers.
``--in-process`` calls each ``main`` in this interpreter instead (shares the JAX import and the
matmul peak; used by the smoke test). A benchmark that fails is reported on stderr, the others
still run, and the exit status is 1.

This module imports nothing heavy at the top: collector workers are spawned processes that
re-import the main module.
"""

from __future__ import annotations

import argparse
import importlib
import os
import resource
import shlex
import subprocess
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

BENCHMARKS = ("train_step", "encoder", "collect", "replay", "train_loop", "ray_collect")
"""In run order (train_step before train_loop: with a compilation cache they share the step)."""

DEFAULT_OUT = Path("benchmarks/results.jsonl")


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--only",
        default=",".join(BENCHMARKS),
        help=f"comma-separated subset of {','.join(BENCHMARKS)} (default all)",
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"results file (default {DEFAULT_OUT})"
    )
    parser.add_argument("--smoke", action="store_true", help="pass --smoke to every benchmark")
    parser.add_argument("--repeats", type=int, default=None, help="pass --repeats N to every one")
    parser.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="NAME=ARGS",
        help='extra arguments for one benchmark, e.g. "encoder=--configs vitl --batches 1"',
    )
    parser.add_argument(
        "--in-process", action="store_true", help="call each main here instead of a subprocess"
    )
    parser.add_argument(
        "--table", type=Path, default=None, help="print a Markdown table of this results file"
    )
    args = parser.parse_args(argv)
    args.only = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = [name for name in args.only if name not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmarks {unknown}; choose from {','.join(BENCHMARKS)}")
    extra: dict[str, list[str]] = {}
    for item in args.extra:
        name, sep, rest = item.partition("=")
        if not sep or name not in BENCHMARKS:
            parser.error(f"--extra wants NAME=ARGS with NAME in {BENCHMARKS}, got {item!r}")
        extra.setdefault(name, []).extend(shlex.split(rest))
    args.extra = extra
    return args


def bench_argv(name: str, args: argparse.Namespace) -> list[str]:
    """The arguments one benchmark is run with."""
    argv = ["--out", str(args.out)]
    if args.smoke:
        argv.append("--smoke")
    if args.repeats is not None:
        argv += ["--repeats", str(args.repeats)]
    return argv + args.extra.get(name, [])


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children so far."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_one(name: str, args: argparse.Namespace) -> bool:
    """Runs one benchmark; True on success."""
    argv = bench_argv(name, args)
    print(f"# bench_{name} {' '.join(argv)}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    if args.in_process:
        try:
            module = importlib.import_module(f"benchmarks.bench_{name}")
            module.main(argv)
            ok = True
        except (Exception, SystemExit) as error:  # noqa: BLE001 - report and go on
            if isinstance(error, SystemExit) and error.code in (0, None):
                ok = True
            else:
                traceback.print_exc()
                ok = False
    else:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        result = subprocess.run(
            [sys.executable, "-m", f"benchmarks.bench_{name}", *argv], env=env, check=False
        )
        ok = result.returncode == 0
    status = "ok" if ok else "FAILED"
    wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    print(f"# bench_{name}: {status} in {wall:.1f} s ({cpu:.1f} CPU s)", file=sys.stderr)
    return ok


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    if args.table is not None:
        from benchmarks.common import markdown_table, read_lines

        print(markdown_table(read_lines(args.table)))
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    failed = [name for name in args.only if not run_one(name, args)]
    if failed:
        print(f"# failed: {','.join(failed)}", file=sys.stderr)
        return 1
    print(f"# results appended to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
