"""CommonRoad XML -> Scenario: the whole planning problem (issues 8 and 15).

``load_commonroad(path)`` reads a CommonRoad scenario file with commonroad-io (2024.3 or 2026.1)
and converts it into our ``Scenario``; ``commonroad_to_dict`` gives the JSON-shaped dict and
``load_commonroad_with_info`` adds what the Scenario does not carry. Units: m, rad, s, m/s. Plan
time t = 0 is the planning problem's initial time step k0; a CommonRoad time step k is
``t = (k - k0) * dt``.

What the converter does (also in the README):

- Planning problem: the one asked for, by default the first in the file; a file with several says
  so in the info dict (``planning_problem_ids``, ``several_planning_problems``) and a log warning
  (CommonRoad's ``valid_solution`` wants a solution for every one of them).
- Start: the initial state's position (the vehicle centre, which is our footprint centre: see
  ``vehicle``), orientation and velocity (``start.v``).
- Ego: the CommonRoad vehicle type's parameters (``vehicle.ego_spec``; default 2, BMW 320i).
  Desired speed: the recorded start speed (the default 40 km/h when it is below
  ``MIN_DESIRED_SPEED``: a car waiting at a light), clipped into the goal's velocity interval.
- Goal: the first goal state with a position (CommonRoad's goal states are alternatives). Its
  position set (rectangle, circle, polygon, shape group or lanelets) becomes a target pose and a
  ``GoalRegion`` box: candidate points inside the set (along the goal lanelets' centre lines for a
  lanelet goal, else a grid over the shape), each with its heading and the largest box centred
  there, aligned with that heading, inside the set; of the candidates whose footprint is free of
  the static map and whose box has at least half the largest box's area, the one whose box is
  nearest to the start (a chain of goal lanelets: the part the car reaches first), then the
  largest. Heading: the lane direction at the point (goal
  lanelet, or the lanelet under the point) when there is no orientation interval or the lane
  direction lies inside it; else the interval's midpoint; else the rectangle's orientation or the
  direction from the start. heading_tolerance: the distance to the nearer end of the orientation
  interval (less ``HEADING_MARGIN``), pi without one; the goal heading is given on the branch
  within pi of the start heading (``goal_branch``: the NLP compares headings unwrapped). time: the
  goal's time-step interval in plan seconds; speed: the velocity interval (clipped at 0).
- A goal without a position (only a time interval, e.g. DEU_A9-3_1_T-1): "drive along the road
  safely until then". The target lies on a route along lanelet successors (``route``) at the
  distance the desired speed covers by the end of the time window, the box is the largest one in
  the route's lanelets around it (half length at most half the distance), any heading, the time
  window as given.
- Drivable area: every lanelet polygon, merged by a morphological closing (``merge_tolerance``) and
  cut into hole-free pieces. A recorded start whose footprint is not inside the lanelets (e.g.
  ZAM-Ramp-1_1-T-1, whose start sits at the very beginning of the first lanelet) is a fact to plan
  from: the start footprint, grown by ``START_MARGIN``, is added to the drivable area.
  CommonRoad's own checker judges the road by its boundary triangulation and rejects such a start
  state itself (see ``checker``).
- Static and environment obstacles: their occupancy at their initial time step; circles become the
  circumscribed ``circle_sides``-gon.
- Dynamic obstacles: every state (initial state + trajectory prediction) is a timed sample of the
  centre of the obstacle's rectangle (a circle: its bounding square; another shape: its bounding
  rectangle in the obstacle's heading frame). Set-based predictions: ValueError.
  ``obstacle_end="vanish"`` (default, CommonRoad's semantics): the obstacle exists only from its
  first to its last state (``MovingObstacle.existence``); ``"hold"``: it waits at its first and
  stays at its last pose for ever (the conservative reading).
- Bounds: the extent of the drivable area, start, goal and static obstacles plus ``margin``.
- A file that is not a readable CommonRoad scenario: one ValueError naming it.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Point

from dnfomp_nlp.commonroad import _compat
from dnfomp_nlp.commonroad._compat import log, primitive_geometry, primitives, rect_polygon
from dnfomp_nlp.commonroad.route import lane_route
from dnfomp_nlp.commonroad.shapes import (
    circumscribed_polygon,
    heading_along,
    lanelet_polygon,
    largest_box,
    merge_drivable,
    polygons_of,
    ring,
)
from dnfomp_nlp.commonroad.vehicle import DEFAULT_VEHICLE_TYPE, ego_spec
from dnfomp_nlp.scenario import EgoSpec, Scenario
from formulations.se2 import wrap_angle

MIN_DESIRED_SPEED = 1.0  # m/s; slower initial states are treated as standing
DEFAULT_DESIRED_SPEED = 40.0 / 3.6  # m/s
HEADING_MARGIN = 0.01  # rad kept inside the goal's orientation interval
BOX_MARGIN = 0.05  # m kept inside the goal's position set on each side of the goal box
START_MARGIN = 0.5  # m around a start footprint that reaches off the lanelets
GOAL_SPACING = 1.0  # m between candidate goal points along goal lanelets
GOAL_GRID = 9  # candidate goal points per side of a shape goal's bounding box
MAX_CANDIDATES = 80  # candidate goal points evaluated at most (evenly thinned)
COARSE_WIDTHS = 6  # box widths tried per candidate when comparing candidates
MIN_BOX_SHARE = 0.5  # a goal point's box must have this share of the largest box's area
OBSTACLE_END = ("hold", "vanish")


# --------------------------------------------------------------------------- reading
def read_commonroad(path):
    """(scenario, planning problem set) of a CommonRoad file; ValueError for anything unreadable."""
    _compat.require_commonroad()
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"CommonRoad file {path} does not exist")
    try:
        scenario, problems = _compat.quietly(CommonRoadFileReader(str(path)).open)
    except ET.ParseError as err:
        raise ValueError(f"{path} is not a CommonRoad scenario: malformed XML ({err})") from None
    except Exception as err:  # noqa: BLE001  (the reader fails on foreign XML with many exception types)
        what = str(err).splitlines()[0] if str(err) else ""
        raise ValueError(
            f"{path} is not a readable CommonRoad scenario ({type(err).__name__}: {what})"
        ) from None
    if scenario is None or getattr(scenario, "lanelet_network", None) is None:
        raise ValueError(f"{path} is not a readable CommonRoad scenario (no scenario in it)")
    return scenario, problems


def _select_problem(problems, planning_problem_id: int | None, path):
    pdict = getattr(problems, "planning_problem_dict", None) or {}
    if not pdict:
        raise ValueError(f"{path}: the CommonRoad file has no planning problem: nothing to plan")
    if planning_problem_id is None:
        pid = next(iter(pdict))
        if len(pdict) > 1:
            log.warning(
                "%s has %d planning problems %s: planning the first, %s", path, len(pdict), list(pdict), pid
            )
        return pdict[pid], list(pdict)
    if planning_problem_id not in pdict:
        raise ValueError(f"planning problem {planning_problem_id} is not in {path}; it has {list(pdict)}")
    return pdict[planning_problem_id], list(pdict)


# --------------------------------------------------------------------------- small helpers
def _wrap(a: float) -> float:
    return float(wrap_angle(a))


def _interval(value) -> tuple[float, float] | None:
    """(start, end) of a commonroad-io Interval / AngleInterval, (v, v) of an exact value, or None."""
    if value is None:
        return None
    if hasattr(value, "start") and hasattr(value, "end"):
        return float(value.start), float(value.end)
    return float(value), float(value)


def _in_angle_interval(angle: float, lo: float, hi: float) -> float | None:
    """Distance (rad) from ``angle`` to the nearer end of [lo, hi] (modulo 2 pi), None if outside."""
    off = (angle - lo) % (2.0 * math.pi)
    width = hi - lo
    if off > width + 1e-12:
        return None
    return min(off, width - off)


def _heading_rule(
    lane_heading: float | None, orient: tuple[float, float] | None, fallback: float
) -> tuple[float, float]:
    """(heading, tolerance) in rad: the lane direction if inside the orientation interval (or there
    is none), else the interval's midpoint; ``fallback`` without lane and interval. The tolerance
    keeps min(HEADING_MARGIN, a fifth of the half width) inside the interval."""
    if orient is None:
        return (lane_heading if lane_heading is not None else fallback), math.pi
    lo, hi = orient
    if hi - lo >= 2.0 * math.pi:
        return (lane_heading if lane_heading is not None else fallback), math.pi
    keep = min(HEADING_MARGIN, 0.1 * (hi - lo))
    mid = _wrap(0.5 * (lo + hi)), max(0.5 * (hi - lo) - keep, 0.0)
    if lane_heading is not None:
        gap = _in_angle_interval(lane_heading, lo, hi)
        if gap is not None and gap - keep > 0.5 * mid[1]:
            return lane_heading, min(gap - keep, math.pi)
    return mid


# --------------------------------------------------------------------------- obstacles
def _static_polygons(occ, circle_sides: int) -> list[list[list[float]]]:
    """Polygons ([[x, y], ...]) covering one static occupancy (either commonroad-io line)."""
    out = []
    for prim in primitives(occ):
        if prim[0] == "circle":
            out.append(circumscribed_polygon(prim[1], prim[2], prim[3], circle_sides))
        else:
            out += [ring(p) for p in polygons_of(primitive_geometry(prim))]
    return out


def _bounding_rectangle(occ, heading: float) -> tuple[float, float, float, float]:
    """(cx, cy, length, width) of the rectangle with ``heading`` (rad) that bounds ``occ``."""
    prims = primitives(occ)
    if len(prims) == 1 and prims[0][0] == "rect":
        _, cx, cy, length, width, _ = prims[0]
        return cx, cy, length, width
    if len(prims) == 1 and prims[0][0] == "circle":
        _, cx, cy, r = prims[0]
        return cx, cy, 2.0 * r, 2.0 * r
    pts = np.vstack(
        [np.asarray(p.exterior.coords) for q in prims for p in polygons_of(primitive_geometry(q))]
    )
    c, s = math.cos(heading), math.sin(heading)
    u = pts @ np.array([c, s])
    v = pts @ np.array([-s, c])
    um, vm = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
    return um * c - vm * s, um * s + vm * c, float(u.max() - u.min()), float(v.max() - v.min())


def _orientation(state) -> float | None:
    o = getattr(state, "orientation", None)
    if o is None:
        return None
    lohi = _interval(o)
    return _wrap(0.5 * (lohi[0] + lohi[1]))


def _state_xy(state) -> np.ndarray:
    """A state's position (2,): exact, or the centre of an uncertain position (a shape)."""
    p = state.position
    if isinstance(p, np.ndarray) or isinstance(p, (list, tuple)):
        return np.asarray(p, dtype=float)[:2]
    c = shapely.union_all([primitive_geometry(q) for q in primitives(p)]).centroid
    return np.array([c.x, c.y])


