"""The weighted cost terms, composed once (Theseus style: an objective is a list of named terms).

Each :class:`Term` is a residual vector ``r`` (numpy, torch or CasADi, through :mod:`formulations.ops`)
and a scale, with ``loss = scale(N) * sum(r^2)``; its weight is the ``Weights`` field of the same
name. Every consumer composes the same list:

- the NLP objective (``formulations.nlp``): ``sum_j w_j loss_j`` over the terms the formulation keeps
  in the objective (:func:`objective_terms`), and its Gauss-Newton form ``0.5 ||r_ls||^2`` with
  ``r_ls = [sqrt(2 w_j scale_j) r_j]`` (:func:`least_squares`);
- ``formulations.problem.trajectory_cost``: the paper's loss at zero multipliers without the collision
  term (:data:`COST_TERMS`), the one number every method is compared by;
- the Adam/Lagrange baseline (``formulations.adam``): every term with the ``baseline`` role, plus the
  multiplier terms ``c_j sum(lambda_j r_j)`` of the terms that have multipliers (:func:`lagrangian`).

Adding a term is one entry in :data:`TERMS` (and its weight in ``Weights``); tests check that every
consumer sees the same sum. The collision term is not here: it is evaluated on field points that
each formulation chooses (``terms.collision_penalty``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from formulations import terms
from formulations.ops import Ops


class Traj(NamedTuple):
    """A full trajectory as four vectors of length N (start and goal included): m, m, rad, s."""

    x: Any
    y: Any
    theta: Any
    t: Any


@dataclass(frozen=True)
class Context:
    """What the residuals read besides the trajectory: problem constants and term settings."""

    desired_speed: float  # m/s
    max_curvature: float  # 1/m
    bounds: tuple[float, float, float, float]  # m
    angle_weight: float = 5.0
    constr_quadratic: float = 100.0
    angle_in_norm: bool = True


ResidualFn = Callable[[Ops, Traj, Context], Any]


@dataclass(frozen=True)
class Term:
    """One weighted term: ``loss = scale(N) * sum(r^2)`` with ``r = residual(ops, traj, ctx)``.

    name: the ``Weights`` field that weighs it. roles: where it is used ("objective": the NLP's
    objective, "cost": trajectory_cost, "baseline": the Adam/Lagrange loss). multiplier: for terms
    the baseline also drives with Lagrange multipliers, the coefficient c of ``c sum(lambda r)``
    as a function of N (the paper's L_vel has ``-mean(lambda delta)``, L_constr ``+sum(lambda delta)``).
    """

    name: str
    residual: ResidualFn
    scale: Callable[[int, Context], float]
    roles: frozenset[str]
    multiplier: Callable[[int], float] | None = None


def _per_segment(n: int, ctx: Context) -> float:
    return 1.0 / (n - 1)


def _one(n: int, ctx: Context) -> float:
    return 1.0


def _dist(ops: Ops, tr: Traj, ctx: Context) -> Any:
    dth = ctx.angle_weight * terms.heading_steps(ops, tr.theta)
    return ops.concat([terms.diff(tr.x), terms.diff(tr.y), dth])


def _time(ops: Ops, tr: Traj, ctx: Context) -> Any:
    return terms.diff(tr.t)


def _vel(ops: Ops, tr: Traj, ctx: Context) -> Any:
    return terms.velocity_residual(ops, tr.x, tr.y, tr.theta, tr.t, ctx.desired_speed, ctx.angle_in_norm)


def _nonholonomic(ops: Ops, tr: Traj, ctx: Context) -> Any:
    return terms.nonholonomic_residual(ops, tr.x, tr.y, tr.theta)


def _curvature(ops: Ops, tr: Traj, ctx: Context) -> Any:
    return ops.relu(-terms.curvature_margin(ops, tr.x, tr.y, tr.theta, ctx.max_curvature))


def _backward(ops: Ops, tr: Traj, ctx: Context) -> Any:
    return ops.relu(-terms.forward_progress(ops, tr.x, tr.y, tr.theta))


def _bounds(ops: Ops, tr: Traj, ctx: Context) -> Any:
    xmin, ymin, xmax, ymax = ctx.bounds
    x, y = tr.x, tr.y
    return ops.concat([ops.relu(xmin - x), ops.relu(x - xmax), ops.relu(ymin - y), ops.relu(y - ymax)])


_ALL = frozenset({"objective", "cost", "baseline"})

#: the terms, in the order the losses are summed
TERMS: tuple[Term, ...] = (
    # L_dist: Laplacian/CHOMP smoothness with the heading step weighted inside the square
    Term("dist", _dist, _one, _ALL),
    # L_time = mean(dt^2)
    Term("time", _time, _per_segment, _ALL),
    # L_vel = mean(delta_vel^2 - lambda delta_vel); an objective term only while the speed is a limit
    # (max_speed), a constraint in the equality formulation
    Term("vel", _vel, _per_segment, _ALL, multiplier=lambda n: -1.0 / (n - 1)),
    # L_constr = sum(lambda delta_nh) + c sum(delta_nh^2); the NLP enforces delta_nh = 0 instead
    Term("constr", _nonholonomic, lambda n, ctx: ctx.constr_quadratic, frozenset({"cost", "baseline"}),
         multiplier=lambda n: 1.0),
    # the NFOMP code's penalties for what the NLP states as inequality constraints
    Term("curvature", _curvature, _one, frozenset({"baseline"})),
    Term("backward", _backward, _one, frozenset({"baseline"})),
    Term("bounds", _bounds, _one, frozenset({"baseline"})),
)
TERM_BY_NAME: dict[str, Term] = {t.name: t for t in TERMS}
COST_TERMS: tuple[Term, ...] = tuple(t for t in TERMS if "cost" in t.roles)
BASELINE_TERMS: tuple[Term, ...] = tuple(t for t in TERMS if "baseline" in t.roles)


def objective_terms(velocity_is_constraint: bool) -> tuple[Term, ...]:
    """The NLP's objective terms; ``vel`` leaves the objective when the speed is an equality constraint."""
    return tuple(
        t for t in TERMS if "objective" in t.roles and not (velocity_is_constraint and t.name == "vel")
    )


def context(problem: Any, weights: Any, angle_in_norm: bool = True) -> Context:
    """The Context of a ``formulations.problem.Problem`` and ``Weights``."""
    return Context(
        desired_speed=float(problem.desired_speed),
        max_curvature=float(problem.max_curvature),
        bounds=tuple(problem.bounds),
        angle_weight=float(weights.angle_weight),
        constr_quadratic=float(weights.constr_quadratic),
        angle_in_norm=angle_in_norm,
    )


def _n(ops: Ops, tr: Traj) -> int:
    return int(ops.size(tr.x))


def losses(ops: Ops, tr: Traj, ctx: Context, selected: tuple[Term, ...]) -> dict[str, Any]:
    """Unweighted loss of each selected term, by name."""
    n = _n(ops, tr)
    return {t.name: t.scale(n, ctx) * ops.sum(t.residual(ops, tr, ctx) ** 2) for t in selected}


def weighted_sum(ops: Ops, tr: Traj, ctx: Context, weights: Any, selected: tuple[Term, ...]) -> Any:
    """``sum_j w_j loss_j`` over the selected terms."""
    parts = losses(ops, tr, ctx, selected)
    return sum(getattr(weights, t.name) * parts[t.name] for t in selected)


def least_squares(ops: Ops, tr: Traj, ctx: Context, weights: Any, selected: tuple[Term, ...]) -> Any:
    """The stacked residual r with ``0.5 ||r||^2 == weighted_sum(...)`` (for Gauss-Newton)."""
    n = _n(ops, tr)
    return ops.concat(
        [(2.0 * getattr(weights, t.name) * t.scale(n, ctx)) ** 0.5 * t.residual(ops, tr, ctx)
         for t in selected]
    )


def lagrangian(
    ops: Ops, tr: Traj, ctx: Context, selected: tuple[Term, ...], multipliers: dict[str, Any]
) -> dict[str, Any]:
    """Unweighted loss of each term plus its multiplier term ``c(N) sum(lambda r)`` where it has
    multipliers (``multipliers[name]``, one per residual entry); by name."""
    n = _n(ops, tr)
    out = {}
    for t in selected:
        r = t.residual(ops, tr, ctx)
        value = t.scale(n, ctx) * ops.sum(r**2)
        if t.multiplier is not None and t.name in multipliers:
            value = value + t.multiplier(n) * ops.sum(multipliers[t.name] * r)
        out[t.name] = value
    return out
