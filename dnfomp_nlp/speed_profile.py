"""A speed profile along a fixed path that avoids the moving obstacles (path-velocity decomposition).

The path (the poses of a Trajectory) stays as it is; only the times change. The search runs in the
path's station-time plane: a dynamic programme over a time-expanded lattice of (arc length s, speed v)
states, with a constant acceleration on each time step of length ``dt``, chosen from ``2q + 1`` levels
in ``[-accel, accel]``. On the lattice speed is ``j dv`` (``dv = v_max / J``, so the desired speed is
on it) and arc length is ``s_off + m delta`` (``delta = dv dt / 2``): one step with level ``u`` moves
``(j, m)`` to ``(j + u, m + 2 j + u)``, so states never need rounding and the speed and acceleration
bounds hold exactly. The last step leaves the lattice: from any state the path's end is reached
within one step at any constant acceleration that keeps the speed in ``[0, v_max]``, which makes the
arrival time continuous (a goal time window of zero width can be met) and lets the arrival speed
meet the goal's speed window.

Cost (s): arrival time (with a goal time window: the distance from the target time
``lo + 0.25 min(hi - lo, 8)``, as ``planning.retimed`` aims) + ``comfort`` x (a / accel)^2 x dt per
step + ``collision_cost`` per second in collision + ``window_cost`` per second (or m/s) outside the
goal's time (or speed) window. Collisions are a cost, not a constraint, so that where no
collision-free profile exists along this path the programme still returns the one with the least
time in collision, and says so (``info["collision_free"]`` False): the NLP can still move the path.

Collision model. The returned trajectory interpolates linearly between its poses (as the NLP's, and
as ``geometry.check_trajectory`` samples it), so while the profile is between stations s_i and
s_{i+1} the car drawn by the trajectory is somewhere on that segment (a stop inside a segment becomes
a slow creep across it). A step is therefore free only when every segment it touches is free
during the whole step: the occupancy is the exact ``geometry.collision_mask`` of the ego footprint
grown by ``margin`` on every side against each moving obstacle, sampled every ``sample_ds`` m along
the path and every ``sample_dt`` s (the sampling of ``check_trajectory``), and reduced to (step,
segment) cells. This is conservative by up to one segment length and one step; the returned
trajectory is then checked with the exact collision test (true footprint, moving obstacles and the
static map) on ``check_trajectory``'s sampling.

Units: m, s, rad, m/s, m/s^2.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from dnfomp_nlp.geometry import collision_mask, first_collision
from dnfomp_nlp.initial_path import time_profile
from dnfomp_nlp.scenario import Scenario
from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import interp_poses


@dataclass(frozen=True)
class SpeedProfileConfig:
    """Settings of :func:`avoiding_profile`.

    accel: bound on |dv/dt| (m/s^2; the NLP's default ``accel_limit``). margin: the ego footprint is
    grown by this much on every side against the moving obstacles (m; the NLP's safety margin).
    levels: acceleration levels per side (q: the step's acceleration is one of u accel / q,
    u = -q..q). dt: the lattice's time step (s), None: chosen from ``state_budget`` (finer on short
    paths, within [0.1, 0.5] s). state_budget: lattice states (arc length x speed) to aim for when
    dt is None. max_delay: the search gives up looking for a collision-free arrival this many seconds
    after the later of the desired-speed arrival and the goal window's end (s). comfort: cost
    weight of (a / accel)^2 per second (s/s). collision_cost: cost per second in collision (s/s;
    large enough that one step in collision outweighs any delay and margin cost: the least time in
    collision comes first); margin_cost: per second closer than the margin (s/s: a strong
    preference, traded against delay). window_cost: cost per second outside the goal time window
    and per m/s outside the goal speed window. sample_ds (m), sample_dt (s): the occupancy's
    sampling along the path and in time.
    """

    accel: float = 3.0
    margin: float = 0.3
    levels: int = 1
    dt: float | None = None
    state_budget: int = 12_000
    max_delay: float = 30.0
    comfort: float = 0.1
    collision_cost: float = 1e6
    margin_cost: float = 100.0
    window_cost: float = 100.0
    sample_ds: float = 0.25
    sample_dt: float = 0.05

    def __post_init__(self) -> None:
        for name in ("accel", "max_delay", "sample_ds", "sample_dt"):
            _check_number(name, getattr(self, name), positive=True)
        for name in ("margin", "comfort", "collision_cost", "margin_cost", "window_cost"):
            _check_number(name, getattr(self, name), positive=False)
        if self.dt is not None:
            _check_number("dt", self.dt, positive=True)
        for name, lo in (("levels", 1), ("state_budget", 100)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")


def _check_number(name: str, v, positive: bool) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if (v <= 0.0) if positive else (v < 0.0):
        raise ValueError(f"{name} must be {'positive' if positive else '>= 0'}, got {v!r}")


# ----------------------------------------------------------------------------- the lattice
@dataclass(frozen=True)
class _Lattice:
    """Speeds j dv (j = 0..J), arc lengths s_off + m delta (m = 0..M, all short of the path's end L),
    times k dt, accelerations u accel / q (u = -q..q)."""

    dt: float
    dv: float
    delta: float
    q: int
    J: int
    M: int
    s_off: float
    L: float
    v_max: float


def _lattice(cfg: SpeedProfileConfig, L: float, v_max: float, v0: float | None) -> _Lattice:
    q, a = int(cfg.levels), float(cfg.accel)
    dt_target = cfg.dt
    if dt_target is None:
        # states ~ (2 q L / (a dt^2)) (q v_max / (a dt)): the dt that gives about state_budget of them
        dt_target = (2.0 * q * q * L * v_max / (a * a * cfg.state_budget)) ** (1.0 / 3.0)
        dt_target = min(max(dt_target, 0.1), 0.5)
    J = max(1, math.ceil(q * v_max / (a * dt_target) - 1e-9))
    dv = v_max / J
    dt = q * dv / a
    delta = 0.5 * dv * dt
    # an off-lattice start speed v0 = (j0 + f) dv reaches the lattice after one step, at arc lengths
    # (j0 + f + j1) delta: the lattice is offset by f delta
    s_off = 0.0 if v0 is None else (v0 / dv - math.floor(v0 / dv + 1e-12)) * delta
    M = max(0, math.ceil((L - s_off) / delta - 1e-12) - 1)
    return _Lattice(dt, dv, delta, q, J, M, s_off, L, v_max)


# ----------------------------------------------------------------------------- occupancy
@dataclass(frozen=True)
class _Samples:
    """Points along the path: poses (P, 3), arc lengths (P,), the segment each starts (P,) and
    whether it is a station shared with the previous segment (P,)."""

    poses: np.ndarray
    s: np.ndarray
    seg: np.ndarray
    shared: np.ndarray


def _path_samples(path: Trajectory, ds: float) -> _Samples:
    s_nodes = path.arclength
    seg_len = np.diff(s_nodes)
    pieces = np.maximum(1, np.ceil(seg_len / ds).astype(int))
    seg = np.repeat(np.arange(path.n - 1), pieces)
    first = np.concatenate([[0], np.cumsum(pieces)[:-1]])
    frac = (np.arange(seg.size) - np.repeat(first, pieces)) / np.repeat(pieces, pieces)
    s = np.concatenate([s_nodes[seg] + frac * seg_len[seg], [s_nodes[-1]]])
    seg = np.concatenate([seg, [path.n - 2]])
    shared = np.zeros(s.size, dtype=bool)
    shared[first[1:]] = True
    poses = interp_poses(s, s_nodes, path.poses[:, :3])
    return _Samples(poses, s, seg, shared)


def _samples_per_step(obs, dt: float, cfg: SpeedProfileConfig) -> int:
    """Time samples per lattice step for a moving obstacle: its corners move at most ``sample_ds``
    between samples (translation plus turning times the half diagonal), or ``sample_dt`` apart."""
    if obs.t.size < 2:
        return 1
    dts = np.diff(obs.t)
    speed = np.hypot(np.diff(obs.x), np.diff(obs.y)) / dts
    turn = np.abs(np.diff(np.unwrap(obs.theta))) / dts * 0.5 * math.hypot(obs.length, obs.width)
    fastest = float(np.max(speed + turn))
    spacing = dt if fastest <= 0.0 else min(dt, max(cfg.sample_dt, cfg.sample_ds / fastest))
    return max(1, math.ceil(dt / spacing - 1e-9))


def _obstacle_scenarios(scenario: Scenario, margin: float) -> list[Scenario]:
    """One scenario per moving obstacle with only that obstacle, the ego grown by ``margin`` (m) and
    no static map: its ``collision_mask`` is the exact test of that footprint against that obstacle."""
    ego = scenario.ego
    grown = replace(ego, length=ego.length + 2.0 * margin, width=ego.width + 2.0 * margin)
    pad = 2.0 * margin + 1.0
    b = scenario.bounds
    base = Scenario(name=f"{scenario.name}_moving", bounds=(b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad),
                    static_obstacles=(), drivable=None, ego=grown, start=scenario.start, goal=scenario.goal)
    return [base.with_moving_obstacles((obs,)) for obs in scenario.moving_obstacles]


class _Footprint:
    """The ego footprint grown by ``margin`` (m) at the path samples: its discs and, per moving
    obstacle, the scenario whose ``collision_mask`` tests it exactly."""

    def __init__(self, scenario: Scenario, samples: _Samples, margin: float) -> None:
        ego = scenario.ego
        self.discs = _Discs(ego.length + 2 * margin, ego.width + 2 * margin)
        self.cover, self.inner = self.discs.centres(samples.poses)
        self.radius = 0.5 * math.hypot(self.discs.length, self.discs.width)
        self.scenarios = _obstacle_scenarios(scenario, margin) if scenario.moving_obstacles else []


class _Occupancy:
    """Blocked (step, segment) cells, computed in blocks of steps as the search advances.

    Two layers when the margin is positive: the footprint grown by the margin (index 0, its cost
    ``margin_cost``) and the true footprint (index 1, ``collision_cost``); one (the true footprint)
    without a margin. ``counts(k)``: None when no cell of step k is blocked, else per layer None or
    the (n_seg + 1,) cumulative blocked segments of step k (index i + 1: segments 0..i), so that a
    step touching segments a..b is blocked iff counts[b + 1] - counts[a] > 0. Each obstacle is
    sampled in time so that its footprint moves at most ``sample_ds`` between samples, at least every
    ``sample_dt`` s and at most every step (a standing car needs only the step boundaries).
    """

    _CHUNK = 32  # path samples per bounding circle of the near filter
    _BLOCK = 16  # steps computed at a time

    def __init__(self, scenario: Scenario, path: Trajectory, lat: _Lattice, cfg: SpeedProfileConfig) -> None:
        self.samples = _path_samples(path, cfg.sample_ds)
        self.n_seg = path.n - 1
        self.lat = lat
        self.obstacles = scenario.moving_obstacles
        self.per_step = [_samples_per_step(obs, lat.dt, cfg) for obs in self.obstacles]
        margins = (cfg.margin, 0.0) if cfg.margin > 0.0 else (0.0,)
        self.layers = [_Footprint(scenario, self.samples, m) for m in margins]
        self.weights = [cfg.margin_cost, cfg.collision_cost] if cfg.margin > 0.0 else [cfg.collision_cost]
        xy = self.samples.poses[:, :2]
        starts = np.arange(0, xy.shape[0], self._CHUNK)
        lo = np.minimum.reduceat(xy, starts, axis=0)
        hi = np.maximum.reduceat(xy, starts, axis=0)
        self.chunk_c = 0.5 * (lo + hi)
        self.chunk_r = 0.5 * np.hypot(*(hi - lo).T)
        self.rows: list[list[np.ndarray | None] | None] = []  # per computed step
        self.seconds = 0.0  # wall time spent here
        self.n_tests = 0  # exact rectangle tests made

    def counts(self, k: int) -> list[np.ndarray | None] | None:
        """Per layer the cumulative counts of step k (None: nothing blocked), or None for all."""
        while k >= len(self.rows):
            self._extend(self._BLOCK)
        return self.rows[k]

    def _extend(self, n_steps: int) -> None:
        t_start = time.perf_counter()
        k0 = len(self.rows)
        blocked = np.zeros((len(self.layers), n_steps, self.n_seg), dtype=bool)
        smp = self.samples
        for i, (obs, R) in enumerate(zip(self.obstacles, self.per_step, strict=True)):
            # time samples of steps k0 .. k0 + n_steps - 1, both ends of each step included
            tau = (k0 + np.arange(n_steps * R + 1) / R) * self.lat.dt
            pairs = self._near(obs, tau)
            for layer, out in zip(self.layers, blocked, strict=True):
                # the true footprint lies inside the grown one: it can only hit where that does
                pairs = self._hits(layer, i, tau, *pairs)
                r, l = pairs[0], pairs[1]
                # a time sample on a step boundary belongs to both steps, a station to both segments
                edge = (r % R == 0) & (r > 0)
                kk = np.concatenate([np.minimum(r // R, n_steps - 1), r[edge] // R - 1])
                ll = np.concatenate([l, l[edge]])
                out[kk, smp.seg[ll]] = True
                sh = smp.shared[ll]
                out[kk[sh], smp.seg[ll[sh]] - 1] = True
        counts = np.concatenate([np.zeros((len(self.layers), n_steps, 1), dtype=np.int32),
                                 np.cumsum(blocked, axis=2, dtype=np.int32)], axis=2)
        any_blocked = blocked.any(axis=2)
        for k in range(n_steps):
            row = [c[k] if b[k] else None for c, b in zip(counts, any_blocked, strict=True)]
            self.rows.append(row if any(c is not None for c in row) else None)
        self.seconds += time.perf_counter() - t_start

    def _near(self, obs, tau: np.ndarray):
        """(time sample, path sample) index pairs (K,) where the obstacle exists and its centre is
        within reach of the largest footprint's centre, and the obstacle's poses (K, 3) there."""
        r_live = np.flatnonzero(obs.exists_at(tau))
        none = (np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros((0, 3)))
        if r_live.size == 0:
            return none
        reach = self.layers[0].radius + 0.5 * math.hypot(obs.length, obs.width) + 1e-6
        q = obs.pose_at(tau[r_live])
        d = np.hypot(q[:, None, 0] - self.chunk_c[None, :, 0], q[:, None, 1] - self.chunk_c[None, :, 1])
        ri, ci = np.nonzero(d <= reach + self.chunk_r[None, :])
        if ri.size == 0:
            return none
        l = (ci[:, None] * self._CHUNK + np.arange(self._CHUNK)[None, :]).ravel()
        r = np.repeat(ri, self._CHUNK)
        ok = l < self.samples.s.size
        r, l = r[ok], l[ok]
        xy = self.samples.poses[l, :2]
        near = np.hypot(xy[:, 0] - q[r, 0], xy[:, 1] - q[r, 1]) <= reach
        r, l = r[near], l[near]
        return r_live[r], l, q[r]

    def _hits(self, layer: _Footprint, i: int, tau: np.ndarray, r: np.ndarray, l: np.ndarray,
              q: np.ndarray):
        """The pairs (r, l, q) of the input where the layer's footprint overlaps obstacle i (exact).

        Pairs whose covering discs are all apart are free and those whose inscribed discs meet
        collide (both certain); only the rest go to the exact rectangle test ``collision_mask``.
        """
        if r.size == 0:
            return r, l, q
        obs = self.obstacles[i]
        obs_disc = _Discs(obs.length, obs.width)
        cover_o, inner_o = obs_disc.centres(q)
        apart = _pair_gap(layer.cover[l], cover_o) > layer.discs.cover_r + obs_disc.cover_r
        hit = _pair_gap(layer.inner[l], inner_o) < layer.discs.inner_r + obs_disc.inner_r
        open_ = ~hit & ~apart
        if open_.any():
            poses = np.column_stack([self.samples.poses[l[open_]], tau[r[open_]]])
            hit[open_] = collision_mask(layer.scenarios[i], poses)
            self.n_tests += int(open_.sum())
        return r[hit], l[hit], q[hit]


@dataclass(frozen=True)
class _Discs:
    """A rectangle (length, width m) as discs along its long axis: covering discs (the rectangle
    lies in their union) and inscribed ones (they lie in the rectangle)."""

    length: float
    width: float

    @property
    def _n(self) -> int:
        return max(1, math.ceil(self.length / self.width))

    @property
    def cover_r(self) -> float:
        return math.hypot(0.5 * self.length / self._n, 0.5 * self.width)

    @property
    def inner_r(self) -> float:
        return 0.5 * min(self.length, self.width)

    def centres(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Covering and inscribed disc centres (K, n, 2) of the rectangles at poses (K, >= 3)."""
        n = self._n
        off = (np.arange(n) + 0.5) * self.length / n - 0.5 * self.length
        reach = 0.5 * (self.length - min(self.length, self.width))
        out = []
        for o in (off, np.clip(off, -reach, reach)):
            c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
            out.append(np.stack([poses[:, 0:1] + c * o, poses[:, 1:2] + s * o], axis=2))
        return out[0], out[1]


def _pair_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least centre distance (K,) between the discs a (K, n, 2) and b (K, m, 2) of each pair."""
    d = np.hypot(a[:, :, None, 0] - b[:, None, :, 0], a[:, :, None, 1] - b[:, None, :, 1])
    return d.min(axis=(1, 2))


# ----------------------------------------------------------------------------- the goal
@dataclass(frozen=True)
class _Goal:
    """What the arrival is scored against: the time window (lo, hi) and its target time (s) or None,
    the speed window (lo, hi) (m/s) or None."""

    window: tuple[float, float] | None
    target: float | None
    speed: tuple[float, float] | None

    def time_cost(self, t_a: np.ndarray, window_cost: float) -> np.ndarray:
        if self.window is None:
            return t_a
        lo, hi = self.window
        outside = np.maximum(lo - t_a, 0.0) + np.maximum(t_a - hi, 0.0)
        return np.abs(t_a - self.target) + window_cost * outside

    def time_lower_bound(self, t: float, window_cost: float) -> float:
        """The least time cost of any arrival at or after t (s)."""
        if self.window is None:
            return t
        return max(t - self.target, 0.0) + window_cost * max(t - self.window[1], 0.0)


def _goal(scenario: Scenario) -> _Goal:
    region = scenario.goal_region
    window, target = region.time, None
    if window is not None:
        lo, hi = window
        target = lo + 0.25 * min(hi - lo, 8.0)  # as planning.retimed aims inside the window
    return _Goal(window, target, region.speed)


def _blocked_cost(counts, weights, seg_a, seg_b, dt: float):
    """Collision cost (s) of steps over segments seg_a..seg_b (arrays): per layer its weight x dt
    where any of those segments is blocked; 0 when ``counts`` is None (nothing blocked)."""
    cost = 0.0
    for cnt, w in zip(counts or (), weights, strict=False):
        if cnt is not None:
            cost = cost + (w * dt) * ((cnt[seg_b + 1] - cnt[seg_a]) > 0)
    return cost


@dataclass(frozen=True)
class _Finish:
    """The best way to end the path within one step from each of K states: cost (K,), arrival
    time offset tau (K,), s, acceleration (K,) m/s^2."""

    cost: np.ndarray
    tau: np.ndarray
    a: np.ndarray


def _finish(s, v, t: float, counts, weights, seg_s, lat: _Lattice, cfg: SpeedProfileConfig, goal: _Goal,
            n_seg: int) -> _Finish:
    """From arc lengths s (K,) < L and speeds v (K,) at time t: reach L within one step at a constant
    acceleration in [-accel, accel] keeping the speed in [0, v_max]; the arrival time as near the
    goal's target as that allows, the arrival speed in the goal's speed window where it can be."""
    A, vm, dt, L = cfg.accel, lat.v_max, lat.dt, lat.L
    d = L - s
    with np.errstate(divide="ignore", invalid="ignore"):
        a_hi = np.minimum(A, (vm - v) * (v + vm) / (2.0 * d))
        tau_min = 2.0 * d / (v + np.sqrt(v * v + 2.0 * a_hi * d))
        a_lo = np.maximum(-A, -v * v / (2.0 * d))
        tau_max = 2.0 * d / (v + np.sqrt(np.maximum(v * v + 2.0 * a_lo * d, 0.0)))
    tau_hi = np.minimum(np.where(np.isfinite(tau_max), tau_max, np.inf), dt)
    ok = tau_min <= tau_hi * (1.0 + 1e-12)
    lo_t, hi_t = tau_min, np.maximum(tau_hi, tau_min)
    speed_pen = np.zeros_like(s)
    if goal.speed is not None:
        vlo, vhi = goal.speed
        with np.errstate(divide="ignore"):
            ts_lo = 2.0 * d / (v + vhi)  # arriving at vhi
            ts_hi = np.where(v + vlo > 0.0, 2.0 * d / np.maximum(v + vlo, 1e-300), np.inf)
        too_slow = ts_hi < lo_t  # even the fastest arrival ends below vlo
        too_fast = ts_lo > hi_t  # even the slowest ends above vhi
        lo_new = np.where(too_slow, lo_t, np.where(too_fast, hi_t, np.maximum(lo_t, ts_lo)))
        hi_new = np.where(too_slow, lo_t, np.where(too_fast, hi_t, np.minimum(hi_t, ts_hi)))
        lo_t, hi_t = lo_new, hi_new
        v_end = 2.0 * d / lo_t - v
        speed_pen = np.where(too_slow, vlo - v_end, 0.0) + np.where(too_fast, v_end - vhi, 0.0)
    tau = lo_t if goal.target is None else np.clip(goal.target - t, lo_t, hi_t)
    a = 2.0 * (d - v * tau) / (tau * tau)
    cost = (goal.time_cost(t + tau, cfg.window_cost) + cfg.comfort * (a / A) ** 2 * tau
            + cfg.window_cost * np.maximum(speed_pen, 0.0))
    cost = cost + _blocked_cost(counts, weights, seg_s, n_seg - 1, dt)
    return _Finish(np.where(ok, cost, np.inf), tau, a)


# ----------------------------------------------------------------------------- the search
@dataclass(frozen=True)
class _Pieces:
    """The profile as constant-acceleration pieces: start time, arc length, speed, acceleration,
    duration (P,) each (s, m, m/s, m/s^2, s)."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    dur: np.ndarray


def _search(lat: _Lattice, occ: _Occupancy, stations: np.ndarray, cfg: SpeedProfileConfig, goal: _Goal,
            v0: float | None, t_cap: float) -> tuple[_Pieces, float]:
    """The least-cost profile (its pieces) and its cost."""
    q, J, M, dt, A = lat.q, lat.J, lat.M, lat.dt, cfg.accel
    JJ = J + 1
    n_seg = stations.size - 1
    s_m = lat.s_off + lat.delta * np.arange(M + 1)
    v_j = lat.dv * np.arange(JJ)
    seg_m = np.clip(np.searchsorted(stations, s_m, side="right") - 1, 0, n_seg - 1)
    mm, jj = np.meshgrid(np.arange(M + 1), np.arange(JJ), indexing="ij")
    sentinel = (M + 1) * JJ
    us = np.arange(-q, q + 1)
    pred, seg_a = [], []
    for u in us:
        jp, mp = jj - u, mm - 2 * jj + u
        valid = (jp >= 0) & (jp <= J) & (mp >= 0)
        pred.append(np.where(valid, mp * JJ + jp, sentinel))
        seg_a.append(seg_m[np.clip(mp, 0, M)])
    pred, seg_a = np.stack(pred), np.stack(seg_a)
    seg_b = np.broadcast_to(seg_m[:, None], (M + 1, JJ))  # the segment a state is in
    step_cost = cfg.comfort * (us / q) ** 2 * dt
    # states that can reach the end within one step (the finishing candidates): the last rows
    can_finish = (lat.L - s_m[:, None]) <= v_j[None, :] * dt + 0.5 * A * dt * dt
    fin_lo = int(np.argmax(can_finish.any(axis=1))) if can_finish.any() else M + 1
    grow = 2 * J + q  # rows a step can advance

    best = (np.inf, None)  # (cost, (k, flat state index or -1 for the continuous start, tau, a))

    def consider(k: int, C: np.ndarray, hi: int) -> None:
        nonlocal best
        if hi < fin_lo:
            return
        sub = C[fin_lo : hi + 1]
        idx = np.flatnonzero(np.isfinite(sub) & can_finish[fin_lo : hi + 1])
        if idx.size == 0:
            return
        m, j = fin_lo + idx // JJ, idx % JJ
        fin = _finish(s_m[m], v_j[j], k * dt, occ.counts(k), occ.weights, seg_m[m], lat, cfg, goal, n_seg)
        total = sub.ravel()[idx] + fin.cost
        i = int(np.argmin(total))
        if total[i] < best[0]:
            best = (float(total[i]), (k, int(m[i] * JJ + j[i]), float(fin.tau[i]), float(fin.a[i])))

    # the cost of every lattice state at the current step, flat, with an inf sentinel at the end
    buf = np.full(sentinel + 1, np.inf)
    C = buf[:-1].reshape(M + 1, JJ)
    first_piece = None
    if v0 is None:
        C[0, :] = 0.0  # a free start speed (the NLP's too)
        k, hi = 0, 0
    else:
        # the continuous start (0, v0): finish within the first step, or reach the lattice at k = 1
        fin = _finish(np.array([0.0]), np.array([v0]), 0.0, occ.counts(0), occ.weights, np.array([0]), lat,
                      cfg, goal, n_seg)
        if np.isfinite(fin.cost[0]):
            best = (float(fin.cost[0]), (0, -1, float(fin.tau[0]), float(fin.a[0])))
        j0 = math.floor(v0 / lat.dv + 1e-9)
        f = max(v0 / lat.dv - j0, 0.0)
        cnt = occ.counts(0)
        hi = 0
        for j1 in range(max(0, math.ceil(j0 + f - q - 1e-9)), min(J, math.floor(j0 + f + q + 1e-9)) + 1):
            m1 = j0 + j1
            if m1 > M:
                continue
            a = (j1 - j0 - f) * lat.dv / dt
            C[m1, j1] = cfg.comfort * (a / A) ** 2 * dt + _blocked_cost(cnt, occ.weights, 0, seg_m[m1], dt)
            hi = max(hi, m1)
        first_piece = v0
        k = 1
    k_start = k
    back: list[np.ndarray] = []
    consider(k, C, hi)
    nxt = np.full(sentinel + 1, np.inf)
    while k * dt < t_cap and goal.time_lower_bound(k * dt, cfg.window_cost) < best[0]:
        hi = min(M, hi + grow)
        counts = occ.counts(k)
        low, arg = None, np.zeros((hi + 1, JJ), dtype=np.int8)
        for i in range(2 * q + 1):  # pull: the cheapest predecessor of every state in rows 0..hi
            c = buf[pred[i, : hi + 1]] + step_cost[i]
            if counts is not None:
                c += _blocked_cost(counts, occ.weights, seg_a[i, : hi + 1], seg_b[: hi + 1], dt)
            if low is None:
                low = c
            else:
                better = c < low
                low = np.where(better, c, low)
                arg[better] = i
        buf, nxt = nxt, buf
        C = buf[:-1].reshape(M + 1, JJ)
        C[: hi + 1] = low
        back.append(arg)
        k += 1
        consider(k, C, hi)
    if best[1] is None:
        raise ValueError("no speed profile reaches the end of the path within the horizon")
    return _reconstruct(best, back, k_start, first_piece, lat, s_m, v_j, cfg), best[0]


def _reconstruct(best, back, k_start, v0, lat: _Lattice, s_m, v_j, cfg: SpeedProfileConfig) -> _Pieces:
    _, (k_end, flat, tau, a_end) = best
    q, JJ, dt = lat.q, lat.J + 1, lat.dt
    if flat < 0:  # finished from the continuous start
        return _Pieces(*(np.array([x]) for x in (0.0, 0.0, v0, a_end, tau)))
    m, j = divmod(flat, JJ)
    states = [(m, j)]
    accels = []
    for k in range(k_end, k_start, -1):
        u = int(back[k - k_start - 1][m, j]) - q
        jp = j - u
        m, j = m - j - jp, jp
        states.append((m, j))
        accels.append(u * cfg.accel / q)
    states.reverse()
    accels.reverse()
    t = [k * dt for k in range(k_start, k_end + 1)]
    s = [s_m[m] for m, _ in states]
    v = [v_j[j] for _, j in states]
    a = accels + [a_end]
    dur = [dt] * len(accels) + [tau]
    if v0 is not None:  # the first step from (0, v0) onto the lattice
        t, s, v = [0.0] + t, [0.0] + s, [v0] + v
        a = [(v[1] - v0) / dt] + a
        dur = [dt] + dur
    return _Pieces(*(np.asarray(x, dtype=float) for x in (t, s, v, a, dur)))


def _station_times(pieces: _Pieces, stations: np.ndarray) -> np.ndarray:
    """The first time (s) the profile reaches each station (N,) m; stations[-1] is its end."""
    s_end = pieces.s + pieces.v * pieces.dur + 0.5 * pieces.a * pieces.dur**2
    s_end[-1] = stations[-1]
    s_end = np.maximum.accumulate(s_end)
    p = np.clip(np.searchsorted(s_end, stations, side="left"), 0, pieces.t.size - 1)
    d = np.maximum(stations - pieces.s[p], 0.0)
    v, a = pieces.v[p], pieces.a[p]
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = 2.0 * d / (v + np.sqrt(np.maximum(v * v + 2.0 * a * d, 0.0)))
    tau = np.where(d > 0.0, np.minimum(np.nan_to_num(tau, nan=0.0, posinf=0.0), pieces.dur[p]), 0.0)
    t = pieces.t[p] + tau
    t[0] = 0.0
    t[-1] = pieces.t[-1] + pieces.dur[-1]
    # first passage times of strictly increasing stations increase strictly; keep it so in floats
    for i in np.flatnonzero(np.diff(t) <= 0.0):
        t[i + 1] = np.nextafter(t[i], np.inf)
    return t


# ----------------------------------------------------------------------------- the public function
def avoiding_profile(scenario: Scenario, path: Trajectory, config: SpeedProfileConfig | None = None,
                     **options) -> tuple[Trajectory, dict]:
    """``path``'s poses with new times: a speed profile that avoids the moving obstacles where it can.

    scenario: the Scenario (its moving obstacles, ego, start speed ``start.v`` and goal region).
    path: the fixed path, a Trajectory of N >= 2 poses with distinct consecutive positions (its
    times are ignored). config: a SpeedProfileConfig; options: its fields to change (e.g.
    ``accel=2.0, margin=0.5``; an unknown name raises TypeError).

    The profile starts at the recorded start speed (clipped to the desired speed; free when there
    is none), keeps the speed in [0, desired speed] and |dv/dt| <= accel, ends at the path's last
    pose, and minimises (see the module doc) the arrival time (or its distance from the goal
    window's target) + a comfort term, with collisions and goal-window misses as large costs.

    Returns (trajectory, info). info: ``collision_free`` (bool: the returned trajectory checked
    exactly, true footprint, moving obstacles and static map, on ``check_trajectory``'s sampling),
    ``margin_free`` (bool: the search found a profile with no time in collision with the grown
    footprint), ``collision_s`` (time in collision in the search's model, s), ``arrival_s``,
    ``delay_s`` (arrival minus the desired-speed profile's arrival, s), ``in_window`` (None without
    a goal time window), ``first_collision`` (None or ``geometry.first_collision``'s dict: t, x, y,
    what, ...), ``seconds`` (wall time of the whole call), ``occupancy_s``, ``search_s``,
    ``verify_s``, ``dt`` (s), ``states`` (lattice states per step), ``message`` (str).
    """
    t_start = time.perf_counter()
    cfg = _config(config, options)
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(path, Trajectory):
        raise TypeError(f"path must be a Trajectory, got {type(path).__name__}")
    stations = path.arclength
    if np.any(np.diff(stations) <= 0.0):
        raise ValueError("path must have distinct consecutive positions (a pose repeats)")
    v_max = scenario.ego.desired_speed
    v0 = None if scenario.start.v is None else min(float(scenario.start.v), v_max)
    L = float(stations[-1])
    goal = _goal(scenario)
    lat = _lattice(cfg, L, v_max, v0)
    nominal = float(time_profile(stations, v0, v_max, cfg.accel)[-1])
    t_cap = max(nominal, goal.window[1] if goal.window is not None else 0.0) + cfg.max_delay
    occ = _Occupancy(scenario, path, lat, cfg)
    t0 = time.perf_counter()
    pieces, _ = _search(lat, occ, stations, cfg, goal, v0, t_cap)
    t_search = time.perf_counter() - t0
    times = _station_times(pieces, stations)
    out = Trajectory(path.x, path.y, path.theta, times)
    blocked_s = _blocked_time(pieces, occ, lat, stations)
    t1 = time.perf_counter()
    first = first_collision(scenario, out)
    t_verify = time.perf_counter() - t1
    arrival = float(times[-1])
    in_window = None
    if goal.window is not None:
        in_window = bool(goal.window[0] - 1e-3 <= arrival <= goal.window[1] + 1e-3)
    info = {
        "collision_free": first is None,
        "margin_free": blocked_s[0] == 0.0,
        "collision_s": blocked_s[-1],
        "margin_s": blocked_s[0],
        "arrival_s": arrival,
        "delay_s": arrival - nominal,
        "in_window": in_window,
        "first_collision": first,
        "dt": lat.dt,
        "states": (lat.M + 1) * (lat.J + 1),
        "occupancy_s": occ.seconds,
        "search_s": t_search - occ.seconds,
        "verify_s": t_verify,
    }
    info["message"] = _message(info, scenario)
    info["seconds"] = time.perf_counter() - t_start
    return out, info


def _config(config, options: dict) -> SpeedProfileConfig:
    if config is None:
        config = SpeedProfileConfig()
    elif not isinstance(config, SpeedProfileConfig):
        raise TypeError(f"config must be a SpeedProfileConfig or None, got {type(config).__name__}")
    known = {f.name for f in fields(SpeedProfileConfig)}
    unknown = set(options) - known
    if unknown:
        raise TypeError(f"unknown speed profile options {sorted(unknown)}; known: {sorted(known)}")
    return replace(config, **options) if options else config


def _blocked_time(pieces: _Pieces, occ: _Occupancy, lat: _Lattice, stations: np.ndarray) -> list[float]:
    """Per occupancy layer, the seconds of the profile's steps that touch a blocked cell."""
    n_seg = stations.size - 1
    total = [0.0] * len(occ.layers)
    for t, s, v, a, dur in zip(pieces.t, pieces.s, pieces.v, pieces.a, pieces.dur, strict=True):
        counts = occ.counts(int(round(t / lat.dt)))
        s_end = s + v * dur + 0.5 * a * dur * dur
        seg = np.clip(np.searchsorted(stations, [s, s_end], side="right") - 1, 0, n_seg - 1)
        for i, cnt in enumerate(counts or ()):
            if cnt is not None and cnt[seg[1] + 1] - cnt[seg[0]] > 0:
                total[i] += lat.dt
    return total


def _message(info: dict, scenario: Scenario) -> str:
    if info["collision_free"]:
        msg = "collision-free along this path"
        if not info["margin_free"]:
            msg += f" (closer than the margin for {info['margin_s']:.2f} s: no profile keeps it)"
    elif info["collision_s"] == 0.0:
        msg = "free in the search's sampling, but the exact check collides"
    else:
        msg = (f"no collision-free profile along this path (least time in collision: "
               f"{info['collision_s']:.2f} s): the path itself must change")
    if info["in_window"] is False:
        window = list(scenario.goal_region.time)
        msg += f"; arrival {info['arrival_s']:.2f} s outside the goal window {window}"
    return msg


def first_avoiding(scenario: Scenario, paths, config: SpeedProfileConfig | None = None,
                   **options) -> tuple[Trajectory | None, dict]:
    """The first of several candidate paths that a speed profile gets past the moving cars in time.

    scenario: as for :func:`avoiding_profile`. paths: an iterable (it may be a lazy generator: it
    is consumed only as far as needed) of ``(label, Trajectory)`` pairs, in order of preference,
    e.g. ``initial_path.lead_in_paths``. config, options: as for :func:`avoiding_profile`.

    Each path is timed by :func:`avoiding_profile`; the answer is the first timed path that is
    collision-free by the exact check and arrives inside the goal time window (or the goal has
    none), else None. A collision-free path that arrives outside the window is not taken: the NLP
    pins the arrival to the window, and from such a start IPOPT did worse than from the colliding
    shortest path (ZAM_Tjunction-1_42_T-1: a lead-in path 6 s late failed in all 5 rounds,
    the shortest path solved in round 1; on USA_Peach-4_8_T-1 starts 0.2-0.6 s late took 150-180
    iterations, on time 30-40).

    Returns (trajectory or None, info): info ``chosen`` (the label, or None), ``tried`` (per
    candidate timed: ``label``, ``collision_free``, ``in_window``, ``arrival_s``, ``message``),
    ``seconds`` (wall time, s, the generation of the paths included).
    """
    t_start = time.perf_counter()
    cfg = _config(config, options)
    tried: list[dict] = []
    chosen = None
    for item in paths:
        if not (isinstance(item, tuple) and len(item) == 2):
            raise TypeError(f"paths must yield (label, Trajectory) pairs, got {type(item).__name__}")
        label, path = item
        timed, info = avoiding_profile(scenario, path, cfg)
        tried.append({"label": label, **{k: info[k] for k in ("collision_free", "in_window", "arrival_s",
                                                                "message")}})
        if info["collision_free"] and info["in_window"] is not False:
            chosen = (label, timed)
            break
    info = {"chosen": None if chosen is None else chosen[0], "tried": tried,
            "seconds": time.perf_counter() - t_start}
    return (None if chosen is None else chosen[1]), info