def _shape_size(shape) -> tuple[float, float]:
    """(length, width) in m of an obstacle shape of either line (0, 0 when it has neither)."""
    if getattr(shape, "radius", None) is not None:
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    return float(getattr(shape, "length", 0.0) or 0.0), float(getattr(shape, "width", 0.0) or 0.0)


def _obstacle_samples(obstacle, k0: int, dt: float) -> dict:
    """Timed rectangle samples of one dynamic obstacle: t, x, y, theta arrays, length, width."""
    from commonroad.prediction.prediction import SetBasedPrediction

    if isinstance(obstacle.prediction, SetBasedPrediction):
        raise ValueError(
            f"dynamic obstacle {obstacle.obstacle_id} has a set-based prediction; only trajectory "
            "predictions (recorded or predicted states) can be converted"
        )
    states = [obstacle.initial_state]
    if obstacle.prediction is not None:
        states += list(obstacle.prediction.trajectory.state_list)
    steps = np.array([s.time_step for s in states], dtype=float)
    pos = np.array([_state_xy(s) for s in states])
    headings = [_orientation(s) for s in states]
    if any(h is None for h in headings):
        # states without orientation (point-mass data): the direction of travel
        d = np.gradient(pos, axis=0) if len(pos) > 1 else np.zeros_like(pos)
        headings = [
            h if h is not None else math.atan2(dy, dx) for h, (dx, dy) in zip(headings, d, strict=True)
        ]
    rects = np.array([
        _bounding_rectangle(obstacle.occupancy_at_time(s.time_step), h)
        for s, h in zip(states, headings, strict=True)
    ])  # fmt: skip
    nominal = _shape_size(obstacle.obstacle_shape)
    return {
        "obstacle_id": obstacle.obstacle_id,
        "t": (steps - k0) * dt,
        "x": rects[:, 0],
        "y": rects[:, 1],
        "theta": np.array(headings, dtype=float),
        "length": max(float(rects[:, 2].max()), nominal[0]),
        "width": max(float(rects[:, 3].max()), nominal[1]),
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
    out["t_first"] = float(t[0])
    return out


def _moving_obstacles(scenario, k0: int, obstacle_end: str) -> tuple[list[dict], list[int]]:
    movers, ids = [], []
    for obstacle in sorted(scenario.dynamic_obstacles, key=lambda o: o.obstacle_id):
        s = _crop_to_plan_start(_obstacle_samples(obstacle, k0, float(scenario.dt)))
        if s is None:
            continue  # its recording ends before the plan starts
        d = {
            "length": s["length"],
            "width": s["width"],
            "trajectory": {k: [float(v) for v in s[k]] for k in ("t", "x", "y", "theta")},
        }
        if obstacle_end == "vanish":
            t0 = s.get("t_first", float(s["t"][0]))
            d["existence"] = [t0, float(s["t"][-1])]
        movers.append(d)
        ids.append(s["obstacle_id"])
    return movers, ids


# --------------------------------------------------------------------------- goal
def _lane_heading_at(network, xy: np.ndarray, lanelet_ids=None) -> float | None:
    """Direction (rad) of the nearest centre line among ``lanelet_ids`` (default: the lanelets
    containing ``xy``) at its point nearest to ``xy``; None when there is no such lanelet."""
    if lanelet_ids is None:
        lanelet_ids = list(network.find_lanelet_by_position([xy])[0]) if network.lanelets else []
    best = None
    for lid in lanelet_ids:
        _, h, dist = heading_along(
            np.asarray(network.find_lanelet_by_id(lid).center_vertices, dtype=float), xy
        )
        if best is None or dist < best[0]:
            best = (dist, h)
    return None if best is None else best[1]


def _thin(items: list, n: int) -> list:
    if len(items) <= n:
        return items
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]


