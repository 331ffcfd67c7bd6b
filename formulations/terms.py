"""The DNFOMP cost and constraint terms, each written once for numpy, torch and CasADi.

Every function takes the backend ``ops`` (see :mod:`formulations.ops`) and the full trajectory as four
vectors of length N (start and goal included): ``x, y`` in metres, ``theta`` in radians, ``t`` in
seconds. Vectors are 1-D numpy/torch arrays or CasADi column vectors. Residual functions return a
vector of length N - 1 (one entry per segment); loss functions return a scalar.

The baseline (Adam + hand-updated Lagrange multipliers) adds the residuals to its loss with its own
multipliers; the NLP hands the same residuals to IPOPT as constraints. Names follow METHOD.md.
"""

from __future__ import annotations

from typing import Any

from formulations.ops import Ops

Vec = Any


def diff(v: Vec) -> Vec:
    """Forward differences v[i+1] - v[i], shape (N - 1,)."""
    return v[1:] - v[:-1]


def heading_steps(ops: Ops, theta: Vec) -> Vec:
    """Wrapped heading change per segment (rad), so that a pi -> -pi crossing counts as a small turn."""
    return ops.wrap(diff(theta))


def mean_heading(ops: Ops, theta: Vec) -> Vec:
    """Heading of each segment's chord: theta_i + wrap(theta_{i+1} - theta_i) / 2.

    The chord of a circular arc is aligned with the mean of its end headings, which is why the
    non-holonomic residual uses this angle rather than theta_i.
    """
    return theta[:-1] + heading_steps(ops, theta) / 2


def smoothness(ops: Ops, x: Vec, y: Vec, theta: Vec, angle_weight: float = 5.0) -> Vec:
    """L_dist: Laplacian/CHOMP smoothness, sum of squared pose differences (m^2).

    The heading difference is weighted inside the square (NFOMP uses 5) so that turning costs
    like moving a few metres.
    """
    dth = angle_weight * heading_steps(ops, theta)
    return ops.sum(diff(x) ** 2 + diff(y) ** 2 + dth**2)


def reference_point(ops: Ops, x: Vec, y: Vec, theta: Vec, offset: float) -> tuple[Vec, Vec]:
    """The point ``offset`` m behind the footprint centre along the heading (the rear axle).

    The kinematic single-track model's rear axle, not the footprint centre, moves along the heading,
    so the non-holonomic and steering terms are evaluated there. ``offset == 0`` returns ``x, y``
    themselves (the paper's model).
    """
    if offset == 0.0:
        return x, y
    return x - offset * ops.cos(theta), y - offset * ops.sin(theta)


def nonholonomic_residual(ops: Ops, x: Vec, y: Vec, theta: Vec) -> Vec:
    """delta_i = dx_i sin(theta_bar_i) - dy_i cos(theta_bar_i) (m): sideways slip of each segment."""
    tb = mean_heading(ops, theta)
    return diff(x) * ops.sin(tb) - diff(y) * ops.cos(tb)


def forward_progress(ops: Ops, x: Vec, y: Vec, theta: Vec) -> Vec:
    """Signed progress of each segment along its mean heading (m); negative means driving backwards."""
    tb = mean_heading(ops, theta)
    return diff(x) * ops.cos(tb) + diff(y) * ops.sin(tb)


def step_length(ops: Ops, x: Vec, y: Vec, theta: Vec | None = None, eps: float = 1e-9) -> Vec:
    """sqrt(dx^2 + dy^2 [+ dtheta^2]) per segment; eps keeps the square root differentiable at 0."""
    sq = diff(x) ** 2 + diff(y) ** 2
    if theta is not None:
        sq = sq + heading_steps(ops, theta) ** 2
    return ops.sqrt(sq + eps)


def velocity_residual(
    ops: Ops, x: Vec, y: Vec, theta: Vec, t: Vec, desired_speed: float, angle_in_norm: bool = True
) -> Vec:
    """The paper's delta_i = v_e (t_{i+1} - t_i) - sqrt(dx^2 + dy^2 + dtheta^2) (m).

    Zero pins each segment to the desired speed v_e (m/s). ``angle_in_norm=False`` drops dtheta as the
    dynamic prototype does.
    """
    return desired_speed * diff(t) - step_length(ops, x, y, theta if angle_in_norm else None)


def speed_margin(ops: Ops, x: Vec, y: Vec, t: Vec, max_speed: float) -> Vec:
    """v_max dt_i - |dp_i| (m); >= 0 means the segment is driven at most at max_speed (m/s)."""
    return max_speed * diff(t) - step_length(ops, x, y)


def segment_speed(ops: Ops, x: Vec, y: Vec, t: Vec) -> Vec:
    """|dp_i| / dt_i (m/s), the mean speed of each segment."""
    return step_length(ops, x, y) / diff(t)


def longitudinal_acceleration(ops: Ops, x: Vec, y: Vec, t: Vec) -> Vec:
    """(v_{i+1} - v_i) / ((dt_i + dt_{i+1}) / 2) (m/s^2) between consecutive segments, shape (N - 2,)."""
    dt = diff(t)
    return diff(segment_speed(ops, x, y, t)) / ((dt[1:] + dt[:-1]) / 2)


