"""Initial paths that turn later (``initial_path.lead_in_paths``) and their choice by timing.

The scene: a left turn across an oncoming lane from a standstill (USA_Peach-4_8_T-1's situation,
built here by hand, no CommonRoad file): the ego waits at (0, 0) heading north, an oncoming car
drives south on the lane beside it (abreast of the ego at 1.6 s) and a car from behind brakes to a
stop where the ego stands. The shortest path turns left at once, into the oncoming car's lane;
waiting at the start is cut short by the car behind. Real geometry throughout; the last test runs
IPOPT with a small map field (trained in a few seconds instead of the default's minute).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from small_fields import SMALL_MAP_FIELD

from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.initial_path import (
    LeadInBlockedError,
    initial_trajectory,
    lead_in_paths,
    straight_length,
)
from dnfomp_nlp.planning import INITIAL_ACCEL, initial_path, into_goal_box, plan
from dnfomp_nlp.scenario import EgoSpec, GoalRegion, MovingObstacle, Scenario, StartGoalPose
from dnfomp_nlp.speed_profile import avoiding_profile, first_avoiding

torch.set_num_threads(1)

#: a CommonRoad-like car: tight turns, rear axle 1.4 m behind the footprint centre
EGO = EgoSpec(length=4.5, width=1.6, wheelbase=2.6, max_curvature=0.7, desired_speed=11.0, rear_axle=1.4)
ARRIVAL = 5.5  # s, the goal time window (pinned)


def car(t: np.ndarray, x, y, theta: float) -> MovingObstacle:
    n = t.size
    return MovingObstacle(4.6, 1.9, t, np.broadcast_to(np.asarray(x, float), (n,)).copy(),
                          np.broadcast_to(np.asarray(y, float), (n,)).copy(), np.full(n, theta))


def left_turn(moving: bool = True, window=(ARRIVAL, ARRIVAL), static=()) -> Scenario:
    t = np.linspace(0.0, 10.0, 101)
    oncoming = car(t, -3.2, 10.0 * (1.6 - t), -0.5 * math.pi)  # southbound, beside the ego at 1.6 s
    v0, y_stop = 12.0, 0.0  # the car behind: 12 m/s at y = -20, braking to a stop at the ego's start
    a = v0 * v0 / (2.0 * (y_stop + 20.0))
    tt = np.minimum(t, v0 / a)
    behind = car(t, 0.0, -20.0 + v0 * tt - 0.5 * a * tt * tt, 0.5 * math.pi)
    return Scenario(
        name="left_turn_across", bounds=(-35.0, -25.0, 12.0, 25.0), static_obstacles=tuple(static),
        drivable=None, ego=EGO, start=StartGoalPose(0.0, 0.0, 0.5 * math.pi, v=0.0),
        goal=StartGoalPose(-22.0, 9.0, math.pi),
        goal_region=GoalRegion(half_length=6.0, half_width=1.5, heading_tolerance=0.5, time=window),
        moving_obstacles=(oncoming, behind) if moving else (),
    )


def straight_poses(path, upto: float) -> np.ndarray:
    """The poses of ``path`` within ``upto`` m of arc length from its start."""
    return path.poses[path.arclength <= upto + 1e-9]


def test_a_lead_in_drives_straight_first_then_reaches_the_goal():
    sc = left_turn(moving=False)
    base = initial_trajectory(sc, 100)
    assert straight_length(base) < 1.0  # the shortest path turns at once
    path = initial_trajectory(sc, 100, lead_in=4.0)
    assert straight_length(path) >= 4.0 - 0.3  # 4 m of the reference point, poses every ~0.28 m
    first = straight_poses(path, 3.5)
    assert np.allclose(first[:, 2], sc.start.theta) and np.allclose(first[:, 0], sc.start.x, atol=1e-9)
    assert np.allclose(path.poses[-1, :2], (sc.goal.x, sc.goal.y))
    assert math.isclose(math.remainder(path.theta[-1] - sc.goal.theta, 2 * math.pi), 0.0, abs_tol=1e-9)
    assert check_trajectory(sc, path, include_moving=False).collision_free
    # turning later costs at most the lead-in in length
    assert base.arclength[-1] < path.arclength[-1] <= base.arclength[-1] + 4.0


def test_lead_in_into_a_wall_and_bad_values():
    wall = np.array([[-3.0, 7.0], [3.0, 7.0], [3.0, 8.0], [-3.0, 8.0]])  # across the road, 7 m ahead
    sc = left_turn(moving=False, static=(wall,))
    with pytest.raises(LeadInBlockedError, match="straight stretch collides"):
        initial_trajectory(sc, 100, lead_in=8.0)  # the car's front (2.25 m ahead of its centre) hits it
    with pytest.raises(ValueError, match="no initial path") as err:
        initial_trajectory(sc, 100, lead_in=4.0)  # fits, but leaves no room to turn before the wall
    assert not isinstance(err.value, LeadInBlockedError)
    # 2 m: a path; 4 m: none from there, skipped; 8 m: blocked, the end of the sequence
    assert [d for d, _ in lead_in_paths(sc, 100)] == [2.0]
    with pytest.raises(ValueError, match="lead_in must be >= 0"):
        initial_trajectory(sc, 100, lead_in=-1.0)
    with pytest.raises(ValueError, match="lengths must increase"):
        lead_in_paths(sc, 100, lengths=(4.0, 2.0))
    with pytest.raises(TypeError, match="base must be a Trajectory"):
        lead_in_paths(sc, 100, base=[1, 2])


def test_lead_ins_the_base_path_already_drives_are_skipped():
    # goal straight ahead 40 m north: the shortest path is one straight line, a lead-in adds nothing
    north = 0.5 * math.pi
    sc = Scenario(name="straight", bounds=(-10.0, -10.0, 10.0, 50.0), static_obstacles=(), drivable=None,
                  ego=EGO, start=StartGoalPose(0.0, 0.0, north), goal=StartGoalPose(0.0, 40.0, north))
    base = initial_trajectory(sc, 100)
    assert straight_length(base) == pytest.approx(40.0)
    assert list(lead_in_paths(sc, 100, base=base)) == []


def test_no_timing_along_the_shortest_path_but_a_lead_in_has_one():
    sc = left_turn()
    shortest = into_goal_box(initial_trajectory(sc, 100), sc)
    _, info = avoiding_profile(sc, shortest, accel=INITIAL_ACCEL)
    assert not info["collision_free"]  # waiting is cut short by the car behind, going early hits the other

    timed, choice = first_avoiding(
        sc, ((d, into_goal_box(p, sc)) for d, p in lead_in_paths(sc, 100)), accel=INITIAL_ACCEL
    )
    assert choice["chosen"] == 2.0 and [c["label"] for c in choice["tried"]] == [2.0]
    report = check_trajectory(sc, timed)
    assert report.collision_free, report.first_collision
    assert timed.t[-1] == pytest.approx(ARRIVAL, abs=1e-3)

    # plan()'s default initial path is that one
    start = initial_path(sc, 100)
    assert check_trajectory(sc, start).collision_free
    assert np.array_equal(start.poses, timed.poses)


def test_a_collision_free_but_late_candidate_is_not_taken():
    # a window the lead-in paths cannot meet (arrival at 3 s: 26 m from a standstill needs ~5 s)
    sc = left_turn(window=(3.0, 3.0))
    paths = [(d, into_goal_box(p, sc)) for d, p in lead_in_paths(sc, 100)]
    late = [avoiding_profile(sc, p, accel=INITIAL_ACCEL)[1] for _, p in paths]
    assert any(i["collision_free"] and i["in_window"] is False for i in late)
    timed, choice = first_avoiding(sc, paths, accel=INITIAL_ACCEL)
    assert timed is None and choice["chosen"] is None and len(choice["tried"]) == len(paths)


def test_first_avoiding_checks_its_input():
    sc = left_turn()
    with pytest.raises(TypeError, match=r"\(label, Trajectory\) pairs"):
        first_avoiding(sc, [initial_trajectory(sc, 20)])
    with pytest.raises(TypeError, match="unknown speed profile options"):
        first_avoiding(sc, [], bogus=1)


def test_ipopt_plans_the_left_turn_from_the_lead_in_start():
    # an end-to-end guard of the default start, not proof that it is needed: here IPOPT also solves
    # from the colliding shortest path (round 1, 53 iterations against 29 from the lead-in start)
    result = plan(left_turn(), method="ipopt", seed=0, **SMALL_MAP_FIELD)
    assert result.status == "solved", (result.status, result.message, result.collision.first_collision)
    assert result.collision_free and not result.goal_misses
    assert result.trajectory.t[-1] == pytest.approx(ARRIVAL, abs=1e-3)
