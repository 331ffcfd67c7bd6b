"""Driving a timed plan: a kinematic bicycle with a short-horizon follower, accelerations and comfort.

The paper validated its plans by letting BeamNG.tech's AI driver follow them and reading an
accelerometer on the driver's headrest. BeamNG.tech is commercial and cannot run here; this module
is the part of that evaluation that runs anywhere:

- :func:`simulate` drives a planned trajectory (N, 4) ``x, y, theta, t`` with a kinematic bicycle
  (reference point: rear axle) and a follower that only sees a short horizon of the plan ahead:
  pure pursuit steering with a speed-dependent look-ahead, and a longitudinal controller on the time
  profile (feed-forward of the planned speed and acceleration plus feedback on the along-track
  position error at the same time). It returns a :class:`DriveResult` sampled at the sim rate.
- :class:`ControlStiffness` is the paper's Table II (brake and throttle multipliers).
- :data:`COMFORT_ZONES` and :data:`DRIVING_STYLES` are named acceleration bands; :func:`classify`
  gives the share of time in each, :func:`drive_metrics` the per-run summary, :func:`drive_plan`
  adds the exact collision check of the driven path.

Pose convention: every pose handed in or out is the centre of the ego rectangle ``(x, y, theta)``.
The bicycle model works at the rear axle, ``rear = centre - rear_axle_to_centre * (cos, sin)(theta)``
(:func:`centre_to_rear`, :func:`rear_to_centre`).

Units: metres, radians, seconds; accelerations in m/s^2, jerk in m/s^3. Signs: longitudinal
acceleration is positive forward (braking is negative), lateral is positive to the left.

Numbers not taken from a source available to this project are marked ``ASSUMPTION`` where they are
defined; :func:`assumptions` lists them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import cumulative_arclength, wrap_angle

G = 9.81  # m/s^2


# ---------------------------------------------------------------------------------------- vehicle
@dataclass(frozen=True)
class VehicleParams:
    """Kinematic bicycle of a mid-size wagon (BeamNG's ETK-800 is the paper's car).

    wheelbase: m (project default ego). rear_axle_to_centre: m from the rear axle forward to the
    centre of the rectangle; half the wheelbase means equal overhangs (ASSUMPTION).
    max_steer: rad at the road wheels, 35 deg (ASSUMPTION, typical of a mid-size car; the planner's
    max curvature 0.2 1/m needs only atan(2.9 * 0.2) = 30 deg). max_steer_rate: rad/s at the road
    wheels, 40 deg/s (ASSUMPTION: about 600 deg/s at the steering wheel with a 15:1 ratio).
    max_accel: m/s^2, the paper's measured maximum (5.0). max_brake: m/s^2, 1 g (the paper: the car
    produces up to 1 g). max_lateral_accel: m/s^2, tyre limit, 1 g: above it the kinematic model
    cannot turn tighter, the steering is clipped (ASSUMPTION on the form, the 1 g is the paper's).
    accel_time_constant: s, first-order lag from commanded to delivered acceleration (powertrain,
    brake build-up), 0.25 s (ASSUMPTION). road_load_const (m/s^2) and road_load_quad (1/m): the
    resistance ``c0 + c2 v^2`` (rolling, about 0.01 g; aero for c_d A = 0.7 m^2, 1600 kg)
    (ASSUMPTION). seat_dx, seat_dy: m, the driver's headrest (where the paper's accelerometer
    sat) from the centre of the car, forward and left: 0.3 m behind the centre, 0.37 m left of it
    (ASSUMPTION: left-hand drive, the seat just behind mid-wheelbase).
    """

    wheelbase: float = 2.9
    rear_axle_to_centre: float = 1.45
    max_steer: float = math.radians(35.0)
    max_steer_rate: float = math.radians(40.0)
    max_accel: float = 5.0
    max_brake: float = G
    max_lateral_accel: float = G
    accel_time_constant: float = 0.25
    road_load_const: float = 0.1
    road_load_quad: float = 2.6e-4
    seat_dx: float = -0.3
    seat_dy: float = 0.37

    def __post_init__(self) -> None:
        positive = ("wheelbase", "max_steer", "max_steer_rate", "max_accel", "max_brake",
                    "max_lateral_accel", "accel_time_constant")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"VehicleParams.{name} must be a positive finite number, got {value}")
        if not self.max_steer < math.pi / 2:
            raise ValueError(f"VehicleParams.max_steer must be below pi/2 rad, got {self.max_steer}")
        for name in ("road_load_const", "road_load_quad"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"VehicleParams.{name} must be >= 0, got {getattr(self, name)}")

    def road_load(self, v: float) -> float:
        """Resistive deceleration (m/s^2, >= 0) at speed v (m/s)."""
        return self.road_load_const + self.road_load_quad * v * v if v > 0.0 else 0.0


def centre_to_rear(x, y, theta, vehicle: VehicleParams = VehicleParams()):
    """Centre-of-rectangle pose -> rear-axle pose (same heading). Arrays or floats."""
    a = vehicle.rear_axle_to_centre
    return x - a * np.cos(theta), y - a * np.sin(theta), theta


def rear_to_centre(x, y, theta, vehicle: VehicleParams = VehicleParams()):
    """Rear-axle pose -> centre-of-rectangle pose (same heading). Arrays or floats."""
    a = vehicle.rear_axle_to_centre
    return x + a * np.cos(theta), y + a * np.sin(theta), theta


# ---------------------------------------------------------------------------------------- follower
@dataclass(frozen=True)
class FollowerConfig:
    """The driver that follows the plan (units in brackets).

    dt [s]: sim step (100 Hz). horizon [s]: how far ahead in plan time the follower sees, 3 s
    (ASSUMPTION; the paper's BeamNG agent also sees a short horizon). lookahead_min [m],
    lookahead_gain [s], lookahead_max [m]: pure pursuit look-ahead ``clip(min + gain * v, min, max)``
    (tuning, not from a source). position_gain [1/s]: speed command ``v_plan + k_s * e_s`` from the
    along-track error e_s (m, plan minus actual at the same time). speed_gain [1/s]: acceleration
    command ``a_plan + k_v (v_cmd - v)``. Catching up is capped by place, like a driver who knows
    the road ahead: ``v_cmd <= min(speed_ratio * v_plan(s), v_ahead) + creep_speed`` at the car's
    place s, where ``v_ahead`` is the least of ``sqrt(v_plan(s')^2 + 2 b (s' - s - d_react))`` over
    the visible plan ahead (never below v_plan(s)), b = anticipation_decel [m/s^2], d_react the
    distance driven in the speed loop's lag 1/k_v + tau; speed_ratio 1.2, creep_speed 0.5 m/s,
    b 2 m/s^2 (ASSUMPTION). settle_time [s]: extra time simulated after the plan's end, the reference then
    holds the goal. initial_speed [m/s]:
    None starts at the plan's initial speed (the plan's start is a moving state), else this speed.
    """

    dt: float = 0.01
    horizon: float = 3.0
    lookahead_min: float = 2.5
    lookahead_gain: float = 0.4
    lookahead_max: float = 12.0
    position_gain: float = 0.8
    speed_gain: float = 2.0
    speed_ratio: float = 1.2
    creep_speed: float = 0.5
    anticipation_decel: float = 2.0
    settle_time: float = 0.0
    initial_speed: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and 0.0 < self.dt <= 0.01):
            raise ValueError(f"FollowerConfig.dt must be in (0, 0.01] s (100 Hz or finer), got {self.dt}")
        for name in ("horizon", "lookahead_min", "lookahead_max", "position_gain", "speed_gain",
                     "anticipation_decel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"FollowerConfig.{name} must be a positive number, got {value}")
        for name in ("lookahead_gain", "creep_speed", "settle_time"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"FollowerConfig.{name} must be >= 0, got {value}")
        if not (math.isfinite(self.speed_ratio) and self.speed_ratio >= 1.0):
            raise ValueError(f"FollowerConfig.speed_ratio must be >= 1, got {self.speed_ratio}")
        if self.lookahead_max < self.lookahead_min:
            raise ValueError("FollowerConfig.lookahead_max must be >= lookahead_min")
        v0 = self.initial_speed
        if v0 is not None and not (math.isfinite(v0) and v0 >= 0.0):
            raise ValueError(f"FollowerConfig.initial_speed must be None or >= 0 m/s, got {v0}")

    @classmethod
    def from_dict(cls, d: dict) -> FollowerConfig:
        """Build from a dict; unknown keys raise ValueError."""
        return _from_dict(cls, d)


def _from_dict(cls, d: dict):
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}; known: {sorted(known)}")
    return cls(**d)


# ---------------------------------------------------------------------------------------- stiffness
@dataclass(frozen=True)
class ControlStiffness:
    """One row of the paper's Table II: brake force multiplier = stiffness, throttle multiplier."""

    stiffness: float
    brake_multiplier: float
    throttle_multiplier: float


