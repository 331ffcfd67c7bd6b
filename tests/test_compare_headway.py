"""compare.replan's time headway: the grown prediction (behind, and ahead of a car that may speed up),
its caps, the measure, the CLI flags, a drive."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_methods import small_crossing

from compare.replan import (
    HEADWAY_CLEAR_M,
    STANDSTILL_M,
    Deviation,
    LoopSettings,
    grown_for_headway,
    make_truth,
    predicted_off_schedule,
    recent_speed,
    room_behind,
    speed_up_margin,
    time_headways,
    true_scenario,
)
from compare.replan import main as replan_main
from dnfomp_nlp.geometry import check_trajectory, collision_mask
from dnfomp_nlp.scenario import MovingObstacle
from dnfomp_nlp.scenarios import timed_obstacle
from dnfomp_nlp.trajectory import Trajectory


def east_car(speed: float = 8.0, heading: float = 0.0) -> MovingObstacle:
    """A 4.9 x 1.9 m car along a straight line at ``heading`` at ``speed`` m/s, 50 m along it at t = 0."""
    d = np.array([math.cos(heading), math.sin(heading)])
    return timed_obstacle(np.array([[0.0, 0.0], 300.0 * d]), speed=speed, s_ref=50.0, t_ref=0.0)


def ends(obs: MovingObstacle, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The midpoints (m) of the front and the rear edge of ``obs`` at ``t``."""
    x, y, th = obs.pose_at([t])[0]
    d = 0.5 * obs.length * np.array([math.cos(th), math.sin(th)])
    return np.array([x, y]) + d, np.array([x, y]) - d


def grown_by(obs: MovingObstacle, g: float) -> MovingObstacle:
    """``obs`` lengthened by ``g`` m at its rear (by hand, for the cap's tightness)."""
    c, s = np.cos(obs.theta), np.sin(obs.theta)
    x, y = obs.x - 0.5 * g * c, obs.y - 0.5 * g * s
    return MovingObstacle(obs.length + g, obs.width, obs.t, x, y, obs.theta)


# ---------------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("heading", [0.0, 2.3])
def test_a_car_at_speed_v_gets_v_times_h_plus_the_standstill_gap_behind_it_and_keeps_its_front(heading):
    car = east_car(8.0, heading)
    grown = grown_for_headway(car, 3.0, headway_s=1.5)
    assert grown.length == pytest.approx(car.length + 1.5 * 8.0 + STANDSTILL_M)
    assert grown.width == car.width and grown.existence == car.existence
    for t in (0.0, 3.0, 7.7):
        front, rear = ends(car, t)
        g_front, g_rear = ends(grown, t)
        np.testing.assert_allclose(g_front, front, atol=1e-9)  # the front stays where it was
        back = np.array([math.cos(heading), math.sin(heading)]) * (1.5 * 8.0 + STANDSTILL_M)
        np.testing.assert_allclose(g_rear, rear - back, atol=1e-9)  # the rear moves back along its heading
    assert grown_for_headway(car, 3.0, headway_s=0.0) is car  # 0: off, the car itself


def test_the_speed_is_the_fastest_of_the_last_headway_so_a_braking_car_keeps_its_gap_for_a_while():
    # 10 m/s until t = 4 s, then 2 m/s (the samples' segments have one speed each)
    t = np.array([0.0, 2.0, 4.0, 6.0, 8.0])
    x = np.array([0.0, 20.0, 40.0, 44.0, 48.0])
    car = MovingObstacle(4.9, 1.9, t, x, np.zeros(5), np.zeros(5))
    assert recent_speed(car, 3.0, 1.0) == pytest.approx(10.0)
    assert recent_speed(car, 4.5, 1.0) == pytest.approx(10.0)  # braked 0.5 s ago: still its old speed
    assert recent_speed(car, 5.5, 1.0) == pytest.approx(2.0)
    assert recent_speed(car, 20.0, 1.0) == 0.0  # it stands after its last sample
    standing = MovingObstacle(4.9, 1.9, np.array([0.0, 60.0]), np.full(2, 5.0), np.zeros(2), np.zeros(2))
    assert grown_for_headway(standing, 1.0, 1.0).length == pytest.approx(4.9 + STANDSTILL_M)


