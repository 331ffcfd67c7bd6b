"""The traffic cases: each is hard in its intended way and solvable.

For every case (a) the naive plan, the lane route at the desired speed (``initial_trajectory`` and
``astar_trajectory``), hits a moving car (exact geometry), and (b) a plan built here by hand, a
braking profile and/or a lane change, is collision-free with the cars, the map and the drivable
area, within the curvature limit (the NLP's chord condition), never faster than the desired
speed and within 3 m/s^2 of longitudinal acceleration (the NLP's default bound).
"""

import math

import numpy as np
import pytest

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.initial_path import initial_trajectory
from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.scenario import Scenario
from dnfomp_nlp.traffic import LANE, TRAFFIC_CASES
from dnfomp_nlp.trajectory import Trajectory
from formulations import terms
from formulations.ops import NUMPY

ACCEL = 2.0  # m/s^2 used by the hand-built plans (the NLP allows 3)


def lane_path(sc: Scenario, changes=(), n: int = 400):
    """Poses (n, 3) along y(x) from the start to the goal: the start lane plus cosine lane changes
    ``changes`` = [(x_from, x_to, dy), ...]; headings are the exact tangent."""
    x = np.linspace(sc.start.x, sc.goal.x, n)
    y = np.full(n, sc.start.y)
    dy = np.zeros(n)
    for a, b, shift in changes:
        u = np.clip((x - a) / (b - a), 0.0, 1.0)
        y += shift * 0.5 * (1.0 - np.cos(math.pi * u))
        dy += np.where((u > 0) & (u < 1), shift * math.pi / (2 * (b - a)) * np.sin(math.pi * u), 0.0)
    return np.stack([x, y, np.arctan(dy)], axis=1)


def valley(v_cruise: float, v_low: float, s1: float, s2: float):
    """Speed (m/s) as a function of arc length s (m): v_low on [s1, s2], braking into it and
    accelerating out of it at ACCEL, never above v_cruise."""

    def v(s: np.ndarray) -> np.ndarray:
        into = np.sqrt(v_low**2 + 2 * ACCEL * np.maximum(s1 - s, 0.0))
        out = np.sqrt(v_low**2 + 2 * ACCEL * np.maximum(s - s2, 0.0))
        return np.minimum(v_cruise, np.where(s < s1, into, out))

    return v


def timed(poses: np.ndarray, speed_of_s) -> Trajectory:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
    v_mid = speed_of_s(0.5 * (s[1:] + s[:-1]))
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / v_mid)])
    return Trajectory(poses[:, 0], poses[:, 1], poses[:, 2], t)


def assert_feasible(sc: Scenario, tr: Trajectory) -> None:
    rep = check_trajectory(sc, tr)
    assert rep.collision_free, rep.first_collision
    x, y, th, t = tr.x, tr.y, tr.theta, tr.t
    kmax = sc.ego.max_curvature
    assert np.min(terms.curvature_margin(NUMPY, x, y, th, kmax)) >= 0.0
    assert path_metrics(tr)["max_curvature"] <= kmax
    assert np.max(tr.speeds) <= sc.ego.desired_speed * (1 + 1e-9)
    assert np.max(np.abs(terms.longitudinal_acceleration(NUMPY, x, y, t))) <= 3.0
    assert np.allclose(tr.poses[0, :3], [sc.start.x, sc.start.y, sc.start.theta])
    assert np.allclose(tr.poses[-1, :3], [sc.goal.x, sc.goal.y, sc.goal.theta])


@pytest.mark.parametrize("name", sorted(TRAFFIC_CASES))
def test_naive_plan_hits_a_car(name):
    sc = TRAFFIC_CASES[name]()
    assert sc.drivable is not None and sc.moving_obstacles
    assert Scenario.from_dict(sc.to_dict()).to_dict() == TRAFFIC_CASES[name]().to_dict()  # deterministic
    for route in (initial_trajectory(sc), astar_trajectory(sc)):
        assert check_trajectory(sc, route, include_moving=False).collision_free
        rep = check_trajectory(sc, route)
        assert not rep.collision_free and rep.first_collision["what"].startswith("moving:")


def cruise(sc: Scenario, factor: float = 1.0):
    v = factor * sc.ego.desired_speed
    return lambda s: np.full_like(s, v)


def first_hit(sc: Scenario, tr: Trajectory):
    rep = check_trajectory(sc, tr)
    return None if rep.collision_free else rep.first_collision["what"]


