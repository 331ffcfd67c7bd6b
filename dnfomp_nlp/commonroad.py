"""CommonRoad XML -> Scenario (issue 8).

``load_commonroad(path)`` reads a CommonRoad scenario file with commonroad-io (optional extra:
``pip install .[commonroad]``, needs commonroad-io >= 2026.1) and converts it into our ``Scenario``;
``commonroad_to_dict(path)`` returns the same thing as the plain JSON-shaped dict (see
``dnfomp_nlp.scenario``). Units: metres, radians, seconds, m/s. Plan time t = 0 is the planning
problem's initial time step; a CommonRoad time step k maps to ``t = (k - k0) * dt``.

What the converter assumes (all of it is also in the README):

- Drivable area: every lanelet polygon (left bound, then right bound reversed), merged with a
  morphological closing (union of polygons grown by ``merge_tolerance``, then shrunk by the same), so
  that neighbouring lanelets leave no slivers between them while the outer road edge stays where it
  is. Our JSON polygons have no holes, so a merged polygon with holes (a traffic island) is cut by
  vertical lines through its holes into hole-free pieces whose union is exactly the merged polygon
  (the pieces share their cut edges; our collision semantics is "inside the union").
- Static and environment obstacles: their occupancy at the initial time; circles become the
  circumscribed regular polygon with ``circle_sides`` sides (so the polygon covers the circle).
- Dynamic obstacles: every state (initial state + trajectory prediction) becomes a timed sample of
  the centre of the obstacle's rectangle (``origin_x_shift`` of CommonRoad rectangles is undone);
  a circle becomes its bounding square, any other shape its bounding rectangle in the obstacle's
  heading frame. Set-based predictions are not supported (ValueError).
- Obstacles whose recording starts after or ends before the plan's time: ``obstacle_end="vanish"``
  (default) keeps the CommonRoad semantics, an obstacle exists only at the time steps where it has a
  state. It is moved away ``VANISH_DT`` seconds after its last sample (and until ``VANISH_DT``
  before its first one) to a point far outside the map beyond the map side nearest to it, so the
  jump sweeps across the map only for a microsecond and only on the short way out.
  ``obstacle_end="hold"`` keeps the first/last pose forever (the conservative reading).
- Start: the planning problem's initial state. Desired speed: its velocity, unless that is below
  ``MIN_DESIRED_SPEED`` (a car waiting at a light); then the midpoint of the goal's velocity
  interval if there is one, else the default 40 km/h.
- Goal: the first goal state with a position. Centre: a lanelet goal -> the point of the goal
  lanelets' centre lines nearest to the centroid of the goal area; any other shape -> its centroid
  (or a point inside it when the centroid falls outside). Heading: the orientation interval's
  midpoint, except that the direction of the goal lanelet (or of the lanelet under the goal centre)
  at the centre is used when there is no interval or when it lies inside the interval; without any
  lanelet and interval, the heading from start toward goal. The goal time interval is not
  used (our goal time is free).
- Ego size: the ETK-800-like ``EgoSpec`` default (CommonRoad planning problems carry no ego size);
  ``ego=`` overrides fields.
- Bounds: the extent of the drivable area (and of start, goal and static obstacles) plus ``margin``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from dnfomp_nlp.scenario import EgoSpec, Scenario

INSTALL_HINT = "pip install .[commonroad]  (or: pip install 'commonroad-io>=2026.1')"
MIN_DESIRED_SPEED = 1.0  # m/s; slower initial states are treated as standing
VANISH_DT = 1e-6  # s; how long a vanishing obstacle takes to jump off the map
VANISH_DISTANCE = 1000.0  # m beyond the nearest map side where a vanished obstacle waits
_MIN_PIECE_AREA = 1e-6  # m^2; pieces of a cut smaller than this are numerical dust


def _commonroad():
    """The commonroad-io entry points, or an ImportError that names the extra to install."""
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
        from commonroad.geometry.occupancy.circle_occupancy import CircleOccupancy
        from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup
        from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy
        from commonroad.prediction.prediction import SetBasedPrediction
    except ImportError as err:
        raise ImportError(
            f"reading CommonRoad files needs the optional extra commonroad-io >= 2026.1: {INSTALL_HINT}"
        ) from err
    return {
        "reader": CommonRoadFileReader,
        "circle": CircleOccupancy,
        "group": OccupancyGroup,
        "rect": RectOccupancy,
        "set_based": SetBasedPrediction,
    }


# --------------------------------------------------------------------------- small geometry helpers
def _wrap(a: float) -> float:
    return float((a + math.pi) % (2.0 * math.pi) - math.pi)


def _ring(poly: Polygon) -> list[list[float]]:
    """Exterior ring of ``poly`` as [[x, y], ...] without the closing point."""
    return [[float(x), float(y)] for x, y in np.asarray(poly.exterior.coords)[:-1]]


def _polygons_of(geom) -> list[Polygon]:
    """All non-degenerate polygons in a shapely geometry (Polygon, MultiPolygon, collection)."""
    if isinstance(geom, Polygon):
        return [geom] if geom.area > _MIN_PIECE_AREA else []
    return [p for g in getattr(geom, "geoms", []) for p in _polygons_of(g)]


def circumscribed_polygon(cx: float, cy: float, radius: float, sides: int) -> list[list[float]]:
    """A regular ``sides``-gon (m) that contains the circle of ``radius`` around (cx, cy)."""
    if sides < 3:
        raise ValueError(f"circle_sides must be at least 3, got {sides}")
    r = radius / math.cos(math.pi / sides)
    a = 2.0 * math.pi * np.arange(sides) / sides
    return [[cx + r * math.cos(t), cy + r * math.sin(t)] for t in a]


def hole_free_pieces(poly: Polygon) -> list[Polygon]:
    """Cut ``poly`` into polygons without holes whose union is ``poly``.

    Each hole is opened by a vertical cut through the middle of its x-extent (a vertical line strictly
    inside a hole's x-extent crosses it, so both sides of the cut lose that hole); pieces that still
    have holes are cut again. The pieces share their cut edges exactly.
    """
    if not poly.interiors:
        return [poly]
    hxmin, _, hxmax, _ = Polygon(poly.interiors[0]).bounds
    xc = 0.5 * (hxmin + hxmax)
    xmin, ymin, xmax, ymax = poly.bounds
    halves = (box(xmin - 1.0, ymin - 1.0, xc, ymax + 1.0), box(xc, ymin - 1.0, xmax + 1.0, ymax + 1.0))
    return [q for half in halves for p in _polygons_of(poly.intersection(half)) for q in hole_free_pieces(p)]


def lanelet_polygon(left: np.ndarray, right: np.ndarray) -> Polygon:
    """The lanelet area between its left (n, 2) and right (m, 2) bounds, made valid."""
    poly = Polygon(np.vstack([left, right[::-1]]))
    if not poly.is_valid:
        poly = shapely.union_all(_polygons_of(shapely.make_valid(poly)))
    return poly


def merge_drivable(polygons: list[Polygon], merge_tolerance: float) -> list[Polygon]:
    """Merge lanelet polygons into hole-free polygons (closing by ``merge_tolerance`` m, then cuts)."""
    if merge_tolerance < 0.0:
        raise ValueError(f"merge_tolerance must be >= 0 m, got {merge_tolerance}")
    grown = shapely.union_all([p.buffer(merge_tolerance, join_style="mitre") for p in polygons])
    merged = grown.buffer(-merge_tolerance, join_style="mitre") if merge_tolerance > 0.0 else grown
    return [q for p in _polygons_of(merged) for q in hole_free_pieces(p)]


def _heading_along(center: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, float]:
    """Nearest point (2,) on polyline ``center`` (n, 2) to ``point`` and the polyline heading there."""
    a, b = center[:-1], center[1:]
    d = b - a
    seg2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    s = np.clip(np.sum((point - a) * d, axis=1) / seg2, 0.0, 1.0)
    foot = a + s[:, None] * d
    i = int(np.argmin(np.sum((foot - point) ** 2, axis=1)))
    return foot[i], math.atan2(d[i, 1], d[i, 0])


# --------------------------------------------------------------------------- occupancies
def _static_polygons(occ, cr: dict, circle_sides: int) -> list[list[list[float]]]:
    """Polygons ([[x, y], ...]) covering one CommonRoad occupancy."""
    if isinstance(occ, cr["circle"]):
        c = occ.center
        return [circumscribed_polygon(c.x, c.y, occ.radius, circle_sides)]
    if isinstance(occ, cr["group"]):
        return [p for o in occ.occupancies for p in _static_polygons(o, cr, circle_sides)]
    return [_ring(p) for p in _polygons_of(occ.shapely_object)]


def _occupancy_rectangle(occ, heading: float, cr: dict) -> tuple[float, float, float, float]:
    """(cx, cy, length, width) of the rectangle with ``heading`` (rad) that bounds ``occ``."""
    if isinstance(occ, cr["rect"]):
        return occ.rect_center.x, occ.rect_center.y, float(occ.length), float(occ.width)
    if isinstance(occ, cr["circle"]):
        return occ.center.x, occ.center.y, 2.0 * occ.radius, 2.0 * occ.radius
    pts = np.vstack([np.asarray(p.exterior.coords) for p in _polygons_of(occ.shapely_object)])
    c, s = math.cos(heading), math.sin(heading)
    u = pts @ np.array([c, s])
    v = pts @ np.array([-s, c])
    um, vm = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
    return um * c - vm * s, um * s + vm * c, float(u.max() - u.min()), float(v.max() - v.min())


def _orientation(state) -> float | None:
    """A state's heading (rad): exact value, or the midpoint of an interval; None when absent."""
    o = getattr(state, "orientation", None)
    if o is None:
        return None
    if hasattr(o, "start") and hasattr(o, "end"):
        return _wrap(0.5 * (o.start + o.end))
    return _wrap(float(o))


def _obstacle_samples(obstacle, k0: int, dt: float, cr: dict) -> dict:
    """Timed rectangle samples of one dynamic obstacle: t, x, y, theta arrays and length, width."""
    if isinstance(obstacle.prediction, cr["set_based"]):
        raise ValueError(
            f"dynamic obstacle {obstacle.obstacle_id} has a set-based prediction; only trajectory "
            "predictions (recorded or predicted states) can be converted"
        )
    states = [obstacle.initial_state]
    if obstacle.prediction is not None:
        states += list(obstacle.prediction.trajectory.state_list)
    steps = np.array([s.time_step for s in states], dtype=float)
    pos = np.array([np.asarray(s.position, dtype=float) for s in states])
    headings = [_orientation(s) for s in states]
    if any(h is None for h in headings):
        # states without orientation (point-mass data): the direction of travel
        d = np.gradient(pos, axis=0) if len(pos) > 1 else np.zeros_like(pos)
        headings = [
            h if h is not None else math.atan2(dy, dx) for h, (dx, dy) in zip(headings, d, strict=True)
        ]
    rects = []
    for s, h in zip(states, headings, strict=True):
        occ = obstacle.occupancy_at_time(s.time_step)
        rects.append(_occupancy_rectangle(occ, h, cr))
    rects = np.array(rects)
    return {
        "obstacle_id": obstacle.obstacle_id,
        "t": (steps - k0) * dt,
        "x": rects[:, 0],
        "y": rects[:, 1],
        "theta": np.array(headings, dtype=float),
        "length": float(rects[:, 2].max()),
        "width": float(rects[:, 3].max()),
    }


def _crop_to_plan_start(s: dict) -> dict | None:
    """Drop samples before t = 0, keeping the pose at t = 0 interpolated; None if all are before."""
    t = s["t"]
    if t[0] >= 0.0:
        return s
    if t[-1] < 0.0:
        return None
    keep = t > 0.0
    th = np.unwrap(s["theta"])
    at0 = {k: float(np.interp(0.0, t, s[k])) for k in ("x", "y")}
    at0["theta"] = _wrap(float(np.interp(0.0, t, th)))
    out = dict(s)
    for k in ("x", "y", "theta"):
        out[k] = np.concatenate([[at0[k]], s[k][keep]])
    out["t"] = np.concatenate([[0.0], t[keep]])
    return out


# --------------------------------------------------------------------------- obstacle end policies
def _hold(s: dict, bounds: tuple) -> dict | None:
    """Keep the first and last pose outside the recorded interval (our MovingObstacle semantics)."""
    return s


def _far_point(x: float, y: float, bounds: tuple, reach: float) -> tuple[float, float]:
    """A point beyond the map side nearest to (x, y), ``VANISH_DISTANCE + reach`` m outside it."""
    xmin, ymin, xmax, ymax = bounds
    gaps = {(-1, 0): x - xmin, (1, 0): xmax - x, (0, -1): y - ymin, (0, 1): ymax - y}
    (nx, ny), _ = min(gaps.items(), key=lambda kv: kv[1])
    far = VANISH_DISTANCE + reach
    px = xmin - far if nx < 0 else xmax + far if nx > 0 else x
    py = ymin - far if ny < 0 else ymax + far if ny > 0 else y
    return px, py


def _vanish(s: dict, bounds: tuple) -> dict | None:
    """Exist only over the recorded interval: jump far off the map just after the last sample and
    until just before the first one (if that is after the plan start)."""
    reach = math.hypot(s["length"], s["width"])
    t, x, y, th = (list(s[k]) for k in ("t", "x", "y", "theta"))
    fx, fy = _far_point(x[-1], y[-1], bounds, reach)
    t, x, y, th = t + [t[-1] + VANISH_DT], x + [fx], y + [fy], th + [th[-1]]
    if t[0] > 0.0:
        bx, by = _far_point(x[0], y[0], bounds, reach)
        t, x, y, th = [t[0] - VANISH_DT] + t, [bx] + x, [by] + y, [th[0]] + th
    out = dict(s)
    out.update(t=np.array(t), x=np.array(x), y=np.array(y), theta=np.array(th))
    return out


OBSTACLE_END: dict[str, Callable[[dict, tuple], dict | None]] = {"hold": _hold, "vanish": _vanish}


# --------------------------------------------------------------------------- planning problem
def _select_problem(problems: dict, planning_problem_id: int | None):
    if not problems:
        raise ValueError("the CommonRoad file has no planning problem: nothing to plan (start and goal)")
    if planning_problem_id is None:
        return problems[min(problems)]
    if planning_problem_id not in problems:
        raise ValueError(
            f"planning problem {planning_problem_id} is not in the file; it has {sorted(problems)}"
        )
    return problems[planning_problem_id]


def _goal_state(problem) -> tuple[int, object]:
    """Index and state of the first goal state with a position; ValueError when there is none."""
    for i, st in enumerate(problem.goal.state_list):
        if getattr(st, "position", None) is not None:
            return i, st
    raise ValueError(
        f"planning problem {problem.planning_problem_id}: the goal region has no position (only "
        f"{sorted(problem.goal.state_list[0].used_attributes) if problem.goal.state_list else 'nothing'}); "
        "a goal pose needs a goal position (shape or lanelet)"
    )


def _goal_pose(problem, network, start_xy: np.ndarray) -> dict:
    """Goal centre and heading (see the module docstring for the rules)."""
    index, st = _goal_state(problem)
    area = st.position.shapely_object
    centroid = area.centroid
    if not area.covers(centroid):
        centroid = area.point_on_surface()
    centre = np.array([centroid.x, centroid.y])
    goal_lanelets = (problem.goal.lanelets_of_goal_position or {}).get(index, [])
    lane_heading = None
    if goal_lanelets:
        best = None
        for lid in goal_lanelets:
            foot, h = _heading_along(np.asarray(network.find_lanelet_by_id(lid).center_vertices), centre)
            dist = float(np.hypot(*(foot - centre)))
            if best is None or dist < best[0]:
                best = (dist, foot, h)
        centre, lane_heading = best[1], best[2]
    else:
        under = network.find_lanelet_by_position([centre])[0] if network.lanelets else []
        if under:
            _, lane_heading = _heading_along(
                np.asarray(network.find_lanelet_by_id(under[0]).center_vertices), centre
            )
    theta = _orientation(st)
    interval = getattr(st, "orientation", None)
    if lane_heading is not None and (theta is None or _in_interval(lane_heading, interval)):
        # the lane direction is the natural heading, and inside a given interval it also reaches it
        theta = lane_heading
    if theta is None:
        theta = math.atan2(centre[1] - start_xy[1], centre[0] - start_xy[0])
    return {"x": float(centre[0]), "y": float(centre[1]), "theta": float(theta)}


def _in_interval(angle: float, interval) -> bool:
    """Is ``angle`` (rad) inside an AngleInterval (start <= end, width < 2 pi), modulo 2 pi?"""
    if interval is None or not hasattr(interval, "start"):
        return False
    return (angle - interval.start) % (2.0 * math.pi) <= interval.end - interval.start


def _desired_speed(problem, default: float) -> float:
    v = getattr(problem.initial_state, "velocity", None)
    if v is not None and float(v) >= MIN_DESIRED_SPEED:
        return float(v)
    for st in problem.goal.state_list:
        gv = getattr(st, "velocity", None)
        if gv is not None and 0.5 * (gv.start + gv.end) >= MIN_DESIRED_SPEED:
            return float(0.5 * (gv.start + gv.end))
    return default


# --------------------------------------------------------------------------- public API
def _convert(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping[str, float] | None = None,
) -> dict:
    """The Scenario JSON dict and what the conversion drops (see ``load_commonroad_with_info``)."""
    if obstacle_end not in OBSTACLE_END:
        raise ValueError(f"obstacle_end must be one of {sorted(OBSTACLE_END)}, got {obstacle_end!r}")
    if not margin >= 0.0:
        raise ValueError(f"margin must be >= 0 m, got {margin}")
    cr = _commonroad()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"CommonRoad file {path} does not exist")
    scenario, problem_set = cr["reader"](str(path)).open()
    problem = _select_problem(problem_set.planning_problem_dict, planning_problem_id)
    network = scenario.lanelet_network

    lanes = [
        lanelet_polygon(np.asarray(ln.left_vertices), np.asarray(ln.right_vertices))
        for ln in network.lanelets
    ]
    drivable = merge_drivable(lanes, merge_tolerance) if lanes else []

    statics = [
        p
        for o in list(scenario.static_obstacles) + list(scenario.environment_obstacle)
        for p in _static_polygons(o.occupancy_at_time(0), cr, circle_sides)
    ]

    init = problem.initial_state
    start_xy = np.asarray(init.position, dtype=float)
    start = {"x": float(start_xy[0]), "y": float(start_xy[1]), "theta": _wrap(float(init.orientation))}
    goal = _goal_pose(problem, network, start_xy)

    extent_pts = [start_xy, np.array([goal["x"], goal["y"]])]
    extent_pts += [np.asarray(p.exterior.coords) for p in drivable]
    extent_pts += [np.asarray(p) for p in statics]
    allpts = np.vstack([np.atleast_2d(p) for p in extent_pts])
    lo, hi = allpts.min(axis=0) - margin, allpts.max(axis=0) + margin
    if margin == 0.0 and not drivable:
        lo, hi = lo - 1.0, hi + 1.0  # a map of start and goal alone needs some room
    bounds = [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]

    k0 = int(init.time_step)
    end_policy = OBSTACLE_END[obstacle_end]
    movers, ids = [], []
    for obstacle in sorted(scenario.dynamic_obstacles, key=lambda o: o.obstacle_id):
        s = _crop_to_plan_start(_obstacle_samples(obstacle, k0, scenario.dt, cr))
        s = end_policy(s, tuple(bounds)) if s is not None else None
        if s is None:
            continue
        ids.append(s["obstacle_id"])
        movers.append(
            {
                "length": s["length"],
                "width": s["width"],
                "trajectory": {k: [float(v) for v in s[k]] for k in ("t", "x", "y", "theta")},
            }
        )

    ego_d = EgoSpec().to_dict()
    ego_d["desired_speed"] = _desired_speed(problem, ego_d["desired_speed"])
    unknown = set(ego or {}) - set(ego_d)
    if unknown:
        raise ValueError(f"ego has unknown fields {sorted(unknown)}; allowed: {sorted(ego_d)}")
    ego_d.update({k: float(v) for k, v in (ego or {}).items()})

    name = str(scenario.scenario_id)
    if len(problem_set.planning_problem_dict) > 1:
        name += f":{problem.planning_problem_id}"
    d = {
        "name": name,
        "bounds": bounds,
        "static_obstacles": statics,
        "ego": ego_d,
        "start": start,
        "goal": goal,
        "moving_obstacles": movers,
    }
    if drivable:
        d["drivable"] = [_ring(p) for p in drivable]
    info = {
        "scenario_id": str(scenario.scenario_id),
        "planning_problem_id": problem.planning_problem_id,
        "dt": float(scenario.dt),
        "initial_time_step": k0,
        "obstacle_ids": ids,
        "lanelets": [
            {
                "id": ln.lanelet_id,
                "left": np.asarray(ln.left_vertices),
                "right": np.asarray(ln.right_vertices),
            }
            for ln in network.lanelets
        ],
        "goal_region": problem.goal,
    }
    return d, info


