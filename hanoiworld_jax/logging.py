"""Metrics to JSONL and TensorBoard event files, and the run's ``meta.json`` (host).

Each record is one JSON line ``{"step": ..., "kind": ..., <name>: <float>, ...}`` appended and
flushed at once, so a killed run keeps every record written before the kill. A resumed run
appends to the same file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def _to_float(value: Any) -> float | None:
    try:
        number = float(np.asarray(value))
    except (TypeError, ValueError):
        return None
    return number


class MetricsLogger:
    """Appends metric records to ``<run_dir>/metrics.jsonl`` and to TensorBoard under ``tb/``."""

    def __init__(self, run_dir: str | Path, *, tensorboard: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / "metrics.jsonl"
        self._file = open(self.path, "a")
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"))

    def write(self, step: int, metrics: Mapping[str, Any], *, kind: str = "train") -> None:
        """Writes one record; non-numeric values are dropped, non-finite ones kept as null."""
        record: dict[str, Any] = {"step": int(step), "kind": kind, "time": time.time()}
        for name, value in metrics.items():
            number = _to_float(value)
            if number is None:
                continue
            record[name] = number if math.isfinite(number) else None
            if self._tb is not None and math.isfinite(number):
                self._tb.add_scalar(f"{kind}/{name}", number, int(step))
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(path: str | Path, kind: str | None = None) -> list[dict[str, Any]]:
    """Reads a metrics.jsonl, skipping a torn last line (a kill mid-write)."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if kind is None or record.get("kind") == kind:
            records.append(record)
    return records


def git_commit(cwd: str | Path | None = None) -> str | None:
    """The current git commit of the source tree, or None outside a checkout.

    Read from ``.git`` directly: spawning ``git`` would fork a process that already runs JAX's
    threads (JAX warns that this may deadlock). In a linked worktree (``git worktree add``)
    ``.git`` is a file naming the worktree's git directory, whose ``commondir`` holds the refs.
    """
    root = Path(cwd) if cwd is not None else Path(__file__).resolve().parent.parent
    git = root / ".git"
    try:
        if git.is_file():
            line = git.read_text().strip()
            if not line.startswith("gitdir: "):
                return None
            git = (root / line[len("gitdir: ") :]).resolve()
        common = git
        if (git / "commondir").exists():
            common = (git / (git / "commondir").read_text().strip()).resolve()
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head or None
        ref = head[5:]
        for base in (git, common):
            if (base / ref).exists():
                return (base / ref).read_text().strip() or None
        for line in (common / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


CPU_FEATURES = ("avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile")
"""The instruction-set flags recorded with a run: XLA compiles for the host's, so two machines
with different ones round differently, and an RL run diverges from the first differing bit."""


def cpu_info() -> dict[str, Any]:
    """``{"model": the CPU's model name or None, "features": the flags of CPU_FEATURES it has}``
    (read from /proc/cpuinfo; elsewhere the model from ``platform`` and no flags)."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model is None:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        model = platform.processor() or None
    return {"model": model, "features": [f for f in CPU_FEATURES if f in flags]}


def run_meta() -> dict[str, Any]:
    """Versions, git commit and device of this process, for ``meta.json``."""
    import jax

    import hanoiworld_jax

    versions = {"python": sys.version.split()[0], "hanoiworld_jax": hanoiworld_jax.__version__}
    for name in ("jax", "jaxlib", "flax", "optax", "orbax.checkpoint", "numpy", "gymnasium"):
        try:
            module = __import__(name, fromlist=["__version__"])
            versions[name] = getattr(module, "__version__", "?")
        except ImportError:
            continue
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("highway-env", "orbax-checkpoint"):
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:
            continue
    devices = jax.devices()
    return {
        "versions": versions,
        "git_commit": git_commit(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind if devices else None,
        "cpu_count": os.cpu_count(),
        # Runs reproduce bit for bit on one machine, not across CPUs (CPU_FEATURES says why).
        "cpu": cpu_info(),
        "platform": platform.platform(),
        "argv": sys.argv,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def config_to_dict(cfg: Any) -> Any:
    """A (nested) dataclass config as plain JSON data; paths become strings."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, Mapping):
        return {str(k): config_to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, list | tuple):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Writes JSON through a temp file + rename, so a kill never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)
