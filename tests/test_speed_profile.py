"""``speed_profile.avoiding_profile``: a speed profile along a fixed path that avoids the moving cars.

Real geometry throughout: every collision claim is checked with ``geometry.check_trajectory`` (the
exact footprint test on its dense sampling), on small hand-built straight roads where the answer is
known, and on the built-in 'crossing' map through ``planning.initial_path``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.planning import INITIAL_ACCEL, initial_path
from dnfomp_nlp.scenario import (
    EgoSpec,
    GoalRegion,
    MovingObstacle,
    Scenario,
    StartGoalPose,
    builtin_scenarios,
)
from dnfomp_nlp.speed_profile import SpeedProfileConfig, avoiding_profile
from dnfomp_nlp.trajectory import Trajectory

EGO = EgoSpec()  # 4.9 x 1.9 m, 40 km/h
V_MAX = EGO.desired_speed
ROAD_LENGTH = 60.0  # m, along +x from the origin
LANE = 3.5  # m
ACCEL = SpeedProfileConfig().accel  # m/s^2, the module's default bound
REL = 1e-6  # relative slack for float rounding in the checks below


def road_path(n: int = 61, length: float = ROAD_LENGTH) -> Trajectory:
    """A straight path along +x from (0, 0) to (length, 0), heading 0, n poses (times ignored)."""
    x = np.linspace(0.0, length, n)
    return Trajectory(x, np.zeros(n), np.zeros(n), np.arange(n, dtype=float))


def car(t, x, y, theta, length: float = 4.5, width: float = 1.8) -> MovingObstacle:
    return MovingObstacle(length, width, np.asarray(t, float), np.asarray(x, float), np.asarray(y, float),
                          np.asarray(theta, float))


def crossing_car(x_cross: float, t_cross: float, speed: float = 8.0) -> MovingObstacle:
    """A car driving +y across the road at x = x_cross, its centre on y = 0 at t_cross (s)."""
    t = np.linspace(0.0, 40.0, 81)
    y = speed * (t - t_cross)
    return car(t, np.full(t.size, x_cross), y, np.full(t.size, 0.5 * math.pi))


def lane_car(x0: float, speed: float) -> MovingObstacle:
    """A car in the ego's lane (y = 0) heading +x from x0 at a constant speed (m/s; 0 = stalled)."""
    t = np.linspace(0.0, 60.0, 121)
    return car(t, x0 + speed * t, np.zeros(t.size), np.zeros(t.size))


def road(movers=(), start_v: float | None = None, time_window=None, single_lane: bool = False,
         length: float = ROAD_LENGTH) -> Scenario:
    """A straight road from (0, 0) to (length, 0), no static obstacles; optionally one lane's
    drivable area (3.5 m wide, around y = 0)."""
    drivable = None
    if single_lane:
        drivable = (np.array([[-10.0, -0.5 * LANE], [length + 10.0, -0.5 * LANE],
                              [length + 10.0, 0.5 * LANE], [-10.0, 0.5 * LANE]]),)
    return Scenario(
        name="straight_road",
        bounds=(-10.0, -30.0, length + 10.0, 30.0),
        static_obstacles=(),
        drivable=drivable,
        ego=EGO,
        start=StartGoalPose(0.0, 0.0, 0.0, v=start_v),
        goal=StartGoalPose(length, 0.0, 0.0),
        moving_obstacles=tuple(movers),
        goal_region=GoalRegion(time=time_window),
    )


def desired_speed_timing(path: Trajectory) -> Trajectory:
    return path.with_times_at_speed(V_MAX)


def segment_speeds(traj: Trajectory) -> np.ndarray:
    """(N-1,) average speeds ds/dt of the segments, m/s."""
    return np.diff(traj.arclength) / np.diff(traj.t)


def assert_valid_profile(path: Trajectory, traj: Trajectory, accel: float, v_max: float = V_MAX) -> None:
    """The poses unchanged, times from 0 strictly increasing, speed <= v_max and the acceleration bound.

    Acceleration: the module's profile s(t) is piecewise constant-acceleration with a continuous speed
    v(t), 0 <= v <= v_max and |dv/dt| <= accel, and the station times are first passages, so segment
    i's average speed is exactly vbar_i = mean of v over I_i = [t_i, t_{i+1}]. For consecutive
    intervals, vbar_{i+1} - vbar_i = mean over (tau1 in I_i, tau2 in I_{i+1}) of v(tau2) - v(tau1),
    and |v(tau2) - v(tau1)| <= accel (tau2 - tau1) with tau2 >= tau1, so
    |vbar_{i+1} - vbar_i| <= accel (mid_{i+1} - mid_i) = accel (t_{i+2} - t_i) / 2.
    That bound is exact (no discretisation slack); only float rounding is allowed for.
    """
    assert np.array_equal(traj.x, path.x)
    assert np.array_equal(traj.y, path.y)
    assert np.array_equal(traj.theta, path.theta)
    assert traj.t[0] == 0.0
    assert np.all(np.diff(traj.t) > 0.0)
    v = segment_speeds(traj)
    assert np.all(v <= v_max * (1.0 + REL)), float(v.max())
    dv = np.abs(np.diff(v))
    bound = accel * 0.5 * (traj.t[2:] - traj.t[:-2])
    assert np.all(dv <= bound * (1.0 + REL) + 1e-9), float(np.max(dv - bound))


