"""compare.replan and compare.vehicle: the deviating car, the prediction, the stepwise car, the loop."""

from __future__ import annotations

import json
import math

import matplotlib.image as mpimg
import numpy as np
import pytest
from test_methods import small_crossing

from compare.replan import (
    Deviation,
    Route,
    make_truth,
    predict_obstacle,
    prediction_shift,
    true_progress,
)
from compare.replan import main as replan_main
from compare.sim import simulate
from compare.vehicle import KinematicCar, drive_plan_stepwise, following_errors
from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.scenario import save_scenario
from dnfomp_nlp.scenarios import timed_obstacle
from dnfomp_nlp.trajectory import Trajectory


def corner_car():
    """A car driving east 50 m then north 50 m at 6 m/s, 2 m along at t = 0, at the corner at t = 8 s."""
    return timed_obstacle(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]), speed=6.0, s_ref=50.0, t_ref=8.0)


# ---------------------------------------------------------------------------------------- the world
def test_route_reproduces_the_announced_schedule_and_extrapolates_back():
    car = corner_car()
    route = Route.of(car)
    t = np.linspace(0.0, 15.0, 61)
    np.testing.assert_allclose(route.point(route.scheduled(t))[:, :2], car.pose_at(t)[:, :2], atol=1e-9)
    np.testing.assert_allclose(route.scheduled_speed(t), 6.0)
    assert route.scheduled_speed([20.0])[0] == 0.0  # the schedule holds the route's end
    # before the schedule's first sample it drove on at its first speed (a late car was there)
    assert route.scheduled([-1.0])[0] == pytest.approx(route.scheduled([0.0])[0] - 6.0)


def test_a_late_car_is_its_schedule_one_second_later():
    ann = corner_car()
    scenario = small_crossing().with_moving_obstacles([ann])
    (truth,) = make_truth(scenario, Deviation("late", 0, 5.0, delay=1.0), t_end=20.0)
    t = np.linspace(1.0, 18.0, 35)
    np.testing.assert_allclose(truth.obstacle.pose_at(t)[:, :2], ann.pose_at(t - 1.0)[:, :2], atol=1e-6)
    # at t = 0 it is where its schedule had it 1 s before its first sample: 6 m further back
    back = truth.obstacle.pose_at([0.0])[0] - ann.pose_at([0.0])[0]
    heading = ann.pose_at([0.0])[0, 2]
    np.testing.assert_allclose(back[:2], -6.0 * np.array([math.cos(heading), math.sin(heading)]), atol=1e-6)


def test_a_braking_car_stops_holds_and_comes_back_to_its_speed():
    route = Route.of(corner_car())
    dev = Deviation("brake", 0, 10.0, brake_time=5.0, decel=6.0, low_speed=0.0, hold=2.0, resume_accel=2.0)
    t, s, v = true_progress(route, dev, t_end=20.0)
    before = t < 5.0
    np.testing.assert_allclose(s[before], route.scheduled(t[before]))
    assert v[np.searchsorted(t, 5.5)] == pytest.approx(3.0, abs=0.02)  # 6 m/s - 6 m/s^2 * 0.5 s
    stopped = (t > 6.05) & (t < 7.95)
    assert np.all(v[stopped] == 0.0)
    assert np.ptp(s[stopped]) == 0.0
    assert s[np.searchsorted(t, 6.0)] == pytest.approx(route.scheduled([5.0])[0] + 3.0, abs=0.05)
    assert v[np.searchsorted(t, 9.5)] == pytest.approx(3.0, abs=0.05)  # 2 m/s^2 for 1.5 s after 8 s
    assert v[np.searchsorted(t, 15.0)] == pytest.approx(6.0)


def test_the_car_brakes_before_the_point_where_its_route_crosses_the_ego_path():
    from compare.replan import conflict_time, make_deviation

    # the ego drives east along y = 0 for 10 s; the car drives north along x = 50, at y = 0 at t = 7 s
    t = np.linspace(0.0, 10.0, 41)
    plan = Trajectory(10.0 * t, np.zeros_like(t), np.zeros_like(t), t)
    car = timed_obstacle(np.array([[50.0, -60.0], [50.0, 60.0]]), speed=6.0, s_ref=60.0, t_ref=7.0)
    assert conflict_time(plan, car) == pytest.approx(7.0, abs=0.1)
    scenario = small_crossing().with_moving_obstacles([car])
    for seed in range(4):
        dev = make_deviation("brake", scenario, plan, seed)
        assert dev.t_conflict == pytest.approx(conflict_time(plan, car))
        assert 0.5 - 1e-9 <= dev.t_conflict - dev.brake_time <= 3.0
        assert (dev.low_speed == 0.0) == (seed % 2 == 0) and dev.low_speed <= 3.0
        assert 2.0 <= dev.hold <= 4.0
    assert make_deviation("late", scenario, plan, 0).delay == 1.0


