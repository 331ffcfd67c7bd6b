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
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from dnfomp_nlp.trajectory import wrap_angle
from formulations.problem import Problem


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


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


def _polygon(name: str, pts) -> np.ndarray:
    try:
        arr = np.array(pts, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of [x, y] points") from None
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
    return arr


@dataclass(frozen=True)
class EgoSpec:
    """The ego car: rectangle length/width (m), wheelbase (m), max curvature (1/m), desired speed (m/s)."""

    length: float = 4.9
    width: float = 1.9
    wheelbase: float = 2.9
    max_curvature: float = 0.2
    desired_speed: float = 40.0 / 3.6

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _positive(f"ego.{f.name}", getattr(self, f.name)))

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> EgoSpec:
        _check_keys("ego", d, {f.name for f in fields(cls)})
        return cls(**d)


@dataclass(frozen=True)
class StartGoalPose:
    """A pose of the ego centre: x, y (m), theta (rad)."""

    x: float
    y: float
    theta: float

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _finite(f.name, getattr(self, f.name)))

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "theta": self.theta}

    @classmethod
    def from_dict(cls, d: dict, name: str = "pose") -> StartGoalPose:
        _check_keys(name, d, {"x", "y", "theta"})
        try:
            return cls(**d)
        except ValueError as err:
            raise ValueError(f"{name}.{err}") from None

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


@dataclass(frozen=True, eq=False)
class MovingObstacle:
    """A rectangle (length, width in m) following timed samples t (s), x, y (m), theta (rad).

    Between samples the pose is interpolated linearly (heading the short way); before the first
    and after the last sample the obstacle holds that pose.
    """

    length: float
    width: float
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "length", _positive("moving obstacle length", self.length))
        object.__setattr__(self, "width", _positive("moving obstacle width", self.width))
        arrays = {}
        for key in ("t", "x", "y", "theta"):
            try:
                arr = np.array(getattr(self, key), dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"moving obstacle trajectory.{key} must be a list of numbers") from None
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

    def pose_at(self, t) -> np.ndarray:
        """Poses (K, 3) x, y, theta at times ``t`` (K,), s."""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack(
            [
                np.interp(tq, self.t, self.x),
                np.interp(tq, self.t, self.y),
                wrap_angle(np.interp(tq, self.t, self._theta_unwrapped)),
            ],
            axis=1,
        )

    def to_dict(self) -> dict:
        return {
            "length": self.length,
            "width": self.width,
            "trajectory": {k: getattr(self, k).tolist() for k in ("t", "x", "y", "theta")},
        }

    @classmethod
    def from_dict(cls, d: dict, name: str = "moving_obstacles[i]") -> MovingObstacle:
        _check_keys(name, d, {"length", "width", "trajectory"})
        _check_keys(f"{name}.trajectory", d["trajectory"], {"t", "x", "y", "theta"})
        tr = d["trajectory"]
        try:
            return cls(d["length"], d["width"], tr["t"], tr["x"], tr["y"], tr["theta"])
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None


