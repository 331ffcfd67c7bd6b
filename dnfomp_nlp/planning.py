"""``plan()``: the public entry point. Initial path, the chosen method, then exact verification and metrics.

Every plan goes through the same verification (``geometry.check_trajectory`` and the goal region) and
the same metrics and residuals, whatever the method, so that a method can never report itself
collision-free. ``PlanResult.status`` is the plan's verdict (:data:`PLAN_STATUSES`), derived from the
verification and the solver's own status (``solver_status``): a plan that collides is never "solved".
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from dnfomp_nlp import planners_adam, planners_nlp, planners_sqp  # noqa: F401  (register the methods)
from dnfomp_nlp.config import config_to_dict, override
from dnfomp_nlp.geometry import CollisionReport, check_scenario, check_trajectory
from dnfomp_nlp.initial_path import initial_trajectory, lead_in_paths, time_profile
from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import Scenario, load_scenario, problem_from_scenario
from dnfomp_nlp.speed_profile import avoiding_profile, first_avoiding
from dnfomp_nlp.trajectory import Trajectory
from formulations import interrupt
from formulations.problem import residuals
from formulations.se2 import wrap_angle
from formulations.status import Status

#: the verdicts a plan can get, best first
PLAN_STATUSES = (
    "solved",  # converged, collision-free (exact geometry, moving obstacles included), in the goal region
    "collides",  # the trajectory collides, whatever the solver said
    "goal_missed",  # collision-free but not in the goal region (position, heading, time or speed)
    "max_iterations",  # collision-free and at the goal, but the solver ran out of iterations
    "time_limit",  # ... or out of time
    "infeasible",  # ... or found its constraints infeasible
    "failed",  # ... or failed otherwise (numerical trouble, divergence)
    "no_path",  # no initial path exists (recorded by the harness; plan() raises NoPathError)
    "interrupted",  # stopped by the user (recorded by the harness; plan() raises KeyboardInterrupt)
)
_SOLVER_FAILURES = {
    Status.MAX_ITERATIONS: "max_iterations",
    Status.TIME_LIMIT: "time_limit",
    Status.INFEASIBLE: "infeasible",
}
#: tolerances of the goal-region check (m, rad, s, m/s): the NLP meets its constraints to ~1e-8
GOAL_TOLERANCE = 1e-3
MIN_POSES, MAX_POSES = 3, 1000  # plan()'s bounds on n_poses


class NoPathError(ValueError):
    """No initial path connects the start to the goal on the static map."""


def one_off_seconds(timings: dict[str, float]) -> float:
    """Seconds of a plan's one-offs (the ``*_one_off`` timings: a first-time map field, a first-time C
    compile), work that every later plan on this machine reuses from the disk cache."""
    return float(sum(v for k, v in timings.items() if k.endswith("_one_off")))


def plan_status(solver_status: Status, collision_free: bool, at_goal: bool) -> str:
    """The plan's verdict (one of :data:`PLAN_STATUSES`) from its verification and the solver's status."""
    if not collision_free:
        return "collides"
    if not at_goal:
        return "goal_missed"
    if solver_status.converged:
        return "solved"
    return _SOLVER_FAILURES.get(solver_status, "failed")


def goal_misses(scenario: Scenario, trajectory: Trajectory, tol: float = GOAL_TOLERANCE) -> list[str]:
    """What of the goal region the trajectory's end misses: [] when it is inside.

    The final pose within the box around the goal pose (in its heading frame), its heading within the
    tolerance, the arrival time in the window, the last segment's speed in the speed window.
    """
    g, region = scenario.goal, scenario.goal_region
    x, y, th, t = trajectory.poses[-1]
    c, s = math.cos(g.theta), math.sin(g.theta)
    along, across = c * (x - g.x) + s * (y - g.y), -s * (x - g.x) + c * (y - g.y)
    misses = []
    if abs(along) > region.half_length + tol or abs(across) > region.half_width + tol:
        misses.append(f"position ({along:.3f}, {across:.3f}) m from the goal in its frame")
    if abs(float(wrap_angle(th - g.theta))) > region.heading_tolerance + tol:
        misses.append(f"heading {th:.3f} rad against {g.theta:.3f}")
    if region.time is not None and not region.time[0] - tol <= t <= region.time[1] + tol:
        misses.append(f"arrival at {t:.2f} s outside {list(region.time)}")
    if region.speed is not None:
        v = float(trajectory.speeds[-1])
        if not region.speed[0] - tol <= v <= region.speed[1] + tol:
            misses.append(f"arrival speed {v:.2f} m/s outside {list(region.speed)}")
    return misses


@dataclass
class PlanResult:
    """The outcome of ``plan()``.

    status: the plan's verdict (see :data:`PLAN_STATUSES`); solver_status: the solver's own status
    (``formulations.status.Status`` value), converged: whether the solver converged. collision: the
    exact ground-truth report on the dense trajectory, moving obstacles included. goal_misses: what of
    the goal region the end misses ([] = reached). timings (s): initial_path, field_training, build,
    solve, verification, total. A pickled result (e.g. from a worker process) drops what only a warm
    re-solve in the same process can use (``extra["warm_state"]``).
    """

    method: str
    seed: int
    scenario: str
    trajectory: Trajectory
    initial: Trajectory
    status: str
    solver_status: str
    converged: bool
    collision: CollisionReport
    goal_misses: list[str]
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
        return self.status == "solved"

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["extra"] = {k: v for k, v in self.extra.items() if k != "warm_state"}
        return state


def make_config(method: str, options: dict[str, Any] | None = None, parse_strings: bool = False) -> Any:
    """The method's config tree with ``options`` applied (``dnfomp_nlp.config.override``: dotted paths
    or unique leaf names, typed values). Unknown method -> ValueError; bad option -> ValueError or
    TypeError naming it."""
    if not isinstance(method, str):
        raise TypeError(f"method must be a string, got {type(method).__name__}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {', '.join(sorted(METHODS))}")
    return override(
        METHODS[method].config_cls(), options or {}, parse_strings=parse_strings, owner=f"method {method!r}"
    )


def _check_args(scenario: Any, seed: Any, n_poses: Any, initial: Any) -> Scenario:
    if isinstance(scenario, (str, os.PathLike)):
        scenario = load_scenario(scenario)
    elif not isinstance(scenario, Scenario):
        raise TypeError(
            f"scenario must be a Scenario, a built-in name or a file path, got {type(scenario).__name__}"
        )
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer, got {type(seed).__name__} {seed!r}")
    if not 0 <= seed < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {seed}")
    if isinstance(n_poses, bool) or not isinstance(n_poses, (int, np.integer)):
        raise TypeError(f"n_poses must be an integer, got {type(n_poses).__name__} {n_poses!r}")
    if not MIN_POSES <= n_poses <= MAX_POSES:
        raise ValueError(f"n_poses must be in [{MIN_POSES}, {MAX_POSES}], got {n_poses}")
    if initial is not None and not isinstance(initial, Trajectory):
        raise TypeError(f"initial must be a Trajectory or None, got {type(initial).__name__}")
    return check_scenario(scenario)


def initial_path(scenario: Scenario, n_poses: int, avoid_moving: bool = True) -> Trajectory:
    """The start trajectory every method begins from: the heading-aware, curvature-feasible path of
    ``dnfomp_nlp.initial_path`` (forward only), timed for the scenario (its recorded start speed, its
    goal time window). Raises NoPathError when none exists.

    avoid_moving: with moving obstacles, time the path with ``speed_profile.avoiding_profile`` (wait
    behind, follow or let pass the cars along this path) when that makes it collision-free, else
    try the same search after a straight lead-in (``initial_path.lead_in_paths``: the path turns
    later, so the car can wait in its own lane while a car on the lane it turns across passes; the
    first lead-in that ``speed_profile.first_avoiding`` times collision-free and inside the goal
    time window), else keep the shortest path with the desired-speed timing: where no timing
    avoids them the path itself must change (a car from behind, a stalled car), and a profile that
    only shortens the time in collision (braking hard in front of a faster car) is a worse start
    for the NLP than the neutral one."""
    try:
        full = initial_trajectory(scenario, n_poses=n_poses)
    except ValueError as err:
        raise NoPathError(str(err)) from None
    path = into_goal_box(full, scenario)
    if avoid_moving and scenario.moving_obstacles:
        timed, info = avoiding_profile(scenario, path, accel=INITIAL_ACCEL)
        if info["collision_free"]:
            return timed
        # no timing along the shortest path: the same search after a straight lead-in (the car waits
        # or creeps in its lane, then turns behind the car it let pass), shortest lead-in first
        leads = lead_in_paths(scenario, n_poses, base=full)
        timed, _ = first_avoiding(scenario, ((d, into_goal_box(p, scenario)) for d, p in leads),
                                  accel=INITIAL_ACCEL)
        if timed is not None:
            return timed
    return retimed(path, scenario)


def into_goal_box(path: Trajectory, scenario: Scenario) -> Trajectory:
    """``path`` ended where it first enters the goal region far enough to arrive in time.

    The path leads to the goal pose (the region's centre); with a goal box and a time window the end
    may come earlier: the first pose inside the box (0.25 m inside its edges, heading within the
    tolerance) that the car reaches by the window's end driving at the desired speed, else the
    first pose inside, else the whole path. Resampled to the same number of poses.
    """
    region, g = scenario.goal_region, scenario.goal
    if region.is_point or region.time is None:
        return path
    c, s = math.cos(g.theta), math.sin(g.theta)
    dx, dy = path.x - g.x, path.y - g.y
    inside = ((np.abs(c * dx + s * dy) <= max(region.half_length - 0.25, 0.0))
              & (np.abs(-s * dx + c * dy) <= max(region.half_width - 0.25, 0.0))
              & (np.abs(wrap_angle(path.theta - g.theta)) <= region.heading_tolerance))
    inside[0] = False
    if not inside.any():
        return path
    v0 = scenario.start.v
    arrival = time_profile(path.arclength, None if v0 is None else min(v0, scenario.ego.desired_speed),
                           scenario.ego.desired_speed, INITIAL_ACCEL)
    in_time = inside & (arrival <= region.time[1])
    end = int(np.flatnonzero(in_time)[-1] if in_time.any() else np.flatnonzero(inside)[0])
    if end == path.n - 1:
        return path
    return Trajectory.from_poses(path.poses[: end + 1]).respaced_arclength(path.n)


#: acceleration (m/s^2) of the initial guess's speed profile from a recorded start speed (a nominal,
#: comfortable value; the NLP then finds its own profile within its acceleration bound)
INITIAL_ACCEL = 2.0


def retimed(path: Trajectory, scenario: Scenario) -> Trajectory:
    """``path`` with times that start at the recorded start speed (if any) and arrive inside the goal
    time window (if any) when the speed limit allows: the cruise speed is lowered until it does."""
    v0, window = scenario.start.v, scenario.goal_region.time
    if v0 is None and window is None:
        return path
    s = path.arclength
    v_max = scenario.ego.desired_speed
    start = None if v0 is None else min(v0, v_max)

    def times(v_cruise: float) -> np.ndarray:
        return time_profile(s, start, v_cruise, INITIAL_ACCEL)

    t = times(v_max)
    if window is not None and t[-1] < window[0]:
        target = window[0] + 0.25 * (min(window[1], window[0] + 8.0) - window[0])
        lo, hi = 1e-3, v_max
        for _ in range(60):  # the arrival time falls as the cruise speed rises: bisection
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if times(mid)[-1] > target else (lo, mid)  # too late at mid: faster
        t = times(hi)
    return Trajectory(path.x, path.y, path.theta, t)


def plan(
    scenario: Scenario | str,
    method: str = "ipopt",
    seed: int = 0,
    n_poses: int = 100,
    initial: Trajectory | None = None,
    **options: Any,
) -> PlanResult:
    """Plan a timed trajectory for ``scenario`` with ``method`` (see ``METHODS``).

    scenario: a Scenario, a built-in name or a path. initial: a start trajectory; by default
    :func:`initial_path` with ``n_poses`` poses. options: settings of the method's config tree,
    by dotted path or unique name (e.g. ``solver={"max_iter": 50}``, ``max_iter=50``,
    ``**{"loop.n_rounds": 3}``). Raises TypeError / ValueError on bad arguments, before any work;
    NoPathError when no initial path exists.
    """
    t_start = time.perf_counter()
    scenario = _check_args(scenario, seed, n_poses, initial)
    config = make_config(method, options)
    timings: dict[str, float] = {}
    # Ctrl-C raises KeyboardInterrupt even where CasADi swallows it (while it builds a function)
    with interrupt.noting():
        t0 = time.perf_counter()
        initial = initial_path(scenario, int(n_poses)) if initial is None else initial
        timings["initial_path"] = time.perf_counter() - t0
        out = METHODS[method].run(scenario, initial, int(seed), config)
        return verified_result(scenario, method, int(seed), initial, out, config, timings, t_start)


def verified_result(
    scenario: Scenario,
    method: str,
    seed: int,
    initial: Trajectory,
    out: Any,
    config: Any,
    timings: dict[str, float],
    t_start: float,
    problem: Any = None,
) -> PlanResult:
    """The PlanResult of a method's output: exact verification (moving obstacles included), the goal
    region, metrics, residuals and the verdict. ``out`` is a ``registry.MethodOutput`` whose trajectory
    is on the scenario's clock; problem: the one it was planned for (default: the scenario's)."""
    timings = {**timings, **out.timings}
    t0 = time.perf_counter()
    report = check_trajectory(scenario, out.trajectory)
    misses = goal_misses(scenario, out.trajectory)
    timings["verification"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    if problem is None:
        problem = problem_from_scenario(scenario, out.trajectory.n)
    return PlanResult(
        method=method,
        seed=seed,
        scenario=scenario.name,
        trajectory=out.trajectory,
        initial=initial,
        status=plan_status(out.status, report.collision_free, not misses),
        solver_status=out.status.value,
        converged=out.status.converged,
        collision=report,
        goal_misses=misses,
        metrics=path_metrics(out.trajectory, desired_speed=scenario.ego.desired_speed),
        residuals=residuals(out.trajectory.poses, problem).as_dict(),
        timings=timings,
        iterations=out.iterations,
        objective=out.objective,
        rounds=out.rounds,
        trace=out.trace,
        config=config_to_dict(config),
        message=out.message,
        field=out.field,
        extra=out.extra,
    )