def test_the_growth_is_capped_so_that_an_ego_already_inside_the_gap_stays_clear_of_the_grown_car():
    road = small_crossing()  # a straight road, y in [0, 14]
    car = timed_obstacle(np.array([[0.0, 7.0], [300.0, 7.0]]), speed=8.0, s_ref=50.0, t_ref=0.0)
    t = 2.0
    _, rear = ends(car, t)
    ego_l, ego_w = road.ego.length, road.ego.width
    gap = 5.0  # the ego's front 5 m behind the car's rear, the 1 s gap would need 10 m
    ego = (rear[0] - gap - 0.5 * ego_l, 7.3, 0.0, ego_l, ego_w)
    assert room_behind(car, t, ego) == pytest.approx(gap)
    grown = grown_for_headway(car, t, 1.0, ego=ego)
    assert grown.length - car.length == pytest.approx(gap - HEADWAY_CLEAR_M)
    poses = np.array([[ego[0], ego[1], ego[2], t]])
    assert not collision_mask(road.with_moving_obstacles([grown]), poses)[0]  # the replan starts outside
    # the uncapped car would have covered the ego
    assert collision_mask(road.with_moving_obstacles([grown_for_headway(car, t, 1.0)]), poses)[0]
    # an ego in the next lane, beside or ahead of the car is not behind it: no cap
    for other in ((rear[0] - 3.0, 10.5, 0.0), (rear[0] + 2.0, 9.5, 0.0), (rear[0] + 12.0, 7.0, 0.0)):
        assert room_behind(car, t, (*other, ego_l, ego_w)) == math.inf
        assert grown_for_headway(car, t, 1.0, ego=(*other, ego_l, ego_w)).length == pytest.approx(
            car.length + 8.0 + STANDSTILL_M)
    # an ego turned across the car's lane behind it: the cap is tight (exact geometry) for its corner
    for turned in ((rear[0] - 6.0, 7.0, 0.6, ego_l, ego_w), (rear[0] - 4.0, 5.2, -1.2, ego_l, ego_w)):
        room = room_behind(car, t, turned)
        assert 0.0 < room < 6.0
        pose = np.array([[*turned[:3], t]])
        assert not collision_mask(road.with_moving_obstacles([grown_by(car, room - 0.02)]), pose)[0]
        assert collision_mask(road.with_moving_obstacles([grown_by(car, room + 0.02)]), pose)[0]
    # touching the car's rear: no growth at all
    touching = (rear[0] - 0.5 * ego_l + 0.1, 7.0, 0.0, ego_l, ego_w)
    assert grown_for_headway(car, t, 1.0, ego=touching) is car


# ------------------------------------------------------------------------------ speeding up again
def slowed_car():
    """small_crossing's car (6 m/s north) braking at 6 m/s^2 at 2 s to 1.5 m/s, holding that 3 s, then
    back to 6 m/s at 2 m/s^2; its truth on [0, 30] s."""
    dev = Deviation("brake", 0, 0.0, brake_time=2.0, low_speed=1.5, hold=3.0)
    return make_truth(small_crossing(), dev, t_end=30.0)[0]


