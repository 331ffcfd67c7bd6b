"""``python -m compare.replan``: drive in closed loop while the moving car deviates from its schedule.

    python -m compare.replan --scenario crossing                 # brake and late, 5 seeds
    python -m compare.replan --scenario all --deviation late --seeds 0,1
    python -m compare.replan --scenario crossing --quick         # smoke run

The world: the scenario as announced (every moving car's schedule), and the truth, in which one car
(the one that passes closest to the ego's first plan) deviates from its schedule: ``brake`` (it
brakes hard at 6 m/s^2 at a time drawn from the seed 0.5-3 s before it reaches the point of its route
nearest to the ego's path, stops (even seeds) or slows to 25-50 % of its speed (odd seeds), holds
that for 2-4 s, then speeds up at 2 m/s^2 to its announced speed) or ``late`` (its whole schedule
1 s later). ``none`` keeps the
schedule. The ego never learns the future of the truth, only the present.

Three variants per (scenario, seed, deviation), each driven by the same simulated car
(:mod:`compare.vehicle`, the CommonRoad single-track model by default) with the same driver:

- ``closed_loop``: ``dnfomp_nlp.Planner`` plans on the announced world at t = 0, then replans at 10 Hz
  (``--rate``) from the car's current state (pose and speed) with the current prediction. The
  prediction (:func:`predict_obstacle`): a car observed on its schedule (within 0.5 m and 0.5 m/s) is
  predicted by its schedule; one that is not, by its observed acceleration along its announced route
  from where it is seen now, its speed held between 0 and its announced speed (the route is known
  from the map, the timing is not; ``--prediction route-cv``: constant speed). The planner gets a new
  prediction only when it moved by more than ``--prediction-tolerance`` m anywhere over the horizon,
  because every new prediction costs a field refinement with the per-plan field. A replan that is
  not ``solved`` is not driven: the car keeps its current plan if that is still collision-free against
  the prediction, else takes the new plan if that is, else brakes along its current path if that is;
  if none is, the one whose first predicted collision comes latest. The emergency stop is the car's
  own: its physical braking limit (:func:`compare.vehicle.braking_limit`, 1 g for the CommonRoad
  car; the NLP's 3 m/s^2 ``accel_limit`` is a comfort bound) through its brake lag, checked where
  the car will really be, and driven as a brake command held until a replan is driven again. A warm
  replan starts from the planner's last result, a rejected one too; after 3 replans in a row that
  are not solved (``--restart-after``) the next one plans cold from the car's state and time.
  Time is simulated: the car waits while the planner thinks (``--latency``: it drives on with the
  old plan for the replan's measured wall time, and the next replan starts when this one is done).
  Headway (``--headway S``, default 1 s; 0: off): every prediction the planner gets has each car
  grown backward by S x its speed + 2 m (:func:`grown_for_headway`; capped so that the ego's
  footprint now stays outside it), so the plans keep that time gap behind a car; the loop's first
  plan is a cold one on the announced cars so grown (the other variants drive the plan made without
  it). A car off its schedule may also speed up again: its prediction reaches forward by how much
  farther it gets in one headway at ``--speed-up-accel`` (default 3 m/s^2, the planner's own comfort
  bound) than predicted (:func:`speed_up_margin`). Plans are verified against the grown prediction
  they were made for; the fallbacks above are
  checked against the predicted cars at their own size, and every reported collision, clearance
  and time headway (:func:`time_headways`) is against the true cars.
- ``open_loop``: the first plan, driven unchanged.
- ``paper_replan``: the paper's continuous replanning (the registered method ``replan``: Adam with
  snapshots of the cars frozen every 2 s), planned on the true world (it only ever reads the cars'
  present poses, so it is told nothing of the future), its stitched trajectory driven by the car.

Every driven trajectory is checked by ``dnfomp_nlp.geometry.check_trajectory`` against the true
world (static map and the cars' true trajectories). Outputs in ``--out`` (default
``results/replan/<scenario>/``): ``replan.json`` (every record, the deviations, the true cars),
``runs.jsonl`` (each record as it ends), ``replan.md`` (the table) and ``replan.png`` (the figure).
Bad input: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compare import records
from compare.options import OneLineParser
from compare.sim import FollowerConfig, VehicleParams
from compare.vehicle import (
    DEFAULT_FOLLOWER,
    DEFAULT_VEHICLE,
    VEHICLE_MODELS,
    DriveLog,
    PlanFollower,
    braking_limit,
    make_car,
    rear_offset,
)
from dnfomp_nlp.scenario import MovingObstacle, Scenario
from dnfomp_nlp.trajectory import Trajectory

PROG = "python -m compare.replan"
DEVIATIONS = ("brake", "late", "none")
DEFAULT_DEVIATIONS = ("brake", "late")
VARIANTS = ("closed_loop", "open_loop", "paper_replan")
PREDICTIONS = ("route-ca", "route-cv", "announced")
DEFAULT_SEEDS = 5
DEFAULT_N_POSES = 100
QUICK_N_POSES = 40
#: --quick: the paper's method with fewer Adam iterations (as ``compare.run --quick``)
QUICK_PAPER_OPTIONS = {"solver.iterations": 400}
#: a car's "late" deviation (s) and its brake manoeuvre (m/s^2, s)
LATE_S = 1.0
BRAKE_DECEL = 6.0
RESUME_ACCEL = 2.0
#: a car is on schedule while its observed place and speed are this close to the schedule (m, m/s)
ON_SCHEDULE_M = 0.5
ON_SCHEDULE_MPS = 0.5
#: sampling of the true deviating car and of the predictions (s)
TRUTH_DT = 0.1
PREDICTION_DT = 0.25
#: the time gap (s) the closed loop's predictions keep behind a car ahead (``--headway``): 1 s, the
#: common urban rule of thumb for a time headway (half the 2-second rule of open roads)
DEFAULT_HEADWAY_S = 1.0
MAX_HEADWAY_S = 10.0
#: with a headway on, the gap (m) also kept behind a car that stands (IDM's s0 is 2 m)
STANDSTILL_M = 2.0
#: with a headway on, a car off its schedule may speed up at this (m/s^2) instead of doing what it is
#: observed to do, up to its announced speed: the NLP's own comfort bound (``NlpConfig.accel_limit``),
#: so the ego assumes of the others what it allows itself (``--speed-up-accel``; 0: off)
SPEED_UP_ACCEL = 3.0
#: a grown car's rear stays this far (m) from the ego's current footprint: more than the planner's
#: 0.3 m safety margin (``loop.safety_margin``), so a replan never starts inside its own prediction
HEADWAY_CLEAR_M = 0.5
#: a grown car is at most this long (m): the shipped pair field is trained for obstacles of
#: 0.5-20 m (``field.encodings.PairEncoding``); 1 s at 13 m/s plus the standstill gap fits
MAX_GROWN_LENGTH_M = 20.0
#: the time-headway measure counts a car ahead as followed within this gap (m) and heading (rad),
#: while the ego drives at least this fast (m/s; a time gap of a standing car is not defined)
FOLLOW_RANGE_M = 40.0
FOLLOW_HEADING_RAD = 0.5
FOLLOW_MIN_SPEED = 1.0


# ============================================================================ routes and schedules
@dataclass(frozen=True, eq=False)
class Route:
    """A moving obstacle's announced path and schedule, in arc-length coordinates.

    s, x, y, theta: (M,) knots of the path (arc length m strictly increasing, position m, unwrapped
    heading rad). t_sched, s_sched: (K,) the schedule (s, m): where along the path the car is
    announced to be when. Before s = 0 the path goes on straight backwards (a car that is late was
    there); beyond its end the car stays at the end (as the schedule holds it).
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    t_sched: np.ndarray
    s_sched: np.ndarray

    @classmethod
    def of(cls, obs: MovingObstacle) -> Route:
        d = np.hypot(np.diff(obs.x), np.diff(obs.y))
        s = np.concatenate([[0.0], np.cumsum(d)])
        keep = np.concatenate([[True], d > 1e-9])
        theta = np.unwrap(obs.theta)
        return cls(s[keep], obs.x[keep], obs.y[keep], theta[keep], np.asarray(obs.t, float), s)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point(self, s) -> np.ndarray:
        """(K, 3) poses x, y, theta at arc lengths ``s`` (K,)."""
        sq = np.atleast_1d(np.asarray(s, dtype=float))
        x, y = np.interp(sq, self.s, self.x), np.interp(sq, self.s, self.y)
        th = np.interp(sq, self.s, self.theta)
        back = sq < 0.0
        if np.any(back):
            x[back] = self.x[0] + sq[back] * math.cos(self.theta[0])
            y[back] = self.y[0] + sq[back] * math.sin(self.theta[0])
        return np.stack([x, y, th], axis=1)

    def _first_speed(self) -> float:
        if self.t_sched.size < 2:
            return 0.0
        return float((self.s_sched[1] - self.s_sched[0]) / (self.t_sched[1] - self.t_sched[0]))

    def scheduled(self, t) -> np.ndarray:
        """Announced arc length (m) at times ``t`` (s); before the schedule starts, extrapolated back
        at its first speed (the car was driving before), after it ends held."""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        s = np.interp(tq, self.t_sched, self.s_sched)
        early = tq < self.t_sched[0]
        s[early] = self.s_sched[0] + self._first_speed() * (tq[early] - self.t_sched[0])
        return s

    def scheduled_speed(self, t) -> np.ndarray:
        """Announced speed (m/s) at times ``t``: the speed of the schedule's segment around t."""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        if self.t_sched.size < 2:
            return np.zeros(tq.size)
        seg = np.diff(self.s_sched) / np.diff(self.t_sched)
        i = np.clip(np.searchsorted(self.t_sched, tq, side="right") - 1, 0, seg.size - 1)
        v = seg[i]
        v[tq >= self.t_sched[-1]] = 0.0
        v[tq < self.t_sched[0]] = self._first_speed()
        return v

    def speed_by_place(self, s: float) -> float:
        """The announced speed (m/s) where the schedule passes arc length ``s`` (0 at the end)."""
        if self.t_sched.size < 2 or s >= self.length:
            return 0.0
        seg = np.diff(self.s_sched) / np.diff(self.t_sched)
        moving = seg > 1e-9
        if not np.any(moving):
            return 0.0
        ends = self.s_sched[1:][moving]
        i = min(int(np.searchsorted(ends, s)), ends.size - 1)
        return float(seg[moving][i])