def _goal_candidates(area, goal_lanelets, network) -> list[tuple[float, float, float | None]]:
    """(x, y, lane heading or None) of candidate goal points inside ``area``."""
    out = []
    if goal_lanelets:
        for lid in goal_lanelets:
            c = np.asarray(network.find_lanelet_by_id(lid).center_vertices, dtype=float)
            seg = np.hypot(*np.diff(c, axis=0).T)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            for si in np.arange(0.5 * GOAL_SPACING, s[-1], GOAL_SPACING):
                i = int(np.clip(np.searchsorted(s, si, side="right") - 1, 0, len(c) - 2))
                f = (si - s[i]) / max(seg[i], 1e-12)
                p = c[i] + f * (c[i + 1] - c[i])
                out.append((float(p[0]), float(p[1]), math.atan2(*(c[i + 1] - c[i])[::-1])))
        return _thin(out, MAX_CANDIDATES)
    pts = [area.centroid, area.point_on_surface()]
    xmin, ymin, xmax, ymax = area.bounds
    pts += [Point(x, y) for x in np.linspace(xmin, xmax, GOAL_GRID + 2)[1:-1]
            for y in np.linspace(ymin, ymax, GOAL_GRID + 2)[1:-1]]  # fmt: skip
    for p in pts:
        if area.covers(p):
            xy = np.array([p.x, p.y])
            out.append((float(p.x), float(p.y), _lane_heading_at(network, xy)))
    return _thin(out, MAX_CANDIDATES)