def segment_curvature(ops: Ops, x: Vec, y: Vec, theta: Vec, eps: float = 1e-3) -> Vec:
    """Curvature of each segment's circular arc, 2 sin(dtheta / 2) / chord (1/m), shape (N - 1,).

    ``eps`` (m) regularises the chord so the expression stays smooth for a car standing still
    (dtheta is then 0 by the curvature constraint).
    """
    chord = ops.sqrt(diff(x) ** 2 + diff(y) ** 2 + eps**2)
    return 2.0 * ops.sin(heading_steps(ops, theta) / 2) / chord


def curvature_rate(ops: Ops, x: Vec, y: Vec, theta: Vec, t: Vec) -> Vec:
    """(kappa_{i+1} - kappa_i) / ((dt_i + dt_{i+1}) / 2) (1/(m s)) between consecutive segments, (N - 2,).

    With curvature = tan(steering) / wheelbase, |d curvature/dt| <= steering rate / wheelbase bounds
    the steering rate (conservatively: the cos^2 of the steering angle only helps).
    """
    dt = diff(t)
    return diff(segment_curvature(ops, x, y, theta)) / ((dt[1:] + dt[:-1]) / 2)


def lateral_acceleration(ops: Ops, x: Vec, y: Vec, theta: Vec, t: Vec) -> Vec:
    """kappa_i v_i^2 (m/s^2) per segment, (N - 1,): the arc's curvature times the squared mean speed.

    A car on a circle of radius r at speed v accelerates v^2 / r towards the centre; the kinematic
    single-track model's friction circle (CommonRoad's KS check) bounds it.
    """
    chord2 = diff(x) ** 2 + diff(y) ** 2
    return segment_curvature(ops, x, y, theta) * chord2 / diff(t) ** 2


def curvature_margin(ops: Ops, x: Vec, y: Vec, theta: Vec, max_curvature: float) -> Vec:
    """(dx^2 + dy^2)/4 - R^2 sin^2(dtheta/2) (m^2), R = 1/max_curvature; >= 0 within the steering limit.

    A circular arc of radius r through both poses has chord 2 r sin(dtheta/2), so the chord must be at
    least 2 R sin(dtheta/2) for r >= R.
    """
    radius = 1.0 / max_curvature
    half = ops.sin(heading_steps(ops, theta) / 2)
    return (diff(x) ** 2 + diff(y) ** 2) / 4 - radius**2 * half**2


def time_regularisation(ops: Ops, t: Vec) -> Vec:
    """L_time = mean((t_{i+1} - t_i)^2) (s^2): penalises uneven, long time steps."""
    return ops.mean(diff(t) ** 2)


def velocity_loss(ops: Ops, residual: Vec, multipliers: Vec | None = None) -> Vec:
    """L_vel = mean(delta^2 - lambda delta); without multipliers the plain mean of squares."""
    if multipliers is None:
        return ops.mean(residual**2)
    return ops.mean(residual**2 - multipliers * residual)


def constraint_loss(ops: Ops, residual: Vec, multipliers: Vec, quadratic_weight: float = 100.0) -> Vec:
    """L_constr (NFOMP form) = sum(lambda delta) + c sum(delta^2): augmented-Lagrangian style."""
    return ops.sum(multipliers * residual) + quadratic_weight * ops.sum(residual**2)


def hinge_squared(ops: Ops, margin: Vec) -> Vec:
    """sum(relu(-margin)^2): quadratic penalty on an inequality ``margin >= 0``."""
    return ops.sum(ops.relu(-margin) ** 2)


def bounds_excess(ops: Ops, x: Vec, y: Vec, bounds: tuple[float, float, float, float]) -> Vec:
    """sum of squared distances outside the map bounds (m^2); the NFOMP code's map-bounds term."""
    xmin, ymin, xmax, ymax = bounds
    return ops.sum(
        ops.relu(xmin - x) ** 2 + ops.relu(x - xmax) ** 2 + ops.relu(ymin - y) ** 2 + ops.relu(y - ymax) ** 2
    )


def segment_points(ops: Ops, x: Vec, y: Vec, theta: Vec, t: Vec, u: Vec | float) -> tuple[Vec, Vec, Vec, Vec]:
    """Poses at fraction u in [0, 1] along each segment (vectors of length N - 1).

    Heading is interpolated the short way. The paper draws u at random per segment (interpolation, not
    the prototype's extrapolation past the segment end).
    """
    return (
        x[:-1] + u * diff(x),
        y[:-1] + u * diff(y),
        theta[:-1] + u * heading_steps(ops, theta),
        t[:-1] + u * diff(t),
    )


def collision_penalty(ops: Ops, logits: Vec, beta: float = 10.0) -> Vec:
    """L_col = mean(softplus_beta(F)) over the sampled points; F is the field's collision logit."""
    return ops.mean(ops.softplus(logits, beta))
