"""The scripted floors every learned agent is judged next to, and the learning bar (host).

:data:`FLOORS` holds the means of ``docs/floors/floors.json`` (``experiments/floors.py``: the
scripted policies of :mod:`hanoiworld_jax.envs.scripted`, seeds 0..N-1, paper reward,
discrete actions), so that a run's report can draw them without the docs folder;
``tests/test_floors.py`` checks that the two agree.

:func:`floor_bar` is the learning issue's bar: collision rate <= 0.05 and paper reward >=
0.95 x the best safe floor's (the highest paper reward of a scripted policy whose collision
rate is <= 0.05): highway-fast ``slower`` 86.15, merge-fast ``slower`` 55.25,
roundabout-fast ``safe`` 34.98. A task that only draws another task's episodes differently
(``roundabout-fast-zoom``, :data:`VIEW_OF`) has that task's floors and bar.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any, NamedTuple


class Floor(NamedTuple):
    """One scripted policy's means on one task."""

    episodes: int
    collision_rate: float
    reward_paper: float
    reward_env: float
    mean_speed: float


FLOORS: dict[str, dict[str, Floor]] = {
    "highway-fast": {
        "random": Floor(100, 1.0, 7.97, 29.58, 25.1),
        "idle": Floor(100, 0.96, 25.31, 60.81, 25.0),
        "slower": Floor(100, 0.01, 86.15, 106.7, 20.07),
        "safe": Floor(100, 0.03, 82.2, 109.65, 21.02),
    },
    "merge": {
        "random": Floor(100, 0.89, 26.7, 38.93, 25.87),
        "idle": Floor(100, 1.0, 16.78, 28.28, 29.92),
        "slower": Floor(100, 0.03, 55.28, 68.69, 20.4),
        "safe": Floor(100, 0.02, 47.6, 60.9, 24.44),
    },
    "merge-fast": {
        "random": Floor(100, 0.91, 26.27, 37.78, 25.91),
        "idle": Floor(100, 0.84, 19.7, 31.45, 30.0),
        "slower": Floor(100, 0.0, 55.25, 66.22, 20.36),
        "safe": Floor(100, 0.04, 45.71, 57.0, 25.23),
    },
    "roundabout-fast": {
        "random": Floor(100, 0.41, 24.34, 35.87, 8.29),
        "idle": Floor(100, 0.19, 33.92, 46.13, 8.0),
        "slower": Floor(100, 0.0, 27.05, 46.67, 0.29),
        "safe": Floor(100, 0.0, 34.98, 51.4, 8.42),
    },
    "highway": {
        "random": Floor(20, 1.0, 0.0, 19.88, 24.21),
        "idle": Floor(20, 1.0, 11.77, 42.18, 24.93),
        "slower": Floor(20, 0.3, 74.37, 119.4, 20.11),
        "safe": Floor(20, 0.4, 68.63, 120.19, 20.79),
    },
    "roundabout": {
        "random": Floor(20, 0.3, 27.6, 40.89, 7.05),
        "idle": Floor(20, 0.25, 31.62, 42.83, 7.99),
        "slower": Floor(20, 0.0, 27.14, 46.67, 0.34),
        "safe": Floor(20, 0.0, 34.93, 50.99, 8.35),
    },
}
"""``{task: {policy: Floor}}`` (paper reward, discrete actions); tasks without scripted
policies (gymnasium tasks given to ``--task``) have none."""

VIEW_OF: dict[str, str] = {"roundabout-fast-zoom": "roundabout-fast"}
"""``{task: the task whose simulation it draws}``: tasks of ``hanoiworld_jax.envs.TASKS`` that
differ from another only in their ``render`` spec, so they have the same episodes seed for seed
(``tests/envs/test_tasks.py`` checks both) and the same floors."""


def task_floors(task: str) -> dict[str, Floor]:
    """The scripted floors of ``task`` (a view variant's are its base task's); {} if none."""
    return FLOORS.get(VIEW_OF.get(task, task), {})


MAX_COLLISION_RATE = 0.05
"""The bar's collision rate."""
REWARD_FRACTION = 0.95
"""The bar's fraction of the best safe floor's paper reward."""


@dataclasses.dataclass(frozen=True)
class FloorBar:
    """What a held-out evaluation must reach on a task to count as having learned it."""

    task: str
    policy: str
    """The best safe scripted policy (its reward sets the bar)."""
    reward_paper: float
    """Paper reward to reach: ``REWARD_FRACTION`` x that policy's."""
    collision_rate: float = MAX_COLLISION_RATE
    """Collision rate not to exceed."""

    def met(self, collision_rate: float, reward_paper: float) -> bool:
        """Whether an evaluation's means meet the bar."""
        return collision_rate <= self.collision_rate and reward_paper >= self.reward_paper


def floor_bar(task: str) -> FloorBar | None:
    """The bar of ``task`` (None where the task has no scripted floors)."""
    floors = task_floors(task)
    if not floors:
        return None
    safe = {name: f for name, f in floors.items() if f.collision_rate <= MAX_COLLISION_RATE}
    if not safe:
        return None
    best = max(safe, key=lambda name: safe[name].reward_paper)
    return FloorBar(task, best, REWARD_FRACTION * safe[best].reward_paper)


