"""Closed-loop driving simulation: known answers on straight lines, circles and speed profiles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from compare import sim
from compare.sim import (
    CONTROL_STIFFNESS,
    STIFFNESS_LEVELS,
    FollowerConfig,
    VehicleParams,
    centre_to_rear,
    classify,
    control_stiffness,
    drive_metrics,
    rear_to_centre,
    simulate,
)


def straight(v: float = 10.0, duration: float = 20.0, n: int = 50) -> np.ndarray:
    t = np.linspace(0.0, duration, n)
    return np.stack([v * t, np.zeros(n), np.zeros(n), t], axis=1)


def circle(radius: float, v: float, duration: float = 20.0, n: int = 400) -> np.ndarray:
    """Counter-clockwise circle of the centre point, starting at the origin heading +x."""
    t = np.linspace(0.0, duration, n)
    phi = v * t / radius
    return np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi)), phi, t], axis=1)


def along_x(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([s, np.zeros_like(s), np.zeros_like(s), t], axis=1)


def speed_up(v0: float = 5.0, accel: float = 2.0, v1: float = 12.0, duration: float = 20.0) -> np.ndarray:
    t = np.linspace(0.0, duration, 400)
    t_acc = (v1 - v0) / accel
    s_acc = v0 * t_acc + 0.5 * accel * t_acc**2
    s = np.where(t < t_acc, v0 * t + 0.5 * accel * t**2, s_acc + v1 * (t - t_acc))
    return along_x(s, t)


def stop_and_go(v: float = 10.0, decel: float = 8.0, wait: float = 2.0, accel: float = 2.0) -> np.ndarray:
    """Cruise 2 s, brake at ``decel`` to a stop, stand ``wait`` s, speed up at ``accel``, cruise 2 s."""
    t_b = v / decel
    t_a = v / accel
    knots = np.cumsum([0.0, 2.0, t_b, wait, t_a, 2.0])
    t = np.linspace(0.0, knots[-1], 600)
    vel = np.interp(t, knots, [v, v, 0.0, 0.0, v, v])
    s = np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t))])
    return along_x(s, t)


def test_straight_line_is_followed_exactly_without_acceleration():
    drive = simulate(straight())
    assert drive.following_error.max() < 0.05
    assert np.abs(drive.accel_long).max() < 0.2
    assert np.abs(drive.accel_lat).max() < 1e-9
    assert drive.t[-1] == pytest.approx(20.0)
    assert np.allclose(drive.speed, 10.0, atol=0.05)


def test_circle_gives_centripetal_lateral_acceleration():
    radius, v = 30.0, 10.0
    drive = simulate(circle(radius, v))
    steady = drive.t > 5.0
    lateral = np.median(drive.accel_lat[steady])
    assert lateral == pytest.approx(v**2 / radius, rel=0.05)
    assert drive.following_error[steady].max() < 0.3
    # steady pure pursuit on a circle: the kinematic steering angle atan(L / R_rear)
    r_rear = math.sqrt(radius**2 - VehicleParams().rear_axle_to_centre**2)
    assert np.median(drive.steering[steady]) == pytest.approx(math.atan(2.9 / r_rear), rel=0.03)


def test_right_turn_has_negative_lateral_acceleration():
    p = circle(25.0, 8.0)
    p[:, 1] *= -1.0
    p[:, 2] *= -1.0
    drive = simulate(p)
    assert np.median(drive.accel_lat[drive.t > 5.0]) == pytest.approx(-64.0 / 25.0, rel=0.05)


@pytest.mark.parametrize("stiffness", STIFFNESS_LEVELS)
def test_braking_is_bounded_by_the_stiffness_scaled_limit(stiffness):
    vehicle = VehicleParams()
    drive = simulate(stop_and_go(), vehicle=vehicle, stiffness=stiffness)
    cap = control_stiffness(stiffness).brake_multiplier * vehicle.max_brake + vehicle.road_load(10.0)
    assert drive.accel_long.min() >= -cap - 1e-9
    if cap < 8.0:
        # the plan asks for 8 m/s^2: where that is out of reach the car brakes at its limit
        assert drive.accel_long.min() < -0.95 * cap
    assert drive.speed.min() >= 0.0


def test_full_stiffness_follows_a_hard_stop():
    drive = simulate(stop_and_go(), stiffness=1.0)
    assert drive.following_error.max() < 1.0
    assert drive.accel_long.min() < -7.0


def test_throttle_is_bounded_by_the_table():
    vehicle = VehicleParams()
    for stiffness, row in CONTROL_STIFFNESS.items():
        drive = simulate(speed_up(accel=4.0), vehicle=vehicle, stiffness=stiffness)
        assert drive.accel_long.max() <= row.throttle_multiplier * vehicle.max_accel + 1e-9


def test_lower_stiffness_gives_larger_following_error():
    errors = [simulate(speed_up(), stiffness=s).following_error.max() for s in STIFFNESS_LEVELS]
    assert STIFFNESS_LEVELS == (1.0, 0.7, 0.5, 0.2, 0.1)
    assert all(b > a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[0] < 0.5


def test_unknown_stiffness_raises():
    with pytest.raises(ValueError, match="Table II"):
        simulate(straight(), stiffness=0.3)
    with pytest.raises(ValueError, match="Table II"):
        control_stiffness(2.0)


def test_table_ii_values():
    throttle = [CONTROL_STIFFNESS[s].throttle_multiplier for s in STIFFNESS_LEVELS]
    assert throttle == [1.0, 0.22, 0.12, 0.08, 0.05]
    assert all(CONTROL_STIFFNESS[s].brake_multiplier == s for s in STIFFNESS_LEVELS)


def test_classification_shares_sum_to_one_and_match_the_bands():
    drive = simulate(stop_and_go(), stiffness=1.0)
    shares = classify(drive)
    assert set(shares) == {"zone", "style"}
    for group in shares.values():
        assert sum(group.values()) == pytest.approx(1.0)
        assert all(0.0 <= v <= 1.0 for v in group.values())
    a = np.abs(drive.accel_long)
    assert shares["zone"]["aggressive"] == pytest.approx(np.mean(a >= 3.5))
    m = drive_metrics(drive)
    assert m["zone_comfort"] + m["zone_normal"] == pytest.approx(m["share_longitudinal_below_3p5"])
    assert m["max_braking"] == pytest.approx(drive.accel_long.min())
    assert m["max_following_error"] >= m["mean_following_error"] >= 0.0


def test_metrics_of_a_gentle_drive():
    m = drive_metrics(simulate(circle(40.0, 8.0)))
    assert m["share_resultant_below_3p5"] == 1.0
    assert m["zone_aggressive"] == 0.0
    assert m["max_abs_lateral"] == pytest.approx(64.0 / 40.0, rel=0.1)


def test_pose_conversions_round_trip():
    x, y, th = np.array([1.0, -3.0]), np.array([2.0, 5.0]), np.array([0.3, -2.0])
    xr, yr, thr = centre_to_rear(x, y, th)
    assert np.hypot(x - xr, y - yr) == pytest.approx(1.45)
    assert np.allclose(rear_to_centre(xr, yr, thr), (x, y, th))


def test_settle_time_extends_the_drive_and_holds_the_goal():
    drive = simulate(straight(duration=10.0), follower=FollowerConfig(settle_time=3.0))
    assert drive.t[-1] == pytest.approx(13.0)
    assert np.allclose(drive.plan_x[drive.t > 10.0], 100.0)
    assert drive.speed[-1] < 1.0


def test_config_validation():
    with pytest.raises(ValueError, match="unknown FollowerConfig keys"):
        FollowerConfig.from_dict({"dt": 0.01, "gain": 1.0})
    with pytest.raises(ValueError, match="100 Hz"):
        FollowerConfig(dt=0.02)
    with pytest.raises(ValueError, match="wheelbase"):
        VehicleParams(wheelbase=0.0)
    with pytest.raises(ValueError, match="shape"):
        simulate(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="strictly increasing"):
        simulate(np.zeros((5, 4)))


def test_assumptions_are_listed():
    items = sim.assumptions()
    assert any("comfort" in s for s in items)
    assert any("light_rail_transit" in s for s in items)


def _corridor_scenario(obstacle_xy: tuple[float, float]):
    from dnfomp_nlp.scenario import Scenario

    return Scenario.from_dict({
        "name": "corridor",
        "bounds": [-10.0, -20.0, 120.0, 20.0],
        "static_obstacles": [],
        "ego": {"length": 4.9, "width": 1.9, "wheelbase": 2.9, "max_curvature": 0.2,
                "desired_speed": 10.0},
        "start": {"x": 0.0, "y": 0.0, "theta": 0.0},
        "goal": {"x": 100.0, "y": 0.0, "theta": 0.0},
        "moving_obstacles": [{"length": 4.5, "width": 1.8, "trajectory": {
            "t": [0.0, 20.0], "x": [obstacle_xy[0]] * 2, "y": [obstacle_xy[1]] * 2, "theta": [0.0, 0.0]}}],
    })


def test_drive_plan_checks_the_driven_path():
    pytest.importorskip("dnfomp_nlp.geometry")
    plan = straight(v=10.0, duration=10.0)
    _, free = sim.drive_plan(_corridor_scenario((50.0, 10.0)), plan)
    assert free["collision_free"] is True
    # lateral gap 10 m between centre lines, minus half widths 0.95 + 0.9
    assert free["min_clearance_moving"] == pytest.approx(10.0 - 0.95 - 0.9, abs=0.1)
    _, hit = sim.drive_plan(_corridor_scenario((50.0, 0.5)), plan)
    assert hit["collision_free"] is False
    assert hit["first_collision"]["what"].startswith("moving")


def test_acceleration_figure_is_written(tmp_path):
    from compare.drive import plot_acceleration_distribution, plot_stiffness

    drives = {"circle": simulate(circle(30.0, 10.0)), "stop and go": simulate(stop_and_go())}
    png = plot_acceleration_distribution(drives, tmp_path / "acc.png")
    assert png.stat().st_size > 10_000
    rows = {s: drive_metrics(simulate(speed_up(), stiffness=s)) for s in (1.0, 0.5)}
    assert plot_stiffness(rows, tmp_path / "stiff.png").stat().st_size > 10_000


@pytest.mark.parametrize("argv", [["--plan", "/nonexistent/results.json"], ["--bogus"],
                                  ["--scenario", "no-such-scenario"], ["--seed", "1"]])
def test_stiffness_cli_bad_input_is_one_line_and_exit_2(argv, capsys):
    from compare.stiffness import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err and "Traceback" not in err


def test_stiffness_cli_drives_a_results_file(tmp_path, capsys):
    import json

    from compare.stiffness import main

    pytest.importorskip("dnfomp_nlp.scenarios")
    from dnfomp_nlp.scenarios import SCENARIOS

    scenario = SCENARIOS["crossing"]()
    start = scenario.start
    end = (start.x + 60.0 * math.cos(start.theta), start.y + 60.0 * math.sin(start.theta))
    line = sim.Trajectory([start.x, end[0]], [start.y, end[1]], [start.theta] * 2, [0.0, 1.0])
    plan = sim.retime(line, 8.0)  # from rest to rest: the profile has accelerations
    results = {"scenario": scenario.to_dict(), "runs": [
        {"method": "hand", "seed": 0, "status": "ok", "collision_free": True, "metrics": {}, "timings": {},
         "trajectory": plan.to_dict()}]}
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    assert main(["--plan", str(path), "--out", str(tmp_path / "out")]) == 0
    record = json.loads((tmp_path / "out" / "stiffness.json").read_text())
    assert [r["stiffness"] for r in record["rows"]] == [1.0, 0.7, 0.5, 0.2, 0.1]
    errors = [r["max_following_error"] for r in record["rows"]]
    assert errors == sorted(errors)
    assert (tmp_path / "out" / "stiffness.png").exists()
    assert "hand seed 0" in capsys.readouterr().out
