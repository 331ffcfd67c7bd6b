"""The cost terms are written once: numpy, torch and CasADi agree, and autograd matches finite differences.

Random trajectories (float64) include headings that cross +-pi, so that the wrapped differences are
exercised where a naive difference would jump by 2 pi.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
import pytest
import torch

from formulations import terms
from formulations.ops import CASADI, NUMPY, TORCH, Ops, ops_for

torch.set_num_threads(1)

N = 9
SPEED = 11.1
BOUNDS = (0.0, -2.0, 8.0, 6.0)


def random_trajectory(seed: int, cross_pi: bool) -> dict[str, np.ndarray]:
    """N poses roughly along a line with noise; ``cross_pi`` centres headings on pi so they wrap."""
    rng = np.random.default_rng(seed)
    base = np.pi if cross_pi else rng.uniform(-1.0, 1.0)
    theta = base + np.cumsum(rng.normal(0.0, 0.15, N))
    theta = (theta + np.pi) % (2 * np.pi) - np.pi  # stored wrapped: the +-pi jump is in the data
    return {
        "x": np.cumsum(rng.uniform(0.3, 1.5, N)) + rng.normal(0.0, 0.2, N) - 1.0,
        "y": rng.normal(0.0, 1.5, N) + 2.0,
        "theta": theta,
        "t": np.cumsum(rng.uniform(0.05, 0.2, N)),
        "u": rng.uniform(0.0, 1.0, N - 1),
        "lam": rng.normal(0.0, 1.0, N - 1),
        "logits": rng.normal(0.0, 2.0, N - 1),
    }


# Every term as a function of (ops, x, y, theta, t, extras): extras are fixed data (u, multipliers).
def _segment_points_flat(o: Ops, x, y, th, t, d):
    return o.concat(list(terms.segment_points(o, x, y, th, t, d["u"])))


TERMS: dict[str, Callable] = {
    "heading_steps": lambda o, x, y, th, t, d: terms.heading_steps(o, th),
    "mean_heading": lambda o, x, y, th, t, d: terms.mean_heading(o, th),
    "smoothness": lambda o, x, y, th, t, d: terms.smoothness(o, x, y, th, 5.0),
    "nonholonomic_residual": lambda o, x, y, th, t, d: terms.nonholonomic_residual(o, x, y, th),
    "forward_progress": lambda o, x, y, th, t, d: terms.forward_progress(o, x, y, th),
    "step_length": lambda o, x, y, th, t, d: terms.step_length(o, x, y, th),
    "velocity_residual": lambda o, x, y, th, t, d: terms.velocity_residual(o, x, y, th, t, SPEED),
    "velocity_residual_xy": lambda o, x, y, th, t, d: terms.velocity_residual(o, x, y, th, t, SPEED, False),
    "speed_margin": lambda o, x, y, th, t, d: terms.speed_margin(o, x, y, t, SPEED),
    "curvature_margin": lambda o, x, y, th, t, d: terms.curvature_margin(o, x, y, th, 0.2),
    "time_regularisation": lambda o, x, y, th, t, d: terms.time_regularisation(o, t),
    "velocity_loss": lambda o, x, y, th, t, d: terms.velocity_loss(
        o, terms.velocity_residual(o, x, y, th, t, SPEED), d["lam"]
    ),
    "velocity_loss_plain": lambda o, x, y, th, t, d: terms.velocity_loss(
        o, terms.velocity_residual(o, x, y, th, t, SPEED)
    ),
    "constraint_loss": lambda o, x, y, th, t, d: terms.constraint_loss(
        o, terms.nonholonomic_residual(o, x, y, th), d["lam"], 100.0
    ),
    "hinge_squared_curvature": lambda o, x, y, th, t, d: terms.hinge_squared(
        o, terms.curvature_margin(o, x, y, th, 0.2)
    ),
    "hinge_squared_backward": lambda o, x, y, th, t, d: terms.hinge_squared(
        o, terms.forward_progress(o, x, y, th)
    ),
    "bounds_excess": lambda o, x, y, th, t, d: terms.bounds_excess(o, x, y, BOUNDS),
    "segment_points": _segment_points_flat,
    # the collision term on logits that depend on the poses through a smooth stand-in field
    "collision_penalty": lambda o, x, y, th, t, d: terms.collision_penalty(
        o, d["logits"] + o.sin(x[:-1]) * y[1:] - th[:-1] * 0.3 + t[1:], 10.0
    ),
}

CASES = [(seed, cross) for seed in range(3) for cross in (False, True)]


def _numpy_value(name: str, traj: dict) -> np.ndarray:
    return np.atleast_1d(
        np.asarray(TERMS[name](NUMPY, traj["x"], traj["y"], traj["theta"], traj["t"], traj), dtype=float)
    )


def _torch_value(name: str, traj: dict) -> np.ndarray:
    data = {k: torch.tensor(v, dtype=torch.float64) for k, v in traj.items()}
    out = TERMS[name](TORCH, data["x"], data["y"], data["theta"], data["t"], data)
    return np.atleast_1d(out.detach().numpy())


def _casadi_value(name: str, traj: dict) -> np.ndarray:
    sx = {k: ca.SX.sym(k, N) for k in ("x", "y", "theta", "t")}
    data = {k: ca.DM(v) for k, v in traj.items() if k not in sx}
    expr = TERMS[name](CASADI, sx["x"], sx["y"], sx["theta"], sx["t"], data)
    fn = ca.Function("term", [sx["x"], sx["y"], sx["theta"], sx["t"]], [expr])
    out = fn(traj["x"], traj["y"], traj["theta"], traj["t"])
    return np.asarray(out, dtype=float).ravel()


@pytest.mark.parametrize("name", sorted(TERMS))
@pytest.mark.parametrize("seed,cross_pi", CASES)
def test_backends_agree(name: str, seed: int, cross_pi: bool) -> None:
    traj = random_trajectory(seed, cross_pi)
    ref = _numpy_value(name, traj)
    np.testing.assert_allclose(_torch_value(name, traj), ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(_casadi_value(name, traj), ref, rtol=1e-9, atol=1e-9)


def _flat_function(name: str, traj: dict) -> Callable[[torch.Tensor], torch.Tensor]:
    data = {k: torch.tensor(v, dtype=torch.float64) for k, v in traj.items()}

    def f(z: torch.Tensor) -> torch.Tensor:
        x, y, th, t = z.reshape(4, N)
        return torch.atleast_1d(TERMS[name](TORCH, x, y, th, t, data))

    return f


@pytest.mark.parametrize("name", sorted(TERMS))
@pytest.mark.parametrize("seed,cross_pi", CASES)
def test_autograd_matches_finite_differences(name: str, seed: int, cross_pi: bool) -> None:
    traj = random_trajectory(seed, cross_pi)
    z0 = torch.tensor(np.concatenate([traj[k] for k in ("x", "y", "theta", "t")]), dtype=torch.float64)
    f = _flat_function(name, traj)
    jac = torch.autograd.functional.jacobian(f, z0).reshape(-1, z0.numel()).numpy()
    h = 1e-6
    fd = np.empty_like(jac)
    for j in range(z0.numel()):
        e = torch.zeros_like(z0)
        e[j] = h
        fd[:, j] = ((f(z0 + e) - f(z0 - e)) / (2 * h)).numpy()
    scale = max(1.0, float(np.max(np.abs(jac))))
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6 * scale)


def test_wrapped_heading_step_is_small_across_pi() -> None:
    # 179 deg -> -179 deg is a 2 deg left turn, not a 358 deg right turn
    th = np.radians([179.0, -179.0])
    np.testing.assert_allclose(terms.heading_steps(NUMPY, th), np.radians([2.0]), atol=1e-12)
    np.testing.assert_allclose(terms.mean_heading(NUMPY, th), np.radians([180.0]), atol=1e-12)


def test_known_values() -> None:
    # a straight segment along the heading: no slip, full progress, speed exactly v_e when dt = ds / v_e
    x, y, th = np.array([0.0, 3.0]), np.array([0.0, 4.0]), np.full(2, np.arctan2(4.0, 3.0))
    t = np.array([0.0, 5.0 / SPEED])
    assert abs(terms.nonholonomic_residual(NUMPY, x, y, th)[0]) < 1e-12
    assert terms.forward_progress(NUMPY, x, y, th)[0] == pytest.approx(5.0)
    assert terms.velocity_residual(NUMPY, x, y, th, t, SPEED)[0] == pytest.approx(0.0, abs=1e-9)
    # sideways by 1 m while heading along x: slip of -1 m (sign convention dx sin - dy cos)
    assert terms.nonholonomic_residual(NUMPY, np.zeros(2), np.array([0.0, 1.0]), np.zeros(2))[0] == -1.0
    # a 90 deg turn on a 5 m radius: chord 5 sqrt(2) exactly meets the 0.2 1/m limit
    r = 5.0
    xs, ys, ths = np.array([0.0, r]), np.array([0.0, r]), np.array([0.0, np.pi / 2])
    assert terms.curvature_margin(NUMPY, xs, ys, ths, 1 / r)[0] == pytest.approx(0.0, abs=1e-9)
    # 1 m left of xmin, 1 m right of xmax, 1 m above ymax: 1 + 1 + 1 m^2
    excess = terms.bounds_excess(NUMPY, np.array([-1.0, 9.0]), np.array([0.0, 7.0]), BOUNDS)
    assert excess == pytest.approx(3.0)


def test_ops_for_dispatch() -> None:
    assert ops_for(np.zeros(2)) is NUMPY
    assert ops_for(torch.zeros(2)) is TORCH
    assert ops_for(ca.SX.sym("a", 2)) is CASADI
    assert ops_for(ca.DM([1.0])) is CASADI
