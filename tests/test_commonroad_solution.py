"""Plans -> KS states on the time grid -> CommonRoad solution files -> CommonRoad's own checker.

Synthetic plans (straight drives, a lane change too sharp for the car) on small roads written with
commonroad-io; the checker tests skip where commonroad-drivability-checker does not import (it
does not with commonroad-io 2026.1).
"""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad")
torch.set_num_threads(1)

from commonroad.common.solution import (  # noqa: E402
    CommonRoadSolutionReader,
    CostFunction,
    PlanningProblemSolution,
    Solution,
    VehicleModel,
    VehicleType,
)
from commonroad.scenario.state import KSState  # noqa: E402
from commonroad.scenario.trajectory import Trajectory as CrTrajectory  # noqa: E402
from commonroad_files import LANE, goal_state, rect, write_road  # noqa: E402

from dnfomp_nlp.commonroad import checker, load_commonroad, load_commonroad_with_info, vehicle_parameters  # noqa: E402
from dnfomp_nlp.commonroad.loader import read_commonroad  # noqa: E402
from dnfomp_nlp.commonroad.solution import ks_states, write_solution  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402

HAVE_CHECKER, WHY = checker.checker_available()
needs_checker = pytest.mark.skipif(not HAVE_CHECKER, reason=WHY)
P = vehicle_parameters(2)


def lane1_goal(steps=(60, 90)):
    """Goal: x in [75, 85] of lane 1 (y in [-1.5, 1.5]), heading within 0.2 rad, time steps ``steps``."""
    return goal_state(rect(10.0, 3.0, (80.0, 0.0)), orientation=(-0.2, 0.2), steps=steps)


@pytest.fixture
def lane1(tmp_path):
    """The two-lane road, ego in lane 1 at (10, 0) with 10 m/s, goal ahead in lane 1 in 6..9 s."""
    return write_road(tmp_path, goal=lane1_goal())


def straight(x0: float, x1: float, duration: float, y=0.0, n: int = 15) -> Trajectory:
    """A straight drive along y, at uneven times (as plans come): a constant speed in between."""
    t = duration * np.concatenate(
        [[0.0], np.sort(np.random.default_rng(0).uniform(0.05, 0.95, n - 2)), [1.0]]
    )
    x = x0 + (x1 - x0) * t / duration
    return Trajectory(x, np.full(n, y), np.zeros(n), t)


def test_ks_states_start_at_the_recorded_state_on_the_grid(lane1):
    sc, info = load_commonroad_with_info(lane1)
    plan = straight(10.0, 80.0, 7.0)
    states, centres = ks_states(plan, sc, initial_time_step=info["initial_time_step"])
    assert len(states) == 71 and states.time_step[0] == 0 and states.time_step[-1] == 70
    assert np.diff(centres.t) == pytest.approx(np.full(70, 0.1))
    # exactly the recorded initial state (position = vehicle centre, heading, speed)
    assert (states.x[0], states.y[0], states.orientation[0], states.velocity[0]) == (10.0, 0.0, 0.0, 10.0)
    assert states.within_limits and states.goal_constrained
    assert states.max_position_error < 0.05 and states.max_heading_error < 0.01
    assert states.velocity == pytest.approx(np.full(71, 10.0), abs=0.05)
    assert check_trajectory(sc, centres).collision_free


def test_too_sharp_plan_becomes_a_feasible_motion_near_it(lane1):
    # a lane change of 3.5 m in 1 s at 10 m/s: the plan turns faster than 0.4 rad/s of steering allows
    sc = load_commonroad(lane1)
    t = np.linspace(0.0, 7.0, 71)
    x = 10.0 + 10.0 * t
    y = LANE * (0.5 - 0.5 * np.cos(math.pi * np.clip(t - 2.0, 0.0, 1.0)))
    theta = np.arctan2(np.gradient(y, t), np.gradient(x, t))
    plan = Trajectory(x, y, theta, t)
    states, centres = ks_states(plan, sc)
    assert states.within_limits
    assert np.all(np.abs(states.steering_rate) <= P.steering.v_max)
    assert np.all(np.abs(states.steering_angle) <= P.steering.max)
    # the motion departs from the plan (it cannot follow it) but stays near it, and reproduces under
    # the KS model: integrating its inputs again gives its states
    assert 0.05 < states.max_position_error < 2.0
    psi = states.orientation
    rx, ry = states.x - P.b * np.cos(psi), states.y - P.b * np.sin(psi)
    dt = states.dt
    v, d = states.velocity, states.steering_angle
    assert np.diff(rx) == pytest.approx(dt * v[:-1] * np.cos(psi[:-1]), abs=0.05)
    assert np.diff(ry) == pytest.approx(dt * v[:-1] * np.sin(psi[:-1]), abs=0.05)
    assert np.diff(psi) == pytest.approx(dt * v[:-1] * np.tan(d[:-1]) / (P.a + P.b), abs=0.01)
    assert centres.t[-1] == pytest.approx(7.0)


