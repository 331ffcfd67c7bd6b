"""The scenario model: map, restricted zones, drivable area, ego car, start/goal, moving obstacles.

Units everywhere: metres, radians, seconds, m/s. A pose of the ego or of an obstacle is the centre
of its rectangle with the heading of its long side.

JSON shape (``Scenario.to_dict`` / ``Scenario.from_dict``)::

    {"name": str, "bounds": [xmin, ymin, xmax, ymax],
     "static_obstacles": [[[x, y], ...], ...],
     "drivable": [[[x, y], ...], ...],            # optional; omitted when None
     "ego": {"length", "width", "wheelbase", "max_curvature", "desired_speed"},
     "start": {"x", "y", "theta"}, "goal": {"x", "y", "theta"},
     "moving_obstacles": [{"length", "width", "trajectory": {"t": [...], "x": [...], "y": [...],
                                                          "theta": [...]}}]}
"""

from __future__ import annotations

import json
import math
import weakref
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from formulations.problem import Problem
from formulations.se2 import wrap_angle


def _finite(name: str, value) -> float:
    # strict: a bool or a numeric string is a typo in a scenario file, not a number
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _number_array(name: str, values) -> np.ndarray:
    """A float array from numbers only: bools and strings (which numpy would convert) are refused."""
    if isinstance(values, np.ndarray) and values.dtype.kind in "iuf":
        return values.astype(float)
    if isinstance(values, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{name} must be numbers, got {type(values).__name__} {values!r}")
    if isinstance(values, (list, tuple, np.ndarray)):
        items = [_number_array(name, v) if not _is_number(v) else float(v) for v in values]
        try:
            return np.array(items, dtype=float)
        except ValueError:
            raise ValueError(f"{name} must be a regular array of numbers") from None
    if _is_number(values):
        return np.array(float(values))
    raise ValueError(f"{name} must be numbers, got {type(values).__name__} {values!r}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _positive(name: str, value) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return v


def _check_keys(name: str, d, required: set[str], optional: frozenset[str] = frozenset()) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{name} must be an object with keys {sorted(required)}, got {type(d).__name__}")
    unknown = set(d) - required - optional
    if unknown:
        raise ValueError(f"{name} has unknown keys {sorted(unknown)}; allowed: {sorted(required | optional)}")
    missing = required - set(d)
    if missing:
        raise ValueError(f"{name} is missing keys {sorted(missing)}")


#: polygons this module has checked, by id (entries vanish with their arrays): a scenario derived from
#: another (``with_moving_obstacles``, a grown ego) shares its read-only polygon arrays, and checking
#: them again was 2-3 ms of every replan (np.allclose and np.roll on 26 small arrays)
_CHECKED: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def _polygon(name: str, pts) -> np.ndarray:
    """``pts`` checked as a polygon: (M, 2) finite float64, M >= 3 distinct points (a repeated closing
    point dropped), non-zero area; a read-only array. An array this function returned before is
    returned as it is."""
    if isinstance(pts, np.ndarray) and _CHECKED.get(id(pts)) is pts:
        return pts
    arr = _number_array(name, pts)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must be a list of [x, y] points, got shape {arr.shape}")
    if arr.shape[0] >= 2 and np.allclose(arr[0], arr[-1]):
        arr = arr[:-1]  # a closing point repeating the first one carries no information
    if arr.shape[0] < 3:
        raise ValueError(f"{name} needs at least 3 distinct points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite coordinates")
    area2 = np.sum(arr[:, 0] * np.roll(arr[:, 1], -1) - np.roll(arr[:, 0], -1) * arr[:, 1])
    if abs(area2) <= 1e-12:
        raise ValueError(f"{name} has zero area")
    arr.setflags(write=False)
    _CHECKED[id(arr)] = arr
    return arr


@dataclass(frozen=True)
class EgoSpec:
    """The ego car.

    length, width: footprint rectangle (m); a pose is the footprint centre with the heading of its long
    side. wheelbase (m). max_curvature (1/m): the steering limit, tan(max steering angle) / wheelbase.
    desired_speed (m/s): the cruise speed v_e (a speed limit for the NLP). rear_axle (m): how far the
    rear axle, the reference point of the kinematic single-track model, sits behind the footprint
    centre; the non-holonomic constraint holds there. 0 is the paper's model (the footprint centre
    moves along its heading). max_steering_rate (rad/s): bound on the steering angle's rate, or None
    (unbounded, the paper). max_lateral_accel (m/s^2): bound on the lateral acceleration kappa v^2,
    or None (unbounded, the paper). vehicle_type: the CommonRoad vehicle type id the parameters come from
    (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon), or None.
    """

    length: float = 4.9
    width: float = 1.9
    wheelbase: float = 2.9
    max_curvature: float = 0.2
    desired_speed: float = 40.0 / 3.6
    rear_axle: float = 0.0
    max_steering_rate: float | None = None
    max_lateral_accel: float | None = None
    vehicle_type: int | None = None

    def __post_init__(self) -> None:
        for key in ("length", "width", "wheelbase", "max_curvature", "desired_speed"):
            object.__setattr__(self, key, _positive(f"ego.{key}", getattr(self, key)))
        for key, (hi, unit) in _EGO_PLAUSIBLE.items():
            if getattr(self, key) > hi:
                raise ValueError(f"ego.{key} must be in (0, {hi:g}] {unit}, got {getattr(self, key)!r}")
        rear = _finite("ego.rear_axle", self.rear_axle)
        if not 0.0 <= rear <= 0.5 * self.length:
            raise ValueError(f"ego.rear_axle must be in [0, length / 2] m, got {self.rear_axle!r}")
        object.__setattr__(self, "rear_axle", rear)
        if self.max_steering_rate is not None:
            object.__setattr__(
                self, "max_steering_rate", _positive("ego.max_steering_rate", self.max_steering_rate)
            )
        if self.max_lateral_accel is not None:
            object.__setattr__(
                self, "max_lateral_accel", _positive("ego.max_lateral_accel", self.max_lateral_accel)
            )
        if self.vehicle_type is not None and (
            not isinstance(self.vehicle_type, (int, np.integer)) or isinstance(self.vehicle_type, bool)
            or self.vehicle_type < 1
        ):
            raise ValueError(f"ego.vehicle_type must be a positive integer or None, got {self.vehicle_type!r}"
                             )

    @property
    def max_curvature_rate(self) -> float | None:
        """Bound on d(curvature)/dt (1/(m s)) implied by the steering-rate limit, or None.

        curvature = tan(delta) / wheelbase, so d curvature / dt = delta' / (wheelbase cos^2 delta);
        bounding it by max_steering_rate / wheelbase is conservative: it implies |delta'| <= rate cos^2.
        """
        if self.max_steering_rate is None:
            return None
        return self.max_steering_rate / self.wheelbase

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name in _EGO_REQUIRED or getattr(self, f.name) != f.default}

    @classmethod
    def from_dict(cls, d: dict) -> EgoSpec:
        _check_keys("ego", d, _EGO_REQUIRED, frozenset(f.name for f in fields(cls)) - _EGO_REQUIRED)
        return cls(**d)


_EGO_REQUIRED = frozenset({"length", "width", "wheelbase", "max_curvature", "desired_speed"})
#: plausible upper bounds of a road vehicle (a value beyond is a unit mistake, not a car): sizes of a
#: long truck, a turning radius of 0.5 m, 250 km/h
_EGO_PLAUSIBLE = {"length": (30.0, "m"), "width": (5.0, "m"), "wheelbase": (20.0, "m"),
                  "max_curvature": (2.0, "1/m"), "desired_speed": (70.0, "m/s")}


@dataclass(frozen=True)
class StartGoalPose:
    """A pose of the ego's footprint centre: x, y (m), theta (rad); for the start optionally the
    recorded speed v (m/s, >= 0) at t = 0, which the plan then starts with (None: free, the paper)."""

    x: float
    y: float
    theta: float
    v: float | None = None

    def __post_init__(self) -> None:
        for key in ("x", "y", "theta"):
            object.__setattr__(self, key, _finite(key, getattr(self, key)))
        if self.v is not None:
            v = _finite("v", self.v)
            if v < 0.0:
                raise ValueError(f"v must be a speed >= 0 m/s, got {self.v!r}")
            object.__setattr__(self, "v", v)

    def to_dict(self) -> dict:
        d = {"x": self.x, "y": self.y, "theta": self.theta}
        if self.v is not None:
            d["v"] = self.v
        return d

    @classmethod
    def from_dict(cls, d: dict, name: str = "pose") -> StartGoalPose:
        _check_keys(name, d, {"x", "y", "theta"}, frozenset({"v"}))
        try:
            return cls(**d)
        except ValueError as err:
            raise ValueError(f"{name}.{err}") from None

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


def _interval(name: str, value, lo_min: float = -math.inf) -> tuple[float, float] | None:
    if value is None:
        return None
    items = _as_list(name, value)
    if len(items) != 2:
        raise ValueError(f"{name} must be [low, high], got {value!r}")
    lo, hi = (_finite(f"{name}[{i}]", v) for i, v in enumerate(items))
    if not lo_min <= lo <= hi:
        raise ValueError(f"{name} must satisfy {lo_min} <= low <= high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class GoalRegion:
    """Where and when the plan may end, around the scenario's goal pose.

    The final pose's centre must lie in the box of half extents ``half_length`` x ``half_width`` (m)
    around the goal position, aligned with the goal heading, and its heading within
    ``heading_tolerance`` (rad) of the goal heading; all 0 (the default) fix the final pose exactly,
    as the paper. time: (lo, hi) window for the arrival time (s), None = free. speed: (lo, hi) for the
    speed of the last segment (m/s), None = free. JSON: ``"goal_region": {"half_length", "half_width",
    "heading_tolerance", "time": [lo, hi] | null, "speed": [lo, hi] | null}`` (every key optional).
    """

    half_length: float = 0.0
    half_width: float = 0.0
    heading_tolerance: float = 0.0
    time: tuple[float, float] | None = None
    speed: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for key in ("half_length", "half_width", "heading_tolerance"):
            v = _finite(f"goal_region.{key}", getattr(self, key))
            if v < 0.0:
                raise ValueError(f"goal_region.{key} must be >= 0, got {v!r}")
            object.__setattr__(self, key, v)
        if self.heading_tolerance > math.pi:
            raise ValueError(f"goal_region.heading_tolerance must be at most pi, got {self.heading_tolerance}"
                             )
        object.__setattr__(self, "time", _interval("goal_region.time", self.time, 0.0))
        object.__setattr__(self, "speed", _interval("goal_region.speed", self.speed, 0.0))
        if self.time is not None and self.time[1] <= 0.0:
            raise ValueError(f"goal_region.time must end after t = 0, got {list(self.time)}")

    @property
    def is_point(self) -> bool:
        """True when the final pose is fixed (no position or heading tolerance)."""
        return self.half_length == 0.0 and self.half_width == 0.0 and self.heading_tolerance == 0.0

    def to_dict(self) -> dict:
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v != f.default:
                d[f.name] = list(v) if isinstance(v, tuple) else v
        return d

    @classmethod
    def from_dict(cls, d: dict) -> GoalRegion:
        _check_keys("goal_region", d, set(), frozenset(f.name for f in fields(cls)))
        return cls(**d)


@dataclass(frozen=True, eq=False)
class MovingObstacle:
    """A rectangle (length, width in m) following timed samples t (s), x, y (m), theta (rad).

    Between samples the pose is interpolated linearly (heading the short way); before the first
    and after the last sample ``pose_at`` holds that pose. ``existence`` (t0, t1) in s: the obstacle
    is in the world only for t0 <= t <= t1 (CommonRoad: the time steps it has a state); the default
    (-inf, inf) means always (it waits at its first pose and stays at its last one).
    """

    length: float
    width: float
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    existence: tuple[float, float] = (-math.inf, math.inf)

    def __post_init__(self) -> None:
        object.__setattr__(self, "length", _positive("moving obstacle length", self.length))
        object.__setattr__(self, "width", _positive("moving obstacle width", self.width))
        arrays = {}
        for key in ("t", "x", "y", "theta"):
            arr = _number_array(f"moving obstacle trajectory.{key}", getattr(self, key))
            if arr.ndim != 1 or arr.size < 1:
                raise ValueError(f"moving obstacle trajectory.{key} must be a non-empty 1-D list")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"moving obstacle trajectory.{key} contains non-finite values")
            arrays[key] = arr
        n = arrays["t"].size
        for key, arr in arrays.items():
            if arr.size != n:
                raise ValueError(f"moving obstacle trajectory.{key} has {arr.size} samples, t has {n}")
        if np.any(np.diff(arrays["t"]) <= 0.0):
            raise ValueError("moving obstacle trajectory.t must be strictly increasing")
        for key, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)
        unwrapped = np.unwrap(arrays["theta"])
        unwrapped.setflags(write=False)
        object.__setattr__(self, "_theta_unwrapped", unwrapped)
        ex = _as_list("moving obstacle existence", self.existence)
        if len(ex) != 2:
            raise ValueError(f"moving obstacle existence must be (t0, t1), got {self.existence!r}")
        t0, t1 = (float(v) if _is_number(v) else math.nan for v in ex)
        if math.isnan(t0) or math.isnan(t1) or not t0 <= t1:
            raise ValueError(f"moving obstacle existence must be numbers t0 <= t1 (s), got {self.existence!r}"
                             )
        object.__setattr__(self, "existence", (t0, t1))

    def pose_at(self, t) -> np.ndarray:
        """Poses (K, 3) x, y, theta at times ``t`` (K,), s (held at the ends; see ``exists_at``)."""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack(
            [
                np.interp(tq, self.t, self.x),
                np.interp(tq, self.t, self.y),
                wrap_angle(np.interp(tq, self.t, self._theta_unwrapped)),
            ],
            axis=1,
        )

    def exists_at(self, t) -> np.ndarray:
        """(K,) bool: is the obstacle in the world at times ``t`` (K,), s?"""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        return (tq >= self.existence[0]) & (tq <= self.existence[1])

    @property
    def always(self) -> bool:
        """True when the obstacle exists at every time."""
        return self.existence == (-math.inf, math.inf)

    def to_dict(self) -> dict:
        d = {
            "length": self.length,
            "width": self.width,
            "trajectory": {k: getattr(self, k).tolist() for k in ("t", "x", "y", "theta")},
        }
        if not self.always:  # JSON has no infinity: an open end is null
            d["existence"] = [v if math.isfinite(v) else None for v in self.existence]
        return d

    @classmethod
    def from_dict(cls, d: dict, name: str = "moving_obstacles[i]") -> MovingObstacle:
        _check_keys(name, d, {"length", "width", "trajectory"}, frozenset({"existence"}))
        _check_keys(f"{name}.trajectory", d["trajectory"], {"t", "x", "y", "theta"})
        tr = d["trajectory"]
        ex = d.get("existence", [None, None])
        if not isinstance(ex, list) or len(ex) != 2:
            raise ValueError(f"{name}.existence must be [t0 | null, t1 | null], got {ex!r}")
        ex = (-math.inf if ex[0] is None else ex[0], math.inf if ex[1] is None else ex[1])
        try:
            return cls(d["length"], d["width"], tr["t"], tr["x"], tr["y"], tr["theta"], ex)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None


