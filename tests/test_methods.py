"""Every registered method runs through plan() on one small scenario; IPOPT and SQP reach the same plan."""

from __future__ import annotations

import numpy as np
import pytest

from dnfomp_nlp.planning import PLAN_STATUSES, plan
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose

#: quick settings per method (the defaults are sized for 300 m city maps)
QUICK = {
    "ipopt": {},
    "sqp_osqp": {},
    "adam": {"iterations": 200, "check_from": 100},
    "nfomp": {"iterations": 200, "check_from": 100},
    "replan": {"solver.iterations": 150, "check_from": 50, "replan.iterations": 50, "replan.interval_s": 3.0},
}


def small_crossing() -> Scenario:
    """A 100 m straight road (y in [0, 14]) with a car crossing it at x = 55 when the ego arrives."""
    walls = [[[0, -10], [120, -10], [120, 0], [0, 0]], [[0, 14], [120, 14], [120, 24], [0, 24]]]
    v = EgoSpec().desired_speed
    t_meet = (55.0 - 10.0) / v
    t = np.arange(0.0, 20.0, 0.5)
    car = MovingObstacle(
        4.9, 1.9, t, np.full(t.size, 55.0), 3.5 + 6.0 * (t - t_meet), np.full(t.size, np.pi / 2)
    )
    return Scenario(
        "small_crossing",
        (0.0, -10.0, 120.0, 24.0),
        walls,
        None,
        EgoSpec(),
        StartGoalPose(10.0, 3.5, 0.0),
        StartGoalPose(100.0, 3.5, 0.0),
        (car,),
    )


@pytest.fixture(scope="module")
def scenario():
    return small_crossing()


@pytest.fixture(scope="module")
def nlp_plans(scenario):
    # the per-scenario field: one NLP for both solvers (the factored model adapts its map offset per
    # round, so the two solvers can end on different rounds' NLPs); the factored model is tested below
    return {m: plan(scenario, m, seed=0, n_poses=30, field_model="scenario") for m in ("ipopt", "sqp_osqp")}


def test_the_desired_speed_start_collides_with_the_car_and_the_default_start_waits(scenario):
    from dnfomp_nlp.geometry import check_trajectory
    from dnfomp_nlp.planning import initial_path

    report = check_trajectory(scenario, initial_path(scenario, 30, avoid_moving=False))
    assert not report.collision_free and report.first_collision["what"] == "moving:0"
    timed = initial_path(scenario, 30)  # the same poses, timed by speed_profile.avoiding_profile
    assert check_trajectory(scenario, timed).collision_free
    assert timed.duration > initial_path(scenario, 30, avoid_moving=False).duration


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(m for m in METHODS if m in QUICK))
def test_every_method_plans_through_plan(method, scenario, nlp_plans):
    r = nlp_plans.get(method) or plan(scenario, method, seed=0, n_poses=30, **QUICK[method])
    assert r.status in PLAN_STATUSES and r.method == method and r.trajectory.n >= 2
    assert (r.status == "solved") == (r.collision_free and not r.goal_misses and r.converged)
    if r.status != "solved":
        assert r.status != "solved" and not r.success
    if method == "nfomp":  # static: blind to the car, so driven at v_e it meets it
        assert r.status == "collides"
    if method in ("ipopt", "sqp_osqp"):
        assert r.status == "solved", (r.status, r.message)
    # adam pins the speed to v_e (the paper's equality): on this narrow road it cannot wait for the car,
    # and its truthful verdict is "collides"; a verdict is all that is asserted for the baselines


def test_ipopt_and_sqp_agree_at_plan_level(nlp_plans):
    a, b = nlp_plans["ipopt"], nlp_plans["sqp_osqp"]
    assert a.status == b.status == "solved"
    # same NLP, same field training (same seed): the same local solution, to the solvers' tolerances
    assert abs(a.objective - b.objective) <= 1e-3 * abs(a.objective)
    assert np.max(np.abs(a.trajectory.poses - b.trajectory.poses)) < 0.05


#: a small, quick map field for tests (the default trains for whole city maps)
TEST_MAP = {
    "factored.map.pool_per_m2": 0,
    "factored.map.uniform_per_m2": 0,
    "factored.map.steps": 300,
    "factored.map.n_boundary_set": 60_000,
    "factored.map.n_uniform_set": 40_000,
    "factored.map.pool_size": 60_000,
    "factored.map.n_heldout": 5_000,
    "factored.map.n_heldout_boundary": 2_000,
}


@pytest.mark.slow
def test_the_factored_field_plans_without_training_per_plan(scenario):
    first = plan(scenario, "ipopt", seed=0, n_poses=30, field_model="factored", **TEST_MAP)
    assert first.extra["field_model"] == "factored"
    assert (
        first.timings.get("map_field_one_off", 0.0) > 0.0
    )  # the first plan on this map trains its map field
    again = plan(scenario, "ipopt", seed=1, n_poses=30, field_model="factored", **TEST_MAP)
    assert "map_field_one_off" not in again.timings and again.timings["field_training"] < 1.0  # cached
    # nothing in the factored plan depends on the seed: the same plan, from the same (cached) NLP
    np.testing.assert_array_equal(first.trajectory.poses, again.trajectory.poses)
    assert again.extra["warm_state"].nlp.cache is first.extra["warm_state"].nlp.cache
    assert first.status in PLAN_STATUSES and (first.status == "solved") == (
        first.collision_free and first.converged
    )
    # distance-like fields (logit ~ -sd / 0.25 m): a gradient out of the car, one clean solve
    assert first.status == "solved"
    # a schedule change is new NLP parameters: a warm replan, no training, verified collision-free
    from dnfomp_nlp.planner import Planner

    planner = Planner(scenario, "ipopt", seed=0, n_poses=30, field_model="factored", **TEST_MAP)
    planner.plan()
    car = scenario.moving_obstacles[0]
    late = [MovingObstacle(car.length, car.width, car.t + 0.5, car.x, car.y, car.theta)]
    moved = planner.replan(moving_obstacles=late)
    assert moved.status == "solved" and moved.timings["field_training"] < 0.1


@pytest.mark.slow
def test_the_papers_relu_field_exported_with_softplus_plans(scenario):
    # the paper's ReLU per-scenario field, evaluated in the NLP with softplus(beta 5) in place of ReLU
    r = plan(scenario, "ipopt", seed=0, n_poses=30, field_model="scenario",
             **{"field.activation": "relu", "loop.smooth_relu": 5.0})
    fn = r.extra["warm_state"].nlp.field_fn
    assert fn.smooth_relu == 5.0 and fn.ev.ff.act.name == "relu~softplus(beta=5)"
    assert r.status == "solved", r.message
    with pytest.raises(ValueError, match="smooth_relu"):
        plan(scenario, "ipopt", seed=0, n_poses=30, **{"loop.smooth_relu": -1.0})


def test_the_factored_penalty_settings_are_checked():
    from dnfomp_nlp.planning import make_config

    assert make_config("ipopt").factored.escape_softplus_beta == 1.0
    for bad in (-1.0, 0.0):
        with pytest.raises(ValueError, match="escape_softplus_beta"):
            make_config("ipopt", {"factored.escape_softplus_beta": bad})