def test_the_prediction_is_the_schedule_until_the_car_leaves_it():
    ann = corner_car()
    scenario = small_crossing().with_moving_obstacles([ann])
    (on,) = make_truth(scenario, Deviation("none"), t_end=30.0)
    assert predict_obstacle(on, 4.0, "route-cv", 20.0) is ann
    (late,) = make_truth(scenario, Deviation("late", 0, 10.0, delay=1.0), t_end=30.0)
    pred = predict_obstacle(late, 4.0, "route-cv", 20.0)
    assert pred is not ann
    # a late car at constant speed: constant speed along its route from where it is seen is exact,
    # around the corner too
    t = np.linspace(4.0, 16.0, 49)
    np.testing.assert_allclose(pred.pose_at(t)[:, :2], late.obstacle.pose_at(t)[:, :2], atol=1e-6)
    # the past is the observed track
    np.testing.assert_allclose(pred.pose_at([2.0])[0, :2], late.obstacle.pose_at([2.0])[0, :2], atol=1e-6)
    assert predict_obstacle(late, 4.0, "announced", 20.0) is ann
    # at constant speed the acceleration rule is the constant-speed rule
    np.testing.assert_allclose(predict_obstacle(late, 4.0, "route-cv", 20.0).pose_at(t)[:, :2],
                               pred.pose_at(t)[:, :2], atol=1e-6)


def test_the_acceleration_rule_predicts_where_a_braking_car_stops_and_that_it_gets_back_to_speed():
    ann = corner_car()
    scenario = small_crossing().with_moving_obstacles([ann])
    dev = Deviation("brake", 0, 8.0, brake_time=4.0, decel=6.0, low_speed=0.0, hold=2.0, resume_accel=2.0)
    (car,) = make_truth(scenario, dev, t_end=40.0)
    stop = car.obstacle.pose_at([6.0])[0, :2]  # it stopped at 5 s and stands until 7 s
    ca = predict_obstacle(car, 4.5, "route-ca", 20.0)  # half-way through the braking
    np.testing.assert_allclose(ca.pose_at([10.0])[0, :2], stop, atol=0.1)
    cv = predict_obstacle(car, 4.5, "route-cv", 20.0)
    assert np.hypot(*(cv.pose_at([10.0])[0, :2] - stop)) > 10.0  # constant speed drives on
    # speeding up again (2 m/s^2 from 7 s): predicted back to its announced 6 m/s, not beyond
    again = predict_obstacle(car, 8.0, "route-ca", 20.0)
    s8 = float(np.interp(8.0, car.t, car.s))
    far = Route.of(ann).point([s8 + 8.0 + 12.0])[0, :2]  # 2 -> 6 m/s in 2 s (8 m), then 2 s at 6 m/s
    np.testing.assert_allclose(again.pose_at([12.0])[0, :2], far, atol=0.3)


def test_prediction_shift_counts_only_where_the_new_prediction_comes_near_the_plan():
    ann = corner_car()
    moved = type(ann)(ann.length, ann.width, ann.t, ann.x, ann.y + 1.0, ann.theta)
    near = Trajectory.from_poses(np.stack([ann.x, ann.y, ann.theta, ann.t], axis=1))
    assert prediction_shift([ann], [ann], near, 0.0, 20.0, 15.0) == 0.0
    assert prediction_shift([ann], [moved], near, 0.0, 20.0, 15.0) == pytest.approx(1.0)
    far = Trajectory.from_poses(np.stack([ann.x, ann.y + 100.0, ann.theta, ann.t], axis=1))
    assert prediction_shift([ann], [moved], far, 0.0, 20.0, 15.0) == 0.0
    assert prediction_shift([ann], [], near, 0.0, 20.0, 15.0) == math.inf