#: largest map side (m): the distance grids and the A* grid are sized by the map
MAX_MAP_EXTENT = 10_000.0

_SCENARIO_KEYS = {"name", "bounds", "static_obstacles", "ego", "start", "goal", "moving_obstacles"}
_SCENARIO_OPTIONAL = frozenset({"drivable", "goal_region", "time_step", "source"})


@dataclass(frozen=True, eq=False)
class Scenario:
    """A planning problem.

    name: label. bounds: (xmin, ymin, xmax, ymax), m; everything outside is restricted.
    static_obstacles: tuple of (M_i, 2) polygons (restricted zones, convex or not).
    drivable: tuple of (M_i, 2) polygons or None; when given the ego footprint must lie inside their
    union. ego: EgoSpec. start: pose at t = 0 (with the recorded speed ``start.v`` when known).
    goal: the target pose; goal_region: how far from it the plan may end, and when (default: exactly
    there, at a free time). moving_obstacles: tuple of MovingObstacle. time_step: the time grid of
    the scenario's source (s; CommonRoad's dt), on which exported plans are sampled, or None.
    source: where the scenario came from, for tools that need the original (a CommonRoad file path,
    ``"<path>#<planning problem id>"``), or None.

    Construction checks the data (types, shapes, ranges; a ValueError names the offending field);
    whether the start and goal are free of collisions is a question for the geometry
    (``dnfomp_nlp.geometry.check_scenario``), which ``plan()`` and the loaders ask before any work.
    Instances are immutable and hold no derived state: the geometry caches its prepared data by the
    static map's content (``geometry.static_key``).
    """

    name: str
    bounds: tuple
    static_obstacles: tuple
    drivable: tuple | None
    ego: EgoSpec
    start: StartGoalPose
    goal: StartGoalPose
    moving_obstacles: tuple = ()
    goal_region: GoalRegion = GoalRegion()
    time_step: float | None = None
    source: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        b = tuple(_finite(f"bounds[{i}]", v) for i, v in enumerate(_as_list("bounds", self.bounds)))
        if len(b) != 4:
            raise ValueError(f"bounds must be [xmin, ymin, xmax, ymax], got {len(b)} numbers")
        if not (b[2] > b[0] and b[3] > b[1]):
            raise ValueError(f"bounds must satisfy xmax > xmin and ymax > ymin, got {list(b)}")
        extent = max(b[2] - b[0], b[3] - b[1])
        if extent > MAX_MAP_EXTENT:
            raise ValueError(
                f"bounds span {extent:.0f} m; at most {MAX_MAP_EXTENT:.0f} m is supported "
                "(the distance grids and the A* grid are sized by the map)"
            )
        object.__setattr__(self, "bounds", b)
        statics = tuple(
            _polygon(f"static_obstacles[{i}]", p)
            for i, p in enumerate(_as_list("static_obstacles", self.static_obstacles))
        )
        object.__setattr__(self, "static_obstacles", statics)
        if self.drivable is not None:
            driv = tuple(
                _polygon(f"drivable[{i}]", p) for i, p in enumerate(_as_list("drivable", self.drivable))
            )
            if not driv:
                raise ValueError("drivable must be None (no restriction) or a non-empty list of polygons")
            object.__setattr__(self, "drivable", driv)
        if not isinstance(self.ego, EgoSpec):
            raise ValueError(f"ego must be an EgoSpec, got {type(self.ego).__name__}")
        for key in ("start", "goal"):
            if not isinstance(getattr(self, key), StartGoalPose):
                raise ValueError(f"{key} must be a StartGoalPose, got {type(getattr(self, key)).__name__}")
        if self.goal.v is not None:
            raise ValueError("goal.v is not used: give the arrival speed as goal_region.speed = [low, high]")
        if not isinstance(self.goal_region, GoalRegion):
            raise ValueError(f"goal_region must be a GoalRegion, got {type(self.goal_region).__name__}")
        if self.time_step is not None:
            object.__setattr__(self, "time_step", _positive("time_step", self.time_step))
        if self.source is not None and not isinstance(self.source, str):
            raise ValueError(f"source must be a string or None, got {type(self.source).__name__}")
        movers = tuple(_as_list("moving_obstacles", self.moving_obstacles))
        for i, m in enumerate(movers):
            if not isinstance(m, MovingObstacle):
                raise ValueError(f"moving_obstacles[{i}] must be a MovingObstacle, got {type(m).__name__}")
        object.__setattr__(self, "moving_obstacles", movers)

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        """JSON-ready dict in the shape documented at the top of this module."""
        d = {
            "name": self.name,
            "bounds": list(self.bounds),
            "static_obstacles": [p.tolist() for p in self.static_obstacles],
        }
        if self.drivable is not None:
            d["drivable"] = [p.tolist() for p in self.drivable]
        d.update(
            ego=self.ego.to_dict(),
            start=self.start.to_dict(),
            goal=self.goal.to_dict(),
            moving_obstacles=[m.to_dict() for m in self.moving_obstacles],
        )
        if self.goal_region != GoalRegion():
            d["goal_region"] = self.goal_region.to_dict()
        if self.time_step is not None:
            d["time_step"] = self.time_step
        if self.source is not None:
            d["source"] = self.source
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        """Parse and validate the JSON shape; unknown or missing keys raise ValueError."""
        _check_keys("scenario", d, _SCENARIO_KEYS, _SCENARIO_OPTIONAL)
        movers = tuple(
            MovingObstacle.from_dict(m, f"moving_obstacles[{i}]")
            for i, m in enumerate(_as_list("moving_obstacles", d["moving_obstacles"]))
        )
        return cls(
            name=d["name"],
            bounds=d["bounds"],
            static_obstacles=d["static_obstacles"],
            drivable=d.get("drivable"),
            ego=EgoSpec.from_dict(d["ego"]),
            start=StartGoalPose.from_dict(d["start"], "start"),
            goal=StartGoalPose.from_dict(d["goal"], "goal"),
            moving_obstacles=movers,
            goal_region=GoalRegion.from_dict(d["goal_region"]) if "goal_region" in d else GoalRegion(),
            time_step=d.get("time_step"),
            source=d.get("source"),
        )

    # ----------------------------------------------------------------- derived
    def horizon_hint(self) -> float:
        """A generous time horizon for a plan, s.

        max(2 x straight start-goal distance / desired speed, last sample time of any moving
        obstacle, end of the goal time window, 1 s). The factor 2 covers a road route up to twice the
        straight distance (an L-shaped route is at most sqrt(2) times) at desired speed, or waiting.
        """
        d = math.hypot(self.goal.x - self.start.x, self.goal.y - self.start.y)
        t_last = max((float(m.t[-1]) for m in self.moving_obstacles), default=0.0)
        window = self.goal_region.time
        t_goal = window[1] if window is not None and math.isfinite(window[1]) else 0.0
        return max(2.0 * d / self.ego.desired_speed, t_last, t_goal, 1.0)

    def without_moving_obstacles(self) -> Scenario:
        """The same scenario with no moving obstacles (the static problem)."""
        return self.with_moving_obstacles(())

    def with_moving_obstacles(self, obstacles) -> Scenario:
        """The same scenario with ``obstacles`` (iterable of MovingObstacle) as its moving obstacles."""
        return replace(self, moving_obstacles=tuple(obstacles))


