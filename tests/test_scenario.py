import copy
import json
import math

import numpy as np
import pytest

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, load_scenario, save_scenario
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
            {"length": 4.0, "width": 2.0,
             "trajectory": {"t": [0.0, 2.0, 4.0], "x": [40.0, 40.0, 40.0], "y": [5.0, 15.0, 25.0],
                            "theta": [3.0, -3.0, 1.5]}}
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
        (lambda d: d["moving_obstacles"][0]["trajectory"].update(x=[5.0, 5.0, 5.0], y=[20.0] * 3),
         "start pose .* moving:0"),
        (lambda d: d.update(bounds=[0, 0, -1, 30]), "xmax > xmin"),
        (lambda d: d.pop("goal"), "missing keys"),
    ],
)
def test_validation_errors(edit, match):
    with pytest.raises(ValueError, match=match):
        Scenario.from_dict(_broken(edit))


def test_goal_only_checked_against_static_map():
    # a moving obstacle parked on the goal at t = 0 is fine: the arrival time is free
    d = _broken(lambda d: d["moving_obstacles"][0]["trajectory"].update(x=[45.0] * 3, y=[20.0] * 3))
    Scenario.from_dict(d)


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