# ---------------------------------------------------------------------------------------- the car
def _turn_plan() -> Trajectory:
    """60 m straight, a quarter circle of 20 m radius, 40 m straight, at 8 m/s (centre poses)."""
    s = np.arange(0.0, 60.0 + 31.4 + 40.0, 0.5)
    r, arc = 20.0, 0.5 * math.pi * 20.0
    x, y, th = np.empty_like(s), np.empty_like(s), np.empty_like(s)
    a = s <= 60.0
    x[a], y[a], th[a] = s[a], 0.0, 0.0
    b = (s > 60.0) & (s <= 60.0 + arc)
    phi = (s[b] - 60.0) / r
    x[b], y[b], th[b] = 60.0 + r * np.sin(phi), r * (1.0 - np.cos(phi)), phi
    c = s > 60.0 + arc
    x[c], y[c], th[c] = 60.0 + r, r + (s[c] - 60.0 - arc), 0.5 * math.pi
    return Trajectory(x, y, th, s / 8.0)


def test_the_stepwise_bicycle_drives_exactly_as_compare_sim():
    plan = _turn_plan()
    ref = simulate(plan)
    log = drive_plan_stepwise(plan, KinematicCar())
    n = min(len(log.t), ref.t.size)
    np.testing.assert_allclose(np.array(log.x[:n]), ref.x[:n], atol=1e-9)
    np.testing.assert_allclose(np.array(log.y[:n]), ref.y[:n], atol=1e-9)


def test_the_single_track_car_slips_in_the_turn_and_follows_the_plan():
    pytest.importorskip("vehiclemodels")
    from compare.vehicle import SingleTrackCar

    plan = _turn_plan()
    st = drive_plan_stepwise(plan, SingleTrackCar())
    kin = drive_plan_stepwise(plan, KinematicCar())
    err_st, err_kin = following_errors(st, plan), following_errors(kin, plan)
    # the tyres slip in the 20 m turn at 8 m/s (3.2 m/s^2): slip and a larger following error than
    # the bicycle's, but the car stays on its plan
    assert np.max(np.abs(st.slip)) > 0.005
    assert np.max(err_st) > np.max(err_kin)
    assert np.max(err_st) < 1.5
    assert abs(st.x[-1] - plan.x[-1]) < 1.0 and abs(st.y[-1] - plan.y[-1]) < 1.0


def test_the_single_track_car_stops_without_rolling_back():
    pytest.importorskip("vehiclemodels")
    from compare.vehicle import SingleTrackCar

    car = SingleTrackCar()
    car.reset(0.0, 0.0, 0.0, 2.0)
    for k in range(300):
        car.step(0.0, -8.0, 0.01, first=k == 0)
    assert car.v == 0.0 and 0.0 < car.pose[0] < 1.0


def test_the_single_track_car_brakes_at_its_limit_to_a_stop_with_the_wheels_turned():
    """Regression: the sub-steps were counted at the step's start speed; braking at 1 g the speed falls
    0.1 m/s within a 10 ms step and the tyre model's 1 / v stiffness blew the slip angle up to 1e6 rad
    just before the stop (and turned the car on the spot)."""
    pytest.importorskip("vehiclemodels")
    from compare.vehicle import SingleTrackCar, braking_limit

    for v0 in (3.0, 11.0):
        car = SingleTrackCar()
        car.reset(0.0, 0.0, 0.0, v0)
        headings = []
        for k in range(300):
            car.step(0.1, -braking_limit(car), 0.01, first=k == 0)
            assert abs(car.slip) < 0.2
            headings.append(car.pose[2])
        # it stops; the heading changes by about what the distance driven on 0.1 rad of steering turns
        stop = v0**2 / (2 * braking_limit(car))
        assert car.v == 0.0 and 0.0 < car.pose[0] < stop + 0.3 * v0
        assert abs(headings[-1]) < 1.5 * (stop + 0.3 * v0) * math.tan(0.1) / car.wheelbase
        assert np.ptp(headings[-50:]) == 0.0  # standing, it does not turn


def test_the_braking_limit_is_the_lower_of_the_drivers_cap_and_the_commonroad_model():
    from compare.sim import VehicleParams
    from compare.vehicle import braking_limit

    assert braking_limit(KinematicCar(VehicleParams(max_brake=7.0))) == 7.0
    pytest.importorskip("vehiclemodels")
    from compare.vehicle import SingleTrackCar

    assert braking_limit(SingleTrackCar()) == pytest.approx(9.81)  # 1 g < the BMW 320i's a_max 11.5
    assert braking_limit(SingleTrackCar(VehicleParams(max_brake=20.0))) == pytest.approx(11.5)


