"""CommonRoad -> Scenario: small scenarios written with commonroad-io itself (2024.3 or 2026.1), read back."""

import logging
import math

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad")
torch.set_num_threads(1)

from commonroad.scenario.state import CustomState  # noqa: E402
from commonroad_files import (  # noqa: E402
    DT,
    LANE,
    OBS_LENGTH,
    OBS_STEPS,
    OBS_V,
    OBS_WIDTH,
    OBS_X0,
    ROAD_LENGTH,
    goal_state,
    write_road,
)
from shapely.geometry import Point, Polygon, box  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

from dnfomp_nlp.astar import astar_trajectory  # noqa: E402
from dnfomp_nlp.commonroad import (  # noqa: E402
    commonroad_to_dict,
    goal_reached_time,
    hole_free_pieces,
    largest_box,
    load_commonroad,
    load_commonroad_with_info,
    vehicle_parameters,
)
from dnfomp_nlp.commonroad.loader import DEFAULT_DESIRED_SPEED, START_MARGIN  # noqa: E402
from dnfomp_nlp.geometry import check_trajectory, collision_mask, rectangle_corners  # noqa: E402
from dnfomp_nlp.scenario import Scenario, load_scenario  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402


@pytest.fixture
def road(tmp_path):
    return write_road(tmp_path)


def _is_reached(info, x, y, theta, v, k):
    state = CustomState(
        time_step=int(k), position=np.array([x, y]), orientation=float(theta), velocity=float(v)
    )
    return bool(info["goal_region"].is_reached(state))


def test_road_converts_into_the_whole_planning_problem(road):
    sc, info = load_commonroad_with_info(road)
    assert isinstance(sc, Scenario)
    assert (sc.start.x, sc.start.y, sc.start.theta, sc.start.v) == pytest.approx((10.0, 0.0, 0.0, 10.0))
    assert sc.time_step == pytest.approx(DT)
    assert sc.source.endswith("road.xml#100") and info["planning_problem_id"] == 100
    assert not info["several_planning_problems"]
    # goal x in [75, 85], y in [2, 5]; orientation in [0.1, 0.3] (the lane's 0 is outside): midpoint
    assert sc.goal.theta == pytest.approx(0.2)
    assert sc.goal_region.heading_tolerance == pytest.approx(0.09)
    assert sc.goal_region.time == pytest.approx((1.0, 10.0))  # time steps 10..100 at 0.1 s
    assert sc.goal_region.speed is None
    assert sc.bounds == pytest.approx((-5.0, -6.75, 2 * ROAD_LENGTH + 5.0, 10.25))  # road + 5 m


def test_ego_is_the_commonroad_vehicle_type(road):
    sc = load_commonroad(road)
    p = vehicle_parameters(2)  # BMW 320i from commonroad-vehicle-models, not retyped
    e = sc.ego
    assert (e.length, e.width, e.vehicle_type) == (pytest.approx(p.l), pytest.approx(p.w), 2)
    assert e.wheelbase == pytest.approx(p.a + p.b)
    assert e.rear_axle == pytest.approx(p.b)  # KS state position = centre; rear axle b behind it
    assert e.max_curvature == pytest.approx(math.tan(p.steering.max) / (p.a + p.b))
    assert e.max_steering_rate == pytest.approx(p.steering.v_max)
    ford = load_commonroad(road, vehicle_type=1).ego
    assert ford.length == pytest.approx(vehicle_parameters(1).l) and ford.vehicle_type == 1
    with pytest.raises(ValueError, match="vehicle_type"):
        load_commonroad(road, vehicle_type=4)  # the truck needs the trailer model