def test_a_car_holding_a_low_speed_may_speed_up_again_so_its_prediction_reaches_half_a_t_squared_ahead():
    car = slowed_car()
    assert not predicted_off_schedule(car, 1.0, "route-ca")  # on its schedule: predicted by it
    assert speed_up_margin(car, 1.0, "route-ca", 1.0, 3.0) == 0.0
    # holding 1.5 m/s (observed acceleration 0): at 3 m/s^2 it gets 0.5 * 3 * W^2 farther in W s, while
    # that stays below its announced 6 m/s (1.5 s at 3 m/s^2)
    for rule in ("route-ca", "route-cv"):
        assert predicted_off_schedule(car, 4.0, rule)
        assert speed_up_margin(car, 4.0, rule, 1.0, 3.0) == pytest.approx(1.5, abs=1e-6)
    assert speed_up_margin(car, 4.0, "route-ca", 0.5, 3.0) == pytest.approx(0.375, abs=1e-6)
    # W = 2 s: 1.5 s at 3 m/s^2 to 6 m/s (5.625 m), then 0.5 s at 6 m/s, against 3 m at 1.5 m/s
    assert speed_up_margin(car, 4.0, "route-ca", 2.0, 3.0) == pytest.approx(5.625 + 3.0 - 3.0, abs=1e-6)
    # braking hard (6 m/s^2 observed at 4.8 m/s): 6.0 m (1.2 m/s to go: 0.4 s, then 0.6 s at 6 m/s)
    # against 1.8 m braking, the speed held at 0 (4.8 m/s stops in 0.8 s)
    v, a = car.observe(2.2)[1], car.observed_accel(2.2)
    assert (v, a) == (pytest.approx(4.8), pytest.approx(-6.0))
    assert speed_up_margin(car, 2.2, "route-ca", 1.0, 3.0) == pytest.approx(
        (4.8 * 0.4 + 1.5 * 0.4**2 + 6.0 * 0.6) - 4.8**2 / 12.0, abs=1e-6)
    # speeding up at 2 m/s^2 already: only what 3 m/s^2 adds; with the constant-speed rule, all of it
    assert 0.0 < speed_up_margin(car, 6.5, "route-ca", 1.0, 3.0) < 0.51
    assert speed_up_margin(car, 6.5, "route-cv", 1.0, 3.0) > 1.4
    # off: no acceleration, no window, or a rule that never leaves the schedule
    assert speed_up_margin(car, 4.0, "route-ca", 1.0, 0.0) == 0.0
    assert speed_up_margin(car, 4.0, "route-ca", 0.0, 3.0) == 0.0
    assert speed_up_margin(car, 4.0, "announced", 1.0, 3.0) == 0.0
    for bad in ({"window_s": -1.0}, {"window_s": math.nan}, {"accel": -3.0}, {"accel": math.inf}):
        args = {"window_s": 1.0, "accel": 3.0, **bad}
        with pytest.raises(ValueError, match=next(iter(bad))):
            speed_up_margin(car, 4.0, "route-ca", **args)


@pytest.mark.parametrize("heading", [0.0, 2.3])
def test_ahead_m_moves_the_front_forward_and_the_rear_back_by_their_own_growths(heading):
    car = east_car(8.0, heading)
    grown = grown_for_headway(car, 3.0, headway_s=1.0, ahead_m=1.5)
    back_m = 1.0 * 8.0 + STANDSTILL_M
    assert grown.length == pytest.approx(car.length + back_m + 1.5)
    u = np.array([math.cos(heading), math.sin(heading)])
    for t in (0.0, 3.0, 7.7):
        (front, rear), (g_front, g_rear) = ends(car, t), ends(grown, t)
        np.testing.assert_allclose(g_front, front + 1.5 * u, atol=1e-9)
        np.testing.assert_allclose(g_rear, rear - back_m * u, atol=1e-9)
    assert grown_for_headway(car, 3.0, headway_s=0.0, ahead_m=1.5) is car  # only with the headway on
    # within the pair field's range after the growth behind
    long = grown_for_headway(car, 3.0, headway_s=1.0, ahead_m=50.0, max_length=20.0)
    assert long.length == pytest.approx(20.0)
    with pytest.raises(ValueError, match="ahead_m"):
        grown_for_headway(car, 3.0, headway_s=1.0, ahead_m=-1.0)


def test_the_growth_ahead_is_capped_so_that_an_ego_just_in_front_stays_clear():
    road = small_crossing()
    car = timed_obstacle(np.array([[0.0, 7.0], [300.0, 7.0]]), speed=8.0, s_ref=50.0, t_ref=0.0)
    t = 2.0
    front, _ = ends(car, t)
    ego_l, ego_w = road.ego.length, road.ego.width
    ego = (front[0] + 1.0 + 0.5 * ego_l, 7.2, 0.0, ego_l, ego_w)  # its rear 1 m in front of the car
    grown = grown_for_headway(car, t, 1.0, ego=ego, ahead_m=3.0)
    g_front, _ = ends(grown, t)
    assert g_front[0] - front[0] == pytest.approx(1.0 - HEADWAY_CLEAR_M)
    poses = np.array([[ego[0], ego[1], ego[2], t]])
    assert not collision_mask(road.with_moving_obstacles([grown]), poses)[0]
    assert collision_mask(road.with_moving_obstacles([grown_for_headway(car, t, 1.0, ahead_m=3.0)]), poses)[0]
    # the cap behind is unchanged by it
    assert grown.length - car.length == pytest.approx(8.0 + STANDSTILL_M + 1.0 - HEADWAY_CLEAR_M)


