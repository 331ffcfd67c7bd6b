"""The whole driving problem in the NLP: recorded start speed, goal region (box, heading, time and speed
windows), rear-axle kinematics, a curvature-rate (steering-rate) bound, and one parametric NLP that
serves other starts and goals without a rebuild. Real IPOPT on the conftest road."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import ROAD, moving_disc, straight_start

from formulations import terms
from formulations.ipopt import IpoptConfig, solve
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.ops import NUMPY
from formulations.problem import Weights, residuals

CONFIG = NlpConfig()


def _solve(problem, vy=2.0):
    nlp = build_nlp(problem, Weights(), moving_disc(n_field_points(problem, CONFIG), vy=vy), CONFIG)
    res = solve(nlp, nlp.pack(straight_start(problem)), IpoptConfig())
    assert res.status.converged, res.message
    return nlp, res


def test_one_parametric_nlp_serves_other_starts_goals_and_windows():
    nlp = build_nlp(ROAD, Weights(), moving_disc(n_field_points(ROAD, CONFIG)), CONFIG)
    other = dataclasses.replace(
        ROAD,
        start=(2.0, 1.0, 0.1),
        goal=(55.0, -2.0, -0.1),
        start_speed=5.0,
        time_window=(6.0, 9.0),
        goal_box=(3.0, 1.0, 0.2),
        speed_window=(1.0, 8.0),
    )
    moved = nlp.with_problem(other)
    fresh = build_nlp(other, Weights(), moving_disc(n_field_points(other, CONFIG)), CONFIG)
    z = moved.pack(straight_start(other))
    np.testing.assert_allclose(np.asarray(moved.g(z)).ravel(), np.asarray(fresh.g(z)).ravel(), atol=1e-12)
    assert float(moved.f(z)) == pytest.approx(float(fresh.f(z)), rel=1e-12)
    for a, b in (
        (moved.lbg, fresh.lbg),
        (moved.ubg, fresh.ubg),
        (moved.lbz, fresh.lbz),
        (moved.ubz, fresh.ubz),
    ):
        np.testing.assert_array_equal(a, b)
    assert moved.cache is nlp.cache  # the solver instances carry over
    with pytest.raises(ValueError, match="structure"):
        nlp.with_problem(dataclasses.replace(ROAD, n_poses=ROAD.n_poses + 1))


def test_a_recorded_standstill_start_accelerates_within_the_bound():
    problem = dataclasses.replace(ROAD, start_speed=0.0)
    _, res = _solve(problem)
    x, y, th, t = res.poses.T
    v_first = np.hypot(x[1] - x[0], y[1] - y[0]) / (t[1] - t[0])
    assert v_first <= 0.5 * CONFIG.accel_limit * (t[1] - t[0]) + 1e-6  # from rest at <= 3 m/s^2
    free = _solve(ROAD)[1]
    assert np.hypot(*free.poses[1, :2]) / free.poses[1, 3] > 2 * v_first  # the free start leaves fast


def test_the_plan_ends_in_the_goal_region_inside_its_time_and_speed_windows():
    problem = dataclasses.replace(
        ROAD, goal_box=(4.0, 1.0, 0.1), time_window=(9.0, 10.0), speed_window=(2.0, 4.0)
    )
    _, res = _solve(problem)
    x, y, th, t = res.poses[-1]
    gx, gy, gth = problem.goal
    assert abs(x - gx) <= 4.0 + 1e-6 and abs(y - gy) <= 1.0 + 1e-6 and abs(th - gth) <= 0.1 + 1e-6
    assert 9.0 - 1e-6 <= t <= 10.0 + 1e-6  # late: the free plan arrives after ~5.4 s
    dp = np.hypot(*(res.poses[-1, :2] - res.poses[-2, :2])) / (res.poses[-1, 3] - res.poses[-2, 3])
    assert 2.0 - 1e-6 <= dp <= 4.0 + 1e-6
    assert _solve(ROAD)[1].poses[-1, 3] < 8.0


def test_rear_axle_kinematics_and_the_curvature_rate_bound():
    rate = 0.05  # 1/(m s): a slow steering wheel
    problem = dataclasses.replace(ROAD, rear_axle=1.4, max_curvature_rate=rate)
    nlp, res = _solve(problem)
    assert "curvature_rate" in nlp.g_slices and "curvature_rate" not in _solve(ROAD)[0].g_slices
    r = residuals(res.poses, problem)
    assert r.nonholonomic < 1e-6 and r.curvature < 1e-6 and r.backward < 1e-6  # at the rear axle
    x, y, th, t = res.poses.T
    # the footprint centre itself slips sideways in the swerve (it is 1.4 m ahead of the axle)
    assert np.max(np.abs(terms.nonholonomic_residual(NUMPY, x, y, th))) > 1e-3
    xr, yr = terms.reference_point(NUMPY, x, y, th, 1.4)
    assert np.max(np.abs(terms.curvature_rate(NUMPY, xr, yr, th, t))) <= rate + 1e-6


def test_lateral_acceleration_is_v2_over_r_on_a_circle_and_the_nlp_holds_its_bound():
    # 20 poses on a circle of radius 25 m driven at 10 m/s: kappa v^2 = 4 m/s^2 (chord effects ~1e-3)
    phi = np.linspace(0.0, 1.0, 20)
    x, y, th = 25.0 * np.sin(phi), 25.0 * (1 - np.cos(phi)), phi
    t = 25.0 * phi / 10.0
    np.testing.assert_allclose(terms.lateral_acceleration(NUMPY, x, y, th, t), 4.0, rtol=2e-3)
    # the conftest swerve around the crossing disc: free, then bounded to a third of its peak
    free_nlp, free = _solve(ROAD)
    peak = np.max(np.abs(terms.lateral_acceleration(NUMPY, *free.poses.T)))
    bound = peak / 3.0
    nlp, res = _solve(dataclasses.replace(ROAD, max_lateral_accel=bound))
    assert "lateral_acceleration" in nlp.g_slices and "lateral_acceleration" not in free_nlp.g_slices
    assert np.max(np.abs(terms.lateral_acceleration(NUMPY, *res.poses.T))) <= bound * (1 + 1e-6)
    with pytest.raises(ValueError, match="max_lateral_accel"):
        dataclasses.replace(ROAD, max_lateral_accel=-1.0)
