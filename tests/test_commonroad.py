"""CommonRoad -> Scenario: small scenarios written with commonroad-io itself, read back and checked."""

import math

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad")
torch.set_num_threads(1)

from commonroad.common.file_writer import CommonRoadFileWriter, FileFormat, OverwriteExistingFile  # noqa: E402
from commonroad.common.util import AngleInterval, Interval  # noqa: E402
from commonroad.geometry.obstacle_shapes.circle_obstacle_shape import CircleObstacleShape  # noqa: E402
from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape  # noqa: E402
from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy  # noqa: E402
from commonroad.planning.goal import GoalRegion  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet  # noqa: E402
from commonroad.prediction.prediction import TrajectoryPrediction  # noqa: E402
from commonroad.scenario.lanelet import Lanelet, LaneletType  # noqa: E402
from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType, StaticObstacle  # noqa: E402
from commonroad.scenario.scenario import Scenario as CrScenario  # noqa: E402
from commonroad.scenario.scenario import ScenarioID, Tag  # noqa: E402
from commonroad.scenario.state import CustomState, InitialState, KSState  # noqa: E402
from commonroad.scenario.trajectory import Trajectory as CrTrajectory  # noqa: E402
from shapely.geometry import Point, Polygon, box  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

from dnfomp_nlp.astar import astar_trajectory  # noqa: E402
from dnfomp_nlp.commonroad import (  # noqa: E402
    VANISH_DT,
    commonroad_to_dict,
    goal_reached_time,
    hole_free_pieces,
    load_commonroad,
    load_commonroad_with_info,
)
from dnfomp_nlp.geometry import check_trajectory, collision_mask  # noqa: E402
from dnfomp_nlp.planning import plan  # noqa: E402
from dnfomp_nlp.scenario import Scenario, load_scenario  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402

DT = 0.1
ROAD_LENGTH = 100.0
LANE = 3.5
OBS_X0, OBS_V, OBS_STEPS = 20.0, 10.0, 20  # moving car in the left lane: x = 20 + 10 t, t <= 2 s
OBS_LENGTH, OBS_WIDTH = 4.5, 2.0


def _lanelet(lid: int, y_right: float, **adj) -> Lanelet:
    x = np.linspace(0.0, ROAD_LENGTH, 11)
    right = np.column_stack([x, np.full_like(x, y_right)])
    left = right + [0.0, LANE]
    return Lanelet(left, 0.5 * (left + right), right, lid, lanelet_type={LaneletType.URBAN}, **adj)


def _state(step: int, x: float, y: float, theta: float, v: float, initial: bool = False):
    cls = InitialState if initial else KSState
    extra = {"yaw_rate": 0.0, "slip_angle": 0.0, "acceleration": 0.0} if initial else {"steering_angle": 0.0}
    return cls(time_step=step, position=np.array([x, y]), orientation=theta, velocity=v, **extra)


def _goal_state(position=True, orientation=(0.1, 0.3), velocity=None) -> CustomState:
    attrs = {"time_step": Interval(10, 100)}
    if position:
        attrs["position"] = RectOccupancy(
            rect_center=Point(80.0, 3.5), width=3.0, length=10.0, orientation=0.0
        )
    if orientation is not None:
        attrs["orientation"] = AngleInterval(*orientation)
    if velocity is not None:
        attrs["velocity"] = Interval(*velocity)
    return CustomState(**attrs)