def _footprint_free(x: float, y: float, theta: float, ego: EgoSpec, road, statics) -> bool:
    fp = rect_polygon(x, y, ego.length, ego.width, theta)
    if road is not None and not road.covers(fp):
        return False
    return not any(fp.intersects(s) for s in statics)


def _best_goal(area, candidates, orient, fallback_heading, ego, road, statics, start_xy):
    """The goal point: among candidates whose footprint is free of the static map (all, when none
    is) and whose box has at least ``MIN_BOX_SHARE`` of the largest box area, the one whose box the
    start is nearest to (to the metre; a long chain of goal lanelets: the part the car reaches
    first), of those the largest box. Boxes are compared with ``COARSE_WIDTHS`` widths; the chosen
    one is then searched fully."""
    start = Point(float(start_xy[0]), float(start_xy[1]))
    scored = []
    for x, y, lane_h in candidates:
        theta, tol = _heading_rule(lane_h, orient, fallback_heading)
        free = _footprint_free(x, y, theta, ego, road, statics)
        hl, hw = largest_box(area, x, y, theta, margin=BOX_MARGIN, n_widths=COARSE_WIDTHS)
        reach = rect_polygon(x, y, 2.0 * hl, 2.0 * hw, theta).distance(start) if hl * hw > 0 else 1e9
        scored.append((free, hl * hw, round(reach), (x, y, theta, tol)))
    if not scored:
        raise ValueError("no point of the goal position set was found inside it (degenerate goal shape)")
    if any(s[0] for s in scored):
        scored = [s for s in scored if s[0]]
    top = max(s[1] for s in scored)
    eligible = [s for s in scored if s[1] >= MIN_BOX_SHARE * top]
    x, y, theta, tol = min(eligible, key=lambda s: (s[2], -s[1]))[3]
    hl, hw = largest_box(area, x, y, theta, margin=BOX_MARGIN)
    return x, y, theta, hl, hw, tol