# ----------------------------------------------------------------------------- 1. a crossing car
def test_crossing_car_is_avoided_without_changing_the_path():
    path = road_path()
    # the car's centre is on the road when the ego's centre gets there at the desired speed
    sc = road([crossing_car(x_cross=30.0, t_cross=30.0 / V_MAX)])
    naive = desired_speed_timing(path)
    assert not check_trajectory(sc, naive).collision_free

    traj, info = avoiding_profile(sc, path)
    report = check_trajectory(sc, traj)
    assert report.collision_free, report.first_collision
    assert info["collision_free"] is True and info["margin_free"] is True
    assert info["collision_s"] == 0.0
    assert info["in_window"] is None
    assert info["delay_s"] > 0.0  # it cannot go faster than the desired speed: it must let it pass
    assert math.isclose(info["arrival_s"], traj.t[-1])
    assert math.isclose(info["delay_s"], traj.t[-1] - naive.t[-1], abs_tol=1e-9)
    assert_valid_profile(path, traj, ACCEL)


def test_accel_option_bounds_the_profile():
    """A gentler bound (planning.initial_path's INITIAL_ACCEL) is honoured as well, and the check of
    it is sharp: the profile at the default 3 m/s^2 breaks a 0.5 m/s^2 bound."""
    path = road_path()
    sc = road([crossing_car(x_cross=30.0, t_cross=30.0 / V_MAX)])
    traj, info = avoiding_profile(sc, path, accel=INITIAL_ACCEL)
    assert info["collision_free"] and check_trajectory(sc, traj).collision_free
    assert_valid_profile(path, traj, INITIAL_ACCEL)
    fast, _ = avoiding_profile(sc, path)
    with pytest.raises(AssertionError):
        assert_valid_profile(path, fast, 0.5)


# ----------------------------------------------------------------------------- 2. the start speed
@pytest.mark.parametrize("v0", [0.0, 2.0, 2.0 * V_MAX])
def test_starts_at_the_recorded_speed(v0):
    """With start.v the first segment's average speed is within accel t_1 / 2 of v0 (v(0) = v0 and
    |dv/dt| <= accel; a start faster than the desired speed is clipped to it)."""
    path = road_path(n=121)  # 0.5 m segments: a free start would show in the first one
    sc = road(start_v=v0)
    traj, info = avoiding_profile(sc, path)
    assert info["collision_free"]
    assert_valid_profile(path, traj, ACCEL)
    v_start = min(v0, V_MAX)
    t1 = traj.t[1]
    v1 = segment_speeds(traj)[0]
    assert abs(v1 - v_start) <= ACCEL * t1 / 2.0 * (1.0 + REL) + 1e-9, (v1, v_start, t1)
    # no obstacles: it should speed up to the desired speed at the bound (the desired-speed
    # profile from v0, time_profile's), and so arrive within a lattice step of it
    assert abs(info["delay_s"]) <= info["dt"] + 1e-9


def test_start_speed_below_desired_speed_makes_it_slower_than_a_free_start():
    path = road_path(n=121)
    free, _ = avoiding_profile(road(), path)
    slow, _ = avoiding_profile(road(start_v=1.0), path)
    assert segment_speeds(free)[0] > 5.0  # a free start cruises from t = 0
    assert segment_speeds(slow)[0] < 2.0
    assert slow.t[-1] > free.t[-1]


# ----------------------------------------------------------------------------- 3. a goal time window
@pytest.mark.parametrize("window", [(9.0, 12.0), (8.0, 8.0), (7.0, 7.5)])
def test_arrives_inside_a_reachable_goal_window(window):
    """The desired-speed arrival (5.4 s) is before each window: the profile must slow down, also
    past a crossing car, and a zero-width window is met exactly (the continuous last step)."""
    path = road_path()
    sc = road([crossing_car(x_cross=30.0, t_cross=30.0 / V_MAX)], time_window=window)
    assert desired_speed_timing(path).t[-1] < window[0]
    traj, info = avoiding_profile(sc, path)
    lo, hi = window
    assert info["in_window"] is True
    assert lo - 1e-6 <= traj.t[-1] <= hi + 1e-6, traj.t[-1]
    assert check_trajectory(sc, traj).collision_free
    assert info["collision_free"]
    assert_valid_profile(path, traj, ACCEL)
    if lo == hi:
        assert abs(traj.t[-1] - lo) <= 1e-6


