"""The paper grid: scheduling (with a stand-in for training), aggregation and the tables."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hanoiworld_jax import grid
from hanoiworld_jax.training.config import RUN_PRESETS

BUDGET = grid.Budget(
    tasks=("highway-fast", "merge-fast"), preset="debug", env_steps={"*": 40}, eval_episodes=2,
    seeds=(0, 1),
)  # fmt: skip


def fake_run(spec, budget, out, encoder):
    """Writes what a finished run leaves: eval episodes, metrics, timings."""
    run_dir = spec.run_dir(Path(out))
    (run_dir / "eval").mkdir(parents=True, exist_ok=True)
    crashed = spec.agent == "dreamerv3"
    episodes = [
        {"crashed": crashed, "reward_paper": 10.0 * spec.seed + i, "mean_speed": 20.0,
         "success": not crashed}
        for i in range(budget.eval_episodes)
    ]  # fmt: skip
    (run_dir / "eval" / "episodes.jsonl").write_text("\n".join(map(json.dumps, episodes)) + "\n")
    (run_dir / "eval" / "summary.json").write_text("{}")
    metrics = [{"kind": "episode", "step": s, "return": float(s)} for s in (5, 20, 35)]
    (run_dir / "metrics.jsonl").write_text("\n".join(map(json.dumps, metrics)) + "\n")
    (run_dir / "timings.json").write_text(json.dumps({"collect": 1.0, "train": 2.0}))
    assert (encoder is not None) == (spec.agent == "hanoiworld")
    assert grid.pick_bundle(spec, encoder) in (None, f"/encoders/{spec.task}")
    return {**vars(spec), "ok": spec.task != "merge-fast" or spec.agent != "vqvae", "error": "x",
            "wall_s": 0.0}  # fmt: skip


def fake_encoder(task, budget, head_objective="masked", variants=("trained",)):
    return {v: f"/encoders/{task}" + ("" if v == "trained" else f"/{v}") for v in variants}


def test_run_grid__runs_every_cell_once_and_skips_finished(tmp_path):
    records = grid.run_grid(BUDGET, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    assert len(records) == 3 * 2 * 2
    assert sum(not r["ok"] for r in records) == 2  # reported, the others went on
    assert json.loads((tmp_path / "grid_status.json").read_text()) == records
    again = grid.run_grid(BUDGET, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    assert again == []  # everything finished: nothing is rerun


def test_collect_results_and_tables(tmp_path):
    grid.run_grid(BUDGET, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    results = grid.collect_results(BUDGET, tmp_path)
    cell = results["hanoiworld"]["highway-fast"]
    assert cell["seeds"] == [0, 1] and cell["episodes"] == 4
    # rewards 0, 1 (seed 0) and 10, 11 (seed 1): pooled mean 5.5, per-seed 0.5 and 10.5
    assert cell["reward_paper"]["mean"] == pytest.approx(5.5)
    assert cell["reward_paper"]["std"] == pytest.approx(np.std([0, 1, 10, 11]))
    assert cell["reward_paper"]["per_seed"] == [0.5, 10.5]
    assert results["dreamerv3"]["merge-fast"]["collision_rate"]["mean"] == 1.0
    floors = tmp_path / "floors.json"
    floor = {
        "task": "highway-fast",
        "policy": "idle",
        "reward_mode": "paper",
        "collision_rate": {"mean": 0.96, "std": 0.2},
        "reward_paper": {"mean": 25.3, "std": 9.0},
    }
    floors.write_text(json.dumps([floor]))
    path = grid.write_report("smoke", tmp_path, floors_path=floors)
    assert path.exists() and (tmp_path / "learning_curves.png").stat().st_size > 0
    table = grid.markdown_tables(results, BUDGET, grid.load_floors(floors, BUDGET.tasks))
    assert "| hanoiworld | 0.000 ± 0.000 (seeds 0.000 / 0.000) |" in table
    assert "5.50 ± 5.02 (seeds 0.50 / 10.50)" in table
    assert "| floor: idle | 0.960 ± 0.200 | – |" in table
    # Published numbers are labelled and sit under the fast variant of their task.
    assert "| *published: hanoiworld* | 0.200 ± 0.400 | 0.970 ± 0.170 |" in table


def test_budgets__paper_uses_the_papers_step_budgets():
    paper = grid.BUDGETS["paper"]
    assert paper.steps_for("hanoiworld") == 5000 and paper.steps_for("vqvae") == 100_000
    assert paper.eval_episodes == 100 and paper.tasks == ("highway", "merge", "roundabout")
    cpu = grid.BUDGETS["cpu"]
    assert len({cpu.steps_for(a) for a in grid.AGENTS}) == 1  # equal for every agent
    assert len(cpu.seeds) >= 3 and len(cpu.seeds) * cpu.eval_episodes >= 100
    # The learning issue's tables: the quick and long presets' own schedules, 3 seeds x 50
    # episodes; long is quick's networks with its world model at lr 3e-4.
    for name in ("quick", "long"):
        budget = grid.BUDGETS[name]
        config = grid.train_config(grid.RunSpec("hanoiworld", "merge-fast", 1), budget, Path("g"))
        schedule, preset = config.schedule, RUN_PRESETS[name]
        assert (schedule.env_steps, schedule.train_ratio) == (preset.env_steps, preset.train_ratio)
        assert schedule.eval_every == preset.eval_every > 0
        assert budget.seeds == (0, 1, 2) and budget.eval_episodes == 50
    spec = grid.RunSpec("hanoiworld", "highway-fast", 0)
    long_agent = grid.train_config(spec, grid.BUDGETS["long"], Path("g")).agent_settings()
    quick_agent = grid.train_config(spec, grid.BUDGETS["quick"], Path("g")).agent_settings()
    assert long_agent.world_model.lr == 3e-4 and quick_agent.world_model.lr == 1e-3
    assert dataclasses.replace(long_agent.world_model, lr=1e-3) == quick_agent.world_model
    assert long_agent.actor_critic == quick_agent.actor_critic
    # long's curve selects its checkpoint: twice quick's curve episodes, the rest quick's.
    long_run, quick_run = RUN_PRESETS["long"], RUN_PRESETS["quick"]
    assert long_run.curve_episodes == 10 and quick_run.curve_episodes == 5
    assert (
        dataclasses.replace(
            long_run,
            agent_size="quick",
            env_steps=4000,
            train_ratio=128.0,
            curve_episodes=5,
            terminal_fraction=0.5,
        )
        == quick_run
    )


def test_run_grid__rejects_unknown_agent(tmp_path):
    with pytest.raises(ValueError, match="unknown agent"):
        grid.run_grid(BUDGET, tmp_path, agents=("ppo",), run_fn=fake_run)


def test_run_one__leaves_a_run_that_a_live_process_trains(tmp_path):
    """A run directory without checkpoints is restarted afresh, but never under a live writer."""
    import multiprocessing

    from hanoiworld_jax.grid import BUDGETS, RunSpec, _run_one

    spec = RunSpec("hanoiworld", "highway-fast", 0)
    run_dir = spec.run_dir(tmp_path)
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.jsonl").write_text("{}\n")
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(run_dir), ready, stop))
    holder.start()
    try:
        assert ready.wait(60)
        status = _run_one(spec, BUDGETS["smoke"], str(tmp_path), None)
    finally:
        stop.set()
        holder.join(30)
    assert not status["ok"] and "is being trained by" in status["error"]
    assert (run_dir / "metrics.jsonl").exists()


def _hold_lock(run_dir, ready, stop):
    from hanoiworld_jax.runlock import RunLock

    with RunLock(run_dir):
        ready.set()
        stop.wait(60)


def test_collect_results__selected_checkpoints_have_their_own_rows_and_bar(tmp_path):
    grid.run_grid(BUDGET, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    runs = [grid.RunSpec("hanoiworld", "highway-fast", s).run_dir(tmp_path) for s in (0, 1)]
    good = [{"crashed": False, "reward_paper": 90.0, "mean_speed": 20.0, "success": True}] * 2
    (runs[0] / "eval_selected").mkdir()
    (runs[0] / "eval_selected" / "episodes.jsonl").write_text(
        "\n".join(map(json.dumps, good)) + "\n"
    )
    for run_dir in runs:
        (run_dir / "selected").mkdir()
    # Seed 1's selected checkpoint is its final one (no eval_selected/): eval/'s records count.
    cell = grid.collect_results(BUDGET, tmp_path)["hanoiworld (selected)"]["highway-fast"]
    assert cell["reward_paper"]["per_seed"] == [90.0, 10.5]
    results = grid.collect_results(BUDGET, tmp_path)
    assert "merge-fast" not in results["hanoiworld (selected)"]  # no run there has selected/
    table = grid.markdown_tables(results, BUDGET)
    assert "| hanoiworld (selected) | 0.000 ± 0.000 (seeds 0.000 / 0.000) | – |" in table
    bar_rows = table.split("**Learning bar**")[1]
    assert "| hanoiworld (selected) | not met (seeds 0/1; bar 81.84) | – |" in bar_rows
    (runs[1] / "eval_selected").mkdir()
    (runs[1] / "eval_selected" / "episodes.jsonl").write_text(
        "\n".join(map(json.dumps, good)) + "\n"
    )
    table = grid.markdown_tables(grid.collect_results(BUDGET, tmp_path), BUDGET)
    assert "| hanoiworld (selected) | **met** (seeds 0/1; bar 81.84) | – |" in table
    assert "| dreamerv3 | not met (seeds 0/1; bar 81.84) | not met" in table


def bundle_run(spec, budget, out, encoder):
    """A stand-in run that reports the bundle it would train on (module-level: spawned)."""
    return {**vars(spec), "ok": True, "wall_s": 0.0, "bundle": grid.pick_bundle(spec, encoder)}


def test_ablation_variants__one_encoder_job_per_stage_and_each_row_its_bundle(tmp_path):
    """The encoder ablation's rows: each HanoiWorld variant reads its own bundle of one encoder
    stage per (task, head objective), and every row trains the agent it names."""
    budget = dataclasses.replace(BUDGET, tasks=("highway-fast",), seeds=(0,))
    assert grid.encoder_jobs([grid.RunSpec(a, "highway-fast", 0) for a in grid.ABLATION]) == {
        ("highway-fast", "masked"): ("random", "random_head", "trained"),
        ("highway-fast", "next"): ("trained",),
    }
    records = grid.run_grid(
        budget, tmp_path, agents=grid.ABLATION, jobs=1, run_fn=bundle_run, encoder_fn=fake_encoder
    )
    assert {r["agent"]: r["bundle"] for r in records} == {
        "dreamerv3": None,
        "kinematics": None,
        "hanoiworld": "/encoders/highway-fast",
        "hanoiworld-random": "/encoders/highway-fast/random",
        "hanoiworld-random-head": "/encoders/highway-fast/random_head",
        "hanoiworld-next": "/encoders/highway-fast",  # the "next" stage's trained bundle
    }
    configs = {
        a: grid.train_config(grid.RunSpec(a, "merge-fast", 0), grid.BUDGETS["quick"], tmp_path)
        for a in ("kinematics", "hanoiworld-next", "hanoiworld-random")
    }
    assert (configs["kinematics"].agent, configs["kinematics"].obs) == ("dreamerv3", "kinematics")
    assert configs["hanoiworld-next"].encoder_head_objective == "next"
    assert configs["hanoiworld-random"].agent == "hanoiworld"
    with pytest.raises(ValueError, match="unknown agent 'hanoi'; choose from"):
        grid.plan_grid(budget, tmp_path, ["hanoi"])


def test_steps_to_bar_and_heldout_curves__from_the_runs_curve_records(tmp_path):
    budget = dataclasses.replace(BUDGET, tasks=("highway-fast",), seeds=(0, 1))

    def curve(agent, seed, points):
        run_dir = grid.RunSpec(agent, "highway-fast", seed).run_dir(tmp_path)
        run_dir.mkdir(parents=True)
        rows = [
            {"kind": "eval", "step": 500 * (i + 1), "updates": 250 * (i + 1),
             "collision_rate": cr, "reward_paper": reward}
            for i, (cr, reward) in enumerate(points)
        ]  # fmt: skip
        (run_dir / "metrics.jsonl").write_text("\n".join(map(json.dumps, rows)) + "\n")

    # highway-fast's bar: collision rate <= 0.05, paper reward >= 0.95 x 86.15 = 81.84.
    curve("hanoiworld", 0, [(1.0, 20.0), (0.0, 85.0), (0.0, 84.0)])  # held from 1000 steps
    curve("hanoiworld", 1, [(0.0, 85.0), (0.2, 60.0), (0.0, 85.0)])  # met, lost, met at the end
    curve("hanoiworld-random", 0, [(0.6, 30.0), (0.4, 50.0)])
    table = grid.steps_to_bar_table(budget, tmp_path, ["hanoiworld", "hanoiworld-random"])
    assert "| hanoiworld | s0 1000; s1 not reached (0.00 / 85.0) |" in table
    assert "| hanoiworld-random | s0 not reached (0.40 / 50.0) |" in table
    path = grid.heldout_curves(budget, tmp_path, tmp_path / "c.png", grid.ABLATION)
    assert path is not None and path.stat().st_size > 0
    assert grid.heldout_curves(budget, tmp_path / "none", tmp_path / "d.png") is None


def test_subset__runs_part_of_a_budget_and_the_rest_later_into_the_same_grid(tmp_path):
    part = grid.subset(BUDGET, tasks=["merge-fast"], seeds=[1])
    records = grid.run_grid(part, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    assert {(r["task"], r["seed"]) for r in records} == {("merge-fast", 1)}
    results = grid.collect_results(BUDGET, tmp_path)
    assert results["hanoiworld"]["merge-fast"]["seeds"] == [1]
    rest = grid.run_grid(BUDGET, tmp_path, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    assert len(rest) == 3 * 2 * 2 - 3  # the subset's three runs are not rerun
    with pytest.raises(ValueError, match="not in this budget"):
        grid.subset(BUDGET, tasks=["roundabout-fast"])
    with pytest.raises(ValueError, match="seeds must be"):
        grid.subset(BUDGET, seeds=[])


def test_archive__holds_what_the_tables_need_and_no_weights(tmp_path):
    from hanoiworld_jax import archive

    out, dest = tmp_path / "grid", tmp_path / "archive"
    grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    run_dir = grid.RunSpec("hanoiworld", "highway-fast", 0).run_dir(out)
    (run_dir / "checkpoints" / "40").mkdir(parents=True)
    (run_dir / "eval" / "episode_000.mp4").write_bytes(b"video")
    with (run_dir / "metrics.jsonl").open("a") as f:
        for step in range(12):
            f.write(json.dumps({"kind": "train", "step": step, "loss": 1.0}) + "\n")
        f.write('{"kind": "tra')  # a torn last line, as a kill leaves it
    archived = archive.archive_grid(out, dest, train_every=5)
    assert len(archived) == 3 * 2 * 2  # the stand-in finishes every run
    assert grid.collect_results(BUDGET, dest) == grid.collect_results(BUDGET, out)
    kept = dest / "runs" / run_dir.name
    assert not (kept / "checkpoints").exists() and not (kept / "eval" / "episode_000.mp4").exists()
    rows = [json.loads(line) for line in (kept / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [0, 5, 10, 11]  # and the last
    assert sum(r["kind"] == "episode" for r in rows) == 3  # other records whole
    # A grid continued on the archive skips its runs.
    assert grid.run_grid(BUDGET, dest, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder) == []
    with pytest.raises(ValueError, match="the grid itself"):
        archive.archive_grid(out, out)
    with pytest.raises(FileNotFoundError, match="no runs/ folder"):
        archive.archive_grid(tmp_path / "nothing", dest)


def test_run_killed_during_its_selected_evaluation_is_not_finished(tmp_path):
    """``train`` writes ``eval/`` (the final evaluation), then ``eval_selected/``, then
    ``timings.json``. A kill between the first and the last once left a run that the grid
    skipped and the archive kept with no ``eval_selected/``, as if its selected checkpoint
    were the final one."""
    from hanoiworld_jax import archive

    out, dest = tmp_path / "grid", tmp_path / "archive"
    grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    spec = grid.RunSpec("hanoiworld", "highway-fast", 0)
    (spec.run_dir(out) / "timings.json").unlink()  # killed in its selected evaluation
    assert not grid.is_done(spec, out)
    archived = archive.archive_grid(out, dest)
    assert spec.run_dir(dest) not in archived and not spec.run_dir(dest).exists()
    again = grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    assert [(r["agent"], r["task"], r["seed"]) for r in again] == [
        ("hanoiworld", "highway-fast", 0)
    ]
    assert grid.is_done(spec, out)


def test_archive__keeps_the_selected_rows_of_runs_whose_selected_checkpoint_is_the_final(tmp_path):
    """The archive keeps no weights, so no ``selected/``. A run whose selected checkpoint is its
    final one has no ``eval_selected/`` either; before ``selected.json`` such runs dropped out of
    the archive's selected rows (a committed table pooled 1 seed of 3 without a word)."""
    from hanoiworld_jax import archive
    from hanoiworld_jax.training.selection import CurveSelection

    out, dest = tmp_path / "grid", tmp_path / "archive"
    grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    runs = [grid.RunSpec("hanoiworld", "highway-fast", seed).run_dir(out) for seed in (0, 1)]
    # Seed 0: a real selected checkpoint (update 875), the final one: no eval_selected/.
    selection = CurveSelection(runs[0])
    selection.offer({"w": np.zeros(3)}, {"updates": 875, "collision_rate": 0.0, "reward": 1.0})
    selection.close()
    # Seed 1: an earlier selected checkpoint with its own evaluation.
    (runs[1] / "selected").mkdir()
    (runs[1] / "eval_selected").mkdir()
    episode = {"crashed": True, "reward_paper": 1.0, "mean_speed": 20.0, "success": False}
    (runs[1] / "eval_selected" / "episodes.jsonl").write_text(json.dumps(episode) + "\n")
    summary = {"action_fractions": {"IDLE": 1.0}, "selected_update": 250}
    (runs[1] / "eval_selected" / "summary.json").write_text(json.dumps(summary))
    archive.archive_grid(out, dest)
    assert json.loads((dest / "runs" / runs[0].name / "selected.json").read_text()) == {
        "update": 875
    }
    before, after = grid.collect_results(BUDGET, out), grid.collect_results(BUDGET, dest)
    assert after["hanoiworld (selected)"]["highway-fast"]["seeds"] == [0, 1]
    assert after == before
    assert not (dest / "runs" / runs[0].name / "selected").exists()  # no weights
    # An archive of the archive keeps the note too.
    archive.archive_grid(dest, tmp_path / "again")
    assert grid.collect_results(BUDGET, tmp_path / "again") == before
    table = grid.diagnostics_table(BUDGET, dest)
    assert "(875) the final" in table and "(250) always IDLE" in table


