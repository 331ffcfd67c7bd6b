"""The ``reactive`` peer: pure helpers always; the real planner on a small CommonRoad road where it installs.

The planner tests write their CommonRoad file with commonroad-io itself (a straight two-lane road, a slower
car ahead in the ego's lane) and build the matching ``Scenario`` by hand, so that our exact geometry judges
the plan independently of the CommonRoad loader. They skip where the reactive planner does not import.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from compare import peers_reactive as rp
from compare.peers_reactive import ReactiveConfig, centre_poses, parse_source, unpack_plan
from dnfomp_nlp.geometry import collision_mask
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose
from dnfomp_nlp.scenarios import SCENARIOS
from formulations.status import Status

# ----------------------------------------------------------------------------- pure helpers


def test_parse_source():
    assert parse_source("/a/b/DEU_x-1_1_T-1.xml#42") == (rp.Path("/a/b/DEU_x-1_1_T-1.xml"), 42)
    assert parse_source("rel/s.xml") == (rp.Path("rel/s.xml"), None)
    assert parse_source("/dir#with#hash/s.xml#3") == (rp.Path("/dir#with#hash/s.xml"), 3)
    for bad in (None, "", "/a/b/s.json#1", "/a/b/s.xml#one"):
        with pytest.raises(ValueError, match="CommonRoad|integer"):
            parse_source(bad)


def test_non_commonroad_scenario_is_refused_before_any_planning():
    scenario = SCENARIOS[sorted(SCENARIOS)[0]]()
    with pytest.raises(ValueError, match="reactive plans CommonRoad scenarios only"):
        rp.run_reactive(scenario, None, 0, ReactiveConfig())


def test_unpack_plan_takes_both_tuple_shapes():
    assert unpack_plan(None) is None
    assert unpack_plan(("traj", "lon", "lat")) == ("traj", "lon", "lat")  # pip 2025.1
    assert unpack_plan(("traj", "cart", "lon", "lat")) == ("traj", "lon", "lat")  # the example's indexing
    with pytest.raises(TypeError):
        unpack_plan(("traj", "lon"))


def test_config_is_checked():
    assert ReactiveConfig(horizon_steps=30).horizon_steps == 30
    with pytest.raises(TypeError):
        ReactiveConfig(horizon=30)  # unknown key
    for bad in ({"horizon_steps": 0}, {"replanning_frequency": 60}, {"sampling_levels": 1},
                {"d_min": 3.0, "d_max": -3.0}, {"t_min": 0.0}, {"vehicle_type": 4}, {"log_level": "LOUD"},
                {"horizon_steps": 2.5}):
        with pytest.raises(ValueError):
            ReactiveConfig(**bad)


def test_centre_poses_shift_the_rear_axle_forward_along_the_heading():
    states = [SimpleNamespace(position=np.array([1.0, 2.0]), orientation=0.5 * math.pi, time_step=7),
              SimpleNamespace(position=np.array([1.0, 3.0]), orientation=math.pi, time_step=8)]
    p = centre_poses(states, 1.5, k0=7, dt=0.1)
    np.testing.assert_allclose(p, [[1.0, 3.5, 0.5 * math.pi, 0.0], [-0.5, 3.0, math.pi, 0.1]], atol=1e-12)


def test_every_outcome_has_a_status():
    assert rp.OUTCOME_STATUS["goal_reached"] is Status.SOLVED
    assert all(not s.converged for k, s in rp.OUTCOME_STATUS.items() if k != "goal_reached")


def test_register_matches_availability_and_is_idempotent():
    first = rp.register()
    assert first == rp.available() == rp.register()
    assert ("reactive" in METHODS) == first


# ----------------------------------------------------------------------------- the real planner

needs_planner = pytest.mark.skipif(not rp.available(), reason="commonroad-reactive-planner is not installed")

DT, LENGTH, LANE = 0.1, 200.0, 3.5
EGO_V0 = 10.0
CAR_X0, CAR_V = 30.0, 5.0  # a slower car ahead in the ego's lane (y = 0)
CAR_L, CAR_W = 4.5, 1.8
HORIZON_STEPS = 140


def _write_road(path, ego_x0: float, goal_steps: tuple[int, int]) -> str:
    """Two lanes (1: y in [-1.75, 1.75], 2: y in [1.75, 5.25]) along +x, the slower car in lane 1, the ego
    at (ego_x0, 0) heading +x at 10 m/s; goal: a 20 x 7 m box on both lanes at x = 70..90, in goal_steps."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import Interval
    from commonroad.geometry.shape import Rectangle
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet, LaneletType
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario as CrScenario
    from commonroad.scenario.scenario import ScenarioID
    from commonroad.scenario.state import CustomState, InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory as CrTrajectory

    x = np.linspace(0.0, LENGTH, 21)

    def lanelet(lid, y_right, **adj):
        right = np.column_stack([x, np.full_like(x, y_right)])
        left = right + [0.0, LANE]
        return Lanelet(left, 0.5 * (left + right), right, lid, lanelet_type={LaneletType.URBAN}, **adj)

    sc = CrScenario(DT, ScenarioID(country_id="ZAM", map_name="ReactiveTest", map_id=1))
    sc.add_objects([lanelet(1, -0.5 * LANE, adjacent_left=2, adjacent_left_same_direction=True),
                    lanelet(2, 0.5 * LANE, adjacent_right=1, adjacent_right_same_direction=True)])
    states = [KSState(time_step=k, position=np.array([CAR_X0 + CAR_V * k * DT, 0.0]), orientation=0.0,
                      velocity=CAR_V, steering_angle=0.0) for k in range(1, HORIZON_STEPS + 1)]
    shape = Rectangle(CAR_L, CAR_W)
    car0 = InitialState(time_step=0, position=np.array([CAR_X0, 0.0]), orientation=0.0, velocity=CAR_V,
                        yaw_rate=0.0, slip_angle=0.0, acceleration=0.0)
    sc.add_objects(DynamicObstacle(sc.generate_object_id(), ObstacleType.CAR, shape, car0,
                                   TrajectoryPrediction(CrTrajectory(1, states), shape)))
    start = InitialState(time_step=0, position=np.array([ego_x0, 0.0]), orientation=0.0, velocity=EGO_V0,
                         yaw_rate=0.0, slip_angle=0.0, acceleration=0.0)
    goal = GoalRegion([CustomState(time_step=Interval(*goal_steps),
                                   position=Rectangle(20.0, 2 * LANE, center=np.array([80.0, 0.5 * LANE])))])
    problem = PlanningProblem(1, start, goal)
    CommonRoadFileWriter(sc, PlanningProblemSet([problem]), "dnfomp-nlp tests", "", "", set()).write_to_file(
        str(path), OverwriteExistingFile.ALWAYS)
    return str(path)