def test_plan_ending_inside_the_goal_region_keeps_the_last_state_inside(lane1):
    sc = load_commonroad(lane1)
    g, r = sc.goal, sc.goal_region
    # a plan that ends 0.1 m inside the far end of the box, slightly too fast for a smooth fit
    plan = straight(10.0, g.x + r.half_length - 0.1, 7.0)
    states, _ = ks_states(plan, sc)
    assert states.goal_constrained
    along = (states.x[-1] - g.x) * math.cos(g.theta) + (states.y[-1] - g.y) * math.sin(g.theta)
    assert abs(along) <= r.half_length + 1e-6


def test_bad_arguments_are_errors(lane1):
    sc = load_commonroad(lane1)
    plan = straight(10.0, 80.0, 7.0)
    with pytest.raises(ValueError, match="vehicle_type"):
        ks_states(plan, sc, vehicle_type=4)
    with pytest.raises(TypeError, match="Trajectory"):
        ks_states(plan.poses, sc)
    with pytest.raises(ValueError, match="time grid"):
        ks_states(plan, dataclasses.replace(sc, time_step=None))
    with pytest.raises(ValueError, match="more than 3000 time steps"):
        ks_states(straight(10.0, 80.0, 400.0), sc)
    with pytest.raises(ValueError, match="cost_function"):
        write_solution(plan, lane1, "/tmp", cost_function="XX9")


def test_write_solution_is_a_commonroad_solution_file(lane1, tmp_path):
    plan = straight(10.0, 80.0, 7.0)
    path = write_solution(plan, lane1, tmp_path / "out", tag="ipopt_seed0")
    assert path.name.startswith("solution") and path.name.endswith("_ipopt_seed0.xml") and path.is_file()
    sol = CommonRoadSolutionReader.open(str(path))
    (pps,) = sol.planning_problem_solutions
    assert pps.planning_problem_id == 100
    assert pps.vehicle_model == VehicleModel.KS and pps.vehicle_type == VehicleType.BMW_320i
    assert pps.cost_function == CostFunction.JB1
    first = pps.trajectory.state_list[0]
    assert first.time_step == 0 and np.asarray(first.position) == pytest.approx([10.0, 0.0])
    assert first.velocity == pytest.approx(10.0) and first.orientation == pytest.approx(0.0)
    assert len(pps.trajectory.state_list) == 71
    other = write_solution(plan, lane1, tmp_path / "out", vehicle_type=1, cost_function="SM1")
    sol = CommonRoadSolutionReader.open(str(other))
    assert sol.planning_problem_solutions[0].vehicle_type == VehicleType.FORD_ESCORT
    assert sol.planning_problem_solutions[0].cost_function == CostFunction.SM1


def test_without_the_checker_the_verdict_says_so(lane1, tmp_path, monkeypatch):
    path = write_solution(straight(10.0, 80.0, 7.0), lane1, tmp_path)
    monkeypatch.setattr(checker, "checker_available", lambda: (False, "not installed here"))
    v = checker.check_solution(path, lane1)
    assert v["available"] is False and v["accepted"] is None and v["reason"] == "not installed here"


def _verdict(plan, scenario_file, tmp_path):
    return checker.check_solution(write_solution(plan, scenario_file, tmp_path), scenario_file)


@needs_checker
def test_checker_accepts_a_good_plan(lane1, tmp_path):
    v = _verdict(straight(10.0, 80.0, 7.0), lane1, tmp_path)
    assert v["accepted"] is True and v["failed"] == [] and v["planned_problem_ok"]
    assert set(v["parts"]) == set(checker.PARTS) and all(p["ok"] for p in v["parts"].values())
    json.dumps(v)  # JSON-able


