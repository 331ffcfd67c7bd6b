"""The DNFOMP trajectory problem as a nonlinear program (CasADi), shared by IPOPT and SQP.

Contract (stable; ``formulations.ipopt`` and ``formulations.sqp_osqp`` code against it)::

    nlp = build_nlp(problem, weights, field_fn, config)   # -> Nlp
    z = nlp.pack(poses)            # poses (N, 4) -> z (nz,); start/goal pose taken from the problem
    poses = nlp.unpack(z)          # z (nz,) -> (N, 4) with the fixed start (t = 0) and goal pose
    nlp.f(z) -> 1 x 1              # objective
    nlp.g(z) -> ng x 1             # constraints, lbg <= g <= ubg
    nlp.grad_f(z) -> nz x 1
    nlp.jac_g(z) -> ng x nz        # sparse
    nlp.hess_gn(z) -> nz x nz      # sparse, PSD Gauss-Newton Hessian of f (lower+upper stored)
    nlp.lbz, nlp.ubz (nz,), nlp.lbg, nlp.ubg (ng,)   # numpy float64, +-inf where unbounded
    nlp.g_slices: {"nonholonomic", "velocity", "curvature", "forward", "dt", ["acceleration"],
                   ["collision"]} -> slice

Variables ``z``: the interior poses, pose-major ``[x_1, y_1, theta_1, t_1, ..., x_{N-2}, ..., t_{N-2}]``,
then the free goal time ``T`` (so ``nz = 4 (N - 2) + 1``). The start pose, ``t_0 = 0`` and the goal pose
are constants. ``x, y`` are bounded by the map, times by ``[dt_min, inf)``.

Objective, written as ``f = 0.5 ||r(z)||^2 + sum_j c_j softplus_beta(F_j(z))`` (that split is what the
Gauss-Newton Hessian ``J_r^T J_r + sum_j c_j softplus_beta''(F_j) grad F_j grad F_j^T`` uses)::

    w_dist L_dist + w_time L_time  [+ w_vel mean(delta_vel^2) in max_speed mode]
                                   [+ w_col mean(softplus_beta(F)) in penalty mode]

with the terms of :mod:`formulations.terms` (the same the Adam baseline uses), so at a feasible point
``f`` equals ``formulations.problem.trajectory_cost`` (plus the collision term in penalty mode).

Constraints (blocks of ``g`` in this order, each one entry per segment unless said otherwise):

- ``nonholonomic``: the sideways slip ``delta_nh = 0``.
- ``velocity``: ``equality``: the paper's ``delta_vel = v_e dt - |(dx, dy, dtheta)| = 0`` (pins the speed);
  ``max_speed``: ``speed_margin = v_e dt - |(dx, dy)| >= 0`` (the car may brake; the desired speed is
  tracked in the objective).
- ``curvature``: the chord condition ``curvature_margin >= 0`` (turning radius at least 1/kappa_max).
- ``forward``: forward progress along the mean heading ``>= 0`` (no reversing, no cusps).
- ``dt``: ``t_{i+1} - t_i >= dt_min``.
- ``acceleration`` (unless ``accel_limit`` is None): ``|dv/dt| <= accel_limit`` between consecutive
  segments (N - 2 entries).
- ``collision`` (constraint mode only): the field's logit ``F <= -collision_margin`` at every interior
  pose and at the points at fractions ``segment_u`` along every segment (``n_field_points`` of them,
  the ``k`` to pass to ``field.to_casadi``).

The analytic part is an SX function (fast derivatives); the field is called on MX, because the fast
field export is a ``casadi.Callback`` and only MX graphs can call one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from formulations import terms
from formulations.ops import CASADI
from formulations.problem import Problem, Weights

VELOCITY_MODES = ("equality", "max_speed")
COLLISION_MODES = ("constraint", "penalty", "none")


@dataclass(frozen=True)
class NlpConfig:
    """How the problem is posed.

    velocity: "max_speed" (default: v_e is a speed limit, tracked in the objective, so the car can
    brake for an obstacle) or "equality" (the paper's delta_vel = 0, the speed pinned to v_e).
    collision: "constraint" (F <= -collision_margin), "penalty" (softplus in the objective) or "none".
    collision_margin: logit units below the decision boundary (1.0 is a collision probability of 0.27).
    segment_u: fractions along each segment where the field is also evaluated (0 < u < 1).
    dt_min: smallest time step, s. angle_in_norm: dtheta inside the paper's velocity residual.
    accel_limit: bound on |dv/dt| between consecutive segments (m/s^2; None: no bound, as the paper).
    Our addition: without it a plan may brake from 40 km/h within one segment for the crossing car,
    which no car can follow (driven plans braked at up to 9 m/s^2); 3 m/s^2 keeps plans in the
    paper's comfort + normal band (below 3.5 m/s^2).
    """

    velocity: str = "max_speed"
    collision: str = "constraint"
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
        if not all(0.0 < float(u) < 1.0 for u in self.segment_u):
            raise ValueError(f"segment_u must be fractions strictly between 0 and 1, got {self.segment_u}")
        if not self.dt_min > 0:
            raise ValueError(f"dt_min must be a positive number of seconds, got {self.dt_min}")
        if self.accel_limit is not None and not self.accel_limit > 0:
            raise ValueError(f"accel_limit must be positive (m/s^2) or None, got {self.accel_limit}")


@dataclass(frozen=True)
class AnalyticPart:
    """The field-independent part of an NLP: SX functions of z, bounds and the constraint layout.

    Built once per (problem, weights, config) and shared by every NLP that only swaps the field:
    CasADi caches the derivatives of a Function inside it, so the next solver instance on the same
    part skips the (dominant) derivative generation.
    """

    problem: Problem
    weights: Weights
    config: NlpConfig
    nz: int
    functions: (
        ca.Function
    )  # z -> (f, g, r, P): smooth objective, analytic constraints, LS residual, field points
    jac_r: ca.Function  # z -> dr/dz (sparse)
    hess_lag: ca.Function  # (z, lam_f, lam_g) -> Hessian of lam_f f + lam_g' g of the analytic part
    jac_p: ca.Function  # z -> d vec(P) / dz (sparse; P is piecewise linear in z, so this is its whole story)
    g_slices: dict[str, slice]
    lbg: np.ndarray
    ubg: np.ndarray
    lbz: np.ndarray
    ubz: np.ndarray
    n_field_points: int


@dataclass
class Nlp:
    """A built NLP; see the module docstring for the meaning of every field.

    The derivative functions (grad_f, jac_g, hess_gn) are built on first use.
    """

    analytic: AnalyticPart
    z: ca.MX
    f_expr: ca.MX
    g_expr: ca.MX
    h_gn_expr: ca.MX
    lbg: np.ndarray
    ubg: np.ndarray
    g_slices: dict[str, slice]
    lbz: np.ndarray
    ubz: np.ndarray
    field_fn: Any = None
    hess_lag_fn: Any = None  # (x, p, lam_f, lam_g) -> triu Hessian of the Lagrangian, for IPOPT's hess_lag
    cache: dict[str, Any] = field(default_factory=dict)  # per-NLP solver instances (formulations.ipopt)

    problem = property(lambda self: self.analytic.problem)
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

    def _fn(self, name: str, expr_fn) -> ca.Function:
        key = ("fn", name)
        if key not in self.cache:
            self.cache[key] = ca.Function(name, [self.z], [expr_fn()])
        return self.cache[key]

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
        return self._fn("jac_g", lambda: ca.jacobian(self.g_expr, self.z))

    @property
    def hess_gn(self) -> ca.Function:
        return self._fn("hess_gn", lambda: self.h_gn_expr)

    @property
    def residual(self) -> ca.Function:
        """z -> r, the least-squares residual of the objective (0.5 ||r||^2 is its smooth part)."""
        return self._fn("residual", lambda: self.analytic.functions(self.z)[2])

    def with_trust_region(self, z: np.ndarray, radius: np.ndarray) -> Nlp:
        """The same NLP with the variable bounds narrowed to ``z +- radius`` (both (nz,), inf = free).

        A learned field is only right near where it was trained; an outer loop keeps each solve there.
        """
        z, radius = np.asarray(z, dtype=float).reshape(-1), np.asarray(radius, dtype=float).reshape(-1)
        if z.size != self.nz or radius.size != self.nz or np.any(radius <= 0):
            raise ValueError(f"z and radius need {self.nz} entries, radius > 0")
        lo = np.maximum(self.analytic.lbz, z - radius)
        hi = np.minimum(self.analytic.ubz, z + radius)
        return dataclasses.replace(self, lbz=lo, ubz=np.maximum(hi, lo), cache=self.cache)

    def with_field(self, field_fn: ca.Function | None) -> Nlp:
        """The same NLP with another field (same k), reusing the analytic part and its derivatives."""
        return build_nlp(self.problem, self.weights, field_fn, self.config, analytic=self.analytic)

    def pack(self, poses: np.ndarray) -> np.ndarray:
        """(N, 4) poses -> z (nz,). The end poses of ``poses`` are ignored, except the goal time."""
        p = np.asarray(poses, dtype=float)
        if p.shape != (self.n_poses, 4):
            raise ValueError(f"poses must have shape ({self.n_poses}, 4), got {p.shape}")
        return np.concatenate([p[1:-1].reshape(-1), p[-1:, 3]])

    def unpack(self, z: Any) -> np.ndarray:
        """z (nz,) -> (N, 4) poses with the fixed start (t = 0) and the fixed goal pose."""
        v = np.asarray(z, dtype=float).reshape(-1)
        if v.size != self.nz:
            raise ValueError(f"z must have {self.nz} entries, got {v.size}")
        s, gl = self.problem.start, self.problem.goal
        first = np.array([[s[0], s[1], s[2], 0.0]])
        last = np.array([[gl[0], gl[1], gl[2], v[-1]]])
        return np.vstack([first, v[:-1].reshape(-1, 4), last])

    def violation(self, z: np.ndarray) -> float:
        """Largest violation of any constraint or variable bound at z (units of each block)."""
        gv = np.asarray(self.g(z)).reshape(-1)
        zv = np.asarray(z, dtype=float).reshape(-1)
        parts = [self.lbg - gv, gv - self.ubg, self.lbz - zv, zv - self.ubz, [0.0]]
        return float(max(np.max(p) for p in parts))


def n_field_points(problem: Problem, config: NlpConfig) -> int:
    """k of the field function: interior poses plus ``len(segment_u)`` points on each segment."""
    if config.collision == "none":
        return 0
    n = problem.n_poses
    return (n - 2) + len(config.segment_u) * (n - 1)


def _trajectory_vectors(problem: Problem, z: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Full x, y, theta, t column vectors (length N) from z, with the fixed end poses."""
    interior = ca.reshape(z[:-1], 4, problem.n_poses - 2)  # column j is pose j + 1
    s, g = problem.start, problem.goal
    rows = []
    for k, (a, b) in enumerate(zip((s[0], s[1], s[2], 0.0), (g[0], g[1], g[2], None), strict=True)):
        end = z[-1] if b is None else ca.SX(b)
        rows.append(ca.vertcat(ca.SX(a), interior[k, :].T, end))
    return tuple(rows)


def _field_points(x, y, th, t, config: NlpConfig) -> ca.SX:
    """4 x k pose matrix where the field is evaluated: interior poses, then each u's segment points."""
    cols = [ca.horzcat(x[1:-1], y[1:-1], th[1:-1], t[1:-1])]
    for u in config.segment_u:
        cols.append(ca.horzcat(*terms.segment_points(CASADI, x, y, th, t, float(u))))
    return ca.vertcat(*cols).T


def _least_squares(problem: Problem, weights: Weights, config: NlpConfig, x, y, th, t) -> ca.SX:
    """r with 0.5 ||r||^2 = the smooth part of the objective (checked against the terms in tests)."""
    m = problem.n_poses - 1
    dth = weights.angle_weight * terms.heading_steps(CASADI, th)
    r = [np.sqrt(2 * weights.dist) * v for v in (terms.diff(x), terms.diff(y), dth)]
    r.append(np.sqrt(2 * weights.time / m) * terms.diff(t))
    if config.velocity == "max_speed":
        vel = terms.velocity_residual(CASADI, x, y, th, t, problem.desired_speed, config.angle_in_norm)
        r.append(np.sqrt(2 * weights.vel / m) * vel)
    return ca.vertcat(*r)


def _objective_terms(problem: Problem, weights: Weights, config: NlpConfig, x, y, th, t) -> ca.SX:
    """The smooth objective written with the shared terms (what the baseline minimises, at lambda = 0)."""
    f = weights.dist * terms.smoothness(CASADI, x, y, th, weights.angle_weight)
    f = f + weights.time * terms.time_regularisation(CASADI, t)
    if config.velocity == "max_speed":
        vel = terms.velocity_residual(CASADI, x, y, th, t, problem.desired_speed, config.angle_in_norm)
        f = f + weights.vel * terms.velocity_loss(CASADI, vel)
    return f


def _constraint_blocks(
    problem: Problem, config: NlpConfig, x, y, th, t
) -> list[tuple[str, ca.SX, float, float]]:
    """(name, expression, lower, upper) of every analytic constraint block."""
    if config.velocity == "equality":
        delta = terms.velocity_residual(CASADI, x, y, th, t, problem.desired_speed, config.angle_in_norm)
        vel = (delta, 0.0, 0.0)
    else:
        vel = (terms.speed_margin(CASADI, x, y, t, problem.desired_speed), 0.0, np.inf)
    return [
        ("nonholonomic", terms.nonholonomic_residual(CASADI, x, y, th), 0.0, 0.0),
        ("velocity", *vel),
        ("curvature", terms.curvature_margin(CASADI, x, y, th, problem.max_curvature), 0.0, np.inf),
        ("forward", terms.forward_progress(CASADI, x, y, th), 0.0, np.inf),
        ("dt", terms.diff(t), config.dt_min, np.inf),
    ] + (
        []
        if config.accel_limit is None
        else [("acceleration", terms.longitudinal_acceleration(CASADI, x, y, t), -config.accel_limit,
               config.accel_limit)]
    )


def _variable_bounds(problem: Problem, config: NlpConfig) -> tuple[np.ndarray, np.ndarray]:
    xmin, ymin, xmax, ymax = problem.bounds
    n_int = problem.n_poses - 2
    lo = np.tile([xmin, ymin, -np.inf, config.dt_min], n_int)
    hi = np.tile([xmax, ymax, np.inf, np.inf], n_int)
    return np.append(lo, config.dt_min * (problem.n_poses - 1)), np.append(hi, np.inf)


def _check_field(field_fn: Any, k: int, config: NlpConfig) -> None:
    if config.collision == "none":
        return
    if field_fn is None:
        raise ValueError(
            f"collision={config.collision!r} needs a field function; pass one or use collision='none'"
        )
    if field_fn.n_in() != 1 or field_fn.size_in(0) != (4, k) or field_fn.size_out(0) != (1, k):
        raise ValueError(
            f"field_fn must map 4 x {k} poses to 1 x {k} logits (field.to_casadi(model, k={k})), "
            f"got {field_fn.size_in(0)} -> {field_fn.size_out(0)}"
        )


def build_analytic(problem: Problem, weights: Weights, config: NlpConfig) -> AnalyticPart:
    """The field-independent SX part of the NLP (see :class:`AnalyticPart`)."""
    k = n_field_points(problem, config)
    nz = 4 * (problem.n_poses - 2) + 1
    zs = ca.SX.sym("z", nz)
    x, y, th, t = _trajectory_vectors(problem, zs)
    blocks = _constraint_blocks(problem, config, x, y, th, t)
    r_sx = _least_squares(problem, weights, config, x, y, th, t)
    pts = _field_points(x, y, th, t, config) if k else ca.SX(4, 0)
    f_sx = _objective_terms(problem, weights, config, x, y, th, t)
    g_sx = ca.vertcat(*(b[1] for b in blocks))
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g_sx.numel())
    hess_sx = ca.hessian(lam_f * f_sx + ca.dot(lam_g, g_sx), zs)[0]
    slices, lbg, ubg, start = {}, [], [], 0
    for name, expr, lo, hi in blocks:
        m = int(expr.numel())
        slices[name] = slice(start, start + m)
        lbg.append(np.full(m, lo))
        ubg.append(np.full(m, hi))
        start += m
    lbz, ubz = _variable_bounds(problem, config)
    return AnalyticPart(
        problem=problem,
        weights=weights,
        config=config,
        nz=nz,
        functions=ca.Function("analytic", [zs], [f_sx, g_sx, r_sx, pts], ["z"], ["f", "g", "r", "P"]),
        jac_r=ca.Function("jac_r", [zs], [ca.jacobian(r_sx, zs)]),
        hess_lag=ca.Function("hess_lag_analytic", [zs, lam_f, lam_g], [hess_sx]),
        jac_p=ca.Function("jac_p", [zs], [ca.jacobian(ca.vec(pts), zs)]),
        g_slices=slices,
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
        lbz=lbz,
        ubz=ubz,
        n_field_points=k,
    )


