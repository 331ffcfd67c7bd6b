"""A simulated car that can be stepped, re-planned and handed a new plan at any time.

:func:`compare.sim.simulate` drives one whole plan from its first pose; a closed loop needs a car whose
state survives a change of plan. This module has that car and the same driver:

- :class:`KinematicCar`: the kinematic bicycle of :mod:`compare.sim` (rear-axle reference, steering
  rate limit, first-order actuator lag, road load), stepped one ``dt`` at a time.
- :class:`SingleTrackCar`: the CommonRoad vehicle models' single-track model with linear tyre slip
  (``vehiclemodels.vehicle_dynamics_st``, reference point the centre of mass; a kinematic model below
  0.1 m/s, as the package does), with a published parameter set (default vehicle 2, BMW 320i) whose
  axle distances are scaled to the ego's wheelbase; the same actuators and road load as the bicycle.
  Needs the ``commonroad`` extra (``commonroad-vehicle-models``).
- :class:`PlanFollower`: the driver of :func:`compare.sim.simulate` (pure pursuit on the rear-axle
  path, time-profile speed control with feed-forward, a catch-up cap by place), as a function of the
  car's current state and the time, so the plan it follows can be swapped between two steps.
- :func:`drive_plan_stepwise`: one plan driven to its end with these pieces (the open-loop drive).

Poses handed in and out are the centre of the ego rectangle ``(x, y, theta)``, metres and radians;
times in s, speeds m/s, accelerations m/s^2. The parameters of the bicycle and of the driver are
:class:`compare.sim.VehicleParams` and :class:`compare.sim.FollowerConfig` (their ASSUMPTION notes hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from compare.sim import FollowerConfig, PolylinePath, VehicleParams, speeds_by_place
from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import wrap_angle

#: the defaults of compare.sim (frozen, so one instance serves as every default)
DEFAULT_VEHICLE = VehicleParams()
DEFAULT_FOLLOWER = FollowerConfig()

#: the car models by name (``--vehicle``)
VEHICLE_MODELS = ("st", "kinematic")
#: CommonRoad vehicle parameter sets: 1 Ford Escort, 2 BMW 320i, 3 VW Vanagon
COMMONROAD_VEHICLES = (1, 2, 3)


# ---------------------------------------------------------------------------------------- cars
class _Actuators:
    """Steering-rate limit and first-order powertrain / brake lag shared by both car models."""

    def __init__(self, vehicle: VehicleParams, max_steer: float, max_steer_rate: float) -> None:
        self.vehicle = vehicle
        self.max_steer, self.max_steer_rate = float(max_steer), float(max_steer_rate)
        self.delta = 0.0  # steering angle at the road wheels, rad
        self.u = 0.0  # delivered longitudinal force per mass before road load, m/s^2

    def steer(self, delta_cmd: float, dt: float, first: bool) -> float:
        """The steering rate (rad/s) that moves toward ``delta_cmd`` this step within the limits;
        ``first``: the car enters the plan already steering (the command is taken at once)."""
        target = min(max(delta_cmd, -self.max_steer), self.max_steer)
        if first:
            self.delta = target
            return 0.0
        step = self.max_steer_rate * dt
        return min(max(target - self.delta, -step), step) / dt

    def force(self, force_cmd: float, dt: float) -> float:
        self.u += (force_cmd - self.u) * (1.0 - math.exp(-dt / self.vehicle.accel_time_constant))
        return self.u


class KinematicCar:
    """The kinematic bicycle of :func:`compare.sim.simulate`, one step at a time.

    State: rear-axle pose (xr, yr, th), speed v (m/s, >= 0), steering angle, actuator force. The
    integration is the simulator's (midpoint rule on the rear axle).
    """

    name = "kinematic"

    def __init__(self, vehicle: VehicleParams = DEFAULT_VEHICLE) -> None:
        self.vehicle = vehicle
        self.wheelbase = vehicle.wheelbase
        self.act = _Actuators(vehicle, vehicle.max_steer, vehicle.max_steer_rate)
        self.xr = self.yr = self.th = self.v = 0.0
        self.accel = 0.0  # the last step's longitudinal acceleration dv/dt, m/s^2

    def reset(self, x: float, y: float, theta: float, v: float) -> None:
        """Put the car's centre at (x, y, theta) with speed v, steering straight, no force."""
        a = self.vehicle.rear_axle_to_centre
        self.xr, self.yr, self.th = x - a * math.cos(theta), y - a * math.sin(theta), theta
        self.v, self.accel = max(float(v), 0.0), 0.0
        self.act.delta, self.act.u = 0.0, 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        """Centre pose (x, y, theta)."""
        a = self.vehicle.rear_axle_to_centre
        return self.xr + a * math.cos(self.th), self.yr + a * math.sin(self.th), float(wrap_angle(self.th))

    @property
    def rear(self) -> tuple[float, float, float]:
        """Rear-axle pose (x, y, heading): the pure-pursuit reference."""
        return self.xr, self.yr, self.th

    @property
    def delta(self) -> float:
        return self.act.delta

    def step(self, delta_cmd: float, force_cmd: float, dt: float, first: bool = False) -> None:
        rate = self.act.steer(delta_cmd, dt, first)
        self.act.delta = min(max(self.act.delta + rate * dt, -self.act.max_steer), self.act.max_steer)
        u = self.act.force(force_cmd, dt)
        v_new = max(self.v + (u - self.vehicle.road_load(self.v)) * dt, 0.0)
        self.accel = (v_new - self.v) / dt
        v_mid = 0.5 * (self.v + v_new)
        omega = v_mid * math.tan(self.act.delta) / self.wheelbase
        th_mid = self.th + 0.5 * omega * dt
        self.xr += v_mid * math.cos(th_mid) * dt
        self.yr += v_mid * math.sin(th_mid) * dt
        self.th += omega * dt
        self.v = v_new


