"""An optional peer no one here wrote: CommonRoad's reactive planner in moving traffic (extra ``peers``).

The method ``reactive`` runs commonroad-reactive-planner (PyPI 2025.1; a sampling-based planner in the
Frenet frame of a reference path: quartic/quintic polynomials in longitudinal position s and lateral
offset d, checked for kinematics and collisions, cheapest valid sample wins) in its usual
receding-horizon loop, as the package's ``run_planner`` example does: plan a trajectory of
``horizon_steps`` steps, follow it for ``replanning_frequency`` steps, plan again from where the car is,
until the CommonRoad goal is reached or the goal's last time step has passed. It plans on the CommonRoad
file the scenario came from (``Scenario.source`` = ``"<path>#<planning problem id>"``) with the package's
own reference path (commonroad-route-planner's shortest route), collision checker (commonroad-drivability
-checker: obstacles with their recorded trajectories and the road boundary) and vehicle parameters (the
CommonRoad vehicle type, default 2 = BMW 320i). Our ``Scenario`` is not used for planning, only for the
verdict that ``plan()`` adds (``geometry.check_trajectory``). Other scenarios: ValueError.

Reference point. The planner's states (``ReactivePlannerState``, a KSState) give the rear-axle position;
its collision check places the ``length`` x ``width`` rectangle ``wb_rear_axle`` m ahead of it along the
heading. The returned ``Trajectory`` is that footprint centre (x, y, theta, t; t = 0 at the planning
problem's initial time step), and ``extra["commonroad_states"]`` holds the executed states shifted to the
vehicle centre with the planner's own ``ReactivePlannerState.shift_state_to_center``, as KSStates
(time_step, position, orientation, velocity, steering_angle), which is how the package's own
``run_evaluation`` writes its CommonRoad solution: a KS solution file can be written from them as they are.

Three things in the pip release (with commonroad-clcs 2025.2) do not fit together; this adapter works
around each without touching the installed files:

1. CLCS parameters default to None: ``ReactivePlanner.set_reference_path(reference_path=...)`` builds
   ``CoordinateSystem(ref, clcs_params=None)``, which clcs 2025.2 dereferences (AttributeError). The
   adapter builds the coordinate system itself with explicit ``CLCSParams``, the settings the package's
   ``create_coordinate_system`` picks when given None (spline smoothing of degree 3, smoothing factor
   2.0, adaptive resampling with steps 0.5-1.0 m), and passes it as ``coordinate_system=``.
2. Out of the projection domain, clcs 2025.2 raises (``CurvilinearProjectionDomainLongitudinalError`` /
   ``...LateralError`` from ``convert_to_cartesian_coords``, ``CartesianProjectionDomainError`` from
   ``convert_to_curvilinear_coords``) where the planner expects None (and rejects that sample) or a
   ValueError (its "initial state could not be transformed"). The adapter's coordinate system is a
   subclass of the package's ``CoordinateSystem`` that turns the first two into None and the third into
   ValueError, so the planner's own branches run.
3. ``plan()`` returns ``(trajectory, lon_states, lat_states)``, while the package's example loop indexes
   ``optimal[2]`` / ``optimal[3]`` of the earlier 4-tuple: :func:`unpack_plan` takes either shape.

What else the adapter decides: the kinematic checks run in-process (``debug.multiproc = False``; the
default forks 6 workers per planning cycle on this 2-core machine, same results); the planner's time
step is the scenario's dt; the goal is checked after each executed step, so a goal whose time window
already holds at the initial state (DEU_A9-3_1_T-1: only a time interval from step 0) ends after one
step rather than with a one-state trajectory; ``max_seconds`` bounds the wall time of one run.

Outcomes (``extra["outcome"]``) -> ``formulations.status.Status``: "goal_reached" -> SOLVED (the
planner's own goal check: commonroad-io's ``GoalRegion.is_reached`` on the centre-shifted state);
"goal_time_passed" (the goal's last time step passed), "no_trajectory" (no sample at any sampling level
is kinematically feasible and collision-free), "projection_domain" (the car left the reference path's
projection domain) and "planner_error" (any other exception inside the planner or its route and
coordinate-system packages) -> FAILED; "time_limit" -> TIME_LIMIT. A failure never raises: the
trajectory is what was executed up to then (when not even one step was: the start pose held for one
time step, which the verification then finds short of the goal, and the message says so).

:func:`register` adds ``reactive`` to ``dnfomp_nlp.registry.METHODS`` when the planner imports;
importing this module imports none of the CommonRoad packages and registers nothing.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dnfomp_nlp.registry import METHODS, MethodOutput, register_method
from dnfomp_nlp.trajectory import Trajectory
from formulations.status import Status


class ProjectionDomainError(ValueError):
    """A point outside the reference path's projection domain (a ValueError, which the planner expects)."""


