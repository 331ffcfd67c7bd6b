"""IPOPT on small real NLPs with an analytic moving-obstacle field: convergence, failure, warm start."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import ROAD, ROAD_POSES, TIGHT_IPOPT, moving_disc, straight_start

from formulations.ipopt import IpoptConfig, recorded_iterates, solve
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.problem import Weights, residuals
from formulations.status import Status

N = ROAD_POSES
CONSTRAINT = NlpConfig(collision="constraint")  # these tests read the field's rows of g


def field_max(nlp, z) -> float:
    g = np.asarray(nlp.g(z)).ravel()
    return float(g[nlp.g_slices["collision"]].max())


@pytest.mark.parametrize("velocity", ["max_speed", "equality"])
def test_converges_feasible(velocity):
    config = NlpConfig(velocity=velocity, collision="constraint")
    nlp = build_nlp(ROAD, Weights(), moving_disc(n_field_points(ROAD, config)), config)
    z0 = nlp.pack(straight_start(ROAD))
    assert field_max(nlp, z0) > 0  # the straight start drives through the obstacle
    res = solve(nlp, z0, IpoptConfig())
    assert res.status.converged, res.message
    r = residuals(res.poses, ROAD)
    assert r.nonholonomic < 1e-6
    assert (r.velocity if velocity == "equality" else r.speed_excess) < 1e-6
    assert r.curvature < 1e-6 and r.backward < 1e-6 and r.min_dt > 0
    assert field_max(nlp, res.warm["x"]) <= -1.0 + 1e-6
    np.testing.assert_allclose(res.poses[[0, -1], :3], np.array([ROAD.start, ROAD.goal]), atol=1e-8)
    assert res.iterations == len(res.trace) - 1
    # the true violation of g's bounds; the trace's is IPOPT's inf_pr, which also counts the gap between
    # an inequality and its slack (up to 2e-4 here at an "acceptable" stop, with g itself within 1e-12)
    assert res.extra["violation"] < 1e-8 and res.trace[-1]["wall_s"] <= res.seconds
    # CasADi's clocks of the function evaluations: a part of the solve, at least one call per iteration
    assert 0.0 < res.extra["evaluation_s"] < res.seconds
    # every iterate recorded, iteration 0 (the start) first and the solution last, at increasing times
    times, points = recorded_iterates(nlp, IpoptConfig(), warm=False)
    assert len(points) == len(times) == res.iterations + 1 and np.all(np.diff(times) >= 0)
    np.testing.assert_allclose(points[0], np.clip(z0, nlp.lbz, nlp.ubz))
    np.testing.assert_allclose(points[-1], res.warm["x"])
    assert recorded_iterates(nlp, IpoptConfig(max_iter=7), warm=False) == ([], [])  # never solved


@pytest.mark.parametrize("velocity", ["max_speed", "equality"])
def test_the_default_stop_is_within_1e_4_of_ipopts_tight_one(velocity):
    """The planner's looser optimality stop gives the same plan to well under a part in 1e4 of its
    objective, with the constraints met as tightly, in no more iterations."""
    config = NlpConfig(velocity=velocity, collision="constraint")
    nlp = build_nlp(ROAD, Weights(), moving_disc(n_field_points(ROAD, config)), config)
    z0 = nlp.pack(straight_start(ROAD))
    tight, loose = solve(nlp, z0, TIGHT_IPOPT), solve(nlp, z0, IpoptConfig())
    assert tight.status is Status.SOLVED, tight.message
    assert loose.status.converged and loose.iterations <= tight.iterations
    assert loose.objective == pytest.approx(tight.objective, rel=1e-4)
    assert loose.extra["violation"] < 1e-8
    np.testing.assert_allclose(loose.poses, tight.poses, atol=0.05)


def test_wall_is_infeasible_and_returns_the_best_iterate():
    """A field that blocks the whole road at x in [25, 35] for all times: no feasible trajectory."""
    config = CONSTRAINT
    k = n_field_points(ROAD, config)
    p = ca.SX.sym("P", 4, k)
    wall = ca.Function("wall", [p], [3.0 - ((p[0, :] - 30.0) / 5.0) ** 2])
    nlp = build_nlp(ROAD, Weights(), wall, config)
    res = solve(nlp, nlp.pack(straight_start(ROAD)), IpoptConfig(max_iter=200))
    assert not res.status.converged
    assert res.status in (Status.INFEASIBLE, Status.MAX_ITERATIONS, Status.NUMERICAL_ERROR)
    assert np.all(np.isfinite(res.poses)) and res.poses.shape == (N, 4)
    assert res.extra["violation"] > 1e-3


def test_warm_start_after_an_obstacle_change_takes_fewer_iterations():
    config = NlpConfig()
    k = n_field_points(ROAD, config)
    first = build_nlp(ROAD, Weights(), moving_disc(k), config)
    res = solve(first, first.pack(straight_start(ROAD)), IpoptConfig())
    assert res.status.converged
    moved = build_nlp(ROAD, Weights(), moving_disc(k, vy=2.2), config)
    cold = solve(moved, moved.pack(straight_start(ROAD)), IpoptConfig())
    warm = solve(moved, None, IpoptConfig(), warm=res.warm)
    assert cold.status.converged and warm.status.converged
    assert warm.extra["warm_started"]
    assert warm.iterations < cold.iterations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-3)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="hessian"):
        IpoptConfig(hessian="bfgs")
    nlp = build_nlp(ROAD, Weights(), None, NlpConfig(collision="none"))
    with pytest.raises(ValueError, match="entries"):
        solve(nlp, np.zeros(3))
