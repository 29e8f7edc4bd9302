"""Hand-computed values of every paper-reward term on constructed scenes."""

import dataclasses
import math

import numpy as np
import pytest

from hanoiworld_jax.envs import TASKS
from hanoiworld_jax.envs import reward as rw

HW = rw.HIGHWAY_REWARD
MERGE = rw.MERGE_REWARD


def scene(speed=25.0, heading_error=0.0, on_road=True, others=()):
    return rw.Scene(
        ego=rw.EgoState(speed=speed, heading_error=heading_error, on_road=on_road),
        others=tuple(rw.OtherVehicle(dx=dx, dy=dy, speed=v) for dx, dy, v in others),
    )


def test_reward_params__table_columns():
    # Table 1 of the issue, column by column: (C, v_lo, v_hi, H, D, P, k, h, o, s, U, w, lane).
    expected = {
        "highway": (5.0, 23, 27, 0.4, 20, 1.0, 0.005, 0.2, 0.02, 0.0, 1.0, 0.85, "smart", 0.2),
        "merge": (1.0, 20, 28, 0.35, 12, 0.4, 0.015, 0.1, 0.1, 0.01, 0.8, 0.8, "penalty", -0.05),
        "roundabout": (1.0, 8, 15, 0.25, 8, 0.6, 0.01, 0.2, 0.15, 0.02, 1.0, 0.8, "penalty", -0.02),
    }
    for task, column in expected.items():
        for name in (task, f"{task}-fast"):
            p = TASKS[name].reward_params
            got = (
                p.collision_penalty, p.speed_low, p.speed_high, p.speed_weight, p.safe_distance,
                p.safe_distance_penalty, p.progress_weight, p.heading_weight, p.on_road_reward,
                p.survival_reward, p.success_bonus, p.blend_weight, p.lane_change_mode,
                p.lane_change_value,
            )  # fmt: skip
            assert got == column, name


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"speed_low": 30.0}, "speed_low"),
        ({"blend_weight": 1.5}, "blend_weight"),
        ({"lane_change_mode": "always"}, "lane_change_mode"),
        ({"safe_distance": 0.0}, "safe_distance"),
        ({"collision_penalty": -1.0}, "collision_penalty"),
    ],
)
def test_reward_params__invalid_value_names_field(changes, field):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(HW, **changes)


def test_speed_term__piecewise_values():
    assert rw.speed_term(11.5, HW) == pytest.approx(0.4 * 11.5 / 23)  # 0.2
    assert rw.speed_term(25.0, HW) == pytest.approx(0.4)
    assert rw.speed_term(27.0, HW) == pytest.approx(0.4)
    assert rw.speed_term(32.4, HW) == pytest.approx(0.4 * (1 - 0.5 * 5.4 / 27))  # 0.36
    assert rw.speed_term(100.0, HW) == 0.0
    assert rw.speed_term(-23.0, HW) == pytest.approx(-0.4)  # driving backwards


def test_ego_state__forward_speed_uses_heading_error():
    ego = rw.EgoState(speed=20.0, heading_error=math.pi / 3, on_road=True)
    assert ego.forward_speed == pytest.approx(10.0)


def test_safe_distance_term__hand_values():
    # v = 25 -> D_a = 20. Centre distance 15, lengths 5 -> gap 10 (not < D/2): 1 (1-10/20)^2 = 0.25.
    assert rw.safe_distance_term(scene(others=[(15, 0, 20)]), HW) == pytest.approx(-0.25)
    # Gap 7 < 10 in the same lane: tailgating, 3 (1 - 7/20)^2 = 1.2675.
    assert rw.safe_distance_term(scene(others=[(12, 0, 20)]), HW) == pytest.approx(-1.2675)
    # |dy| = 3: f = 0.5, and no tailgating factor off the lane: 0.5 (1 - 7/20)^2 = 0.21125.
    assert rw.safe_distance_term(scene(others=[(12, 3, 20)]), HW) == pytest.approx(-0.21125)
    # |dy| = 4.5: f = 0.2 -> 0.2 * 0.25 = 0.05; |dy| = 6.5 is beyond the adjacent lane.
    assert rw.safe_distance_term(scene(others=[(15, -4.5, 20)]), HW) == pytest.approx(-0.05)
    assert rw.safe_distance_term(scene(others=[(15, 6.5, 20)]), HW) == 0.0
    # Behind, or farther than D_a, does not count.
    assert rw.safe_distance_term(scene(others=[(-8, 0, 30), (30, 0, 20)]), HW) == 0.0
    # v = 10 -> D_a = 20 max(0.5, 0.4) = 10; gap 4 < D/2: 3 (1 - 0.4)^2 = 1.08.
    assert rw.safe_distance_term(scene(speed=10, others=[(9, 0, 5)]), HW) == pytest.approx(-1.08)
    # The worst vehicle counts, not the sum.
    worst = rw.safe_distance_term(scene(others=[(15, 0, 20), (12, 3, 20)]), HW)
    assert worst == pytest.approx(-0.25)
    # Overlapping cars (gap clipped to 0): full tailgating penalty 3 P.
    assert rw.safe_distance_term(scene(others=[(3, 0, 20)]), HW) == pytest.approx(-3.0)