# ============================================================================ deviations
@dataclass(frozen=True)
class Deviation:
    """How the true car departs from its announced schedule.

    kind: "brake", "late" or "none". obstacle: index of the deviating moving obstacle. t_conflict (s):
    "brake": when the car is announced at the point of its route nearest to the ego's path; else when
    the ego's first plan passes closest to it (as announced). delay (s, "late"). brake_time (s),
    decel (m/s^2), low_speed (m/s; 0 = it stops), hold (s at the low speed), resume_accel (m/s^2),
    "brake" only.
    """

    kind: str
    obstacle: int = 0
    t_conflict: float = 0.0
    delay: float = 0.0
    brake_time: float = math.inf
    decel: float = BRAKE_DECEL
    low_speed: float = 0.0
    hold: float = 0.0
    resume_accel: float = RESUME_ACCEL

    def __post_init__(self) -> None:
        if self.kind not in DEVIATIONS:
            raise ValueError(f"deviation kind must be one of {DEVIATIONS}, got {self.kind!r}")


def closest_approach_to(plan: Trajectory, obstacles: Sequence[MovingObstacle]) -> tuple[int, float]:
    """(index, time s) of the moving obstacle that passes nearest to the ego's ``plan`` (centre to
    centre, at the same times) among those that move; (-1, 0) when none moves."""
    t = np.arange(plan.t[0], plan.t[-1] + 1e-9, 0.05)
    ego = plan.at(t)
    best, out = math.inf, (-1, 0.0)
    for i, obs in enumerate(obstacles):
        if Route.of(obs).length < 1.0:
            continue
        p = obs.pose_at(t)
        d = np.hypot(p[:, 0] - ego[:, 0], p[:, 1] - ego[:, 1])
        d[~obs.exists_at(t)] = math.inf
        j = int(np.argmin(d))
        if d[j] < best:
            best, out = float(d[j]), (i, float(t[j]))
    return out


def conflict_time(plan: Trajectory, obs: MovingObstacle) -> float:
    """When (s, on the announced schedule) the car is nearest to the ego's path, in space only: where
    its route crosses or touches the path of ``plan`` (the earliest such time within 0.5 m)."""
    t = np.arange(max(float(obs.t[0]), 0.0), float(obs.t[-1]) + 1e-9, 0.05)
    if t.size == 0:
        return float(obs.t[0])
    car = obs.pose_at(t)[:, :2]
    path = plan.densified(max_ds=0.5, max_dt=1e9).poses[:, :2]
    d = np.sqrt(((car[:, None, :] - path[None, :, :]) ** 2).sum(axis=2).min(axis=1))
    d[~obs.exists_at(t)] = math.inf
    return float(t[int(np.argmax(d <= d.min() + 0.5))])


def make_deviation(kind: str, announced: Scenario, first_plan: Trajectory, seed: int) -> Deviation:
    """The deviation of ``kind`` for this scenario and seed (see the module docstring); the car is
    the moving obstacle nearest to ``first_plan`` at the same times. ``none`` when no obstacle moves.
    ``brake``: 0.5-3 s (drawn from the seed) before the car reaches the point of its route nearest to
    the ego's path (:func:`conflict_time`): from 6 m/s that stops it 0-15 m before that point."""
    index, t_c = closest_approach_to(first_plan, announced.moving_obstacles)
    if kind == "none" or index < 0:
        return Deviation("none", max(index, 0), t_c)
    if kind == "late":
        return Deviation("late", index, t_c, delay=LATE_S)
    rng = np.random.default_rng([int(seed), 14])
    lead, hold = rng.uniform(0.5, 3.0), rng.uniform(2.0, 4.0)
    obs = announced.moving_obstacles[index]
    route = Route.of(obs)
    t_cross = conflict_time(first_plan, obs)
    t_b = max(t_cross - lead, 0.5)
    v_b = float(route.scheduled_speed([t_b])[0])
    low = 0.0 if seed % 2 == 0 else float(rng.uniform(0.25, 0.5)) * v_b
    return Deviation("brake", index, t_cross, brake_time=t_b, low_speed=low, hold=hold)


def true_progress(route: Route, dev: Deviation, t_end: float, dt: float = 0.01) -> tuple[np.ndarray, ...]:
    """(t, s, v): the true car's time grid (s), arc length (m) and speed (m/s) on [0, t_end]."""
    t = np.arange(0.0, t_end + dt / 2, dt)
    if dev.kind == "late":
        return t, route.scheduled(t - dev.delay), route.scheduled_speed(t - dev.delay)
    s, v = route.scheduled(t), route.scheduled_speed(t)
    if dev.kind == "none" or dev.brake_time >= t_end:
        return t, s, v
    k0 = int(np.searchsorted(t, dev.brake_time))
    s_k, v_k, t_low = float(s[k0]), float(v[k0]), None
    for k in range(k0, t.size):
        s[k], v[k] = s_k, v_k
        if t_low is None:  # braking
            v_next = max(v_k - dev.decel * dt, dev.low_speed)
            if v_next <= dev.low_speed + 1e-12:
                t_low = t[k]
        elif t[k] < t_low + dev.hold:  # holding the low speed
            v_next = dev.low_speed
        else:  # back to the announced speed of the place
            v_next = min(v_k + dev.resume_accel * dt, route.speed_by_place(s_k))
        s_k = min(s_k + 0.5 * (v_k + v_next) * dt, route.length)
        v_k = v_next if s_k < route.length else 0.0
    return t, s, v


@dataclass(frozen=True, eq=False)
class CarTruth:
    """One moving obstacle as it really drives: its announced route, its true progress, the true
    MovingObstacle (the announced one itself when it keeps its schedule)."""

    announced: MovingObstacle
    route: Route
    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    obstacle: MovingObstacle
    deviates: bool

    def observe(self, t: float) -> tuple[float, float]:
        """What the ego's sensors give at time ``t`` (s): the car's place along its route (m) and its
        speed (m/s) now (a perfect tracker; nothing of its future)."""
        return float(np.interp(t, self.t, self.s)), float(np.interp(t, self.t, self.v))

    def observed_accel(self, t: float, window: float = 0.1) -> float:
        """The car's acceleration (m/s^2) as a tracker sees it at ``t``: from its speeds ``window`` s
        apart, the later one now (causal, so it lags a change by about window / 2)."""
        t0 = max(t - window, float(self.t[0]))
        if t - t0 <= 1e-9:
            return 0.0
        return (float(np.interp(t, self.t, self.v)) - float(np.interp(t0, self.t, self.v))) / (t - t0)


def make_truth(announced: Scenario, dev: Deviation, t_end: float) -> list[CarTruth]:
    """Every moving obstacle's truth on [0, t_end] s under ``dev``."""
    out = []
    for i, obs in enumerate(announced.moving_obstacles):
        route = Route.of(obs)
        deviates = dev.kind != "none" and i == dev.obstacle
        t, s, v = true_progress(route, dev if deviates else Deviation("none"), t_end)
        if deviates:
            ts = np.arange(0.0, t_end + TRUTH_DT / 2, TRUTH_DT)
            p = route.point(np.interp(ts, t, s))
            shift = dev.delay if dev.kind == "late" else 0.0
            existence = (obs.existence[0] + shift, obs.existence[1] + shift)
            true_obs = MovingObstacle(obs.length, obs.width, ts, p[:, 0], p[:, 1], p[:, 2], existence)
        else:
            true_obs = obs
        out.append(CarTruth(obs, route, t, s, v, true_obs, deviates))
    return out


def true_scenario(announced: Scenario, truths: Sequence[CarTruth]) -> Scenario:
    return announced.with_moving_obstacles([c.obstacle for c in truths])


# ============================================================================ prediction
def ahead_ca(v0: float, a: float, hi: float, tau: np.ndarray) -> np.ndarray:
    """Distance (m) covered in ``tau`` (K,) s from speed ``v0`` at constant acceleration ``a`` (m/s^2),
    the speed held within [0, hi] m/s once it gets there."""
    if abs(a) < 1e-9:
        return v0 * tau
    bound = hi if a > 0 else 0.0
    t_hit = max((bound - v0) / a, 0.0)
    early = np.minimum(tau, t_hit)
    return v0 * early + 0.5 * a * early**2 + bound * np.maximum(tau - t_hit, 0.0)


def predict_obstacle(car: CarTruth, t: float, rule: str, horizon: float) -> MovingObstacle:
    """The prediction of one car made at time ``t`` (s) from what has been observed up to now (``rule``):

    "route-ca": the announced schedule while the car is observed on it (within ON_SCHEDULE_M and
    ON_SCHEDULE_MPS); otherwise the car's observed track since t = 0 followed by its observed
    acceleration along its announced route from its place and speed now, the speed held between 0
    (a braking car stops) and its announced speed (an accelerating car gets back to it), over
    ``horizon`` s. "route-cv": the same with constant speed. "announced": always the announced
    schedule (no prediction updates). A car not in the world now (outside its existence window) is
    predicted by its schedule. The observed past says nothing of the future the ego plans for; it
    keeps the planner's focus set (poses of the cars near the route, any time) from going empty once a
    car has left the route (see the report on ``ScenarioField.retarget``).
    """
    ann = car.announced
    if not predicted_off_schedule(car, t, rule):
        return ann
    s_obs, v_obs = car.observe(t)
    past = np.arange(0.0, t - 1e-9, PREDICTION_DT)
    tau = np.arange(0.0, horizon + PREDICTION_DT / 2, PREDICTION_DT)
    ahead = s_obs + _predicted_ahead(car, t, rule, tau)
    s = np.concatenate([np.interp(past, car.t, car.s), np.minimum(ahead, car.route.length)])
    p = car.route.point(s)
    return MovingObstacle(ann.length, ann.width, np.concatenate([past, t + tau]), p[:, 0], p[:, 1], p[:, 2],
                          ann.existence)


def predicted_off_schedule(car: CarTruth, t: float, rule: str) -> bool:
    """Does ``rule`` predict ``car`` at time ``t`` (s) from its observed state rather than by its
    announced schedule: it is in the world now and not within ON_SCHEDULE_M / ON_SCHEDULE_MPS of the
    schedule (never with "announced")?"""
    if rule == "announced" or not bool(car.announced.exists_at([t])[0]):
        return False
    s_obs, v_obs = car.observe(t)
    s_sched = float(car.route.scheduled([t])[0])
    v_sched = float(car.route.scheduled_speed([t])[0])
    return not (abs(s_obs - s_sched) <= ON_SCHEDULE_M and abs(v_obs - v_sched) <= ON_SCHEDULE_MPS)


def _top_speed(car: CarTruth, s_obs: float, v_obs: float) -> float:
    """The speed (m/s) a car off its schedule gets back to: its announced speed at its place, or its
    own if faster."""
    return max(v_obs, car.route.speed_by_place(s_obs))


