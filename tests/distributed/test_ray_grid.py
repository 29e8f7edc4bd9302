"""The paper grid on Ray (host): the same records as the process pool, failures as records, and
one real smoke grid through ``train``.

The stand-in workers are module-level functions (a Ray worker imports them by name); they write
what a finished run leaves (``eval/summary.json``), or raise, or kill their worker process.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import pytest
import ray

from hanoiworld_jax import grid

pytestmark = [pytest.mark.xdist_group("ray")]

# pytest imports this module as `distributed.test_ray_grid` (tests/ on sys.path), a name a Ray
# worker cannot import: ship the stand-ins by value instead.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

BUDGET = grid.Budget(
    tasks=("highway-fast", "merge-fast"), preset="debug", env_steps={"*": 40}, eval_episodes=1,
    seeds=(0, 1),
)  # fmt: skip


def fake_run(spec, budget, out, encoder):
    """A finished run (``eval/summary.json``, ``timings.json``), except vqvae on merge-fast,
    which fails."""
    ok = not (spec.agent == "vqvae" and spec.task == "merge-fast")
    if ok:
        (spec.run_dir(Path(out)) / "eval").mkdir(parents=True, exist_ok=True)
        (spec.run_dir(Path(out)) / "eval" / "summary.json").write_text("{}")
        (spec.run_dir(Path(out)) / "timings.json").write_text("{}")
    # The encoder is in the record: the test checks that each HanoiWorld run got its task's.
    encoder = grid.pick_bundle(spec, encoder)
    record = {**dataclasses.asdict(spec), "ok": ok, "encoder": encoder, "wall_s": 0.0}
    return record if ok else {**record, "error": "ValueError: diverged"}


def fake_encoder(task, budget, head_objective="masked", variants=("trained",)):
    return {v: f"/encoders/{task}" + ("" if v == "trained" else f"/{v}") for v in variants}


def chaotic_run(spec, budget, out, encoder):
    """Raises for one cell, kills its worker once for another and always for a third."""
    tries = Path(out) / f"{spec.agent}_{spec.task}_{spec.seed}.tries"
    with tries.open("a") as f:
        f.write("x")
    cell = (spec.agent, spec.task, spec.seed)
    if cell == ("vqvae", "highway-fast", 0):
        raise RuntimeError("boom")
    if cell == ("vqvae", "highway-fast", 1) and tries.read_text() == "x":
        os._exit(1)  # a lost worker (or node): retried once, and the retry finishes
    if cell == ("dreamerv3", "highway-fast", 1):
        os._exit(1)  # dies on every try
    return fake_run(spec, budget, out, encoder)


def chaotic_encoder(task, budget, head_objective="masked", variants=("trained",)):
    if task == "merge-fast":
        raise RuntimeError("no frames")
    return fake_encoder(task, budget, head_objective, variants)


def _finish(out: Path, spec: grid.RunSpec) -> None:
    """What a finished run leaves that the grid reads (archive.FINISHED_FILES)."""
    (spec.run_dir(out) / "eval").mkdir(parents=True)
    (spec.run_dir(out) / "eval" / "summary.json").write_text("{}")
    (spec.run_dir(out) / "timings.json").write_text("{}")


def test_run_grid_ray__same_records_and_lines_as_the_process_pool(ray_local, tmp_path, capsys):
    finished = grid.RunSpec("dreamerv3", "merge-fast", 0)
    outputs = {}
    for backend in ("process", "ray"):
        out = tmp_path / backend
        _finish(out, finished)
        records = grid.run_grid(
            BUDGET, out, jobs=1, backend=backend, run_fn=fake_run, encoder_fn=fake_encoder
        )
        status = json.loads((out / "grid_status.json").read_text())
        outputs[backend] = (records, status, sorted(capsys.readouterr().out.splitlines()))
    records, status, lines = outputs["ray"]
    assert outputs["process"] == outputs["ray"]
    assert status == records and len(lines) == len(records) == 3 * 2 * 2 - 1  # one was done
    assert dataclasses.astuple(finished) not in {
        (r["agent"], r["task"], r["seed"]) for r in records
    }
    assert [r["encoder"] for r in records if r["agent"] == "hanoiworld"] == [
        "/encoders/highway-fast", "/encoders/highway-fast", "/encoders/merge-fast",
        "/encoders/merge-fast",
    ]  # fmt: skip
    assert {r["encoder"] for r in records if r["agent"] != "hanoiworld"} == {None}
    assert sum(not r["ok"] for r in records) == 2
    assert "vqvae      merge-fast       seed 0: FAILED (ValueError: diverged) in 0 s" in lines
    # Rerun: the finished runs are skipped, the two failed ones are tried again.
    again = grid.run_grid(
        BUDGET, tmp_path / "ray", backend="ray", run_fn=fake_run, encoder_fn=fake_encoder
    )
    assert [(r["agent"], r["task"], r["seed"]) for r in again] == [
        ("vqvae", "merge-fast", 0),
        ("vqvae", "merge-fast", 1),
    ]


def test_run_grid_ray__raising_dying_and_encoderless_runs_are_failure_records(ray_local, tmp_path):
    records = grid.run_grid(
        BUDGET, tmp_path, backend="ray", run_fn=chaotic_run, encoder_fn=chaotic_encoder
    )
    by_cell = {(r["agent"], r["task"], r["seed"]): r for r in records}
    assert len(by_cell) == 12 and json.loads((tmp_path / "grid_status.json").read_text()) == records
    raised = by_cell["vqvae", "highway-fast", 0]
    assert not raised["ok"] and raised["error"] == "RuntimeError: boom"
    error_file = grid.RunSpec("vqvae", "highway-fast", 0).run_dir(tmp_path) / "error.txt"
    assert "boom" in error_file.read_text()  # the remote traceback, where _run_one puts its own
    retried = by_cell["vqvae", "highway-fast", 1]
    assert retried["ok"] and (tmp_path / "vqvae_highway-fast_1.tries").read_text() == "xx"
    died = by_cell["dreamerv3", "highway-fast", 1]
    assert not died["ok"] and died["error"].startswith("WorkerCrashedError")
    assert (tmp_path / "dreamerv3_highway-fast_1.tries").read_text() == "xx"  # max_retries 1
    # merge-fast's encoder failed: its HanoiWorld runs never ran; highway-fast's did.
    for seed in BUDGET.seeds:
        failed = by_cell["hanoiworld", "merge-fast", seed]
        assert failed["error"] == "encoder job of merge-fast failed: RuntimeError: no frames"
        assert not (tmp_path / f"hanoiworld_merge-fast_{seed}.tries").exists()
        assert by_cell["hanoiworld", "highway-fast", seed]["encoder"] == "/encoders/highway-fast"
    # Those four, and fake_run's own two failures (vqvae on merge-fast); the others went on.
    assert sum(not r["ok"] for r in records) == 4 + 2


def test_run_grid_ray__smoke_grid_trains_reports_and_skips_when_rerun(ray_local, tmp_path):
    # vqvae: no encoder stage (HanoiWorld trains one first), the cheapest agent through the real
    # `train`. One seed of the smoke budget: a run costs ~50 s here, the two seeds side by side
    # on 2 loaded cores ~85 s.
    budget = dataclasses.replace(grid.BUDGETS["smoke"], seeds=(0,))
    records = grid.run_grid(budget, tmp_path, agents=("vqvae",), backend="ray")
    assert [r["ok"] for r in records] == [True] * len(budget.seeds), records
    grid.write_report("smoke", tmp_path, agents=("vqvae",))
    for name in ("results.md", "results.json", "learning_curves.png"):
        assert (tmp_path / name).stat().st_size > 0
    results = json.loads((tmp_path / "results.json").read_text())["results"]
    assert results["vqvae"]["highway-fast"]["seeds"] == list(budget.seeds)
    assert grid.run_grid(budget, tmp_path, agents=("vqvae",), backend="ray") == []


def test_run_grid__rejects_unknown_backend_and_ray_options_without_ray(tmp_path):
    with pytest.raises(ValueError, match="unknown backend 'nope'; choose from"):
        grid.run_grid(BUDGET, tmp_path, backend="nope", run_fn=fake_run)
    with pytest.raises(ValueError, match="backend='ray'"):
        grid.run_grid(BUDGET, tmp_path, ray_address="auto", run_fn=fake_run)
    with pytest.raises(ValueError, match="unknown agent"):  # before any cluster starts
        grid.run_grid(BUDGET, tmp_path, agents=("ppo",), backend="ray", run_fn=fake_run)
    assert not list(tmp_path.iterdir())