def _as_list(name: str, value) -> list:
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be a list, got {type(value).__name__}")
    return list(value)


def builtin_scenarios() -> dict:
    """Every built-in scenario by name: the paper's city maps (``scenarios.SCENARIOS``), then the traffic
    cases (``traffic.TRAFFIC_CASES``); values are functions returning the Scenario."""
    from dnfomp_nlp.scenarios import SCENARIOS  # these build Scenario objects: import late
    from dnfomp_nlp.traffic import TRAFFIC_CASES

    return {**SCENARIOS, **TRAFFIC_CASES}


def load_scenario(name_or_path) -> Scenario:
    """A built-in scenario by name (see :func:`builtin_scenarios`), a ``.json`` file, or a
    CommonRoad ``.xml`` file (through ``dnfomp_nlp.commonroad.load_commonroad``)."""
    builtin = builtin_scenarios()
    key = str(name_or_path)
    if key in builtin:
        return builtin[key]()
    path = Path(key)
    suffix = path.suffix.lower()
    if suffix == ".json":
        if not path.is_file():
            raise ValueError(f"scenario file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"scenario file {path} is not valid JSON: {err}") from None
        from dnfomp_nlp.geometry import check_scenario

        return check_scenario(Scenario.from_dict(data))
    if suffix == ".xml":
        from dnfomp_nlp.commonroad import load_commonroad

        return load_commonroad(path)
    raise ValueError(
        f"unknown scenario {key!r}: use a built-in name ({', '.join(builtin)}), "
        "a .json file or a CommonRoad .xml file"
    )


def save_scenario(scenario: Scenario, path) -> Path:
    """Write ``scenario.to_dict()`` as JSON to ``path``; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(scenario.to_dict(), indent=1))
    return path


def problem_from_scenario(
    scenario: Scenario,
    n_poses: int = 100,
    start: tuple[float, float, float] | None = None,
    start_speed: float | None = None,
    t0: float = 0.0,
) -> Problem:
    """The solver-facing problem (plain numbers) of ``scenario``.

    start, start_speed: plan from this pose (x m, y m, theta rad) and speed (m/s) instead of the
    scenario's (receding-horizon replanning); with ``start`` given and ``start_speed`` None the speed
    is free. t0: the new start's time on the scenario's clock (s): the goal time window moves by it.
    """
    s, g, region, ego = scenario.start, scenario.goal, scenario.goal_region, scenario.ego
    window = None
    if region.time is not None:
        lo, hi = region.time[0] - t0, region.time[1] - t0
        if hi <= 0.0:
            raise ValueError(f"the goal time window {list(region.time)} s has passed at t0 = {t0} s")
        window = (max(lo, 0.0), hi)
    return Problem(
        start=start if start is not None else (s.x, s.y, s.theta),
        goal=(g.x, g.y, g.theta),
        desired_speed=ego.desired_speed,
        max_curvature=ego.max_curvature,
        bounds=tuple(scenario.bounds),
        n_poses=n_poses,
        start_speed=start_speed if start is not None else s.v,
        goal_box=(region.half_length, region.half_width, region.heading_tolerance),
        time_window=window,
        speed_window=region.speed,
        rear_axle=ego.rear_axle,
        max_curvature_rate=ego.max_curvature_rate,
        max_lateral_accel=ego.max_lateral_accel,
        t0=t0,
    )