def _predicted_ahead(car: CarTruth, t: float, rule: str, tau: np.ndarray) -> np.ndarray:
    """How far (m) ``rule`` predicts a car off its schedule to drive along its route in ``tau`` (K,) s
    from its observed state at ``t``: at its observed acceleration ("route-ca", the speed held in
    [0, its top speed]) or at its observed speed ("route-cv")."""
    s_obs, v_obs = car.observe(t)
    if rule == "route-ca":
        return ahead_ca(v_obs, car.observed_accel(t), _top_speed(car, s_obs, v_obs), tau)
    return v_obs * tau


def speed_up_margin(car: CarTruth, t: float, rule: str, window_s: float, accel: float) -> float:
    """How much farther (m) ``car`` gets in ``window_s`` s from ``t`` (s) if, instead of what ``rule``
    predicts, it speeds up at ``accel`` (m/s^2) to its top speed (its announced speed at its place, or
    its own if faster): what a prediction of it must reach forward to cover both for one time
    headway. 0 for a car predicted by its schedule (on it, not in the world, or ``rule`` "announced"),
    with ``accel`` or ``window_s`` 0, and when the prediction is already the faster one.

    The case this is for: a car that has slowed and holds a low speed is predicted to keep it; the ego
    may then plan to cross in front of it, and if it speeds up again the gap in front of it is all the
    ego has (0.06 m in one drive before this margin)."""
    if not (math.isfinite(window_s) and window_s >= 0.0):
        raise ValueError(f"window_s must be a finite number >= 0 s, got {window_s}")
    if not (math.isfinite(accel) and accel >= 0.0):
        raise ValueError(f"accel must be a finite number >= 0 m/s^2, got {accel}")
    if window_s == 0.0 or accel == 0.0 or not predicted_off_schedule(car, t, rule):
        return 0.0
    s_obs, v_obs = car.observe(t)
    tau = np.array([window_s])
    faster = ahead_ca(v_obs, accel, _top_speed(car, s_obs, v_obs), tau)
    return max(float(faster[0] - _predicted_ahead(car, t, rule, tau)[0]), 0.0)


def recent_speed(obs: MovingObstacle, t: float, window: float) -> float:
    """The fastest (m/s) ``obs`` moves over the time window [t - window, t] (s), by its samples (positions
    are interpolated linearly between them, so each segment has one speed; before the first and after
    the last sample it stands). 0 when no segment of its samples overlaps the window."""
    ts = np.asarray(obs.t, dtype=float)
    if ts.size < 2:
        return 0.0
    v = np.hypot(np.diff(obs.x), np.diff(obs.y)) / np.diff(ts)
    overlaps = (ts[1:] > t - window) & (ts[:-1] <= t)
    return float(v[overlaps].max()) if np.any(overlaps) else 0.0


def room_behind(obs: MovingObstacle, t: float, ego: tuple[float, float, float, float, float]) -> float:
    """How far (m) ``obs``'s footprint at time ``t`` (s) can grow backward along its heading before it
    touches the ``ego`` footprint (x, y, theta, length, width: centre m, rad, m): inf when the ego is not
    behind it (no part of the ego in the strip the car sweeps backward, or any part beside or ahead of
    its rear), 0 when the ego already touches that strip at the car's rear."""
    px, py, pth = obs.pose_at([t])[0]
    ex, ey, eth, el, ew = (float(v) for v in ego)
    from dnfomp_nlp.geometry import rectangle_corners

    corners = rectangle_corners(np.array([ex]), np.array([ey]), np.array([eth]), el, ew)[0]
    c, s = math.cos(pth), math.sin(pth)
    du, dv = corners[:, 0] - px, corners[:, 1] - py
    u, v = c * du + s * dv, -s * du + c * dv  # the ego's corners in the car's frame (u along its heading)
    half_w, rear = 0.5 * obs.width, -0.5 * obs.length
    # the ego polygon clipped to the strip |v| <= half_w: its corners inside and its edges' crossings
    inside = list(u[np.abs(v) <= half_w])
    for i in range(4):
        j = (i + 1) % 4
        for edge in (-half_w, half_w):
            if (v[i] - edge) * (v[j] - edge) < 0.0:
                inside.append(u[i] + (u[j] - u[i]) * (edge - v[i]) / (v[j] - v[i]))
    if not inside or min(inside) >= rear:
        return math.inf
    return max(rear - max(inside), 0.0)


def grown_for_headway(obs: MovingObstacle, t: float, headway_s: float, standstill_m: float = STANDSTILL_M,
                      ego: tuple[float, float, float, float, float] | None = None,
                      clear_m: float = HEADWAY_CLEAR_M, max_length: float = MAX_GROWN_LENGTH_M,
                      ahead_m: float = 0.0) -> MovingObstacle:
    """A prediction ``obs`` (made at time ``t``, s) that also covers the time gap ``headway_s`` (s) behind
    the car: its footprint lengthened backward along its heading by ``headway_s * v + standstill_m``
    (m), its front where it was, at every sample, so a plan that keeps clear of the grown car keeps
    that gap to the car itself. Pure; ``obs`` itself when the growth is 0 (``headway_s`` = 0: off).

    One length for the whole prediction (a MovingObstacle has one): v (m/s) is the fastest the car
    drives in the last ``headway_s`` s up to ``t`` (:func:`recent_speed`), so a car that brakes keeps
    the gap of its speed before braking for one time gap, and one that stands keeps only
    ``standstill_m``; a car that speeds up gets its growth as it does (the loop predicts again at
    10 Hz). The total length is capped at ``max_length`` m (the pair field's trained range).

    ``ego`` (x, y, theta, length, width: the ego's footprint at ``t``, centre m, rad, m): the growth is
    capped so that this footprint stays ``clear_m`` m outside the grown car (:func:`room_behind`):
    when the ego is already closer than the gap (a cut-in, after an emergency stop) the replan
    starts outside its prediction and the plan is asked not to close in further, rather than to
    leave an obstacle it stands in. The cap is for the pose at ``t`` only.

    ``ahead_m`` (m): also lengthen it forward by this much (:func:`speed_up_margin`: a car off its
    schedule that may speed up again), capped in the same way where the ego is ahead of it
    (:func:`room_behind` of the car turned around) and within ``max_length`` after the growth behind.
    Only with the headway on (``headway_s`` > 0).
    """
    if not (math.isfinite(headway_s) and headway_s >= 0.0):
        raise ValueError(f"headway_s must be a finite number >= 0 s, got {headway_s}")
    if not (math.isfinite(standstill_m) and standstill_m >= 0.0):
        raise ValueError(f"standstill_m must be a finite number >= 0 m, got {standstill_m}")
    if not (math.isfinite(ahead_m) and ahead_m >= 0.0):
        raise ValueError(f"ahead_m must be a finite number >= 0 m, got {ahead_m}")
    if headway_s == 0.0:
        return obs
    growth = headway_s * recent_speed(obs, t, headway_s) + standstill_m
    growth = min(growth, max(max_length - obs.length, 0.0))
    front = min(ahead_m, max(max_length - obs.length - growth, 0.0))
    if ego is not None and bool(obs.exists_at([t])[0]):
        growth = min(growth, max(room_behind(obs, t, ego) - clear_m, 0.0))
        if front > 0.0:
            turned = MovingObstacle(obs.length, obs.width, obs.t, obs.x, obs.y, obs.theta + math.pi,
                                    obs.existence)
            front = min(front, max(room_behind(turned, t, ego) - clear_m, 0.0))
    if growth <= 0.0 and front <= 0.0:
        return obs
    c, s = np.cos(obs.theta), np.sin(obs.theta)
    shift = 0.5 * (front - growth)  # the centre moves toward the side that grows more
    return MovingObstacle(obs.length + growth + front, obs.width, obs.t, obs.x + shift * c,
                          obs.y + shift * s, obs.theta, obs.existence)


def headway_world(scenario: Scenario, headway_s: float) -> Scenario:
    """``scenario`` with its moving cars grown for ``headway_s`` (:func:`grown_for_headway`) at its start
    time (t = 0), each capped at the ego's start footprint: the world the closed loop's first plan is
    made in."""
    ego = scenario.ego
    foot = (scenario.start.x, scenario.start.y, scenario.start.theta, ego.length, ego.width)
    return scenario.with_moving_obstacles(
        [grown_for_headway(o, 0.0, headway_s, ego=foot) for o in scenario.moving_obstacles])


def time_headways(truth: Scenario, driven: Trajectory) -> np.ndarray:
    """(K,) the time gap (s) to the car the ego follows at each pose of ``driven`` (centre poses, K >= 2),
    NaN where it follows none: the gap along the ego's heading from its front to the rear of the
    nearest true car ahead in its lane (heading within FOLLOW_HEADING_RAD, centre laterally within
    half the two widths, the gap at most FOLLOW_RANGE_M m), divided by the ego's speed (from the
    driven positions; only at FOLLOW_MIN_SPEED m/s or more)."""
    x, y, th, tt = driven.x, driven.y, driven.theta, driven.t
    ds = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(ds)])
    v = np.gradient(s, tt)
    ego = truth.ego
    best = np.full(tt.size, np.inf)
    for obs in truth.moving_obstacles:
        p = obs.pose_at(tt)
        du, dv = p[:, 0] - x, p[:, 1] - y
        along = np.cos(th) * du + np.sin(th) * dv
        across = -np.sin(th) * du + np.cos(th) * dv
        dth = np.abs(np.remainder(p[:, 2] - th + math.pi, 2.0 * math.pi) - math.pi)
        gap = along - 0.5 * ego.length - 0.5 * obs.length * np.cos(dth)
        same_lane = (dth <= FOLLOW_HEADING_RAD) & (np.abs(across) <= 0.5 * (ego.width + obs.width))
        ahead = same_lane & (along > 0.0) & (gap <= FOLLOW_RANGE_M) & obs.exists_at(tt)
        best = np.where(ahead & (gap < best), gap, best)
    out = np.full(tt.size, np.nan)
    ok = np.isfinite(best) & (v >= FOLLOW_MIN_SPEED)
    out[ok] = np.maximum(best[ok], 0.0) / v[ok]
    return out


