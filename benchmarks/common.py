"""Shared pieces of the benchmark suite: timing, FLOP counts, the matmul peak, JSON lines.

Every benchmark prints one JSON object per configuration (see :data:`REQUIRED_FIELDS`):

- ``compile_s``: lowering + XLA compilation, timed apart from execution (for host loops that
  call jitted code: the first call, blocked, which includes the compiles it triggers);
- ``first_call_s``: the first execution after compiling, blocked;
- ``median_s`` / ``iqr_s``: steady state over ``--repeats`` calls after ``--warmup`` calls,
  each blocked with ``jax.block_until_ready``;
- ``throughput`` in ``throughput_unit`` (items per second of ``median_s``);
- ``flops``: XLA's cost analysis of the compiled function. XLA counts the body of a
  ``while`` loop (every ``lax.scan``) **once**, not once per iteration, so for scanned code
  this undercounts; ``flops_jaxpr`` is our own count of the matmul and convolution FLOPs in
  the traced jaxpr with every scan body multiplied by its length (element-wise ops excluded);
- ``achieved_flops_per_s`` = flops / median_s; ``matmul_peak_flops_per_s``: a jitted
  2048 x 2048 @ 2048 x 2048 float32 ``jnp.dot`` measured in the same process (median of
  several); ``peak_fraction`` = achieved / peak (and ``peak_fraction_jaxpr`` from
  ``flops_jaxpr``);
- the environment: jax version, backend, device kind, core counts, git commit, date, load.

Host world (timers, subprocesses, files); it imports JAX but no environment code.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hanoiworld_jax.logging import cpu_info

REPO_ROOT = Path(__file__).resolve().parent.parent

TIMING_FIELDS = (
    "compile_s",
    "median_s",
    "iqr_s",
    "throughput",
    "throughput_unit",
    "flops",
    "achieved_flops_per_s",
    "matmul_peak_flops_per_s",
    "peak_fraction",
)
"""Measurement fields of every line (None where they do not apply or the config was skipped)."""

ENV_FIELDS = (
    "jax_version",
    "backend",
    "device_kind",
    "cpu_count",
    "affinity_cores",
    "git_commit",
    "date",
    "load_avg",
)
"""Environment fields of every line."""

REQUIRED_FIELDS = ("name", "config", *TIMING_FIELDS, *ENV_FIELDS)
"""Keys every JSON line carries."""

PEAK_SIZE = 2048
"""Side of the float32 matmul whose speed is the reference peak."""

PEAK_REPEATS = {"value": 5}
"""Timed repeats of the peak matmul (``--smoke`` sets 1)."""


# ------------------------------------------------------------------------------ arguments


def parse_args(
    description: str,
    argv: Sequence[str] | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    *,
    repeats: int = 10,
    warmup: int = 2,
) -> argparse.Namespace:
    """The common command line: ``--smoke``, ``--repeats``, ``--warmup``, ``--out FILE``.

    Args:
        description: the benchmark's one-line description (``--help``).
        argv: arguments (default ``sys.argv[1:]``).
        add_arguments: adds the benchmark's own options to the parser.
        repeats: default number of timed repeats.
        warmup: default number of untimed calls after the first.

    Returns:
        The parsed namespace; with ``--smoke``, ``repeats`` is 1 and ``warmup`` 0 unless given.
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="one timed iteration at tiny sizes: proves the benchmark runs (numbers meaningless)",
    )
    parser.add_argument(
        "--repeats", type=int, default=None, help=f"timed repeats (default {repeats}; smoke 1)"
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=None,
        help=f"untimed calls after the first, before timing (default {warmup}; smoke 0)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="also append the JSON lines to this file"
    )
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    if args.repeats is None:
        args.repeats = 1 if args.smoke else repeats
    if args.warmup is None:
        args.warmup = 0 if args.smoke else warmup
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    if args.smoke:
        PEAK_REPEATS["value"] = 1
    return args


def csv_list(value: str) -> list[str]:
    """``"a,b"`` -> ``["a", "b"]`` (argparse type)."""
    return [item.strip() for item in value.split(",") if item.strip()]


def int_list(value: str) -> list[int]:
    """``"1,32"`` -> ``[1, 32]`` (argparse type)."""
    return [int(item) for item in csv_list(value)]