def write_road(
    path, goal=None, v0=10.0, obstacle_start_step=0, lanelet_goal=False, obs_x0=OBS_X0, obs_y=LANE
) -> str:
    """A straight two-lane road (lanelets 1: y in [-1.75, 1.75], 2: y in [1.75, 5.25]), one car
    driving in lane 2, a circular static obstacle in lane 2, ego starting at (10, 0) heading +x."""
    sc = CrScenario(DT, ScenarioID(map_name="Test", map_id=1))
    sc.add_objects(_lanelet(1, -0.5 * LANE, adjacent_left=2, adjacent_left_same_direction=True))
    sc.add_objects(_lanelet(2, 0.5 * LANE, adjacent_right=1, adjacent_right_same_direction=True))
    shape = RectObstacleShape(width=OBS_WIDTH, length=OBS_LENGTH)
    k0 = obstacle_start_step
    states = [
        _state(k, obs_x0 + OBS_V * DT * (k - k0), obs_y, 0.0, OBS_V)
        for k in range(k0 + 1, k0 + OBS_STEPS + 1)
    ]
    sc.add_objects(
        DynamicObstacle(
            42,
            ObstacleType.CAR,
            shape,
            _state(k0, obs_x0, obs_y, 0.0, OBS_V, initial=True),
            TrajectoryPrediction(CrTrajectory(k0 + 1, states), shape),
        )
    )
    sc.add_objects(
        StaticObstacle(
            7,
            ObstacleType.PARKED_VEHICLE,
            CircleObstacleShape(radius=0.8),
            _state(0, 60.0, 4.0, 0.0, 0.0, initial=True),
        )
    )
    if lanelet_goal:
        goal_region = GoalRegion(
            [
                CustomState(
                    time_step=Interval(10, 100), position=sc.lanelet_network.find_lanelet_by_id(2).polygon
                )
            ],
            lanelets_of_goal_position={0: [2]},
        )
    else:
        goal_region = GoalRegion([goal if goal is not None else _goal_state()])
    problem = PlanningProblem(100, _state(0, 10.0, 0.0, 0.0, v0, initial=True), goal_region)
    out = str(path / "road.xml")
    CommonRoadFileWriter(
        sc,
        PlanningProblemSet([problem]),
        author="tests",
        affiliation="tests",
        source="tests",
        tags={Tag.SIMULATED},
        file_format=FileFormat.XML,
    ).write_to_file(out, OverwriteExistingFile.ALWAYS)
    return out


@pytest.fixture
def road(tmp_path):
    return write_road(tmp_path)


def test_road_converts_into_a_valid_scenario(road):
    sc = load_commonroad(road)
    assert isinstance(sc, Scenario)
    assert (sc.start.x, sc.start.y, sc.start.theta) == pytest.approx((10.0, 0.0, 0.0))
    assert sc.ego.desired_speed == pytest.approx(10.0)
    assert sc.ego.length == pytest.approx(4.9) and sc.ego.width == pytest.approx(1.9)
    # goal: rectangle centre, heading the midpoint of [0.1, 0.3] (the lane's 0 is outside the interval)
    assert (sc.goal.x, sc.goal.y, sc.goal.theta) == pytest.approx((80.0, 3.5, 0.2))
    assert sc.bounds == pytest.approx((-5.0, -6.75, 105.0, 10.25))  # road extent + 5 m margin


def test_load_scenario_dispatches_xml_files(road):
    assert load_scenario(road).goal == load_commonroad(road).goal


def test_drivable_area_is_the_road(road):
    d = commonroad_to_dict(road)
    driv = unary_union([Polygon(p) for p in d["drivable"]])
    road_area = box(0.0, -0.5 * LANE, ROAD_LENGTH, 1.5 * LANE)
    # the two lanelets merge into one polygon, the road, without a sliver between the lanes
    assert len(d["drivable"]) == 1
    assert driv.symmetric_difference(road_area).area < 1e-6
    sc = Scenario.from_dict(d)
    # poses centred on the lane border (straddling both lanelets) are free; off the road they collide
    free = np.array([[30.0, 0.5 * LANE, 0.0, 5.0], [90.0, 0.5 * LANE, 0.0, 5.0]])
    off = np.array([[30.0, -1.5, 0.0, 5.0], [30.0, 1.5 * LANE - 0.5, 0.0, 5.0], [102.0, 0.0, 0.0, 5.0]])
    assert not collision_mask(sc, free, include_moving=False).any()
    assert collision_mask(sc, off, include_moving=False).all()


def test_circle_static_obstacle_is_covered(road):
    d = commonroad_to_dict(road, circle_sides=12)
    (poly,) = d["static_obstacles"]
    assert len(poly) == 12
    p = Polygon(poly)
    circle = Point(60.0, 4.0).buffer(0.8, 256)
    assert p.buffer(1e-9).covers(circle)  # tangent at the edge midpoints, up to rounding
    assert p.area < 1.05 * math.pi * 0.8**2


