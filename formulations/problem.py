"""What the problem is, independent of how it is solved: end poses, limits and the paper's weights."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formulations import terms
from formulations.ops import NUMPY


@dataclass(frozen=True)
class Problem:
    """A trajectory optimisation problem over N timed SE(2) poses.

    start, goal: (x m, y m, theta rad); the start is at t = 0, the goal's arrival time is free.
    desired_speed: v_e in m/s. max_curvature: 1/m. bounds: (xmin, ymin, xmax, ymax) in m.
    """

    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    desired_speed: float
    max_curvature: float
    bounds: tuple[float, float, float, float]
    n_poses: int = 100

    def __post_init__(self) -> None:
        if self.n_poses < 3:
            raise ValueError(f"n_poses must be at least 3, got {self.n_poses}")
        if not (self.desired_speed > 0 and np.isfinite(self.desired_speed)):
            raise ValueError(f"desired_speed must be a positive number of m/s, got {self.desired_speed}")
        if not (self.max_curvature > 0 and np.isfinite(self.max_curvature)):
            raise ValueError(f"max_curvature must be positive (1/m), got {self.max_curvature}")


@dataclass(frozen=True)
class Weights:
    """Loss weights: Table I of the paper, plus the NFOMP code's extra terms (marked)."""

    dist: float = 50.0
    col: float = 5e4
    constr: float = 50.0
    vel: float = 100.0
    time: float = 100.0
    angle_weight: float = 5.0  # NFOMP: weight of the heading difference inside L_dist
    constr_quadratic: float = 100.0  # NFOMP: c in sum(lambda delta) + c sum(delta^2)
    softplus_beta: float = 10.0  # NFOMP: beta of the collision softplus
    # Penalties of the NFOMP code for what the NLP states as inequalities (baseline only).
    curvature: float = 1e3
    backward: float = 1e3
    bounds: float = 1e3


def replace_checked(config: Any, options: dict[str, Any]) -> Any:
    """dataclasses.replace that names the unknown keys instead of a bare TypeError."""
    names = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for {type(config).__name__}; known: {sorted(names)}"
        )
    return dataclasses.replace(config, **options)


@dataclass(frozen=True)
class Residuals:
    """Constraint residuals of a trajectory, the same for every method so that tables compare.

    nonholonomic: max |delta_nh| (m). velocity: max |delta_vel| (m, the paper's equality residual).
    speed_excess: max of (|dp| - v_e dt)+ (m, the max_speed reading). curvature: max violation of the
    chord condition (m^2). backward: max backward progress (m). min_dt: smallest time step (s).
    """

    nonholonomic: float
    velocity: float
    speed_excess: float
    curvature: float
    backward: float
    min_dt: float
    extra: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, float]:
        d = dataclasses.asdict(self)
        d.update(d.pop("extra"))
        return d


def residuals(poses: np.ndarray, problem: Problem, angle_in_norm: bool = True) -> Residuals:
    """Evaluate every constraint of ``problem`` on ``poses`` (N, 4) with the numpy backend."""
    x, y, th, t = (np.asarray(poses[:, i], dtype=float) for i in range(4))
    ops = NUMPY
    return Residuals(
        nonholonomic=float(np.max(np.abs(terms.nonholonomic_residual(ops, x, y, th)))),
        velocity=float(
            np.max(np.abs(terms.velocity_residual(ops, x, y, th, t, problem.desired_speed, angle_in_norm)))
        ),
        speed_excess=float(max(0.0, np.max(-terms.speed_margin(ops, x, y, t, problem.desired_speed)))),
        curvature=float(max(0.0, np.max(-terms.curvature_margin(ops, x, y, th, problem.max_curvature)))),
        backward=float(max(0.0, np.max(-terms.forward_progress(ops, x, y, th)))),
        min_dt=float(np.min(np.diff(t))),
    )


def trajectory_cost(poses: np.ndarray, problem: Problem, weights: Weights = Weights()) -> float:
    """The paper's loss at zero multipliers and without the collision term: one number to compare methods.

    w_dist L_dist + w_time L_time + w_vel mean(delta_vel^2) + w_constr c sum(delta_nh^2). The collision
    term is left out because each method's field differs; collisions are judged by the exact geometry.
    """
    x, y, th, t = (np.asarray(poses[:, i], dtype=float) for i in range(4))
    ops = NUMPY
    vel = terms.velocity_residual(ops, x, y, th, t, problem.desired_speed)
    nh = terms.nonholonomic_residual(ops, x, y, th)
    return float(
        weights.dist * terms.smoothness(ops, x, y, th, weights.angle_weight)
        + weights.time * terms.time_regularisation(ops, t)
        + weights.vel * terms.velocity_loss(ops, vel)
        + weights.constr * weights.constr_quadratic * np.sum(nh**2)
    )