def commonroad_parameters(vehicle_type: int = 2, wheelbase: float | None = None):
    """The CommonRoad vehicle parameter set ``vehicle_type`` (1, 2 or 3), its axle distances ``a``
    (centre of mass to front axle) and ``b`` (to rear axle) scaled so that ``a + b = wheelbase`` (m;
    None keeps the car's own). ImportError naming the extra when the package is missing."""
    if vehicle_type not in COMMONROAD_VEHICLES:
        raise ValueError(f"vehicle_type must be one of {COMMONROAD_VEHICLES}, got {vehicle_type!r}")
    try:
        from vehiclemodels.vehicle_parameters import setup_vehicle_parameters
    except ImportError:
        raise ImportError("the single-track car needs commonroad-vehicle-models: "
                          "pip install -e '.[commonroad]' (or use the kinematic car)") from None
    p = setup_vehicle_parameters(vehicle_id=vehicle_type)
    if wheelbase is not None:
        if not (math.isfinite(wheelbase) and wheelbase > 0):
            raise ValueError(f"wheelbase must be a positive length in m, got {wheelbase!r}")
        scale = wheelbase / (p.a + p.b)
        p.a, p.b = p.a * scale, p.b * scale
    return p


class SingleTrackCar:
    """The CommonRoad single-track model (``vehicle_dynamics_st``: tyre slip, yaw dynamics).

    State (CommonRoad's order): centre-of-mass position sx, sy (m), steering angle delta (rad), speed
    v (m/s), yaw psi (rad), yaw rate (rad/s), slip angle at the centre of mass beta (rad). The
    footprint's centre is ``vehicle.rear_axle_to_centre`` ahead of the rear axle (as for the bicycle),
    so ``b - rear_axle_to_centre`` behind the centre of mass. Integrated with RK4, in as many
    sub-steps as keep the tyre dynamics stable (:meth:`_stiffness`: the yaw and slip modes' rates
    grow as 1 / v; the speed is taken at the step's end, a stopping car gets slow within one step).
    Inputs:
    the steering rate within the car's own steering limits, the longitudinal acceleration = delivered
    force minus road load (the actuator lag and road load of :class:`compare.sim.VehicleParams`;
    throttle and brake caps by the driver).
    """

    name = "st"

    def __init__(self, vehicle: VehicleParams = DEFAULT_VEHICLE, vehicle_type: int = 2) -> None:
        from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

        self._f = vehicle_dynamics_st
        self.vehicle, self.vehicle_type = vehicle, vehicle_type
        self.p = commonroad_parameters(vehicle_type, vehicle.wheelbase)
        self.wheelbase = float(self.p.a + self.p.b)
        # the driver's own steering limit stays the bicycle's: the plans never ask for more
        self.act = _Actuators(vehicle, min(vehicle.max_steer, float(self.p.steering.max)),
                              float(self.p.steering.v_max))
        self.x = np.zeros(7)
        self.accel = 0.0

    @property
    def _cog_ahead(self) -> float:
        """How far the centre of mass sits ahead of the footprint's centre, m."""
        return float(self.p.b - self.vehicle.rear_axle_to_centre)

    def reset(self, x: float, y: float, theta: float, v: float) -> None:
        """Centre of the footprint at (x, y, theta), speed v, no yaw rate or slip."""
        off = self._cog_ahead
        self.x = np.array([x + off * math.cos(theta), y + off * math.sin(theta), 0.0, max(float(v), 0.0),
                           theta, 0.0, 0.0])
        self.act.delta, self.act.u, self.accel = 0.0, 0.0, 0.0

    @property
    def v(self) -> float:
        return float(self.x[3])

    @property
    def delta(self) -> float:
        return float(self.x[2])

    @property
    def pose(self) -> tuple[float, float, float]:
        off = self._cog_ahead
        sx, sy, psi = self.x[0], self.x[1], self.x[4]
        return float(sx - off * math.cos(psi)), float(sy - off * math.sin(psi)), float(wrap_angle(psi))

    @property
    def rear(self) -> tuple[float, float, float]:
        sx, sy, psi = self.x[0], self.x[1], self.x[4]
        return float(sx - self.p.b * math.cos(psi)), float(sy - self.p.b * math.sin(psi)), float(psi)

    @property
    def slip(self) -> float:
        """Slip angle at the centre of mass, rad."""
        return float(self.x[6])

    def _stiffness(self, a: float) -> float:
        """Rate times speed (1/s * m/s) of the fastest of the model's yaw-rate and slip modes at the
        longitudinal acceleration ``a`` (m/s^2): the diagonal coefficients of ``vehicle_dynamics_st``
        (they carry the load transfer ``a h``; their 1 / v factor left out); 1.3 times the earlier
        estimate |p_ky1| g for the BMW 320i. What made a hard stop with the wheels turned blow up
        (slip angle 1e6 rad below 0.3 m/s) was the sub-step count taken at the step's start speed:
        braking at 1 g the speed falls 0.1 m/s within a step, the stiffness grows as 1 / v."""
        p, g = self.p, 9.81
        lf, lr = float(p.a), float(p.b)
        mu, c = float(p.tire.p_dy1), -float(p.tire.p_ky1) / float(p.tire.p_dy1)
        front, rear = g * lr - a * float(p.h_s), g * lf + a * float(p.h_s)
        yaw = mu * float(p.m) / (float(p.I_z) * (lf + lr)) * (lf**2 * c * abs(front) + lr**2 * c * abs(rear))
        slip = mu / (lf + lr) * c * (abs(front) + abs(rear))
        return max(yaw, slip)

    def _rhs(self, x: np.ndarray, u: list[float]) -> np.ndarray:
        return np.asarray(self._f(x, u, self.p), dtype=float)

    def step(self, delta_cmd: float, force_cmd: float, dt: float, first: bool = False) -> None:
        self.act.delta = float(self.x[2])
        rate = self.act.steer(delta_cmd, dt, first)
        if first:
            self.x[2] = self.act.delta
        u = self.act.force(force_cmd, dt)
        v0 = float(self.x[3])
        a = u - self.vehicle.road_load(v0)
        if v0 <= 0.0 and a <= 0.0:
            a = 0.0  # standing, brakes on: the model would otherwise roll backwards
        v_low = max(min(abs(v0), abs(v0) + a * dt), 0.1)  # the model is kinematic below 0.1 m/s
        n_sub = max(1, math.ceil(dt * self._stiffness(a) / (v_low * 2.0)))
        h = dt / n_sub
        x, inputs = self.x.copy(), [rate, a]
        for _ in range(n_sub):
            k1 = self._rhs(x, inputs)
            k2 = self._rhs(x + 0.5 * h * k1, inputs)
            k3 = self._rhs(x + 0.5 * h * k2, inputs)
            k4 = self._rhs(x + h * k3, inputs)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if x[3] < 0.0:  # it stops, it does not reverse
            x[3], x[5], x[6] = 0.0, 0.0, 0.0
        x[2] = min(max(x[2], -self.act.max_steer), self.act.max_steer)
        self.accel = (x[3] - v0) / dt
        self.x = x
        self.act.delta = float(x[2])


