"""Where a profiled step's time goes: the XLA ops of a ``jax.profiler`` trace, summed.

    python -m benchmarks.profile_summary /tmp/prof/train_step_full [--top 25] [--steps 3]

Reads the newest ``*.trace.json.gz`` under the directory (written by ``bench_train_step
--profile DIR``), keeps the complete events ("ph": "X") of the XLA executor threads, and
prints per op kind (dot / convolution / fusion / copy / while / ...) and per op name the total
milliseconds per step, the share of all op time and the call count. The op time of the threads
is summed: on 2 cores it can exceed wall time when XLA runs ops in parallel.

With the optimised HLO beside the trace (``hlo.txt``, written by ``bench_train_step
--profile``), ops are also grouped by *part*: the first Flax module in the op's name stack
(``RSSMNet``, ``TwoHotHead``, ``Actor``, ...; "no module" for losses, optimiser and glue),
whether it is the forward pass of a differentiated function (``jvp``), its backward pass
(``transpose``) or a no-gradient computation, and whether it runs inside a ``lax.scan``
(``while`` body).
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
from collections import defaultdict
from pathlib import Path


def newest_trace(directory: Path) -> Path:
    traces = sorted(Path(directory).rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not traces:
        raise FileNotFoundError(
            f"no *.trace.json.gz under {directory}; run `python -m benchmarks.bench_train_step "
            "--profile DIR` first"
        )
    return traces[-1]


def op_kind(name: str) -> str:
    """A coarse class of an XLA op from its HLO name (``dot.12`` -> ``dot``,
    ``loop_add_fusion.3`` -> ``fusion (loop)``)."""
    base = re.sub(r"[.\d]+$", "", name)
    if "fusion" in base:
        for kind in ("loop", "input", "output", "kLoop", "kInput", "kOutput"):
            if base.startswith(kind):
                return f"fusion ({kind.removeprefix('k').lower()})"
        return "fusion"
    return base or name


SKIP = ("ThunkExecutor", "SlinkyThreadPool", "end: ")
"""Envelope and bookkeeping events: not ops."""


def _part_label(op_name: str) -> str:
    module = re.search(r"/(?:jvp\(|transpose\()*([A-Z][A-Za-z0-9]+)[./)]", op_name)
    where = module.group(1) if module else "no module"
    if "transpose(" in op_name:
        kind = "backward"
    elif "jvp(" in op_name:
        kind = "forward (grad)"
    else:
        kind = "no grad"
    scan = " [scan]" if "while/body" in op_name else ""
    return f"{where}: {kind}{scan}"


def hlo_parts(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> part label from its ``metadata={op_name=...}``.

    A fusion is labelled by the first dot or convolution inside its fused computation (its
    root is often a reduce or an add whose name says little), else by its own metadata.
    """
    instr = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name="([^"]+)"', re.M)
    # The first dot/convolution of every fused computation.
    heavy: dict[str, str] = {}
    current = None
    for line in hlo_text.splitlines():
        head = re.match(r"^%?(fused_computation[\w.\-]*|[\w.\-]*fusion[\w.\-]*) ", line)
        if head and "{" in line:
            current = head.group(1)
            continue
        if current and current not in heavy and (" dot(" in line or " convolution(" in line):
            found = re.search(r'op_name="([^"]+)"', line)
            if found:
                heavy[current] = found.group(1)
        if line.startswith("}"):
            current = None
    parts = {}
    for line in hlo_text.splitlines():
        match = instr.match(line)
        if not match:
            continue
        name, op_name = match.groups()
        calls = re.search(r"calls=%?([\w.\-]+)", line)
        if calls and calls.group(1) in heavy:
            op_name = heavy[calls.group(1)]
        parts[name] = _part_label(op_name)
    return parts


def summarize(
    trace_path: Path, steps: int, parts: dict[str, str] | None = None
) -> tuple[dict, dict, float]:
    with gzip.open(trace_path, "rt") as fh:
        trace = json.load(fh)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    threads = {}
    for ev in events:
        if ev.get("ph") == "M" and ev.get("name") == "thread_name":
            threads[(ev["pid"], ev["tid"])] = ev["args"]["name"]
    by_name: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    by_kind: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    total = 0.0
    for ev in events:
        if ev.get("ph") != "X" or "dur" not in ev:
            continue
        thread = threads.get((ev.get("pid"), ev.get("tid")), "")
        # Keep XLA's op-level events; drop Python/host frames and the whole-program envelope.
        if "python" in thread.lower() or ev["name"].startswith(
            ("$", "PjitFunction", "jit_") + SKIP
        ):
            continue
        dur = ev["dur"] / 1000.0 / steps  # ms per step
        by_name[ev["name"]][0] += dur
        by_name[ev["name"]][1] += 1
        kind = parts.get(ev["name"], "unnamed") if parts else op_kind(ev["name"])
        by_kind[kind][0] += dur
        by_kind[kind][1] += 1
        total += dur
    return by_kind, by_name, total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("directory", type=Path)
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--steps", type=int, default=3, help="profiled steps in the trace")
    args = parser.parse_args(argv)
    path = newest_trace(args.directory)
    by_kind, by_name, total = summarize(path, args.steps)
    print(f"trace {path}\nop time per step (summed over threads): {total:.1f} ms\n")
    print(f"{'kind':44s} {'ms/step':>9s} {'share':>6s} {'calls':>7s}")
    for kind, (ms, n) in sorted(by_kind.items(), key=lambda kv: -kv[1][0])[: args.top]:
        print(f"{kind:44s} {ms:9.1f} {100 * ms / total:5.1f}% {n / args.steps:7.0f}")
    hlo = sorted(Path(args.directory).rglob("hlo.txt"))
    if hlo:
        by_part, _, _ = summarize(path, args.steps, hlo_parts(hlo[-1].read_text()))
        print(f"\n{'part (module: pass [scan])':44s} {'ms/step':>9s} {'share':>6s} {'calls':>7s}")
        for part, (ms, n) in sorted(by_part.items(), key=lambda kv: -kv[1][0])[: args.top]:
            print(f"{part:44s} {ms:9.1f} {100 * ms / total:5.1f}% {n / args.steps:7.0f}")
    print(f"\n{'op':60s} {'ms/step':>9s} {'share':>6s} {'calls':>7s}")
    for name, (ms, n) in sorted(by_name.items(), key=lambda kv: -kv[1][0])[: args.top]:
        print(f"{name[:60]:60s} {ms:9.1f} {100 * ms / total:5.1f}% {n / args.steps:7.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
