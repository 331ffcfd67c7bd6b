"""What the problem is, independent of how it is solved: end poses, limits and the paper's weights."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from formulations import objective, terms
from formulations.ops import NUMPY


def _window(name: str, value, floor: float = 0.0) -> tuple[float, float] | None:
    if value is None:
        return None
    lo, hi = (float(v) for v in value)
    if not (np.isfinite(lo) and floor <= lo <= hi and not np.isnan(hi)):
        raise ValueError(f"{name} must be (low, high) with {floor} <= low <= high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class Problem:
    """A trajectory optimisation problem over N timed SE(2) poses of the ego's footprint centre.

    start, goal: (x m, y m, theta rad); the start is at t = 0 (the plan's clock), which is ``t0`` s on
    the clock of the obstacles and the field. desired_speed: v_e in m/s. max_curvature: 1/m.
    bounds: (xmin, ymin, xmax, ymax) in m.
    start_speed: the speed at t = 0 (m/s): the first segment starts at it and changes within the
    acceleration bound (None: free, the paper). goal_box: (half_length m, half_width m, heading
    tolerance rad) of the region around ``goal`` the final pose may end in, in the goal's heading
    frame (zeros: exactly the goal pose, the paper). time_window: (lo, hi) s for the arrival time on
    the plan's clock (None: free). speed_window: (lo, hi) m/s for the last segment's speed.
    rear_axle: m from the footprint centre back to the point that moves along the heading (the rear
    axle of the kinematic single-track model; 0: the centre, the paper). max_curvature_rate: bound on
    the path curvature's rate, 1/(m s) (steering-rate limit / wheelbase; None: none).
    max_lateral_accel: bound on |kappa v^2| per segment, m/s^2 (the tyres' friction; None: none).
    """

    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    desired_speed: float
    max_curvature: float
    bounds: tuple[float, float, float, float]
    n_poses: int = 100
    start_speed: float | None = None
    goal_box: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_window: tuple[float, float] | None = None
    speed_window: tuple[float, float] | None = None
    rear_axle: float = 0.0
    max_curvature_rate: float | None = None
    max_lateral_accel: float | None = None
    t0: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.n_poses, bool) or int(self.n_poses) != self.n_poses or self.n_poses < 3:
            raise ValueError(f"n_poses must be an integer of at least 3, got {self.n_poses}")
        if not (self.desired_speed > 0 and np.isfinite(self.desired_speed)):
            raise ValueError(f"desired_speed must be a positive number of m/s, got {self.desired_speed}")
        if not (self.max_curvature > 0 and np.isfinite(self.max_curvature)):
            raise ValueError(f"max_curvature must be positive (1/m), got {self.max_curvature}")
        for name in ("start", "goal"):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != 3 or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be three finite numbers (x, y, theta), got {v}")
            object.__setattr__(self, name, v)
        if self.start_speed is not None and not (np.isfinite(self.start_speed) and self.start_speed >= 0):
            raise ValueError(f"start_speed must be a speed >= 0 m/s or None, got {self.start_speed}")
        box = tuple(float(v) for v in self.goal_box)
        if len(box) != 3 or not all(np.isfinite(b) and b >= 0 for b in box):
            raise ValueError(f"goal_box must be three numbers >= 0, got {self.goal_box}")
        object.__setattr__(self, "goal_box", box)
        object.__setattr__(self, "time_window", _window("time_window", self.time_window))
        object.__setattr__(self, "speed_window", _window("speed_window", self.speed_window))
        if not (np.isfinite(self.rear_axle) and self.rear_axle >= 0):
            raise ValueError(f"rear_axle must be >= 0 m, got {self.rear_axle}")
        if self.max_lateral_accel is not None and not (
            np.isfinite(self.max_lateral_accel) and self.max_lateral_accel > 0
        ):
            raise ValueError(
                f"max_lateral_accel must be positive (m/s^2) or None, got {self.max_lateral_accel}"
            )
        if self.max_curvature_rate is not None and not (self.max_curvature_rate > 0):
            raise ValueError(f"max_curvature_rate must be positive or None, got {self.max_curvature_rate}")
        if not np.isfinite(self.t0):
            raise ValueError(f"t0 must be finite, got {self.t0}")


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


def goal_on_branch(problem: Problem, final_theta: float) -> Problem:
    """``problem`` with its goal heading moved by whole turns to the branch nearest ``final_theta``
    (rad; the final heading of the trajectory the solver starts from).

    The NLP's headings are continuous from the start and its goal row bounds theta_N - goal_theta
    unwrapped, so a goal heading given on another branch (a car driving west, heading near pi, to a
    goal lane given as -pi) asks for a whole extra turn: IPOPT then drives a loop at the goal
    (USA_Peach-4_8_T-1 collided in every round so). The start path knows how far the car turns.
    """
    gx, gy, gt = problem.goal
    branch = float(final_theta) + math.remainder(gt - float(final_theta), 2 * math.pi)
    if branch == gt:
        return problem
    return dataclasses.replace(problem, goal=(gx, gy, branch))


def residuals(poses: np.ndarray, problem: Problem, angle_in_norm: bool = True) -> Residuals:
    """Evaluate every constraint of ``problem`` on ``poses`` (N, 4) with the numpy backend.

    The kinematic residuals (non-holonomic, speed, curvature, progress) are those of the reference
    point ``problem.rear_axle`` behind the footprint centre, as the NLP states them.
    """
    x, y, th, t = (np.asarray(poses[:, i], dtype=float) for i in range(4))
    ops = NUMPY
    x, y = terms.reference_point(ops, x, y, th, problem.rear_axle)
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

    w_dist L_dist + w_time L_time + w_vel mean(delta_vel^2) + w_constr c sum(delta_nh^2): the terms of
    ``formulations.objective.COST_TERMS``. The collision term is left out because each method's field
    differs; collisions are judged by the exact geometry.
    """
    tr = objective.Traj(*(np.asarray(poses[:, i], dtype=float) for i in range(4)))
    ctx = objective.context(problem, weights)
    return float(objective.weighted_sum(NUMPY, tr, ctx, weights, objective.COST_TERMS))