def _lanelets_area(network, ids) -> object:
    """Union (shapely) of the lanelets ``ids``."""
    return shapely.union_all([
        lanelet_polygon(np.asarray(network.find_lanelet_by_id(i).left_vertices),
                        np.asarray(network.find_lanelet_by_id(i).right_vertices))
        for i in ids
    ])  # fmt: skip


def _goal_windows(st, problem_id, k0: int, dt: float) -> dict:
    """The goal state's time window (plan s) and speed window (m/s) as GoalRegion fields."""
    region: dict = {}
    steps = _interval(getattr(st, "time_step", None))
    if steps is not None:
        t_lo, t_hi = round((steps[0] - k0) * dt, 9), round((steps[1] - k0) * dt, 9)
        if t_hi <= 0.0:
            raise ValueError(
                f"planning problem {problem_id}: the goal time steps {steps} end before or at the "
                f"initial time step {k0}"
            )
        region["time"] = [max(t_lo, 0.0), t_hi]
    speed = _interval(getattr(st, "velocity", None))
    if speed is not None:
        if speed[1] < 0.0:
            raise ValueError(f"goal velocity interval {speed} is backwards driving only; not supported")
        region["speed"] = [max(speed[0], 0.0), speed[1]]
    return region


def _time_only_goal(network, start: dict, ego: EgoSpec, t_end: float, orient):
    """(x, y, theta, half_length, half_width, tolerance, info) of a goal without a position: on the
    lanelet route, as far as the desired speed gets by ``t_end`` s (module docstring)."""
    reach = max(ego.desired_speed * t_end, 2.0 * ego.length)
    route = lane_route(network, np.array([start["x"], start["y"]]), start["theta"], reach)
    s_goal = min(reach, max(route.length - 0.5 * ego.length, 0.5 * route.length))
    x, y, h = route.pose_at(s_goal)
    theta, tol = _heading_rule(h, orient, h)
    hl, hw = largest_box(_lanelets_area(network, route.lanelet_ids), x, y, theta, margin=BOX_MARGIN)
    info = {"goal_kind": "time-only", "route_lanelets": list(route.lanelet_ids), "route_length": route.length}
    return x, y, theta, min(hl, 0.5 * s_goal), hw, tol, info


def _position_goal(problem, index: int, st, network, start_xy, ego, road, statics, orient):
    """(x, y, theta, half_length, half_width, tolerance, info) of a goal with a position set."""
    goal_lanelets = list((problem.goal.lanelets_of_goal_position or {}).get(index, []))
    if goal_lanelets:
        area, prims = _lanelets_area(network, goal_lanelets), []
        info = {"goal_kind": "lanelets", "goal_lanelets": goal_lanelets}
    else:
        prims = primitives(st.position)
        area = shapely.union_all([primitive_geometry(p) for p in prims])
        info = {"goal_kind": "+".join(sorted({p[0] for p in prims}))}
    if area.is_empty or area.area <= 0.0:
        raise ValueError(f"planning problem {problem.planning_problem_id}: the goal position has no area")
    centre = area.point_on_surface()
    fallback = math.atan2(centre.y - start_xy[1], centre.x - start_xy[0])
    if len(prims) == 1 and prims[0][0] == "rect" and orient is None:
        fallback = prims[0][5]
    candidates = _goal_candidates(area, goal_lanelets, network)
    return (*_best_goal(area, candidates, orient, fallback, ego, road, statics, start_xy), info)