__all__ = ["FLOORS", "VIEW_OF", "Floor", "FloorBar", "floor_bar", "task_floors"]


# ------------------------------------------- when a learning curve reaches the bar


def _int(value: Any) -> int | None:
    return None if value is None else int(value)


def _number(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _meets(record: dict[str, Any], bar: Any) -> bool:
    collision, reward = _number(record.get("collision_rate")), _number(record.get("reward_paper"))
    if collision is None or reward is None:
        return False
    return collision <= bar.collision_rate and reward >= bar.reward_paper


def _gaps(record: dict[str, Any], bar: Any) -> tuple[float | None, float | None]:
    """(collision rate above the bar's, paper reward below the bar's), 0 where met."""
    collision, reward = _number(record.get("collision_rate")), _number(record.get("reward_paper"))
    collision_gap = None if collision is None else max(0.0, collision - bar.collision_rate)
    reward_gap = None if reward is None else max(0.0, bar.reward_paper - reward)
    return collision_gap, reward_gap


def _point(prefix: str, record: dict[str, Any] | None, bar: Any) -> dict[str, Any]:
    if record is None:
        keys = ("update", "env_steps", "wall_s", "collision_rate", "reward_paper")
        return {f"{prefix}_{k}": None for k in (*keys, "collision_gap", "reward_gap")}
    collision_gap, reward_gap = _gaps(record, bar)
    return {
        f"{prefix}_update": _int(record.get("updates")),
        f"{prefix}_env_steps": _int(record.get("step")),
        f"{prefix}_wall_s": record.get("wall_s"),
        f"{prefix}_collision_rate": _number(record.get("collision_rate")),
        f"{prefix}_reward_paper": _number(record.get("reward_paper")),
        f"{prefix}_collision_gap": collision_gap,
        f"{prefix}_reward_gap": reward_gap,
    }


def _closeness(record: dict[str, Any]) -> tuple[float, float]:
    """Ordering key of "closest to the bar" (bigger is closer): lowest collision rate, then
    highest paper reward (the collision rate is the bar's hard half)."""
    collision, reward = _number(record.get("collision_rate")), _number(record.get("reward_paper"))
    return (
        -collision if collision is not None else -math.inf,
        reward if reward is not None else -math.inf,
    )


def time_to_floor(curve_records: Iterable[dict[str, Any]], bar: Any) -> dict[str, Any]:
    """When a learning curve first meets the bar and holds it at the next evaluation.

    Args:
        curve_records: the run's ``kind: "eval"`` records (``read_metrics(..., kind="eval")``):
            ``updates``, ``step`` (env steps), ``collision_rate``, ``reward_paper`` and
            optionally ``wall_s`` (seconds since the run's start, added by the caller). Sorted
            by ``updates`` here; of two records of one update the later is kept. A record
            whose collision rate or paper reward is missing or not finite does not meet the
            bar.
        bar: a :class:`hanoiworld_jax.floors.FloorBar` (anything with ``collision_rate``, the
            most allowed, and ``reward_paper``, the least).

    Returns:
        ``reached``; ``update_to_floor``, ``env_steps_to_floor``, ``wall_s_to_floor``: those of
        the first evaluation i that meets the bar (collision rate <= bar.collision_rate and
        paper reward >= bar.reward_paper) and whose next evaluation i + 1 meets it too (all
        None when no such i: met once then lost, met at the last evaluation only, or never);
        ``evaluations`` and ``evaluations_met`` (counts) and ``first_met_update`` (the first
        single evaluation that met it, held or not); ``final_*``: the last evaluation's
        update, env steps, wall_s, collision rate, paper reward and its gaps to the bar
        (``collision_gap`` = max(0, collision rate - bar), ``reward_gap`` = max(0, bar -
        reward): 0 where that half is met); ``best_*``: the same for the evaluation closest to
        the bar (lowest collision rate, then highest paper reward).
    """
    by_update: dict[int, dict[str, Any]] = {}
    for record in curve_records:
        by_update[int(record["updates"])] = record
    records = [by_update[u] for u in sorted(by_update)]
    met = [_meets(r, bar) for r in records]
    floor = next(
        (records[i] for i in range(len(records) - 1) if met[i] and met[i + 1]),
        None,
    )
    first_met = next((r for r, m in zip(records, met, strict=True) if m), None)
    best = max(records, key=_closeness) if records else None
    return {
        "reached": floor is not None,
        "update_to_floor": None if floor is None else _int(floor.get("updates")),
        "env_steps_to_floor": None if floor is None else _int(floor.get("step")),
        "wall_s_to_floor": None if floor is None else floor.get("wall_s"),
        "evaluations": len(records),
        "evaluations_met": int(sum(met)),
        "first_met_update": None if first_met is None else _int(first_met.get("updates")),
        **_point("final", records[-1] if records else None, bar),
        **_point("best", best, bar),
    }
