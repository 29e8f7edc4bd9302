"""The packaged floors equal docs/floors/floors.json; the learning bar is the issue's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hanoiworld_jax.floors import FLOORS, floor_bar, task_floors

DOCS = Path(__file__).resolve().parent.parent / "docs" / "floors" / "floors.json"


def test_floors__equal_the_docs_table():
    rows = json.loads(DOCS.read_text())
    assert len(rows) == sum(len(p) for p in FLOORS.values())
    for row in rows:
        floor = FLOORS[row["task"]][row["policy"]]
        assert floor.episodes == row["episodes"]
        assert floor.collision_rate == pytest.approx(row["collision_rate"]["mean"], abs=1e-4)
        assert floor.reward_paper == pytest.approx(row["reward_paper"]["mean"], abs=0.005)
        assert floor.reward_env == pytest.approx(row["reward_env"]["mean"], abs=0.005)
        assert floor.mean_speed == pytest.approx(row["mean_speed"]["mean"], abs=0.005)


@pytest.mark.parametrize(
    ("task", "policy", "reward"),
    [("highway-fast", "slower", 86.15), ("merge-fast", "slower", 55.25),
     ("roundabout-fast", "safe", 34.98)],
)  # fmt: skip
def test_floor_bar__is_the_best_safe_floor(task, policy, reward):
    bar = floor_bar(task)
    assert bar.policy == policy
    assert bar.reward_paper == pytest.approx(0.95 * reward)
    assert bar.met(0.05, 0.95 * reward + 1e-9)
    assert not bar.met(0.06, reward)
    assert not bar.met(0.0, 0.94 * reward)


def test_floor_bar__none_without_floors():
    assert floor_bar("hanoiworld/bandit") is None


def test_floors_script__scores_cells_from_the_given_first_seed(tmp_path):
    """experiments/floors.py --seed S runs each cell's episodes on seeds S, S+1, ... (the held-out
    floors that the agents' final evaluations are compared with)."""
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "experiments" / "floors.py"
    out = tmp_path / "floors"
    subprocess.run(
        [sys.executable, str(script), "--out", str(out), "--tasks", "merge-fast"]
        + ["--policies", "idle", "--episodes", "2", "--seed", "100000", "--workers", "1"],
        check=True,
        capture_output=True,
    )
    (cell,) = json.loads((out / "floors.json").read_text())
    assert (cell["task"], cell["policy"], cell["episodes"]) == ("merge-fast", "idle", 2)
    assert cell["seeds"] == [100000, 100001]
    episodes = (out / "merge-fast_idle" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line)["seed"] for line in episodes] == [100000, 100001]


def test_floor_bar__a_view_variant_has_its_base_tasks_floors_and_bar():
    assert task_floors("roundabout-fast-zoom") == FLOORS["roundabout-fast"]
    zoom, base = floor_bar("roundabout-fast-zoom"), floor_bar("roundabout-fast")
    assert (zoom.policy, zoom.reward_paper) == (base.policy, base.reward_paper)
    assert task_floors("hanoiworld/bandit") == {}