def _goal(problem, network, start: dict, ego: EgoSpec, k0: int, dt: float, road, statics):
    """(goal pose dict, goal_region dict, goal info) of a planning problem (module docstring)."""
    states = list(problem.goal.state_list)
    if not states:
        raise ValueError(f"planning problem {problem.planning_problem_id} has an empty goal region")
    index = next((i for i, st in enumerate(states) if getattr(st, "position", None) is not None), 0)
    st = states[index]
    region = _goal_windows(st, problem.planning_problem_id, k0, dt)
    orient = _interval(getattr(st, "orientation", None))
    if getattr(st, "position", None) is None:
        t_end = region.get("time", [0.0, 10.0])[1]
        x, y, theta, hl, hw, tol, info = _time_only_goal(network, start, ego, t_end, orient)
    else:
        xy = np.array([start["x"], start["y"]])
        x, y, theta, hl, hw, tol, info = _position_goal(
            problem, index, st, network, xy, ego, road, statics, orient
        )
    region.update(half_length=hl, half_width=hw, heading_tolerance=tol)
    info.update(goal_state_index=index, goal_states=len(states))
    return {"x": x, "y": y, "theta": goal_branch(theta, start["theta"])}, region, info


def goal_branch(goal_theta: float, start_theta: float) -> float:
    """The goal heading (rad) on the branch within pi of the start heading (rad).

    The NLP's heading is continuous from the start and its goal row bounds ``theta_N - goal_theta``
    by the tolerance without wrapping, so a goal heading on another branch asks for a turn by 2 pi
    more or less than the road takes: on USA_Peach-4_8_T-1 (start 1.52, goal -3.11 rad, a left
    turn of 1.65 rad) the initial path ends at 3.17 rad, pi outside the row's [-6.25, 0.03], and
    IPOPT drove a loop at the end to meet it, through the oncoming car. Our goal checks wrap.
    """
    return float(start_theta) + _wrap(float(goal_theta) - float(start_theta))


# --------------------------------------------------------------------------- desired speed
def desired_speed(v0: float | None, speed_window: tuple[float, float] | None) -> float:
    """Cruise speed v_e (m/s), which the NLP tracks and keeps as its speed limit.

    The recorded start speed ``v0`` (below ``MIN_DESIRED_SPEED`` or unknown: ``DEFAULT_DESIRED_SPEED``
    clipped into the goal's speed interval), raised to the goal's lowest arrival speed. Never below a
    recorded ``v0``: a limit under it would make the start itself infeasible (USA_US101-3_3 starts at
    9.65 m/s with a goal interval up to 8.6 m/s); the interval binds the arrival (``GoalRegion.speed``).
    """
    recorded = v0 is not None and float(v0) >= MIN_DESIRED_SPEED
    v = float(v0) if recorded else DEFAULT_DESIRED_SPEED
    if speed_window is not None:
        # the default (for a standing car) is ours to choose: into the goal's interval
        v = max(v if recorded else min(v, speed_window[1]), speed_window[0])
    return max(v, MIN_DESIRED_SPEED)


