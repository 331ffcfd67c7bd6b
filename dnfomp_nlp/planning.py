"""``plan()``: the public entry point. A* start, the chosen method, then exact verification and metrics.

Every plan goes through the same verification (``geometry.check_trajectory``) and the same metrics and
residuals, whatever the method, so that a method can never report itself collision-free.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

from dnfomp_nlp import planners_adam, planners_nlp, planners_sqp  # noqa: F401  (register the methods)
from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import CollisionReport, check_trajectory
from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import Scenario, load_scenario, problem_from_scenario
from dnfomp_nlp.trajectory import Trajectory
from formulations.problem import replace_checked, residuals


@dataclass
class PlanResult:
    """The outcome of ``plan()``.

    status: the solver's status (``formulations.status.Status`` value as a string). collision_free:
    the exact ground-truth verdict on the dense trajectory, including the moving obstacles.
    ``success`` needs both. timings (s): astar, field_training, build, solve, verification, total.
    """

    method: str
    seed: int
    scenario: str
    trajectory: Trajectory
    initial: Trajectory
    status: str
    converged: bool
    collision: CollisionReport
    metrics: dict[str, float]
    residuals: dict[str, float]
    timings: dict[str, float]
    iterations: int
    objective: float
    rounds: int
    trace: list[dict[str, float]] = dc_field(default_factory=list)
    config: dict[str, Any] = dc_field(default_factory=dict)
    message: str = ""
    field: Any = None
    extra: dict[str, Any] = dc_field(default_factory=dict)

    @property
    def collision_free(self) -> bool:
        return bool(self.collision.collision_free)

    @property
    def success(self) -> bool:
        return self.converged and self.collision_free


def make_config(method: str, options: dict[str, Any]) -> Any:
    """The method's frozen config with ``options`` applied; unknown method or key -> ValueError."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {', '.join(sorted(METHODS))}")
    return replace_checked(METHODS[method].config_cls(), options)


def plan(
    scenario: Scenario | str,
    method: str = "ipopt",
    seed: int = 0,
    n_poses: int = 100,
    initial: Trajectory | None = None,
    **options: Any,
) -> PlanResult:
    """Plan a timed trajectory for ``scenario`` with ``method`` (see ``METHODS``).

    scenario: a Scenario, a built-in name or a path. initial: a start trajectory; by default the A*
    path of the static map timed at the desired speed, with ``n_poses`` poses. options: fields of the
    method's config dataclass. Raises ValueError on an unknown method or option, or an impossible start.
    """
    t_start = time.perf_counter()
    if isinstance(scenario, str):
        scenario = load_scenario(scenario)
    config = make_config(method, options)
    timings: dict[str, float] = {}
    if initial is None:
        t0 = time.perf_counter()
        initial = astar_trajectory(scenario, n_poses=n_poses)
        timings["astar"] = time.perf_counter() - t0
    else:
        timings["astar"] = 0.0
    out = METHODS[method].run(scenario, initial, seed, config)
    timings.update(out.timings)
    t0 = time.perf_counter()
    report = check_trajectory(scenario, out.trajectory)
    timings["verification"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    problem = problem_from_scenario(scenario, out.trajectory.n)
    return PlanResult(
        method=method,
        seed=seed,
        scenario=scenario.name,
        trajectory=out.trajectory,
        initial=initial,
        status=out.status.value,
        converged=out.status.converged,
        collision=report,
        metrics=path_metrics(out.trajectory, desired_speed=scenario.ego.desired_speed),
        residuals=residuals(out.trajectory.poses, problem).as_dict(),
        timings=timings,
        iterations=out.iterations,
        objective=out.objective,
        rounds=out.rounds,
        trace=out.trace,
        config=dataclasses.asdict(config),
        message=out.message,
        field=out.field,
        extra=out.extra,
    )