@pytest.mark.parametrize("end", ["hold", "vanish"])
def test_moving_obstacle_follows_the_recording(road, end):
    sc = load_commonroad(road, obstacle_end=end)
    (obs,) = sc.moving_obstacles
    assert (obs.length, obs.width) == pytest.approx((OBS_LENGTH, OBS_WIDTH))
    t = np.array([0.0, 0.35, 1.0, 2.0])
    expected = np.column_stack([OBS_X0 + OBS_V * t, np.full_like(t, LANE), np.zeros_like(t)])
    assert obs.pose_at(t) == pytest.approx(expected, abs=1e-9)
    # the ego placed on the recorded car collides at that time and not 0.5 s later (the car has moved on)
    on_car = np.array([[OBS_X0 + OBS_V * 1.0, LANE, 0.0, 1.0], [OBS_X0 + OBS_V * 1.0, LANE, 0.0, 1.5]])
    assert collision_mask(sc, on_car).tolist() == [True, False]


def test_obstacle_end_hold_keeps_the_last_pose(road):
    (obs,) = load_commonroad(road, obstacle_end="hold").moving_obstacles
    last = OBS_X0 + OBS_V * OBS_STEPS * DT
    assert obs.pose_at([2.0 + VANISH_DT * 10, 10.0]) == pytest.approx(np.array([[last, LANE, 0.0]] * 2))


def test_obstacle_end_vanish_leaves_the_map(road):
    sc = load_commonroad(road, obstacle_end="vanish")
    (obs,) = sc.moving_obstacles
    xmin, ymin, xmax, ymax = sc.bounds
    after = obs.pose_at([2.0 + 2 * VANISH_DT, 10.0])
    outside = (
        (after[:, 0] < xmin - 100)
        | (after[:, 0] > xmax + 100)
        | (after[:, 1] < ymin - 100)
        | (after[:, 1] > ymax + 100)
    )
    assert outside.all()
    # where the car stood at its last sample, the ego is free once the car is gone
    last = OBS_X0 + OBS_V * OBS_STEPS * DT
    poses = np.array([[last, LANE, 0.0, 2.0], [last, LANE, 0.0, 2.5]])
    assert collision_mask(sc, poses).tolist() == [True, False]


def test_late_obstacle_vanish_is_absent_before_its_first_state(tmp_path):
    path = write_road(tmp_path, obstacle_start_step=10)
    (held,) = load_commonroad(path, obstacle_end="hold").moving_obstacles
    (late,) = load_commonroad(path, obstacle_end="vanish").moving_obstacles
    assert held.pose_at([0.0])[0] == pytest.approx([OBS_X0, LANE, 0.0])
    assert late.pose_at([1.0, 1.5])[:, 0] == pytest.approx([OBS_X0, OBS_X0 + 5.0])
    far = late.pose_at([0.0, 1.0 - 2 * VANISH_DT])
    assert np.all(np.hypot(far[:, 0] - OBS_X0, far[:, 1] - LANE) > 1000.0)


def test_goal_heading_rules(tmp_path):
    # no orientation: the lane direction at the goal centre, not the start->goal heading atan2(3.5, 70)
    sc = load_commonroad(write_road(tmp_path, goal=_goal_state(orientation=None)))
    assert sc.goal.theta == pytest.approx(0.0)
    # the lane direction inside the interval wins over the midpoint 0.15
    sc = load_commonroad(write_road(tmp_path, goal=_goal_state(orientation=(-0.2, 0.5))))
    assert sc.goal.theta == pytest.approx(0.0)


def test_lanelet_goal_is_the_lanelet_centre(tmp_path):
    sc = load_commonroad(write_road(tmp_path, lanelet_goal=True))
    assert (sc.goal.x, sc.goal.y, sc.goal.theta) == pytest.approx((50.0, LANE, 0.0))


def test_desired_speed_when_standing(tmp_path):
    sc = load_commonroad(write_road(tmp_path, v0=0.0, goal=_goal_state(velocity=(4.0, 6.0))))
    assert sc.ego.desired_speed == pytest.approx(5.0)
    sc = load_commonroad(write_road(tmp_path, v0=0.0))
    assert sc.ego.desired_speed == pytest.approx(40.0 / 3.6)


def test_goal_without_position_is_an_error(tmp_path):
    path = write_road(tmp_path, goal=_goal_state(position=False))
    with pytest.raises(ValueError, match="no position"):
        load_commonroad(path)