@pytest.mark.slow
@needs_checker
def test_checker_names_the_failed_parts(tmp_path):
    # lane 2: the recorded car (x = 20 + 10 t for t <= 2 s, y = 3.5) is hit by an ego in lane 2
    road = write_road(tmp_path, goal=lane1_goal(), start=(10.0, LANE, 0.0), v0=12.0, static=False)
    v = _verdict(straight(10.0, 80.0, 5.0, y=LANE), road, tmp_path)
    assert not v["accepted"] and "obstacle_collision" in v["failed"] and "goal" in v["failed"]
    assert "obstacle 42" in v["parts"]["obstacle_collision"]["detail"]
    assert "time window [60, 90]" in v["parts"]["goal"]["detail"]  # arrives at 5 s, before 6 s
    assert v["reason"].startswith("goal")
    # off the road: the plan drives out of the road's right edge
    road = write_road(tmp_path, goal=lane1_goal(), static=False, moving=False, name="r2.xml")
    t = np.linspace(0.0, 7.0, 36)
    y = -2.0 * np.sin(math.pi * t / 7.0)
    plan = Trajectory(10 + 10 * t, y, np.arctan2(np.gradient(y, t), 10.0), t)
    v = _verdict(plan, road, tmp_path)
    assert v["failed"] == ["road_boundary"] and "road boundary" in v["parts"]["road_boundary"]["detail"]


@needs_checker
def test_checker_rejects_a_wrong_start_and_an_infeasible_jump(lane1, tmp_path):
    _, problems = read_commonroad(lane1)
    scenario, _ = read_commonroad(lane1)

    def solution(states):
        pps = PlanningProblemSolution(100, VehicleModel.KS, VehicleType.BMW_320i, CostFunction.JB1,
                                      CrTrajectory(states[0].time_step, states))  # fmt: skip
        return Solution(scenario.scenario_id, [pps])

    def ks(k, x, v=10.0):
        return KSState(
            time_step=k, position=np.array([x, 0.0]), steering_angle=0.0, velocity=v, orientation=0.0
        )

    # starts 1 m behind the recorded start, then drives on at 10 m/s
    v = checker.check_solution(solution([ks(k, 9.0 + k) for k in range(71)]), lane1)
    assert "initial_state" in v["failed"] and "position" in v["parts"]["initial_state"]["message"]
    # a jump of 3 m in one 0.1 s step at 10 m/s
    jump = [ks(k, 10.0 + k + (3.0 if k >= 30 else 0.0)) for k in range(71)]
    v = checker.check_solution(solution(jump), lane1)
    assert v["failed"] == ["feasibility"] and v["infeasible_step"] == 29


@pytest.mark.slow
def test_plan_export_and_judge_end_to_end(tmp_path):
    # the ego (20 m/s) starts 20 m behind the recorded car (10 m/s) in its own lane, whose recording
    # ends at 2 s; goal: lane 1, x in [75, 85], heading within 0.2 rad, time steps 10..100
    from dnfomp_nlp.planning import plan

    road = write_road(tmp_path, goal=lane1_goal(steps=(10, 100)), v0=20.0, obs_x0=30.0, obs_y=0.0)
    sc, info = load_commonroad_with_info(road)
    result = plan(sc, method="ipopt", seed=0)
    assert result.success and result.collision_free
    states, centres = ks_states(result.trajectory, sc, initial_time_step=info["initial_time_step"])
    assert states.within_limits and states.velocity[0] == 20.0
    report = check_trajectory(sc, centres, max_ds=0.05, max_dt=0.01)
    assert report.collision_free, report.first_collision
    path = write_solution(result, road, tmp_path / "solutions", scenario=sc, states=states, tag="ipopt")
    if HAVE_CHECKER:
        v = checker.check_solution(path, road)
        assert v["accepted"], v["reason"]


@needs_checker
def test_the_recorded_initial_state_alone(lane1, tmp_path):
    # the ego at (10, 0): CommonRoad accepts its start, so the ceiling is open
    v = checker.check_initial_state(lane1)
    assert v["start_ok"] is True and v["start_failed"] == []
    assert v["parts"]["initial_state"]["ok"] and not v["parts"]["goal"]["ok"]  # one state: no goal
    # the ego at x = 1 m: its footprint reaches 1.25 m behind the first lanelet's start edge
    # (ZAM-Ramp-1_1-T-1's case): every solution fails the road boundary at time step 0
    road = write_road(tmp_path, goal=lane1_goal(), start=(1.0, 0.0, 0.0), static=False, moving=False,
                      name="behind.xml")
    v = checker.check_initial_state(road)
    assert v["start_ok"] is False and v["start_failed"] == ["road_boundary"]
    assert "time step 0" in v["parts"]["road_boundary"]["detail"]
    with pytest.raises(ValueError, match="vehicle_type"):
        checker.check_initial_state(road, vehicle_type=7)