def make_car(model: str, vehicle: VehicleParams = DEFAULT_VEHICLE, vehicle_type: int = 2):
    """A car by name (:data:`VEHICLE_MODELS`); ValueError for an unknown one."""
    if model == "kinematic":
        return KinematicCar(vehicle)
    if model == "st":
        return SingleTrackCar(vehicle, vehicle_type)
    raise ValueError(f"unknown vehicle model {model!r}; choose one of {', '.join(VEHICLE_MODELS)}")


# ---------------------------------------------------------------------------------------- driver
class PlanFollower:
    """The driver of :func:`compare.sim.simulate` for one plan, evaluated at any state and time.

    ``plan``: a Trajectory of centre poses on the scenario clock. ``command(t, car)`` returns the
    steering angle (rad) and force per mass (m/s^2, throttle/brake capped) the driver asks for. The
    control law is the simulator's: pure pursuit on the rear-axle path toward a target inside the
    visible horizon, speed ``v_plan + k_s e_s`` (along-track error at the same time) capped by the
    planned speeds ahead, force ``a_plan + k_v (v_cmd - v) + road load``.
    """

    def __init__(self, plan: Trajectory, vehicle: VehicleParams = DEFAULT_VEHICLE,
                 follower: FollowerConfig = DEFAULT_FOLLOWER, rear_axle_to_centre: float | None = None
                 ) -> None:
        self.plan, self.vehicle, self.cfg = plan, vehicle, follower
        a = vehicle.rear_axle_to_centre if rear_axle_to_centre is None else rear_axle_to_centre
        ext = follower.lookahead_max + 5.0
        self.s_plan = plan.arclength
        self.centre_path = PolylinePath.build(plan.x, plan.y, float(plan.theta[-1]), ext)
        rx, ry = plan.x - a * np.cos(plan.theta), plan.y - a * np.sin(plan.theta)
        self.rear_path = PolylinePath.build(rx, ry, float(plan.theta[-1]), ext)
        self.s_rear_plan = self.rear_path.s[: plan.n]
        tm = 0.5 * (plan.t[:-1] + plan.t[1:])
        v = plan.speeds
        if tm.size < 2:
            self.t_knots, self.v_knots = np.array([plan.t[0], plan.t[-1]]), np.array([v[0], v[0]])
            self.a_knots = np.zeros(1)
        else:
            self.t_knots, self.v_knots, self.a_knots = tm, v, np.diff(v) / np.diff(tm)
        self.s_mid = 0.5 * (self.s_plan[:-1] + self.s_plan[1:])
        self.v_by_place = v
        self.t_end = float(plan.t[-1])
        self.s_c = self.s_r = 0.0

    def start_speed(self) -> float:
        """The plan's speed at its start, m/s."""
        return float(self.v_knots[0])

    def along(self, x: float, y: float) -> float:
        """Arc length (m) of the centre (x, y) projected on the plan near the last projection."""
        return self.centre_path.project(x, y, self.s_c, 2.0, 5.0)

    def command(self, t: float, car) -> tuple[float, float]:
        cfg, veh = self.cfg, self.vehicle
        v, tau = car.v, veh.accel_time_constant
        xc, yc, _ = car.pose
        self.s_c = self.centre_path.project(xc, yc, self.s_c, 2.0, 3.0 + 2.0 * v * cfg.dt)
        if t <= self.t_end:
            s_ref = float(np.interp(t, self.plan.t, self.s_plan))
            v_ref = float(np.interp(t, self.t_knots, self.v_knots))
            j = int(np.searchsorted(self.t_knots, t + tau)) - 1
            a_ref = float(self.a_knots[j]) if 0 <= j < self.a_knots.size else 0.0
        else:
            s_ref, v_ref, a_ref = float(self.s_plan[-1]), 0.0, 0.0
        s_see = max(float(np.interp(t + cfg.horizon, self.plan.t, self.s_plan)), self.s_c + v * cfg.horizon)
        react = v * (1.0 / cfg.speed_gain + tau)
        v_here, v_ahead = speeds_by_place(self.s_c, s_see, self.s_mid, self.v_by_place,
                                           float(self.s_plan[-1]), cfg.anticipation_decel, react)
        v_cap = min(cfg.speed_ratio * v_here, v_ahead) + cfg.creep_speed
        v_cmd = min(max(v_ref + cfg.position_gain * (s_ref - self.s_c), 0.0), v_cap)
        force = a_ref + cfg.speed_gain * (v_cmd - v) + veh.road_load(v)
        force = min(max(force, -veh.max_brake), veh.max_accel)

        xr, yr, th = car.rear
        self.s_r = self.rear_path.project(xr, yr, self.s_r, 2.0, 3.0 + 2.0 * v * cfg.dt)
        look = min(max(cfg.lookahead_min + cfg.lookahead_gain * v, cfg.lookahead_min), cfg.lookahead_max)
        if t + cfg.horizon >= self.t_end:
            s_visible = float(self.rear_path.s[-1])
        else:
            s_visible = float(np.interp(t + cfg.horizon, self.plan.t, self.s_rear_plan))
        s_target = min(self.s_r + look, max(s_visible, self.s_r + cfg.lookahead_min))
        gx, gy = self.rear_path.point(s_target)
        dist = math.hypot(gx - xr, gy - yr)
        if dist > 1e-6:
            alpha = math.atan2(gy - yr, gx - xr) - th
            delta_cmd = math.atan(2.0 * car.wheelbase * math.sin(alpha) / dist)
        else:
            delta_cmd = car.delta
        grip = math.atan(car.wheelbase * veh.max_lateral_accel / (v * v)) if v > 0.1 else veh.max_steer
        limit = min(veh.max_steer, grip)
        return min(max(delta_cmd, -limit), limit), force