_SCENARIO_KEYS = {"name", "bounds", "static_obstacles", "ego", "start", "goal", "moving_obstacles"}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A planning problem.

    name: label. bounds: (xmin, ymin, xmax, ymax), m; everything outside is restricted.
    static_obstacles: tuple of (M_i, 2) polygons (restricted zones, convex or not).
    drivable: tuple of (M_i, 2) polygons or None; when given the ego footprint must lie inside their
    union. ego: EgoSpec. start: pose at t = 0. goal: pose, arrival time free.
    moving_obstacles: tuple of MovingObstacle.

    Construction validates everything (a ValueError names the offending field), including that the
    start is collision-free at t = 0 (moving obstacles included) and the goal is free of the static
    map. Instances are immutable; geometry caches derived data in a private field.
    """

    name: str
    bounds: tuple
    static_obstacles: tuple
    drivable: tuple | None
    ego: EgoSpec
    start: StartGoalPose
    goal: StartGoalPose
    moving_obstacles: tuple = ()
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        b = tuple(_finite(f"bounds[{i}]", v) for i, v in enumerate(_as_list("bounds", self.bounds)))
        if len(b) != 4:
            raise ValueError(f"bounds must be [xmin, ymin, xmax, ymax], got {len(b)} numbers")
        if not (b[2] > b[0] and b[3] > b[1]):
            raise ValueError(f"bounds must satisfy xmax > xmin and ymax > ymin, got {list(b)}")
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
        movers = tuple(_as_list("moving_obstacles", self.moving_obstacles))
        for i, m in enumerate(movers):
            if not isinstance(m, MovingObstacle):
                raise ValueError(f"moving_obstacles[{i}] must be a MovingObstacle, got {type(m).__name__}")
        object.__setattr__(self, "moving_obstacles", movers)
        self._check_start_goal()

    def _check_start_goal(self) -> None:
        from dnfomp_nlp.geometry import collision_reasons  # geometry reads Scenario; import late

        for key, t in (("start", 0.0), ("goal", None)):
            p = getattr(self, key)
            pose = np.array([[p.x, p.y, p.theta, 0.0 if t is None else t]])
            reasons = collision_reasons(self, pose, include_moving=t is not None)
            if reasons:
                raise ValueError(
                    f"{key} pose ({p.x:.3f}, {p.y:.3f}, {p.theta:.3f}) is in collision: {', '.join(reasons)}"
                    + (" at t = 0" if t is not None else "")
                )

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
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        """Parse and validate the JSON shape; unknown or missing keys raise ValueError."""
        _check_keys("scenario", d, _SCENARIO_KEYS, frozenset({"drivable"}))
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
        )

    # ----------------------------------------------------------------- derived
    def horizon_hint(self) -> float:
        """A generous time horizon for a plan, s.

        max(2 x straight start-goal distance / desired speed, last sample time of any moving
        obstacle, 1 s). The factor 2 covers a road route up to twice the straight distance (an
        L-shaped route is at most sqrt(2) times) at desired speed, or waiting for an obstacle.
        """
        d = math.hypot(self.goal.x - self.start.x, self.goal.y - self.start.y)
        t_last = max((float(m.t[-1]) for m in self.moving_obstacles), default=0.0)
        return max(2.0 * d / self.ego.desired_speed, t_last, 1.0)

    def without_moving_obstacles(self) -> Scenario:
        """The same scenario with no moving obstacles (the static problem)."""
        return self.with_moving_obstacles(())

    def with_moving_obstacles(self, obstacles) -> Scenario:
        """The same scenario with ``obstacles`` (iterable of MovingObstacle) as its moving obstacles."""
        from dnfomp_nlp.geometry import share_static_cache

        new = replace(self, moving_obstacles=tuple(obstacles))
        share_static_cache(self, new)
        return new


def _as_list(name: str, value) -> list:
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be a list, got {type(value).__name__}")
    return list(value)


def load_scenario(name_or_path) -> Scenario:
    """A built-in scenario by name (see ``dnfomp_nlp.scenarios.SCENARIOS``), a ``.json`` file, or a
    CommonRoad ``.xml`` file (through ``dnfomp_nlp.commonroad.load_commonroad``)."""
    from dnfomp_nlp.scenarios import SCENARIOS  # scenarios builds Scenario objects; import late

    key = str(name_or_path)
    if key in SCENARIOS:
        return SCENARIOS[key]()
    path = Path(key)
    suffix = path.suffix.lower()
    if suffix == ".json":
        if not path.is_file():
            raise ValueError(f"scenario file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"scenario file {path} is not valid JSON: {err}") from None
        return Scenario.from_dict(data)
    if suffix == ".xml":
        from dnfomp_nlp.commonroad import load_commonroad

        return load_commonroad(path)
    raise ValueError(
        f"unknown scenario {key!r}: use a built-in name ({', '.join(sorted(SCENARIOS))}), "
        "a .json file or a CommonRoad .xml file"
    )


def save_scenario(scenario: Scenario, path) -> Path:
    """Write ``scenario.to_dict()`` as JSON to ``path``; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(scenario.to_dict(), indent=1))
    return path


def problem_from_scenario(
    scenario: Scenario, n_poses: int = 100, start: tuple[float, float, float] | None = None
) -> Problem:
    """The solver-facing problem (plain numbers) of ``scenario``, optionally from another start pose.

    start: (x m, y m, theta rad) to plan from instead of the scenario's start (continuous replanning).
    """
    s, g = scenario.start, scenario.goal
    return Problem(
        start=start if start is not None else (s.x, s.y, s.theta),
        goal=(g.x, g.y, g.theta),
        desired_speed=scenario.ego.desired_speed,
        max_curvature=scenario.ego.max_curvature,
        bounds=tuple(scenario.bounds),
        n_poses=n_poses,
    )
