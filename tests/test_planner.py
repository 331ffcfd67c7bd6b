"""Planner: plan, then replan warm from a start advanced along the plan and after a schedule shift."""

from __future__ import annotations

import numpy as np
import pytest
from test_methods import small_crossing

from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.planner import Planner


@pytest.fixture(scope="module")
def planner():
    p = Planner(small_crossing(), "ipopt", seed=0, n_poses=30)
    first = p.plan()
    assert first.status == "solved", first.message
    return p


def test_replan_from_a_start_advanced_along_the_plan(planner):
    first = planner.last
    later = planner.replan(t0=1.0)
    assert later.status == "solved" and later.trajectory.t[0] == pytest.approx(1.0)
    # it starts where the first plan was at t = 1 s, and is verified on the scenario's clock
    np.testing.assert_allclose(
        later.trajectory.poses[0, :3], first.trajectory.at(np.array([1.0]))[0, :3], atol=1e-9
    )
    assert check_trajectory(planner.scenario, later.trajectory).collision_free == later.collision_free
    assert later.goal_misses == [] and later.extra["t0"] == 1.0
    # the same NLP and solver instance: no rebuild, only new parameters
    assert later.extra["warm_state"].nlp.cache is first.extra["warm_state"].nlp.cache


def test_replan_after_the_car_is_half_a_second_late():
    p = Planner(small_crossing(), "ipopt", seed=0, n_poses=30)
    p.plan()
    car = p.scenario.moving_obstacles[0]
    late = type(car)(car.length, car.width, car.t + 0.5, car.x, car.y, car.theta)
    moved = p.replan(moving_obstacles=[late])
    assert moved.status == "solved", moved.message
    assert check_trajectory(p.scenario, moved.trajectory).collision_free
    assert p.scenario.moving_obstacles[0] is late


def test_replan_needs_a_plan_and_sane_arguments():
    p = Planner(small_crossing(), "ipopt", seed=0, n_poses=30)
    with pytest.raises(ValueError, match="plan first"):
        p.replan()
    p.plan()
    with pytest.raises(ValueError, match="t0 must be"):
        p.replan(t0=-1.0)
    with pytest.raises(TypeError, match="start must be"):
        p.replan(start=("a", 0, 0))
    with pytest.raises(TypeError, match="MovingObstacle"):
        p.replan(moving_obstacles=[1])
    with pytest.raises(ValueError, match="nothing is left"):
        p.replan(t0=1e3)