def braking_limit(car) -> float:
    """The hardest deceleration (m/s^2, > 0) ``car`` delivers: the driver's brake cap
    (``VehicleParams.max_brake``, the paper's 1 g) and, for the single-track car, the CommonRoad
    model's own bound ``longitudinal.a_max`` (``acceleration_constraints`` clips |a| there; 11.5 m/s^2
    for the BMW 320i), whichever is lower. Road load would add a little; it is left out (it is < 0.1
    m/s^2 below 20 m/s)."""
    limit = float(car.vehicle.max_brake)
    params = getattr(car, "p", None)
    if params is not None:
        limit = min(limit, float(params.longitudinal.a_max))
    return limit


def rear_offset(car) -> float:
    """How far the car's pure-pursuit reference (rear axle) sits behind its footprint centre, m."""
    return float(car.vehicle.rear_axle_to_centre)


# ---------------------------------------------------------------------------------------- records
@dataclass
class DriveLog:
    """The states of a drive at the sim rate: t (s), centre x, y (m), theta (rad), speed (m/s),
    steering (rad), longitudinal acceleration (m/s^2), slip angle (rad; 0 for the bicycle)."""

    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    steering: list[float] = field(default_factory=list)
    accel: list[float] = field(default_factory=list)
    slip: list[float] = field(default_factory=list)

    def record(self, t: float, car) -> None:
        x, y, th = car.pose
        self.t.append(t)
        self.x.append(x)
        self.y.append(y)
        self.theta.append(th)
        self.v.append(car.v)
        self.steering.append(car.delta)
        self.accel.append(car.accel)
        self.slip.append(getattr(car, "slip", 0.0))

    def trajectory(self, dt: float | None = None) -> Trajectory:
        """The driven centre poses as a Trajectory, every ``dt`` s (None: every state; last kept)."""
        t = np.asarray(self.t)
        idx = np.arange(t.size)
        if dt is not None and t.size > 2:
            step = max(1, int(round(dt / max(t[1] - t[0], 1e-9))))
            idx = np.arange(0, t.size, step)
            if idx[-1] != t.size - 1:
                idx = np.append(idx, t.size - 1)
        x, y, th = np.asarray(self.x), np.asarray(self.y), np.asarray(self.theta)
        return Trajectory(x[idx], y[idx], th[idx], t[idx])


