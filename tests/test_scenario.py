import copy
import json
import math

import numpy as np
import pytest

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import check_scenario, check_trajectory, collision_mask
from dnfomp_nlp.scenario import (
    EgoSpec,
    GoalRegion,
    MovingObstacle,
    Scenario,
    StartGoalPose,
    load_scenario,
    save_scenario,
)
from dnfomp_nlp.scenarios import SCENARIOS, random_city


def _small() -> dict:
    return {
        "name": "small",
        "bounds": [0.0, 0.0, 50.0, 30.0],
        "static_obstacles": [[[20.0, 0.0], [30.0, 0.0], [30.0, 10.0], [20.0, 10.0]]],
        "drivable": [[[0.0, 0.0], [50.0, 0.0], [50.0, 30.0], [0.0, 30.0]]],
        "ego": {"length": 4.9, "width": 1.9, "wheelbase": 2.9, "max_curvature": 0.2, "desired_speed": 11.0},
        "start": {"x": 5.0, "y": 20.0, "theta": 0.0},
        "goal": {"x": 45.0, "y": 20.0, "theta": 0.1},
        "moving_obstacles": [
            {
                "length": 4.0,
                "width": 2.0,
                "trajectory": {
                    "t": [0.0, 2.0, 4.0],
                    "x": [40.0, 40.0, 40.0],
                    "y": [5.0, 15.0, 25.0],
                    "theta": [3.0, -3.0, 1.5],
                },
            }
        ],
    }


def test_json_round_trip_exact(tmp_path):
    d = _small()
    sc = Scenario.from_dict(d)
    assert sc.to_dict() == d
    path = save_scenario(sc, tmp_path / "s.json")
    again = load_scenario(path)
    assert again.to_dict() == d
    for name in SCENARIOS:
        built = load_scenario(name)
        assert Scenario.from_dict(json.loads(json.dumps(built.to_dict()))).to_dict() == built.to_dict()
    no_driv = dict(d)
    del no_driv["drivable"]
    assert "drivable" not in Scenario.from_dict(no_driv).to_dict()


def _broken(edit):
    d = copy.deepcopy(_small())
    edit(d)
    return d


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d.update(extra=1), "unknown keys"),
        (lambda d: d["ego"].update(colour="red"), "unknown keys"),
        (lambda d: d["start"].update(x=float("nan")), "x must be finite"),
        (lambda d: d["bounds"].__setitem__(2, float("inf")), "bounds"),
        (lambda d: d["ego"].update(length=0.0), "ego.length must be positive"),
        (lambda d: d["moving_obstacles"][0].update(width=-1.0), "width must be positive"),
        (lambda d: d["static_obstacles"].append([[0, 0], [1, 1]]), r"static_obstacles\[1\] needs at least 3"),
        (lambda d: d["drivable"].append([[0, 0], [1, 1], [0, 0]]), r"drivable\[1\]"),
        (lambda d: d["moving_obstacles"][0]["trajectory"].update(t=[0.0, 2.0, 2.0]), "strictly increasing"),
        (lambda d: d["moving_obstacles"][0]["trajectory"].update(x=[1.0, 2.0]), "samples"),
        (lambda d: d["start"].update(x=25.0, y=5.0), "start pose .* static"),
        (lambda d: d["goal"].update(x=49.0), "goal pose .* bounds"),
        (lambda d: d["start"].update(x=-10.0), "start pose .* bounds"),
        (
            lambda d: d["moving_obstacles"][0]["trajectory"].update(x=[5.0, 5.0, 5.0], y=[20.0] * 3),
            "start pose .* moving:0",
        ),
        (lambda d: d.update(bounds=[0, 0, -1, 30]), "xmax > xmin"),
        (lambda d: d.update(bounds=[0, 0, 1e6, 30]), "at most"),
        (lambda d: d.pop("goal"), "missing keys"),
        # strict JSON types: a bool or a numeric string is not a number
        (lambda d: d["ego"].update(width=True), "ego.width must be a number, got bool"),
        (lambda d: d["start"].update(x="20"), "x must be a number, got str"),
        (
            lambda d: d["static_obstacles"][0].__setitem__(0, [20.0, True]),
            "static_obstacles.0. must be numbers",
        ),
        (
            lambda d: d["moving_obstacles"][0]["trajectory"].update(t=["0", "2", "4"]),
            "trajectory.t must be numbers",
        ),
        (lambda d: d["start"].update(v=-1.0), "v must be a speed"),
        (lambda d: d["goal"].update(v=3.0), "goal.v is not used"),
        (lambda d: d.update(goal_region={"time": [5.0, 1.0]}), "goal_region.time"),
        (lambda d: d.update(goal_region={"half_length": -1.0}), "goal_region.half_length"),
        (lambda d: d.update(goal_region={"colour": 1}), "unknown keys"),
        (lambda d: d["moving_obstacles"][0].update(existence=[3.0, 1.0]), "existence"),
        (lambda d: d.update(time_step=0.0), "time_step must be positive"),
    ],
)
def test_validation_errors(edit, match):
    with pytest.raises(ValueError, match=match):
        check_scenario(Scenario.from_dict(_broken(edit)))