def test_bad_options_are_errors(road):
    with pytest.raises(ValueError, match="obstacle_end"):
        load_commonroad(road, obstacle_end="freeze")
    with pytest.raises(ValueError, match="planning problem 5"):
        load_commonroad(road, planning_problem_id=5)
    with pytest.raises(ValueError, match="ego has unknown"):
        load_commonroad(road, ego={"mass": 1500.0})


def test_start_on_a_recorded_car_is_reported_as_a_data_problem(tmp_path):
    # the recorded car is 3 m ahead of the ego's centre in the ego's lane at t = 0: the rectangles overlap
    path = write_road(tmp_path, obs_x0=13.0, obs_y=0.0)
    with pytest.raises(ValueError, match=r"moving:0.*problem of the CommonRoad data.*ids = \[42\]"):
        load_commonroad(path)


def test_hole_free_pieces_keep_the_hole_out():
    ring = box(0.0, 0.0, 10.0, 10.0).difference(box(4.0, 4.0, 6.0, 6.0)).difference(box(7.0, 1.0, 8.0, 2.0))
    pieces = hole_free_pieces(ring)
    assert all(not p.interiors for p in pieces)
    assert unary_union(pieces).symmetric_difference(ring).area < 1e-9


def test_astar_initial_path_on_the_converted_road(road):
    sc = load_commonroad(road)
    traj = astar_trajectory(sc, n_poses=40)
    assert check_trajectory(sc, traj, include_moving=False).collision_free
    assert traj.poses[-1, :2] == pytest.approx([sc.goal.x, sc.goal.y])
    # the road is straight: the path stays on it and is hardly longer than the straight line (70.1 m)
    assert 70.0 < traj.length < 75.0


def test_goal_reached_time_uses_the_commonroad_goal_region(tmp_path):
    # goal: rectangle x in [75, 85], y in [2, 5], heading in [0.1, 0.3], time steps 10..100 (1 s..10 s)
    _, info = load_commonroad_with_info(write_road(tmp_path))
    x, y = np.linspace(10.0, 80.0, 71), np.linspace(0.0, 3.5, 71)

    def drive(theta: float, duration: float) -> Trajectory:
        return Trajectory(x, y, np.full_like(x, theta), np.linspace(0.0, duration, 71))

    # x = 75 m is reached at 65/70 of the duration; the first 0.1 s time step inside the rectangle
    assert goal_reached_time(info, drive(0.2, 7.0)) == pytest.approx(6.5, abs=0.1 + 1e-9)
    assert goal_reached_time(info, drive(0.05, 7.0)) is None  # heading outside [0.1, 0.3]
    assert goal_reached_time(info, drive(0.2, 20.0)) is None  # arrives at 18.6 s, after step 100


def test_plan_ipopt_end_to_end_avoids_the_recorded_car(tmp_path):
    # the ego (20 m/s) starts 20 m behind the recorded car (10 m/s) in its own lane: the A* start,
    # timed at the desired speed, runs into the car at t = 1.54 s, before its recording ends (2 s)
    sc, info = load_commonroad_with_info(write_road(tmp_path, v0=20.0, obs_x0=30.0, obs_y=0.0))
    assert info["obstacle_ids"] == [42]
    result = plan(sc, method="ipopt", seed=0)
    start_check = check_trajectory(sc, result.initial)
    assert not start_check.collision_free and start_check.first_collision["what"] == "moving:0"
    assert 1.0 < start_check.first_collision["t"] < 2.0
    assert result.success and result.status == "solved"
    # the planner's verdict is re-derived here from the exact geometry, more finely densified
    report = check_trajectory(sc, result.trajectory, max_ds=0.05, max_dt=0.01)
    assert report.collision_free and report.min_clearance_moving > 0.0
    assert report.min_clearance_static > 0.0  # the circle in lane 2 and the road edges
    end = result.trajectory.poses[-1, :3]
    assert end == pytest.approx([sc.goal.x, sc.goal.y, sc.goal.theta], abs=1e-6)
    assert result.metrics["max_curvature"] <= sc.ego.max_curvature * 1.05
    # and the plan satisfies the CommonRoad goal itself (shape, heading interval, time window)
    assert goal_reached_time(info, result.trajectory) is not None
