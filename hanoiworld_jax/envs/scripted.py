"""Scripted reference policies: the floors every learned agent is judged next to. Host code.

Discrete (all tasks): ``random`` (uniform over the 5 meta-actions, seeded by ``reset``),
``idle`` (always IDLE), ``slower`` (always SLOWER: on highway-v0 it settles at 20 m/s, below the
traffic, and practically never crashes), ``faster``, ``lane_left`` and ``lane_right`` (always
that action: the other constant policies, so that a learned policy that is one of them can be
told by its scores) and ``safe`` (rule-based, reads the simulator state):

1. *Conflict*: if, under constant velocities, a vehicle now ahead of the ego (its centre in
   front of the ego's centre) enters a box around the ego (``conflict_rear`` behind to
   ``conflict_length`` ahead, ``conflict_width`` to each side) within ``conflict_horizon``
   seconds (crossing traffic at the roundabout, the merging car, a cut-in), SLOWER.
2. *Time gap*: the desired gap to the same-lane leader is ``min_gap + time_gap * v``. If the
   gap is below half of it, SLOWER. If it is below it (blocked), change to an adjacent lane whose
   leader gap exceeds the desired gap (and the current one) and whose follower is far enough
   behind (``rear_gap + rear_time * closing speed``); if no lane is free, SLOWER.
3. Otherwise FASTER when the gap exceeds twice the desired gap and no vehicle ahead of the
   ego's centre is within ``caution_radius`` (so it approaches the roundabout slowly), else IDLE.

While a lane change is under way it only intervenes with SLOWER.

Continuous (highway tasks): ``random`` (uniform in [-1, 1]^2, seeded), ``idle`` (zero action: keep
speed, no steering) and ``circle`` (no throttle, full left steering; the published code rewarded
this, our reward must not).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import gymnasium
import numpy as np

from hanoiworld_jax.envs import reward as reward_lib
from hanoiworld_jax.envs.tasks import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER

DISCRETE_POLICIES: tuple[str, ...] = (
    "random", "idle", "slower", "safe", "faster", "lane_left", "lane_right"
)  # fmt: skip
CONTINUOUS_POLICIES: tuple[str, ...] = ("random", "idle", "circle")
SCRIPTED_POLICIES: tuple[str, ...] = (*DISCRETE_POLICIES, "circle")
"""Every scripted policy name (``circle`` is continuous-only; the others but ``random`` and
``idle`` discrete-only)."""
_CONSTANT_DISCRETE = {
    "idle": IDLE, "slower": SLOWER, "faster": FASTER, "lane_left": LANE_LEFT,
    "lane_right": LANE_RIGHT,
}  # fmt: skip

LANE_WIDTH = 4.0
"""highway-env's default lane width (m), the same on every task."""


class ScriptedPolicy(Protocol):
    """What :func:`make_scripted_policy` returns."""

    name: str

    def reset(self, seed: int) -> None:
        """Starts a new episode; seeds any randomness."""

    def act(self, obs: np.ndarray, env: gymnasium.Env) -> Any:
        """The action for this step (may read ``env.unwrapped``'s simulator state)."""


class ConstantPolicy:
    """Always the same action."""

    def __init__(self, name: str, action: Any) -> None:
        self.name = name
        self._action = action

    def reset(self, seed: int) -> None:
        del seed  # Nothing random.

    def act(self, obs: np.ndarray, env: gymnasium.Env) -> Any:
        del obs, env
        return self._action.copy() if isinstance(self._action, np.ndarray) else self._action


class RandomPolicy:
    """Uniform random actions from a NumPy generator re-seeded by ``reset``."""

    def __init__(self, action: str, seed: int) -> None:
        self.name = "random"
        self._continuous = action == "continuous"
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, env: gymnasium.Env) -> Any:
        del obs, env
        if self._continuous:
            return self._rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        return int(self._rng.integers(5))


@dataclasses.dataclass(frozen=True)
class SafeDriverConfig:
    """Parameters of the rule-based ``safe`` driver."""

    min_gap: float = 8.0
    """Standstill part of the desired gap (m)."""
    time_gap: float = 1.5
    """Time part of the desired gap (s)."""
    rear_gap: float = 8.0
    """Minimum gap (m) to the follower in a target lane."""
    rear_time: float = 2.0
    """Extra follower gap per m/s of its closing speed (s)."""
    conflict_horizon: float = 3.0
    """How far ahead (s) crossing traffic is predicted."""
    conflict_length: float = 8.0
    """Reach (m) ahead of the ego's centre of the box a predicted vehicle must not enter."""
    conflict_rear: float = 6.0
    """Reach (m) behind the ego's centre of that box (side impacts on the ego's rear half)."""
    conflict_width: float = 2.5
    """Half-width (m) of that box (two half car widths plus margin)."""
    caution_radius: float = 30.0
    """No FASTER while a vehicle ahead of the ego's centre is within this distance (m)."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            if getattr(self, field.name) <= 0:
                raise ValueError(f"{field.name} must be > 0, got {getattr(self, field.name)}")


def _predicted_conflict(base: Any, config: SafeDriverConfig) -> bool:
    """Whether a vehicle now ahead enters the box around the ego within the horizon."""
    ego = base.vehicle
    others = [v for v in base.road.vehicles if v is not ego]
    if not others:
        return False
    forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    left = np.array([-forward[1], forward[0]])
    rel = np.array([v.position for v in others], dtype=np.float64) - ego.position  # [N, 2]
    rel_vel = np.array([v.velocity for v in others], dtype=np.float64) - ego.velocity  # [N, 2]
    ahead = rel @ forward > 0  # [N]
    times = np.linspace(0.25, config.conflict_horizon, 12)  # [K]
    future = rel[None] + times[:, None, None] * rel_vel[None]  # [K, N, 2]
    along, across = future @ forward, future @ left  # [K, N]
    inside = (
        (along > -config.conflict_rear)
        & (along < config.conflict_length)
        & (np.abs(across) < config.conflict_width)
    )
    return bool((inside & ahead[None]).any())


def _vehicle_ahead_within(base: Any, radius: float) -> bool:
    """Whether any vehicle with its centre ahead of the ego's centre is within ``radius`` (m)."""
    ego = base.vehicle
    forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    for other in base.road.vehicles:
        if other is ego:
            continue
        rel = np.asarray(other.position, dtype=np.float64) - ego.position
        if rel @ forward > 0 and np.linalg.norm(rel) < radius:
            return True
    return False