@pytest.mark.parametrize("shape", ["rect", "circle", "polygon", "group", "lanelets"])
def test_goal_box_lies_inside_the_commonroad_goal(tmp_path, shape):
    if shape == "lanelets":
        path = write_road(tmp_path, lanelet_goal=True)
    else:
        path = write_road(tmp_path, goal=goal_state(shape, orientation=(-0.3, 0.3)))
    sc, info = load_commonroad_with_info(path)
    g, r = sc.goal, sc.goal_region
    assert r.half_length * r.half_width > 1.0  # m^2: a box, not a point
    # every corner of the box, at both ends of the heading tolerance and both ends of the time
    # window, is in the goal by commonroad-io's own test
    corners = rectangle_corners(np.array([g.x]), np.array([g.y]), np.array([g.theta]),
                                2 * r.half_length, 2 * r.half_width)[0]  # fmt: skip
    k_lo, k_hi = (round(t / DT) for t in r.time)
    for x, y in [*corners, (g.x, g.y)]:
        for theta in (g.theta - r.heading_tolerance, g.theta + r.heading_tolerance):
            for k in (k_lo, k_hi):
                assert _is_reached(info, x, y, theta, 5.0, k)
    assert not _is_reached(info, g.x, g.y, g.theta, 5.0, k_hi + 1)
    if shape == "lanelets":
        assert info["goal_kind"] == "lanelets" and info["goal_lanelets"] == [2]
        assert g.theta == pytest.approx(0.0) and r.half_width == pytest.approx(0.5 * LANE - 0.05, abs=0.02)
        assert r.heading_tolerance == pytest.approx(math.pi)  # CommonRoad asks for no orientation
    if shape == "rect":
        assert (r.half_length, r.half_width) == pytest.approx((4.95, 1.45), abs=0.02)


def test_goal_heading_is_the_lane_inside_the_interval(tmp_path):
    sc = load_commonroad(write_road(tmp_path, goal=goal_state(orientation=(-0.2, 0.5))))
    assert sc.goal.theta == pytest.approx(0.0) and sc.goal_region.heading_tolerance == pytest.approx(0.19)
    sc = load_commonroad(write_road(tmp_path, goal=goal_state(orientation=None)))
    assert sc.goal.theta == pytest.approx(0.0) and sc.goal_region.heading_tolerance == pytest.approx(math.pi)


def test_goal_speed_window_and_desired_speed(tmp_path):
    sc = load_commonroad(write_road(tmp_path, goal=goal_state(velocity=(4.0, 6.0)), v0=0.0))
    assert sc.goal_region.speed == pytest.approx((4.0, 6.0))
    assert sc.start.v == 0.0
    assert sc.ego.desired_speed == pytest.approx(6.0)  # 40 km/h (standing start) clipped into [4, 6]
    assert load_commonroad(write_road(tmp_path, v0=0.0)).ego.desired_speed == pytest.approx(
        DEFAULT_DESIRED_SPEED
    )
    # a recorded speed above the goal's interval stays the limit (a lower one would make the start
    # infeasible); the interval binds the arrival
    sc = load_commonroad(write_road(tmp_path, goal=goal_state(velocity=(0.0, 8.0)), v0=10.0))
    assert sc.ego.desired_speed == pytest.approx(10.0) and sc.goal_region.speed == pytest.approx((0.0, 8.0))


def test_time_only_goal_drives_along_the_lanelet_route(tmp_path):
    # goal: only the time steps 0..120 (12 s); ego in lane 1 at 10 m/s, lane 1 continues as lanelet 3
    path = write_road(tmp_path, goal=goal_state(position=None, orientation=None, steps=(0, 120)))
    sc, info = load_commonroad_with_info(path)
    assert info["goal_kind"] == "time-only" and info["route_lanelets"] == [1, 3]
    assert sc.goal_region.time == pytest.approx((0.0, 12.0))
    # the target is where the desired speed gets by the end of the window: 10 m/s x 12 s ahead
    assert (sc.goal.x, sc.goal.y, sc.goal.theta) == pytest.approx((130.0, 0.0, 0.0), abs=1e-6)
    r = sc.goal_region
    assert r.half_length == pytest.approx(60.0)  # at most half the way
    assert r.half_width == pytest.approx(0.5 * LANE - 0.05, abs=0.02)
    assert r.heading_tolerance == pytest.approx(math.pi)
    # the whole box lies on the route's lane
    lane = box(0.0, -0.5 * LANE, 2 * ROAD_LENGTH, 0.5 * LANE)
    assert lane.covers(box(130 - r.half_length, -r.half_width, 130 + r.half_length, r.half_width))
    # a shorter window stays on the first lanelet
    short = write_road(
        tmp_path, goal=goal_state(position=None, orientation=None, steps=(0, 50)), name="s.xml"
    )
    sc, info = load_commonroad_with_info(short)
    assert info["route_lanelets"] == [1] and sc.goal.x == pytest.approx(60.0)


