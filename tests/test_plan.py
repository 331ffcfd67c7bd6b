"""End to end: plan() with the ipopt method on a built-in scenario, verified by the exact geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import dnfomp_nlp.planning as plan_module
from dnfomp_nlp.planners_nlp import resolve_warm

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def crossing_plan():
    return plan_module.plan("crossing", method="ipopt", seed=0)


def test_crossing_is_collision_free_with_tiny_residuals(crossing_plan):
    r = crossing_plan
    assert r.converged and r.collision_free, (r.status, r.message, r.collision.first_collision)
    assert r.residuals["nonholonomic"] < 1e-6
    assert r.residuals["speed_excess"] < 1e-6  # max_speed: the velocity constraint is v <= v_e
    assert r.residuals["curvature"] < 1e-6 and r.residuals["backward"] < 1e-6
    assert r.rounds >= 1 and r.rounds == len(r.extra["rounds"])
    assert {"field_training", "build", "solve", "verification", "total"} <= set(r.timings)
    assert r.trace and all("wall_s" in row for row in r.trace)


def test_warm_resolve_after_a_small_obstacle_change(crossing_plan):
    from dnfomp_nlp.scenario import load_scenario

    scenario = load_scenario("crossing")
    obs = scenario.moving_obstacles[0]
    later = type(obs)(obs.length, obs.width, obs.t + 0.1, obs.x, obs.y, obs.theta)
    moved = scenario.with_moving_obstacles([later])
    out = resolve_warm(crossing_plan, moved)  # a short refine on the new labels, then a warm solve
    assert out.status.converged and out.collision_free, out.result.message
    assert set(out.timings) == {"field_training", "build", "solve", "check", "verification", "total"}
    # the previous plan's field is left as it was
    assert out.state.model is not crossing_plan.extra["warm_state"].model


def test_unknown_method_or_option_raises():
    with pytest.raises(ValueError, match="unknown method"):
        plan_module.plan("crossing", method="no_such_method")
    with pytest.raises(ValueError, match="unknown option"):
        plan_module.plan("crossing", method="ipopt", no_such_option=1)


def test_status_is_the_plan_s_verdict(crossing_plan):
    r = crossing_plan
    assert r.status == "solved" and r.success and r.solver_status in ("solved", "acceptable")
    assert r.goal_misses == []
    # the verdict vocabulary: a colliding plan is never "solved", whatever the solver said
    from formulations.status import Status

    assert plan_module.plan_status(Status.SOLVED, collision_free=False, at_goal=True) == "collides"
    assert plan_module.plan_status(Status.SOLVED, collision_free=True, at_goal=False) == "goal_missed"
    assert plan_module.plan_status(Status.MAX_ITERATIONS, True, True) == "max_iterations"
    assert plan_module.plan_status(Status.NUMERICAL_ERROR, True, True) == "failed"


def test_a_result_pickles_without_its_warm_state(crossing_plan):
    import pickle

    again = pickle.loads(pickle.dumps(crossing_plan))
    assert "warm_state" in crossing_plan.extra and "warm_state" not in again.extra
    assert (again.trajectory.poses == crossing_plan.trajectory.poses).all() and again.status == "solved"


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"scenario": None}, TypeError, "scenario must be a Scenario"),
        ({"scenario": 123}, TypeError, "scenario must be a Scenario"),
        ({"seed": "3"}, TypeError, "seed must be an integer"),
        ({"seed": True}, TypeError, "seed must be an integer"),
        ({"seed": -1}, ValueError, "seed must be in"),
        ({"n_poses": 5000}, ValueError, "n_poses must be in"),
        ({"n_poses": 2}, ValueError, "n_poses must be in"),
        ({"method": 7}, TypeError, "method must be a string"),
        ({"max_iter": "notanumber"}, TypeError, "solver.max_iter must be an integer"),
        ({"max_iter": 1.5}, TypeError, "solver.max_iter must be an integer"),
        ({"tol": float("nan")}, ValueError, "solver.tol must be a number, got NaN"),
        ({"weights": 1}, TypeError, "weights must be a Weights"),
        ({"activation": "banana"}, ValueError, "field.activation"),
        ({"velocity": "fast"}, ValueError, "nlp.velocity"),
    ],
)
def test_bad_arguments_fail_before_any_work(kwargs, error, match):
    args = {"scenario": "crossing", "method": "ipopt", **kwargs}
    with pytest.raises(error, match=match):
        plan_module.plan(**args)


def test_options_take_dotted_paths_and_unique_names():
    c = plan_module.make_config("ipopt", {"solver.max_iter": 50, "n_rounds": 2, "weights": {"time": 3.0}})
    assert (c.solver.max_iter, c.loop.n_rounds, c.weights.time, c.weights.vel) == (50, 2, 3.0, 100.0)
    parsed = plan_module.make_config("ipopt", {"loop.safety_margin": "0.5"}, parse_strings=True)
    assert parsed.loop.safety_margin == 0.5
    # adam's tree has betas in the field trainer and in the optimiser: a bare name must not guess
    with pytest.raises(ValueError, match="ambiguous.*train.betas.*solver.betas"):
        plan_module.make_config("adam", {"betas": [0.9, 0.9]})
    assert plan_module.make_config("adam", {"solver.betas": [0.8, 0.9]}).solver.betas == (0.8, 0.9)


def test_the_initial_path_is_timed_for_the_start_speed_and_the_goal_window():
    import dataclasses

    from test_methods import small_crossing

    from dnfomp_nlp.planning import initial_path
    from dnfomp_nlp.scenario import GoalRegion, StartGoalPose

    base = small_crossing()
    free = initial_path(base, 30)
    early = free.t[-1]  # about 8 s at 40 km/h
    sc = dataclasses.replace(base, start=StartGoalPose(10.0, 3.5, 0.0, v=0.0),
                             goal_region=GoalRegion(time=(early + 10.0, early + 14.0)))
    timed = initial_path(sc, 30)
    assert timed.speeds[0] < 3.0  # it starts from rest (2 m/s^2)
    assert early + 10.0 <= timed.t[-1] <= early + 14.0  # slowed down to arrive inside the window
    np.testing.assert_array_equal(timed.poses[:, :3], free.poses[:, :3])  # the same path, other times


def test_a_goal_heading_on_another_branch_is_met_without_a_loop():
    """A car driving west (heading pi - 0.02) to a goal whose heading is given as -pi + 0.05, the same
    direction on the other branch: the NLP's goal row (theta_N - goal_theta, unwrapped) is set on the
    branch the start path ends on (formulations.problem.goal_on_branch), so IPOPT drives straight
    instead of turning a whole circle; and a replan whose start heading is given wrapped to (-pi, pi]
    stays on the plan's branch."""
    import math

    from small_fields import SMALL_MAP_FIELD

    from dnfomp_nlp.planner import Planner
    from dnfomp_nlp.scenario import EgoSpec, Scenario, StartGoalPose
    from formulations.problem import Problem, goal_on_branch

    problem = Problem((0.0, 0.0, 3.1), (0.0, 0.0, -3.1), 10.0, 0.2, (0.0, 0.0, 1.0, 1.0))
    assert goal_on_branch(problem, 3.12).goal[2] == pytest.approx(2 * math.pi - 3.1)
    assert goal_on_branch(problem, -3.0).goal[2] == -3.1  # already on the branch: unchanged
    sc = Scenario("west", (0.0, -15.0, 100.0, 15.0), [], None, EgoSpec(desired_speed=10.0),
                  StartGoalPose(90.0, 0.0, math.pi - 0.02), StartGoalPose(30.0, 1.0, -math.pi + 0.05), ())
    planner = Planner(sc, "ipopt", seed=0, n_poses=40, **SMALL_MAP_FIELD)
    first = planner.plan()
    assert first.status == "solved", first.message
    # without the branch: two rounds of 200 iterations (IPOPT chasing a whole turn), then a third
    assert first.rounds == 1 and first.iterations < 60, (first.rounds, first.iterations)
    west = np.abs(np.remainder(first.trajectory.theta, 2 * math.pi) - math.pi)
    assert np.max(west) < 0.3 and first.metrics["aol"] * first.metrics["length"] < 0.5  # no loop
    assert first.metrics["length"] < 62.0  # about the 60 m straight line
    x, y, th = (float(v) for v in first.trajectory.at(np.array([1.0]))[0][:3])
    again = planner.replan(start=(x, y, math.remainder(th, 2 * math.pi)), t0=1.0)
    assert again.status == "solved", again.message
    assert again.metrics["aol"] * again.metrics["length"] < 0.5  # less than 0.5 rad of turning in all