def prediction_shift(old: Sequence[MovingObstacle], new: Sequence[MovingObstacle], plan: Trajectory,
                     t: float, horizon: float, radius: float, reach: Sequence[float] | None = None) -> float:
    """Largest distance (m) between the positions two predictions give over [t, t + horizon] s, counted
    only at times when the ``new`` one puts the car within ``radius`` m of the ego's ``plan`` at the
    same time: a car predicted far from where the ego will be cannot change its plan (and the
    planner's field refinement fails on a prediction that never comes near the route: see the report
    on ``ScenarioField.retarget``); inf when the obstacle lists differ in length. A change of a car's
    length counts half (its centre moves by half of it when it grows at one end). ``reach`` (m per
    obstacle, default 0): added to ``radius`` for that car (a car grown for a headway, whose centre
    lies its growth / 2 behind the car's own)."""
    if len(old) != len(new):
        return math.inf
    t_end = min(t + horizon, float(plan.t[-1]))
    times = t + np.arange(0.0, max(t_end - t, 0.0) + PREDICTION_DT / 2, PREDICTION_DT)
    ego = plan.at(times)
    reach = [0.0] * len(new) if reach is None else list(reach)
    worst = 0.0
    for a, b, extra in zip(old, new, reach, strict=True):
        if a is b:
            continue
        pa, pb = a.pose_at(times), b.pose_at(times)
        near = np.hypot(pb[:, 0] - ego[:, 0], pb[:, 1] - ego[:, 1]) <= radius + extra
        if np.any(near):
            d = np.hypot(pa[near, 0] - pb[near, 0], pa[near, 1] - pb[near, 1])
            worst = max(worst, float(np.max(d)) + 0.5 * abs(a.length - b.length))
    return worst


# ============================================================================ the closed loop
@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs (units in brackets).

    rate_hz [1/s]: replanning rate. latency: drive on with the old plan while the planner thinks
    (for its measured wall time), else simulated time (the world waits). prediction: a rule of
    :func:`predict_obstacle`. prediction_tolerance [m]: hand the planner a new prediction only when it
    moved more than this. prediction_horizon [s]. final_s [s]: no replan once the current plan ends
    within this time (it is then followed to the goal). goal_tolerance [m], heading_tolerance [rad]:
    the car has reached the goal when its centre is in the goal box grown by this much with the
    heading within the goal's tolerance plus this. extra_time [s]: the drive ends this long after the
    first plan's end if the goal is not reached. emergency_decel [m/s^2]: braking along the path
    when no plan is safe (the brake command, held until a replan is driven again; the car steers
    along the path); None (default): the simulated car's physical limit
    (:func:`compare.vehicle.braking_limit`: 1 g for the CommonRoad BMW 320i and the bicycle),
    delivered through its brake lag (``VehicleParams.accel_time_constant``). check_dt [s]: sampling of
    the driven trajectory for the exact check.
    restart_after: after this many replans in a row that are not "solved", plan cold from the car's
    state (see :class:`Replanner`; 0: never).
    headway_s [s]: the time gap kept behind the cars: every prediction the planner gets is grown
    backward by it (:func:`grown_for_headway`, with STANDSTILL_M and capped where the ego already is
    closer); 0: off (the cars at their own size). Only the planner's prediction is grown: a plan is
    verified against the grown cars it was given, while the fallbacks of a replan that is not solved
    (kept / unsolved / brake) are checked against the predicted cars at their own size (a gap shorter
    than the headway is no reason for the 1 g stop), and the simulator's crash check and every
    reported collision and clearance are against the true cars.
    speed_up_accel [m/s^2]: with the headway on, a car off its schedule may speed up at this instead of
    what it is observed to do: its prediction also reaches forward by :func:`speed_up_margin` over one
    headway (0: off).
    """

    rate_hz: float = 10.0
    latency: bool = False
    prediction: str = "route-ca"
    prediction_tolerance: float = 0.25
    relevance_radius: float = 15.0
    prediction_horizon: float = 40.0
    final_s: float = 1.5
    goal_tolerance: float = 1.0
    heading_tolerance: float = 0.3
    extra_time: float = 30.0
    emergency_decel: float | None = None
    check_dt: float = 0.05
    restart_after: int = 3
    headway_s: float = DEFAULT_HEADWAY_S
    speed_up_accel: float = SPEED_UP_ACCEL

    def __post_init__(self) -> None:
        if isinstance(self.restart_after, bool) or not isinstance(self.restart_after, int) \
                or self.restart_after < 0:
            raise ValueError(f"restart_after must be an integer >= 0, got {self.restart_after!r}")
        if not (math.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 100.0):
            raise ValueError(f"rate_hz must be in (0, 100] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.headway_s) and 0.0 <= self.headway_s <= MAX_HEADWAY_S):
            raise ValueError(f"headway_s must be between 0 and {MAX_HEADWAY_S:g} s, got {self.headway_s}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        for name in ("prediction_tolerance", "final_s", "goal_tolerance", "heading_tolerance", "extra_time",
                     "speed_up_accel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("prediction_horizon", "relevance_radius", "emergency_decel", "check_dt"):
            value = getattr(self, name)
            if name == "emergency_decel" and value is None:
                continue
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value}")


def at_goal(scenario: Scenario, pose: tuple[float, float, float], s: LoopSettings) -> bool:
    """Is the centre ``pose`` (x, y, theta) in the goal box grown by the tolerances?"""
    g, region = scenario.goal, scenario.goal_region
    c, sn = math.cos(g.theta), math.sin(g.theta)
    dx, dy = pose[0] - g.x, pose[1] - g.y
    along, across = c * dx + sn * dy, -sn * dx + c * dy
    heading = abs(math.remainder(pose[2] - g.theta, 2.0 * math.pi))
    return (abs(along) <= region.half_length + s.goal_tolerance
            and abs(across) <= region.half_width + s.goal_tolerance
            and heading <= region.heading_tolerance + s.heading_tolerance)


def remainder_from(plan: Trajectory, t: float) -> Trajectory | None:
    """The part of ``plan`` after time ``t`` (s), from its pose at t; None when less than 2 poses."""
    rest = plan.poses[plan.t > t + 1e-6]
    if rest.shape[0] < 1:
        return None
    return Trajectory.from_poses(np.concatenate([plan.at(np.array([t])), rest], axis=0))


def stopping_profile(v0: float, u0: float, decel: float, lag: float, dt: float = 0.01
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(tau s, distance m) of a full stop: from speed ``v0`` (m/s) with the brake command ``-decel``
    (m/s^2) from now on, delivered through the car's first-order lag of time constant ``lag`` (s) from
    the acceleration ``u0`` (m/s^2) it delivers now (the actuator of :mod:`compare.vehicle`), stepped
    at ``dt`` until it stands. Road load, which helps, is left out."""
    v, u, d, k = max(float(v0), 0.0), float(u0), 0.0, 0
    gain = 1.0 - math.exp(-dt / lag) if lag > 0 else 1.0
    taus, dists = [0.0], [0.0]
    while v > 0.0 and k < 100_000:
        u += (-decel - u) * gain
        v_new = max(v + u * dt, 0.0)
        d += 0.5 * (v + v_new) * dt
        v, k = v_new, k + 1
        taus.append(k * dt)
        dists.append(d)
    return np.asarray(taus), np.asarray(dists)


def braking_plan(plan: Trajectory, s_from: float, v0: float, t0: float, decel: float,
                 lag: float = 0.0, u0: float = 0.0) -> Trajectory:
    """Stop along ``plan``'s path: from arc length ``s_from`` (m) at speed ``v0`` (m/s) and time ``t0``
    (s) with a full brake command of ``decel`` (m/s^2) through the lag :func:`stopping_profile`
    models (``lag`` s, delivering ``u0`` m/s^2 now), then standing 5 s; poses every 0.05 s."""
    s_nodes = plan.arclength
    tau_f, dist_f = stopping_profile(v0, u0, decel, lag)
    t_stop = float(tau_f[-1])
    tau = np.unique(np.append(np.arange(0.0, t_stop, 0.05), t_stop))
    tau = np.append(tau, t_stop + 5.0)
    s = np.minimum(s_from + np.interp(tau, tau_f, dist_f), s_nodes[-1])
    theta = np.interp(s, s_nodes, np.unwrap(plan.theta))
    return Trajectory(np.interp(s, s_nodes, plan.x), np.interp(s, s_nodes, plan.y), theta, t0 + tau)


@dataclass
class LoopResult:
    """A drive: the log at the sim rate, the replans (one dict each), whether the goal was reached and
    the driving time (s; to the goal, the crash or the end)."""

    log: DriveLog
    replans: list[dict[str, Any]]
    reached_goal: bool
    driving_time: float
    plans: list[tuple[float, Trajectory]]  # (time it was switched to, plan)
    crashed: bool = False  # the drive ended at a collision with the true world


def shifted_obstacle(obs: MovingObstacle, dt: float) -> MovingObstacle:
    """``obs`` on a clock that runs ``dt`` s ahead (its times + dt)."""
    ex = (obs.existence[0] + dt, obs.existence[1] + dt)
    return MovingObstacle(obs.length, obs.width, obs.t + dt, obs.x, obs.y, obs.theta, ex)


def rebased_scenario(scenario: Scenario, pose: tuple[float, float, float], v: float, t: float,
                     obstacles: Sequence[MovingObstacle]) -> Scenario:
    """``scenario`` started at ``pose`` (x, y, theta) with speed ``v`` (m/s) at time ``t`` (s), on a clock
    that starts there: ``obstacles`` (scenario clock) and the goal time window moved by -t. ValueError
    when the goal window has passed."""
    from dnfomp_nlp.scenario import StartGoalPose

    region = scenario.goal_region
    if region.time is not None:
        lo, hi = region.time[0] - t, region.time[1] - t
        if hi <= 0.0:
            raise ValueError(f"the goal time window {list(region.time)} s has passed at {t:.1f} s")
        region = dataclasses.replace(region, time=(max(lo, 0.0), hi))
    return dataclasses.replace(scenario, start=StartGoalPose(pose[0], pose[1], pose[2], max(v, 0.0)),
                               goal_region=region,
                               moving_obstacles=tuple(shifted_obstacle(o, -t) for o in obstacles))