def test_archive__committed_under_docs_is_not_git_ignored(tmp_path):
    """An archive is meant to be committed (docs/<name>/, runs/ inside it). A repository-wide
    `runs/` ignore pattern once dropped every archive's runs/ folder without a word, so only
    the report reached git and no later grid could continue from it."""
    import shutil
    import subprocess

    from hanoiworld_jax import archive

    root = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("needs the project's git checkout (its .gitignore)")
    out, dest = tmp_path / "grid", tmp_path / "archive"
    grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    archive.archive_grid(out, dest)
    # The names the archive would have in docs/ (check-ignore needs no file there).
    files = [f"docs/grid_x/{p.relative_to(dest)}" for p in dest.rglob("*") if p.is_file()]
    assert any("/runs/" in f for f in files)
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", *files], cwd=root, capture_output=True, text=True
    ).stdout
    assert ignored == "", f"git would not commit: {ignored}"
    # ...while a grid's own output at the root stays out of git.
    top = "runs/grid_quick/runs/hanoiworld_highway-fast_seed0/metrics.jsonl"
    assert (
        subprocess.run(["git", "check-ignore", "-q", "--no-index", top], cwd=root).returncode == 0
    )


def test_paper_grid_script__report_only_on_a_subset_with_an_archive(tmp_path, monkeypatch):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "paper_grid.py"
    spec = importlib.util.spec_from_file_location("paper_grid", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setitem(grid.BUDGETS, "test", BUDGET)
    out, dest = tmp_path / "grid", tmp_path / "archive"
    grid.run_grid(BUDGET, out, jobs=1, run_fn=fake_run, encoder_fn=fake_encoder)
    floors = Path(__file__).resolve().parents[1] / "docs" / "floors" / "floors.json"
    argv = ["--budget", "test", "--out", str(out), "--tasks", "merge-fast", "--seeds", "1",
            "--report-only", "--archive", str(dest), "--floors", str(floors)]  # fmt: skip
    assert script.main(argv) == 0
    assert sorted(p.name for p in (dest / "runs").iterdir()) == sorted(
        p.name for p in (out / "runs").iterdir()
    )
    report = json.loads((dest / "results.json").read_text())["results"]
    assert set(report["hanoiworld"]) == {"merge-fast"}
    assert report["hanoiworld"]["merge-fast"]["seeds"] == [1]
    with pytest.raises(SystemExit):
        script.main(["--budget", "test", "--out", str(out), "--archive", str(out)])
    with pytest.raises(SystemExit):
        script.main(["--budget", "test", "--out", str(out), "--tasks", "roundabout-fast"])


def test_diagnostics_table__entropy_actions_and_reward_head_of_each_run_also_from_the_archive(
    tmp_path,
):
    from hanoiworld_jax import archive

    budget = dataclasses.replace(BUDGET, tasks=("highway-fast",), seeds=(0, 1))
    names = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")

    def finished(seed, entropy, final, selected=None):
        run_dir = grid.RunSpec("hanoiworld", "highway-fast", seed).run_dir(tmp_path / "grid")
        (run_dir / "eval").mkdir(parents=True)
        train = [{"kind": "train", "step": s, "actor/entropy": e} for s, e in ((1, 1.6), entropy)]
        (run_dir / "metrics.jsonl").write_text("\n".join(map(json.dumps, train)) + "\n")
        summary = {"action_fractions": dict(zip(names, final, strict=True))}
        (run_dir / "eval" / "summary.json").write_text(json.dumps(summary))
        (run_dir / "timings.json").write_text("{}")
        if selected is not None:
            (run_dir / "eval_selected").mkdir()
            summary = {"action_fractions": dict(zip(names, selected, strict=True)),
                       "selected_update": 250}  # fmt: skip
            (run_dir / "eval_selected" / "summary.json").write_text(json.dumps(summary))
        return run_dir

    # Seed 0: an actor that learned a mix; its reward head sees the crash (the last step).
    run0 = finished(0, (875, 0.62), (0.0, 0.0, 0.34, 0.03, 0.63), (0, 0, 0, 0, 1.0))
    observed = np.array([1.0, 0.5, 0.8, -5.0], np.float32)
    np.savez(
        run0 / "reward_calibration.npz", predicted=np.array([0.2, 0.9, 0.4, -2.0], np.float32),
        observed=observed, cont=np.array([1.0, 1.0, 1.0, 0.1], np.float32),
        is_terminal=np.array([False, False, False, True]),
    )  # fmt: skip
    # Seed 1: an actor that never left the uniform policy (ln 5 = 1.609), greedy always IDLE.
    finished(1, (875, 1.605), (0.0, 0.97, 0.03, 0.0, 0.0))
    table = grid.diagnostics_table(budget, tmp_path / "grid", ["hanoiworld", "dreamerv3"])
    assert "| hanoiworld | highway-fast | 0 | 0.62 (1.61) | SLOWER 63 %, LANE_RIGHT 34 % | " \
        "(250) always SLOWER | 0.95; -2.00 → -5.00 |" in table  # fmt: skip
    assert "| hanoiworld | highway-fast | 1 | 1.60 (1.61) **uniform** | always IDLE | – | – |" in (
        table
    )
    assert "dreamerv3" not in table  # no finished run, no row
    assert grid.action_mix(None) == "–"
    assert grid.diagnostics_table(budget, tmp_path / "empty") == ""

    # The archive keeps the calibration's summary (not the replayed steps): the same table.
    archive.archive_grid(tmp_path / "grid", tmp_path / "archive")
    kept = grid.RunSpec("hanoiworld", "highway-fast", 0).run_dir(tmp_path / "archive")
    assert (kept / archive.CALIBRATION_SUMMARY).exists()
    assert not (kept / "reward_calibration.npz").exists()
    assert grid.diagnostics_table(budget, tmp_path / "archive", ["hanoiworld"]) == table
    archive.archive_grid(tmp_path / "archive", tmp_path / "archive2")  # an archive's archive
    assert grid.diagnostics_table(budget, tmp_path / "archive2", ["hanoiworld"]) == table