def commonroad_to_dict(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping[str, float] | None = None,
) -> dict:
    """Convert a CommonRoad file into the Scenario JSON dict (see ``dnfomp_nlp.scenario``), unvalidated.

    path: a CommonRoad ``.xml`` (or protobuf) file. planning_problem_id: which planning problem
    (default: the lowest id). obstacle_end: ``"vanish"`` or ``"hold"`` (module docstring).
    margin: m added around the drivable extent for the bounds. merge_tolerance: m, the closing
    radius that merges neighbouring lanelets. circle_sides: sides of the polygon that replaces a
    circular static obstacle. ego: ``EgoSpec`` fields to override (desired_speed included).
    Moving obstacles are in increasing CommonRoad obstacle id.
    """
    d, _ = _convert(path, planning_problem_id, obstacle_end, margin, merge_tolerance, circle_sides, ego)
    return d


def load_commonroad(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping[str, float] | None = None,
) -> Scenario:
    """A validated ``Scenario`` from a CommonRoad file (arguments and options as ``commonroad_to_dict``).

    A start in collision (for example a recorded vehicle overlapping the ego at t = 0) is a problem
    of the data; the ValueError says so and names the CommonRoad obstacle ids in the order of
    ``Scenario.moving_obstacles``.
    """
    scenario, _ = load_commonroad_with_info(
        path, planning_problem_id, obstacle_end, margin, merge_tolerance, circle_sides, ego
    )
    return scenario