CONTROL_STIFFNESS: dict[float, ControlStiffness] = {
    s: ControlStiffness(s, s, thr)
    for s, thr in ((1.0, 1.0), (0.7, 0.22), (0.5, 0.12), (0.2, 0.08), (0.1, 0.05))
}
STIFFNESS_LEVELS: tuple[float, ...] = tuple(CONTROL_STIFFNESS)


def control_stiffness(stiffness: float) -> ControlStiffness:
    """The Table II row for ``stiffness``; ValueError for a value not in the table."""
    for key, row in CONTROL_STIFFNESS.items():
        if abs(float(stiffness) - key) < 1e-9:
            return row
    raise ValueError(
        f"unknown control stiffness {stiffness}; the paper's Table II has {list(STIFFNESS_LEVELS)}"
    )


# ---------------------------------------------------------------------------------------- result
@dataclass(frozen=True, eq=False)
class DriveResult:
    """A simulated drive, arrays (K,) at the sim rate.

    t [s]; x, y [m], theta [rad]: the car's centre pose; speed [m/s] (rear axle, along the
    heading); steering [rad] at the road wheels; yaw_rate [rad/s]; accel_long, accel_lat [m/s^2] at
    the driver's seat (body frame, forward / left); jerk [m/s^3] the magnitude of the time
    derivative of (accel_long, accel_lat); plan_x, plan_y, plan_theta: the planned centre pose at the
    same times; following_error [m]: distance between actual and planned centre at the same time.
    plan_end_time [s]: the plan's last time; stiffness: the Table II row used.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    speed: np.ndarray
    steering: np.ndarray
    yaw_rate: np.ndarray
    accel_long: np.ndarray
    accel_lat: np.ndarray
    jerk: np.ndarray
    plan_x: np.ndarray
    plan_y: np.ndarray
    plan_theta: np.ndarray
    following_error: np.ndarray
    plan_end_time: float
    stiffness: ControlStiffness
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    follower: FollowerConfig = field(default_factory=FollowerConfig)

    @property
    def accel_resultant(self) -> np.ndarray:
        """(K,) magnitude of the seat acceleration in the road plane, m/s^2."""
        return np.hypot(self.accel_long, self.accel_lat)

    @property
    def poses(self) -> np.ndarray:
        """(K, 4) driven centre poses x, y, theta, t."""
        return np.stack([self.x, self.y, self.theta, self.t], axis=1)

    def to_trajectory(self, dt: float = 0.05) -> Trajectory:
        """The driven path as a Trajectory subsampled every ``dt`` s (the last state always kept)."""
        step = max(1, int(round(dt / self.follower.dt)))
        idx = np.arange(0, self.t.size, step)
        if idx[-1] != self.t.size - 1:
            idx = np.append(idx, self.t.size - 1)
        return Trajectory(self.x[idx], self.y[idx], self.theta[idx], self.t[idx])


# ---------------------------------------------------------------------------------------- the plan
@dataclass(frozen=True, eq=False)
class PolylinePath:
    """A polyline with cumulative arc length, extended straight past its end by ``extension`` m."""

    x: np.ndarray
    y: np.ndarray
    s: np.ndarray

    @classmethod
    def build(cls, x: np.ndarray, y: np.ndarray, end_heading: float, extension: float) -> PolylinePath:
        xe = np.append(x, x[-1] + extension * math.cos(end_heading))
        ye = np.append(y, y[-1] + extension * math.sin(end_heading))
        s = cumulative_arclength(xe, ye)
        return cls(xe, ye, s)

    def project(self, px: float, py: float, s_hint: float, back: float, ahead: float) -> float:
        """Arc length of the closest point to (px, py) among segments within [s_hint-back, s_hint+ahead]."""
        i0 = max(int(np.searchsorted(self.s, s_hint - back)) - 1, 0)
        i1 = min(int(np.searchsorted(self.s, s_hint + ahead)) + 1, self.s.size - 1)
        if i1 <= i0:
            i1 = min(i0 + 1, self.s.size - 1)
        ax, ay = self.x[i0:i1], self.y[i0:i1]
        dx, dy = self.x[i0 + 1:i1 + 1] - ax, self.y[i0 + 1:i1 + 1] - ay
        seg2 = np.maximum(dx * dx + dy * dy, 1e-12)
        u = np.clip(((px - ax) * dx + (py - ay) * dy) / seg2, 0.0, 1.0)
        d2 = (ax + u * dx - px) ** 2 + (ay + u * dy - py) ** 2
        k = int(np.argmin(d2))
        return float(self.s[i0 + k] + u[k] * (self.s[i0 + k + 1] - self.s[i0 + k]))

    def point(self, s: float) -> tuple[float, float]:
        return float(np.interp(s, self.s, self.x)), float(np.interp(s, self.s, self.y))


def _validated_plan(poses) -> Trajectory:
    if isinstance(poses, Trajectory):
        return poses
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < 2:
        raise ValueError(f"poses must be an (N >= 2, 4) array x, y, theta, t; got shape {p.shape}")
    return Trajectory.from_poses(p)


def _speed_profile(plan: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planned speed as a piecewise-linear function of time: knots (t, v) at segment midpoints.

    Returns (knot times (M,), knot speeds (M,), slope per knot interval (M-1,) i.e. the planned
    acceleration, m/s^2).
    """
    tm = 0.5 * (plan.t[:-1] + plan.t[1:])
    v = plan.speeds
    if tm.size < 2:
        return np.array([plan.t[0], plan.t[-1]]), np.array([v[0], v[0]]), np.zeros(1)
    return tm, v, np.diff(v) / np.diff(tm)


