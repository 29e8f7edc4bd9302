"""Metrics JSONL/TensorBoard logging, run metadata and report plots."""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hanoiworld_jax.logging import (
    CPU_FEATURES,
    MetricsLogger,
    config_to_dict,
    git_commit,
    read_metrics,
    run_meta,
    write_json_atomic,
)
from hanoiworld_jax.report import plot_metric_grid, plot_returns, smooth


def test_metrics_logger__appends_records_and_skips_torn_line(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        logger.write(1, {"loss/model": np.float32(2.5), "note": "x", "bad": float("nan")})
        logger.write(2, {"loss/model": 1.5}, kind="eval")
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 3, "loss')  # a kill mid-write
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records] == [1, 2]
    assert records[0]["loss/model"] == 2.5 and records[0]["bad"] is None
    assert "note" not in records[0]
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl", kind="eval")] == [2]
    assert any((tmp_path / "tb").iterdir())


def test_run_meta__names_versions_and_device():
    meta = run_meta()
    assert meta["backend"] in ("cpu", "gpu", "tpu")
    assert "jax" in meta["versions"] and "flax" in meta["versions"]
    assert set(meta["cpu"]) == {"model", "features"}
    assert set(meta["cpu"]["features"]) <= set(CPU_FEATURES)
    if Path("/proc/cpuinfo").exists() and platform.machine() == "x86_64":  # as on CI
        assert meta["cpu"]["model"] and "avx" in meta["cpu"]["features"]


def test_config_to_dict__nested_dataclasses_and_paths(tmp_path):
    @dataclass(frozen=True)
    class Inner:
        path: Path = Path("a/b")

    @dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        sizes: tuple[int, ...] = (1, 2)

    data = config_to_dict(Outer())
    assert data == {"inner": {"path": "a/b"}, "sizes": [1, 2]}
    write_json_atomic(tmp_path / "c.json", data)
    assert json.loads((tmp_path / "c.json").read_text()) == data


def test_smooth__trailing_mean_by_hand():
    np.testing.assert_allclose(smooth([1.0, 3.0, 5.0, 7.0], 2), [1.0, 2.0, 4.0, 6.0])


def test_plots__write_pngs(tmp_path):
    records = [{"step": i, "loss/a": 1.0 / (i + 1)} for i in range(10)]
    grid = plot_metric_grid(records, ["loss/a", "loss/missing"], tmp_path / "g.png", window=3)
    curve = plot_returns(
        {"agent": (list(range(10)), list(range(10)))}, tmp_path / "r.png", references={"idle": 3.0}
    )
    assert grid.stat().st_size > 1000 and curve.stat().st_size > 1000


def test_git_commit__reads_a_checkout_a_linked_worktree_and_packed_refs(tmp_path):
    """A run's meta names its commit also when the code runs from a ``git worktree`` (where
    ``.git`` is a file), and is None outside a checkout."""
    import subprocess

    def git(*args, cwd=tmp_path / "repo"):
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True)
        return out.stdout.strip()

    (tmp_path / "repo").mkdir()
    git("init", "-q")
    (tmp_path / "repo" / "f").write_text("x")
    git("add", "f")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    head = git("rev-parse", "HEAD")
    assert git_commit(tmp_path / "repo") == head
    git("worktree", "add", "-q", "--detach", str(tmp_path / "wt"), "HEAD")
    assert (tmp_path / "wt" / ".git").is_file()
    assert git_commit(tmp_path / "wt") == head
    git("worktree", "add", "-q", "-b", "side", str(tmp_path / "wt2"), "HEAD")
    git("pack-refs", "--all")  # the branch's ref now lives only in the common packed-refs
    assert git_commit(tmp_path / "wt2") == head
    assert git_commit(tmp_path / "elsewhere") is None
