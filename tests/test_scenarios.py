"""random_city: headings that agree with the lane and the route, hard cases, reproducibility, input checks."""

import math

import numpy as np
import pytest

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.initial_path import initial_trajectory
from dnfomp_nlp.scenario import Scenario
from dnfomp_nlp.scenarios import LANE_OFFSET, heading_disagreement, random_city


def _lane_ok(sc: Scenario, pose) -> bool:
    """Right-hand traffic: driving north the car is east of a north-south road's centre line, etc."""
    xs = sorted({float(v) for p in sc.static_obstacles for v in (p[:, 0].min(), p[:, 0].max())})
    ys = sorted({float(v) for p in sc.static_obstacles for v in (p[:, 1].min(), p[:, 1].max())})
    th = pose.theta
    c, s = round(math.cos(th)), round(math.sin(th))
    assert abs(math.cos(th) - c) < 1e-9 and abs(math.sin(th) - s) < 1e-9  # along a road
    edges, coord = (xs, pose.x) if c == 0 else (ys, pose.y)
    # the road around the pose: the block edges on either side of it
    lo = max(e for e in edges if e < coord)
    hi = min(e for e in edges if e > coord)
    centre = 0.5 * (lo + hi)
    right = np.array([s, -c])  # the right-hand side of the heading
    offset = (pose.x - centre) * right[0] if c == 0 else (pose.y - centre) * right[1]
    return math.isclose(offset, LANE_OFFSET, abs_tol=1e-9)


@pytest.mark.slow  # several random_city draws and searches: ~3 s per seed on a free core
@pytest.mark.parametrize("seed", [0, 7])
def test_default_headings_follow_the_lane_and_the_route(seed):
    sc = random_city(seed)
    assert sc.name == f"random_city_{seed}"
    assert _lane_ok(sc, sc.start) and _lane_ok(sc, sc.goal)
    for route in (astar_trajectory(sc), initial_trajectory(sc)):
        d_start, d_goal = heading_disagreement(route, sc.start.theta, sc.goal.theta)
        assert d_start <= math.radians(100.0) and d_goal <= math.radians(100.0)  # never a turn back
        assert 250.0 <= route.length <= 350.0
        assert check_trajectory(sc, route, include_moving=False).collision_free
        # a timing test: at the desired speed the route hits the car, slower or faster it does not
        assert not check_trajectory(sc, route).collision_free
        v = sc.ego.desired_speed
        slower_or_faster = (route.with_times_at_speed(f * v) for f in (0.6, 0.75, 1.3))
        assert any(check_trajectory(sc, r).collision_free for r in slower_or_faster)
    assert random_city(seed).to_dict() == sc.to_dict()  # the seed alone decides


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 3])
def test_hard_goal_is_behind_the_start(seed):
    sc = random_city(seed, hard=True)
    assert sc.name == f"random_city_hard_{seed}"
    assert _lane_ok(sc, sc.start) and _lane_ok(sc, sc.goal)
    to_goal = np.array([sc.goal.x - sc.start.x, sc.goal.y - sc.start.y])
    heading = np.array([math.cos(sc.start.theta), math.sin(sc.start.theta)])
    assert np.dot(to_goal, heading) < -0.5 * np.hypot(*to_goal)
    # the grid A* turns back in place; the heading-aware path drives on and turns around
    grid = astar_trajectory(sc)
    assert heading_disagreement(grid, sc.start.theta, sc.goal.theta)[0] > math.radians(120.0)
    route = initial_trajectory(sc)
    assert check_trajectory(sc, route, include_moving=False).collision_free
    step = np.array([route.x[1] - route.x[0], route.y[1] - route.y[0]])
    assert np.dot(step, heading) > 0.95 * np.hypot(*step)  # it leaves along its heading
    assert not check_trajectory(sc, route).collision_free
    assert random_city(seed, hard=True).to_dict() == sc.to_dict()
    assert random_city(seed).to_dict() != sc.to_dict()


@pytest.mark.parametrize("bad", [None, "3", 1.5, True, np.bool_(False), [3]])
def test_seed_must_be_an_integer(bad):
    with pytest.raises((TypeError, ValueError), match="seed"):
        random_city(bad)


def test_seed_and_hard_checks():
    with pytest.raises(ValueError, match="seed"):
        random_city(-1)
    with pytest.raises(TypeError, match="hard"):
        random_city(0, hard="yes")
    assert random_city(np.int64(2)).to_dict() == random_city(2).to_dict()