class Replanner:
    """The loop's side of a ``dnfomp_nlp.Planner``: replans on the scenario clock, the prediction last
    handed to the planner, and cold restarts.

    Warm replans start from the planner's last result, also a rejected one; after ``restart_after``
    replans in a row that are not "solved" (0: never), the next one is a cold plan: a new Planner on
    the scenario started at the car's state and time (:func:`rebased_scenario`), whose clock runs
    ``offset`` s behind the scenario's. ``make_planner(scenario)`` builds one (same method, seed,
    poses and options).
    """

    def __init__(self, planner, scenario: Scenario, make_planner, restart_after: int) -> None:
        self.planner, self.scenario, self.make_planner = planner, scenario, make_planner
        self.restart_after = int(restart_after)
        self.offset = 0.0
        self.failures = 0
        self.obstacles = tuple(planner.scenario.moving_obstacles)  # the planner's world, scenario clock
        self.own_size = tuple(scenario.moving_obstacles)  # the cars at their own size (announced)

    def world(self) -> Scenario:
        """The scenario as the planner now sees it (its last prediction), on the scenario clock."""
        return self.scenario.with_moving_obstacles(self.obstacles)

    def own_size_world(self) -> Scenario:
        """:meth:`world` with the cars at their own size (before any headway growth)."""
        return self.scenario.with_moving_obstacles(self.own_size)

    def replan(self, t: float, start: tuple[float, float, float, float], preds, update: bool,
               own_size=None):
        """One replan at ``t``; returns (PlanResult with its trajectory on the scenario clock, cold).
        ``preds``: the prediction for the planner; ``own_size``: the same cars at their own size
        (default ``preds``), kept for :meth:`own_size_world` when the prediction is updated."""
        if update:
            self.obstacles = tuple(preds)
            self.own_size = tuple(preds if own_size is None else own_size)
        cold = self.restart_after > 0 and self.failures >= self.restart_after
        if cold:
            self.failures = 0
            scenario = rebased_scenario(self.scenario, start[:3], start[3], t, self.obstacles)
            planner = self.make_planner(scenario)
            res = planner.plan()  # a cold plan that raises leaves the warm planner in place
            self.planner, self.offset = planner, t
        else:
            moved = [shifted_obstacle(o, -self.offset) for o in preds] if update else None
            res = self.planner.replan(start=start, t0=t - self.offset, moving_obstacles=moved)
        self.failures = 0 if res.status == "solved" else self.failures + 1
        if self.offset:
            tr = res.trajectory
            res = dataclasses.replace(res, trajectory=Trajectory(tr.x, tr.y, tr.theta, tr.t + self.offset))
        return res, cold

    def failed(self) -> None:
        """A replan raised: it counts as not solved."""
        self.failures += 1


def _replan_once(rp: Replanner, car, t: float, truths: Sequence[CarTruth], current: Trajectory,
                 driver: PlanFollower, s: LoopSettings) -> tuple[dict[str, Any], Trajectory | None]:
    """One replan at time ``t`` from the car's state; (its record, the plan to drive or None = keep).
    The planner gets the predictions grown by ``s.headway_s`` behind each car and, for a car off its
    schedule, by :func:`speed_up_margin` in front (:func:`grown_for_headway`, both capped at the ego's
    footprint now; the record's ``headway_growth`` is the larger total growth, ``speed_up_margin`` the
    larger front margin asked for); a replan that is not solved falls back on a plan checked against
    the predictions at the cars' own size."""
    x, y, th = car.pose
    own = [predict_obstacle(c, t, s.prediction, s.prediction_horizon) for c in truths]
    footprint = (x, y, th, rp.scenario.ego.length, rp.scenario.ego.width)
    ahead = [speed_up_margin(c, t, s.prediction, s.headway_s, s.speed_up_accel) for c in truths]
    preds = [grown_for_headway(o, t, s.headway_s, ego=footprint, ahead_m=a)
             for o, a in zip(own, ahead, strict=True)]
    reach = [p.length - o.length for p, o in zip(preds, own, strict=True)]
    shift = prediction_shift(rp.obstacles, preds, current, t, s.prediction_horizon, s.relevance_radius, reach)
    update = shift > s.prediction_tolerance
    start = (x, y, th, max(car.v, 0.0))
    entry: dict[str, Any] = {"t": round(t, 6), "prediction_updated": bool(update),
                             "prediction_shift": shift if math.isfinite(shift) else None,
                             "headway_growth": max(reach, default=0.0),
                             "speed_up_margin": max(ahead, default=0.0)}
    cpu = time.process_time()
    res = None
    try:
        res, entry["cold"] = rp.replan(t, start, preds, update, own)
    except ValueError as err:
        entry["error"] = str(err).splitlines()[0][:200]
    if res is None and update:
        # the planner refused the new prediction (see the report: an empty focus set raises in the
        # field's refinement); replan with the prediction it has rather than not at all
        entry["prediction_updated"] = False
        try:
            res, entry["cold"] = rp.replan(t, start, preds, False)
        except ValueError as err:
            entry["error"] += f"; without the update: {str(err).splitlines()[0][:200]}"
    if res is None:
        rp.failed()
        entry.update(status="error", wall_s=None, cpu_s=time.process_time() - cpu, iterations=0,
                     decision="kept")
        return entry, None
    entry.update(status=res.status, wall_s=float(res.timings["total"]), cpu_s=time.process_time() - cpu,
                 iterations=int(res.iterations))
    if res.status == "solved":
        entry["decision"] = "new"
        return entry, res.trajectory
    # not solved: the first of these that is collision-free against the prediction (the cars at their
    # own size: the headway is the planner's aim, not a reason to brake at 1 g), else the one whose
    # first predicted collision comes latest
    world = rp.own_size_world()
    options = [("kept", None, remainder_from(current, t)), ("new_unsolved", res.trajectory, res.trajectory),
               ("brake", emergency_stop(current, driver.along(x, y), car, t, s), None)]
    best, best_hit = None, -math.inf
    for name, plan, checked in options:
        traj = checked if checked is not None else plan
        if traj is None:
            continue
        hit = first_hit(world, traj)
        if hit > best_hit:
            best, best_hit = (name, plan), hit
        if math.isinf(hit):
            break
    entry["decision"], plan = best
    entry["predicted_hit"] = None if math.isinf(best_hit) else best_hit
    return entry, plan


def emergency_decel(car, s: LoopSettings) -> float:
    """The emergency brake command, m/s^2: ``s.emergency_decel``, by default the car's own limit."""
    return braking_limit(car) if s.emergency_decel is None else float(s.emergency_decel)


def emergency_stop(current: Trajectory, s_from: float, car, t: float, s: LoopSettings) -> Trajectory:
    """Where the car goes when it brakes now as hard as :func:`emergency_decel` says, along
    ``current``'s path from arc length ``s_from`` (m) at time ``t`` (s), through its own brake lag."""
    return braking_plan(current, s_from, car.v, t, emergency_decel(car, s), car.vehicle.accel_time_constant,
                        float(car.act.u))


def first_hit(world: Scenario, traj: Trajectory) -> float:
    """Time (s) of ``traj``'s first collision with ``world`` (exact geometry); inf when none."""
    from dnfomp_nlp.geometry import check_trajectory

    report = check_trajectory(world, traj)
    return math.inf if report.first_collision is None else float(report.first_collision["t"])


def closed_loop(scenario: Scenario, first: Trajectory, truths: Sequence[CarTruth], car,
                settings: LoopSettings, planner: Replanner | None = None,
                follower: FollowerConfig = DEFAULT_FOLLOWER, vehicle: VehicleParams = DEFAULT_VEHICLE
                ) -> LoopResult:
    """Drive ``car`` from ``first``'s start toward ``scenario``'s goal. With a ``planner`` (a
    :class:`Replanner` whose planner's last plan is ``first``) replan at ``settings.rate_hz`` from the
    car's state with the prediction of ``truths`` (:func:`predict_obstacle`); else follow ``first``.
    While the plan driven is an emergency stop (a replan's decision "brake"), the car brakes with
    :func:`emergency_decel` and steers along the stop's path until a replan is driven again.

    The drive ends at the goal (:func:`at_goal`), at a crash (the exact footprint against the true
    world, checked on every state at each tick of the replanning clock) or ``extra_time`` s after
    ``first`` ends.
    """
    from dnfomp_nlp.geometry import collision_mask

    truth = true_scenario(scenario, truths)
    dt = follower.dt
    every = max(1, int(round(1.0 / (settings.rate_hz * dt))))
    driver = PlanFollower(first, vehicle, follower, rear_offset(car))
    car.reset(float(first.x[0]), float(first.y[0]), float(first.theta[0]), driver.start_speed())
    current, plans = first, [(float(first.t[0]), first)]
    log, replans = DriveLog(), []
    t_cap = float(first.t[-1]) + settings.extra_time
    # step index of the next replan; (step, plan, emergency) waiting to switch
    next_replan, pending = 0, None
    # an emergency stop is driven as a brake command (steering along its path), not tracked by place:
    # the position loop would creep on to where the stop profile ends after the car has stopped sooner
    emergency = False
    reached, crashed, k, checked = False, False, 0, 0
    while True:
        t = float(first.t[0]) + k * dt
        log.record(t, car)
        if at_goal(scenario, car.pose, settings):
            reached = True
        if k % every == 0 or reached:
            recent = [getattr(log, key)[checked:] for key in ("x", "y", "theta", "t")]
            crashed, checked = bool(np.any(collision_mask(truth, np.stack(recent, axis=1)))), len(log.t)
        if reached or crashed or t >= t_cap - 1e-9:
            break
        if pending is not None and k >= pending[0]:
            current, driver = pending[1], PlanFollower(pending[1], vehicle, follower, rear_offset(car))
            emergency = pending[2]
            plans.append((t, current))
            pending = None
        if planner is not None and k >= next_replan and pending is None:
            last = current.poses[-1]
            if float(last[3]) - t < settings.final_s and at_goal(scenario, tuple(last[:3]), settings):
                next_replan = k + every  # the plan ends at the goal within final_s: follow it there
            else:
                entry, new = _replan_once(planner, car, t, truths, current, driver, settings)
                replans.append(entry)
                wait = 0
                if settings.latency and entry["wall_s"] is not None:
                    wait = int(math.ceil(entry["wall_s"] / dt - 1e-9))
                if new is not None:
                    brakes = entry["decision"] == "brake"
                    if wait == 0:
                        current, driver = new, PlanFollower(new, vehicle, follower, rear_offset(car))
                        emergency = brakes
                        plans.append((t, current))
                    else:
                        pending = (k + wait, new, brakes)
                next_replan = k + max(every, wait)
        delta, force = driver.command(t, car)
        if emergency:
            force = -emergency_decel(car, settings)
        car.step(delta, force, dt, first=k == 0)
        k += 1
    return LoopResult(log, replans, reached and not crashed, float(log.t[-1] - log.t[0]), plans, crashed)


