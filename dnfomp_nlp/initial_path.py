"""Heading-aware, curvature-feasible initial path: a Hybrid A* with Dubins shots, then Dubins shortcuts.

Why this algorithm. The grid A* (``dnfomp_nlp.astar``) ignores headings, so where the start heading
points away from the route the optimiser is handed a U-turn in place. Joining Dubins curves to the
grid path fixes the ends only where the road around them leaves room for the joint, and the grid
path's corners still need rounding; a Hybrid A* gets headings, the turning radius, U-turns at
intersections and going around a block from one search, so it is the method here:

1. Distance grid: the signed distance to everything the footprint must avoid (map bounds, static
   polygons, the outside of the drivable area), from the grids ``dnfomp_nlp.geometry`` prepares for
   its exact collision test (built once per map, shared with the verification), read with bilinear
   interpolation. The car is covered by discs along its long axis whose radius exceeds half the
   width by at most ``InitialPathConfig.disc_overhang`` (0.1 m), so lanes of 3 m still fit.
2. Heuristics: the position-only grid distance to the goal (scipy Dijkstra over ~1 m nodes with
   room for half the car's width). Where it misleads, because the start heading points away from
   the grid route or the goal heading does not point the way the route arrives, a heading-aware
   cost-to-goal on a coarse lattice (2 m cells x 8 headings, 45-degree arcs at the car's turning
   radius; one Dijkstra) replaces it; it is also built when a search on the grid distance runs
   past ``plain_expansions``. Both are weighted by ``heuristic_weight``.
3. Search over continuous poses (x, y, theta) with a closed set of 1 m x 5 degree cells: each
   expansion drives arcs of ``step`` m at a few curvatures up to ``curvature_factor x max_curvature``
   (vectorised: the disc samples of every arc are tested in one numpy pass), forward only unless
   ``reverse=True``. Near the goal a Dubins curve to the exact goal pose is tried; the first clear
   one ends the search.
4. Shortcuts: greedy Dubins connections between poses along the path (same ends, same headings, no
   sharper turn) straighten the search's steering wiggles.
5. Output: ``n_poses`` poses uniform in arc length sampled on the exact arcs (heading = tangent, or
   tangent + pi on a reversed stretch). The verification (``geometry.check_trajectory``) also tests
   the straight chords between the poses, which cut inside a turn; the search keeps that sag clear
   for the expected spacing, and when the verdict still fails the unshortened path is tried, then
   the search reruns with the real spacing.

Reverse driving: the NLP's ``forward`` constraint forbids it, so the default is forward only and a
map without a forward path raises ValueError (whose message suggests ``reverse=True``); with
``reverse=True`` the search may also reverse (costlier), which finds three-point turns.

Units: metres, radians, seconds; curvature 1/m.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import cumulative_arclength, wrap_angle

_TWO_PI = 2.0 * math.pi


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class InitialPathConfig:
    """Settings of :func:`initial_trajectory` (the defaults are the measured ones; see the module doc).

    - step: arc length of one search primitive (m), shortened so that one at full lock turns by at
      most ``max_step_turn`` (rad; for cars with a small turning radius).
    - curvature_factor: fraction of ``ego.max_curvature`` the path may use (< 1 leaves the
      optimiser room). steering_levels: curvatures per side as fractions of that (0 is included).
    - heading_bins, cell: the closed set's heading cells per turn and position cell (m; at most
      0.6 step, so that a step leaves its cell).
    - margin: clearance beyond the disc cover the search always keeps (m). clearance: the one it
      prefers (m): an arc with less costs up to ``clearance_cost`` times its length more, shortcuts
      and goal shots keep it where they can. 1.5 m, cost 5: the NLP keeps a 0.3 m safety margin and
      a learned field errs by decimetres near obstacles; from a path preferring 0.5 m (cost 1) the
      ipopt plans of downtown (seed 0) and random_city 5, 6, 8 collided at corners, from 1.5 m (cost 5)
      downtown, overpass and random_city 6 were solved (scripts/bench_robustness.py).
      disc_overhang: how far the covering discs may reach past the car's sides (m).
    - heuristic_weight: weight on the heuristic (> 1 trades optimality for speed).
    - steer_cost, change_cost: extra cost per metre at full steering and per metre-equivalent of a
      steering change (m). reverse_cost: cost factor on reversed metres; switch_cost: cost of a
      change of direction (m).
    - shot_distance: Dubins shots to the goal are tried within this grid distance of it (m).
    - lattice_cell: cell of the heading-aware lattice heuristic (m; 0 = never use it).
      plain_expansions: budget of a search on the position-only heuristic before the lattice is
      built (and of a rerun for wide pose spacing). lattice_penalty: added to the grid distance of
      a state the lattice does not reach (m).
    - max_expansions: search budget. batch: states expanded together once ``batch_after`` have
      been (those within ``batch_slack`` m of the best f; 1 = plain best-first): one numpy pass
      tests all their arcs.
    - retry_margin: added to ``margin`` for the last rerun after failed verdicts (m).
    - shortcut: straighten the path with Dubins shortcuts.
    """

    step: float = 2.0
    max_step_turn: float = 0.4
    curvature_factor: float = 0.95
    steering_levels: tuple[float, ...] = (0.25, 0.5, 1.0)
    heading_bins: int = 72
    cell: float = 1.0
    margin: float = 0.1
    clearance: float = 1.5
    clearance_cost: float = 5.0
    disc_overhang: float = 0.1
    heuristic_weight: float = 2.0
    steer_cost: float = 0.05
    change_cost: float = 0.1
    reverse_cost: float = 2.0
    switch_cost: float = 10.0
    shot_distance: float = 40.0
    lattice_cell: float = 2.0
    plain_expansions: int = 3000
    lattice_penalty: float = 30.0
    max_expansions: int = 30000
    batch: int = 8
    batch_after: int = 300
    batch_slack: float = 1.0
    retry_margin: float = 0.3
    shortcut: bool = True

    def __post_init__(self) -> None:
        for key in ("step", "max_step_turn", "cell", "disc_overhang", "heuristic_weight", "reverse_cost",
                    "shot_distance", "retry_margin", "clearance"):
            _positive_number(key, getattr(self, key))
        for key in ("margin", "steer_cost", "change_cost", "switch_cost", "lattice_cell", "lattice_penalty",
                    "batch_slack", "clearance_cost"):
            v = _number(key, getattr(self, key))
            if v < 0:
                raise ValueError(f"{key} must be >= 0, got {v!r}")
        cf = _positive_number("curvature_factor", self.curvature_factor)
        if cf > 1.0:
            raise ValueError(f"curvature_factor must be in (0, 1], got {cf!r}")
        levels = tuple(self.steering_levels) if isinstance(self.steering_levels, (tuple, list)) else None
        if not levels or any(not (0.0 < _number("steering_levels", v) <= 1.0) for v in levels):
            raise ValueError(f"steering_levels must be a non-empty tuple of fractions in (0, 1], "
                             f"got {self.steering_levels!r}")
        object.__setattr__(self, "steering_levels", tuple(float(v) for v in levels))
        for key, least in (("heading_bins", 8), ("max_expansions", 8), ("plain_expansions", 8), ("batch", 1),
                           ("batch_after", 0)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
                raise ValueError(f"{key} must be an integer >= {least}, got {v!r}")
        if not isinstance(self.shortcut, bool):
            raise ValueError(f"shortcut must be True or False, got {self.shortcut!r}")

    @classmethod
    def from_dict(cls, d: dict) -> InitialPathConfig:
        """Build from a dict; unknown keys raise ValueError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown initial-path settings {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


def _number(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _positive_number(name: str, v) -> float:
    x = _number(name, v)
    if x <= 0:
        raise ValueError(f"{name} must be positive, got {v!r}")
    return x


# ----------------------------------------------------------------------------- time profile
def time_profile(s, v_start: float | None, v_cruise: float, accel: float) -> np.ndarray:
    """Times (N,) s at arc lengths ``s`` (N,) m: start at ``v_start`` (m/s), then accelerate or brake
    at ``accel`` (m/s^2) to ``v_cruise`` (m/s) and hold it.

    ``v_start=None`` cruises from the start (t = s / v_cruise). ``s`` must start at 0 and increase
    strictly (t then does too; from rest the first step takes sqrt(2 s_1 / accel)). Pure function.
    """
    arr = np.asarray(s, dtype=float)
    if arr.ndim != 1 or arr.size < 1 or not np.all(np.isfinite(arr)):
        raise ValueError(f"s must be a finite 1-D array of arc lengths (m), got shape {arr.shape}")
    if arr[0] != 0.0 or np.any(np.diff(arr) <= 0.0):
        raise ValueError("s must start at 0 and increase strictly (m)")
    vc = _positive_number("v_cruise", v_cruise)
    a = _positive_number("accel", accel)
    if v_start is None:
        return arr / vc
    v0 = _number("v_start", v_start)
    if v0 < 0.0:
        raise ValueError(f"v_start must be >= 0 m/s or None, got {v_start!r}")
    sign = 1.0 if vc >= v0 else -1.0  # accelerate toward a faster cruise, brake toward a slower one
    s_ramp = abs(vc * vc - v0 * v0) / (2.0 * a)  # where the cruise speed is reached
    ramp = arr <= s_ramp
    v = np.sqrt(np.maximum(v0 * v0 + sign * 2.0 * a * np.minimum(arr, s_ramp), 0.0))
    t_ramp = abs(vc - v0) / a
    return np.where(ramp, np.abs(v - v0) / a, t_ramp + (arr - s_ramp) / vc)


# ----------------------------------------------------------------------------- path segments
# A path is a start pose and a list of segments (d, kappa, length): d = +1 forward / -1 reverse,
# kappa the steering curvature (1/m, left positive), length >= 0 (m). The heading changes by
# d * kappa per metre and the position moves d along the heading.
def _segment_end(x, y, th, d, k, ell):
    th1 = th + d * k * ell
    if abs(k) > 1e-12:
        return x + (math.sin(th1) - math.sin(th)) / k, y - (math.cos(th1) - math.cos(th)) / k, th1
    return x + d * ell * math.cos(th), y + d * ell * math.sin(th), th1


def _sample_path(pose, segments, s_query: np.ndarray, with_kappa: bool = False):
    """Poses (K, 3) at path lengths ``s_query`` (K,) m along ``segments`` from ``pose``; theta is the car
    heading (continuous, unwrapped). ``with_kappa``: also the (K,) curvature there."""
    lengths = np.array([seg[2] for seg in segments])
    bounds = np.concatenate([[0.0], np.cumsum(lengths)])
    starts = [tuple(pose)]
    for d, k, ell in segments:
        starts.append(_segment_end(*starts[-1], d, k, ell))
    idx = np.clip(np.searchsorted(bounds, s_query, side="right") - 1, 0, len(segments) - 1)
    st = np.array(starts[:-1])[idx]
    seg = np.array(segments)[idx]
    u = np.clip(s_query - bounds[idx], 0.0, seg[:, 2])
    d, k = seg[:, 0], seg[:, 1]
    th = st[:, 2] + d * k * u
    curved = np.abs(k) > 1e-12
    ks = np.where(curved, k, 1.0)
    x = np.where(curved, st[:, 0] + (np.sin(th) - np.sin(st[:, 2])) / ks, st[:, 0] + d * u * np.cos(st[:, 2]))
    y = np.where(curved, st[:, 1] - (np.cos(th) - np.cos(st[:, 2])) / ks, st[:, 1] + d * u * np.sin(st[:, 2]))
    poses = np.stack([x, y, th], axis=1)
    return (poses, k) if with_kappa else poses


def _sag(kappa, chord: float):
    """How far (m) a chord of length ``chord`` (m) cuts inside an arc of curvature ``kappa`` (1/m)."""
    k = np.maximum(np.abs(kappa), 1e-12)
    return (1.0 - np.cos(np.minimum(k * chord, math.pi) / 2.0)) / k


# ----------------------------------------------------------------------------- Dubins curves
def _mod2pi(a: float) -> float:
    return a % _TWO_PI


def dubins_words(q0, q1, radius: float) -> list[tuple[float, list[tuple[float, float, float]]]]:
    """Every Dubins word (LSL, RSR, LSR, RSL, RLR, LRL) from pose ``q0`` to ``q1`` (x, y, theta) with
    turning radius ``radius`` (m): a list of (length m, forward segments), shortest first."""
    dx, dy = q1[0] - q0[0], q1[1] - q0[1]
    d = math.hypot(dx, dy) / radius
    phi = math.atan2(dy, dx) if d > 1e-12 else 0.0
    a, b = _mod2pi(q0[2] - phi), _mod2pi(q1[2] - phi)
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    cab = math.cos(a - b)
    out = []

    def add(types: str, t: float, p: float, q: float) -> None:
        k = 1.0 / radius
        segs = []
        for ch, ell in zip(types, (t, p, q), strict=True):
            kappa = k if ch == "L" else (-k if ch == "R" else 0.0)
            if ell * radius > 1e-9:
                segs.append((1.0, kappa, ell * radius))
        out.append(((t + p + q) * radius, segs))

    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)  # LSL
    if p2 >= 0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        add("LSL", _mod2pi(tmp - a), math.sqrt(p2), _mod2pi(b - tmp))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)  # RSR
    if p2 >= 0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        add("RSR", _mod2pi(a - tmp), math.sqrt(p2), _mod2pi(tmp - b))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)  # LSR
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        add("LSR", _mod2pi(tmp - a), p, _mod2pi(tmp - _mod2pi(b)))
    p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)  # RSL
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        add("RSL", _mod2pi(a - tmp), p, _mod2pi(b - tmp))
    c = (6.0 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8.0  # RLR
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(a - math.atan2(ca - cb, d - sa + sb) + p / 2.0)
        add("RLR", t, p, _mod2pi(a - b - t + p))
    c = (6.0 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8.0  # LRL
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(-a + math.atan2(-ca + cb, d + sa - sb) + p / 2.0)
        add("LRL", t, p, _mod2pi(b - a - t + p))
    out.sort(key=lambda w: w[0])
    return out


# ----------------------------------------------------------------------------- the map
class _Clearance:
    """Signed distance (m) to everything the footprint must avoid, on geometry's node grid, and the
    disc cover of the car."""

    def __init__(self, scenario, overhang: float, ref_shift: float = 0.0) -> None:
        """``ref_shift`` (m): how far the footprint centre lies ahead of the planned reference point
        (the rear axle); the disc offsets are measured from the reference point."""
        from dnfomp_nlp.geometry import _static  # the prepared grids the exact test uses

        geo = _static(scenario)
        xmin, ymin, xmax, ymax = scenario.bounds
        sd = None
        for region in geo.regions:
            g = geo.grid_for(region)
            sd = g.sd if sd is None else np.minimum(sd, g.sd)
            x0, y0, h = g.x0, g.y0, g.h
        if sd is None:  # no polygons at all: only the bounds; a grid of the same layout
            h = max(0.5, (max(xmax - xmin, ymax - ymin) + 2 * geo.length) / 699.0)
            x0, y0 = xmin - geo.length, ymin - geo.length
            shape = (int(math.ceil((xmax - x0 + geo.length) / h)) + 1,
                     int(math.ceil((ymax - y0 + geo.length) / h)) + 1)
            sd = np.full(shape, 1e6)  # finite: the bilinear lookup subtracts neighbours
        xs = x0 + h * np.arange(sd.shape[0])
        ys = y0 + h * np.arange(sd.shape[1])
        edge = np.minimum(np.minimum(xs - xmin, xmax - xs)[:, None],
                          np.minimum(ys - ymin, ymax - ys)[None, :])
        self.sd = np.minimum(sd, edge)
        self.flat = np.ascontiguousarray(self.sd).ravel()
        self.x0, self.y0, self.h = float(x0), float(y0), float(h)
        self.inv_h = 1.0 / self.h
        self.nx, self.ny = self.sd.shape
        self.xs, self.ys = xs, ys
        length, width = geo.length, geo.width
        # n discs along the long axis whose radius reaches past the sides by at most ``overhang``
        half_span = math.sqrt((0.5 * width + overhang) ** 2 - (0.5 * width) ** 2)
        n = max(1, math.ceil(0.5 * length / half_span))
        self.offsets = (np.arange(n) + 0.5) * length / n - 0.5 * length + ref_shift
        self.radius = math.hypot(0.5 * length / n, 0.5 * width)
        self.half_width = 0.5 * width

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated signed distance at points (any shape), m (clamped to the grid)."""
        # ufunc clamps: np.clip's Python wrapper costs more than the arithmetic on these small arrays
        fx = np.minimum(np.maximum((x - self.x0) * self.inv_h, 0.0), self.nx - 1.000001)
        fy = np.minimum(np.maximum((y - self.y0) * self.inv_h, 0.0), self.ny - 1.000001)
        i = fx.astype(np.intp)
        j = fy.astype(np.intp)
        wx = fx - i
        wy = fy - j
        base = i * self.ny + j
        f = self.flat
        a = f[base] + wy * (f[base + 1] - f[base])
        b = f[base + self.ny] + wy * (f[base + self.ny + 1] - f[base + self.ny])
        return a + wx * (b - a)

    def pose_clearance(self, poses: np.ndarray) -> np.ndarray:
        """(K,) smallest disc clearance (distance minus disc radius, m) of poses (K, >=3)."""
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        px = poses[:, 0:1] + c[:, None] * self.offsets[None, :]
        py = poses[:, 1:2] + s[:, None] * self.offsets[None, :]
        return self.at(px, py).min(axis=1) - self.radius


@dataclass(frozen=True)
class _GridDistances:
    """Grid distances (m) to the goal and from the start on every ``stride``-th distance-grid node
    with room for half the car's width (inf where unreachable)."""

    to_goal: np.ndarray  # (nx, ny)
    from_start: np.ndarray  # (nx, ny)
    x0: float
    y0: float
    h: float

    def _index(self, x: float, y: float):
        i = int(round((x - self.x0) / self.h))
        j = int(round((y - self.y0) / self.h))
        if 0 <= i < self.to_goal.shape[0] and 0 <= j < self.to_goal.shape[1]:
            return i, j
        return None

    def goal_distance(self, x: float, y: float) -> float:
        ij = self._index(x, y)
        return math.inf if ij is None else float(self.to_goal[ij])

    def start_distance(self, x: float, y: float) -> float:
        ij = self._index(x, y)
        return math.inf if ij is None else float(self.from_start[ij])


def _nearest_free_node(free: np.ndarray, i: int, j: int, what: str) -> tuple[int, int]:
    i, j = min(max(i, 0), free.shape[0] - 1), min(max(j, 0), free.shape[1] - 1)
    if free[i, j]:
        return i, j
    win = np.zeros_like(free)
    win[max(0, i - 2):i + 3, max(0, j - 2):j + 3] = True
    cand = np.argwhere(free & win)
    if cand.size == 0:
        raise ValueError(f"no initial path: the {what} has no room for the car on the distance grid")
    k = int(np.argmin(np.hypot(cand[:, 0] - i, cand[:, 1] - j)))
    return int(cand[k, 0]), int(cand[k, 1])


def _grid_distances(clear: _Clearance, start_xy, goal_xy, target_h: float = 1.0) -> _GridDistances:
    """One Dijkstra (scipy) from the goal and one from the start over ~1 m nodes."""
    from dnfomp_nlp.astar import _graph

    stride = max(1, int(round(target_h / clear.h)))
    sd = clear.sd[::stride, ::stride]
    hh = clear.h * stride
    # a centre with room for the car is within half a diagonal of a node with this much room
    free = sd >= clear.half_width - hh * math.sqrt(0.5)
    graph, ids = _graph(free, hh)
    ends = []
    for what, (x, y) in (("goal", goal_xy), ("start", start_xy)):
        i, j = int(round((x - clear.x0) / hh)), int(round((y - clear.y0) / hh))
        i, j = _nearest_free_node(free, i, j, what)
        ends.append(int(ids[i, j]))
    d_nodes = dijkstra(graph, directed=True, indices=ends)
    d = np.full((2,) + free.shape, np.inf)
    d[:, free] = d_nodes
    return _GridDistances(d[0], d[1], clear.x0, clear.y0, hh)


_LAT_DIRS = 8
_UNIT8 = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


@dataclass(frozen=True)
class _Lattice:
    """Heading-aware cost-to-goal (m) on a coarse lattice: cells of ``c`` m x 8 headings."""

    dist: np.ndarray  # (nx, ny, 8), inf where the goal cannot be reached
    x0: float
    y0: float
    c: float


def _arc_offset(th0: float, th1: float, signed_radius: float) -> tuple[float, float]:
    """Displacement (m) along a forward arc from heading th0 to th1 (left turn: radius > 0)."""
    return (signed_radius * (math.sin(th1) - math.sin(th0)), -signed_radius * (math.cos(th1) - math.cos(th0)))


def _lattice_heuristic(clear: _Clearance, goal, radius: float, cell: float) -> _Lattice:
    """Cost (m) to reach the goal pose from each lattice state, driving forward with turns of
    radius ``radius`` (m): from heading k a state moves one cell straight on or along a 45 degree
    arc to heading k +- 1 (the arc's end rounded to a cell). A state is free when three points
    on the car's axis (its end discs' centres and their middle) keep half the car's width, less a
    quarter cell, from the map (distances at the nearest node of the distance grid).

    One Dijkstra from the goal state on the reversed lattice (scipy). This is what the position
    grid cannot tell: a car facing away from the goal must first find room to turn."""
    stride = max(1, int(round(cell / clear.h)))
    cell = stride * clear.h  # lattice cells on distance-grid nodes: lookups become slices
    sd = clear.sd
    nx, ny = (sd.shape[0] - 1) // stride + 1, (sd.shape[1] - 1) // stride + 1
    axis = (float(clear.offsets[0]), float(clear.offsets.mean()), float(clear.offsets[-1]))
    pad = int(math.ceil(max(abs(v) for v in axis) / clear.h)) + 1
    sdp = np.pad(sd, pad, constant_values=-1.0)
    need = clear.half_width - 0.25 * cell
    # heading-major layout, state (k, i, j) -> (k * nx + i) * ny + j: every heading's plane is contiguous
    free = np.zeros((_LAT_DIRS, nx, ny), dtype=bool)
    for k in range(_LAT_DIRS):
        th = k * math.pi / 4
        ok = np.ones((nx, ny), dtype=bool)
        for off in axis:
            si = pad + int(round(off * math.cos(th) / clear.h))
            sj = pad + int(round(off * math.sin(th) / clear.h))
            ok &= sdp[si:si + stride * nx:stride, sj:sj + stride * ny:stride] >= need
        free[k] = ok
    m = 4  # lattice padding (cells) for shifted views
    freep = np.pad(free, ((0, 0), (m, m), (m, m)))

    def shifted(di: int, dj: int, k: int) -> np.ndarray:
        """free[k, i + di, j + dj] for every (i, j) (False off the lattice)."""
        return freep[k, m + di:m + di + nx, m + dj:m + dj + ny]

    n = nx * ny * _LAT_DIRS
    plane = np.arange(nx * ny).reshape(nx, ny)
    # incoming edges of every state: 3 per state (straight on, from a left turn, from a right turn)
    preds = np.zeros((_LAT_DIRS, 3, nx, ny), dtype=np.int64)
    costs = np.zeros((_LAT_DIRS, 3, nx, ny))  # 0 = no edge (dropped below)
    for k0 in range(_LAT_DIRS):
        th0 = k0 * math.pi / 4
        di, dj = _UNIT8[k0]
        moves = [(0, k0, di, dj, 0, 0, cell * math.hypot(di, dj))]
        for slot, turn in ((1, 1), (2, -1)):
            ex, ey = _arc_offset(th0, th0 + turn * math.pi / 4, turn * radius)
            mx, my = _arc_offset(th0, th0 + turn * math.pi / 8, turn * radius)
            moves.append((slot, (k0 + turn) % _LAT_DIRS, int(round(ex / cell)), int(round(ey / cell)),
                          int(round(mx / cell)), int(round(my / cell)), radius * math.pi / 4))
        for slot, k1, di, dj, mi, mj, cost in moves:
            # (k1, i, j) is reached from (k0, i - di, j - dj) through the cell (i - di + mi, j - dj + mj)
            ok = free[k1] & shifted(-di, -dj, k0)
            if (mi, mj) != (0, 0):
                ok &= shifted(mi - di, mj - dj, k0) | shifted(mi - di, mj - dj, k1)
            preds[k1, slot] = np.where(ok, plane + (k0 * nx * ny - di * ny - dj), 0)
            costs[k1, slot] = np.where(ok, cost, 0.0)
    graph = csr_matrix((costs.transpose(0, 2, 3, 1).ravel(), preds.transpose(0, 2, 3, 1).ravel(),
                        np.arange(0, 3 * n + 1, 3)), shape=(n, n))
    graph.eliminate_zeros()  # a far weight instead would still be searched
    x0, y0 = float(clear.xs[0]), float(clear.ys[0])
    gi = int(np.clip(round((goal[0] - x0) / cell), 0, nx - 1))
    gj = int(np.clip(round((goal[1] - y0) / cell), 0, ny - 1))
    kf = (goal[2] % _TWO_PI) / (math.pi / 4)
    sources = sorted({int(math.floor(kf)) % _LAT_DIRS, int(math.ceil(kf)) % _LAT_DIRS})
    d = dijkstra(graph, directed=True, indices=[(k * nx + gi) * ny + gj for k in sources], min_only=True)
    return _Lattice(d.reshape(_LAT_DIRS, nx, ny).transpose(1, 2, 0).copy(), x0, y0, float(cell))


# ----------------------------------------------------------------------------- the search
@dataclass(frozen=True)
class _Prims:
    d: np.ndarray  # (P,) direction +1 / -1
    kappa: np.ndarray  # (P,) steering curvature, 1/m
    level: np.ndarray  # (P,) steering as a fraction of the planning curvature, signed
    end: np.ndarray  # (P, 3) end pose in the node frame
    sx: np.ndarray  # (P, Q * D) disc centres in the node frame
    sy: np.ndarray


def _step(cfg: InitialPathConfig, kappa_max: float) -> float:
    """A primitive's arc length (m): ``cfg.step``, shorter for a car that turns so sharply that a
    step at full lock would turn by more than ``cfg.max_step_turn`` rad."""
    return min(cfg.step, cfg.max_step_turn / kappa_max)


def _primitives(cfg: InitialPathConfig, kappa_max: float, offsets: np.ndarray, reverse: bool) -> _Prims:
    levels = sorted({0.0, *cfg.steering_levels, *(-v for v in cfg.steering_levels)})
    dirs = (1.0, -1.0) if reverse else (1.0,)
    step = _step(cfg, kappa_max)
    q = max(2, math.ceil(step / 0.5))
    u = step * np.arange(1, q + 1) / q
    rows = []
    for d in dirs:
        for lev in levels:
            k = lev * kappa_max
            th = d * k * u
            if abs(k) > 1e-12:
                x, y = np.sin(th) / k, (1.0 - np.cos(th)) / k
            else:
                x, y = d * u, np.zeros_like(u)
            cx = x[:, None] + np.cos(th)[:, None] * offsets[None, :]
            cy = y[:, None] + np.sin(th)[:, None] * offsets[None, :]
            rows.append((d, k, lev, (x[-1], y[-1], th[-1]), cx.ravel(), cy.ravel()))
    return _Prims(
        d=np.array([r[0] for r in rows]), kappa=np.array([r[1] for r in rows]),
        level=np.array([r[2] for r in rows]), end=np.array([r[3] for r in rows]),
        sx=np.array([r[4] for r in rows]), sy=np.array([r[5] for r in rows]),
    )


class _NoPath(Exception):
    pass


class LeadInBlockedError(ValueError):
    """The straight lead-in of :func:`initial_trajectory` collides with the static map."""


def _segments_clear(clear: _Clearance, pose, segments, need: float, chord: float, ds: float = 0.4) -> bool:
    """Do the disc samples every ``ds`` m along ``segments`` keep ``need`` m plus the chord sag clear?"""
    total = sum(seg[2] for seg in segments)
    if total <= 0:
        return True
    s = np.linspace(0.0, total, max(2, int(math.ceil(total / ds)) + 1))
    poses, kappa = _sample_path(pose, segments, s, with_kappa=True)
    return bool(np.all(clear.pose_clearance(poses) >= need + _sag(kappa, chord)))


def _heuristic_fn(grid: _GridDistances, lattice: _Lattice | None, penalty: float):
    """Cost-to-go h(x, y, theta) (m, scalar Python: cheaper than numpy for a few states): the grid
    distance, or where the lattice is given the larger of it and the lattice cost (a state the
    lattice does not reach: grid distance + ``penalty``)."""
    dist, hx0, hy0, inv_h = grid.to_goal, grid.x0, grid.y0, 1.0 / grid.h
    hnx, hny = dist.shape
    lat = lattice.dist if lattice is not None else None
    lnx, lny = (lat.shape[0], lat.shape[1]) if lat is not None else (0, 0)
    lx0, ly0, linv = (lattice.x0, lattice.y0, 1.0 / lattice.c) if lattice is not None else (0.0, 0.0, 1.0)
    bin8 = _LAT_DIRS / _TWO_PI

    def grid_h(x: float, y: float) -> float:
        # bilinear between the four nodes around (x, y) where all are reachable: a coarse grid
        # (large maps) would otherwise give plateaus of equal h that the search floods
        fx, fy = (x - hx0) * inv_h, (y - hy0) * inv_h
        i, j = int(math.floor(fx)), int(math.floor(fy))
        if not (0 <= i < hnx - 1 and 0 <= j < hny - 1):
            i, j = int(round(fx)), int(round(fy))
            return float(dist[i, j]) if 0 <= i < hnx and 0 <= j < hny else math.inf
        v00, v01, v10, v11 = dist[i, j], dist[i, j + 1], dist[i + 1, j], dist[i + 1, j + 1]
        wx, wy = fx - i, fy - j
        if v00 == math.inf or v01 == math.inf or v10 == math.inf or v11 == math.inf:
            return float(dist[i + int(wx >= 0.5), j + int(wy >= 0.5)])
        return float((1 - wx) * ((1 - wy) * v00 + wy * v01) + wx * ((1 - wy) * v10 + wy * v11))

    def h_at(x: float, y: float, th: float) -> float:
        hg = grid_h(x, y)
        if lat is None or hg == math.inf:
            return hg
        li = int(round((x - lx0) * linv))
        lj = int(round((y - ly0) * linv))
        if not (0 <= li < lnx and 0 <= lj < lny):
            return hg + penalty
        k0 = int((th % _TWO_PI) * bin8) % _LAT_DIRS
        hl = min(lat[li, lj, k0], lat[li, lj, (k0 + 1) % _LAT_DIRS])
        # a state the coarse lattice does not know (snapped into a wall, say) is not pruned, only
        # put behind the ones it knows
        return max(hg, float(hl)) if hl != math.inf else hg + penalty

    return h_at


def _search(scenario, ends, clear: _Clearance, grid: _GridDistances, lattice: _Lattice | None,
            cfg: InitialPathConfig, reverse: bool, margin: float, chord: float, budget: int,
            stats: dict | None = None):
    """Hybrid A* from the start to the goal pose: (start pose, segments) or raises _NoPath.

    Every sample keeps ``margin`` m beyond the disc cover plus the sag of an output chord of
    ``chord`` m on its arc (the verification interpolates straight between the output poses).
    After ``cfg.batch_after`` expansions, up to ``cfg.batch`` open states whose f lies within
    ``cfg.batch_slack`` m of the best are expanded together: their arcs are tested in one numpy
    pass (numpy's per-call overhead dominates the test of one state's few arcs)."""
    kappa = cfg.curvature_factor * scenario.ego.max_curvature
    radius = 1.0 / kappa
    prims = _primitives(cfg, kappa, clear.offsets, reverse)
    n_prims = prims.d.size
    start, goal = ends
    prim_sag = _sag(prims.kappa, chord)
    prim_need = margin + prim_sag
    # a start or goal closer to the map than the cover allows may still be legal (the exact test
    # decides): within a car length or so of them accept the clearance they have
    start_clear = float(clear.pose_clearance(np.array([start]))[0]) - 1e-3
    goal_clear = float(clear.pose_clearance(np.array([goal]))[0]) - 1e-3
    near_end = 1.5 * scenario.ego.length
    shot_need = min(margin, goal_clear)
    shot_pref = max(shot_need, min(cfg.clearance, goal_clear))
    h_at = _heuristic_fn(grid, lattice, cfg.lattice_penalty)
    h0 = h_at(*start)
    if not math.isfinite(h0):
        raise _NoPath("disconnected")
    w = cfg.heuristic_weight
    bins = cfg.heading_bins
    # a step must leave its cell, or the closed set stops a straight drive
    inv_cell = 1.0 / min(cfg.cell, 0.6 * _step(cfg, kappa))
    bx0, by0 = scenario.bounds[0], scenario.bounds[1]
    ncx = int(math.ceil((scenario.bounds[2] - bx0) * inv_cell)) + 4  # cells per row of the key
    bin_scale = bins / _TWO_PI

    def key(x: float, y: float, th: float) -> int:
        i = int((x - bx0) * inv_cell) + 2
        j = int((y - by0) * inv_cell) + 2
        return (j * ncx + i) * bins + int(round((th % _TWO_PI) * bin_scale)) % bins

    step = _step(cfg, kappa)
    level = prims.level.tolist()
    dirs = prims.d.tolist()
    cost_arr = step * (1.0 + cfg.steer_cost * np.abs(prims.level))
    cost_arr = cost_arr * np.where(prims.d < 0, cfg.reverse_cost, 1.0)
    cost = cost_arr.tolist()
    change = cfg.change_cost * step
    sx, sy = prims.sx.reshape(1, -1), prims.sy.reshape(1, -1)
    # per node: pose, cost so far, heuristic, closed-set key, parent, primitive that reached it
    xs, ys, ths, gs, hs = [start[0]], [start[1]], [start[2]], [0.0], [h0]
    ks, parent, prim_of = [key(*start)], [-1], [-1]
    best: dict[int, float] = {}
    closed: set[int] = set()
    heap = [(w * h0, 0)]
    expansions = 0
    since_shot, h_shot = 0, math.inf
    while heap:
        # one state at a time while the search goes well; once it has to explore, several at once
        batch = 1 if expansions < cfg.batch_after else cfg.batch
        nodes: list[int] = []
        f_first = None
        while heap and len(nodes) < batch:
            if f_first is not None and heap[0][0] > f_first + cfg.batch_slack:
                break
            f, node = heapq.heappop(heap)
            if ks[node] in closed:
                continue
            closed.add(ks[node])
            f_first = f if f_first is None else f_first
            nodes.append(node)
        if not nodes:
            continue
        expansions += len(nodes)
        if expansions > budget:
            raise _NoPath("budget")
        # an analytic Dubins curve to the exact goal pose ends the search when it is clear; tried
        # when the search gets nearer the goal than at the last try, else every few expansions
        for node in nodes:
            h_node = hs[node]
            since_shot += 1
            if h_node <= cfg.shot_distance and (h_node < h_shot - 0.5 * step or since_shot >= 8):
                since_shot, h_shot = 0, min(h_shot, h_node)
                q = (xs[node], ys[node], ths[node])
                # the preferred clearance first; the bare margin only close to the goal, so that a
                # long shot does not scrape past a corner the search could have rounded
                needs = (shot_pref, shot_need) if h_node < 2 * near_end else (shot_pref,)
                for need_shot in needs:
                    for _length, segs in dubins_words(q, goal, radius)[:2]:
                        if _segments_clear(clear, q, segs, need_shot, chord):
                            if stats is not None:
                                stats.update(expansions=expansions, states=len(xs))
                            return start, _chain(node, parent, prim_of, prims, step) + segs
        x = np.array([[xs[n]] for n in nodes])
        y = np.array([[ys[n]] for n in nodes])
        th = np.array([[ths[n]] for n in nodes])
        c, s = np.cos(th), np.sin(th)
        clr = clear.at(x + c * sx - s * sy, y + s * sx + c * sy).reshape(len(nodes), n_prims, -1)
        clr = clr.min(axis=2) - clear.radius
        floors = [min(start_clear if math.hypot(xs[n] - start[0], ys[n] - start[1]) < near_end else math.inf,
                      goal_clear if math.hypot(xs[n] - goal[0], ys[n] - goal[1]) < near_end else math.inf)
                  for n in nodes]
        need = prim_need if min(floors) == math.inf else np.minimum(prim_need, np.array(floors)[:, None])
        bi, pi = np.nonzero(clr >= need)
        if bi.size == 0:
            continue
        # less than the preferred clearance (of the output's chords, which cut inside an arc by its
        # sag) costs extra, so the path keeps off walls where it can
        spare = clr[bi, pi] - prim_sag[pi]
        tight = np.clip(1.0 - spare / cfg.clearance, 0.0, 1.0) * (cfg.clearance_cost * cost_arr[pi])
        tight = tight.tolist()
        cb, sb = c[bi, 0], s[bi, 0]
        ex = (x[bi, 0] + cb * prims.end[pi, 0] - sb * prims.end[pi, 1]).tolist()
        ey = (y[bi, 0] + sb * prims.end[pi, 0] + cb * prims.end[pi, 1]).tolist()
        eth = (th[bi, 0] + prims.end[pi, 2]).tolist()
        for m, (b, p) in enumerate(zip(bi.tolist(), pi.tolist(), strict=True)):
            node = nodes[b]
            nx_, ny_, nth = ex[m], ey[m], eth[m]
            h = h_at(nx_, ny_, nth)
            if h == math.inf:
                continue
            g = gs[node] + cost[p] + tight[m]
            pp = prim_of[node]
            if pp >= 0:
                g += change * abs(level[p] - level[pp])
                if dirs[p] != dirs[pp]:
                    g += cfg.switch_cost
            elif dirs[p] < 0:
                g += cfg.switch_cost
            k = key(nx_, ny_, nth)
            if k in closed or best.get(k, math.inf) <= g:
                continue
            best[k] = g
            xs.append(nx_)
            ys.append(ny_)
            ths.append(nth)
            gs.append(g)
            hs.append(h)
            ks.append(k)
            parent.append(node)
            prim_of.append(p)
            heapq.heappush(heap, (g + w * h, len(xs) - 1))
    raise _NoPath("exhausted")


def _chain(node, parent, prim_of, prims: _Prims, step: float) -> list:
    segs = []
    while parent[node] >= 0:
        p = prim_of[node]
        segs.append((float(prims.d[p]), float(prims.kappa[p]), step))
        node = parent[node]
    segs.reverse()
    return _merge(segs)


def _merge(segs: list) -> list:
    out: list = []
    for d, k, ell in segs:
        if out and out[-1][0] == d and out[-1][1] == k:
            out[-1] = (d, k, out[-1][2] + ell)
        else:
            out.append((d, k, ell))
    return out


# ----------------------------------------------------------------------------- shortcuts
def _shortcut(clear: _Clearance, start, segments, radius: float, need: float, chord: float,
              prefer: float, spacing: float = 2.0) -> list:
    """Greedy Dubins shortcuts between poses along each forward stretch (reversed stretches kept).

    A shortcut keeps ``need`` m beyond the disc cover (plus the chord sag), and as much as the path
    it replaces had, up to ``prefer`` m."""
    out: list = []
    pose = start
    i = 0
    while i < len(segments):
        j = i
        while j < len(segments) and segments[j][0] == segments[i][0]:
            j += 1
        stretch = segments[i:j]
        if stretch[0][0] > 0:
            out += _shortcut_stretch(clear, pose, stretch, radius, need, chord, prefer, spacing)
        else:
            out += stretch
        for d, k, ell in stretch:
            pose = _segment_end(*pose, d, k, ell)
        i = j
    return _merge(out)


def _shortcut_stretch(clear, pose, segs, radius, need, chord, prefer, spacing) -> list:
    total = sum(s[2] for s in segs)
    n = max(2, int(round(total / spacing)) + 1)
    s_way = np.linspace(0.0, total, n)
    way = _sample_path(pose, segs, s_way)
    way[0] = pose
    way[-1] = _sample_path(pose, segs, np.array([total]))[0]
    # the path's own clearance between consecutive waypoints (beyond the disc cover and the sag)
    fine = np.linspace(0.0, total, max(2, int(math.ceil(total / 0.4)) + 1))
    poses, kappa = _sample_path(pose, segs, fine, with_kappa=True)
    spare = clear.pose_clearance(poses) - _sag(kappa, chord)
    gap = np.minimum.reduceat(spare, np.searchsorted(fine, s_way[:-1], side="left"))
    out: list = []
    a = 0

    def reach(b: int):
        keep = max(need, min(prefer, float(gap[a:b].min())) - 1e-3)
        return _clear_dubins(clear, way[a], way[b], s_way[b] - s_way[a], radius, keep, chord)

    while a < n - 1:
        # the furthest waypoint reachable by a clear Dubins curve no longer than the path:
        # galloping out from the next waypoint (a probe costs in proportion to its length, so
        # short ones first), then bisection of the last gap
        best = None
        lo, hi, jump = a, n, 1
        while lo < n - 1:
            b = min(a + jump, n - 1)
            segs_ab = reach(b)
            if segs_ab is None:
                hi = b
                break
            best, lo = (b, segs_ab), b
            jump *= 2
        if best is None or best[0] < n - 1:
            while hi - lo > 1:
                mid = (lo + hi) // 2
                segs_ab = reach(mid)
                if segs_ab is None:
                    hi = mid
                else:
                    best, lo = (mid, segs_ab), mid
        if best is None:  # keep the path itself to the next waypoint
            out += _sub_segments(segs, s_way[a], s_way[a + 1])
            a += 1
        else:
            out += best[1]
            a = best[0]
    return out


def _clear_dubins(clear, qa, qb, max_length: float, radius: float, need: float, chord: float):
    """The shortest clear Dubins word from qa to qb no longer than ``max_length`` (m), or None."""
    for length, segs in dubins_words(tuple(qa), tuple(qb), radius):
        if length > max_length + 1e-6:
            return None
        if _segments_clear(clear, tuple(qa), segs, need, chord):
            return segs
    return None


def _sub_segments(segs, s0: float, s1: float) -> list:
    out = []
    acc = 0.0
    for d, k, ell in segs:
        lo, hi = max(s0, acc), min(s1, acc + ell)
        if hi > lo + 1e-12:
            out.append((d, k, hi - lo))
        acc += ell
    return out


# ----------------------------------------------------------------------------- public entry point
def initial_trajectory(scenario, n_poses: int = 100, *, reverse: bool = False, strict: bool = False,
                       config: InitialPathConfig | None = None, lead_in: float = 0.0) -> Trajectory:
    """A statically collision-free start trajectory that respects the start and goal headings.

    Leaves the start pose along its heading and arrives at the goal pose along the goal heading;
    curvature at most ``config.curvature_factor x scenario.ego.max_curvature`` (1/m) everywhere;
    forward only unless ``reverse=True`` (then reversed stretches, e.g. three-point turns, may
    appear; there the car's heading is the path tangent + pi). Static map only: bounds, static
    polygons, drivable area (moving obstacles are ignored).

    Returns a Trajectory of ``n_poses`` poses (x, y, theta of the footprint centre, t) uniform in arc
    length on the exact arcs, first and last pose exactly the start and goal, theta the exact path
    heading, t = cumulative chord length between the poses / ``ego.desired_speed`` (s), so every
    segment is driven at exactly the desired speed (as ``astar_trajectory``; for a time profile
    from a recorded start speed see :func:`time_profile`). Raises ValueError when the start or goal
    collides, when the free space does not connect them, when no forward (or, with ``reverse``,
    any) path within the curvature limit is found. When ``n_poses`` is too small for the straight
    chords between the poses to stay clear where the path turns near the map (the searches with
    the real spacing failed too), that path is returned anyway (its poses are clear; the
    verification flags the chords), or with ``strict=True`` a ValueError says so.

    lead_in (m, >= 0): the path first drives this far straight along the start heading, and the
    search starts where that ends (the shortcuts keep the straight stretch). The shortest path
    turns as early as the map allows; one that turns later is another way past moving cars (wait
    or creep in the own lane until a car on the crossing lane has passed, then turn behind it):
    see :func:`lead_in_paths`. Raises ValueError when the straight stretch collides with the map.
    """
    if isinstance(n_poses, bool) or not isinstance(n_poses, (int, np.integer)) or n_poses < 2:
        raise ValueError(f"n_poses must be an integer >= 2, got {n_poses!r}")
    for key, flag in (("reverse", reverse), ("strict", strict)):
        if not isinstance(flag, bool):
            raise ValueError(f"{key} must be True or False, got {flag!r}")
    cfg = InitialPathConfig() if config is None else config
    if not isinstance(cfg, InitialPathConfig):
        raise ValueError(f"config must be an InitialPathConfig, got {type(cfg).__name__}")
    lead = _number("lead_in", lead_in)
    if lead < 0.0:
        raise ValueError(f"lead_in must be >= 0, got {lead_in!r}")
    from dnfomp_nlp.geometry import collision_mask, collision_reasons

    st, gl = scenario.start, scenario.goal
    if lead > 0.0:
        straight = np.linspace(0.0, lead, max(2, int(math.ceil(lead / 0.25)) + 1))
        probe = np.stack([st.x + straight * math.cos(st.theta), st.y + straight * math.sin(st.theta),
                          np.full(straight.size, st.theta), np.zeros(straight.size)], axis=1)
        hit = collision_mask(scenario, probe, include_moving=False)
        if hit.any():
            raise LeadInBlockedError(f"no initial path with a lead-in of {lead:.2f} m: the straight stretch "
                             f"collides with the static map {straight[int(np.argmax(hit))]:.2f} m ahead")
    for what, p in (("start", st), ("goal", gl)):
        reasons = collision_reasons(scenario, np.array([[p.x, p.y, p.theta, 0.0]]), include_moving=False)
        if reasons:
            raise ValueError(f"no initial path: the {what} pose ({p.x:.2f}, {p.y:.2f}, {p.theta:.3f}) "
                             f"collides with the static map ({', '.join(reasons)})")
    if math.hypot(gl.x - st.x, gl.y - st.y) < 1e-6 and abs(wrap_angle(gl.theta - st.theta)) < 1e-9:
        raise ValueError("no initial path: start and goal poses coincide; nothing to plan")
    # the planned point is the kinematic model's reference, the rear axle (the footprint centre
    # when ego.rear_axle is 0, the paper's model): the curvature bound and "heading = tangent" hold
    # there; the output poses are footprint centres again
    shift = float(getattr(scenario.ego, "rear_axle", 0.0) or 0.0)
    ends = tuple((p.x - shift * math.cos(p.theta), p.y - shift * math.sin(p.theta), p.theta)
                 for p in (st, gl))
    origin = ends[0]  # the path's first pose; the search starts after the lead-in
    lead_segs = [(1.0, 0.0, lead)] if lead > 0.0 else []
    if lead_segs:
        ends = (_segment_end(*origin, *lead_segs[0]), ends[1])
    clear = _Clearance(scenario, cfg.disc_overhang, shift)
    grid = _grid_distances(clear, ends[0][:2], ends[1][:2])
    kappa = cfg.curvature_factor * scenario.ego.max_curvature
    h_start = grid.goal_distance(*ends[0][:2])
    if h_start == math.inf:
        raise ValueError(_no_path_message(scenario, "disconnected", reverse, kappa, cfg))
    # the position-only grid guides the search well while the start heading points down the grid
    # route and the goal heading along the way the route arrives; otherwise (and when a search on
    # it runs long) the heading-aware lattice is built and the search starts again on it
    lattice = None
    plain_budget = cfg.max_expansions
    if cfg.lattice_cell > 0:
        if _headings_agree(grid, ends, probe=6.0):
            plain_budget = min(cfg.max_expansions, cfg.plain_expansions)
        else:
            lattice = _lattice_heuristic(clear, ends[1], 1.0 / kappa, cfg.lattice_cell)
    n = int(n_poses)
    # the output's pose spacing the search allows for: a primitive's length first, whatever
    # n_poses is (so that the route does not depend on it), the real spacing in a rerun
    chord = _step(cfg, kappa)
    first = None
    loose = None  # the first path found, for strict=False
    attempt = 0
    margins = (cfg.margin, cfg.margin, cfg.margin + cfg.retry_margin)
    while attempt < len(margins):
        margin = margins[attempt]
        budget = plain_budget if lattice is None else cfg.max_expansions
        if attempt > 0:  # a rerun for wide pose spacing: a path exists, do not search for long
            budget = min(budget, cfg.plain_expansions)
        try:
            start, segs = _search(scenario, ends, clear, grid, lattice, cfg, reverse, margin, chord, budget)
        except _NoPath as why:
            if lattice is None and cfg.lattice_cell > 0 and str(why) == "budget":
                lattice = _lattice_heuristic(clear, ends[1], 1.0 / kappa, cfg.lattice_cell)
                continue
            if attempt == 0:
                raise ValueError(_no_path_message(scenario, str(why), reverse, kappa, cfg)) from None
            attempt += 1
            continue
        # the real pose spacing is known now; the shortcut keeps the chords' sag clear with it
        chord = max(chord, (lead + sum(seg[2] for seg in segs)) / (n - 1))
        candidates = [segs]
        if cfg.shortcut:
            candidates.insert(0, _shortcut(clear, start, segs, 1.0 / kappa, margin, chord, cfg.clearance))
        for cand in candidates:
            traj = _to_trajectory(scenario, origin, _merge(lead_segs + cand), n, shift)
            # the verdict of check_trajectory(include_moving=False): the same dense poses, without
            # the clearance distances it also reports
            dense = traj.densified(max_ds=0.25, max_dt=0.05).poses
            hit = collision_mask(scenario, dense, include_moving=False)
            if not hit.any():
                return traj
            first = dense[int(np.argmax(hit))]
            loose = traj if loose is None else loose
        chord *= 1.05
        attempt += 1
    if not strict and loose is not None:
        return loose
    where = f" (first at x = {first[0]:.1f}, y = {first[1]:.1f})" if first is not None else ""
    raise ValueError(
        f"no initial path with {n_poses} poses in scenario {scenario.name!r}: the path found is clear, but "
        f"the straight chords between its poses collide{where}; use more poses"
    )


#: the straight lead-ins (m) :func:`lead_in_paths` tries, shortest first, doubling from under half a
#: car length to about two car lengths (a car that waits to turn across a lane waits a car length or
#: so short of the turn: USA_Peach-4_8_T-1, the case this was built on, needs 3 m, so 4 m here);
#: three, because each is a Hybrid A* search and a speed profile (0.1-0.3 s on a city map)
LEAD_INS = (2.0, 4.0, 8.0)
#: a base path that stays this close (m) to the start heading's line already has that lead-in
_STRAIGHT_TOL = 0.05


def straight_length(path: Trajectory, tol: float = _STRAIGHT_TOL) -> float:
    """How far (m of arc length) ``path`` drives along its start heading's line, within ``tol`` m."""
    dx, dy = path.x - path.x[0], path.y - path.y[0]
    off = np.abs(-math.sin(path.theta[0]) * dx + math.cos(path.theta[0]) * dy)
    bad = np.flatnonzero((off > tol) | (np.abs(wrap_angle(path.theta - path.theta[0])) > 1e-3))
    s = path.arclength
    return float(s[-1] if bad.size == 0 else s[max(int(bad[0]) - 1, 0)])


def lead_in_paths(scenario, n_poses: int = 100, lengths=LEAD_INS, base: Trajectory | None = None,
                  config: InitialPathConfig | None = None):
    """Initial paths that turn later: ``(lead_in, Trajectory)`` for each lead-in in ``lengths`` (m,
    ascending), :func:`initial_trajectory` with that ``lead_in``, generated lazily.

    base: the path without a lead-in (:func:`initial_trajectory`'s). A lead-in it already drives
    straight is skipped (the path would be the same), and so is a lead-in path longer than it by
    more than its lead-in (a detour, e.g. a loop back to a goal the straight drove past, not a
    turn taken later). A lead-in whose straight stretch collides with the map ends the sequence (a
    longer one would collide too); one from whose end no path is found is skipped. Static map
    only, like :func:`initial_trajectory`; the caller times the paths against the moving cars.
    """
    if base is not None and not isinstance(base, Trajectory):
        raise TypeError(f"base must be a Trajectory or None, got {type(base).__name__}")
    leads = [_positive_number("lengths", v) for v in lengths]
    if any(b <= a for a, b in zip(leads, leads[1:], strict=False)):
        raise ValueError(f"lengths must increase, got {tuple(lengths)!r}")
    done = 0.0 if base is None else straight_length(base)
    limit = math.inf if base is None else float(base.arclength[-1])

    def paths():
        for lead in leads:
            if lead <= done:
                continue
            try:
                path = initial_trajectory(scenario, n_poses, config=config, lead_in=lead)
            except LeadInBlockedError:
                return
            except ValueError:
                continue
            if path.arclength[-1] > limit + lead:
                continue
            yield lead, path

    return paths()


def _headings_agree(grid: _GridDistances, ends, probe: float) -> bool:
    """Does driving ``probe`` m along the start heading bring the car nearer the goal, and does the
    goal heading point away from the start (arriving along it comes from nearer the start)?
    ``ends``: the start and goal (x, y, theta); distances on the position grid, m."""
    (sx, sy, sth), (gx, gy, gth) = ends
    h0 = grid.goal_distance(sx, sy)
    h1 = grid.goal_distance(sx + probe * math.cos(sth), sy + probe * math.sin(sth))
    g0 = grid.start_distance(gx, gy)
    g1 = grid.start_distance(gx - probe * math.cos(gth), gy - probe * math.sin(gth))
    return h1 < h0 - 0.5 * probe and g1 < g0 - 0.5 * probe


def _no_path_message(scenario, why: str, reverse: bool, kappa: float, cfg: InitialPathConfig) -> str:
    st, gl = scenario.start, scenario.goal
    head = (f"no initial path from start ({st.x:.1f}, {st.y:.1f}, {st.theta:.2f} rad) to goal "
            f"({gl.x:.1f}, {gl.y:.1f}, {gl.theta:.2f} rad) in scenario {scenario.name!r}: ")
    if why == "disconnected":
        return head + "the free space (room for half the car's width) does not connect them"
    kind = "path (forward or reverse)" if reverse else "forward path"
    tail = "" if reverse else "; reverse=True allows reversing (three-point turns)"
    if why == "budget":
        return head + (f"no {kind} within curvature {kappa:.3f} 1/m found in {cfg.max_expansions} "
                       f"search expansions{tail}")
    return head + f"no {kind} within curvature {kappa:.3f} 1/m exists at this resolution{tail}"


def _to_trajectory(scenario, start, segs, n: int, shift: float = 0.0) -> Trajectory:
    """``n`` poses uniform in arc length of the planned (reference-point) path, as footprint
    centres ``shift`` m ahead of it; times from the chords between the centres."""
    total = sum(seg[2] for seg in segs)
    s = np.linspace(0.0, total, n)
    p = _sample_path(start, segs, s)
    p[:, 0] += shift * np.cos(p[:, 2])
    p[:, 1] += shift * np.sin(p[:, 2])
    st, gl = scenario.start, scenario.goal
    p[0] = (st.x, st.y, st.theta)
    # the last heading on the branch of the path's own heading, so theta stays continuous
    p[-1] = (gl.x, gl.y, p[-1, 2] + wrap_angle(gl.theta - p[-1, 2]))
    # times from the chords between the poses, as astar_trajectory: each segment is driven at
    # exactly the desired speed as the optimiser measures it
    chords = cumulative_arclength(p[:, 0], p[:, 1])
    return Trajectory(p[:, 0], p[:, 1], p[:, 2], chords / scenario.ego.desired_speed)