def test_collisions_are_the_geometry_s_question_not_the_constructor_s():
    # a recorded start in collision is data the constructor accepts; check_scenario (called by plan()
    # and the file loaders) refuses it with the reason
    d = _broken(lambda d: d["start"].update(x=25.0, y=5.0))
    sc = Scenario.from_dict(d)
    with pytest.raises(ValueError, match="start pose .* static"):
        check_scenario(sc)


def test_goal_only_checked_against_static_map():
    # a moving obstacle parked on the goal at t = 0 is fine: the arrival time is free
    d = _broken(lambda d: d["moving_obstacles"][0]["trajectory"].update(x=[45.0] * 3, y=[20.0] * 3))
    assert check_scenario(Scenario.from_dict(d)).name == "small"


def test_optional_fields_round_trip_and_defaults():
    d = _small()
    d["start"]["v"] = 3.5
    d["goal_region"] = {
        "half_length": 2.0,
        "half_width": 1.0,
        "heading_tolerance": 0.2,
        "time": [4.0, 6.0],
        "speed": [0.0, 5.0],
    }
    d["time_step"] = 0.1
    d["source"] = "scenario.xml#1"
    d["ego"].update(rear_axle=1.3, max_steering_rate=0.4, vehicle_type=2)
    d["moving_obstacles"][0]["existence"] = [1.0, None]
    sc = Scenario.from_dict(d)
    assert sc.to_dict() == d
    assert sc.start.v == 3.5 and sc.goal_region.time == (4.0, 6.0) and not sc.goal_region.is_point
    assert sc.moving_obstacles[0].existence == (1.0, math.inf)
    assert sc.ego.max_curvature_rate == pytest.approx(0.4 / 2.9)
    assert sc.horizon_hint() >= 6.0
    # defaults: a point goal at a free time, an obstacle that always exists, the paper's car model
    plain = Scenario.from_dict(_small())
    assert plain.goal_region == GoalRegion() and plain.goal_region.is_point and plain.start.v is None
    assert plain.moving_obstacles[0].always and plain.ego.rear_axle == 0.0
    assert "goal_region" not in plain.to_dict() and "existence" not in plain.to_dict()["moving_obstacles"][0]


def test_obstacle_existence_interval_is_respected_by_the_geometry():
    # an obstacle parked on the ego's path that exists only for 1 <= t <= 2 s
    ob = MovingObstacle(4.0, 2.0, [0.0], [30.0], [20.0], [0.0], existence=(1.0, 2.0))
    sc = Scenario.from_dict(_small()).with_moving_obstacles((ob,))
    poses = np.array([[30.0, 20.0, 0.0, t] for t in (0.5, 1.0, 1.5, 2.0, 2.5)])
    assert collision_mask(sc, poses).tolist() == [False, True, True, True, False]
    assert (
        check_scenario(
            sc.with_moving_obstacles(
                (MovingObstacle(4.0, 2.0, [0.0], [5.0], [20.0], [0.0], existence=(0.5, 9.0)),)
            )
        ).name
        == "small"
    )
    with pytest.raises(ValueError, match="moving:0"):
        check_scenario(sc.with_moving_obstacles((MovingObstacle(4.0, 2.0, [0.0], [5.0], [20.0], [0.0]),)))


