"""The ``sqp_osqp`` method: the NLP outer loop of ``planners_nlp`` with the SQP/OSQP solver.

Same field training, NLP, verification and refinement rounds as ``ipopt``; only the solver differs
(:mod:`formulations.sqp_osqp`: Gauss-Newton SQP, l1 merit line search, OSQP for the QPs). Warm
re-solves (``planners_nlp.resolve_warm``) pass the previous SQP solution and multipliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dnfomp_nlp.planners_nlp import NLP_SOLVERS, NlpPlanConfig, Solver, run_nlp_outer_loop
from dnfomp_nlp.registry import MethodOutput, register_method
from dnfomp_nlp.trajectory import Trajectory
from formulations import sqp_osqp
from formulations.nlp import Nlp
from formulations.result import SolveResult


@dataclass(frozen=True)
class SqpPlanConfig(NlpPlanConfig):
    """The ``sqp_osqp`` method: the NLP planner settings plus the SQP options."""

    solver: sqp_osqp.SqpConfig = sqp_osqp.SqpConfig()


def sqp_solver(config: SqpPlanConfig) -> Solver:
    """SQP/OSQP for the outer loop."""
    opts = config.solver

    def solve_fn(nlp: Nlp, z0: np.ndarray, warm: dict | None) -> SolveResult:
        return sqp_osqp.solve(nlp, z0, opts, warm=warm)

    def prepare_fn(nlp: Nlp, warm: bool) -> None:
        sqp_osqp.prepare(nlp, opts)

    return Solver("sqp_osqp", solve_fn, prepare_fn)


NLP_SOLVERS["sqp_osqp"] = sqp_solver


@register_method("sqp_osqp", SqpPlanConfig, "DNFOMP as an NLP: SQP with a Gauss-Newton Hessian, l1-merit "
                 "line search and OSQP for the QPs (aimed at warm-started replanning)")
def run_sqp(scenario, initial: Trajectory, seed: int, config: SqpPlanConfig) -> MethodOutput:
    return run_nlp_outer_loop(scenario, initial, seed, config, sqp_solver(config))