# ---------------------------------------------------------------------------------------- simulate
def simulate(
    poses,
    vehicle: VehicleParams = VehicleParams(),
    follower: FollowerConfig = FollowerConfig(),
    stiffness: float = 1.0,
) -> DriveResult:
    """Drive the plan ``poses`` ((N, 4) x, y, theta, t of the centre, or a Trajectory) closed loop.

    Starts on the plan's first pose at t = plan.t[0] and stops at the plan's end time plus
    ``follower.settle_time``. Control limits: throttle ``throttle_multiplier * max_accel``, brake
    ``brake_multiplier * max_brake`` (Table II), both on the force the follower asks for (the road
    load comes on top of braking, is overcome by throttle). Returns a :class:`DriveResult`.
    """
    plan = _validated_plan(poses)
    row = control_stiffness(stiffness)
    L, a_c = vehicle.wheelbase, vehicle.rear_axle_to_centre
    dt, tau = follower.dt, vehicle.accel_time_constant
    throttle_cap = row.throttle_multiplier * vehicle.max_accel
    brake_cap = row.brake_multiplier * vehicle.max_brake
    lag = 1.0 - math.exp(-dt / tau)

    ext = follower.lookahead_max + 5.0
    s_plan = plan.arclength
    centre_path = PolylinePath.build(plan.x, plan.y, float(plan.theta[-1]), ext)
    rx, ry, _ = centre_to_rear(plan.x, plan.y, plan.theta, vehicle)
    rear_path = PolylinePath.build(rx, ry, float(plan.theta[-1]), ext)
    # plan time -> rear-axle arc length, to know how far the follower sees
    s_rear_plan = rear_path.s[: plan.n]
    t_knots, v_knots, a_knots = _speed_profile(plan)
    # the planned speed by place (segment midpoints): the catch-up cap where the car is
    s_mid = 0.5 * (s_plan[:-1] + s_plan[1:])
    v_by_place = plan.speeds
    t0, t_end = float(plan.t[0]), float(plan.t[-1])

    n_steps = int(round((t_end - t0 + follower.settle_time) / dt))
    k_out = n_steps + 1
    out = {name: np.empty(k_out) for name in ("xr", "yr", "th", "v", "delta", "acc")}

    xr, yr, th = float(rx[0]), float(ry[0]), float(plan.theta[0])
    v = float(v_knots[0]) if follower.initial_speed is None else float(follower.initial_speed)
    delta, u = 0.0, 0.0
    s_c, s_r = 0.0, 0.0
    for k in range(k_out):
        t = t0 + k * dt
        # --- longitudinal: track the planned arc length at the same time
        xc, yc = xr + a_c * math.cos(th), yr + a_c * math.sin(th)
        s_c = centre_path.project(xc, yc, s_c, 2.0, 3.0 + 2.0 * v * dt)
        if t <= t_end:
            s_ref = float(np.interp(t, plan.t, s_plan))
            v_ref = float(np.interp(t, t_knots, v_knots))
            # feed the planned acceleration forward one lag time early, the powertrain is slow
            j = int(np.searchsorted(t_knots, t + tau)) - 1
            a_ref = float(a_knots[j]) if 0 <= j < a_knots.size else 0.0
        else:
            s_ref, v_ref, a_ref = float(s_plan[-1]), 0.0, 0.0
        s_see = max(float(np.interp(t + follower.horizon, plan.t, s_plan)), s_c + v * follower.horizon)
        # the speed loop lags by about 1/k_v + tau: brake for what lies ahead that much earlier
        react = v * (1.0 / follower.speed_gain + tau)
        v_here, v_ahead = speeds_by_place(s_c, s_see, s_mid, v_by_place, float(s_plan[-1]),
                                           follower.anticipation_decel, react)
        v_cap = min(follower.speed_ratio * v_here, v_ahead) + follower.creep_speed
        v_cmd = min(max(v_ref + follower.position_gain * (s_ref - s_c), 0.0), v_cap)
        force_cmd = a_ref + follower.speed_gain * (v_cmd - v) + vehicle.road_load(v)
        force_cmd = min(max(force_cmd, -brake_cap), throttle_cap)

        # --- lateral: pure pursuit on the rear-axle path, target inside the visible horizon
        s_r = rear_path.project(xr, yr, s_r, 2.0, 3.0 + 2.0 * v * dt)
        look = min(max(follower.lookahead_min + follower.lookahead_gain * v, follower.lookahead_min),
                   follower.lookahead_max)
        s_visible = float(np.interp(min(t + follower.horizon, t_end), plan.t, s_rear_plan))
        if t + follower.horizon >= t_end:
            s_visible = rear_path.s[-1]
        s_target = min(s_r + look, max(s_visible, s_r + follower.lookahead_min))
        gx, gy = rear_path.point(s_target)
        dxg, dyg = gx - xr, gy - yr
        dist = math.hypot(dxg, dyg)
        if dist > 1e-6:
            alpha = math.atan2(dyg, dxg) - th
            delta_cmd = math.atan(2.0 * L * math.sin(alpha) / dist)
        else:
            delta_cmd = delta
        grip = math.atan(L * vehicle.max_lateral_accel / (v * v)) if v > 0.1 else vehicle.max_steer
        steer_lim = min(vehicle.max_steer, grip)
        delta_cmd = min(max(delta_cmd, -steer_lim), steer_lim)
        # the car enters the plan already driving it: the first command is taken as the steering
        step = vehicle.max_steer_rate * dt if k > 0 else math.inf
        delta += min(max(delta_cmd - delta, -step), step)
        delta = min(max(delta, -steer_lim), steer_lim)

        # --- actuators and integration (midpoint rule on the rear axle)
        u += (force_cmd - u) * lag
        v_new = max(v + (u - vehicle.road_load(v)) * dt, 0.0)
        acc = (v_new - v) / dt
        out["xr"][k], out["yr"][k], out["th"][k] = xr, yr, th
        out["v"][k], out["delta"][k], out["acc"][k] = v, delta, acc
        v_mid = 0.5 * (v + v_new)
        omega = v_mid * math.tan(delta) / L
        th_mid = th + 0.5 * omega * dt
        xr += v_mid * math.cos(th_mid) * dt
        yr += v_mid * math.sin(th_mid) * dt
        th += omega * dt
        v = v_new

    t_arr = t0 + dt * np.arange(k_out)
    return _assemble(plan, t_arr, out, row, vehicle, follower)