@pytest.mark.parametrize("model", ["kinematic", "st"])
def test_the_emergency_stop_ends_where_the_car_braking_at_its_limit_stops(model):
    """The stop the loop checks against the prediction is where the car gets with its brake command at
    its limit through its brake lag: at most 0.3 m beyond (road load, left out, helps), never short."""
    if model == "st":
        pytest.importorskip("vehiclemodels")
    from compare.replan import LoopSettings, emergency_decel, emergency_stop
    from compare.vehicle import make_car

    s = np.linspace(0.0, 200.0, 401)
    path = Trajectory(s, np.zeros_like(s), np.zeros_like(s), s / 11.0)
    for v0 in (4.0, 11.0):
        car = make_car(model)
        car.reset(0.0, 0.0, 0.0, v0)
        car.step(0.0, 0.0, 0.01, first=True)
        stop = emergency_stop(path, float(car.pose[0]), car, 0.0, LoopSettings())
        assert stop.speeds[-1] == pytest.approx(0.0, abs=1e-9)
        x0 = car.pose[0]
        for _ in range(600):
            car.step(0.0, -emergency_decel(car, LoopSettings()), 0.01)
        driven, planned = car.pose[0] - x0, stop.x[-1] - x0
        assert car.v == 0.0
        assert planned - 0.3 <= driven <= planned + 1e-6
        # a first-order lag tau costs v0 tau - a tau^2 / 2 against an instant brake (once t_stop >> tau)
        a, tau = emergency_decel(car, LoopSettings()), car.vehicle.accel_time_constant
        assert planned == pytest.approx(v0**2 / (2 * a) + v0 * tau - 0.5 * a * tau**2, abs=0.15)


# ---------------------------------------------------------------------------------------- the loop
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """The CLI on the small crossing (a scenario file): the car 1 s late, every variant (the paper's
    method with short runs), the kinematic car so that the test needs no extra."""
    folder = tmp_path_factory.mktemp("replan")
    path = save_scenario(small_crossing(), folder / "small_crossing.json")
    out = folder / "out"
    code = replan_main(["--scenario", str(path), "--seeds", "1", "--deviation", "late",
                        "--vehicle", "kinematic", "--n-poses", "30", "--set", "replan.solver.iterations=120",
                        "--set", "replan.replan.iterations=30", "--out", str(out)])
    return code, out


@pytest.mark.slow
def test_closed_loop_records_and_exact_verdicts(small_run):
    code, out = small_run
    assert code == 0
    doc = json.loads((out / "replan.json").read_text())
    assert [(r["variant"], r["deviation"], r["seed"]) for r in doc["records"]] == [
        ("closed_loop", "late", 0), ("open_loop", "late", 0), ("paper_replan", "late", 0)]
    (case,) = doc["cases"]
    assert case["deviation"]["kind"] == "late" and case["deviation"]["delay"] == 1.0
    scenario = small_crossing()
    obstacles = list(scenario.moving_obstacles)
    from dnfomp_nlp.scenario import MovingObstacle

    obstacles[case["deviation"]["obstacle"]] = MovingObstacle.from_dict(case["true_obstacles"][0])
    truth = scenario.with_moving_obstacles(obstacles)
    for r in doc["records"]:
        for key in ("collision_free", "first_collision", "min_clearance_moving", "reached_goal",
                    "driving_time", "n_replans", "n_solved", "replan_wall_median", "replan_wall_p95",
                    "driven"):
            assert key in r, key
        # the verdict is the exact geometry's, on the driven poses against the car's TRUE trajectory
        report = check_trajectory(truth, Trajectory.from_dict(r["driven"]))
        assert r["collision_free"] == report.collision_free
        assert r["min_clearance_moving"] == pytest.approx(report.min_clearance_moving)
    closed = doc["records"][0]
    # 10 Hz from t = 0 until the last plan ends within final_s of its goal
    assert closed["n_replans"] >= 10 * (closed["driving_time"] - 2.0)
    assert closed["n_replans"] <= 10 * closed["driving_time"] + 1
    times = [x["t"] for x in closed["replans"]]
    assert times[0] == 0.0 and np.allclose(np.diff(times), 0.1)
    assert all(x["wall_s"] > 0 for x in closed["replans"] if x["status"] != "error")
    assert closed["prediction_updates"] >= 1  # the car is seen late at once
    assert doc["records"][1]["n_replans"] == 0
    assert doc["records"][2]["n_replans"] >= 2  # the paper's replans every 2 s


