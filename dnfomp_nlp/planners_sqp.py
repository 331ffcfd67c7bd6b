"""The ``sqp_osqp`` method: the NLP outer loop of ``planners_nlp`` with the SQP/OSQP solver.

Same field training, NLP, verification and refinement rounds as ``ipopt``; only the solver differs
(:mod:`formulations.sqp_osqp`: Gauss-Newton SQP, l1 merit line search, OSQP for the QPs). Warm
re-solves (``planners_nlp.resolve_warm``) pass the previous SQP solution and multipliers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dnfomp_nlp.planners_nlp import OuterLoopConfig, PrepareFn, SolveFn, run_nlp_outer_loop
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.trajectory import Trajectory
from formulations import sqp_osqp
from formulations.nlp import Nlp
from formulations.result import SolveResult


@dataclass(frozen=True)
class SqpPlanConfig(OuterLoopConfig):
    """The ``sqp_osqp`` method: the outer loop plus the SQP options (see formulations.sqp_osqp.SqpConfig).

    Every field named like a SqpConfig field is passed to it; the rest of SqpConfig keeps its defaults.
    """

    max_iter: int = 200
    max_seconds: float = 10.0
    hessian: str = "gauss_newton"
    tol_stationarity: float = 1e-6
    tol_primal: float = 1e-8
    osqp_eps_abs: float = 1e-5
    osqp_eps_rel: float = 1e-5
    osqp_polishing: bool = True


def sqp_config(config: SqpPlanConfig) -> sqp_osqp.SqpConfig:
    """The solver config: the SqpConfig-named fields of the method config."""
    names = {f.name for f in dataclasses.fields(sqp_osqp.SqpConfig)}
    return sqp_osqp.SqpConfig(**{f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                                 if f.name in names})


def sqp_solver(config: SqpPlanConfig) -> tuple[SolveFn, PrepareFn]:
    """The (solve_fn, prepare_fn) pair of SQP/OSQP for ``run_nlp_outer_loop``."""
    opts = sqp_config(config)

    def solve_fn(nlp: Nlp, z0: np.ndarray, warm: dict | None) -> SolveResult:
        return sqp_osqp.solve(nlp, z0, opts, warm=warm)

    def prepare_fn(nlp: Nlp, warm: bool) -> None:
        sqp_osqp.prepare(nlp, opts)

    return solve_fn, prepare_fn


@register_method("sqp_osqp", SqpPlanConfig, "DNFOMP as an NLP: SQP with a Gauss-Newton Hessian, l1-merit "
                 "line search and OSQP for the QPs (aimed at warm-started replanning)")
def run_sqp(scenario, initial: Trajectory, seed: int, config: SqpPlanConfig) -> MethodOutput:
    solve_fn, prepare_fn = sqp_solver(config)
    return run_nlp_outer_loop(scenario, initial, seed, config, "sqp_osqp", solve_fn, prepare_fn)
