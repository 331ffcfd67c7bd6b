"""Built-in city scenarios (modelled on the DNFOMP paper's tests) and a random city generator.

Every built-in map is a 300 x 300 m grid of rectangular blocks with 14 m roads between them
(two 3.5 m-offset lanes per direction of travel fit side by side), road centre lines at 30, 105,
180 and 255 m in x and in y. Ego: the default EgoSpec (4.9 x 1.9 m, 40 km/h). Each scenario has
one moving car of the ego's size, timed so that the A* start trajectory driven at the desired
speed collides with it, while slowing down (or speeding up) along the same path avoids it: a
planner must use time, not just space. Times in s, lengths in m, angles in rad.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose
from formulations.se2 import cumulative_arclength

ROAD_WIDTH = 14.0  # m
LANE_OFFSET = 3.5  # m from the road centre line to a lane centre
_ROADS = (30.0, 105.0, 180.0, 255.0)
_BOUNDS = (0.0, 0.0, 300.0, 300.0)
_SAMPLE_DT = 0.5  # s between the samples of an obstacle trajectory


def grid_blocks(road_x, road_y, road_width: float, bounds) -> list[np.ndarray]:
    """Rectangular blocks (4, 2) filling ``bounds`` between straight roads.

    road_x: centre lines of the north-south roads (x, m); road_y: of the east-west roads.
    """
    xmin, ymin, xmax, ymax = bounds

    def intervals(centres, lo, hi):
        edges = [lo]
        for c in sorted(centres):
            edges += [c - road_width / 2, c + road_width / 2]
        edges.append(hi)
        return [(edges[k], edges[k + 1]) for k in range(0, len(edges), 2) if edges[k + 1] - edges[k] > 1e-9]

    blocks = []
    for x0, x1 in intervals(road_x, xmin, xmax):
        for y0, y1 in intervals(road_y, ymin, ymax):
            blocks.append(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    return blocks


def arc(centre, radius: float, a0: float, a1: float, n: int = 12) -> np.ndarray:
    """Points (n, 2) on a circle from angle a0 to a1 (rad)."""
    a = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)


def timed_obstacle(points, speed: float, s_ref: float, t_ref: float, t_end: float = 60.0,
                   length: float = 4.9, width: float = 1.9) -> MovingObstacle:
    """A car driving the polyline ``points`` (P, 2) at constant ``speed`` (m/s).

    It is at arc length ``s_ref`` (m) at time ``t_ref`` (s); sampled every 0.5 s on [0, t_end]
    (it holds the path's ends before it starts and after it finishes). Headings follow the
    polyline (vertex headings interpolated), so dense arcs give smooth turns.
    """
    pts = np.asarray(points, dtype=float)
    seg = np.diff(pts, axis=0)
    s = cumulative_arclength(pts[:, 0], pts[:, 1])
    head = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    vertex_head = np.concatenate([[head[0]], 0.5 * (head[:-1] + head[1:]), [head[-1]]])
    t = np.arange(0.0, t_end + 1e-9, _SAMPLE_DT)
    sq = np.clip(s_ref + speed * (t - t_ref), 0.0, s[-1])
    x, y = np.interp(sq, s, pts[:, 0]), np.interp(sq, s, pts[:, 1])
    return MovingObstacle(length, width, t, x, y, np.interp(sq, s, vertex_head))


def _city(name: str, start, goal, obstacle: MovingObstacle, closed=()) -> Scenario:
    """The built-in grid; ``closed`` adds rectangles (xmin, ymin, xmax, ymax) that close roads,
    so that the route a scenario is about is the only short one (no staircase shortcuts)."""
    closures = [np.array([[a, b], [c, b], [c, d], [a, d]], dtype=float) for a, b, c, d in closed]
    return Scenario(
        name=name,
        bounds=_BOUNDS,
        static_obstacles=grid_blocks(_ROADS, _ROADS, ROAD_WIDTH, _BOUNDS) + closures,
        drivable=None,
        ego=EgoSpec(),
        start=StartGoalPose(*start),
        goal=StartGoalPose(*goal),
        moving_obstacles=(obstacle,),
    )


def crossing() -> Scenario:
    """Straight through a busy intersection.

    The ego drives east in the right lane of the y = 105 road from x = 20 to x = 285 (265 m).
    A car drives north at 6 m/s in the right lane of the x = 180 road and crosses the ego's lane
    at t = 14.7 s, the moment the ego, at 40 km/h, gets there. Arriving ~2 s later (or earlier)
    is free.
    """
    v = EgoSpec().desired_speed
    x_cross, y_lane = 180.0 + LANE_OFFSET, 105.0 - LANE_OFFSET
    t_meet = (x_cross - 20.0) / v
    path = np.array([[x_cross, 0.0], [x_cross, 300.0]])
    obs = timed_obstacle(path, speed=6.0, s_ref=y_lane, t_ref=t_meet)
    return _city("crossing", (20.0, y_lane, 0.0), (285.0, y_lane, 0.0), obs)


def downtown() -> Scenario:
    """A left turn across a car that turns through the same intersection.

    The ego drives east on the y = 105 road from x = 20, turns left at the x = 180 intersection
    and drives north to (183.5, 270), about 320 m (the roads inside the L are closed, so this is
    the only short route). A car comes south on the x = 180 road at 7 m/s and turns left (east)
    through the intersection, passing the corner the ego cuts at the time the ego, at 40 km/h
    along the A* route, gets there. Had the ego been faster it would meet the car head-on in the
    north road; slowing down lets the car clear the intersection first.
    """
    v = EgoSpec().desired_speed
    r = 7.0  # the obstacle's turning radius
    x_lane = 180.0 - LANE_OFFSET
    cx, cy = x_lane + r, 105.0 - LANE_OFFSET + r
    turn = arc((cx, cy), r, math.pi, 1.5 * math.pi)
    path = np.concatenate([[[x_lane, 300.0]], turn, [[300.0, 105.0 - LANE_OFFSET]]])
    s_turn = 300.0 - cy
    # the A* route passes closest to the obstacle's turn-in point after about 156.5 m
    t_meet = 156.5 / v
    obs = timed_obstacle(path, speed=7.0, s_ref=s_turn, t_ref=t_meet)
    return _city("downtown", (20.0, 105.0 - LANE_OFFSET, 0.0), (180.0 + LANE_OFFSET, 270.0, math.pi / 2), obs,
                 closed=[(37.0, 112.0, 173.0, 300.0)])


def overpass() -> Scenario:
    """The paper's Fig. 2 case: turn across a car that drives alongside.

    The ego starts in the left (north) lane of the eastbound y = 180 road at x = 20 and must turn
    right at the x = 180 intersection to (176.5, 20) heading south, about 320 m. A car drives in
    the right lane 3 m ahead of the ego at the ego's desired speed and goes straight on. Any
    route at 40 km/h has to cross the car's lane next to it; frozen in time, the car always
    looks like it is beside the ego, so replanning against a frozen snapshot never resolves it.
    Letting the car pull ahead (slowing down) is free.
    """
    v = EgoSpec().desired_speed
    path = np.array([[0.0, 180.0 - LANE_OFFSET], [300.0, 180.0 - LANE_OFFSET]])
    obs = timed_obstacle(path, speed=v, s_ref=23.0, t_ref=0.0)
    # the roads inside the L of the route are closed: one big block x = 23 to 173, y up to 173
    return _city(
        "overpass", (20.0, 180.0 + LANE_OFFSET, 0.0), (180.0 - LANE_OFFSET, 20.0, -math.pi / 2), obs,
        closed=[(23.0, 0.0, 173.0, 173.0)],
    )


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "downtown": downtown,
    "crossing": crossing,
    "overpass": overpass,
}


# ----------------------------------------------------------------------------- random cities
#: the path's direction within the first / last ``_AGREE_SPAN`` m may differ from the start / goal
#: heading by at most ``_AGREE_ANGLE``: a turn at an intersection (about 90 degrees), never a
#: turn back (a U-turn in place reads about 180)
_AGREE_SPAN = 20.0  # m
_AGREE_ANGLE = math.radians(100.0)
#: keep start and goal this far (m, along the road) from the edge of a crossing road
_CLEAR_OF_CROSSING = 8.0
_SPEED_FACTORS = (0.6, 0.75, 1.3)


def _random_roads(rng: np.random.Generator, lo: float, hi: float) -> list[float]:
    """Road centre lines with blocks of 40-90 m between them."""
    roads = [lo + rng.uniform(15.0, 45.0)]
    while True:
        nxt = roads[-1] + ROAD_WIDTH + rng.uniform(40.0, 90.0)
        if nxt > hi - 15.0:
            return roads
        roads.append(nxt)


@dataclass(frozen=True)
class _RoadPoint:
    """A point on a road's centre line: ``vertical`` roads run north-south at x = ``centre``;
    ``along`` is the coordinate along the road (y for a vertical road, x otherwise), m."""

    vertical: bool
    centre: float
    along: float

    def lane_pose(self, direction: float) -> tuple[float, float, float]:
        """The lane-centre pose driving ``direction`` (+1 north / east, -1 south / west) along the road;
        right-hand traffic: the lane is right of the centre line."""
        if self.vertical:
            return self.centre + direction * LANE_OFFSET, self.along, math.pi / 2 * direction
        return self.along, self.centre - direction * LANE_OFFSET, 0.0 if direction > 0 else math.pi

    def unit(self) -> np.ndarray:
        return np.array([0.0, 1.0]) if self.vertical else np.array([1.0, 0.0])

    def xy(self) -> np.ndarray:
        return np.array([self.centre, self.along]) if self.vertical else np.array([self.along, self.centre])


def _road_point(rng, road_x, road_y, bounds) -> _RoadPoint | None:
    """A random centre-line point away from intersections (None when the draw lands in one)."""
    xmin, ymin, xmax, ymax = bounds
    vertical = bool(rng.random() < 0.5)
    centre = float(rng.choice(road_x if vertical else road_y))
    lo, hi = (ymin, ymax) if vertical else (xmin, xmax)
    along = float(rng.uniform(lo + 10.0, hi - 10.0))
    crossing = road_y if vertical else road_x
    if any(abs(along - c) < ROAD_WIDTH / 2 + _CLEAR_OF_CROSSING for c in crossing):
        return None
    return _RoadPoint(vertical, centre, along)


def _direction_at(route_xy: np.ndarray, s: np.ndarray, at_start: bool, span: float = 10.0) -> np.ndarray:
    """Unit direction of a route (P, 2) with arc lengths s (P,) over its first (or last) ``span`` m."""
    if at_start:
        p = np.array([np.interp(span, s, route_xy[:, 0]), np.interp(span, s, route_xy[:, 1])]) - route_xy[0]
    else:
        q = np.array([np.interp(s[-1] - span, s, route_xy[:, 0]), np.interp(s[-1] - span, s, route_xy[:, 1])])
        p = route_xy[-1] - q
    return p / max(float(np.hypot(*p)), 1e-9)


def heading_disagreement(traj, start_heading: float, goal_heading: float, span: float = _AGREE_SPAN):
    """(start, goal) largest angle (rad) between the path's direction of travel within the first / last
    ``span`` m and the start / goal heading. A U-turn in place reads about pi."""
    xy = np.stack([traj.x, traj.y], axis=1)
    seg = np.diff(xy, axis=0)
    ds = np.hypot(seg[:, 0], seg[:, 1])
    keep = ds > 1e-9
    seg, ds = seg[keep], ds[keep]
    direction = np.arctan2(seg[:, 1], seg[:, 0])
    s_mid = np.cumsum(ds) - 0.5 * ds
    first = s_mid <= span
    last = s_mid >= s_mid[-1] + 0.5 * ds[-1] - span
    first[0] = last[-1] = True
    dev_start = np.abs(np.angle(np.exp(1j * (direction[first] - start_heading)))).max()
    dev_goal = np.abs(np.angle(np.exp(1j * (direction[last] - goal_heading)))).max()
    return float(dev_start), float(dev_goal)


def _dead_end_ahead(point: _RoadPoint, direction: float, road_x, road_y) -> bool:
    """True when driving ``direction`` from ``point`` meets the map edge before a crossing road."""
    crossing = np.array(road_y if point.vertical else road_x)
    ahead = (crossing - point.along) * direction
    return not np.any(ahead > 0.0)


def _time_crossing_car(rng, route, road_x, road_y, bounds) -> MovingObstacle | None:
    """A car driving straight through an intersection the route passes in its middle part, at the
    moment the ego, driving the route at the desired speed, is there."""
    xy = np.stack([route.x, route.y], axis=1)
    inter = np.array([(x, y) for x in road_x for y in road_y])
    d = np.hypot(xy[:, None, 0] - inter[None, :, 0], xy[:, None, 1] - inter[None, :, 1])
    k_route, k_inter = np.nonzero(d < ROAD_WIDTH / 2)
    middle = (route.t[k_route] > 0.25 * route.duration) & (route.t[k_route] < 0.85 * route.duration)
    if not middle.any():
        return None
    pick = int(rng.integers(middle.sum()))
    k, ix = int(k_route[middle][pick]), int(k_inter[middle][pick])
    cx, cy = inter[ix]
    speed = float(rng.uniform(5.0, 12.0))
    sign = float(rng.choice([-1.0, 1.0]))
    if rng.random() < 0.5:
        lane = cx + sign * LANE_OFFSET
        path = np.array([[lane, bounds[1] - 50], [lane, bounds[3] + 50]])[:: int(sign)]
        s_ref = abs(route.y[k] - path[0, 1])
    else:
        lane = cy - sign * LANE_OFFSET
        path = np.array([[bounds[0] - 50, lane], [bounds[2] + 50, lane]])[:: int(sign)]
        s_ref = abs(route.x[k] - path[0, 0])
    return timed_obstacle(path, speed, s_ref=s_ref, t_ref=float(route.t[k]))


def _is_timing_test(scenario, route) -> bool:
    """The route at the desired speed hits the moving car; at one of a few other speeds it does not."""
    from dnfomp_nlp.geometry import check_trajectory

    if check_trajectory(scenario, route).collision_free:
        return False
    v = route.length / route.duration
    return any(check_trajectory(scenario, route.with_times_at_speed(f * v)).collision_free
               for f in _SPEED_FACTORS)


def _free_start_goal(scenario) -> bool:
    from dnfomp_nlp.geometry import collision_reasons

    st, gl = scenario.start, scenario.goal
    return not (collision_reasons(scenario, np.array([[st.x, st.y, st.theta, 0.0]]), include_moving=True)
                or collision_reasons(scenario, np.array([[gl.x, gl.y, gl.theta, 0.0]]), include_moving=False))


_POINT_DRAWS = 50  # start / goal point draws per map


def _draw_ends(rng, road_x, road_y, bounds, hard: bool):
    """Start and goal road points (and, when ``hard``, lane directions) that pass the cheap
    conditions, or None: (a, b, dir_a, dir_b); the default mode's directions come later (0)."""
    a, b = _road_point(rng, road_x, road_y, bounds), _road_point(rng, road_x, road_y, bounds)
    if a is None or b is None:
        return None
    straight = float(np.hypot(*(b.xy() - a.xy())))
    if not hard:
        manhattan = float(np.sum(np.abs(b.xy() - a.xy())))
        return (a, b, 0.0, 0.0) if straight <= 350.0 and manhattan >= 250.0 else None
    # the goal lies behind the start: the route has to turn around
    dir_a = float(rng.choice([-1.0, 1.0]))
    dir_b = float(rng.choice([-1.0, 1.0]))
    behind = float(np.dot(b.xy() - a.xy(), a.unit() * dir_a))
    if not (40.0 <= straight <= 200.0 and behind < -0.5 * straight):
        return None
    # neither leaving towards a dead end at the map edge nor arriving out of one: only a U-turn in
    # the road would do there, not what this case is about
    if _dead_end_ahead(a, dir_a, road_x, road_y) or _dead_end_ahead(b, -dir_b, road_x, road_y):
        return None
    return a, b, dir_a, dir_b


def _try_random_city(seed: int, name: str, hard: bool) -> Scenario | None:
    from dnfomp_nlp.astar import astar_trajectory
    from dnfomp_nlp.geometry import check_trajectory
    from dnfomp_nlp.initial_path import initial_trajectory

    rng = np.random.default_rng(seed)
    bounds = _BOUNDS
    road_x = _random_roads(rng, bounds[0], bounds[2])
    road_y = _random_roads(rng, bounds[1], bounds[3])
    if len(road_x) < 2 or len(road_y) < 2:
        return None
    blocks = grid_blocks(road_x, road_y, ROAD_WIDTH, bounds)
    # start and goal points: the cheap conditions are redrawn here, on the same map, so that the
    # redraws of the whole layout go to the expensive ones (routes, the car's timing)
    for _ in range(_POINT_DRAWS):
        ends = _draw_ends(rng, road_x, road_y, bounds, hard)
        if ends is not None:
            break
    else:
        return None
    a, b, dir_a, dir_b = ends
    if not hard:
        # headings from the grid route between the centre-line points: leave along it, arrive along it
        probe = Scenario(name, bounds, blocks, None, EgoSpec(), StartGoalPose(*a.xy(), 0.0),
                         StartGoalPose(*b.xy(), 0.0), ())
        try:  # a coarse grid is enough for the directions and a first length filter
            grid = astar_trajectory(probe, n_poses=200, resolution=1.0)
        except ValueError:
            return None
        if not 240.0 <= grid.length <= 360.0:
            return None
        gxy = np.stack([grid.x, grid.y], axis=1)
        dir_a = 1.0 if np.dot(_direction_at(gxy, grid.arclength, True), a.unit()) >= 0 else -1.0
        dir_b = 1.0 if np.dot(_direction_at(gxy, grid.arclength, False), b.unit()) >= 0 else -1.0
    static = Scenario(name, bounds, blocks, None, EgoSpec(), StartGoalPose(*a.lane_pose(dir_a)),
                      StartGoalPose(*b.lane_pose(dir_b)), ())
    if not _free_start_goal(static):
        return None
    try:
        route = initial_trajectory(static)  # as plan() starts from it
    except ValueError:
        return None
    if hard:
        if not 100.0 <= route.length <= 500.0:
            return None
        routes = (route,)
    else:
        try:
            grid = astar_trajectory(static)  # the 100 poses plan() and the tests use
        except ValueError:
            return None
        if not (250.0 <= grid.length <= 350.0 and 250.0 <= route.length <= 350.0):
            return None
        if any(max(heading_disagreement(r, static.start.theta, static.goal.theta)) > _AGREE_ANGLE
               for r in (grid, route)):
            return None
        if not check_trajectory(static, grid, include_moving=False).collision_free:
            return None
        routes = (route, grid)
    obs = _time_crossing_car(rng, route, road_x, road_y, bounds)
    if obs is None:
        return None
    try:  # (a Scenario that checks its start against the cars at t = 0 raises here)
        scenario = static.with_moving_obstacles((obs,))
    except ValueError:
        return None
    if not _free_start_goal(scenario):
        return None
    if not all(_is_timing_test(scenario, r) for r in routes):
        return None
    return scenario


def _check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer, got {type(seed).__name__} {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return int(seed)


def random_city(seed: int, hard: bool = False) -> Scenario:
    """A random city grid (blocks 40-90 m, 14 m roads) with one random moving car.

    Start and goal are lane-centre poses (right-hand traffic) at least 15 m from any intersection.
    Default: they are 250-350 m of route apart, and each heading is the direction the route leaves
    the start / arrives at the goal, so both the grid A* route (``astar_trajectory``) and the
    heading-aware initial path (``initial_path.initial_trajectory``) start and end along the
    headings (within 100 degrees over their first / last 20 m: at most a turn at an intersection,
    never a turn back). ``hard=True``: the goal lies behind the start (40-200 m away, more behind it
    than beside it) with a random lane direction, so the route must turn around (at an
    intersection, around a block); the heading-aware path is 100-500 m; the start never faces a
    dead end at the map edge, and the goal is never reached out of one.

    The car drives straight through an intersection in the middle part of the heading-aware path
    (random direction, 5-12 m/s), timed to be there when the ego driving that path at the desired
    speed is, so that path collides, while the same path at 0.6x, 0.75x or 1.3x the speed is
    collision-free; in the default mode the same holds for the grid A* route (both with the default
    100 poses, as ``plan()`` uses them: other pose counts time the route a little differently, so a
    near hit can become a near miss). Draws that miss these
    properties are redrawn from seeds derived from ``seed``; the result depends only on ``seed``
    and ``hard`` (and on the code: the routes decide which draws pass and when the car comes, so a
    change to ``initial_trajectory`` can change the maps). Name: ``random_city_<seed>`` or
    ``random_city_hard_<seed>``.
    """
    seed = _check_seed(seed)
    if not isinstance(hard, (bool, np.bool_)):
        raise TypeError(f"hard must be True or False, got {type(hard).__name__} {hard!r}")
    name = f"random_city_hard_{seed}" if hard else f"random_city_{seed}"
    ss = np.random.SeedSequence([seed, 1] if hard else seed)
    for child in ss.spawn(300):
        sc = _try_random_city(int(child.generate_state(1)[0]), name, bool(hard))
        if sc is not None:
            return sc
    raise ValueError(f"random_city({seed}, hard={bool(hard)}) found no valid layout in 300 draws")
