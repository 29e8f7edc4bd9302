"""The scripted floors every learned agent is judged next to, and the learning bar (host).

:data:`FLOORS` holds the means of ``docs/floors/floors.json`` (``experiments/floors.py``: the
scripted policies of :mod:`hanoiworld_jax.envs.scripted`, seeds 0..N-1, paper reward,
discrete actions), so that a run's report can draw them without the docs folder;
``tests/test_floors.py`` checks that the two agree.

:func:`floor_bar` is the learning issue's bar: collision rate <= 0.05 and paper reward >=
0.95 x the best safe floor's (the highest paper reward of a scripted policy whose collision
rate is <= 0.05): highway-fast ``slower`` 86.15, merge-fast ``slower`` 55.25,
roundabout-fast ``safe`` 34.98.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple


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
    floors = FLOORS.get(task)
    if not floors:
        return None
    safe = {name: f for name, f in floors.items() if f.collision_rate <= MAX_COLLISION_RATE}
    if not safe:
        return None
    best = max(safe, key=lambda name: safe[name].reward_paper)
    return FloorBar(task, best, REWARD_FRACTION * safe[best].reward_paper)


__all__ = ["FLOORS", "Floor", "FloorBar", "floor_bar"]