def test_head_on_yield_by_braking_or_the_shoulder():
    sc = TRAFFIC_CASES["head_on"]()
    v = sc.ego.desired_speed
    # brake to 5 m/s from x = 60 to x = 110: the overtaker is back in its lane before they meet
    assert_feasible(sc, timed(lane_path(sc), valley(v, 5.0, 50.0, 100.0)))
    # or keep going and let it pass on the shoulder (2.5 m to the right, back after x = 175)
    assert_feasible(sc, timed(lane_path(sc, [(90.0, 115.0, -2.5), (175.0, 205.0, 2.5)]), cruise(sc)))
    # swerving left instead meets the overtaken car
    assert first_hit(sc, timed(lane_path(sc, [(90.0, 115.0, LANE), (175.0, 205.0, -LANE)]), cruise(sc))) \
        == "moving:1"


def test_two_crossing_needs_both_cars_to_pass():
    sc = TRAFFIC_CASES["two_crossing"]()
    assert first_hit(sc, timed(lane_path(sc), cruise(sc))) == "moving:0"
    # a little slower meets the second car
    assert first_hit(sc, timed(lane_path(sc), cruise(sc, 0.85))) == "moving:1"
    # braking to 5 m/s before the crossing lets both pass
    assert_feasible(sc, timed(lane_path(sc), valley(sc.ego.desired_speed, 5.0, 60.0, 90.0)))


def test_double_crossing_is_timed_at_both_intersections():
    sc = TRAFFIC_CASES["double_crossing"]()
    assert first_hit(sc, timed(lane_path(sc), cruise(sc))) == "moving:0"
    assert first_hit(sc, timed(lane_path(sc), cruise(sc, 0.8))) == "moving:1"
    # brake to 4 m/s before the first crossing, then speed up: both cars are gone in time
    assert_feasible(sc, timed(lane_path(sc), valley(sc.ego.desired_speed, 4.0, 40.0, 60.0)))


def test_stalled_go_around_after_the_oncoming_car():
    sc = TRAFFIC_CASES["stalled"]()
    ob = sc.moving_obstacles[0]
    assert np.ptp(ob.pose_at(np.linspace(0, 60, 7)), axis=0).max() == 0.0  # it does not move
    around = [(75.0, 93.0, LANE), (115.0, 133.0, -LANE)]
    assert_feasible(sc, timed(lane_path(sc, around), cruise(sc)))
    # pulling out 15 m earlier meets the oncoming car
    early = [(60.0, 78.0, LANE), (100.0, 118.0, -LANE)]
    assert first_hit(sc, timed(lane_path(sc, early), cruise(sc))) == "moving:1"


def test_faster_behind_move_over_and_back():
    sc = TRAFFIC_CASES["faster_behind"]()
    assert sc.moving_obstacles[0].pose_at(np.array([0.0]))[0, 0] < sc.start.x  # it is behind
    assert_feasible(sc, timed(lane_path(sc, [(35.0, 65.0, -LANE), (150.0, 180.0, LANE)]), cruise(sc)))
    # slowing down in the lane does not help: it is faster anyway
    assert first_hit(sc, timed(lane_path(sc), cruise(sc, 0.6))) == "moving:0"


def test_follow_slower_at_a_gap_then_reach_the_goal():
    sc = TRAFFIC_CASES["follow_slower"]()
    # no room beside the slow car: a pass in the lane leaves the drivable area
    width = max(p[:, 1].max() - p[:, 1].min() for p in sc.drivable if p[:, 0].max() - p[:, 0].min() > 200)
    assert width < 2 * sc.ego.width
    # follow at its 6 m/s until x = 105 (it has turned off by then), then accelerate to the goal
    tr = timed(lane_path(sc), valley(sc.ego.desired_speed, 6.0, 0.0, 95.0))
    assert_feasible(sc, tr)
    assert check_trajectory(sc, tr).min_clearance_moving > 8.0  # a safe gap all the way


def test_cut_in_brake_and_follow():
    sc = TRAFFIC_CASES["cut_in"]()
    car = sc.moving_obstacles[0]
    assert car.pose_at(np.array([0.0]))[0, 1] > 0 > car.pose_at(np.array([20.0]))[0, 1]  # left -> ego lane
    tr = timed(lane_path(sc), valley(sc.ego.desired_speed, 8.0, 60.0, 1e3))
    assert_feasible(sc, tr)
    assert check_trajectory(sc, tr).min_clearance_moving > 5.0