def _scenario(path: str, ego_x0: float) -> Scenario:
    """Our Scenario of the same road (drivable: the two lanes; the car over the whole horizon)."""
    t = np.arange(HORIZON_STEPS + 1) * DT
    car = MovingObstacle(CAR_L, CAR_W, t, CAR_X0 + CAR_V * t, np.zeros_like(t), np.zeros_like(t))
    road = [[0.0, -0.5 * LANE], [LENGTH, -0.5 * LANE], [LENGTH, 1.5 * LANE], [0.0, 1.5 * LANE]]
    return Scenario(
        name="ZAM_ReactiveTest-1", bounds=(-10.0, -10.0, LENGTH + 10.0, 15.0), static_obstacles=(),
        drivable=(road,), ego=EgoSpec(length=4.508, width=1.61, wheelbase=2.5789, desired_speed=EGO_V0,
                                      rear_axle=1.4227, vehicle_type=2),
        start=StartGoalPose(ego_x0, 0.0, 0.0, v=EGO_V0), goal=StartGoalPose(80.0, 0.5 * LANE, 0.0),
        moving_obstacles=(car,), time_step=DT, source=f"{path}#1",
    )


def _valid_solution(path: str, out) -> bool:
    """CommonRoad's own checker on a KS solution built from extra['commonroad_states'] as they are."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import (
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.trajectory import Trajectory as CrTrajectory
    from commonroad_dc.feasibility.solution_checker import valid_solution

    cr, problems = CommonRoadFileReader(path).open()
    states = out.extra["commonroad_states"]
    pps = PlanningProblemSolution(planning_problem_id=1, vehicle_type=VehicleType(out.extra["vehicle_type"]),
                                  vehicle_model=VehicleModel.KS, cost_function=CostFunction.JB1,
                                  trajectory=CrTrajectory(states[0].time_step, states))
    return bool(valid_solution(cr, problems, Solution(cr.scenario_id, [pps]))[0])


@needs_planner
@pytest.mark.slow
def test_reactive_passes_the_slower_car_and_reaches_the_goal(tmp_path):
    path = _write_road(tmp_path / "ZAM_ReactiveTest-1_1_T-1.xml", ego_x0=10.0, goal_steps=(40, 110))
    scenario = _scenario(path, 10.0)
    out = rp.run_reactive(scenario, None, 0, ReactiveConfig())
    assert out.status is Status.SOLVED, out.message
    assert out.extra["outcome"] == "goal_reached"
    traj = out.trajectory
    # footprint centre, t = 0 at the initial step, the scenario's dt between states
    np.testing.assert_allclose([traj.x[0], traj.y[0], traj.theta[0], traj.t[0]], [10, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(np.diff(traj.t), DT, atol=1e-9)
    assert 40 * DT <= traj.t[-1] <= 110 * DT and 70.0 <= traj.x[-1] <= 90.0
    # the car ahead is slower: the ego changed lanes or braked behind it, never drove through it. The
    # planner checks collisions at its time steps only (continuous_collision_check is off by default), so
    # that is what is asserted here, with our exact geometry on the footprint centres; between steps its
    # plans may graze a car (here: 2 mm clearance at a step, overlap between), which plan() reports.
    assert not np.any(collision_mask(scenario, traj.poses))
    ks = out.extra["commonroad_states"]
    assert len(ks) == traj.n and ks[0].time_step == 0
    np.testing.assert_allclose(ks[-1].position, [traj.x[-1], traj.y[-1]], atol=1e-9)
    assert _valid_solution(path, out)
    assert out.iterations == len(out.trace) >= 1 and out.timings["solve"] > 0


@needs_planner
def test_goal_window_too_early_is_a_failed_status_with_the_driven_trajectory(tmp_path):
    path = _write_road(tmp_path / "ZAM_ReactiveTest-1_2_T-1.xml", ego_x0=10.0, goal_steps=(5, 12))
    out = rp.run_reactive(_scenario(path, 10.0), None, 0, ReactiveConfig())
    assert out.status is Status.FAILED and out.extra["outcome"] == "goal_time_passed"
    assert out.trajectory.n == 13 and out.trajectory.t[-1] == pytest.approx(12 * DT)  # steps 0..12 driven


@needs_planner
def test_start_behind_the_reference_path_is_a_projection_domain_failure(tmp_path):
    # the route's reference path starts at the ego's centre (x = 0.5): its rear axle, 1.42 m behind, is
    # outside the projection domain (ZAM-Ramp-1_1-T-1 and USA_Peach-4_8_T-1 fail this way)
    path = _write_road(tmp_path / "ZAM_ReactiveTest-1_3_T-1.xml", ego_x0=0.5, goal_steps=(40, 110))
    out = rp.run_reactive(_scenario(path, 0.5), None, 0, ReactiveConfig())
    assert out.status is Status.FAILED and out.extra["outcome"] == "projection_domain", out.message
    assert "no step was executed" in out.message
    (only,) = out.extra["commonroad_states"]  # the initial state, back at the vehicle centre
    np.testing.assert_allclose(only.position, [0.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.trajectory.poses, [[0.5, 0, 0, 0], [0.5, 0, 0, DT]], atol=1e-12)


@needs_planner
def test_defaults_are_the_planners_own():
    got = rp.planner_defaults()
    cfg = ReactiveConfig()
    assert {k: getattr(cfg, k) for k in got if k != "vehicle_type"} == {k: v for k, v in got.items()
                                                                        if k != "vehicle_type"}
    assert got["vehicle_type"] == 2  # our None resolves to the scenario's type, else 2 as the planner