def speeds_by_place(s: float, s_see: float, s_mid: np.ndarray, v_mid: np.ndarray, s_end: float,
                     decel: float, react: float = 0.0) -> tuple[float, float]:
    """(plan speed at place s, fastest speed at s from which every planned speed in (s, s_see] is
    reachable braking at ``decel`` after ``react`` m of reaction, or at the plan's own harder
    braking), m/s; the second is never below the first, so a car on schedule is never capped.
    Both 0 past the goal."""
    if s >= s_end:
        return 0.0, 0.0
    i0 = int(np.searchsorted(s_mid, s))
    i1 = int(np.searchsorted(s_mid, min(s_see, s_end), side="right"))
    here = float(np.interp(s, s_mid, v_mid))
    ahead = v_mid[i0:i1]
    if ahead.size == 0:
        return here, here
    reach = np.sqrt(ahead * ahead + 2.0 * decel * np.maximum(s_mid[i0:i1] - s - react, 0.0))
    # where the plan itself brakes harder than ``decel`` its own speed here stays allowed
    return here, max(here, float(reach.min()))


def _assemble(plan, t_arr, out, row, vehicle, follower) -> DriveResult:
    """Centre poses, seat accelerations (rigid body, rear-axle reference) and errors from the states."""
    L = vehicle.wheelbase
    v, delta, acc = out["v"], out["delta"], out["acc"]
    omega = v * np.tan(delta) / L
    alpha = np.gradient(omega, t_arr) if t_arr.size > 1 else np.zeros_like(omega)
    # seat relative to the rear axle in the body frame; a rigid point r on a body whose rear axle
    # moves at (v, 0): a = (v' - alpha r_y - omega^2 r_x, v omega + alpha r_x - omega^2 r_y)
    px = vehicle.rear_axle_to_centre + vehicle.seat_dx
    py = vehicle.seat_dy
    a_long = acc - alpha * py - omega**2 * px
    a_lat = v * omega + alpha * px - omega**2 * py
    if t_arr.size > 1:
        jerk = np.hypot(np.gradient(a_long, t_arr), np.gradient(a_lat, t_arr))
    else:
        jerk = np.zeros_like(a_long)
    xc, yc, th = rear_to_centre(out["xr"], out["yr"], out["th"], vehicle)
    planned = plan.at(t_arr)
    err = np.hypot(xc - planned[:, 0], yc - planned[:, 1])
    return DriveResult(
        t=t_arr, x=xc, y=yc, theta=wrap_angle(th), speed=v.copy(), steering=delta.copy(), yaw_rate=omega,
        accel_long=a_long, accel_lat=a_lat, jerk=jerk,
        plan_x=planned[:, 0], plan_y=planned[:, 1], plan_theta=planned[:, 2], following_error=err,
        plan_end_time=float(plan.t[-1]), stiffness=row, vehicle=vehicle, follower=follower,
    )