def _field_hessian(field_fn: ca.Function, config: NlpConfig, weights: Weights, k: int) -> ca.Function:
    """(P 4 x k, lam_f, lam_col k) -> d2 gamma / dvec(P)2, gamma the field's Lagrangian share (4k x 4k).

    penalty: gamma = lam_f c sum softplus_beta(F(P)); constraint: gamma = lam_col' F(P). Built on its
    own symbols so that the fast export's block-diagonal Hessian callback is all CasADi calls.
    """
    p = ca.MX.sym("P", 4, k)
    lam_f, lam_c = ca.MX.sym("lam_f"), ca.MX.sym("lam_c", k if config.collision == "constraint" else 0)
    logits = field_fn(p).T
    if config.collision == "penalty":
        c, beta = weights.col / k, weights.softplus_beta
        gamma = lam_f * c * CASADI.sum(CASADI.softplus(logits, beta))
    else:
        gamma = ca.dot(lam_c, logits)
    return ca.Function("field_hessian", [p, lam_f, lam_c], [ca.hessian(gamma, p)[0]])


def build_nlp(
    problem: Problem,
    weights: Weights,
    field_fn: ca.Function | None,
    config: NlpConfig,
    analytic: AnalyticPart | None = None,
) -> Nlp:
    """Build the NLP of ``problem``; ``field_fn`` maps 4 x k poses to 1 x k logits, k = n_field_points.

    analytic: a part built before for the same problem, weights and config (``Nlp.with_field`` passes
    it), so that swapping the field does not regenerate the analytic derivatives.
    """
    if analytic is None:
        analytic = build_analytic(problem, weights, config)
    elif (analytic.problem, analytic.weights, analytic.config) != (problem, weights, config):
        raise ValueError("analytic part was built for another problem, weights or config")
    k = analytic.n_field_points
    _check_field(field_fn, k, config)
    z = ca.MX.sym("z", analytic.nz)
    f_ls, g_an, _, p_mx = analytic.functions(z)
    f_expr, g_parts = f_ls, [g_an]
    jr = analytic.jac_r(z)
    h_gn = ca.mtimes(jr.T, jr)
    slices, lbg, ubg = dict(analytic.g_slices), [analytic.lbg], [analytic.ubg]
    n_an = analytic.lbg.size
    n_col = k if config.collision == "constraint" else 0
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_an + n_col)
    hess = analytic.hess_lag(z, lam_f, lam_g[:n_an])
    if k:
        logits = field_fn(p_mx).T
        if config.collision == "penalty":
            c = weights.col / k
            beta = weights.softplus_beta
            f_expr = f_expr + c * CASADI.sum(CASADI.softplus(logits, beta))
            sig = 1.0 / (1.0 + ca.exp(-beta * logits))
            jf = ca.jacobian(logits, z)
            h_gn = h_gn + ca.mtimes(jf.T, ca.mtimes(ca.diag(c * beta * sig * (1 - sig)), jf))
        else:
            g_parts.append(logits)
            start = analytic.lbg.size
            slices["collision"] = slice(start, start + k)
            lbg.append(np.full(k, -np.inf))
            ubg.append(np.full(k, -float(config.collision_margin)))
        # P is piecewise linear in z, so the field's share of the Lagrangian Hessian is
        # J_P' (d2 gamma / dP2) J_P, with the block-diagonal d2/dP2 of the field export.
        jp = analytic.jac_p(z)
        h_field = _field_hessian(field_fn, config, weights, k)(p_mx, lam_f, lam_g[n_an:])
        hess = hess + ca.mtimes(jp.T, ca.mtimes(h_field, jp))
    return Nlp(
        analytic=analytic,
        z=z,
        f_expr=f_expr,
        g_expr=ca.vertcat(*g_parts),
        h_gn_expr=h_gn,
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
        g_slices=slices,
        field_fn=field_fn,
        hess_lag_fn=ca.Function(
            "hess_lag", [z, ca.MX(0, 1), lam_f, lam_g], [ca.triu(hess)], ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        ),
        lbz=analytic.lbz.copy(),
        ubz=analytic.ubz.copy(),
    )
