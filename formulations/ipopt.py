"""IPOPT (through CasADi ``nlpsol``) on a :class:`formulations.nlp.Nlp`.

``solve(nlp, z0, config, warm=None) -> SolveResult``. The solver instance is built once per NLP and
option set and kept in ``nlp.cache`` (building it derives the Lagrangian Hessian, which costs more
than a warm solve). A warm start passes the previous primal point and multipliers and switches on
IPOPT's warm-start options (a separate solver instance, because IPOPT reads options at creation).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from formulations import interrupt
from formulations.nlp import Nlp
from formulations.result import SolveResult
from formulations.status import Status, from_ipopt

HESSIANS = ("exact", "limited-memory")


@dataclass(frozen=True)
class IpoptConfig:
    """IPOPT options (the subset this project varies); units: tolerances in the NLP's units, time in s.

    warm_*: the options used when ``solve`` gets warm data (the previous solution and multipliers):
    start near the solution with a small barrier parameter and small bound pushes, so IPOPT does
    not first move the iterate away from the bounds it sits on. mu_init 1e-6 took 3-5 iterations
    after a small obstacle change where 1e-4 took 5-13 (tests/test_ipopt.py's road, N = 30); on the
    replans of a planner, where a car's new schedule can move the plan far, 1e-4 took the fewest:
    329 iterations against 360 (1e-6), 349 (1e-5) and 381 (1e-3) over the 7 traffic cases x 3
    replans (car schedule -0.5 s, +0.5 s, start advanced 1 s), all 21 solved with each; worst case
    26 against 40 (faster_behind).
    tol, acceptable_*: the optimality stop. IPOPT's looser stop ("acceptable" status, not "solved";
    both count as converged) needs all of acceptable_* for acceptable_iter iterations in a row; the
    constraints are met to constr_viol_tol = acceptable_constr_viol_tol = 1e-8 either way, so the two
    stops differ only in how close to stationary the plan is. IPOPT's own defaults (tol 1e-8,
    acceptable_tol 1e-6 for 15 iterations) spent the last third of a cold solve and a quarter of a
    replan polishing digits nobody uses: with tol 1e-4 and acceptable_tol 1e-2 for 2 iterations the
    built-ins, the 7 traffic cases and random_city 0-4 took 520 cold iterations against 608 (15/15
    solved either way, plan costs within 1e-4 relative, 4 of 15 within 1e-6) and their 30 replans
    (car schedule -0.5 / +0.5 s, start advanced 1 s) 373 against 501 (30/30 solved, costs within
    2.4e-6); tol 1e-4 alone took 417, tol 1e-2 alone 405 replan iterations. A ReLU field is piecewise
    linear, so at a kink the dual infeasibility stalls while the iterate no longer moves; a planner can
    then stop on a stationary objective (acceptable_obj_change_tol) with the constraints still met.
    record_iterates: keep every iterate (for the per-iteration wall time and the best iterate of a
    failed solve); costs one copy of z per iteration.
    """

    max_iter: int = 200
    tol: float = 1e-4
    constr_viol_tol: float = 1e-8
    acceptable_tol: float = 1e-2
    acceptable_iter: int = 2
    acceptable_constr_viol_tol: float = 1e-8
    acceptable_obj_change_tol: float = 1e20
    linear_solver: str = "mumps"
    hessian: str = "exact"
    print_level: int = 0
    max_wall_time: float = 10.0
    warm_mu_init: float = 1e-4
    warm_bound_push: float = 1e-6
    record_iterates: bool = True

    def __post_init__(self) -> None:
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.max_iter < 0 or self.tol <= 0 or self.max_wall_time <= 0:
            raise ValueError("max_iter must be >= 0, tol and max_wall_time positive")


def ipopt_options(config: IpoptConfig, warm: bool) -> dict[str, Any]:
    """The ``ipopt.*`` option dict for nlpsol."""
    opts = {
        "max_iter": config.max_iter,
        "tol": config.tol,
        "constr_viol_tol": config.constr_viol_tol,
        "acceptable_tol": config.acceptable_tol,
        "acceptable_iter": config.acceptable_iter,
        "acceptable_constr_viol_tol": config.acceptable_constr_viol_tol,
        "acceptable_obj_change_tol": config.acceptable_obj_change_tol,
        "linear_solver": config.linear_solver,
        "hessian_approximation": config.hessian,
        "print_level": config.print_level,
        "max_wall_time": config.max_wall_time,
        "sb": "yes",
    }
    if warm:
        push = config.warm_bound_push
        opts.update(
            {
                "warm_start_init_point": "yes",
                "mu_init": config.warm_mu_init,
                "warm_start_bound_push": push,
                "warm_start_bound_frac": push,
                "warm_start_slack_bound_push": push,
                "warm_start_slack_bound_frac": push,
                "warm_start_mult_bound_push": push,
            }
        )
    return opts


class _Recorder(ca.Callback):
    """IPOPT intermediate callback: wall time (and, with ``keep_points``, primal point) of every iterate.

    It also asks IPOPT to stop (returns 1) once ``formulations.interrupt`` has a request: the only way
    to end an IPOPT solve early from Python, since CasADi swallows a KeyboardInterrupt raised here.
    """

    def __init__(self, nz: int, ng: int, keep_points: bool = True):
        ca.Callback.__init__(self)
        self.nz, self.ng, self.keep_points = nz, ng, keep_points
        self.times: list[float] = []
        self.points: list[np.ndarray] = []
        self.t0 = 0.0
        self.construct("ipopt_recorder", {})

    def reset(self) -> None:
        self.times, self.points, self.t0 = [], [], time.perf_counter()

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        n = ca.nlpsol_out(i)
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nz)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        if n == "f":
            return ca.Sparsity.dense(1)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        self.times.append(time.perf_counter() - self.t0)
        if self.keep_points:
            self.points.append(np.asarray(arg[0].full()).reshape(-1))
        return [1 if interrupt.requested() else 0]


def _key(config: IpoptConfig, warm: bool) -> tuple:
    """Where ``nlp.cache`` keeps the solver instance (and its recorder) for these options."""
    return ("ipopt", config, warm)


def _solver(nlp: Nlp, config: IpoptConfig, warm: bool) -> tuple[ca.Function, _Recorder | None]:
    key = _key(config, warm)
    if key not in nlp.cache:
        opts: dict[str, Any] = {"ipopt": ipopt_options(config, warm), "print_time": False}
        if config.hessian == "exact" and nlp.hess_lag_fn is not None:
            # our own Hessian: the analytic part's SX Hessian plus J_P' H_field J_P; CasADi's generic
            # one through the MX graph took ~5.7 ms a call (this ~2 ms) and 0.3 s to build
            opts["hess_lag"] = nlp.hess_lag_fn
        if nlp.jac_g_fn is not None:
            opts["jac_g"] = nlp.jac_g_fn
        rec = _Recorder(nlp.nz, nlp.ng, keep_points=config.record_iterates)  # also the Ctrl-C check
        opts["iteration_callback"] = rec
        problem = {"x": nlp.z, "p": nlp.p_sym, "f": nlp.f_expr, "g": nlp.g_expr}
        solver = ca.nlpsol("ipopt", "ipopt", problem, opts)
        nlp.cache[key] = (solver, rec)  # the recorder must live as long as the solver
    return nlp.cache[key]


def prepare(nlp: Nlp, config: IpoptConfig, warm: bool = False) -> None:
    """Build the solver instance ahead of time (so that a timed solve measures only the solve)."""
    _solver(nlp, config, warm)


def recorded_iterates(nlp: Nlp, config: IpoptConfig, warm: bool) -> tuple[list[float], list[np.ndarray]]:
    """The iterates of the last solve of ``nlp``'s solver instance for (``config``, ``warm``): their wall
    times (s from the solve's start) and primal points z (nz,), one each per IPOPT iteration, iteration
    0 first. Empty when that instance has not solved yet or ``config.record_iterates`` is False."""
    key = _key(config, warm)
    if key not in nlp.cache:
        return [], []
    rec = nlp.cache[key][1]  # its lists are replaced, not cleared, at the next solve
    return list(rec.times), list(rec.points)


def _trace(stats: dict, rec: _Recorder | None) -> list[dict[str, float]]:
    it = stats.get("iterations") or {}
    objs, inf_pr, inf_du = it.get("obj", []), it.get("inf_pr", []), it.get("inf_du", [])
    times = rec.times if rec is not None else []
    trace = []
    for i in range(len(objs)):
        row = {
            "iter": float(i),
            "objective": float(objs[i]),
            "violation": float(inf_pr[i]),
            "inf_du": float(inf_du[i]) if i < len(inf_du) else float("nan"),
        }
        row["wall_s"] = float(times[i]) if i < len(times) else float("nan")
        trace.append(row)
    return trace


#: CasADi's clocks of the NLP's function evaluations inside an IPOPT solve (``solver.stats()`` keys)
EVALUATION_CLOCKS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


def evaluation_seconds(stats: dict) -> float:
    """Wall seconds of a solve inside the NLP's function evaluations (objective, constraints and their
    derivatives, the field's callbacks among them), from CasADi's own clocks in ``stats``; the rest
    of the solve is IPOPT itself (MUMPS's factorisations and solves, the line search, the barrier
    updates) and the iteration callback."""
    return float(sum(stats.get(f"t_wall_{k}", 0.0) for k in EVALUATION_CLOCKS))


def _best_iterate(nlp: Nlp, final: np.ndarray, rec: _Recorder | None) -> np.ndarray:
    """For a failed solve: the recorded iterate with the smallest constraint violation."""
    candidates = [final] + (rec.points if rec is not None else [])
    return min(candidates, key=nlp.violation)


def solve(
    nlp: Nlp, z0: np.ndarray | None, config: IpoptConfig = IpoptConfig(), warm: dict | None = None
) -> SolveResult:
    """Solve ``nlp`` from ``z0`` (nz,), or warm from ``warm`` = {"x", "lam_x", "lam_g"} of a previous solve.

    A warm start uses ``warm["x"]`` as the primal start point when ``z0`` is None. Returns the
    solution (or, when IPOPT fails, its least-violating iterate with the failing status).
    """
    use_warm = warm is not None and "lam_g" in warm and np.size(warm["lam_g"]) == nlp.ng
    solver, rec = _solver(nlp, config, use_warm)
    x0 = np.asarray(warm["x"] if z0 is None and warm is not None else z0, dtype=float).reshape(-1)
    if x0.size != nlp.nz:
        raise ValueError(f"start point must have {nlp.nz} entries, got {x0.size}")
    args = {
        "x0": np.clip(x0, nlp.lbz, nlp.ubz),
        "p": nlp.p_value,
        "lbx": nlp.lbz,
        "ubx": nlp.ubz,
        "lbg": nlp.lbg,
        "ubg": nlp.ubg,
    }
    if use_warm:
        args["lam_x0"] = np.asarray(warm["lam_x"], dtype=float)
        args["lam_g0"] = np.asarray(warm["lam_g"], dtype=float)
    if rec is not None:
        rec.reset()
    t0 = time.perf_counter()
    with interrupt.deferring():  # Ctrl-C stops IPOPT at its next iteration, then raises KeyboardInterrupt
        sol = solver(**args)
    seconds = time.perf_counter() - t0
    stats = solver.stats()
    status = from_ipopt(str(stats.get("return_status", "")))
    z = np.asarray(sol["x"].full()).reshape(-1)
    if not status.converged:
        z = _best_iterate(nlp, z, rec)
    lam_x, lam_g = (np.asarray(sol[k].full()).reshape(-1) for k in ("lam_x", "lam_g"))
    return SolveResult(
        poses=nlp.unpack(z),
        status=status,
        iterations=int(stats.get("iter_count", 0)),
        objective=float(nlp.f(z)),
        seconds=seconds,
        trace=_trace(stats, rec),
        warm={"x": z, "lam_x": lam_x, "lam_g": lam_g},
        message=str(stats.get("return_status", "")),
        extra={
            "violation": nlp.violation(z),
            "warm_started": use_warm,
            "t_wall_total": float(stats.get("t_wall_total", seconds)),
            "evaluation_s": evaluation_seconds(stats),
        },
    )


__all__ = [
    "IpoptConfig",
    "Status",
    "evaluation_seconds",
    "ipopt_options",
    "prepare",
    "recorded_iterates",
    "solve",
]