# --------------------------------------------------------------------------- public API
def _convert(
    path,
    planning_problem_id=None,
    obstacle_end="vanish",
    vehicle_type=DEFAULT_VEHICLE_TYPE,
    margin=5.0,
    merge_tolerance=0.05,
    circle_sides=16,
    ego=None,
) -> tuple[dict, dict]:
    """The Scenario JSON dict and what the conversion adds (see ``load_commonroad_with_info``)."""
    if obstacle_end not in OBSTACLE_END:
        raise ValueError(f"obstacle_end must be one of {list(OBSTACLE_END)}, got {obstacle_end!r}")
    if not margin >= 0.0:
        raise ValueError(f"margin must be >= 0 m, got {margin}")
    scenario, problem_set = read_commonroad(path)
    problem, problem_ids = _select_problem(problem_set, planning_problem_id, path)
    network = scenario.lanelet_network
    dt = float(scenario.dt)
    init = problem.initial_state
    k0 = int(init.time_step)

    v0 = getattr(init, "velocity", None)
    v0 = None if v0 is None else max(float(v0), 0.0)
    speed_iv = None
    for st in problem.goal.state_list:
        if getattr(st, "velocity", None) is not None:
            lo, hi = _interval(st.velocity)
            speed_iv = (max(lo, 0.0), max(hi, 0.0))
            break
    ego_spec_ = ego_spec(vehicle_type, desired_speed(v0, speed_iv))
    ego_d = ego_spec_.to_dict()
    unknown = set(ego or {}) - {f for f in EgoSpec.__dataclass_fields__}
    if unknown:
        raise ValueError(
            f"ego has unknown fields {sorted(unknown)}; allowed: {sorted(EgoSpec.__dataclass_fields__)}"
        )
    ego_d.update(dict(ego or {}))
    ego_spec_ = EgoSpec.from_dict(ego_d)

    start_xy = np.asarray(init.position, dtype=float)
    start = {"x": float(start_xy[0]), "y": float(start_xy[1]), "theta": _wrap(float(init.orientation))}
    if v0 is not None:
        start["v"] = v0

    lanes = [
        lanelet_polygon(np.asarray(ln.left_vertices), np.asarray(ln.right_vertices))
        for ln in network.lanelets
    ]
    start_fp = rect_polygon(start["x"], start["y"], ego_spec_.length, ego_spec_.width, start["theta"])
    lane_union = shapely.union_all(lanes) if lanes else None
    start_off_road = lane_union is not None and not lane_union.buffer(1e-6).covers(start_fp)
    if start_off_road:
        log.info(
            "%s: the recorded start footprint reaches off the lanelets; it is added to the drivable "
            "area (grown by %.2f m)",
            path,
            START_MARGIN,
        )
        lanes.append(start_fp.buffer(START_MARGIN, join_style="mitre"))
    drivable = merge_drivable(lanes, merge_tolerance) if lanes else []
    road = shapely.union_all(drivable).buffer(1e-9) if drivable else None

    statics, static_geoms = [], []
    for o in list(scenario.static_obstacles) + list(getattr(scenario, "environment_obstacle", []) or []):
        occ = o.occupancy_at_time(getattr(o.initial_state, "time_step", 0) or 0)
        if occ is None:
            continue
        polys = _static_polygons(occ, circle_sides)
        statics += polys
        static_geoms += [shapely.Polygon(p) for p in polys]

    goal, goal_region, goal_info = _goal(problem, network, start, ego_spec_, k0, dt, road, static_geoms)

    extent = [start_xy, np.array([goal["x"], goal["y"]])]
    extent += [np.asarray(p.exterior.coords) for p in drivable] + [np.asarray(p) for p in statics]
    allpts = np.vstack([np.atleast_2d(p) for p in extent])
    lo, hi = allpts.min(axis=0) - margin, allpts.max(axis=0) + margin
    if margin == 0.0 and not drivable:
        lo, hi = lo - 1.0, hi + 1.0  # a map of start and goal alone needs some room
    movers, ids = _moving_obstacles(scenario, k0, obstacle_end)

    name = str(scenario.scenario_id)
    if len(problem_ids) > 1:
        name += f":{problem.planning_problem_id}"
    d = {
        "name": name,
        "bounds": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])],
        "static_obstacles": statics,
        "ego": ego_d,
        "start": start,
        "goal": goal,
        "moving_obstacles": movers,
        "goal_region": goal_region,
        "time_step": dt,
        "source": f"{Path(path).resolve()}#{problem.planning_problem_id}",
    }
    if drivable:
        d["drivable"] = [ring(p) for p in drivable]
    info = {
        "path": str(path),
        "commonroad_io": _compat.commonroad_version(),
        "scenario_id": str(scenario.scenario_id),
        "planning_problem_id": problem.planning_problem_id,
        "planning_problem_ids": problem_ids,
        "several_planning_problems": len(problem_ids) > 1,
        "dt": dt,
        "initial_time_step": k0,
        "vehicle_type": int(vehicle_type),
        "obstacle_ids": ids,
        "start_off_lanelets": bool(start_off_road),
        **goal_info,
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
    vehicle_type: int = DEFAULT_VEHICLE_TYPE,
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping | None = None,
) -> dict:
    """Convert a CommonRoad file into the Scenario JSON dict (see ``dnfomp_nlp.scenario``), unchecked.

    path: a CommonRoad ``.xml`` (or protobuf) file. planning_problem_id: which planning problem
    (default: the first in the file). obstacle_end: ``"vanish"`` or ``"hold"`` (module docstring).
    vehicle_type: CommonRoad vehicle type (1, 2, 3) for the ego. margin: m added around the map for
    the bounds. merge_tolerance: m, the closing radius that merges neighbouring lanelets.
    circle_sides: sides of the polygon that replaces a circular static obstacle. ego: ``EgoSpec``
    fields to override. Moving obstacles are in increasing CommonRoad obstacle id.
    """
    d, _ = _convert(
        path, planning_problem_id, obstacle_end, vehicle_type, margin, merge_tolerance, circle_sides, ego
    )
    return d


