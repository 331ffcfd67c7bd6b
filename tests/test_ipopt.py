"""IPOPT on small real NLPs with an analytic moving-obstacle field: convergence, failure, warm start."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from formulations.ipopt import IpoptConfig, solve
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.problem import Problem, Weights, residuals
from formulations.status import Status

N = 30
SPEED = 40 / 3.6
ROAD = Problem(
    start=(0.0, 0.0, 0.0),
    goal=(60.0, 3.0, 0.0),
    desired_speed=SPEED,
    max_curvature=0.2,
    bounds=(-5.0, -8.0, 65.0, 8.0),
    n_poses=N,
)


def moving_disc(k: int, x0: float = 30.0, y0: float = -6.0, vy: float = 2.0, radius: float = 3.5):
    """Smooth logit of a disc crossing the road (+y at vy m/s); positive inside the disc."""
    p = ca.SX.sym("P", 4, k)
    d2 = (p[0, :] - x0) ** 2 + (p[1, :] - y0 - vy * p[3, :]) ** 2
    return ca.Function("disc", [p], [4.0 * (1.0 - d2 / radius**2)])


def straight_start(problem: Problem) -> np.ndarray:
    s = np.linspace(0.0, 1.0, problem.n_poses)
    (x0, y0, _), (x1, y1, th1) = problem.start, problem.goal
    x, y = x0 + s * (x1 - x0), y0 + s * (y1 - y0)
    t = s * np.hypot(x1 - x0, y1 - y0) / problem.desired_speed
    return np.c_[x, y, np.full(problem.n_poses, th1), t]


def field_max(nlp, z) -> float:
    g = np.asarray(nlp.g(z)).ravel()
    return float(g[nlp.g_slices["collision"]].max())


@pytest.mark.parametrize("velocity", ["max_speed", "equality"])
def test_converges_feasible(velocity):
    config = NlpConfig(velocity=velocity)
    nlp = build_nlp(ROAD, Weights(), moving_disc(n_field_points(ROAD, config)), config)
    z0 = nlp.pack(straight_start(ROAD))
    assert field_max(nlp, z0) > 0  # the straight start drives through the obstacle
    res = solve(nlp, z0, IpoptConfig())
    assert res.status is Status.SOLVED, res.message
    r = residuals(res.poses, ROAD)
    assert r.nonholonomic < 1e-6
    assert (r.velocity if velocity == "equality" else r.speed_excess) < 1e-6
    assert r.curvature < 1e-6 and r.backward < 1e-6 and r.min_dt > 0
    assert field_max(nlp, res.warm["x"]) <= -1.0 + 1e-6
    np.testing.assert_allclose(res.poses[[0, -1], :3], np.array([ROAD.start, ROAD.goal]))
    assert res.iterations == len(res.trace) - 1
    assert res.trace[-1]["violation"] < 1e-6 and res.trace[-1]["wall_s"] <= res.seconds


def test_wall_is_infeasible_and_returns_the_best_iterate():
    """A field that blocks the whole road at x in [25, 35] for all times: no feasible trajectory."""
    config = NlpConfig()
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