# ============================================================================ records
def _quantiles(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def drive_record(truth: Scenario, result: LoopResult, settings: LoopSettings) -> dict[str, Any]:
    """The exact verdict of the driven trajectory against the true world, and the drive's summary."""
    from dnfomp_nlp.geometry import check_trajectory

    driven = result.log.trajectory(settings.check_dt)
    report = check_trajectory(truth, driven)
    gaps = time_headways(truth, driven) if driven.n >= 2 else np.full(driven.n, np.nan)
    following = np.isfinite(gaps)
    return {
        "collision_free": bool(report.collision_free),
        "first_collision": report.first_collision,
        "min_clearance_moving": float(report.min_clearance_moving),
        "min_clearance_static": float(report.min_clearance_static),
        "reached_goal": bool(result.reached_goal),
        "crashed": bool(result.crashed),
        "driving_time": float(result.driving_time),
        "max_speed": float(np.max(result.log.v)),
        "max_abs_slip": float(np.max(np.abs(result.log.slip))),
        # the time gap to a true car ahead in the lane (:func:`time_headways`) while following one
        "time_headway_min": float(np.min(gaps[following])) if np.any(following) else None,
        "time_headway_median": float(np.median(gaps[following])) if np.any(following) else None,
        "following_s": float(np.sum(following) * settings.check_dt),
        "driven": driven.to_dict(),
    }


def replan_summary(replans: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Counts and time quantiles (s) of a loop's replans."""
    statuses: dict[str, int] = {}
    decisions: dict[str, int] = {}
    for r in replans:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
        decisions[r.get("decision", "new")] = decisions.get(r.get("decision", "new"), 0) + 1
    wall = _quantiles([r.get("wall_s") for r in replans])
    cpu = _quantiles([r.get("cpu_s") for r in replans])
    return {
        "n_replans": len(replans),
        "n_solved": statuses.get("solved", 0),
        "statuses": statuses,
        "decisions": decisions,
        "prediction_updates": sum(1 for r in replans if r.get("prediction_updated")),
        "planner_errors": sum(1 for r in replans if r.get("error")),
        "cold_plans": sum(1 for r in replans if r.get("cold")),
        "replan_wall_median": wall["median"], "replan_wall_p95": wall["p95"], "replan_wall_max": wall["max"],
        "replan_cpu_median": cpu["median"], "replan_cpu_p95": cpu["p95"],
    }


def paper_replans(result) -> list[dict[str, Any]]:
    """The paper method's replans (t, status, wall_s) from its PlanResult (wall time per replan from
    the end of its trace rows; the first one includes the 700-iteration first plan)."""
    ends: dict[int, float] = {}
    for row in result.trace:
        if "replan" in row:
            ends[int(row["replan"])] = float(row["wall_s"])
    out, previous = [], 0.0
    for k, info in enumerate(result.extra.get("replans", [])):
        end = ends.get(k)
        wall = None if end is None else end - previous
        previous = end if end is not None else previous
        status = "solved" if info.get("status") == "solved" else str(info.get("status"))
        out.append({"t": float(info["t"]), "status": status, "wall_s": wall, "decision": "new"})
    return out


# ============================================================================ one case
@dataclass(frozen=True)
class RunSettings:
    """Everything a case runs with (see the CLI). car_steering_rate: plan for the simulated car's
    steering-rate limit (the ego's ``max_steering_rate``, unless the scenario sets one): a plan that
    swerves faster than the car can steer is not a plan for that car."""

    method: str = "ipopt"
    field_model: str = "scenario"
    n_poses: int = DEFAULT_N_POSES
    vehicle: str = "st"
    variants: tuple[str, ...] = VARIANTS
    planner_options: tuple[tuple[str, Any], ...] = ()
    paper_options: tuple[tuple[str, Any], ...] = ()
    loop: LoopSettings = LoopSettings()
    car_steering_rate: bool = True


def _new_car(s: RunSettings, announced: Scenario):
    """The simulated car for ``announced``'s ego: its wheelbase, its rear axle (``ego.rear_axle`` behind
    the footprint's centre; 0, the paper's model, puts the centre at mid-wheelbase) and, for the
    single-track model, its CommonRoad vehicle type (default 2, BMW 320i)."""
    ego = announced.ego
    vt = ego.vehicle_type if ego.vehicle_type in (1, 2, 3) else 2
    rear = ego.rear_axle if ego.rear_axle > 0 else 0.5 * ego.wheelbase
    vehicle = VehicleParams(wheelbase=ego.wheelbase, rear_axle_to_centre=rear)
    return make_car(s.vehicle, vehicle, vt), vehicle


def planned_scenario(announced: Scenario, s: RunSettings) -> Scenario:
    """The scenario the planners get: ``announced`` with the car's steering-rate limit (rad/s) as the
    ego's when ``s.car_steering_rate`` and the scenario sets none."""
    if not s.car_steering_rate or announced.ego.max_steering_rate is not None:
        return announced
    car, _ = _new_car(s, announced)
    ego = dataclasses.replace(announced.ego, max_steering_rate=float(car.act.max_steer_rate))
    return dataclasses.replace(announced, ego=ego)


def _say(text: str) -> None:
    print(text, flush=True)


def run_case(announced: Scenario, seed: int, kind: str, s: RunSettings, label: str | None = None,
             log=_say) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One (scenario, seed, deviation): the first plan, the deviation, every variant.

    Returns (the case: deviation, true cars, first plan; the variants' records).
    """
    import dnfomp_nlp
    from dnfomp_nlp.planner import Planner

    label = label or announced.name
    announced = planned_scenario(announced, s)
    options = {"field_model": s.field_model, **dict(s.planner_options)}
    planner = Planner(announced, method=s.method, seed=seed, n_poses=s.n_poses, **options)
    first = planner.plan()
    dev = make_deviation(kind, announced, first.trajectory, seed)
    t_end = float(first.trajectory.t[-1]) + s.loop.extra_time + 5.0
    for obs in announced.moving_obstacles:
        t_end = max(t_end, float(obs.t[-1]) + dev.delay)
    truths = make_truth(announced, dev, t_end)
    truth = true_scenario(announced, truths)
    case = {"scenario": label, "seed": seed, "deviation": dataclasses.asdict(dev),
            "ego_max_steering_rate": announced.ego.max_steering_rate,
            "first_plan": {"status": first.status, "total_s": float(first.timings["total"]),
                           "trajectory": first.trajectory.to_dict()},
            "true_obstacles": [c.obstacle.to_dict() for c in truths if c.deviates]}
    base = {"scenario": label, "seed": seed, "deviation": kind, "vehicle": s.vehicle,
            "method": s.method, "field_model": s.field_model, "prediction": s.loop.prediction,
            "latency": s.loop.latency, "rate_hz": s.loop.rate_hz, "headway_s": s.loop.headway_s,
            "speed_up_accel": s.loop.speed_up_accel}
    out = []
    for variant in s.variants:
        t0 = time.perf_counter()
        rec = {**base, "variant": variant}
        if variant == "closed_loop":
            car, vehicle = _new_car(s, announced)

            def make_planner(scenario, seed=seed, options=options):
                return Planner(scenario, method=s.method, seed=seed, n_poses=s.n_poses, **options)

            loop_planner, loop_first = planner, first
            if s.loop.headway_s > 0:
                # the loop's own first plan, cold on the announced cars grown for the headway: a warm
                # replan at t = 0 that has to open the gap and meet a deviation at once fails more often
                # (downtown, late: 5 of 5 at t = 0, each then an emergency stop)
                gapped = Planner(headway_world(announced, s.loop.headway_s), method=s.method, seed=seed,
                                 n_poses=s.n_poses, **options)
                gapped_first = gapped.plan()
                rec["headway_first_plan"] = gapped_first.status
                if gapped_first.status == "solved":
                    loop_planner, loop_first = gapped, gapped_first
            rp = Replanner(loop_planner, announced, make_planner, s.loop.restart_after)
            result = closed_loop(announced, loop_first.trajectory, truths, car, s.loop, rp, vehicle=vehicle)
            rec.update(replan_summary(result.replans), replans=result.replans)
        elif variant == "open_loop":
            car, vehicle = _new_car(s, announced)
            result = closed_loop(announced, first.trajectory, truths, car, s.loop, vehicle=vehicle)
            rec.update(replan_summary([]))
        else:
            paper = dnfomp_nlp.plan(truth, "replan", seed=seed, n_poses=s.n_poses, **dict(s.paper_options))
            car, vehicle = _new_car(s, announced)
            result = closed_loop(announced, paper.trajectory, truths, car, s.loop, vehicle=vehicle)
            reps = paper_replans(paper)
            rec.update(replan_summary(reps), replans=reps, plan_status=paper.status,
                       plan_collision_free=bool(paper.collision_free),
                       plan_total_s=float(paper.timings["total"]))
        rec.update(drive_record(truth, result, s.loop))
        rec["wall_s"] = time.perf_counter() - t0
        out.append(rec)
        log(f"{label} seed {seed} {kind:5s} {variant:12s}: "
            f"{'collision-free' if rec['collision_free'] else 'COLLIDES'}, clearance "
            f"{rec['min_clearance_moving']:.2f} m, goal {'reached' if rec['reached_goal'] else 'MISSED'} in "
            f"{rec['driving_time']:.1f} s, replans {rec['n_solved']}/{rec['n_replans']} solved, median "
            f"{_ms(rec['replan_wall_median'])} ms ({rec['wall_s']:.0f} s)")
    return case, out


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{1e3 * value:.0f}"


# ============================================================================ table
def table(records_: Sequence[dict[str, Any]]) -> str:
    """Markdown table: one row per (scenario, deviation, variant), seeds aggregated."""
    head = ("| scenario | deviation | variant | collision-free | min clearance to car m, median [min] | "
            "reached goal | driving time s | replans solved | replan wall ms median / p95 | "
            "replan CPU ms median / p95 | not driven: kept / unsolved / brake | cold plans | "
            "time headway s, min [median] (following s) |")
    rows = [head, "|" + "---|" * 13]
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records_:
        groups.setdefault((r["scenario"], r["deviation"], r["variant"]), []).append(r)
    for (scen, dev, variant), rs in groups.items():
        n = len(rs)
        clear = [r["min_clearance_moving"] for r in rs]
        times = [r["driving_time"] for r in rs if r["reached_goal"]]
        walls = [x.get("wall_s") for r in rs for x in r.get("replans", [])]
        cpus = [x.get("cpu_s") for r in rs for x in r.get("replans", [])]
        solved, total = sum(r["n_solved"] for r in rs), sum(r["n_replans"] for r in rs)
        w, c = _quantiles(walls), _quantiles(cpus)
        dec = {k: sum(r.get("decisions", {}).get(k, 0) for r in rs)
               for k in ("kept", "new_unsolved", "brake")}
        fallbacks = (f"{dec['kept']} / {dec['new_unsolved']} / {dec['brake']} | "
                     f"{sum(r.get('cold_plans', 0) for r in rs)} |")
        gap_min = [r["time_headway_min"] for r in rs if r.get("time_headway_min") is not None]
        gap_med = [r["time_headway_median"] for r in rs if r.get("time_headway_median") is not None]
        follow = sum(r.get("following_s", 0.0) for r in rs)
        gaps = (f" {min(gap_min):.2f} [{np.median(gap_med):.2f}] ({follow:.0f}) |" if gap_min
                else f" - ({follow:.0f}) |")
        rows.append(
            f"| {scen} | {dev} | {variant} | {sum(r['collision_free'] for r in rs)}/{n} | "
            f"{np.median(clear):.2f} [{min(clear):.2f}] | {sum(r['reached_goal'] for r in rs)}/{n} | "
            f"{(f'{np.median(times):.1f}' if times else '-')} | {solved}/{total} | "
            f"{_ms(w['median'])} / {_ms(w['p95'])} | {_ms(c['median'])} / {_ms(c['p95'])} | "
            + (fallbacks if variant == "closed_loop" else "- | - |") + gaps)
    return "\n".join(rows) + "\n"


# ============================================================================ figure
_COLOURS = {"closed_loop": "#1f77b4", "open_loop": "#ff7f0e", "paper_replan": "#2ca02c"}


def plot_case_figure(announced: Scenario, cases: Sequence[dict[str, Any]], recs: Sequence[dict[str, Any]],
                     path: Path, seed: int | None = None) -> Path:
    """Per deviation one row: the driven paths of the variants near the conflict (``seed``, or by
    default the first seed where the variants' verdicts differ) with the car's true and announced
    rectangles and the ego's at three times; the distance to the car over time (every seed, the
    shown one bold); the closed loop's replan times (every seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from compare.figures import draw_map
    from dnfomp_nlp.geometry import clearances, rectangle_corners

    kinds = list(dict.fromkeys(c["deviation"]["kind"] for c in cases))
    if not kinds:
        raise ValueError("plot_case_figure needs at least one case")
    fig, axes = plt.subplots(len(kinds), 3, figsize=(17, 5.2 * len(kinds)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.25, 1.0, 0.8]})
    for row, kind in zip(axes, kinds, strict=True):
        kind_cases = [c for c in cases if c["deviation"]["kind"] == kind]
        shown = next((c for c in kind_cases if c["seed"] == seed), None) or _telling_case(kind_cases, recs)
        truth = _case_truth(announced, shown)
        runs = {r["variant"]: r for r in recs if r["deviation"] == kind and r["seed"] == shown["seed"]}
        ax = row[0]
        draw_map(ax, announced)
        dev = shown["deviation"]
        idx = dev["obstacle"]
        t_c = _conflict_time(truth, runs, dev)
        times = np.array([t_c - 2.0, t_c, t_c + 2.0])
        shades = ["0.65", "0.35", "0.0"]
        focus = []
        ann = announced.moving_obstacles[idx] if announced.moving_obstacles else None
        real = truth.moving_obstacles[idx] if truth.moving_obstacles else None
        for variant, r in runs.items():
            tr = Trajectory.from_dict(r["driven"])
            ax.plot(tr.x, tr.y, color=_COLOURS[variant], lw=1.8, zorder=4,
                    label=f"{variant.replace('_', ' ')}: "
                          f"{'collision-free' if r['collision_free'] else 'COLLIDES'}, "
                          f"closest {r['min_clearance_moving']:.2f} m")
            poses = tr.at(times[times <= tr.t[-1]])
            for p, tone in zip(poses, shades, strict=False):
                c = rectangle_corners(p[0:1], p[1:2], p[2:3], announced.ego.length, announced.ego.width)[0]
                ax.add_patch(Polygon(c, closed=True, facecolor=_COLOURS[variant], edgecolor=tone, lw=1.2,
                                     alpha=0.55, zorder=5))
                focus.append(p[:2])
            first = r.get("first_collision")
            if first:
                ax.plot(first["x"], first["y"], "x", color="red", ms=13, mew=3, zorder=8)
        if real is not None:
            for obs, style, name in ((ann, "--", "announced"), (real, "-", "true")):
                poses = obs.pose_at(times)
                for j, (p, tone) in enumerate(zip(poses, shades, strict=True)):
                    c = rectangle_corners(p[0:1], p[1:2], p[2:3], obs.length, obs.width)[0]
                    ax.add_patch(Polygon(c, closed=True, fill=style == "-", facecolor="#d62728",
                                         edgecolor="#d62728" if style == "--" else tone, ls=style, lw=1.4,
                                         alpha=0.5 if style == "-" else 1.0, zorder=6,
                                         label=f"car, {name}" if j == 0 else None))
                    if j == 0 or np.hypot(*(p[:2] - poses[j - 1, :2])) > 2.0:  # a standing car: once
                        ax.annotate(f"{times[j]:.0f} s", p[:2], fontsize=7, color="#7f0000", zorder=9,
                                    xytext=(4, 0) if style == "-" else (4, 6), textcoords="offset points")
                    focus.append(p[:2])
        _zoom(ax, np.array(focus) if focus else None)
        ax.set_title(f"{announced.name}, '{kind}' (seed {shown['seed']}): {_deviation_text(dev)}\n"
                     f"rectangles at t = {', '.join(f'{x:.1f}' for x in times)} s (light to dark)",
                     fontsize=9)
        ax.legend(fontsize=7, loc="best")

        ax = row[1]
        for r in recs:
            if r["deviation"] != kind:
                continue
            tr = Trajectory.from_dict(r["driven"])
            truth_r = _case_truth(announced, next(c for c in kind_cases if c["seed"] == r["seed"]))
            _, moving = clearances(truth_r, tr.poses)
            bold = r["seed"] == shown["seed"]
            ax.plot(tr.t, moving, color=_COLOURS[r["variant"]], lw=1.8 if bold else 0.7,
                    alpha=1.0 if bold else 0.45,
                    label=r["variant"].replace("_", " ") if bold else None)
        ax.axhline(0.0, color="red", lw=1.0)
        ax.set_ylim(-0.5, 15.0)
        ax.set_xlabel("time, s")
        ax.set_ylabel("clearance to the moving car (exact, m); 0 = collision")
        ax.set_title(f"distance to the true car while driving ({len(kind_cases)} seeds; seed "
                     f"{shown['seed']} bold)", fontsize=9)
        if kind == "brake":
            ax.axvline(dev["brake_time"], color="0.5", ls=":", lw=1, label="the car brakes")
        ax.set_xlim(left=0.0)
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7)

        ax = row[2]
        closed = [x for r in recs if r["deviation"] == kind and r["variant"] == "closed_loop"
                  for x in r.get("replans", [])]
        walls = np.array([x["wall_s"] for x in closed if x.get("wall_s") is not None]) * 1e3
        if walls.size:
            bins = np.logspace(np.log10(max(walls.min(), 1.0)), np.log10(walls.max() * 1.05), 30)
            ok = np.array([x["wall_s"] * 1e3 for x in closed if x.get("wall_s") is not None
                           and not x.get("prediction_updated")])
            upd = np.array([x["wall_s"] * 1e3 for x in closed if x.get("wall_s") is not None
                            and x.get("prediction_updated")])
            ax.hist([ok, upd], bins=bins, stacked=True, color=["#1f77b4", "#9467bd"],
                    label=["same prediction", "new prediction"])
            ax.set_xscale("log")
            # plain millisecond labels at 1-2-5 steps: over less than a decade matplotlib's default
            # labels every minor tick in scientific notation, and they overlap
            ax.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.axvline(100.0, color="red", ls="--", lw=1.2, label="100 ms (10 Hz)")
            ax.axvline(float(np.median(walls)), color="black", lw=1.0,
                       label=f"median {np.median(walls):.0f} ms, p95 {np.percentile(walls, 95):.0f} ms")
            ax.legend(fontsize=7)
        ax.set_xlabel("closed-loop replan wall time, ms (planner's timings['total'])")
        ax.set_ylabel("replans")
        n_solved = sum(1 for x in closed if x.get("status") == "solved")
        ax.set_title(f"replan times, every seed: {n_solved}/{len(closed)} solved", fontsize=9)
    fig.suptitle(f"Closed-loop replanning on '{announced.name}' while the car deviates from its schedule "
                 f"(car model: {recs[0]['vehicle'] if recs else '?'}; simulated time)", fontsize=11)
    fig.tight_layout()
    try:
        with records.atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return Path(path)


def _telling_case(cases: Sequence[dict[str, Any]], recs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The case to draw: the first seed where the closed loop's verdict differs from another
    variant's (else where any variant collides, else the first seed)."""
    def verdicts(case):
        return {r["variant"]: r["collision_free"] for r in recs
                if r["deviation"] == case["deviation"]["kind"] and r["seed"] == case["seed"]}

    for case in cases:
        v = verdicts(case)
        if "closed_loop" in v and any(ok != v["closed_loop"] for ok in v.values()):
            return case
    return next((c for c in cases if not all(verdicts(c).values())), cases[0])


def _case_truth(announced: Scenario, case: dict[str, Any]) -> Scenario:
    idx = case["deviation"]["obstacle"]
    obstacles = list(announced.moving_obstacles)
    if case["true_obstacles"]:
        obstacles[idx] = MovingObstacle.from_dict(case["true_obstacles"][0])
    return announced.with_moving_obstacles(obstacles)


def _conflict_time(truth: Scenario, runs: dict[str, dict[str, Any]], dev: dict[str, Any]) -> float:
    """The moment to draw, s: the earliest collision of any variant, else when the closed loop (else
    any variant) passes closest to the true car."""
    from dnfomp_nlp.geometry import clearances

    hits = [r["first_collision"]["t"] for r in runs.values() if r.get("first_collision")]
    if hits:
        return float(min(hits))
    r = runs.get("closed_loop") or next(iter(runs.values()), None)
    if r is None or not truth.moving_obstacles:
        return float(dev.get("t_conflict", 0.0))
    tr = Trajectory.from_dict(r["driven"])
    _, moving = clearances(truth, tr.poses)
    return float(tr.t[int(np.argmin(moving))])


def _zoom(ax, pts: np.ndarray | None, margin: float = 18.0) -> None:
    if pts is None or pts.size == 0:
        return
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    centre, half = 0.5 * (lo + hi), 0.5 * max(hi - lo)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)


def _deviation_text(dev: dict[str, Any]) -> str:
    if dev["kind"] == "late":
        return f"the car is {dev['delay']:.0f} s late"
    if dev["kind"] == "brake":
        what = "stops" if dev["low_speed"] <= 0 else f"slows to {dev['low_speed']:.1f} m/s"
        return (f"the car brakes at {dev['decel']:.0f} m/s$^2$ at t = {dev['brake_time']:.1f} s, {what}, "
                f"holds {dev['hold']:.1f} s")
    return "the car keeps its schedule"


# ============================================================================ CLI
def build_parser() -> argparse.ArgumentParser:
    from dnfomp_nlp.planners_nlp import FIELD_MODELS, NLP_SOLVERS
    from dnfomp_nlp.planning import make_config
    from dnfomp_nlp.scenarios import SCENARIOS

    p = OneLineParser(prog=PROG, description="Closed-loop replanning while the moving car deviates from its "
                                       "announced schedule; records, a table and a figure.")
    p.add_argument("--scenario", default=None,
                   help=f"{', '.join(SCENARIOS)}, 'all' (every built-in), or a scenario .json / CommonRoad "
                        ".xml path (required unless --replot)")
    p.add_argument("--replot", type=Path, nargs="+", default=None, metavar="REPLAN_JSON",
                   help="only redraw replan.md and replan.png beside earlier runs' replan.json files and "
                        "print their records in one table")
    p.add_argument("--deviation", default=",".join(DEFAULT_DEVIATIONS),
                   help=f"comma list of {', '.join(DEVIATIONS)} (default {','.join(DEFAULT_DEVIATIONS)}: "
                        "separate runs)")
    p.add_argument("--seeds", default=None, help=f"a count or a comma list (default {DEFAULT_SEEDS}; 1 with "
                                                  "--quick)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    p.add_argument("--vehicle", choices=VEHICLE_MODELS, default="st",
                   help="the simulated car: CommonRoad single-track with tyre slip (st, default) or the "
                        "kinematic bicycle of compare.sim")
    p.add_argument("--free-steering-rate", dest="car_steering_rate", action="store_false",
                   help="plan without the simulated car's steering-rate limit (by default the planners "
                        "get it as the ego's max_steering_rate unless the scenario sets one)")
    p.add_argument("--method", choices=sorted(NLP_SOLVERS), default="ipopt", help="the replanning NLP solver")
    p.add_argument("--field-model", choices=FIELD_MODELS, default=make_config("ipopt").field_model,
                   help="the planner's collision model (default: the planner's default)")
    p.add_argument("--prediction", choices=PREDICTIONS, default="route-ca",
                   help="what the planner is told about the cars (default route-ca: observed acceleration "
                        "along the announced route; route-cv: constant speed; 'announced': never "
                        "updated)")
    p.add_argument("--prediction-tolerance", type=float, default=LoopSettings.prediction_tolerance,
                   help="a new prediction goes to the planner when it moved more than this (m)")
    p.add_argument("--rate", type=float, default=10.0, help="replanning rate, Hz (default 10)")
    p.add_argument("--restart-after", type=int, default=LoopSettings.restart_after,
                   help="plan cold from the car's state after this many replans in a row that are not "
                        "solved (0: never; default %(default)s)")
    p.add_argument("--headway", type=float, default=LoopSettings.headway_s, metavar="S",
                   help="the time gap (s) the closed loop's plans keep behind a car: the predictions are "
                        f"grown backward by S x its speed + {STANDSTILL_M:g} m (0: off; default %(default)s)")
    p.add_argument("--speed-up-accel", type=float, default=LoopSettings.speed_up_accel, metavar="A",
                   help="with a headway, a car off its schedule may speed up at A m/s^2 to its announced "
                        "speed: its prediction also reaches forward by how much farther that takes it in "
                        "one headway (0: off; default %(default)s, the planner's own comfort bound)")
    p.add_argument("--latency", action="store_true",
                   help="the car drives on with the old plan while the planner thinks (its measured wall "
                        "time) instead of simulated time")
    p.add_argument("--n-poses", type=int, default=None,
                   help=f"poses per plan (default {DEFAULT_N_POSES}; {QUICK_N_POSES} with --quick)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="METHOD.PATH=VALUE",
                   help="a planner option (e.g. ipopt.loop.replan_refine_steps=10) or one of the paper "
                        "method's (replan.replan.iterations=50); repeatable")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: 1 seed, {QUICK_N_POSES} poses, the paper's method with 400 iterations")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default results/replan/<scenario>/)")
    return p


@dataclass
class Cli:
    scenarios: list[tuple[str, Scenario]]
    deviations: list[str]
    seeds: list[int]
    settings: RunSettings
    out: Path | None


def _comma_choices(name: str, text: str, choices: Sequence[str]) -> list[str]:
    items = [x.strip() for x in str(text).split(",") if x.strip()]
    bad = [x for x in items if x not in choices]
    if not items or bad or len(set(items)) != len(items):
        raise ValueError(f"{name} must be a comma list of distinct {', '.join(choices)}; got {text!r}")
    return items


def resolve(args: argparse.Namespace) -> Cli:
    """Validated settings; ValueError / TypeError / OSError naming the bad input."""
    from compare.options import split_settings, typed_options
    from compare.run import parse_seeds
    from dnfomp_nlp.planning import make_config
    from dnfomp_nlp.scenario import load_scenario
    from dnfomp_nlp.scenarios import SCENARIOS

    deviations = _comma_choices("--deviation", args.deviation, DEVIATIONS)
    variants = tuple(_comma_choices("--variants", args.variants, VARIANTS))
    seeds = list(range(1 if args.quick else DEFAULT_SEEDS)) if args.seeds is None else parse_seeds(args.seeds)
    n_poses = args.n_poses if args.n_poses is not None else (QUICK_N_POSES if args.quick else DEFAULT_N_POSES)
    if not 3 <= n_poses <= 1000:
        raise ValueError(f"--n-poses must be between 3 and 1000, got {n_poses}")
    if not (math.isfinite(args.headway) and 0.0 <= args.headway <= MAX_HEADWAY_S):
        raise ValueError(f"--headway must be a time gap in [0, {MAX_HEADWAY_S:g}] s, got {args.headway}")
    if not (math.isfinite(args.speed_up_accel) and args.speed_up_accel >= 0.0):
        raise ValueError(f"--speed-up-accel must be an acceleration >= 0 m/s^2, got {args.speed_up_accel}")
    loop = LoopSettings(rate_hz=args.rate, latency=args.latency, prediction=args.prediction,
                        prediction_tolerance=args.prediction_tolerance, restart_after=args.restart_after,
                        headway_s=args.headway, speed_up_accel=args.speed_up_accel)
    if args.vehicle == "st":
        from compare.vehicle import commonroad_parameters

        try:
            commonroad_parameters(2)
        except ImportError as err:
            raise ValueError(f"--vehicle st: {err}") from None
    texts = split_settings(args.settings, [args.method, "replan"])
    planner_options = typed_options(args.method, {"field_model": args.field_model, **texts[args.method]},
                                    make_config)
    planner_options.pop("field_model")
    paper_texts = dict(texts["replan"])
    paper_options = typed_options("replan", paper_texts, make_config)
    if args.quick:
        paper_options = {**QUICK_PAPER_OPTIONS, **paper_options}
        make_config("replan", paper_options)
    if args.scenario == "all":
        scenarios = [(name, SCENARIOS[name]()) for name in SCENARIOS]
    else:
        try:
            scenario = load_scenario(args.scenario)
        except (ValueError, TypeError, KeyError) as err:
            raise ValueError(f"--scenario {args.scenario}: {str(err).splitlines()[0]}") from None
        label = args.scenario if args.scenario in SCENARIOS else Path(args.scenario).stem
        scenarios = [(label, scenario)]
    for label, scenario in scenarios:
        if not scenario.moving_obstacles and any(d != "none" for d in deviations):
            raise ValueError(f"--scenario {label}: it has no moving obstacle to deviate")
    settings = RunSettings(method=args.method, field_model=args.field_model, n_poses=n_poses,
                           vehicle=args.vehicle, variants=variants,
                           planner_options=tuple(planner_options.items()),
                           paper_options=tuple(paper_options.items()), loop=loop,
                           car_steering_rate=args.car_steering_rate)
    out = args.out
    for label, _ in scenarios:
        records.check_writable(_folder(out, label, len(scenarios)))
    return Cli(scenarios, deviations, seeds, settings, out)


def _folder(out: Path | None, label: str, n: int) -> Path:
    if out is None:
        return Path("results") / "replan" / label
    return out / label if n > 1 else out


def _settings_dict(s: RunSettings) -> dict[str, Any]:
    d = dataclasses.asdict(s)
    d["planner_options"] = dict(s.planner_options)
    d["paper_options"] = dict(s.paper_options)
    return records.jsonable(d)


def run_scenario(label: str, scenario: Scenario, cli: Cli, log=_say) -> dict[str, Any]:
    """Every (seed, deviation) of one scenario; writes the journal, JSON, table and figure."""
    folder = _folder(cli.out, label, len(cli.scenarios))
    folder.mkdir(parents=True, exist_ok=True)
    journal = folder / "runs.jsonl"
    journal.write_text("")
    cases, recs = [], []
    for kind in cli.deviations:
        for seed in cli.seeds:
            case, out = run_case(scenario, seed, kind, cli.settings, label, log=log)
            cases.append(case)
            recs += out
            with open(journal, "a") as fh:
                for r in out:
                    fh.write(json.dumps(records.jsonable(r), allow_nan=False) + "\n")
    doc = {"scenario": scenario.to_dict(), "label": label, "settings": _settings_dict(cli.settings),
           "seeds": cli.seeds, "deviations": cli.deviations, "cases": cases, "records": recs,
           "experiment": {"command": " ".join([PROG, *sys.argv[1:]]), "git": records.git_revision(),
                          "versions": records.package_versions(), "python": sys.version.split()[0]}}
    records.write_json(folder / "replan.json", doc)
    records.write_text(folder / "replan.md", f"# {PROG}: {label}\n\n" + table(recs))
    plot_case_figure(scenario, cases, recs, folder / "replan.png")
    return doc


def replot(path: Path) -> tuple[Path, Path, list[dict[str, Any]]]:
    """Redraw the table and the figure of an earlier run from its ``replan.json``; (table, figure,
    records). ValueError when the file is not one."""
    try:
        doc = json.loads(Path(path).read_text())
        scenario = Scenario.from_dict(doc["scenario"])
        cases, recs, label = doc["cases"], doc["records"], doc["label"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(f"--replot {path}: not a compare.replan record ({reason})") from None
    folder = Path(path).parent
    md = records.write_text(folder / "replan.md", f"# {PROG}: {label}\n\n" + table(recs))
    png = plot_case_figure(scenario, cases, recs, folder / "replan.png")
    return md, png, recs


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.replot is not None:
        every = []
        for path in args.replot:
            try:
                md, png, recs = replot(path)
            except ValueError as err:
                parser.error(str(err).splitlines()[0])
            print(f"{md}, {png}")
            every += recs
        print(table(every))
        return 0
    if args.scenario is None:
        parser.error("--scenario is required (or --replot REPLAN_JSON)")
    try:
        cli = resolve(args)
    except (ValueError, TypeError, OSError) as err:
        parser.error(str(err).splitlines()[0])
    import field

    field.set_torch_threads(1)
    every: list[dict[str, Any]] = []
    for label, scenario in cli.scenarios:
        doc = run_scenario(label, scenario, cli)
        every += doc["records"]
        folder = _folder(cli.out, label, len(cli.scenarios))
        print(f"{label}: {folder / 'replan.json'}, {folder / 'replan.md'}, {folder / 'replan.png'}")
    text = table(every)
    if len(cli.scenarios) > 1:
        parent = cli.out if cli.out is not None else Path("results") / "replan"
        records.write_text(parent / "replan.md", f"# {PROG}\n\n" + text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