def test_several_planning_problems_plan_the_first_and_say_so(tmp_path, caplog):
    path = write_road(tmp_path, extra_problems=2)
    with caplog.at_level(logging.WARNING, logger="dnfomp_nlp.commonroad"):
        sc, info = load_commonroad_with_info(path)
    assert info["planning_problem_id"] == 100 and info["planning_problem_ids"] == [100, 200, 201]
    assert info["several_planning_problems"] and sc.name.endswith(":100")
    assert any("3 planning problems" in r.getMessage() for r in caplog.records)
    assert load_commonroad(path, planning_problem_id=201).source.endswith("#201")


@pytest.mark.parametrize("end", ["hold", "vanish"])
def test_moving_obstacle_follows_the_recording(road, end):
    sc = load_commonroad(road, obstacle_end=end)
    (obs,) = sc.moving_obstacles
    assert (obs.length, obs.width) == pytest.approx((OBS_LENGTH, OBS_WIDTH))
    t = np.array([0.0, 0.35, 1.0, 2.0])
    expected = np.column_stack([OBS_X0 + OBS_V * t, np.full_like(t, LANE), np.zeros_like(t)])
    assert obs.pose_at(t) == pytest.approx(expected, abs=1e-9)
    on_car = np.array([[OBS_X0 + OBS_V * 1.0, LANE, 0.0, 1.0], [OBS_X0 + OBS_V * 1.0, LANE, 0.0, 1.5]])
    assert collision_mask(sc, on_car).tolist() == [True, False]


def test_obstacle_exists_only_while_recorded(road):
    (held,) = load_commonroad(road, obstacle_end="hold").moving_obstacles
    vanish = load_commonroad(road, obstacle_end="vanish")
    (obs,) = vanish.moving_obstacles
    assert held.always and obs.existence == pytest.approx((0.0, OBS_STEPS * DT))
    last = OBS_X0 + OBS_V * OBS_STEPS * DT
    # where the car stood at its last state, the ego collides then and is free once it is gone
    poses = np.array([[last, LANE, 0.0, 2.0], [last, LANE, 0.0, 2.01]])
    assert collision_mask(vanish, poses).tolist() == [True, False]
    assert collision_mask(load_commonroad(road, obstacle_end="hold"), poses).tolist() == [True, True]


def test_late_obstacle_is_absent_before_its_first_state(tmp_path):
    path = write_road(tmp_path, obstacle_start_step=10)
    (late,) = load_commonroad(path).moving_obstacles
    assert late.existence == pytest.approx((1.0, 3.0))
    sc = load_commonroad(path)
    poses = np.array([[OBS_X0, LANE, 0.0, 0.99], [OBS_X0, LANE, 0.0, 1.0]])
    assert collision_mask(sc, poses).tolist() == [False, True]


def test_start_footprint_off_the_lanelets_is_accepted(tmp_path):
    # the recorded start sits at the very beginning of lanelet 1: its footprint reaches behind it
    path = write_road(tmp_path, start=(1.0, 0.0, 0.0))
    sc, info = load_commonroad_with_info(path)
    assert info["start_off_lanelets"]
    driv = unary_union([Polygon(p) for p in sc.drivable])
    start_fp = Polygon(rectangle_corners(np.array([1.0]), np.array([0.0]), np.array([0.0]), sc.ego.length,
                                         sc.ego.width)[0])  # fmt: skip
    assert driv.covers(start_fp)
    # the road is not widened beyond the start's neighbourhood
    assert not driv.covers(Point(-1.25 - START_MARGIN - 0.1, 0.0))
    assert not driv.covers(Point(-0.5, 3.0 + START_MARGIN))
    assert not load_commonroad_with_info(write_road(tmp_path))[1]["start_off_lanelets"]


def test_drivable_area_is_the_road(road):
    d = commonroad_to_dict(road)
    driv = unary_union([Polygon(p) for p in d["drivable"]])
    road_area = box(0.0, -0.5 * LANE, ROAD_LENGTH, 1.5 * LANE).union(
        box(ROAD_LENGTH, -0.5 * LANE, 2 * ROAD_LENGTH, 0.5 * LANE)
    )
    assert len(d["drivable"]) == 1  # the lanelets merge without slivers between them
    assert driv.symmetric_difference(road_area).area < 1e-6
    sc = Scenario.from_dict(d)
    free = np.array([[30.0, 0.5 * LANE, 0.0, 5.0], [150.0, 0.0, 0.0, 5.0]])
    off = np.array([[30.0, -1.5, 0.0, 5.0], [150.0, 1.5, 0.0, 5.0], [202.0, 0.0, 0.0, 5.0]])
    assert not collision_mask(sc, free, include_moving=False).any()
    assert collision_mask(sc, off, include_moving=False).all()