def _lane_gaps(scene: reward_lib.Scene, offset: int) -> tuple[float, float, float]:
    """(front gap, rear gap, rear closing speed) in the lane ``offset`` lanes to the right."""
    centre = offset * LANE_WIDTH
    front, rear, closing = math.inf, math.inf, 0.0
    ego = scene.ego
    for other in scene.others:
        if abs(other.dy - centre) >= 0.5 * LANE_WIDTH:
            continue
        gap = abs(other.dx) - 0.5 * (ego.length + other.length)
        if other.dx > 0:
            front = min(front, gap)
        elif gap < rear:
            rear, closing = gap, max(0.0, other.speed - ego.speed)
    return front, rear, closing


class SafeDriver:
    """The rule-based ``safe`` policy (module docstring). Deterministic; reads the simulator."""

    def __init__(self, config: SafeDriverConfig | None = None) -> None:
        self.name = "safe"
        self.config = config or SafeDriverConfig()

    def reset(self, seed: int) -> None:
        del seed  # Deterministic.

    def act(self, obs: np.ndarray, env: gymnasium.Env) -> int:
        del obs
        cfg = self.config
        base = env.unwrapped
        ego = base.vehicle
        scene = reward_lib.scene_from_env(base)
        desired = cfg.min_gap + cfg.time_gap * ego.speed
        front, _, _ = _lane_gaps(scene, 0)
        if _predicted_conflict(base, cfg) or front < 0.5 * desired:
            return SLOWER
        changing = tuple(ego.target_lane_index) != tuple(ego.lane_index)
        if changing:
            return IDLE
        if front < desired:
            available = set(base.action_type.get_available_actions())
            best, best_front = None, front
            for action, offset in ((LANE_LEFT, -1), (LANE_RIGHT, 1)):
                if action not in available:
                    continue
                t_front, t_rear, t_closing = _lane_gaps(scene, offset)
                rear_needed = cfg.rear_gap + cfg.rear_time * t_closing
                if t_front > desired and t_front > best_front and t_rear > rear_needed:
                    best, best_front = action, t_front
            return best if best is not None else SLOWER
        if front > 2.0 * desired and not _vehicle_ahead_within(base, cfg.caution_radius):
            return FASTER
        return IDLE


def make_scripted_policy(name: str, *, action: str = "discrete", seed: int = 0) -> ScriptedPolicy:
    """Builds a scripted policy.

    Args:
        name: one of :data:`DISCRETE_POLICIES` (discrete) or :data:`CONTINUOUS_POLICIES`.
        action: "discrete" or "continuous", matching the env's ``action`` mode.
        seed: initial seed of ``random`` (``reset(seed)`` re-seeds it).

    Returns:
        An object with ``reset(seed)`` and ``act(obs, env) -> action``.

    Raises:
        ValueError: unknown action mode, or a name not valid for it (the message lists them).
    """
    if action == "discrete":
        if name not in DISCRETE_POLICIES:
            raise ValueError(
                f"unknown discrete scripted policy {name!r}; valid: {', '.join(DISCRETE_POLICIES)}"
                + (" ('circle' needs action='continuous')" if name == "circle" else "")
            )
        if name == "random":
            return RandomPolicy(action, seed)
        if name in _CONSTANT_DISCRETE:
            return ConstantPolicy(name, _CONSTANT_DISCRETE[name])
        return SafeDriver()
    if action == "continuous":
        if name not in CONTINUOUS_POLICIES:
            raise ValueError(
                f"unknown continuous scripted policy {name!r}; valid: "
                f"{', '.join(CONTINUOUS_POLICIES)}"
            )
        if name == "random":
            return RandomPolicy(action, seed)
        if name == "idle":
            return ConstantPolicy("idle", np.zeros(2, dtype=np.float32))
        return ConstantPolicy("circle", np.array([0.0, 1.0], dtype=np.float32))
    raise ValueError(f"unknown action mode {action!r}; valid: 'discrete', 'continuous'")