# ---------------------------------------------------------------------------------- timing


def block(tree: Any) -> Any:
    """``jax.block_until_ready`` on every array leaf (NumPy leaves pass through)."""
    return jax.block_until_ready(tree)


def summarize(times: Sequence[float]) -> dict[str, float]:
    """Median and interquartile range of a list of seconds."""
    q25, q50, q75 = np.percentile(np.asarray(times, np.float64), [25, 50, 75])
    return {"median_s": float(q50), "iqr_s": float(q75 - q25), "min_s": float(np.min(times))}


def time_calls(
    call: Callable[[], Any], *, repeats: int, warmup: int
) -> tuple[float, list[float], Any]:
    """Times a zero-argument callable: first call, then ``warmup`` untimed, ``repeats`` timed.

    Every call's result is blocked on before the clock stops.

    Returns:
        ``(first_call_s, timed seconds, last result)``.
    """
    t0 = time.perf_counter()
    out = block(call())
    first = time.perf_counter() - t0
    for _ in range(warmup):
        out = block(call())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = block(call())
        times.append(time.perf_counter() - t0)
    return first, times, out


def time_jitted(
    jitted: Any,
    args: tuple,
    *,
    repeats: int,
    warmup: int,
    next_args: Callable[[Any, tuple], tuple] | None = None,
    count_jaxpr: bool = True,
) -> dict[str, Any]:
    """Compiles a ``jax.jit`` function ahead of time, then times its executable.

    Args:
        jitted: a ``jax.jit``-wrapped function.
        args: its positional arguments.
        repeats: timed calls.
        warmup: untimed calls after the first.
        next_args: ``(output, args) -> args`` for the next call: functions that donate an
            argument (the train step donates its state) must be fed the returned one.
        count_jaxpr: also count matmul/conv FLOPs in the jaxpr (scan-aware; one more trace).

    Returns:
        compile_s, compile_cpu_s (process CPU seconds of the compile: tells a loaded machine's
        wall time apart), first_call_s, median_s, iqr_s, min_s, flops, flops_jaxpr, and (not
        JSON; :func:`record` drops them) ``output``, the last result, and ``compiled``, the
        executable.
    """
    flops_jaxpr = None
    if count_jaxpr:
        # Traced before anything is donated; make_jaxpr only reads shapes.
        flops_jaxpr = jaxpr_flops(jax.make_jaxpr(jitted)(*args))
    t0, cpu0 = time.perf_counter(), time.process_time()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    compile_cpu_s = time.process_time() - cpu0
    flops = cost_flops(compiled)
    state = {"args": args}

    def call() -> Any:
        out = compiled(*state["args"])
        if next_args is not None:
            state["args"] = next_args(out, state["args"])
        return out

    first, times, out = time_calls(call, repeats=repeats, warmup=warmup)
    return {
        "compile_s": compile_s,
        "compile_cpu_s": compile_cpu_s,
        "first_call_s": first,
        **summarize(times),
        "flops": flops,
        "flops_jaxpr": flops_jaxpr,
        "output": out,
        "compiled": compiled,
    }


# ------------------------------------------------------------------------------- FLOP counts


def cost_flops(compiled: Any) -> float | None:
    """FLOPs from XLA's cost analysis of a compiled function, or None if it gives none.

    ``compiled.cost_analysis()`` returns a dict in current JAX, a list of dicts (one per
    computation) in older versions, or None on some backends; all are handled. Note that XLA
    counts a ``while`` body (a ``lax.scan``) once, whatever its trip count.
    """
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        return None
    if analysis is None:
        return None
    if isinstance(analysis, dict):
        analysis = [analysis]
    total = 0.0
    found = False
    for entry in analysis:
        if isinstance(entry, dict) and "flops" in entry:
            value = float(entry["flops"])
            if value >= 0:
                total += value
                found = True
    return total if found else None


def _sub_jaxprs(value: Any) -> Iterable[Any]:
    """Jaxprs inside an equation parameter (a Jaxpr, a ClosedJaxpr, or tuples of them)."""
    if hasattr(value, "eqns"):
        yield value
    elif hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
        yield value.jaxpr
    elif isinstance(value, tuple | list):
        for item in value:
            yield from _sub_jaxprs(item)