def test_scenarios_with_the_same_static_map_share_prepared_geometry():
    from dnfomp_nlp.geometry import _static, static_key

    a = Scenario.from_dict(_small())
    b = a.without_moving_obstacles()
    assert static_key(a) == static_key(b) and _static(a) is _static(b)
    grown = Scenario.from_dict(_broken(lambda d: d["ego"].update(width=2.5)))
    assert static_key(grown) != static_key(a)
    assert StartGoalPose(1.0, 2.0, 0.0).to_dict() == {"x": 1.0, "y": 2.0, "theta": 0.0}


def test_unknown_name_lists_known(tmp_path):
    with pytest.raises(ValueError, match="crossing"):
        load_scenario("nowhere")
    with pytest.raises(ValueError, match="does not exist"):
        load_scenario(tmp_path / "missing.json")


def test_obstacle_interpolation_and_heading_wrap():
    ob = MovingObstacle(4.0, 2.0, [1.0, 3.0], [0.0, 4.0], [0.0, 2.0], [3.0, -3.0])
    p = ob.pose_at(np.array([0.0, 1.0, 2.0, 3.0, 10.0]))
    assert np.allclose(p[:, 0], [0, 0, 2, 4, 4]) and np.allclose(p[:, 1], [0, 0, 1, 2, 2])
    # midway between 3.0 and -3.0 the short way is pi, not 0
    assert math.isclose(abs(p[2, 2]), math.pi, abs_tol=1e-9)
    assert np.allclose(p[[0, 4], 2], [3.0, -3.0])
    # a quarter of the way: 3.0 + 0.25 * (2 pi - 6)
    q = ob.pose_at(np.array([1.5]))[0, 2]
    assert math.isclose(q, 3.0 + 0.25 * (2 * math.pi - 6.0), abs_tol=1e-9)


def test_horizon_and_obstacle_swaps():
    sc = Scenario.from_dict(_small())
    assert sc.horizon_hint() >= 2 * 40.0 / 11.0 - 1e-9
    assert sc.horizon_hint() >= 4.0
    assert sc.without_moving_obstacles().moving_obstacles == ()
    back = sc.without_moving_obstacles().with_moving_obstacles(sc.moving_obstacles)
    assert back.to_dict() == sc.to_dict()
    assert EgoSpec().desired_speed == pytest.approx(40 / 3.6)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_builtin_is_a_real_dynamic_test(name):
    sc = SCENARIOS[name]()
    assert sc.bounds == (0.0, 0.0, 300.0, 300.0) and len(sc.moving_obstacles) == 1
    init = astar_trajectory(sc)
    assert 250.0 <= init.length <= 350.0
    # the A* start is clear of the static map ...
    assert check_trajectory(sc, init, include_moving=False).collision_free
    # ... but driven at the desired speed it hits the moving car ...
    rep = check_trajectory(sc, init)
    assert not rep.collision_free and rep.first_collision["what"] == "moving:0"
    # ... while the same path driven slower or faster avoids it: a feasible plan exists
    v = sc.ego.desired_speed
    assert any(check_trajectory(sc, init.with_times_at_speed(f * v)).collision_free for f in (0.6, 0.75, 1.3))


def test_overpass_obstacle_drives_alongside():
    sc = SCENARIOS["overpass"]()
    ob = sc.moving_obstacles[0]
    p = ob.pose_at(np.array([0.0, 5.0]))
    assert np.allclose(np.diff(p[:, 0]) / 5.0, sc.ego.desired_speed)  # same speed
    assert abs(p[0, 0] - sc.start.x) < sc.ego.length and abs(p[0, 1] - sc.start.y) < 2 * 3.5 + 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_city_valid_and_reproducible(seed):
    sc = random_city(seed)
    assert sc.name == f"random_city_{seed}"
    assert Scenario.from_dict(sc.to_dict()).to_dict() == sc.to_dict()
    init = astar_trajectory(sc)
    assert 250.0 <= init.length <= 350.0
    assert not check_trajectory(sc, init).collision_free
    assert check_trajectory(sc, init, include_moving=False).collision_free
    if seed == 0:
        assert random_city(0).to_dict() == sc.to_dict()