def test_unreachable_goal_window_is_reported():
    """A window before the earliest possible arrival: in_window False, arrival as early as it can
    be (no obstacle: the desired-speed arrival) and the message says so."""
    path = road_path()
    sc = road(time_window=(2.0, 3.0))
    traj, info = avoiding_profile(sc, path)
    assert info["in_window"] is False
    assert traj.t[-1] > 3.0
    assert abs(traj.t[-1] - desired_speed_timing(path).t[-1]) <= 1e-6
    assert "outside the goal window" in info["message"]


# ----------------------------------------------------------------------------- 4. follow a slower car
def test_follows_a_slower_car_in_a_single_lane():
    path = road_path()
    lead = lane_car(x0=15.0, speed=4.0)
    sc = road([lead], single_lane=True)
    naive = desired_speed_timing(path)
    assert not check_trajectory(sc, naive).collision_free
    traj, info = avoiding_profile(sc, path)
    report = check_trajectory(sc, traj)
    assert report.collision_free, report.first_collision
    assert info["collision_free"] and info["margin_free"] and info["collision_s"] == 0.0
    assert info["delay_s"] > 0.0
    # the car only clears the goal when its rear passes the ego's front at x = 60: the ego cannot
    # get there before (60 + 2.45 + 2.25 - 15) / 4 s
    assert traj.t[-1] >= (ROAD_LENGTH + 0.5 * EGO.length + 0.5 * lead.length - 15.0) / 4.0
    assert report.min_clearance_moving > 0.0
    assert_valid_profile(path, traj, ACCEL)


# ----------------------------------------------------------------------------- 5. unavoidable
def test_stalled_car_on_the_path_cannot_be_avoided_by_timing():
    path = road_path()
    sc = road([lane_car(x0=30.0, speed=0.0)], single_lane=True)
    traj, info = avoiding_profile(sc, path)
    assert info["collision_free"] is False
    assert not check_trajectory(sc, traj).collision_free
    assert info["collision_s"] > 0.0
    assert info["first_collision"] is not None and info["first_collision"]["what"].startswith("moving")
    assert "path itself must change" in info["message"]
    # still a valid profile along the path (the NLP starts from it)
    assert_valid_profile(path, traj, ACCEL)


# ----------------------------------------------------------------------------- 6. bad input
def test_path_must_be_a_trajectory():
    sc = road()
    with pytest.raises(TypeError, match="path"):
        avoiding_profile(sc, road_path().poses)


def test_scenario_must_be_a_scenario():
    with pytest.raises(TypeError, match="scenario"):
        avoiding_profile({"name": "road"}, road_path())


def test_repeated_pose_is_rejected():
    p = road_path(n=11)
    x = np.insert(p.x, 5, p.x[5])
    n = x.size
    path = Trajectory(x, np.zeros(n), np.zeros(n), np.arange(n, dtype=float))
    with pytest.raises(ValueError, match="path"):
        avoiding_profile(road(), path)


def test_unknown_option_is_rejected():
    with pytest.raises(TypeError, match="acel"):
        avoiding_profile(road(), road_path(), acel=2.0)
    with pytest.raises(TypeError, match="config"):
        avoiding_profile(road(), road_path(), config={"accel": 2.0})


@pytest.mark.parametrize("bad", [-1.0, 0.0, math.nan])
def test_accel_must_be_positive(bad):
    with pytest.raises(ValueError, match="accel"):
        avoiding_profile(road(), road_path(), accel=bad)
    with pytest.raises(ValueError, match="accel"):
        SpeedProfileConfig(accel=bad)


def test_config_rejects_bad_fields():
    with pytest.raises(TypeError):
        SpeedProfileConfig(acel=1.0)
    with pytest.raises(ValueError, match="levels"):
        SpeedProfileConfig(levels=0)
    with pytest.raises(ValueError, match="margin"):
        SpeedProfileConfig(margin=-0.1)


# ----------------------------------------------------------------------------- 7. planning.initial_path
def test_initial_path_on_crossing_avoids_the_moving_cars():
    make = builtin_scenarios()["crossing"]
    sc = make() if callable(make) else make
    assert sc.moving_obstacles
    avoiding = initial_path(sc, 60)
    plain = initial_path(sc, 60, avoid_moving=False)
    assert np.array_equal(avoiding.poses[:, :3], plain.poses[:, :3])
    report = check_trajectory(sc, avoiding)
    assert report.collision_free, report.first_collision
    # the desired-speed timing of the same path hits a car there: the avoidance did something
    assert not check_trajectory(sc, plain).collision_free
    assert_valid_profile(plain, avoiding, INITIAL_ACCEL)
