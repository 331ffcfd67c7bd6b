"""Shared test problems: a small road NLP with an analytic moving obstacle (IPOPT, SQP and NLP tests)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from formulations.ipopt import IpoptConfig
from formulations.problem import Problem

torch.set_num_threads(1)


def pytest_configure(config):
    """Fields trained by the tests go to a cache of this session, not the user's."""
    import os
    import tempfile

    os.environ.setdefault("DNFOMP_CACHE_DIR", tempfile.mkdtemp(prefix="dnfomp-test-cache-"))

ROAD_POSES = 30
SPEED = 40 / 3.6
#: a 60 m road, 16 m wide, from (0, 0) heading east to (60, 3)
ROAD = Problem(
    start=(0.0, 0.0, 0.0),
    goal=(60.0, 3.0, 0.0),
    desired_speed=SPEED,
    max_curvature=0.2,
    bounds=(-5.0, -8.0, 65.0, 8.0),
    n_poses=ROAD_POSES,
)


#: IPOPT's own optimality stop (tol 1e-8, acceptable 1e-6 for 15 iterations), for reference solutions
#: that other solvers are compared with to 1e-6; the planner's default stops earlier
TIGHT_IPOPT = IpoptConfig(tol=1e-8, acceptable_tol=1e-6, acceptable_iter=15)


def moving_disc(k: int, vy: float = 2.0, x0: float = 30.0, y0: float = -6.0, radius: float = 3.5):
    """Smooth logit of a disc crossing the road (+y at vy m/s), positive inside: 4 x k -> 1 x k Function."""
    p = ca.SX.sym("P", 4, k)
    d2 = (p[0, :] - x0) ** 2 + (p[1, :] - y0 - vy * p[3, :]) ** 2
    return ca.Function("disc", [p], [4.0 * (1.0 - d2 / radius**2)])


def straight_start(problem: Problem) -> np.ndarray:
    """(N, 4) poses on the straight line from start to goal at the desired speed, goal heading."""
    s = np.linspace(0.0, 1.0, problem.n_poses)
    (x0, y0, _), (x1, y1, th1) = problem.start, problem.goal
    t = s * np.hypot(x1 - x0, y1 - y0) / problem.desired_speed
    return np.c_[x0 + s * (x1 - x0), y0 + s * (y1 - y0), np.full(problem.n_poses, th1), t]


@pytest.fixture
def road() -> Problem:
    return ROAD