#: outcome -> status (see the module docstring)
OUTCOME_STATUS: dict[str, Status] = {
    "goal_reached": Status.SOLVED,
    "goal_time_passed": Status.FAILED,
    "no_trajectory": Status.FAILED,
    "projection_domain": Status.FAILED,
    "planner_error": Status.FAILED,
    "time_limit": Status.TIME_LIMIT,
}

INSTALL_HINT = ("the method 'reactive' needs commonroad-reactive-planner 2025.1 (commonroad-io >= 2024.3, "
                "< 2025): pip install '.[commonroad,peers]'")


@dataclass(frozen=True)
class ReactiveConfig:
    """Settings of the reactive peer; the defaults are the planner's own (``commonroad_rp.utility.config``).

    horizon_steps: time steps of each planned trajectory (``planning.time_steps_computation``; the
    horizon is horizon_steps x the scenario's dt, 6 s at 0.1 s). replanning_frequency: steps followed
    before planning again. sampling_levels: ``sampling.num_sampling_levels``, denser sample sets tried in
    turn (levels 1 .. sampling_levels - 1) until one sample is valid. t_min: shortest sampled duration of
    the polynomials, s. d_min, d_max: sampled lateral end offsets from the reference path, m.
    continuous_collision_check: also check the swept volume between time steps (off: only the poses at
    the time steps are checked, so a plan can graze a car between them).
    vehicle_type: CommonRoad vehicle type id (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon) whose
    parameters the planner uses, or None (the scenario ego's ``vehicle_type``, else 2). max_seconds:
    wall-clock bound of one run, s. log_level: the planner's logger level ("INFO" prints every cycle).
    """

    horizon_steps: int = 60
    replanning_frequency: int = 3
    sampling_levels: int = 4
    t_min: float = 0.4
    d_min: float = -3.0
    d_max: float = 3.0
    continuous_collision_check: bool = False
    vehicle_type: int | None = None
    max_seconds: float = 300.0
    log_level: str = "ERROR"

    def __post_init__(self) -> None:
        for name in ("horizon_steps", "replanning_frequency", "sampling_levels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.horizon_steps < 2:
            raise ValueError(f"horizon_steps must be at least 2, got {self.horizon_steps}")
        if self.replanning_frequency >= self.horizon_steps:
            raise ValueError(f"replanning_frequency ({self.replanning_frequency}) must be below "
                             f"horizon_steps ({self.horizon_steps}): each plan is followed that many steps")
        if self.sampling_levels < 2:
            raise ValueError(f"sampling_levels must be at least 2 (the planner starts at level 1), got "
                             f"{self.sampling_levels}")
        if not (math.isfinite(self.t_min) and self.t_min > 0):
            raise ValueError(f"t_min must be a positive duration in s, got {self.t_min}")
        if not (math.isfinite(self.d_min) and math.isfinite(self.d_max) and self.d_min < self.d_max):
            raise ValueError(f"need finite d_min < d_max (m), got {self.d_min}, {self.d_max}")
        if self.vehicle_type is not None and self.vehicle_type not in (1, 2, 3):
            raise ValueError(f"vehicle_type must be 1, 2, 3 or None, got {self.vehicle_type!r}")
        if not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be positive, got {self.max_seconds}")
        if self.log_level not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
            raise ValueError(f"log_level must be a logging level name, got {self.log_level!r}")


def describe(config: ReactiveConfig = ReactiveConfig()) -> str:
    """A truthful one-line label of what the peer does."""
    return ("CommonRoad reactive planner 2025.1: sampling-based Frenet-frame planning along the route's "
            f"reference path, replanned every {config.replanning_frequency} steps over "
            f"{config.horizon_steps} steps, collision checks on the CommonRoad file (moving obstacles "
            "included); CommonRoad scenarios only")


# ----------------------------------------------------------------------------- pure helpers
def parse_source(source: str | None) -> tuple[Path, int | None]:
    """``"<path>#<planning problem id>"`` (or a bare path) -> (path, id or None)."""
    if not isinstance(source, str) or not source:
        raise ValueError("reactive plans CommonRoad scenarios only: this scenario has no CommonRoad source "
                         "(Scenario.source is set by the CommonRoad loader)")
    path_s, sep, pid = source.rpartition("#")
    if not sep:
        path_s, pid = source, ""
    path = Path(path_s)
    if path.suffix.lower() not in (".xml", ".pb"):
        raise ValueError(f"reactive plans CommonRoad scenarios only: source {source!r} is not a CommonRoad "
                         "file")
    if not pid:
        return path, None
    try:
        return path, int(pid)
    except ValueError:
        raise ValueError(f"source {source!r}: the planning problem id after '#' must be an integer") from None


def unpack_plan(result: Any) -> tuple[Any, list, list] | None:
    """(trajectory, lon states, lat states) of a ``ReactivePlanner.plan()`` result, or None.

    The pip release returns a 3-tuple (trajectory, lon, lat); the package's example loop was written for
    a 4-tuple whose lon/lat lists are items 2 and 3 (fix 3 of the module docstring).
    """
    if result is None:
        return None
    if not isinstance(result, tuple) or len(result) not in (3, 4):
        raise TypeError(f"ReactivePlanner.plan() returned {type(result).__name__} of unexpected shape")
    return (result[0], result[-2], result[-1])


def goal_last_step(goal) -> int | None:
    """The last time step (int) at which a commonroad-io GoalRegion can be reached, or None (no window)."""
    ends = [st.time_step.end for st in goal.state_list if getattr(st, "time_step", None) is not None]
    return int(max(ends)) if ends else None


def centre_poses(states, wb_rear_axle: float, k0: int, dt: float) -> np.ndarray:
    """(N, 4) footprint-centre poses x, y (m), theta (rad), t (s, 0 at step k0) of rear-axle states."""
    p = np.array([[s.position[0], s.position[1], s.orientation, s.time_step] for s in states], dtype=float)
    x = p[:, 0] + wb_rear_axle * np.cos(p[:, 2])
    y = p[:, 1] + wb_rear_axle * np.sin(p[:, 2])
    return np.stack([x, y, p[:, 2], (p[:, 3] - k0) * dt], axis=1)


def standstill(initial_state, dt: float) -> Trajectory:
    """The CommonRoad initial state's pose (its position is the vehicle centre) at t = 0 and t = dt."""
    x, y = (float(v) for v in initial_state.position)
    th = float(initial_state.orientation)
    return Trajectory([x, x], [y, y], [th, th], [0.0, dt])


# ----------------------------------------------------------------------------- the planner's packages
@functools.cache
def _packages() -> SimpleNamespace:
    """The planner's entry points; ImportError (naming the extra) when they are not installed."""
    try:
        import commonroad_clcs.pycrccosy as pycrccosy
        from commonroad.common.file_reader import CommonRoadFileReader
        from commonroad.scenario.state import KSState
        from commonroad_clcs.config import CLCSParams, ProcessingOption, ResamplingOption
        from commonroad_rp.reactive_planner import ReactivePlanner
        from commonroad_rp.state import ReactivePlannerState
        from commonroad_rp.utility import config as rp_config
        from commonroad_rp.utility.utils_coordinate_system import CoordinateSystem, create_initial_ref_path
    except ImportError as err:
        raise ImportError(f"{INSTALL_HINT} ({err})") from err

    class ProjectionSafeCoordinateSystem(CoordinateSystem):
        """The package's CoordinateSystem answering out-of-domain points as the planner expects (fix 2)."""

        def convert_to_cartesian_coords(self, s, d, check_proj_domain=True):
            try:
                return super().convert_to_cartesian_coords(s, d, check_proj_domain)
            except (pycrccosy.CurvilinearProjectionDomainLongitudinalError,
                    pycrccosy.CurvilinearProjectionDomainLateralError):
                return None  # the planner rejects the sample ("Out of projection domain")

        def convert_to_curvilinear_coords(self, x, y, check_proj_domain=True):
            try:
                return super().convert_to_curvilinear_coords(x, y, check_proj_domain)
            except pycrccosy.CartesianProjectionDomainError as err:
                raise ProjectionDomainError(f"({x:.2f}, {y:.2f}) is outside the projection domain") from err

    return SimpleNamespace(reader=CommonRoadFileReader, KSState=KSState, CLCSParams=CLCSParams,
                           ProcessingOption=ProcessingOption, ResamplingOption=ResamplingOption,
                           ReactivePlanner=ReactivePlanner, ReactivePlannerState=ReactivePlannerState,
                           cfg=rp_config, create_initial_ref_path=create_initial_ref_path,
                           CoordinateSystem=ProjectionSafeCoordinateSystem)


def planner_defaults() -> dict[str, Any]:
    """The installed planner's own defaults of the knobs ``ReactiveConfig`` exposes (for the tests)."""
    c = _packages().cfg
    p, s = c.PlanningConfiguration(), c.SamplingConfiguration()
    return {"horizon_steps": p.time_steps_computation, "replanning_frequency": p.replanning_frequency,
            "sampling_levels": s.num_sampling_levels, "t_min": s.t_min, "d_min": s.d_min, "d_max": s.d_max,
            "continuous_collision_check": p.continuous_collision_check,
            "vehicle_type": c.VehicleConfiguration().id_type_vehicle}


def _clcs_params(pk: SimpleNamespace):
    """The settings ``create_coordinate_system`` uses when it is given no parameters (fix 1)."""
    params = pk.CLCSParams(processing_option=pk.ProcessingOption.SPLINE_SMOOTHING)
    params.spline.degree_spline = 3
    params.spline.smoothing_factor = 2.0
    params.resampling.option = pk.ResamplingOption.ADAPTIVE
    params.resampling.min_step = 0.5
    params.resampling.max_step = 1.0
    return params


def _planner_config(pk: SimpleNamespace, config: ReactiveConfig, vehicle_type: int, dt: float, cr_scenario,
                    problem, problem_set):
    c = pk.cfg
    rp = c.ReactivePlannerConfiguration(
        vehicle=c.VehicleConfiguration(id_type_vehicle=vehicle_type),
        planning=c.PlanningConfiguration(dt=dt, time_steps_computation=config.horizon_steps,
                                         replanning_frequency=config.replanning_frequency,
                                         continuous_collision_check=config.continuous_collision_check),
        sampling=c.SamplingConfiguration(num_sampling_levels=config.sampling_levels, t_min=config.t_min,
                                         d_min=config.d_min, d_max=config.d_max),
        debug=c.DebugConfiguration(multiproc=False, logging_level=config.log_level, show_plots=False,
                                   save_plots=False),
    )
    rp.update(scenario=cr_scenario, planning_problem=problem)
    rp.planning_problem_set = problem_set
    rp.vehicle.update_vehicle_config({})  # every vehicle parameter from the CommonRoad vehicle models
    return rp


def _select_problem(problem_set, problem_id: int | None, path: Path):
    problems = problem_set.planning_problem_dict
    if not problems:
        raise ValueError(f"CommonRoad file {path} has no planning problem")
    if problem_id is None:
        return problems[min(problems)]
    if problem_id not in problems:
        raise ValueError(f"planning problem {problem_id} is not in {path}; it has {sorted(problems)}")
    return problems[problem_id]


def _ks_centre_states(pk: SimpleNamespace, states, wb_rear_axle: float) -> list:
    """The executed states at the vehicle centre as plain KSStates (CommonRoad's KS solution format)."""
    out = []
    for s in states:
        c = pk.ReactivePlannerState.shift_state_to_center(s, wb_rear_axle)
        out.append(pk.KSState(time_step=int(c.time_step), position=np.asarray(c.position, dtype=float),
                              steering_angle=float(c.steering_angle), velocity=float(c.velocity),
                              orientation=float(c.orientation)))
    return out


def _chain(err: BaseException) -> list[BaseException]:
    """err and the exceptions it was raised from or while handling, innermost last."""
    out: list[BaseException] = []
    while err is not None and err not in out:
        out.append(err)
        err = err.__cause__ or err.__context__
    return out


def _from_projection_domain(err: BaseException) -> bool:
    """Did ``err`` come from a point outside the projection domain (CLCS's errors or fix 2's ValueError)?"""
    return any(isinstance(e, ProjectionDomainError) or "ProjectionDomain" in type(e).__name__
               for e in _chain(err))


def _drive(planner, rp, last_step: int | None, t_start: float, max_seconds: float,
           trace: list) -> tuple[str, str]:
    """The receding-horizon loop; returns (outcome, message); the states are in planner.record_state_list."""
    freq = rp.planning.replanning_frequency
    optimal = None
    planner.record_state_and_input(planner.x_0)
    while True:
        step = int(planner.x_0.time_step)
        if last_step is not None and step >= last_step:
            return "goal_time_passed", f"goal not reached by its last time step {last_step}"
        if time.perf_counter() - t_start > max_seconds:
            return "time_limit", f"wall time above {max_seconds} s at time step {step}"
        k = len(planner.record_state_list) - 1
        if k % freq == 0:
            planner.set_desired_velocity(current_speed=planner.x_0.velocity)
            optimal = unpack_plan(planner.plan())
            if optimal is None:
                return "no_trajectory", f"no valid sample at any sampling level at time step {step}"
            trace.append({"iter": len(trace) + 1, "wall_s": time.perf_counter() - t_start,
                          "objective": float(planner.optimal_cost), "violation": math.nan,
                          "time_step": float(step), "plan_s": float(planner.planning_times[-1])})
        j = 1 + k % freq
        traj, lon, lat = optimal
        planner.record_state_and_input(traj.state_list[j])
        planner.reset(initial_state_cart=planner.record_state_list[-1], initial_state_curv=(lon[j], lat[j]),
                      collision_checker=planner.collision_checker,
                      coordinate_system=planner.coordinate_system)
        if planner.goal_reached():
            return "goal_reached", f"goal reached at time step {int(planner.x_0.time_step)}"


def run_reactive(scenario, initial: Trajectory | None, seed: int, config: ReactiveConfig) -> MethodOutput:
    """Run the reactive planner on the scenario's CommonRoad file (see the module docstring).

    scenario: a ``Scenario`` whose ``source`` names a CommonRoad file (else ValueError). initial: not
    used (the planner makes its own reference path). seed: unused (the planner is deterministic).
    Raises ImportError when the planner is not installed.
    """
    path, problem_id = parse_source(getattr(scenario, "source", None))
    pk = _packages()
    if not path.is_file():
        raise ValueError(f"CommonRoad file {path} (the scenario's source) does not exist")
    t0 = time.perf_counter()
    cr_scenario, problem_set = pk.reader(str(path)).open()
    problem = _select_problem(problem_set, problem_id, path)
    dt, k0 = float(cr_scenario.dt), int(problem.initial_state.time_step)
    ego_type = getattr(getattr(scenario, "ego", None), "vehicle_type", None)
    vehicle_type = config.vehicle_type or ego_type or 2
    trace: list[dict[str, float]] = []
    planner, t_build = None, 0.0
    try:
        rp = _planner_config(pk, config, vehicle_type, dt, cr_scenario, problem, problem_set)
        reference = pk.create_initial_ref_path(cr_scenario.lanelet_network, problem)
        planner = pk.ReactivePlanner(rp)
        planner.set_reference_path(coordinate_system=pk.CoordinateSystem(reference, True, _clcs_params(pk)))
        t_build = time.perf_counter() - t0
        last_step = goal_last_step(problem.goal)
        outcome, message = _drive(planner, rp, last_step, t0, config.max_seconds, trace)
    except Exception as err:  # noqa: BLE001 -- a peer's failure is a status, never a crash of the harness
        outcome = "projection_domain" if _from_projection_domain(err) else "planner_error"
        message = f"{type(err).__name__}: {err}" + "".join(
            f" (from {type(e).__name__}: {e})" for e in _chain(err)[1:2])
    if not t_build:
        t_build = time.perf_counter() - t0
    seconds = time.perf_counter() - t0 - t_build
    states = list(planner.record_state_list) if planner is not None else []
    wb_rear = float(planner.vehicle_params.wb_rear_axle) if planner is not None else 0.0
    if len(states) >= 2:
        traj = Trajectory.from_poses(centre_poses(states, wb_rear, k0, dt))
    else:
        traj = standstill(problem.initial_state, dt)
        message += "; no step was executed: the trajectory is the start pose held for one time step"
    extra = {
        "outcome": outcome,
        "scenario_path": str(path),
        "planning_problem_id": int(problem.planning_problem_id),
        "vehicle_type": int(vehicle_type),
        "vehicle_model": "KS",
        "initial_time_step": k0,
        "dt": dt,
        "commonroad_states": _ks_centre_states(pk, states, wb_rear) if states else [],
        "planning_cycles": len(trace),
    }
    return MethodOutput(
        trajectory=traj,
        status=OUTCOME_STATUS[outcome],
        iterations=len(trace),
        objective=float(trace[-1]["objective"]) if trace else math.nan,
        timings={"field_training": 0.0, "build": t_build, "solve": seconds},
        trace=trace,
        rounds=1,
        message=f"reactive planner: {message}",
        extra=extra,
    )


def available() -> bool:
    """Whether the reactive planner and its packages import here."""
    try:
        _packages()
    except ImportError:
        return False
    return True


def register() -> bool:
    """Add the method ``reactive`` to ``dnfomp_nlp.registry.METHODS`` when the planner imports.

    Called by ``compare.peers.register_peers``; importing this module registers nothing. Idempotent.
    Returns whether ``reactive`` is registered.
    """
    if "reactive" not in METHODS and available():
        register_method("reactive", ReactiveConfig, describe())(run_reactive)
    return "reactive" in METHODS
