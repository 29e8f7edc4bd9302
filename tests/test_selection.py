"""Checkpoint selection on the learning curve: which point is kept, and that it persists."""

from __future__ import annotations

import numpy as np
import pytest

from hanoiworld_jax.training.selection import SELECTED_DIR, CurveSelection, curve_rank


def _point(updates, reward, collision_rate=None):
    point = {"updates": updates, "env_steps": 8 * updates, "reward": reward}
    if collision_rate is not None:
        point["collision_rate"] = collision_rate
    return point


def test_curve_rank__collision_rate_first_then_return():
    safe_slow, fast_crashing = _point(1, 30.0, 0.0), _point(2, 80.0, 0.2)
    assert curve_rank(safe_slow) > curve_rank(fast_crashing)
    assert curve_rank(_point(3, 40.0, 0.0)) > curve_rank(safe_slow)
    # Tasks without crashes are ranked by return alone; a NaN return ranks last.
    assert curve_rank(_point(4, 2.0)) > curve_rank(_point(5, 1.0))
    assert curve_rank(_point(6, float("nan"))) < curve_rank(_point(7, -1e9))


def test_curve_selection__keeps_the_best_state_across_reopening(tmp_path):
    selection = CurveSelection(tmp_path)
    assert selection.update is None
    states = {u: {"w": np.full(3, float(u), np.float32)} for u in (10, 20, 30, 40)}
    assert selection.offer(states[10], _point(10, 50.0, 0.4))
    assert selection.offer(states[20], _point(20, 20.0, 0.0))  # safer beats richer
    assert not selection.offer(states[30], _point(30, 20.0, 0.0))  # a tie keeps the earlier
    selection.close()
    reopened = CurveSelection(tmp_path)  # a resumed run compares with what was kept
    assert reopened.update == 20
    assert not reopened.offer(states[40], _point(40, 90.0, 0.2))
    assert reopened.offer(states[40], _point(40, 21.0, 0.0))
    reopened.close()
    reader = CurveSelection(tmp_path, read_only=True)
    state, point = reader.restore({"w": np.zeros(3, np.float32)})
    reader.close()
    assert point == _point(40, 21.0, 0.0)
    np.testing.assert_array_equal(np.asarray(state["w"]), states[40]["w"])
    assert [p.name for p in (tmp_path / SELECTED_DIR).iterdir() if p.name.isdigit()] == ["40"]


def test_curve_selection__reader_of_a_run_without_one_names_the_fix(tmp_path):
    reader = CurveSelection(tmp_path, read_only=True)
    with pytest.raises(FileNotFoundError, match="--checkpoint final"):
        reader.restore({"w": np.zeros(3, np.float32)})
    reader.close()
    assert not (tmp_path / SELECTED_DIR).exists()  # a reader creates nothing