def test_circle_static_obstacle_is_covered(road):
    d = commonroad_to_dict(road, circle_sides=12)
    (poly,) = d["static_obstacles"]
    assert len(poly) == 12
    p = Polygon(poly)
    assert p.buffer(1e-9).covers(Point(60.0, 4.0).buffer(0.8, 256))
    assert p.area < 1.05 * math.pi * 0.8**2


def test_unreadable_files_are_one_value_error(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<commonRoad><lanelet id='1'>")
    foreign = tmp_path / "page.xml"
    foreign.write_text("<html><body><p>not a scenario</p></body></html>")
    for path, what in ((bad, "malformed XML"), (foreign, "not a readable CommonRoad scenario")):
        with pytest.raises(ValueError, match=what) as err:
            load_commonroad(path)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="does not exist"):
        load_commonroad(tmp_path / "missing.xml")


def test_bad_options_are_errors(road):
    with pytest.raises(ValueError, match="obstacle_end"):
        load_commonroad(road, obstacle_end="freeze")
    with pytest.raises(ValueError, match="planning problem 5"):
        load_commonroad(road, planning_problem_id=5)
    with pytest.raises(ValueError, match="ego has unknown"):
        load_commonroad(road, ego={"mass": 1500.0})


def test_start_on_a_recorded_car_is_reported_as_a_data_problem(tmp_path):
    path = write_road(tmp_path, obs_x0=13.0, obs_y=0.0)
    with pytest.raises(ValueError, match=r"moving:0.*problem of the CommonRoad data.*ids = \[42\]"):
        load_commonroad(path)


def test_load_scenario_dispatches_xml_files(road):
    assert load_scenario(road).goal == load_commonroad(road).goal


def test_largest_box_inside_a_region():
    region = box(75.0, 2.0, 85.0, 5.0)
    assert largest_box(region, 80.0, 3.5, 0.0, margin=0.0) == pytest.approx((5.0, 1.5), abs=1e-6)
    assert largest_box(region, 78.0, 3.5, 0.0, margin=0.0) == pytest.approx((3.0, 1.5), abs=1e-6)
    assert largest_box(region, 90.0, 3.5, 0.0) == (0.0, 0.0)  # outside
    # tilted: the box stays inside, and it is the largest of the boxes of that heading
    hl, hw = largest_box(region, 80.0, 3.5, 0.3, margin=0.0)
    tilted = Polygon(rectangle_corners(np.array([80.0]), np.array([3.5]), np.array([0.3]), 2 * hl, 2 * hw)[0])
    assert region.buffer(1e-6).covers(tilted) and hl * hw > 1.5
    for k in (0.8, 1.25):  # other aspect ratios of the same centre and heading fit worse
        w = hw * k
        lo = hl * hw / w * 1.02
        other = Polygon(
            rectangle_corners(np.array([80.0]), np.array([3.5]), np.array([0.3]), 2 * lo, 2 * w)[0]
        )
        assert not region.covers(other)
    # a disc: the largest inscribed box is the square of half side r / sqrt(2)
    disc = Point(0.0, 0.0).buffer(5.0, 256)
    assert largest_box(disc, 0.0, 0.0, 0.7, margin=0.0) == pytest.approx((3.536, 3.536), rel=0.02)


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
    line = math.hypot(sc.goal.x - sc.start.x, sc.goal.y - sc.start.y)
    assert line <= traj.length < 1.07 * line  # the road is straight: hardly longer than the line


def test_goal_reached_time_uses_the_commonroad_goal_region(road):
    # goal: rectangle x in [75, 85], y in [2, 5], heading in [0.1, 0.3], time steps 10..100
    _, info = load_commonroad_with_info(road)
    x, y = np.linspace(10.0, 80.0, 71), np.linspace(0.0, 3.5, 71)

    def drive(theta: float, duration: float) -> Trajectory:
        return Trajectory(x, y, np.full_like(x, theta), np.linspace(0.0, duration, 71))

    assert goal_reached_time(info, drive(0.2, 7.0)) == pytest.approx(6.5, abs=0.1 + 1e-9)
    assert goal_reached_time(info, drive(0.05, 7.0)) is None  # heading outside [0.1, 0.3]
    assert goal_reached_time(info, drive(0.2, 20.0)) is None  # arrives at 18.6 s, after step 100
