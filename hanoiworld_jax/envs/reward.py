"""The paper's shaped driving reward (HanoiWorld Table 1, made precise). Host code.

The reward is split in two layers so that every term can be checked by hand:

* Pure functions of a small :class:`Scene` (the ego's state plus the other vehicles, all in the
  ego's lane frame) and of two per-step measurements (progress, lane-change event). They import
  nothing from highway-env.
* A thin adapter (:func:`scene_from_env`, :func:`lane_change_event`, :func:`progress_along_lane`)
  that reads highway-env's road and builds those inputs.

Measurements (the table leaves them open; these are our definitions):

* Ego lane frame: the lane highway-env currently assigns to the ego (``vehicle.lane``, the lane
  closest to its position and heading). Every other vehicle's centre is projected with that
  lane's ``local_coordinates``: ``dx = s_other - s_ego`` (signed centre-to-centre distance along
  the lane; arc length on the roundabout's circular lanes) and ``dy = l_other - l_ego`` (signed
  lateral offset; positive is to the ego's right, as in highway-env).
* Safe distance uses the bumper-to-bumper gap ``gap = max(0, dx - (L_ego + L_other) / 2)`` of
  vehicles whose centre is ahead (``dx > 0``) and that are in the same or an adjacent lane,
  i.e. ``|dy| < adjacent_lateral`` (6 m = 1.5 lane widths; lanes are 4 m wide on all tasks).
  The table's ``dx`` in ``P (1 - dx / D_a)^2 f`` is this gap.
* Lane-change event: the ego's lane id changed during the step while it stayed on the same road
  edge, or moved to the next edge of the same width (same number of lanes). A change that
  coincides with entering a road of another width (merge at x = 230 m, roundabout entry) is not
  counted. It is measured on the vehicle's position, not on the action, so it works for
  continuous actions and does not count refused LANE_LEFT/RIGHT commands.
* "Smart" lane change (highway): judged on the scene *before* the step, when the ego was still in
  the lane it leaves: the same-lane leader (``dx > 0``, ``|dy| < same_lane_lateral``, gap within
  ``smart_leader_range``) drives slower than ``smart_speed_ratio`` times the ego's speed.
* Progress: ``s_after - s_before`` of the ego's centre, both measured in the frame of the lane the
  ego occupied at the start of the step (so crossing a segment boundary or changing to a parallel
  lane does not jump; driving backwards is negative).
* Heading error: ``wrap(psi - psi_lane)`` with ``psi_lane`` the lane heading at the ego's
  longitudinal position; forward speed ``v_f = v cos(heading error)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

TERM_NAMES: tuple[str, ...] = (
    "speed",
    "safe_distance",
    "lane_change",
    "progress",
    "heading",
    "on_road",
    "survival",
    "success_bonus",
    "collision",
)
"""Keys of ``info["reward_terms"]``, in a fixed order."""

LaneChangeMode = Literal["smart", "penalty"]


@dataclasses.dataclass(frozen=True)
class RewardParams:
    """Parameters of the paper's shaped reward (Table 1). Defaults are the highway column."""

    collision_penalty: float = 5.0
    """C: a crash step gives reward -C (and ends the episode)."""
    speed_low: float = 23.0
    """v_lo (m/s): lower end of the rewarded forward-speed range."""
    speed_high: float = 27.0
    """v_hi (m/s): upper end of the rewarded forward-speed range."""
    speed_weight: float = 0.4
    """H: the speed term's value inside [v_lo, v_hi]."""
    safe_distance: float = 20.0
    """D (m): base safe distance; the active distance is D_a = D max(0.5, v / speed_reference)."""
    safe_distance_penalty: float = 1.0
    """P: the safe-distance penalty's scale."""
    safe_distance_speed_reference: float = 25.0
    """Speed (m/s) at which D_a = D."""
    safe_distance_min_scale: float = 0.5
    """Lower bound of D_a / D (the max(0.5, .) in the table)."""
    tailgating_factor: float = 3.0
    """Multiplier of the penalty when gap < D / 2 and |dy| < same_lane_lateral."""
    same_lane_lateral: float = 2.0
    """|dy| (m) below which a vehicle is in the ego's lane (f = 1)."""
    near_lane_lateral: float = 4.0
    """|dy| (m) below which f = near_lane_factor (between same_lane_lateral and this)."""
    adjacent_lateral: float = 6.0
    """|dy| (m) below which a vehicle counts as in the same or an adjacent lane."""
    near_lane_factor: float = 0.5
    """f for same_lane_lateral <= |dy| < near_lane_lateral."""
    far_lane_factor: float = 0.2
    """f for near_lane_lateral <= |dy| < adjacent_lateral."""
    lane_change_mode: LaneChangeMode = "smart"
    """"smart": lane_change_value only for a lane change behind a slow leader (highway);
    "penalty": lane_change_value for every lane change (merge, roundabout)."""
    lane_change_value: float = 0.2
    """Lane-change term when it applies: +0.2 highway, -0.05 merge, -0.02 roundabout."""
    smart_leader_range: float = 50.0
    """Gap (m) within which the same-lane leader is considered for a smart lane change."""
    smart_speed_ratio: float = 0.9
    """A leader slower than this times the ego's speed makes a lane change smart."""
    progress_weight: float = 0.005
    """k: reward per metre of progress along the route."""
    heading_weight: float = 0.2
    """h: heading term h (1 - |heading error| / pi)."""
    on_road_reward: float = 0.02
    """o: per step on the road."""
    off_road_penalty: float = 0.5
    """Per step off the road the on-road term is -off_road_penalty."""
    survival_reward: float = 0.0
    """s: per (non-crash) step."""
    success_bonus: float = 1.0
    """U: added on the last step of an episode that ends without a crash."""
    blend_weight: float = 0.85
    """w: r = clip(w S + (1 - w) r_env, -reward_clip, reward_clip)."""
    reward_clip: float = 2.0
    """Bound of the clip of the blended per-step reward."""

    def __post_init__(self) -> None:
        if self.collision_penalty < 0:
            raise ValueError(
                f"collision_penalty must be >= 0 (it is subtracted), got {self.collision_penalty}"
            )
        if not 0 < self.speed_low <= self.speed_high:
            raise ValueError(
                f"speed_low/speed_high must satisfy 0 < speed_low <= speed_high, got "
                f"{self.speed_low}, {self.speed_high}"
            )
        for name in (
            "safe_distance",
            "safe_distance_speed_reference",
            "safe_distance_min_scale",
            "same_lane_lateral",
            "reward_clip",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.same_lane_lateral <= self.near_lane_lateral <= self.adjacent_lateral:
            raise ValueError(
                "same_lane_lateral <= near_lane_lateral <= adjacent_lateral must hold, got "
                f"{self.same_lane_lateral}, {self.near_lane_lateral}, {self.adjacent_lateral}"
            )
        for name in (
            "safe_distance_penalty",
            "tailgating_factor",
            "near_lane_factor",
            "far_lane_factor",
            "smart_leader_range",
            "smart_speed_ratio",
            "off_road_penalty",
            "success_bonus",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lane_change_mode not in ("smart", "penalty"):
            raise ValueError(
                f"lane_change_mode must be 'smart' or 'penalty', got {self.lane_change_mode!r}"
            )
        if not 0.0 <= self.blend_weight <= 1.0:
            raise ValueError(f"blend_weight must be in [0, 1], got {self.blend_weight}")


HIGHWAY_REWARD = RewardParams()
"""Table 1, highway column."""

MERGE_REWARD = RewardParams(
    collision_penalty=1.0,
    speed_low=20.0,
    speed_high=28.0,
    speed_weight=0.35,
    safe_distance=12.0,
    safe_distance_penalty=0.4,
    lane_change_mode="penalty",
    lane_change_value=-0.05,
    progress_weight=0.015,
    heading_weight=0.1,
    on_road_reward=0.1,
    survival_reward=0.01,
    success_bonus=0.8,
    blend_weight=0.8,
)
"""Table 1, merge column."""

ROUNDABOUT_REWARD = RewardParams(
    collision_penalty=1.0,
    speed_low=8.0,
    speed_high=15.0,
    speed_weight=0.25,
    safe_distance=8.0,
    safe_distance_penalty=0.6,
    lane_change_mode="penalty",
    lane_change_value=-0.02,
    progress_weight=0.01,
    heading_weight=0.2,
    on_road_reward=0.15,
    survival_reward=0.02,
    success_bonus=1.0,
    blend_weight=0.8,
)
"""Table 1, roundabout column."""


@dataclasses.dataclass(frozen=True)
class EgoState:
    """The ego vehicle, in its own lane frame."""

    speed: float
    """Scalar speed v (m/s)."""
    heading_error: float
    """wrap(psi - psi_lane) in [-pi, pi] (rad)."""
    on_road: bool
    """Whether highway-env considers the ego on its lane (``vehicle.on_road``)."""
    length: float = 5.0
    """Vehicle length (m)."""

    @property
    def forward_speed(self) -> float:
        """v_f = v cos(heading error) (m/s): speed along the lane."""
        return self.speed * math.cos(self.heading_error)


@dataclasses.dataclass(frozen=True)
class OtherVehicle:
    """Another vehicle (or a static obstacle) in the ego's lane frame."""

    dx: float
    """Signed centre-to-centre longitudinal offset s_other - s_ego (m); > 0 is ahead."""
    dy: float
    """Signed lateral offset l_other - l_ego (m); > 0 is to the ego's right."""
    speed: float
    """Scalar speed (m/s); 0 for obstacles."""
    length: float = 5.0
    """Vehicle length (m)."""


@dataclasses.dataclass(frozen=True)
class Scene:
    """The ego and the vehicles around it, all in the ego's lane frame."""

    ego: EgoState
    others: tuple[OtherVehicle, ...] = ()


def wrap_to_pi(angle: float) -> float:
    """Wraps an angle (rad) to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def bumper_gap(ego: EgoState, other: OtherVehicle) -> float:
    """Gap (m) from the ego's front bumper to the rear bumper of a vehicle ahead, >= 0."""
    return max(0.0, other.dx - 0.5 * (ego.length + other.length))


def lane_leader(scene: Scene, *, lateral: float, max_gap: float = math.inf) -> OtherVehicle | None:
    """The nearest vehicle ahead (dx > 0) with |dy| < lateral and gap <= max_gap, or None."""
    candidates = [
        o
        for o in scene.others
        if o.dx > 0 and abs(o.dy) < lateral and bumper_gap(scene.ego, o) <= max_gap
    ]
    return min(candidates, key=lambda o: o.dx, default=None)


def speed_term(forward_speed: float, params: RewardParams) -> float:
    """Speed term of S.

    H v_f / v_lo below [v_lo, v_hi] (negative when driving backwards), H inside it and
    H max(0, 1 - 0.5 (v_f - v_hi) / v_hi) above it.
    """
    h, lo, hi = params.speed_weight, params.speed_low, params.speed_high
    if forward_speed < lo:
        return h * forward_speed / lo
    if forward_speed <= hi:
        return h
    return h * max(0.0, 1.0 - 0.5 * (forward_speed - hi) / hi)


def lateral_factor(dy: float, params: RewardParams) -> float:
    """f(|dy|): 1 in the ego's lane, near_lane_factor when |dy| < 4 m, far_lane_factor beyond."""
    ady = abs(dy)
    if ady < params.same_lane_lateral:
        return 1.0
    if ady < params.near_lane_lateral:
        return params.near_lane_factor
    return params.far_lane_factor


def safe_distance_term(scene: Scene, params: RewardParams) -> float:
    """Safe-distance term of S: -max_i P (1 - gap_i / D_a)^2 f_i (x3 when tailgating).

    Over vehicles ahead (dx > 0) in the same or an adjacent lane (|dy| < adjacent_lateral) with
    bumper gap < D_a = D max(0.5, v / 25). Tailgating: gap < D / 2 and |dy| < same_lane_lateral.
    0 when no vehicle qualifies.
    """
    ego = scene.ego
    active = params.safe_distance * max(
        params.safe_distance_min_scale, ego.speed / params.safe_distance_speed_reference
    )
    worst = 0.0
    for other in scene.others:
        if other.dx <= 0 or abs(other.dy) >= params.adjacent_lateral:
            continue
        gap = bumper_gap(ego, other)
        if gap >= active:
            continue
        penalty = (
            params.safe_distance_penalty
            * (1.0 - gap / active) ** 2
            * lateral_factor(other.dy, params)
        )
        if gap < 0.5 * params.safe_distance and abs(other.dy) < params.same_lane_lateral:
            penalty *= params.tailgating_factor
        worst = max(worst, penalty)
    return -worst


def is_smart_lane_change(scene_before: Scene, params: RewardParams) -> bool:
    """Whether a lane change starting from ``scene_before`` leaves a slow same-lane leader.

    The leader is the nearest vehicle ahead with |dy| < same_lane_lateral and gap within
    smart_leader_range; it is slow when its speed < smart_speed_ratio * ego speed.
    """
    leader = lane_leader(
        scene_before, lateral=params.same_lane_lateral, max_gap=params.smart_leader_range
    )
    return leader is not None and leader.speed < params.smart_speed_ratio * scene_before.ego.speed


def lane_change_term(lane_changed: bool, smart: bool, params: RewardParams) -> float:
    """Lane-change term of S.

    "smart" mode: lane_change_value for a lane change that is smart, else 0.
    "penalty" mode: lane_change_value (negative) for every lane change.
    """
    if not lane_changed:
        return 0.0
    if params.lane_change_mode == "penalty":
        return params.lane_change_value
    return params.lane_change_value if smart else 0.0


def progress_term(progress: float, params: RewardParams) -> float:
    """Progress term of S: k * (metres along the route this step)."""
    return params.progress_weight * progress


def heading_term(heading_error: float, params: RewardParams) -> float:
    """Heading term of S: h (1 - |wrap(psi - psi_lane)| / pi)."""
    return params.heading_weight * (1.0 - abs(wrap_to_pi(heading_error)) / math.pi)


def on_road_term(on_road: bool, params: RewardParams) -> float:
    """On-road term of S: +o on the road, -off_road_penalty off it."""
    return params.on_road_reward if on_road else -params.off_road_penalty


def survival_term(params: RewardParams) -> float:
    """Survival term of S: s per step."""
    return params.survival_reward


def paper_reward(
    scene: Scene,
    *,
    progress: float,
    lane_changed: bool,
    smart_lane_change: bool,
    crashed: bool,
    last_step: bool,
    env_reward: float,
    params: RewardParams,
) -> tuple[float, dict[str, float]]:
    """The paper's per-step reward and its terms.

    Crash step: reward -C, terms all 0 except ``collision = -C`` (the shaping does not apply).
    Otherwise ``r = clip(w S + (1 - w) r_env, -2, 2)`` with S the sum of the seven shaping terms,
    plus U (``success_bonus``) when ``last_step``.

    Args:
        scene: the scene after the step (ego and others in the ego's lane frame).
        progress: metres along the route this step (see the module docstring).
        lane_changed: whether a lane-change event happened this step.
        smart_lane_change: whether that lane change was smart (judged on the scene before it).
        crashed: whether the ego crashed this step.
        last_step: whether this step ends the episode (terminated or truncated).
        env_reward: highway-env's own reward this step.
        params: the task's reward parameters.

    Returns:
        ``(reward, terms)`` with terms keyed by :data:`TERM_NAMES`.
    """
    terms = dict.fromkeys(TERM_NAMES, 0.0)
    if crashed:
        terms["collision"] = -params.collision_penalty
        return -params.collision_penalty, terms
    terms["speed"] = speed_term(scene.ego.forward_speed, params)
    terms["safe_distance"] = safe_distance_term(scene, params)
    terms["lane_change"] = lane_change_term(lane_changed, smart_lane_change, params)
    terms["progress"] = progress_term(progress, params)
    terms["heading"] = heading_term(scene.ego.heading_error, params)
    terms["on_road"] = on_road_term(scene.ego.on_road, params)
    terms["survival"] = survival_term(params)
    shaped = sum(terms[name] for name in TERM_NAMES[:7])
    w = params.blend_weight
    reward = float(
        np.clip(w * shaped + (1.0 - w) * env_reward, -params.reward_clip, params.reward_clip)
    )
    if last_step:
        terms["success_bonus"] = params.success_bonus
        reward += params.success_bonus
    return reward, terms


# --------------------------------------------------------------------------------------------
# Adapter: highway-env road -> Scene. Kept apart from the pure terms above.
# --------------------------------------------------------------------------------------------

SCENE_RADIUS = 100.0
"""Vehicles farther than this (m, Euclidean) from the ego are left out of the scene."""


def _lane_frame_heading_error(vehicle: Any, lane: Any) -> float:
    s, _ = lane.local_coordinates(vehicle.position)
    return wrap_to_pi(float(vehicle.heading) - float(lane.heading_at(s)))


def scene_from_env(env: Any, radius: float = SCENE_RADIUS) -> Scene:
    """Builds the :class:`Scene` of a highway-env environment's current state.

    Args:
        env: the unwrapped highway-env environment (``env.unwrapped``).
        radius: vehicles and obstacles farther than this (m) are left out.

    Returns:
        The ego's state and every other vehicle and obstacle (speed 0) within ``radius``, in the
        ego's lane frame (see the module docstring).
    """
    ego = env.vehicle
    lane = ego.lane
    s_ego, l_ego = lane.local_coordinates(ego.position)
    ego_state = EgoState(
        speed=float(ego.speed),
        heading_error=_lane_frame_heading_error(ego, lane),
        on_road=bool(ego.on_road),
        length=float(ego.LENGTH),
    )
    others = []
    for other in list(env.road.vehicles) + list(env.road.objects):
        if other is ego:
            continue
        if np.linalg.norm(np.asarray(other.position) - ego.position) > radius:
            continue
        s, lat = lane.local_coordinates(other.position)
        others.append(
            OtherVehicle(
                dx=float(s - s_ego),
                dy=float(lat - l_ego),
                speed=float(getattr(other, "speed", 0.0)),
                length=float(getattr(other, "LENGTH", 5.0)),
            )
        )
    return Scene(ego=ego_state, others=tuple(others))


def progress_along_lane(
    lane: Any, position_before: np.ndarray, position_after: np.ndarray
) -> float:
    """Metres travelled along ``lane`` (the lane at the step's start): s_after - s_before."""
    s_before, _ = lane.local_coordinates(position_before)
    s_after, _ = lane.local_coordinates(position_after)
    return float(s_after - s_before)


def lane_change_event(
    network: Any, lane_index_before: Sequence[Any], lane_index_after: Sequence[Any]
) -> bool:
    """Whether the ego changed lane between two ``lane_index`` tuples ``(from, to, id)``.

    True when the lane id changed while the edge stayed the same, or while moving to an edge
    with the same number of lanes (a straight continuation). False when the ego entered a road
    of another width (the id changes there without a lane change).
    """
    from_b, to_b, id_b = lane_index_before
    from_a, to_a, id_a = lane_index_after
    if id_a == id_b:
        return False
    if (from_a, to_a) == (from_b, to_b):
        return True
    return len(network.graph[from_a][to_a]) == len(network.graph[from_b][to_b])