def _dot_flops(eqn: Any) -> float:
    (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval.shape
    rhs = eqn.invars[1].aval.shape
    batch = math.prod(lhs[d] for d in lhs_batch)
    contract = math.prod(lhs[d] for d in lhs_contract)
    lhs_free = math.prod(n for d, n in enumerate(lhs) if d not in lhs_contract + lhs_batch)
    rhs_free = math.prod(n for d, n in enumerate(rhs) if d not in rhs_contract + rhs_batch)
    return 2.0 * batch * contract * lhs_free * rhs_free


def _conv_flops(eqn: Any) -> float:
    out = eqn.outvars[0].aval.shape
    rhs = eqn.invars[1].aval.shape
    rhs_spec = eqn.params["dimension_numbers"].rhs_spec  # (out ch, in ch, *spatial)
    in_per_group = rhs[rhs_spec[1]]
    window = math.prod(rhs[d] for d in rhs_spec[2:])
    return 2.0 * math.prod(out) * in_per_group * window


def _count_jaxpr(jaxpr: Any, multiplier: float) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += multiplier * _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += multiplier * _conv_flops(eqn)
        elif name == "scan":
            total += _count_jaxpr(eqn.params["jaxpr"].jaxpr, multiplier * eqn.params["length"])
        elif name == "cond":
            branches = [_count_jaxpr(j, multiplier) for j in _sub_jaxprs(eqn.params["branches"])]
            total += max(branches, default=0.0)
        else:
            # pjit, custom_jvp/vjp calls, remat, while (trip count unknown: counted once).
            for value in eqn.params.values():
                for sub in _sub_jaxprs(value):
                    total += _count_jaxpr(sub, multiplier)
    return total


def jaxpr_flops(closed_jaxpr: Any) -> float:
    """Matmul + convolution FLOPs of a traced function, scan bodies times their length.

    Args:
        closed_jaxpr: ``jax.make_jaxpr(fn)(*args)``.

    Returns:
        2 * multiply-adds of every ``dot_general`` and ``conv_general_dilated`` (element-wise
        ops, reductions and transcendental functions are not counted).
    """
    return _count_jaxpr(closed_jaxpr.jaxpr, 1.0)


# ------------------------------------------------------------------------------------ peak


def matmul_peak(size: int = PEAK_SIZE, repeats: int | None = None) -> float:
    """FLOP/s of a jitted float32 ``size x size @ size x size`` ``jnp.dot`` (median of repeats).

    Measured once per process and size (cached), so every line of a run shares it.
    """
    return _matmul_peak(size, PEAK_REPEATS["value"] if repeats is None else repeats)


@functools.lru_cache(maxsize=4)
def _matmul_peak(size: int, repeats: int) -> float:
    key_a, key_b = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(key_a, (size, size), jnp.float32)
    b = jax.random.normal(key_b, (size, size), jnp.float32)
    dot = jax.jit(jnp.dot)
    block(dot(a, b))  # compile
    block(dot(a, b))  # warm
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(dot(a, b))
        times.append(time.perf_counter() - t0)
    return 2.0 * size**3 / float(np.median(times))


# ----------------------------------------------------------------------------- environment


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@functools.lru_cache(maxsize=1)
def _static_env() -> dict[str, Any]:
    devices = jax.devices()
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        affinity = None
    return {
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind if devices else None,
        "device_count": len(devices),
        "cpu_count": os.cpu_count(),
        "affinity_cores": affinity,
        "cpu_model": cpu_info()["model"],
        "hostname": platform.node(),
        "python": sys.version.split()[0],
        "git_commit": commit,
        "git_dirty": bool(status) if status is not None else None,
    }


def env_info() -> dict[str, Any]:
    """Versions, device, cores, commit (static) plus the date and load average (now)."""
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        **_static_env(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "load_avg": load,
    }


# --------------------------------------------------------------------------------- records


def record(
    name: str,
    config: dict[str, Any],
    timing: dict[str, Any] | None = None,
    *,
    items: float | None = None,
    unit: str | None = None,
    peak: float | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Builds one JSON line.

    Args:
        name: benchmark/configuration name, e.g. ``"train_step/full"``.
        config: the configuration (sizes, preset, task...).
        timing: output of :func:`time_jitted` or a dict with compile_s, median_s, iqr_s and
            optionally flops / flops_jaxpr / first_call_s / min_s.
        items: items processed per timed call (throughput = items / median_s).
        unit: what an item is, e.g. ``"updates/s"``.
        peak: the matmul peak (default: :func:`matmul_peak` measured now).
        **extra: further fields.

    Returns:
        A dict with every field of :data:`REQUIRED_FIELDS`.
    """
    timing = {k: v for k, v in (timing or {}).items() if k not in ("output", "compiled")}
    median = timing.get("median_s")
    peak = matmul_peak() if peak is None else peak
    throughput = items / median if items is not None and median else None
    flops = timing.get("flops")
    achieved = flops / median if flops is not None and median else None
    out: dict[str, Any] = {
        "name": name,
        "config": config,
        "compile_s": timing.get("compile_s"),
        "first_call_s": timing.get("first_call_s"),
        "median_s": median,
        "iqr_s": timing.get("iqr_s"),
        "min_s": timing.get("min_s"),
        "throughput": throughput,
        "throughput_unit": unit,
        "flops": flops,
        "achieved_flops_per_s": achieved,
        "matmul_peak_flops_per_s": peak,
        "peak_fraction": achieved / peak if achieved is not None and peak else None,
    }
    flops_jaxpr = timing.get("flops_jaxpr")
    if flops_jaxpr is not None:
        achieved_jaxpr = flops_jaxpr / median if median else None
        out["flops_jaxpr"] = flops_jaxpr
        out["achieved_flops_per_s_jaxpr"] = achieved_jaxpr
        out["peak_fraction_jaxpr"] = achieved_jaxpr / peak if achieved_jaxpr and peak else None
    for key, value in timing.items():
        out.setdefault(key, value)
    out.update(extra)
    out.update(env_info())
    return out


def skipped(name: str, config: dict[str, Any], reason: str) -> dict[str, Any]:
    """A line for a configuration that could not be measured, saying why (every field None)."""
    out = {key: None for key in TIMING_FIELDS}
    out.update({"name": name, "config": config, "skipped": reason})
    out.update(env_info())
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def emit(line: dict[str, Any], out: Path | None = None) -> dict[str, Any]:
    """Prints one JSON line (flushed) and appends it to ``out`` if given; returns it."""
    text = json.dumps(_jsonable(line), sort_keys=False)
    print(text, flush=True)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("a") as f:
            f.write(text + "\n")
    return line


def read_lines(path: Path) -> list[dict[str, Any]]:
    """The JSON lines of a results file (lines that are not JSON objects are skipped)."""
    records = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if value == 0:
            return "0"
        if abs(value) >= 1e4 or abs(value) < 1e-3:
            return f"{value:.{digits}g}"
        return f"{value:.{digits}g}" if abs(value) < 1 else f"{value:.{digits + 1}g}"
    return str(value)


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of results lines (name, config, times, throughput, FLOPs, peak share)."""
    header = (
        "| name | config | compile s | median s | IQR s | throughput | XLA GFLOP | "
        "peak % (XLA) | peak % (jaxpr) | note |"
    )
    rows = [header, "|" + "---|" * 10]
    for r in records:
        config = ", ".join(f"{k}={v}" for k, v in (r.get("config") or {}).items())
        throughput = r.get("throughput")
        unit = r.get("throughput_unit") or ""
        flops = r.get("flops")
        peak = r.get("peak_fraction")
        peak_jaxpr = r.get("peak_fraction_jaxpr")
        rows.append(
            "| "
            + " | ".join(
                [
                    str(r.get("name")),
                    config,
                    _fmt(r.get("compile_s")),
                    _fmt(r.get("median_s")),
                    _fmt(r.get("iqr_s")),
                    f"{_fmt(throughput)} {unit}" if throughput is not None else "-",
                    _fmt(flops / 1e9) if flops is not None else "-",
                    _fmt(100 * peak, 2) if peak is not None else "-",
                    _fmt(100 * peak_jaxpr, 2) if peak_jaxpr is not None else "-",
                    str(r.get("skipped") or r.get("note") or ""),
                ]
            )
            + " |"
        )
    return "\n".join(rows)