def test_bad_headway_values_raise_naming_the_argument():
    with pytest.raises(ValueError, match="headway_s"):
        grown_for_headway(east_car(), 0.0, -1.0)
    with pytest.raises(ValueError, match="headway_s"):
        LoopSettings(headway_s=math.nan)
    with pytest.raises(ValueError, match="speed_up_accel"):
        LoopSettings(speed_up_accel=-2.0)


def test_the_time_headway_is_the_gap_from_the_front_to_the_rear_of_the_car_ahead_over_the_speed():
    scenario = small_crossing()
    car = timed_obstacle(np.array([[0.0, 3.5], [300.0, 3.5]]), speed=8.0, s_ref=40.0, t_ref=0.0)
    t = np.linspace(0.0, 5.0, 11)
    # 12 m from the ego's front to the car's rear at the car's speed: 1.5 s; then an ego in the other
    # lane and one going the other way follow nobody
    ego_x = 40.0 + 8.0 * t - 4.9 - 12.0
    same = Trajectory(ego_x, np.full(t.size, 3.5), np.zeros(t.size), t)
    world = scenario.with_moving_obstacles([car])
    np.testing.assert_allclose(time_headways(world, same), 1.5)
    beside = Trajectory(ego_x, np.full(t.size, 10.5), np.zeros(t.size), t)
    assert np.all(np.isnan(time_headways(world, beside)))
    back = Trajectory(ego_x[::-1], np.full(t.size, 3.5), np.full(t.size, math.pi), t)
    assert np.all(np.isnan(time_headways(world, back)))


# ---------------------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("flag,value", [("--headway", "-0.5"), ("--headway", "nan"), ("--headway", "11"),
                                        ("--speed-up-accel", "-1"), ("--speed-up-accel", "inf")])
def test_a_bad_headway_flag_is_one_line_and_exit_2(flag, value, capsys):
    with pytest.raises(SystemExit) as info:
        replan_main(["--scenario", "crossing", f"{flag}={value}"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and flag in err


# ---------------------------------------------------------------------------------------- the loop
def follow_case():
    """The small crossing's road with, instead of the crossing car, a car 15 m ahead of the ego's front
    in its lane at 6 m/s (the ego's desired speed is 11.1 m/s): the ego has to follow it to the goal."""
    scenario = small_crossing()
    lead = timed_obstacle(np.array([[0.0, 3.5], [200.0, 3.5]]), speed=6.0, s_ref=10.0 + 4.9 + 15.0,
                          t_ref=0.0, t_end=40.0)
    return scenario.with_moving_obstacles([lead])


def drive(scenario, headway_s):
    from compare.replan import Replanner, closed_loop
    from compare.vehicle import KinematicCar
    from dnfomp_nlp.planner import Planner

    planner = Planner(scenario, "ipopt", seed=0, n_poses=30)
    first = planner.plan().trajectory
    truths = make_truth(scenario, Deviation("none"), t_end=60.0)
    rp = Replanner(planner, scenario, lambda sc: Planner(sc, "ipopt", seed=0, n_poses=30), 3)
    settings = LoopSettings(rate_hz=5.0, headway_s=headway_s)
    result = closed_loop(scenario, first, truths, KinematicCar(), settings, rp)
    driven = result.log.trajectory(0.05)
    truth = true_scenario(scenario, truths)
    return result, driven, truth


def test_the_closed_loop_keeps_the_time_headway_behind_a_slower_car():
    """With a 1 s headway the ego follows the slower car at no less than 1 s + the standstill gap over
    the car's speed (2 m / 6 m/s), less 0.15 s for the tracking; without one (0) it closes in to well
    under 1 s. The checks are against the true car, the gap measured on the driven states."""
    scenario = follow_case()
    result, driven, truth = drive(scenario, 1.0)
    assert result.reached_goal and check_trajectory(truth, driven).collision_free
    gaps = time_headways(truth, driven)
    following = np.isfinite(gaps)
    assert following.sum() * 0.05 > 5.0  # it follows the car for most of the drive
    assert np.min(gaps[following]) >= 1.0 + STANDSTILL_M / 6.0 - 0.15
    grown = [r["headway_growth"] for r in result.replans if r["prediction_updated"]]
    assert grown and max(grown) == pytest.approx(6.0 + STANDSTILL_M)
    result0, driven0, _ = drive(scenario, 0.0)
    gaps0 = time_headways(truth, driven0)
    assert result0.reached_goal and np.nanmin(gaps0) < 0.7
    assert all(r["headway_growth"] == 0.0 for r in result0.replans)