def following_errors(log: DriveLog, plan: Trajectory) -> np.ndarray:
    """(K,) distance (m) between the driven and the planned centre at the same times."""
    planned = plan.at(np.asarray(log.t))
    return np.hypot(np.asarray(log.x) - planned[:, 0], np.asarray(log.y) - planned[:, 1])


def drive_plan_stepwise(plan: Trajectory, car, follower: FollowerConfig = DEFAULT_FOLLOWER,
                        vehicle: VehicleParams = DEFAULT_VEHICLE, t_stop: float | None = None,
                        stop=None) -> DriveLog:
    """Drive ``plan`` from its first pose at its start speed until ``t_stop`` (default: its end) or
    until ``stop(t, car)`` is true; returns the log at ``follower.dt``."""
    driver = PlanFollower(plan, vehicle, follower, rear_offset(car))
    car.reset(float(plan.x[0]), float(plan.y[0]), float(plan.theta[0]), driver.start_speed())
    t, dt = float(plan.t[0]), follower.dt
    t_end = float(plan.t[-1]) if t_stop is None else float(t_stop)
    log = DriveLog()
    k = 0
    while True:
        log.record(t, car)
        if t >= t_end - 1e-9 or (stop is not None and stop(t, car)):
            return log
        delta_cmd, force = driver.command(t, car)
        car.step(delta_cmd, force, dt, first=k == 0)
        k += 1
        t = float(plan.t[0]) + k * dt
