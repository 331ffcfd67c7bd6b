"""One status vocabulary for every solver, and each backend's return codes mapped onto it (cvxpy style)."""

from __future__ import annotations

from enum import StrEnum


class Status(StrEnum):
    """Outcome of a solve. Only SOLVED and ACCEPTABLE count as converged."""

    SOLVED = "solved"
    ACCEPTABLE = "acceptable"  # converged to the solver's looser 'acceptable' tolerances
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    NUMERICAL_ERROR = "numerical_error"
    DIVERGED = "diverged"
    FAILED = "failed"

    @property
    def converged(self) -> bool:
        return self in (Status.SOLVED, Status.ACCEPTABLE)


IPOPT_STATUS: dict[str, Status] = {
    "Solve_Succeeded": Status.SOLVED,
    "Solved_To_Acceptable_Level": Status.ACCEPTABLE,
    "Feasible_Point_Found": Status.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": Status.MAX_ITERATIONS,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Search_Direction_Becomes_Too_Small": Status.NUMERICAL_ERROR,
    "Restoration_Failed": Status.NUMERICAL_ERROR,
    "Error_In_Step_Computation": Status.NUMERICAL_ERROR,
    "Invalid_Number_Detected": Status.NUMERICAL_ERROR,
    "Not_Enough_Degrees_Of_Freedom": Status.FAILED,
    "Invalid_Problem_Definition": Status.FAILED,
    "Invalid_Option": Status.FAILED,
    "Diverging_Iterates": Status.DIVERGED,
    "User_Requested_Stop": Status.FAILED,
    "Internal_Error": Status.FAILED,
    "Insufficient_Memory": Status.FAILED,
}


def from_ipopt(return_status: str) -> Status:
    """Map IPOPT's return_status string (CasADi ``solver.stats()['return_status']``)."""
    return IPOPT_STATUS.get(return_status, Status.FAILED)
