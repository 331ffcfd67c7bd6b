"""The DNFOMP trajectory problem as a parametric nonlinear program (CasADi), shared by IPOPT and SQP.

Contract (``formulations.ipopt`` and ``formulations.sqp_osqp`` code against it)::

    nlp = build_nlp(problem, weights, field_fn, config)   # -> Nlp, for the problem's structure
    nlp = nlp.with_problem(other)  # same structure, other start / goal / windows: no rebuild
    z = nlp.pack(poses)            # poses (N, 4) -> z (nz,); the start pose is the problem's
    poses = nlp.unpack(z)          # z (nz,) -> (N, 4) with the fixed start at t = 0
    nlp.f(z) -> 1 x 1              # objective (at the current parameters nlp.p)
    nlp.g(z) -> ng x 1             # constraints, lbg <= g <= ubg
    nlp.grad_f(z), nlp.jac_g(z), nlp.hess_gn(z), nlp.residual(z)
    nlp.lbz, nlp.ubz (nz,), nlp.lbg, nlp.ubg (ng,)   # numpy float64, +-inf where unbounded
    nlp.z, nlp.p_sym, nlp.f_expr, nlp.g_expr, nlp.p  # for solvers that take parameters (IPOPT)
    nlp.g_slices: block name -> slice

Variables ``z``: the interior poses and the final pose, pose-major ``[x_1, y_1, theta_1, t_1, ...,
x_{N-1}, y_{N-1}, theta_{N-1}, T]`` (``nz = 4 (N - 1)``); the final pose is a variable that the
``goal`` constraint block ties to the goal region (an equality for a point goal). Parameters ``p``
(:data:`PARAMETERS`): start pose, goal pose, start speed and ``t0`` (the start's time on the
obstacles' clock), then whatever the field function reads (``field_params``). So one NLP serves every
start, goal, goal region and time window of the same structure: what changes between solves are
parameter values and bounds (``Nlp.with_problem``), not the expression graph. The structure is
(number of poses, desired speed, curvature limit, reference-point offset, whether a curvature-rate
bound exists), the weights and the config.

Objective ``f = 0.5 ||r(z)||^2 + sum_j c_j softplus_beta(F_j)``: the terms of
:func:`formulations.objective.objective_terms` (the same list ``trajectory_cost`` and the Adam
baseline compose), written as a least-squares residual for the Gauss-Newton Hessian, plus the
collision penalty (penalty mode).

Constraints (blocks of ``g`` in this order; kinematic blocks at the reference point ``rear_axle``
behind the footprint centre, which is where the single-track model's non-holonomic condition holds):

- ``nonholonomic``: sideways slip ``delta_nh = 0`` per segment.
- ``velocity``: ``equality``: ``delta_vel = 0`` (the paper, pins the speed); ``max_speed``:
  ``v_e dt - |dp| >= 0`` (a speed limit; the desired speed is tracked in the objective).
- ``curvature``: the chord condition (turning radius at least 1/kappa_max); ``forward``: no reversing;
  ``dt``: ``t_{i+1} - t_i >= dt_min``.
- ``acceleration`` (unless ``accel_limit`` is None): ``|dv/dt| <= accel_limit`` between segments.
- ``curvature_rate`` (when the problem has a curvature-rate bound): ``|dkappa/dt| <=`` the bound.
- ``start_speed`` (2 rows): the first segment's mean speed is within ``accel_limit dt_0 / 2`` of the
  recorded start speed (free when the problem has none).
- ``goal`` (3 rows): the final pose in the goal's frame, along / across / heading, within the goal
  box (zeros: an equality).
- ``goal_speed`` (2 rows): the last segment's speed within the speed window (free when none).
- ``collision`` (constraint mode only): the field's logits ``F <= -collision_margin``.
Variable bounds: x, y within the map, times ``>= dt_min``, the arrival time in the time window.

The field function maps ``P`` (4 x k: the interior poses and ``len(segment_u)`` points on every
segment, times on the obstacles' clock) and, when it has a second input, the field parameters to
logits (1 x m). The analytic part is an SX function (fast derivatives); the field is called on MX,
because a fast field export is a ``casadi.Callback`` and only MX graphs can call one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from formulations import objective, terms
from formulations.ops import CASADI
from formulations.problem import Problem, Weights

VELOCITY_MODES = ("equality", "max_speed")
COLLISION_MODES = ("constraint", "penalty", "none")
#: the analytic parameters, in order; the field's parameters follow them in ``p``
PARAMETERS = ("start_x", "start_y", "start_theta", "goal_x", "goal_y", "goal_theta", "start_speed", "t0",
              "goal_speed_min", "goal_speed_max")


@dataclass(frozen=True)
class NlpConfig:
    """How the problem is posed.

    velocity: "max_speed" (default: v_e is a speed limit, tracked in the objective, so the car can
    brake for an obstacle) or "equality" (the paper's delta_vel = 0, the speed pinned to v_e).
    collision: "penalty" (softplus of the field's logit in the objective; default, more reliable than
    the constraint in the benchmark), "constraint" (F <= -collision_margin) or "none".
    collision_margin: logit units below the decision boundary (1.0 is a collision probability of 0.27).
    segment_u: fractions along each segment where the field is also evaluated (0 < u < 1).
    dt_min: smallest time step, s. angle_in_norm: dtheta inside the paper's velocity residual.
    accel_limit: bound on |dv/dt| between consecutive segments (m/s^2; None: no bound, as the paper).
    Our addition: without it a plan may brake from 40 km/h within one segment for the crossing car,
    which no car can follow (driven plans braked at up to 9 m/s^2); 3 m/s^2 keeps plans in the
    paper's comfort + normal band (below 3.5 m/s^2).
    """

    velocity: str = "max_speed"
    collision: str = "penalty"
    collision_margin: float = 1.0
    segment_u: tuple[float, ...] = (0.5,)
    dt_min: float = 1e-2
    angle_in_norm: bool = True
    accel_limit: float | None = 3.0

    def __post_init__(self) -> None:
        if self.velocity not in VELOCITY_MODES:
            raise ValueError(f"velocity must be one of {VELOCITY_MODES}, got {self.velocity!r}")
        if self.collision not in COLLISION_MODES:
            raise ValueError(f"collision must be one of {COLLISION_MODES}, got {self.collision!r}")
        if not self.segment_u or not all(0.0 < float(u) < 1.0 for u in self.segment_u):
            raise ValueError(f"segment_u must be fractions strictly between 0 and 1, got {self.segment_u}")
        if not self.dt_min > 0:
            raise ValueError(f"dt_min must be a positive number of seconds, got {self.dt_min}")
        if self.accel_limit is not None and not self.accel_limit > 0:
            raise ValueError(f"accel_limit must be positive (m/s^2) or None, got {self.accel_limit}")
        if not self.collision_margin >= 0:
            raise ValueError(f"collision_margin must be >= 0 (logit units), got {self.collision_margin}")


def structure(problem: Problem) -> tuple:
    """What of a problem is baked into the expression graph; problems with equal structures share an NLP."""
    return (
        problem.n_poses,
        problem.desired_speed,
        problem.max_curvature,
        problem.rear_axle,
        problem.max_curvature_rate is not None,
        problem.max_lateral_accel is not None,
    )


@dataclass(frozen=True)
class AnalyticPart:
    """The field-independent part of an NLP: SX functions of (z, p), the constraint layout.

    Built once per structure, weights and config and shared by every NLP that only swaps the field
    or the problem: CasADi caches the derivatives of a Function inside it, so the next solver
    instance on the same part skips the (dominant) derivative generation.
    """

    structure: tuple
    weights: Weights
    config: NlpConfig
    nz: int
    functions: ca.Function  # (z, p) -> (f, g, r, P): smooth objective, constraints, LS residual, points
    jac_r: ca.Function  # (z, p) -> dr/dz (sparse)
    hess_lag: ca.Function  # (z, p, lam_f, lam_g) -> Hessian of lam_f f + lam_g' g of the analytic part
    jac_g: ca.Function  # (z, p) -> dg/dz of the analytic constraints (sparse)
    jac_p: ca.Function  # (z, p) -> d vec(P) / dz (sparse; P is piecewise linear in z)
    g_slices: dict[str, slice]
    n_field_points: int

    @property
    def n_poses(self) -> int:
        return int(self.structure[0])


def _bounds(problem: Problem, part: AnalyticPart) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lbz, ubz, lbg, ubg) of ``problem`` for the analytic blocks of ``part``."""
    config, n = part.config, problem.n_poses
    inf = np.inf
    xmin, ymin, xmax, ymax = problem.bounds
    lbz = np.tile([xmin, ymin, -inf, config.dt_min], n - 1)
    ubz = np.tile([xmax, ymax, inf, inf], n - 1)
    t_lo, t_hi = config.dt_min * (n - 1), inf
    if problem.time_window is not None:
        t_lo, t_hi = max(t_lo, problem.time_window[0]), problem.time_window[1]
        if t_hi < t_lo:
            raise ValueError(
                f"time_window ends at {t_hi} s, before the shortest plan of {n} poses ({t_lo:.3f} s)"
            )
    lbz[-1], ubz[-1] = t_lo, t_hi
    half_l, half_w, tol = problem.goal_box
    a = config.accel_limit
    free_start = problem.start_speed is None
    speeds = problem.speed_window
    ranges = {
        "nonholonomic": (0.0, 0.0),
        "velocity": (0.0, 0.0) if config.velocity == "equality" else (0.0, inf),
        "curvature": (0.0, inf),
        "forward": (0.0, inf),
        "dt": (config.dt_min, inf),
        "acceleration": (-a if a else -inf, a if a else inf),
        "curvature_rate": (-(problem.max_curvature_rate or inf), problem.max_curvature_rate or inf),
        "lateral_acceleration": (-(problem.max_lateral_accel or inf), problem.max_lateral_accel or inf),
        "start_speed": (-inf if free_start else 0.0, inf),
        "goal": None,
        "goal_speed": (-inf if speeds is None else 0.0, inf),
    }
    ng = max(sl.stop for sl in part.g_slices.values())
    lbg, ubg = np.zeros(ng), np.zeros(ng)
    for name, sl in part.g_slices.items():
        if name == "goal":
            lo, hi = np.array([-half_l, -half_w, -tol]), np.array([half_l, half_w, tol])
        else:
            lo, hi = ranges[name]
        lbg[sl], ubg[sl] = lo, hi
    return lbz, ubz, lbg, ubg


def _parameters(problem: Problem) -> np.ndarray:
    v0 = 0.0 if problem.start_speed is None else problem.start_speed
    v_lo, v_hi = (0.0, 0.0) if problem.speed_window is None else problem.speed_window
    return np.array([*problem.start, *problem.goal, v0, problem.t0, v_lo, v_hi], dtype=float)


@dataclass
class Nlp:
    """A built NLP at one problem's parameters and bounds; see the module docstring."""

    analytic: AnalyticPart
    problem: Problem
    z: ca.MX
    p_sym: ca.MX
    f_expr: ca.MX
    g_expr: ca.MX
    h_gn_expr: ca.MX
    p: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    g_slices: dict[str, slice]
    lbz: np.ndarray
    ubz: np.ndarray
    problem_lbz: np.ndarray  # the problem's own variable bounds (lbz/ubz may be a trust region inside)
    problem_ubz: np.ndarray
    field_fn: Any = None
    field_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    hess_lag_fn: Any = None  # (x, p, lam_f, lam_g) -> triu Hessian of the Lagrangian, for IPOPT's hess_lag
    jac_g_fn: Any = None  # (x, p) -> (g, dg/dx), for IPOPT's jac_g
    cache: dict[str, Any] = field(default_factory=dict)  # derived Functions and solver instances

    weights = property(lambda self: self.analytic.weights)
    config = property(lambda self: self.analytic.config)
    nz = property(lambda self: self.analytic.nz)
    n_field_points = property(lambda self: self.analytic.n_field_points)

    @property
    def ng(self) -> int:
        return int(self.lbg.size)

    @property
    def n_poses(self) -> int:
        return self.problem.n_poses

    @property
    def p_value(self) -> np.ndarray:
        """All parameter values: the analytic ones, then the field's."""
        return np.concatenate([self.p, self.field_params])

    def _fn(self, name: str, expr_fn) -> ca.Function:
        """``name``(z) at the current parameters (the (z, p) Function is built once and shared)."""
        key = ("fn", name)
        if key not in self.cache:
            self.cache[key] = ca.Function(name, [self.z, self.p_sym], [expr_fn()])
        full = self.cache[key]
        pv = self.p_value
        sub = ("fn_at", name, pv.tobytes())
        if sub not in self.cache:
            zs = ca.MX.sym("z", self.nz)
            self.cache[sub] = ca.Function(name, [zs], [full(zs, ca.DM(pv))])
        return self.cache[sub]

    @property
    def f(self) -> ca.Function:
        return self._fn("f", lambda: self.f_expr)

    @property
    def g(self) -> ca.Function:
        return self._fn("g", lambda: self.g_expr)

    @property
    def grad_f(self) -> ca.Function:
        return self._fn("grad_f", lambda: ca.gradient(self.f_expr, self.z))

    @property
    def jac_g(self) -> ca.Function:
        if self.jac_g_fn is not None:
            return self._fn("jac_g", lambda: self.jac_g_fn(self.z, self.p_sym)[1])
        return self._fn("jac_g", lambda: ca.jacobian(self.g_expr, self.z))

    @property
    def hess_gn(self) -> ca.Function:
        return self._fn("hess_gn", lambda: self.h_gn_expr)

    @property
    def residual(self) -> ca.Function:
        """z -> r, the least-squares residual of the objective (0.5 ||r||^2 is its smooth part)."""
        return self._fn("residual", lambda: self.analytic.functions(self.z, self.p_sym[: len(PARAMETERS)])[2])

    def with_problem(self, problem: Problem) -> Nlp:
        """The same NLP (expression graph, derivatives, solver instances) for another problem of the
        same structure: new parameters and bounds. ValueError when the structure differs."""
        if structure(problem) != self.analytic.structure:
            raise ValueError(
                f"problem structure {structure(problem)} differs from the NLP's {self.analytic.structure}; "
                "build a new NLP"
            )
        lbz, ubz, lbg_an, ubg_an = _bounds(problem, self.analytic)
        n_an = lbg_an.size
        lbg, ubg = self.lbg.copy(), self.ubg.copy()
        lbg[:n_an], ubg[:n_an] = lbg_an, ubg_an
        return dataclasses.replace(
            self, problem=problem, p=_parameters(problem), lbg=lbg, ubg=ubg, lbz=lbz, ubz=ubz,
            problem_lbz=lbz, problem_ubz=ubz, cache=self.cache,
        )

    def with_field_params(self, values: np.ndarray) -> Nlp:
        """The same NLP with other values of the field's parameters (e.g. obstacle trajectories)."""
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.size != self.field_params.size:
            raise ValueError(f"the field takes {self.field_params.size} parameters, got {v.size}")
        return dataclasses.replace(self, field_params=v, cache=self.cache)

    def with_trust_region(self, z: np.ndarray, radius: np.ndarray) -> Nlp:
        """The same NLP with the variable bounds narrowed to ``z +- radius`` (both (nz,), inf = free).

        A learned field is only right near where it was trained; an outer loop keeps each solve there.
        """
        z, radius = np.asarray(z, dtype=float).reshape(-1), np.asarray(radius, dtype=float).reshape(-1)
        if z.size != self.nz or radius.size != self.nz or np.any(radius <= 0):
            raise ValueError(f"z and radius need {self.nz} entries, radius > 0")
        lo = np.maximum(self.problem_lbz, z - radius)
        hi = np.minimum(self.problem_ubz, z + radius)
        return dataclasses.replace(self, lbz=lo, ubz=np.maximum(hi, lo), cache=self.cache)

    def with_field(self, field_fn: ca.Function | None, field_params: np.ndarray | None = None) -> Nlp:
        """The same NLP with another field (same k), reusing the analytic part and its derivatives."""
        new = build_nlp(self.problem, self.weights, field_fn, self.config, analytic=self.analytic,
                        field_params=field_params)
        return dataclasses.replace(new, lbz=self.lbz, ubz=self.ubz)

    def pack(self, poses: np.ndarray) -> np.ndarray:
        """(N, 4) poses -> z (nz,). The first pose of ``poses`` is ignored (the start is a parameter)."""
        p = np.asarray(poses, dtype=float)
        if p.shape != (self.n_poses, 4):
            raise ValueError(f"poses must have shape ({self.n_poses}, 4), got {p.shape}")
        return pack(p)

    def unpack(self, z: Any) -> np.ndarray:
        """z (nz,) -> (N, 4) poses with the fixed start (t = 0)."""
        v = np.asarray(z, dtype=float).reshape(-1)
        if v.size != self.nz:
            raise ValueError(f"z must have {self.nz} entries, got {v.size}")
        s = self.problem.start
        return np.vstack([[s[0], s[1], s[2], 0.0], v.reshape(-1, 4)])

    def violation(self, z: np.ndarray) -> float:
        """Largest violation of any constraint or variable bound at z (units of each block)."""
        gv = np.asarray(self.g(z)).reshape(-1)
        zv = np.asarray(z, dtype=float).reshape(-1)
        parts = [self.lbg - gv, gv - self.ubg, self.lbz - zv, zv - self.ubz, [0.0]]
        return float(max(np.max(p) for p in parts))


def pack(poses: np.ndarray) -> np.ndarray:
    """(N, 4) poses -> z (4 (N - 1),): every pose but the start, pose-major."""
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < 3:
        raise ValueError(f"poses must have shape (N, 4) with N >= 3, got {p.shape}")
    return p[1:].reshape(-1).copy()


def n_field_points(problem: Problem, config: NlpConfig) -> int:
    """k of the field function: the interior poses plus ``len(segment_u)`` points on each segment."""
    if config.collision == "none":
        return 0
    return (problem.n_poses - 2) + (problem.n_poses - 1) * len(config.segment_u)


def _trajectory_vectors(n: int, z: ca.SX, p: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Full x, y, theta, t column vectors (length N) from z and the start parameters."""
    poses = ca.reshape(z, 4, n - 1)  # column j is pose j + 1
    starts = (p[0], p[1], p[2], ca.SX(0.0))
    return tuple(ca.vertcat(starts[k], poses[k, :].T) for k in range(4))


def _field_points(x, y, th, t, t0, config: NlpConfig) -> ca.SX:
    """4 x k pose matrix where the field is evaluated: the interior poses 1..N-2, then each u's segment
    points (the last segment's reach the final pose's neighbourhood); times on the obstacles' clock.

    The final pose itself is left out: for a point goal it is fixed and checked free, and with it the
    benchmark's iterations rose (overpass median 57 -> 93) for no gain."""
    cols = [ca.horzcat(x[1:-1], y[1:-1], th[1:-1], t[1:-1] + t0)]
    for u in config.segment_u:
        sx, sy, sth, st = terms.segment_points(CASADI, x, y, th, t, float(u))
        cols.append(ca.horzcat(sx, sy, sth, st + t0))
    return ca.vertcat(*cols).T


def _constraint_blocks(struct: tuple, config: NlpConfig, x, y, th, t, p) -> list[tuple[str, ca.SX]]:
    """(name, expression) of every analytic constraint block, in order (bounds: ``_bounds``)."""
    _, speed, kappa, rear, has_rate, has_lateral = struct
    xr, yr = terms.reference_point(CASADI, x, y, th, rear)
    if config.velocity == "equality":
        vel = terms.velocity_residual(CASADI, xr, yr, th, t, speed, config.angle_in_norm)
    else:
        vel = terms.speed_margin(CASADI, xr, yr, t, speed)
    blocks = [
        ("nonholonomic", terms.nonholonomic_residual(CASADI, xr, yr, th)),
        ("velocity", vel),
        ("curvature", terms.curvature_margin(CASADI, xr, yr, th, kappa)),
        ("forward", terms.forward_progress(CASADI, xr, yr, th)),
        ("dt", terms.diff(t)),
    ]
    if config.accel_limit is not None:
        blocks.append(("acceleration", terms.longitudinal_acceleration(CASADI, xr, yr, t)))
    if has_rate:
        blocks.append(("curvature_rate", terms.curvature_rate(CASADI, xr, yr, th, t)))
    if has_lateral:
        blocks.append(("lateral_acceleration", terms.lateral_acceleration(CASADI, xr, yr, th, t)))
    # the first segment starts at the recorded speed v0 and changes within the acceleration bound:
    # | |dp_0| - v0 dt_0 | <= a dt_0^2 / 2 (an equality |dp_0| = v0 dt_0 without a bound)
    step = terms.step_length(CASADI, xr, yr)
    dt = terms.diff(t)
    v0, a = p[6], config.accel_limit or 0.0
    slack = 0.5 * a * dt[0] ** 2
    blocks.append(("start_speed", ca.vertcat(step[0] - v0 * dt[0] + slack, v0 * dt[0] + slack - step[0])))
    # the final pose in the goal's frame: along, across, heading (the goal box bounds them)
    c, s = ca.cos(p[5]), ca.sin(p[5])
    ex, ey = x[-1] - p[3], y[-1] - p[4]
    blocks.append(("goal", ca.vertcat(c * ex + s * ey, -s * ex + c * ey, th[-1] - p[5])))
    # the last segment's speed within [p_8, p_9]: |dp| - v_min dt >= 0, v_max dt - |dp| >= 0
    blocks.append(("goal_speed", ca.vertcat(step[-1] - p[8] * dt[-1], p[9] * dt[-1] - step[-1])))
    return blocks


def build_analytic(problem: Problem, weights: Weights, config: NlpConfig) -> AnalyticPart:
    """The field-independent SX part of the NLP (see :class:`AnalyticPart`)."""
    struct = structure(problem)
    n = problem.n_poses
    k = n_field_points(problem, config)
    nz = 4 * (n - 1)
    zs, ps = ca.SX.sym("z", nz), ca.SX.sym("p", len(PARAMETERS))
    x, y, th, t = _trajectory_vectors(n, zs, ps)
    blocks = _constraint_blocks(struct, config, x, y, th, t, ps)
    xr, yr = terms.reference_point(CASADI, x, y, th, problem.rear_axle)
    # smoothness and time regularisation on the footprint centre (the paper), speed at the reference point
    tr = objective.Traj(x, y, th, t)
    ctx = objective.context(problem, weights, config.angle_in_norm)
    selected = objective.objective_terms(config.velocity == "equality")
    kin = objective.Traj(xr, yr, th, t)
    parts = [(term, kin if term.name == "vel" else tr) for term in selected]
    f_sx = sum(getattr(weights, term.name) * objective.losses(CASADI, traj, ctx, (term,))[term.name]
               for term, traj in parts)
    r_sx = ca.vertcat(*(objective.least_squares(CASADI, traj, ctx, weights, (term,)) for term, traj in parts))
    pts = _field_points(x, y, th, t, ps[PARAMETERS.index("t0")], config) if k else ca.SX(4, 0)
    g_sx = ca.vertcat(*(b[1] for b in blocks))
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g_sx.numel())
    hess_sx = ca.hessian(lam_f * f_sx + ca.dot(lam_g, g_sx), zs)[0]
    slices, start = {}, 0
    for name, expr in blocks:
        m = int(expr.numel())
        slices[name] = slice(start, start + m)
        start += m
    return AnalyticPart(
        structure=struct,
        weights=weights,
        config=config,
        nz=nz,
        functions=ca.Function("analytic", [zs, ps], [f_sx, g_sx, r_sx, pts], ["z", "p"],
                              ["f", "g", "r", "P"]),
        jac_r=ca.Function("jac_r", [zs, ps], [ca.jacobian(r_sx, zs)]),
        # (CasADi's "cse" option took this Hessian from 81k to 62k instructions, 0.25 ms off an IPOPT
        # iteration, but 0.32 s more to build: a loss for any NLP solved fewer than ~1300 iterations)
        hess_lag=ca.Function("hess_lag_analytic", [zs, ps, lam_f, lam_g], [hess_sx]),
        jac_g=ca.Function("jac_g_analytic", [zs, ps], [ca.jacobian(g_sx, zs)]),
        jac_p=ca.Function("jac_p", [zs, ps], [ca.jacobian(ca.vec(pts), zs)]),
        g_slices=slices,
        n_field_points=k,
    )


def _field_call(field_fn: ca.Function, pts: ca.MX, q: ca.MX) -> ca.MX:
    """The field's logits (m x 1) at the points, with its parameters when it takes them."""
    out = field_fn(pts) if field_fn.n_in() == 1 else field_fn(pts, q)
    return ca.vec(out)


def _check_field(field_fn: Any, k: int, n_q: int, config: NlpConfig) -> None:
    if config.collision == "none":
        return
    if field_fn is None:
        raise ValueError(
            f"collision={config.collision!r} needs a field function; pass one or use collision='none'"
        )
    if field_fn.n_in() not in (1, 2) or field_fn.size_in(0) != (4, k):
        raise ValueError(
            f"field_fn must map 4 x {k} poses (and optionally its parameters) to logits "
            f"(field.to_casadi(model, k={k})), got inputs "
            f"{[field_fn.size_in(i) for i in range(field_fn.n_in())]}"
        )
    if field_fn.n_in() == 2 and field_fn.numel_in(1) != n_q:
        raise ValueError(f"field_fn's parameter input has {field_fn.numel_in(1)} entries, field_params {n_q}")


def _field_hessian(field_fn: ca.Function, config: NlpConfig, weights: Weights, k: int, n_q: int,
                   m: int) -> ca.Function:
    """(P 4 x k, q, lam_f, lam_col m) -> d2 gamma / dvec(P)2, gamma the field's Lagrangian share.

    penalty: gamma = lam_f (w_col / k) sum softplus_beta(F); constraint: gamma = lam_col' F. Built on its own
    symbols so that a fast export's block-diagonal Hessian callback is all CasADi calls.
    """
    pts, q = ca.MX.sym("P", 4, k), ca.MX.sym("q", n_q)
    lam_f, lam_c = ca.MX.sym("lam_f"), ca.MX.sym("lam_c", m if config.collision == "constraint" else 0)
    logits = _field_call(field_fn, pts, q)
    own = _own_hessian(field_fn, k, n_q, m)
    if own is not None:
        # gamma = sum_j phi_j(F_j): the field's Hessian blocks weighted by phi'' (outer products of
        # its gradients) and phi' (its curvature), no AD through the field
        if config.collision == "penalty":
            c, beta = lam_f * (weights.col / k), weights.softplus_beta
            sig = 1.0 / (1.0 + ca.exp(-beta * logits))  # softplus' ; softplus'' = beta sig (1 - sig)
            a, b = c * beta * sig * (1 - sig), c * sig
        else:
            a, b = ca.MX.zeros(m, 1), lam_c
        h = own(pts, q, a, b) if field_fn.n_in() == 2 else own(pts, a, b)
        return ca.Function("field_hessian", [pts, q, lam_f, lam_c], [h])
    if config.collision == "penalty":
        gamma = lam_f * (weights.col / k) * CASADI.sum(CASADI.softplus(logits, weights.softplus_beta))
    else:
        gamma = ca.dot(lam_c, logits)
    return ca.Function("field_hessian", [pts, q, lam_f, lam_c], [ca.hessian(gamma, pts)[0]])


def _own_hessian(field_fn: Any, k: int, n_q: int, m: int) -> ca.Function | None:
    """A field function's own weighted Hessian, when it has one (``field_fn.field_hessian``):
    ``(P 4 x k, [q,] a m x 1, b m x 1) -> sum_j a_j grad F_j grad F_j' + b_j hess F_j`` (4k x 4k, with
    respect to vec(P)), i.e. the Hessian of ``sum_j phi_j(F_j)`` for ``a = phi''(F)``, ``b = phi'(F)``."""
    own = getattr(field_fn, "field_hessian", None)
    if own is None:
        return None
    n_in = field_fn.n_in() + 2
    sizes = [(4, k), (n_q, 1), (m, 1), (m, 1)] if n_in == 4 else [(4, k), (m, 1), (m, 1)]
    if (
        not isinstance(own, ca.Function)
        or own.n_in() != n_in
        or own.n_out() != 1
        or [own.size_in(i) for i in range(n_in)] != sizes
        or own.size_out(0) != (4 * k, 4 * k)
    ):
        raise ValueError(
            f"field_fn.field_hessian must map {sizes} to a {4 * k} x {4 * k} Hessian, got inputs "
            f"{[own.size_in(i) for i in range(own.n_in())] if isinstance(own, ca.Function) else type(own)}"
        )
    return own


def build_nlp(
    problem: Problem,
    weights: Weights,
    field_fn: ca.Function | None,
    config: NlpConfig,
    analytic: AnalyticPart | None = None,
    field_params: np.ndarray | None = None,
) -> Nlp:
    """Build the NLP of ``problem``; ``field_fn`` maps 4 x k poses (k = n_field_points) [and the
    field's parameters ``field_params``] to logits.

    analytic: a part built before for the same structure, weights and config (``Nlp.with_field``
    passes it), so that swapping the field does not regenerate the analytic derivatives.
    """
    if analytic is None:
        analytic = build_analytic(problem, weights, config)
    elif (analytic.structure, analytic.weights, analytic.config) != (structure(problem), weights, config):
        raise ValueError("analytic part was built for another structure, weights or config")
    k = analytic.n_field_points
    q_val = np.zeros(0) if field_params is None else np.asarray(field_params, dtype=float).reshape(-1)
    _check_field(field_fn, k, q_val.size, config)
    n_a = len(PARAMETERS)
    z, p_all = ca.MX.sym("z", analytic.nz), ca.MX.sym("p", n_a + q_val.size)
    pa, q = p_all[:n_a], p_all[n_a:]
    f_ls, g_an, _, p_mx = analytic.functions(z, pa)
    f_expr, g_parts = f_ls, [g_an]
    jac_parts = [analytic.jac_g(z, pa)]
    jr = analytic.jac_r(z, pa)
    h_gn = ca.mtimes(jr.T, jr)
    slices = dict(analytic.g_slices)
    n_an = int(g_an.numel())
    lbz, ubz, lbg_an, ubg_an = _bounds(problem, analytic)
    lbg, ubg = [lbg_an], [ubg_an]
    m = 0
    if k:
        logits = _field_call(field_fn, p_mx, q)
        m = int(logits.numel())
    n_col = m if config.collision == "constraint" else 0
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_an + n_col)
    hess = analytic.hess_lag(z, pa, lam_f, lam_g[:n_an])
    if k:
        if config.collision == "penalty":
            c = weights.col / k  # per field point: a factored field's groups each weigh like one field
            beta = weights.softplus_beta
            f_expr = f_expr + c * CASADI.sum(CASADI.softplus(logits, beta))
            sig = 1.0 / (1.0 + ca.exp(-beta * logits))
            jf = ca.jacobian(logits, z)
            h_gn = h_gn + ca.mtimes(jf.T, ca.mtimes(ca.diag(c * beta * sig * (1 - sig)), jf))
        else:
            g_parts.append(logits)
            jac_parts.append(ca.jacobian(logits, z))
            slices["collision"] = slice(n_an, n_an + m)
            lbg.append(np.full(m, -np.inf))
            ubg.append(np.full(m, -float(config.collision_margin)))
        # P is piecewise linear in z, so the field's share of the Lagrangian Hessian is
        # J_P' (d2 gamma / dP2) J_P, with the block-diagonal d2/dP2 of the field export.
        jp = analytic.jac_p(z, pa)
        h_field = _field_hessian(field_fn, config, weights, k, q_val.size, m)(p_mx, q, lam_f, lam_g[n_an:])
        hess = hess + ca.mtimes(jp.T, ca.mtimes(h_field, jp))
    return Nlp(
        analytic=analytic,
        problem=problem,
        z=z,
        p_sym=p_all,
        f_expr=f_expr,
        g_expr=ca.vertcat(*g_parts),
        h_gn_expr=h_gn,
        p=_parameters(problem),
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
        g_slices=slices,
        lbz=lbz,
        ubz=ubz,
        problem_lbz=lbz,
        problem_ubz=ubz,
        field_fn=field_fn,
        field_params=q_val,
        hess_lag_fn=ca.Function(
            "hess_lag", [z, p_all, lam_f, lam_g], [ca.triu(hess)], ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        ),
        # the analytic block's Jacobian from its own SX function: CasADi's AD through the MX call
        # evaluated the SX function's forward derivatives in many directions (0.95 ms a call against
        # 0.15 ms, crossing, N = 100)
        jac_g_fn=ca.Function(
            "jac_g", [z, p_all], [ca.vertcat(*g_parts), ca.vertcat(*jac_parts)], ["x", "p"], ["g", "jac_g_x"]
        ),
    )
