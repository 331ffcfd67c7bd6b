"""End to end: plan() with the ipopt method on a built-in scenario, verified by the exact geometry."""

from __future__ import annotations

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
    assert set(out.timings) == {"field_training", "build", "solve", "verification", "total"}
    # the previous plan's field is left as it was
    assert out.state.model is not crossing_plan.extra["warm_state"].model


def test_unknown_method_or_option_raises():
    with pytest.raises(ValueError, match="unknown method"):
        plan_module.plan("crossing", method="no_such_method")
    with pytest.raises(ValueError, match="unknown option"):
        plan_module.plan("crossing", method="ipopt", no_such_option=1)
