"""A plan -> CommonRoad KS states on the scenario's time grid -> a CommonRoad solution file.

``ks_states`` turns a plan (``Trajectory`` of footprint-centre poses at free, uneven times) into
states of CommonRoad's kinematic single-track model (KS) at the time steps k0, k0 + 1, ... that
the drivability checker accepts as a feasible trajectory:

- The grid: K = ceil(T / dt) steps for a plan of duration T; the plan is followed on the grid at
  its own times, and the last step continues its last segment (speed, heading) for the K dt - T
  (< dt) s past its arrival, so that the last state is at a whole time step. Arrival windows whose
  ends are whole time steps (CommonRoad's) stay satisfied.
- The fit: a small CasADi/IPOPT problem over piecewise-constant inputs (steering rate, acceleration)
  per step, integrated like the checker integrates (the KS ODE of ``vehiclemodels`` with the input
  held over the step; here RK4 with ``RK4_SUBSTEPS`` sub-steps, then re-integrated with scipy's
  odeint, the checker's integrator), from exactly the recorded initial state (position, heading,
  speed; the initial steering angle, which CommonRoad's initial state does not carry, is free),
  tracking the plan's footprint centres and headings. Constraints, each with the relative margin
  ``LIMIT_MARGIN`` inside the vehicle's limit: steering angle and steering rate, acceleration
  (and ``a v <= a_max v_switch``, the engine limit the KS model clips to), the friction circle
  ``a^2 + (v psi')^2 <= a_max^2`` that the checker tests, 0 <= v <= v_max; when the plan ends in
  the scenario's goal region (or within ``GOAL_SNAP`` of it), the last state inside its box, heading
  tolerance and speed window (dropped, and said so, when that makes the fit infeasible).
- The output: states whose position is the footprint centre (CommonRoad's KS state position, see
  ``vehicle``), their inputs, and how far the converted motion departs from the plan.

The checker (``commonroad_dc.feasibility.feasibility_checker.trajectory_feasibility``) rebuilds, for
each pair of consecutive states, an input in the bounds by SLSQP from the first state and accepts
the step when the simulated next state is within 0.02 m in x and y and 0.03 rad in heading
(rounded to 4 decimals); the steering angle and speed of the next state are not compared, but the
next step starts from them. Our states are the re-integration of the fitted inputs, so each step is
reproduced up to the integrator's tolerance.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dnfomp_nlp.commonroad.vehicle import DEFAULT_VEHICLE_TYPE, VEHICLE_TYPES, vehicle_parameters
from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import wrap_angle

RK4_SUBSTEPS = 4  # RK4 steps per time step in the fit (the error is far below the checker's 0.02 m)
LIMIT_MARGIN = 0.02  # relative margin kept inside each vehicle limit (the checker rounds to 4 decimals)
HEADING_WEIGHT = 10.0  # m^2 per rad^2: 0.1 rad off counts like 0.32 m off
INPUT_WEIGHT = 1e-3  # on steering rate (rad/s)^2 and acceleration (m/s^2)^2 / 100, per step
SMOOTH_WEIGHT = 1e-2  # on the change of steering rate and acceleration between steps
GOAL_SNAP = 0.5  # m (and rad): a plan ending this close to the goal region is pulled into it
MAX_STEPS = 3000  # time steps a conversion accepts (300 s at CommonRoad's usual 0.1 s)


@dataclass(frozen=True, eq=False)
class KSStates:
    """KS states on the time grid and how they were obtained.

    time_step (K+1,) int: CommonRoad time steps k0 .. k0 + K. x, y (K+1,), m: the vehicle centre
    (CommonRoad's KS position = our footprint centre). steering_angle (rad), velocity (m/s),
    orientation (rad, continuous, starting at the recorded heading) (K+1,). steering_rate (rad/s),
    acceleration (m/s^2) (K,): the input held over each step. dt (s). vehicle_type.
    status: IPOPT's return status of the fit. goal_constrained: the last state was constrained to
    the goal region (False: there is none, or that fit was infeasible and it was dropped).
    max_position_error (m), max_heading_error (rad): largest departure from the plan on the grid.
    within_limits: every input and state within the vehicle's limits (checked after the
    re-integration, margin not included).
    """

    time_step: np.ndarray
    x: np.ndarray
    y: np.ndarray
    steering_angle: np.ndarray
    velocity: np.ndarray
    orientation: np.ndarray
    steering_rate: np.ndarray
    acceleration: np.ndarray
    dt: float
    vehicle_type: int
    status: str
    goal_constrained: bool
    max_position_error: float
    max_heading_error: float
    within_limits: bool

    def __len__(self) -> int:
        return int(self.time_step.size)

    def centres(self) -> Trajectory:
        """The footprint centres on the grid as a Trajectory (t = 0 at k0)."""
        t = (self.time_step - self.time_step[0]) * self.dt
        return Trajectory(self.x, self.y, wrap_angle(self.orientation), t)

    def to_commonroad(self) -> list:
        """commonroad-io ``KSState`` objects, one per time step."""
        from commonroad.scenario.state import KSState

        return [
            KSState(time_step=int(k), position=np.array([x, y]), steering_angle=float(d), velocity=float(v),
                    orientation=float(o))
            for k, x, y, d, v, o in zip(self.time_step, self.x, self.y, self.steering_angle, self.velocity,
                                        self.orientation, strict=True)
        ]  # fmt: skip

    def to_dict(self) -> dict:
        """JSON-ready summary (arrays as lists)."""
        d = {
            k: getattr(self, k).tolist()
            for k in (
                "time_step",
                "x",
                "y",
                "steering_angle",
                "velocity",
                "orientation",
                "steering_rate",
                "acceleration",
            )
        }
        d.update(
            dt=self.dt,
            vehicle_type=self.vehicle_type,
            status=self.status,
            goal_constrained=self.goal_constrained,
            max_position_error=self.max_position_error,
            max_heading_error=self.max_heading_error,
            within_limits=self.within_limits,
        )
        return d


@dataclass(frozen=True)
class _Limits:
    l: float  # wheelbase a + b, m
    b: float  # centre -> rear axle, m
    d_min: float
    d_max: float  # steering angle, rad
    dd_min: float
    dd_max: float  # steering rate, rad/s
    a_max: float  # m/s^2
    v_max: float
    v_switch: float  # m/s

    @classmethod
    def of(cls, p) -> _Limits:
        return cls(
            float(p.a + p.b),
            float(p.b),
            float(p.steering.min),
            float(p.steering.max),
            float(p.steering.v_min),
            float(p.steering.v_max),
            float(p.longitudinal.a_max),
            float(p.longitudinal.v_max),
            float(p.longitudinal.v_switch),
        )


def _goal_constraint(scenario, end: np.ndarray):
    """The goal region as the fit's terminal constraint, when the plan's end ``end`` (x, y, theta)
    lies in it or within ``GOAL_SNAP`` m / rad of it; None otherwise (a plan that misses the goal is
    converted as it is, and the checker says so)."""
    gr, g = scenario.goal_region, scenario.goal
    if gr.is_point and gr.speed is None:
        return None
    c, s = math.cos(g.theta), math.sin(g.theta)
    du, dv = end[0] - g.x, end[1] - g.y
    along, across = c * du + s * dv, -s * du + c * dv
    turn = abs(float(wrap_angle(end[2] - g.theta)))
    near = (abs(along) <= gr.half_length + GOAL_SNAP and abs(across) <= gr.half_width + GOAL_SNAP
            and turn <= gr.heading_tolerance + GOAL_SNAP)  # fmt: skip
    if not near:
        return None
    return (g.x, g.y, g.theta, gr.half_length, gr.half_width, gr.heading_tolerance, gr.speed)


def _grid_reference(trajectory: Trajectory, dt: float) -> tuple[int, np.ndarray]:
    """(K, plan poses (K+1, 4) on the grid): the plan at its own times k dt, K = ceil(T / dt).

    The plan's clock is kept (scaling it onto round(T / dt) steps moved the car by up to half a
    step against the moving cars: 0.9 m at 20 m/s, through a 0.4 m clearance); the last grid time
    K dt >= T continues the plan's last segment at its speed and heading for the remaining
    K dt - T < dt s (a whole-step window end that the plan meets, the last state meets too).
    """
    duration = trajectory.duration
    k = max(1, math.ceil(duration / dt - 1e-9))
    tau = trajectory.t[0] + dt * np.arange(k + 1)
    ref = trajectory.at(np.minimum(tau, trajectory.t[-1]))
    extra = tau[-1] - trajectory.t[-1]
    if extra > 0.0:
        x, y, th, t = trajectory.poses[-2:].T
        v = math.hypot(x[1] - x[0], y[1] - y[0]) / (t[1] - t[0])
        ref[-1, 0] += v * extra * math.cos(th[1])
        ref[-1, 1] += v * extra * math.sin(th[1])
    ref[:, 3] = tau
    return k, ref


def _initial_guess(ref: np.ndarray, psi0: float, v0: float, lim: _Limits, dt: float) -> np.ndarray:
    """(K+1, 5) rear-axle states x, y, delta, v, psi from the plan's grid poses."""
    psi = np.unwrap(np.concatenate([[psi0], ref[1:, 2]]))
    rx = ref[:, 0] - lim.b * np.cos(psi)
    ry = ref[:, 1] - lim.b * np.sin(psi)
    step = np.hypot(np.diff(rx), np.diff(ry)) / dt
    v = np.concatenate([[v0], 0.5 * (step[:-1] + step[1:]) if step.size > 1 else [], [step[-1]]])
    v = np.clip(v, 0.0, lim.v_max * (1.0 - LIMIT_MARGIN))
    rate = np.gradient(psi, dt) if psi.size > 1 else np.zeros_like(psi)
    delta = np.arctan(lim.l * rate / np.maximum(v, 0.5))
    delta = np.clip(delta, lim.d_min * (1 - LIMIT_MARGIN), lim.d_max * (1 - LIMIT_MARGIN))
    return np.column_stack([rx, ry, delta, v, psi])