# ---------------------------------------------------------------------------------------- re-timing
def retime(
    traj: Trajectory,
    desired_speed: float,
    accel: float = 1.5,
    decel: float = 2.0,
    lateral: float = 2.0,
    start_speed: float = 0.0,
    end_speed: float = 0.0,
    spacing: float = 1.0,
    smoothing: float = 3.0,
) -> Trajectory:
    """The path of ``traj`` with a new, drivable time profile (not any planner's output).

    The (x, y) path is resampled every ``spacing`` m, smoothed with a Gaussian of ``smoothing`` m
    (ends fixed; a grid path has corners a car cannot take), headings are the path tangent (ends:
    the original end headings). Speed: at most ``desired_speed`` (m/s) and ``sqrt(lateral / kappa)``
    in curves, reached with at most ``accel`` / ``decel`` (m/s^2) from ``start_speed`` to
    ``end_speed``. These default rates are comfortable values chosen for a demonstration profile
    (ASSUMPTION), not the paper's.
    """
    for name, value in (("desired_speed", desired_speed), ("accel", accel), ("decel", decel),
                        ("lateral", lateral), ("spacing", spacing)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"retime: {name} must be positive, got {value}")
    if not (start_speed >= 0.0 and end_speed >= 0.0 and smoothing >= 0.0):
        raise ValueError("retime: start_speed, end_speed and smoothing must be >= 0")
    if traj.length <= spacing:
        raise ValueError(f"retime: the path ({traj.length:.2f} m) is shorter than one spacing ({spacing} m)")
    path = traj.respaced_arclength(int(math.ceil(traj.length / spacing)) + 1)
    x, y = _smoothed(path.x, smoothing / spacing), _smoothed(path.y, smoothing / spacing)
    ds = np.hypot(np.diff(x), np.diff(y))
    heading = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    theta = np.concatenate([[traj.theta[0]], 0.5 * (heading[:-1] + heading[1:]), [traj.theta[-1]]])
    kappa = np.zeros(x.size)
    kappa[1:-1] = np.abs(np.diff(heading)) / np.maximum(0.5 * (ds[:-1] + ds[1:]), 1e-9)
    v = np.minimum(desired_speed, np.sqrt(lateral / np.maximum(kappa, 1e-9)))
    v[0], v[-1] = min(v[0], start_speed), min(v[-1], end_speed)
    for i in range(1, v.size):  # forward pass: acceleration limit
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * accel * ds[i - 1]))
    for i in range(v.size - 2, -1, -1):  # backward pass: braking limit
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * decel * ds[i]))
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-3)
    t = np.concatenate([[0.0], np.cumsum(dt)]) + traj.t[0]
    return Trajectory(x, y, wrap_angle(theta), t)