@pytest.mark.slow
def test_closed_loop_writes_the_table_the_figure_and_the_journal(small_run):
    _, out = small_run
    text = (out / "replan.md").read_text()
    for variant in ("closed_loop", "open_loop", "paper_replan"):
        assert f"| small_crossing | late | {variant} |" in text
    image = mpimg.imread(out / "replan.png")
    assert image.shape[0] > 400 and image.shape[1] > 1000
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["variant"] == "closed_loop"
    # --replot redraws both from the records alone
    (out / "replan.png").unlink()
    (out / "replan.md").write_text("")
    assert replan_main(["--replot", str(out / "replan.json")]) == 0
    assert (out / "replan.md").read_text() == text and (out / "replan.png").stat().st_size > 0


@pytest.mark.parametrize("args, message", [
    (["--scenario", "nowhere"], "--scenario nowhere"),
    (["--scenario", "crossing", "--deviation", "swerve"], "--deviation"),
    (["--scenario", "crossing", "--seeds", "0,0"], "--seeds"),
    (["--scenario", "crossing", "--variants", "closed_loop,closed_loop"], "--variants"),
    (["--scenario", "crossing", "--rate", "0"], "rate_hz"),
    (["--scenario", "crossing", "--n-poses", "2"], "--n-poses"),
    (["--scenario", "crossing", "--set", "ipopt.no_such_option=1"], "no_such_option"),
    (["--scenario", "crossing", "--set", "adam.iterations=1"], "not among"),
    (["--scenario", "crossing", "--out", "/proc/not-writable"], "not writable"),
    (["--scenario", "crossing", "--restart-after", "-1"], "restart_after"),
    (["--replot", "/nonexistent/replan.json"], "not a compare.replan record"),
    ([], "--scenario is required"),
])
def test_bad_input_is_one_line_and_exit_2(args, message, capsys):
    with pytest.raises(SystemExit) as info:
        replan_main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err


@pytest.mark.slow
def test_latency_mode_switches_plans_only_after_the_planner_has_thought():
    """--latency: the car drives on with its plan for each replan's measured wall time, and the next
    replan starts when this one is done (at most at the replanning rate)."""
    from compare.replan import LoopSettings, Replanner, closed_loop, make_truth
    from compare.vehicle import KinematicCar
    from dnfomp_nlp.planner import Planner

    scenario = small_crossing()
    planner = Planner(scenario, "ipopt", seed=0, n_poses=30)
    first = planner.plan().trajectory
    truths = make_truth(scenario, Deviation("late", 0, 4.0, delay=1.0), t_end=40.0)
    rp = Replanner(planner, scenario, lambda sc: Planner(sc, "ipopt", seed=0, n_poses=30), 3)
    result = closed_loop(scenario, first, truths, KinematicCar(), LoopSettings(latency=True), rp)
    reps = result.replans
    assert len(reps) >= 5
    for a, b in zip(reps, reps[1:], strict=False):
        wait = math.ceil(a["wall_s"] / 0.01 - 1e-9) * 0.01 if a["wall_s"] is not None else 0.0
        assert b["t"] >= a["t"] + max(0.1, wait) - 1e-6
    switched = [t for t, _ in result.plans[1:]]
    accepted = [r for r in reps if r["decision"] in ("new", "new_unsolved", "brake")]
    assert len(switched) == len(accepted)
    for t, r in zip(switched, accepted, strict=True):
        assert t == pytest.approx(r["t"] + math.ceil(r["wall_s"] / 0.01 - 1e-9) * 0.01, abs=1e-6)
    # at each switch the car has driven on from where the plan starts, and the plan (on the scenario's
    # clock) is where the car is now
    log_t = np.asarray(result.log.t)
    moved = []
    for t, plan in result.plans[1:]:
        k = int(np.argmin(np.abs(log_t - t)))
        car = np.array([result.log.x[k], result.log.y[k]])
        moved.append(float(np.hypot(*(car - plan.poses[0, :2]))))
        assert np.hypot(*(car - plan.at(np.array([t]))[0, :2])) < 0.5
    assert max(moved) > 0.3