def load_commonroad(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    vehicle_type: int = DEFAULT_VEHICLE_TYPE,
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping | None = None,
) -> Scenario:
    """A checked ``Scenario`` from a CommonRoad file (arguments as ``commonroad_to_dict``).

    A start in collision (for example a recorded vehicle overlapping the ego at t = 0) is a problem
    of the data; the ValueError says so and names the CommonRoad obstacle ids in the order of
    ``Scenario.moving_obstacles``.
    """
    scenario, _ = load_commonroad_with_info(
        path, planning_problem_id, obstacle_end, vehicle_type, margin, merge_tolerance, circle_sides, ego
    )
    return scenario


def load_commonroad_with_info(
    path,
    planning_problem_id: int | None = None,
    obstacle_end: str = "vanish",
    vehicle_type: int = DEFAULT_VEHICLE_TYPE,
    margin: float = 5.0,
    merge_tolerance: float = 0.05,
    circle_sides: int = 16,
    ego: Mapping | None = None,
) -> tuple[Scenario, dict]:
    """``load_commonroad`` plus what the Scenario does not carry, for solutions, reports and figures.

    The dict: ``path``, ``commonroad_io`` (version), ``scenario_id`` (str), ``planning_problem_id``
    (the one planned), ``planning_problem_ids`` (all in the file), ``several_planning_problems``,
    ``dt`` (s per time step), ``initial_time_step`` (k0, the step at plan time 0),
    ``vehicle_type``, ``obstacle_ids`` (CommonRoad id of each ``Scenario.moving_obstacles[i]``),
    ``start_off_lanelets`` (the start footprint was added to the drivable area), ``goal_kind``
    ("lanelets", "rect", "circle", "polygon" or a "+"-joined mix, or "time-only"), ``goal_state_index``
    / ``goal_states`` (which of the goal's alternative states was converted), ``goal_lanelets`` or
    ``route_lanelets`` / ``route_length`` (m) where they apply, ``lanelets`` (dicts with ``id`` and
    ``left`` / ``right`` bound arrays (n, 2), m) and ``goal_region`` (the commonroad-io GoalRegion).
    """
    d, info = _convert(
        path, planning_problem_id, obstacle_end, vehicle_type, margin, merge_tolerance, circle_sides, ego
    )
    return _checked(d, info, path), info


def goal_reached_time(info: Mapping, trajectory) -> float | None:
    """Plan time (s) of the first CommonRoad time step at which ``trajectory`` is in the goal region.

    info: the dict of ``load_commonroad_with_info``. The trajectory (footprint-centre poses, our
    convention = CommonRoad's state position) is sampled at the scenario's time steps and each
    sample (position, heading, speed in m/s from a central difference, time step) is judged by
    commonroad-io's own ``GoalRegion.is_reached`` (position set, time-step interval and, when the
    goal has them, orientation and velocity intervals). None: no time step reaches the goal.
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


def _checked(d: dict, info: dict, path) -> Scenario:
    """``check_scenario(Scenario.from_dict(d))``; a start in collision names the CommonRoad ids."""
    from dnfomp_nlp.geometry import check_scenario

    try:
        return check_scenario(Scenario.from_dict(d))
    except ValueError as err:
        if "in collision" not in str(err):
            raise
        raise ValueError(
            f"CommonRoad scenario {d['name']} ({path}): {err}. This is a problem of the CommonRoad data "
            f"(or of the ego size {d['ego']['length']} x {d['ego']['width']} m), not of the converter; "
            f"moving:i is CommonRoad obstacle ids[i], ids = {info['obstacle_ids']}"
        ) from None
