"""experiments/pool_runs.py: the held-out evaluations of several runs pooled, on hand-made run
directories (no training)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "pool_runs.py"


def _script():
    spec = importlib.util.spec_from_file_location("pool_runs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _episode(seed: int, reward: float, crashed: bool, counts: list[int] | None) -> dict:
    record = {
        "index": seed - 100_000,
        "seed": seed,
        "reward": reward,
        "reward_paper": reward,
        "reward_env": 0.0,
        "length": 10,
        "crashed": crashed,
        "offroad": False,
        "mean_speed": 20.0,
        "progress": 1.0,
        "success": not crashed,
        "truncated": not crashed,
        "a_field_of_another_version": 1,
    }
    if counts is not None:
        record["action_counts"] = counts
    return record


def _run(root: Path, name: str, task: str, seed: int, episodes: list[dict]) -> Path:
    run_dir = root / name
    (run_dir / "eval").mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"train": {"task": task, "seed": seed}}))
    (run_dir / "timings.json").write_text(json.dumps({"updates": 937}))
    lines = "".join(json.dumps(e) + "\n" for e in episodes)
    (run_dir / "eval" / "episodes.jsonl").write_text(lines)
    return run_dir


def test_pool_runs__pools_episodes_over_runs_and_checks_the_bar(tmp_path, capsys):
    script = _script()
    # Seed 0: 4 episodes, reward 90, one crash; seed 1: 4 crash-free episodes of reward 86.
    a = _run(
        tmp_path,
        "a",
        "highway-fast",
        0,
        [_episode(100_000 + i, 90.0, i == 0, [0, 0, 0, 0, 10]) for i in range(4)],
    )
    b = _run(
        tmp_path,
        "b",
        "highway-fast",
        1,
        [_episode(100_000 + i, 86.0, False, [0, 5, 0, 0, 5]) for i in range(4)],
    )
    table, pooled = script.pool_table([a, b], "eval")
    assert pooled["collision_rate"]["mean"] == pytest.approx(1 / 8)
    assert pooled["reward_paper"]["mean"] == pytest.approx(88.0)
    assert "| a | 0 | 937 | 4 | 1 | 0.250 ± 0.433 | 90.00 ± 0.00 |" in table
    assert "SLOWER 1.00" in table and "SLOWER 0.50, IDLE 0.50" in table
    assert "| **pooled** | | | 8 | 1 | 0.125 ± 0.331 | 88.00 ± 2.00 |" in table
    # CR 0.125 > 0.05: not met, though the reward clears 81.84.
    assert "not met by the pooled row" in table
    table, pooled = script.pool_table([b], "eval")
    assert "**met** by the pooled row" in table
    # A folder no run has: no pooled summary; records without counts: no action shares.
    assert script.pool_table([a, b], "eval_selected")[1] is None
    c = _run(tmp_path, "c", "highway-fast", 2, [_episode(100_000, 80.0, False, None)])
    assert "| n/a |" in script.pool_table([c], "eval")[0]
    assert script.main([str(a), str(b), "--sub", "eval"]) == 0
    assert "| b | 1 | 937 | 4 | 0 |" in capsys.readouterr().out


def test_pool_runs__counts_the_crashes_after_an_npc_crash(tmp_path):
    script = _script()

    def episode(i: int, crashed: bool, npc: bool) -> dict:
        record = _episode(100_000 + i, 30.0, crashed, None)
        record.update(npc_crashed=npc, crashed_after_npc_crash=crashed and npc)
        return record

    # Seed 0: 2 crashes, 1 after a wreck; seed 1: 1 crash after a wreck, 1 wreck survived.
    a = _run(tmp_path, "a", "roundabout-fast", 0, [episode(0, True, True), episode(1, True, False)])
    b = _run(tmp_path, "b", "roundabout-fast", 1, [episode(0, True, True), episode(1, False, True)])
    table, pooled = script.pool_table([a, b], "eval")
    assert pooled["collision_rate"]["mean"] == pytest.approx(0.75)
    assert table.splitlines()[4].endswith("| n/a | 1 of 2 |")
    assert table.splitlines()[5].endswith("| n/a | 1 of 1 |")
    assert "| **pooled** | | | 4 | 3 |" in table and "| | 2 of 3 |" in table
    # Records of an env that does not say: a dash, not a count.
    c = _run(tmp_path, "c", "roundabout-fast", 2, [_episode(100_000, 30.0, True, None)])
    assert script.pool_table([c], "eval")[0].splitlines()[4].endswith("| n/a | – |")


def test_pool_runs__refuses_runs_of_different_tasks_and_missing_paths(tmp_path):
    script = _script()
    a = _run(tmp_path, "a", "highway-fast", 0, [_episode(100_000, 90.0, False, None)])
    m = _run(tmp_path, "m", "merge-fast", 0, [_episode(100_000, 50.0, False, None)])
    with pytest.raises(SystemExit, match="one task at a time"):
        script.pool_table([a, m], "eval")
    with pytest.raises(SystemExit, match="no config.json"):
        script.pool_table([tmp_path], "eval")
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "absent")])
    with pytest.raises(SystemExit):
        script.main([str(a), "--floors", str(tmp_path / "absent.json")])