def test_a_cold_restart_plans_from_the_car_state_on_the_scenario_clock():
    from compare.replan import Replanner, rebased_scenario
    from dnfomp_nlp.planner import Planner

    scenario = small_crossing()
    planner = Planner(scenario, "ipopt", seed=0, n_poses=30)
    first = planner.plan().trajectory
    rp = Replanner(planner, scenario, lambda sc: Planner(sc, "ipopt", seed=0, n_poses=30), restart_after=2)
    t = 1.5
    x, y, th, _ = first.at(np.array([t]))[0]
    start = (float(x), float(y) + 0.3, float(th), 9.0)
    rebased = rebased_scenario(scenario, start[:3], start[3], t, scenario.moving_obstacles)
    car, moved = scenario.moving_obstacles[0], rebased.moving_obstacles[0]
    np.testing.assert_allclose(moved.pose_at([0.5]), car.pose_at([t + 0.5]))  # its clock starts at t
    assert (rebased.start.x, rebased.start.y, rebased.start.v) == (start[0], start[1], 9.0)
    rp.failures = 2  # two replans in a row were not solved: the next one is cold
    res, cold = rp.replan(t, start, list(scenario.moving_obstacles), False)
    assert cold and rp.offset == t and rp.failures == (0 if res.status == "solved" else 1)
    assert res.trajectory.t[0] == pytest.approx(t)
    np.testing.assert_allclose(res.trajectory.poses[0, :2], start[:2], atol=1e-6)
    # then warm again on the new planner, still on the scenario clock
    later = res.trajectory.at(np.array([t + 0.1]))[0]
    res2, cold2 = rp.replan(t + 0.1, (*map(float, later[:3]), 9.0), list(scenario.moving_obstacles), False)
    assert not cold2 and res2.trajectory.t[0] == pytest.approx(t + 0.1)
    assert check_trajectory(scenario, res2.trajectory).collision_free == res2.collision_free


def test_when_no_replan_is_safe_the_car_stops_at_its_braking_limit_and_holds_the_stop():
    """The crossing car stops across the ego's lane; the replanner is starved (one IPOPT iteration, one
    round) so that no replan is solved and the loop's fallback decides: the first plan (kept) would hit
    the stopped car, so the car brakes with its own limit the first tick it sees the car braking,
    stops where the emergency stop said, stands while the fallback keeps the stop (the position loop
    no longer creeps on to the stop profile's end) and is collision-free against the true car."""
    from compare.replan import LoopSettings, Replanner, closed_loop, true_scenario
    from compare.vehicle import braking_limit
    from dnfomp_nlp.planner import Planner

    scenario = small_crossing()
    first = Planner(scenario, "ipopt", seed=0, n_poses=30).plan().trajectory
    starved = Planner(scenario, "ipopt", seed=0, n_poses=30, solver={"max_iter": 1}, loop={"n_rounds": 1})
    starved.plan()
    # the car brakes at 6 m/s^2 at 3.5 s, 0.2 m into the road, and stands across the ego's lane 2 s
    dev = Deviation("brake", 0, 4.05, brake_time=3.5, low_speed=0.0, hold=2.0)
    truths = make_truth(scenario, dev, t_end=60.0)
    truth = true_scenario(scenario, truths)
    assert not check_trajectory(truth, first).collision_free  # driven unchanged it hits the car
    car = KinematicCar()
    # without a headway: the starved planner, never restarted cold, is what this test is about (with
    # the cars grown its warm state runs out of plan after the stop, and the car stands on)
    result = closed_loop(scenario, first, truths, car, LoopSettings(headway_s=0.0),
                         Replanner(starved, scenario, None, restart_after=0))
    assert not any(r["status"] == "solved" for r in result.replans)
    brakes = [r for r in result.replans if r["decision"] == "brake"]
    assert brakes and brakes[0]["t"] == pytest.approx(3.6)  # the first tick after the car brakes
    assert brakes[0]["predicted_hit"] is None
    t, v, x = np.asarray(result.log.t), np.asarray(result.log.v), np.asarray(result.log.x)
    accel = np.asarray(result.log.accel)
    stop_plan = next(plan for t_switch, plan in result.plans if t_switch == pytest.approx(3.6))
    # full braking through the lag (0.25 s): 90 % of the car's limit within 0.6 s
    assert np.min(accel[(t > 3.6) & (t < 4.2)]) < -0.9 * braking_limit(car)
    # it stands from its stop until the fallback drives a plan again, if one-iteration replans ever give
    # it a collision-free one, or the drive ends (no creep)
    resumed = next((r["t"] for r in result.replans if r["t"] > 3.6 and r["decision"] != "kept"), t[-1])
    stopped = int(np.argmax((t > 3.6) & (v == 0.0)))
    standing = (t >= t[stopped]) & (t <= resumed)
    assert np.all(v[standing] == 0.0) and np.ptp(x[standing]) == 0.0
    assert x[stopped] == pytest.approx(stop_plan.x[-1], abs=0.3)
    report = check_trajectory(truth, result.log.trajectory(0.05))
    assert report.collision_free and report.min_clearance_moving > 1.0
