"""Problem, Weights, residuals and the status vocabulary (formulations.problem / formulations.status)."""


import numpy as np
import pytest

from formulations.problem import Problem, residuals, trajectory_cost
from formulations.status import Status, from_ipopt


def _problem(n=20, v=10.0):
    return Problem(start=(0.0, 0.0, 0.0), goal=(100.0, 0.0, 0.0), desired_speed=v, max_curvature=0.2,
                   bounds=(-10.0, -10.0, 110.0, 10.0), n_poses=n)


def _straight(n=20, v=10.0, length=100.0):
    x = np.linspace(0.0, length, n)
    return np.stack([x, np.zeros(n), np.zeros(n), x / v], axis=1)


def test_straight_line_at_desired_speed_has_zero_residuals():
    r = residuals(_straight(), _problem())
    assert r.nonholonomic == pytest.approx(0.0, abs=1e-12)
    assert r.velocity == pytest.approx(0.0, abs=1e-6)  # eps inside the square root
    assert r.speed_excess == pytest.approx(0.0, abs=1e-6)
    assert r.curvature == 0.0 and r.backward == 0.0
    assert r.min_dt == pytest.approx(100.0 / 19 / 10.0)


def test_sideways_slip_and_speeding_show_in_residuals():
    p = _straight()
    p[5, 1] = 1.0  # a 1 m sideways kink: segments 4 and 5 slip
    p[:, 3] *= 0.5  # twice the desired speed
    r = residuals(p, _problem())
    assert r.nonholonomic > 0.5
    assert r.speed_excess == pytest.approx(100.0 / 19 * 0.5 * 1.0, rel=0.1)
    assert r.velocity > 2.0


def test_driving_backwards_is_reported():
    p = _straight()
    p[:, 2] = np.pi  # heading opposite to the motion
    assert residuals(p, _problem()).backward > 5.0


def test_trajectory_cost_is_smallest_for_the_uniform_straight_line():
    base = trajectory_cost(_straight(), _problem())
    bent = _straight()
    bent[8:12, 1] = 2.0
    assert trajectory_cost(bent, _problem()) > base
    # L_dist of a uniform straight line: 19 segments of (100/19)^2, weight 50.
    expected = 50 * 19 * (100 / 19) ** 2 + 100 * np.mean(np.diff(_straight()[:, 3]) ** 2)
    assert base == pytest.approx(expected, rel=1e-6)


def test_problem_validation():
    with pytest.raises(ValueError, match="n_poses"):
        _problem(n=2)
    with pytest.raises(ValueError, match="desired_speed"):
        _problem(v=0.0)


def test_status_mapping():
    assert from_ipopt("Solve_Succeeded") is Status.SOLVED and Status.SOLVED.converged
    assert from_ipopt("Maximum_Iterations_Exceeded") is Status.MAX_ITERATIONS
    assert not Status.MAX_ITERATIONS.converged
    assert from_ipopt("something new") is Status.FAILED