def _fit(
    ref: np.ndarray, x0: np.ndarray, lim: _Limits, dt: float, goal
) -> tuple[np.ndarray, np.ndarray, str]:
    """IPOPT fit of inputs (K, 2); returns (states (K+1, 5), inputs (K, 2), status).

    x0: (5,) the initial rear-axle state (its steering angle is only the initial guess). goal:
    None or (gx, gy, gtheta, half_length, half_width, heading_tolerance, speed (lo, hi) | None).
    """
    import casadi as ca

    k_steps = ref.shape[0] - 1
    m = 1.0 - LIMIT_MARGIN
    opti = ca.Opti()
    X = opti.variable(5, k_steps + 1)
    U = opti.variable(2, k_steps)

    xs, us = ca.MX.sym("x", 5), ca.MX.sym("u", 2)
    rhs = ca.vertcat(
        xs[3] * ca.cos(xs[4]), xs[3] * ca.sin(xs[4]), us[0], us[1], xs[3] / lim.l * ca.tan(xs[2])
    )
    f = ca.Function("f", [xs, us], [rhs])
    h = dt / RK4_SUBSTEPS
    xe = xs
    for _ in range(RK4_SUBSTEPS):
        k1 = f(xe, us)
        k2 = f(xe + 0.5 * h * k1, us)
        k3 = f(xe + 0.5 * h * k2, us)
        k4 = f(xe + h * k3, us)
        xe = xe + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("step", [xs, us], [xe]).map(k_steps)
    opti.subject_to(X[:, 1:] == step(X[:, :-1], U))

    opti.subject_to(X[[0, 1, 3, 4], 0] == x0[[0, 1, 3, 4]])
    opti.subject_to(opti.bounded(lim.d_min * m, X[2, :], lim.d_max * m))
    opti.subject_to(opti.bounded(0.0, X[3, :], lim.v_max * m))
    opti.subject_to(opti.bounded(lim.dd_min * m, U[0, :], lim.dd_max * m))
    opti.subject_to(opti.bounded(-lim.a_max * m, U[1, :], lim.a_max * m))
    engine = lim.a_max * lim.v_switch * m
    opti.subject_to(U[1, :] * X[3, :-1] <= engine)
    opti.subject_to(U[1, :] * X[3, 1:] <= engine)
    lateral = X[3, :-1] ** 2 * ca.tan(X[2, :-1]) / lim.l
    opti.subject_to(U[1, :] ** 2 + lateral**2 <= (lim.a_max * m) ** 2)

    cx = X[0, :] + lim.b * ca.cos(X[4, :])
    cy = X[1, :] + lim.b * ca.sin(X[4, :])
    psi_ref = np.unwrap(np.concatenate([[x0[4]], ref[1:, 2]]))
    cost = ca.sumsqr(cx - ref[:, 0].reshape(1, -1)) + ca.sumsqr(cy - ref[:, 1].reshape(1, -1))
    cost += HEADING_WEIGHT * ca.sumsqr(X[4, :] - psi_ref.reshape(1, -1))
    cost += INPUT_WEIGHT * (ca.sumsqr(U[0, :]) + 0.01 * ca.sumsqr(U[1, :]))
    if k_steps > 1:
        cost += SMOOTH_WEIGHT * (ca.sumsqr(ca.diff(U[0, :], 1, 1)) + 0.01 * ca.sumsqr(ca.diff(U[1, :], 1, 1)))
    if goal is not None:
        gx, gy, gth, hl, hw, tol, speed = goal
        gth = gth + 2.0 * math.pi * round((psi_ref[-1] - gth) / (2.0 * math.pi))
        du, dv = cx[-1] - gx, cy[-1] - gy
        opti.subject_to(opti.bounded(-hl, math.cos(gth) * du + math.sin(gth) * dv, hl))
        opti.subject_to(opti.bounded(-hw, -math.sin(gth) * du + math.cos(gth) * dv, hw))
        opti.subject_to(opti.bounded(gth - tol, X[4, -1], gth + tol))
        if speed is not None:
            opti.subject_to(opti.bounded(speed[0], X[3, -1], speed[1]))
    opti.minimize(cost)

    guess = _initial_guess(ref, x0[4], x0[3], lim, dt)
    guess[0] = x0
    opti.set_initial(X, guess.T)
    u_guess = np.column_stack([np.diff(guess[:, 2]) / dt, np.diff(guess[:, 3]) / dt])
    u_guess[:, 0] = np.clip(u_guess[:, 0], lim.dd_min * m, lim.dd_max * m)
    u_guess[:, 1] = np.clip(u_guess[:, 1], -lim.a_max * m, lim.a_max * m)
    opti.set_initial(U, u_guess.T)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 500, "tol": 1e-8,
                                                 "sb": "yes", "mu_strategy": "adaptive"})  # fmt: skip
    try:
        sol = opti.solve()
        status = sol.stats()["return_status"]
        xv, uv = np.array(sol.value(X)).reshape(5, -1).T, np.array(sol.value(U)).reshape(2, -1).T
    except RuntimeError:
        status = opti.stats()["return_status"]
        xv = np.array(opti.debug.value(X)).reshape(5, -1).T
        uv = np.array(opti.debug.value(U)).reshape(2, -1).T
    return xv, uv, status