def load_commonroad_with_info(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping[str, float] | None = None,
) -> tuple[Scenario, dict]:
    """``load_commonroad`` plus what the Scenario does not carry, for reports and figures.

    The dict: ``scenario_id`` (str), ``planning_problem_id``, ``dt`` (s per CommonRoad time step),
    ``initial_time_step`` (the step at plan time 0), ``obstacle_ids`` (CommonRoad id of each
    ``Scenario.moving_obstacles[i]``), ``lanelets`` (dicts with ``id`` and ``left`` / ``right`` bound
    arrays (n, 2), m) and ``goal_region`` (the commonroad-io GoalRegion, see ``goal_reached_time``).
    """
    d, info = _convert(path, planning_problem_id, obstacle_end, margin, merge_tolerance, circle_sides, ego)
    return _validated(d, info, path), info


def goal_reached_time(info: Mapping, trajectory) -> float | None:
    """Plan time (s) of the first CommonRoad time step at which ``trajectory`` is in the goal region.

    info: the dict of ``load_commonroad_with_info``. The trajectory is sampled at the scenario's time
    steps and each sample (position, heading, speed in m/s from a central difference, time step) is
    judged by commonroad-io's own ``GoalRegion.is_reached`` (goal shape, time-step interval and, when
    the goal has them, orientation and velocity intervals). None: no time step reaches the goal. Our
    planners leave the arrival time free, so a plan can end at the goal pose and still miss the
    CommonRoad goal's time window.
    """
    from commonroad.scenario.state import CustomState

    dt, k0 = float(info["dt"]), int(info["initial_time_step"])
    t = np.arange(0.0, trajectory.duration + 1e-9, dt)
    poses = trajectory.at(t)
    h = 0.5 * dt
    ahead = trajectory.at(np.minimum(t + h, trajectory.duration))
    behind = trajectory.at(np.maximum(t - h, 0.0))
    span = np.maximum(ahead[:, 3] - behind[:, 3], 1e-9)
    speed = np.hypot(ahead[:, 0] - behind[:, 0], ahead[:, 1] - behind[:, 1]) / span
    for i, (p, v) in enumerate(zip(poses, speed, strict=True)):
        state = CustomState(
            time_step=k0 + i, position=p[:2].copy(), orientation=float(p[2]), velocity=float(v)
        )
        if info["goal_region"].is_reached(state):
            return float(t[i])
    return None


def _validated(d: dict, info: dict, path) -> Scenario:
    """``Scenario.from_dict(d)``; a start in collision names the CommonRoad obstacle ids."""
    from dnfomp_nlp.geometry import check_scenario

    ids = info["obstacle_ids"]
    try:
        return check_scenario(Scenario.from_dict(d))
    except ValueError as err:
        if "in collision" not in str(err):
            raise
        raise ValueError(
            f"CommonRoad scenario {d['name']} ({path}): {err}. This is a problem of the CommonRoad data "
            f"(or of the ego size {d['ego']['length']} x {d['ego']['width']} m), not of the converter; "
            f"moving:i is CommonRoad obstacle ids[i], ids = {ids}"
        ) from None