def _smoothed(values: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing of a 1-D signal with its two end values held."""
    if sigma_samples <= 0.0 or values.size < 3:
        return values.copy()
    half = min(int(math.ceil(3.0 * sigma_samples)), values.size - 2)
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    kernel /= kernel.sum()
    # point reflection about each end: a straight line stays straight and the end values stay put
    head = 2.0 * values[0] - values[half:0:-1]
    tail = 2.0 * values[-1] - values[-2:-half - 2:-1]
    padded = np.concatenate([head, values, tail])
    return np.convolve(padded, kernel, mode="valid")


# ---------------------------------------------------------------------------------------- comfort
_MEASURES = {
    "longitudinal": lambda d: np.abs(d.accel_long),
    "lateral": lambda d: np.abs(d.accel_lat),
    "resultant": lambda d: d.accel_resultant,
}


@dataclass(frozen=True)
class Band:
    """One named acceleration band: samples with measure < ``upper`` (m/s^2) and above the band
    before it. ``source`` says where the bound comes from ("ASSUMPTION" when from no source)."""

    label: str
    upper: float
    source: str


@dataclass(frozen=True)
class AccelerationBands:
    """Ordered bands on one acceleration measure ("longitudinal", "lateral" or "resultant").

    The paper classifies both comfort zones and driving styles "based on longitudinal
    acceleration", and its 89.6 % "below 3.5 m/s^2" is the comfort + normal share (54.9 + 34.7),
    so both registries default to the longitudinal measure.
    """

    name: str
    measure: str
    bands: tuple[Band, ...]

    def __post_init__(self) -> None:
        if self.measure not in _MEASURES:
            raise ValueError(f"unknown measure {self.measure!r}; choose one of {sorted(_MEASURES)}")
        uppers = [b.upper for b in self.bands]
        if not uppers or any(u2 <= u1 for u1, u2 in zip(uppers, uppers[1:], strict=False)):
            raise ValueError(f"{self.name}: band upper bounds must be strictly increasing, got {uppers}")
        if uppers[-1] != math.inf:
            raise ValueError(f"{self.name}: the last band must be open (upper = inf)")

    def shares(self, drive: DriveResult) -> dict[str, float]:
        """Share of time (0..1) in each band; the shares sum to 1."""
        value = _MEASURES[self.measure](drive)
        lower = 0.0
        shares = {}
        for band in self.bands:
            inside = (value >= lower) & (value < band.upper)
            shares[band.label] = float(np.mean(inside))
            lower = band.upper
        return shares


# Comfort zones after Bae et al., Electronics 8(9):943 (2019), as cited by the paper. Only the 3.5
# m/s^2 comfort+normal / aggressive boundary is tied to a number in the paper.
COMFORT_ZONES = AccelerationBands(
    name="comfort zones (Bae et al. 2019)",
    measure="longitudinal",
    bands=(
        Band("comfort", 2.0, "ASSUMPTION (about 0.2 g)"),
        Band("normal", 3.5, "paper: below 3.5 m/s^2 is comfort + normal"),
        Band("aggressive", math.inf, "paper: at or above 3.5 m/s^2"),
    ),
)

# Driving styles after Yusof et al., AutomotiveUI 2016, as cited by the paper; no bound is given in
# any source here, all are assumptions, ordered so the paper's shares (LRT 46.0 % < comfort 54.9 %,
# assertive 26.6 % < normal + aggressive 45.1 %) are possible.
DRIVING_STYLES = AccelerationBands(
    name="driving styles (Yusof et al. 2016)",
    measure="longitudinal",
    bands=(
        Band("light_rail_transit", 1.5, "ASSUMPTION"),
        Band("defensive", 2.5, "ASSUMPTION"),
        Band("assertive", math.inf, "ASSUMPTION (at or above the defensive bound)"),
    ),
)

CLASSIFICATIONS: dict[str, AccelerationBands] = {"zone": COMFORT_ZONES, "style": DRIVING_STYLES}

PAPER_COMFORT_BOUND = 3.5  # m/s^2, the paper's "normal driving" limit


def classify(drive: DriveResult, classifications: dict[str, AccelerationBands] = CLASSIFICATIONS) -> dict:
    """Share of time per band: ``{"zone": {"comfort": .., "normal": .., "aggressive": ..},
    "style": {"light_rail_transit": .., "defensive": .., "assertive": ..}}`` (each sums to 1)."""
    return {key: bands.shares(drive) for key, bands in classifications.items()}


def assumptions() -> list[str]:
    """Human-readable list of every number in this module that comes from no source."""
    items = [f"{c.name}: {b.label} < {b.upper} m/s^2 on |{c.measure}|"
             for c in CLASSIFICATIONS.values() for b in c.bands if b.source.startswith("ASSUMPTION")]
    v, f = VehicleParams(), FollowerConfig()
    items += [
        f"rear axle {v.rear_axle_to_centre} m behind the centre (equal overhangs)",
        f"max steering {math.degrees(v.max_steer):.0f} deg, rate {math.degrees(v.max_steer_rate):.0f} deg/s",
        f"acceleration lag {v.accel_time_constant} s",
        f"road load {v.road_load_const} + {v.road_load_quad} v^2 m/s^2",
        f"tyre limit {v.max_lateral_accel:.2f} m/s^2 clips the steering",
        f"driver's seat {v.seat_dx} m forward, {v.seat_dy} m left of the centre",
        f"follower horizon {f.horizon} s; catch-up cap {f.speed_ratio} x plan speed ahead + {f.creep_speed}"
        f" m/s, anticipating {f.anticipation_decel} m/s^2 braking",
        "throttle multiplier scales the maximum propulsive acceleration linearly",
    ]
    return items


# ---------------------------------------------------------------------------------------- metrics
def drive_metrics(drive: DriveResult) -> dict:
    """Per-run summary (floats; accelerations m/s^2, jerk m/s^3, errors m, shares 0..1).

    Keys: stiffness, duration, max_accel, max_braking (most negative longitudinal, <= 0),
    max_abs_lateral, max_resultant, share_resultant_below_3p5, share_longitudinal_below_3p5,
    zone_<label>, style_<label> (see :data:`COMFORT_ZONES`, :data:`DRIVING_STYLES`),
    max_following_error, mean_following_error, max_jerk.
    """
    res = drive.accel_resultant
    m = {
        "stiffness": drive.stiffness.stiffness,
        "duration": float(drive.t[-1] - drive.t[0]),
        "max_accel": float(np.max(drive.accel_long)),
        "max_braking": float(min(np.min(drive.accel_long), 0.0)),
        "max_abs_lateral": float(np.max(np.abs(drive.accel_lat))),
        "max_resultant": float(np.max(res)),
        "share_resultant_below_3p5": float(np.mean(res < PAPER_COMFORT_BOUND)),
        "share_longitudinal_below_3p5": float(np.mean(np.abs(drive.accel_long) < PAPER_COMFORT_BOUND)),
    }
    for key, shares in classify(drive).items():
        m.update({f"{key}_{label}": share for label, share in shares.items()})
    m["max_following_error"] = float(np.max(drive.following_error))
    m["mean_following_error"] = float(np.mean(drive.following_error))
    m["max_jerk"] = float(np.max(drive.jerk))
    return m


def drive_plan(
    scenario,
    traj,
    stiffness: float = 1.0,
    vehicle: VehicleParams = VehicleParams(),
    follower: FollowerConfig = FollowerConfig(),
    check_dt: float = 0.05,
) -> tuple[DriveResult, dict]:
    """Simulate ``traj`` (Trajectory or (N, 4) poses) and check the DRIVEN path against the scenario.

    The driven states are subsampled every ``check_dt`` s into a Trajectory and handed to
    ``dnfomp_nlp.geometry.check_trajectory`` (exact geometry, moving obstacles at the same times).
    Returns (drive, metrics) with :func:`drive_metrics` plus ``collision_free``,
    ``min_clearance_moving`` (m) and ``first_collision`` (dict or None).
    """
    from dnfomp_nlp.geometry import check_trajectory

    if not (math.isfinite(check_dt) and check_dt > 0.0):
        raise ValueError(f"check_dt must be a positive number of seconds, got {check_dt}")
    drive = simulate(traj.poses if isinstance(traj, Trajectory) else traj, vehicle, follower, stiffness)
    report = check_trajectory(scenario, drive.to_trajectory(check_dt))
    metrics = drive_metrics(drive)
    metrics["collision_free"] = bool(report.collision_free)
    metrics["min_clearance_moving"] = float(report.min_clearance_moving)
    metrics["first_collision"] = report.first_collision
    return drive, metrics