def _ks_rhs(x, u, p):
    """The KS right-hand side of commonroad-vehicle-models (the checker's dynamics)."""
    from vehiclemodels.vehicle_dynamics_ks import vehicle_dynamics_ks

    return vehicle_dynamics_ks(x, u, p)


def _reintegrate(
    x0: np.ndarray, inputs: np.ndarray, p, lim: _Limits, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """States (K+1, 5) from ``x0`` under ``inputs`` (K, 2), each held over one step, integrated with
    scipy's odeint as the checker does. Inputs are first clipped into the limits with the margin
    (the friction circle from the current state), so the result is feasible whatever the fit did."""
    from scipy.integrate import odeint

    m = 1.0 - LIMIT_MARGIN
    states = [np.asarray(x0, dtype=float)]
    used = []
    for u in inputs:
        x = states[-1]
        rate = float(np.clip(u[0], lim.dd_min * m, lim.dd_max * m))
        acc = float(np.clip(u[1], -lim.a_max * m, lim.a_max * m))
        lateral = x[3] ** 2 * math.tan(x[2]) / lim.l
        room = math.sqrt(max((lim.a_max * m) ** 2 - lateral**2, 0.0))
        acc = float(np.clip(acc, -room, room))
        if x[3] > 0.0:
            acc = min(acc, lim.a_max * lim.v_switch * m / max(x[3], 1e-9))
        uu = np.array([rate, acc])
        nxt = odeint(lambda xx, _t, _u=uu: _ks_rhs(xx, _u, p), x, [0.0, dt])[1]
        states.append(nxt)
        used.append(uu)
    return np.array(states), np.array(used).reshape(-1, 2)


def _within_limits(states: np.ndarray, inputs: np.ndarray, lim: _Limits) -> bool:
    lat = states[:-1, 3] ** 2 * np.tan(states[:-1, 2]) / lim.l
    ok = np.all((states[:, 2] >= lim.d_min) & (states[:, 2] <= lim.d_max))
    ok &= np.all((states[:, 3] >= -1e-9) & (states[:, 3] <= lim.v_max))
    ok &= np.all((inputs[:, 0] >= lim.dd_min) & (inputs[:, 0] <= lim.dd_max))
    ok &= np.all(np.abs(inputs[:, 1]) <= lim.a_max)
    ok &= np.all(inputs[:, 1] ** 2 + lat**2 <= lim.a_max**2 * (1.0 + 1e-9))
    return bool(ok)


def ks_states(
    trajectory: Trajectory,
    scenario,
    vehicle_type: int | None = None,
    initial_time_step: int = 0,
    dt: float | None = None,
) -> tuple[KSStates, Trajectory]:
    """KS states of ``trajectory`` on the scenario's time grid, and their footprint centres.

    trajectory: the plan (footprint-centre poses, t from 0, s). scenario: gives the start (its
    recorded speed ``start.v``; without it the plan's first-segment speed), the goal region (the
    last state is kept inside it), the time step ``scenario.time_step`` (or ``dt``, s) and the
    vehicle type (``scenario.ego.vehicle_type`` unless ``vehicle_type`` is given; default 2).
    initial_time_step: CommonRoad's k0. Returns ``(KSStates, centres)``, centres a Trajectory on
    the grid that ``geometry.check_trajectory`` can verify. Module docstring: how.
    """
    if not isinstance(trajectory, Trajectory):
        raise TypeError(
            f"trajectory must be a dnfomp_nlp.trajectory.Trajectory, got {type(trajectory).__name__}"
        )
    vt = vehicle_type if vehicle_type is not None else (scenario.ego.vehicle_type or DEFAULT_VEHICLE_TYPE)
    if vt not in VEHICLE_TYPES:
        raise ValueError(f"vehicle_type must be one of {sorted(VEHICLE_TYPES)}, got {vt!r}")
    step = dt if dt is not None else scenario.time_step
    if step is None or not step > 0.0:
        raise ValueError("the time grid is unknown: give scenario.time_step or dt (s) > 0")
    if int(initial_time_step) != initial_time_step or initial_time_step < 0:
        raise ValueError(f"initial_time_step must be an integer >= 0, got {initial_time_step!r}")
    p = vehicle_parameters(vt)
    lim = _Limits.of(p)
    if trajectory.duration / float(step) > MAX_STEPS:
        raise ValueError(
            f"the plan lasts {trajectory.duration:.1f} s, more than {MAX_STEPS} time steps of {step} s: "
            "far longer than any CommonRoad scenario (is the plan timed right?)"
        )
    k_steps, ref = _grid_reference(trajectory, float(step))

    st = scenario.start
    v0 = st.v if st.v is not None else float(trajectory.speeds[0])
    psi0 = float(st.theta)
    x0 = np.array([st.x - lim.b * math.cos(psi0), st.y - lim.b * math.sin(psi0), 0.0, v0, psi0])
    goal = _goal_constraint(scenario, ref[-1])
    xv, uv, status = _fit(ref, x0, lim, float(step), goal)
    constrained = goal is not None
    if goal is not None and status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        xv, uv, status = _fit(ref, x0, lim, float(step), None)
        status = f"{status} (goal region dropped)"
        constrained = False
    start = xv[0].copy()
    start[[0, 1, 3, 4]] = x0[[0, 1, 3, 4]]  # exactly the recorded state
    start[2] = float(np.clip(start[2], lim.d_min * (1 - LIMIT_MARGIN), lim.d_max * (1 - LIMIT_MARGIN)))
    states, inputs = _reintegrate(start, uv, p, lim, float(step))

    cx = states[:, 0] + lim.b * np.cos(states[:, 4])
    cy = states[:, 1] + lim.b * np.sin(states[:, 4])
    ref_psi = np.unwrap(np.concatenate([[psi0], ref[1:, 2]]))
    out = KSStates(
        time_step=int(initial_time_step) + np.arange(k_steps + 1),
        x=cx,
        y=cy,
        steering_angle=states[:, 2],
        velocity=states[:, 3],
        orientation=states[:, 4],
        steering_rate=inputs[:, 0],
        acceleration=inputs[:, 1],
        dt=float(step),
        vehicle_type=int(vt),
        status=str(status),
        goal_constrained=constrained,
        max_position_error=float(np.max(np.hypot(cx - ref[:, 0], cy - ref[:, 1]))),
        max_heading_error=float(np.max(np.abs(wrap_angle(states[:, 4] - ref_psi)))),
        within_limits=_within_limits(states, inputs, lim),
    )
    for a in (
        out.time_step,
        out.x,
        out.y,
        out.steering_angle,
        out.velocity,
        out.orientation,
        out.steering_rate,
        out.acceleration,
    ):
        a.setflags(write=False)
    return out, out.centres()


# --------------------------------------------------------------------------- solution files
def _file_safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def peer_states(result) -> list | None:
    """The CommonRoad KS states a peer planner returned itself (``result.extra["commonroad_states"]``,
    e.g. the reactive planner's executed states shifted to the vehicle centre), or None."""
    states = (getattr(result, "extra", None) or {}).get("commonroad_states")
    return list(states) if states else None


def states_centres(states: list, dt: float) -> Trajectory:
    """Footprint centres (t = 0 at the first state, ``dt`` s per step) of commonroad-io KS states."""
    k = np.array([s.time_step for s in states], dtype=float)
    xy = np.array([np.asarray(s.position, dtype=float) for s in states])
    theta = wrap_angle(np.array([float(s.orientation) for s in states]))
    return Trajectory(xy[:, 0], xy[:, 1], theta, (k - k[0]) * dt)


def write_solution(
    result,
    scenario_path,
    out_dir,
    vehicle_type: int = DEFAULT_VEHICLE_TYPE,
    cost_function: str = "JB1",
    planning_problem_id: int | None = None,
    scenario=None,
    tag: str | None = None,
    computation_time: float | None = None,
    states=None,
) -> Path:
    """Write a CommonRoad solution file (KS model) for a plan; returns its path.

    result: a ``PlanResult`` (its ``trajectory``) or a ``Trajectory``. scenario_path: the CommonRoad
    scenario file the plan was made for; planning_problem_id: which of its problems (default: the
    first). vehicle_type: 1, 2 or 3. cost_function: a ``commonroad.common.solution.CostFunction``
    name. scenario: the converted Scenario, when the caller has it (else the file is converted
    again). tag: added to the file name (e.g. "ipopt_seed0") so several runs do not overwrite each
    other. computation_time: s, recorded in the file. states: what to write instead of converting
    the plan: ``KSStates`` (from ``ks_states``) or a list of commonroad-io KS states; by default
    the peer's own states when the result carries them (``peer_states``), else ``ks_states`` of
    the plan. The file is written with commonroad-io's ``CommonRoadSolutionWriter`` to
    ``out_dir/solution_<benchmark id>[_<tag>].xml`` (``:`` in the benchmark id replaced by ``_``).
    """
    from commonroad.common.solution import (
        CommonRoadSolutionWriter,
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.trajectory import Trajectory as CrTrajectory

    from dnfomp_nlp.commonroad.loader import _select_problem, load_commonroad, read_commonroad

    if cost_function not in CostFunction.__members__:
        raise ValueError(
            f"cost_function must be one of {list(CostFunction.__members__)}, got {cost_function!r}"
        )
    if vehicle_type not in VEHICLE_TYPES:
        raise ValueError(f"vehicle_type must be one of {sorted(VEHICLE_TYPES)}, got {vehicle_type!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cr_scenario, problems = read_commonroad(scenario_path)
    problem, _ = _select_problem(problems, planning_problem_id, scenario_path)
    k0 = int(problem.initial_state.time_step)
    if states is None:
        states = peer_states(result)
    if states is None:
        trajectory = result if isinstance(result, Trajectory) else getattr(result, "trajectory", None)
        if not isinstance(trajectory, Trajectory):
            raise TypeError(f"result must be a PlanResult or a Trajectory, got {type(result).__name__}")
        if scenario is None:
            scenario = load_commonroad(scenario_path, problem.planning_problem_id, vehicle_type=vehicle_type)
        states, _ = ks_states(
            trajectory, scenario, vehicle_type, initial_time_step=k0, dt=float(cr_scenario.dt)
        )
    cr_states = states.to_commonroad() if isinstance(states, KSStates) else list(states)
    pps = PlanningProblemSolution(
        planning_problem_id=problem.planning_problem_id,
        vehicle_model=VehicleModel.KS,
        vehicle_type=VehicleType[VEHICLE_TYPES[vehicle_type]],
        cost_function=CostFunction[cost_function],
        trajectory=CrTrajectory(int(cr_states[0].time_step), cr_states),
    )
    solution = Solution(cr_scenario.scenario_id, [pps], computation_time=computation_time)
    name = f"solution_{_file_safe(solution.benchmark_id)}" + (f"_{_file_safe(tag)}" if tag else "") + ".xml"
    CommonRoadSolutionWriter(solution).write_to_file(output_path=str(out_dir), filename=name, overwrite=True)
    return out_dir / name