def test_lane_change_term__modes():
    assert rw.lane_change_term(True, True, HW) == pytest.approx(0.2)
    assert rw.lane_change_term(True, False, HW) == 0.0
    assert rw.lane_change_term(False, True, HW) == 0.0
    assert rw.lane_change_term(True, False, MERGE) == pytest.approx(-0.05)
    assert rw.lane_change_term(True, False, rw.ROUNDABOUT_REWARD) == pytest.approx(-0.02)


def test_is_smart_lane_change__slow_leader_within_range():
    # Ego 25 m/s: a leader at gap 25 m driving 20 < 0.9 * 25 = 22.5 makes it smart.
    assert rw.is_smart_lane_change(scene(others=[(30, 0.5, 20)]), HW)
    assert not rw.is_smart_lane_change(scene(others=[(30, 0.5, 23)]), HW)  # not slow enough
    assert not rw.is_smart_lane_change(scene(others=[(60, 0, 10)]), HW)  # gap 55 > 50 m
    assert not rw.is_smart_lane_change(scene(others=[(30, 4, 10)]), HW)  # other lane
    assert not rw.is_smart_lane_change(scene(), HW)  # no leader


def test_progress_heading_on_road_survival_terms__hand_values():
    assert rw.progress_term(5.0, HW) == pytest.approx(0.025)
    assert rw.heading_term(math.pi / 4, HW) == pytest.approx(0.15)
    assert rw.heading_term(-math.pi / 4 + 2 * math.pi, HW) == pytest.approx(0.15)  # wrapped
    assert rw.heading_term(math.pi / 2, MERGE) == pytest.approx(0.05)
    assert rw.on_road_term(True, HW) == pytest.approx(0.02)
    assert rw.on_road_term(False, HW) == pytest.approx(-0.5)
    assert rw.survival_term(MERGE) == pytest.approx(0.01)


def test_paper_reward__blend_bonus_crash_and_clip():
    s = scene(speed=25, others=[(15, 0, 20)])
    # S = speed 0.4 + safe -0.25 + lane 0 + progress 0.025 + heading 0.2 + on-road 0.02 + 0
    #   = 0.395; r = 0.85 * 0.395 + 0.15 * 0.6 = 0.42575.
    kw = dict(progress=5.0, lane_changed=False, smart_lane_change=False, env_reward=0.6, params=HW)
    r, terms = rw.paper_reward(s, crashed=False, last_step=False, **kw)
    assert r == pytest.approx(0.42575)
    assert set(terms) == set(rw.TERM_NAMES)
    assert terms["safe_distance"] == pytest.approx(-0.25)
    assert terms["success_bonus"] == 0.0
    r_last, terms_last = rw.paper_reward(s, crashed=False, last_step=True, **kw)
    assert r_last == pytest.approx(0.42575 + 1.0)
    assert terms_last["success_bonus"] == 1.0
    r_crash, terms_crash = rw.paper_reward(s, crashed=True, last_step=True, **kw)
    assert r_crash == -5.0
    assert terms_crash["collision"] == -5.0
    assert sum(abs(v) for k, v in terms_crash.items() if k != "collision") == 0.0
    # Off the road, backwards, tailgating: S = -0.4 - 3 + 0 - 0.025 + 0 - 0.5 = -3.925 -> clip -2.
    bad = scene(speed=23, heading_error=math.pi, on_road=False, others=[(3, 0, 0)])
    r_bad, _ = rw.paper_reward(
        bad, progress=-5.0, lane_changed=False, smart_lane_change=False, crashed=False,
        last_step=False, env_reward=0.0, params=HW,
    )  # fmt: skip
    assert r_bad == -2.0


class _FakeNetwork:
    graph = {"a": {"b": [0, 1, 2]}, "b": {"c": [0, 1, 2], "d": [0]}}


def test_lane_change_event__same_edge_continuation_and_width_change():
    net = _FakeNetwork()
    assert rw.lane_change_event(net, ("a", "b", 0), ("a", "b", 1))
    assert not rw.lane_change_event(net, ("a", "b", 1), ("a", "b", 1))
    assert rw.lane_change_event(net, ("a", "b", 1), ("b", "c", 2))  # same width: a change
    assert not rw.lane_change_event(net, ("a", "b", 1), ("b", "c", 1))
    assert not rw.lane_change_event(net, ("a", "b", 2), ("b", "d", 0))  # road narrows


def test_progress_along_lane__straight_and_circular():
    from highway_env.road.lane import CircularLane, StraightLane

    straight = StraightLane([0, 0], [100, 0])
    got = rw.progress_along_lane(straight, np.array([10.0, 0.0]), np.array([15.0, 4.0]))
    assert got == pytest.approx(5.0)  # a lane change does not add progress
    ring = CircularLane([0, 0], 20.0, 0.0, math.pi, clockwise=True)
    before = np.array([20.0, 0.0])
    after = 20.0 * np.array([math.cos(0.3), math.sin(0.3)])
    assert rw.progress_along_lane(ring, before, after) == pytest.approx(20.0 * 0.3)  # arc length
