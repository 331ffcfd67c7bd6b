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

import numpy as np

from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose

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
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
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
def _random_roads(rng: np.random.Generator, lo: float, hi: float) -> list[float]:
    """Road centre lines with blocks of 40-90 m between them."""
    roads = [lo + rng.uniform(15.0, 45.0)]
    while True:
        nxt = roads[-1] + ROAD_WIDTH + rng.uniform(40.0, 90.0)
        if nxt > hi - 15.0:
            return roads
        roads.append(nxt)


def _lane_pose(rng, road_x, road_y, bounds):
    """A random pose in a lane centre of a random road, heading along the lane."""
    xmin, ymin, xmax, ymax = bounds
    if rng.random() < 0.5:
        c = float(rng.choice(road_x))
        sign = rng.choice([-1.0, 1.0])
        # driving north (+y) keeps right = east of the centre line
        return c + sign * LANE_OFFSET, float(rng.uniform(ymin + 10, ymax - 10)), math.pi / 2 * sign
    c = float(rng.choice(road_y))
    sign = rng.choice([-1.0, 1.0])
    heading = 0.0 if sign > 0 else math.pi
    return float(rng.uniform(xmin + 10, xmax - 10)), c - sign * LANE_OFFSET, heading


def _try_random_city(seed: int) -> Scenario | None:
    from dnfomp_nlp.astar import astar_trajectory
    from dnfomp_nlp.geometry import check_scenario, check_trajectory

    rng = np.random.default_rng(seed)
    bounds = _BOUNDS
    road_x = _random_roads(rng, bounds[0], bounds[2])
    road_y = _random_roads(rng, bounds[1], bounds[3])
    if len(road_x) < 2 or len(road_y) < 2:
        return None
    blocks = grid_blocks(road_x, road_y, ROAD_WIDTH, bounds)
    start = _lane_pose(rng, road_x, road_y, bounds)
    goal = _lane_pose(rng, road_x, road_y, bounds)
    # a road route is at least the straight distance and about the Manhattan one: skip hopeless
    # draws before paying for a search
    straight = math.hypot(goal[0] - start[0], goal[1] - start[1])
    manhattan = abs(goal[0] - start[0]) + abs(goal[1] - start[1])
    if straight > 350.0 or manhattan < 250.0:
        return None
    try:
        static = Scenario(f"random_city_{seed}", bounds, blocks, None, EgoSpec(), StartGoalPose(*start),
                          StartGoalPose(*goal), ())
        route = astar_trajectory(static, n_poses=200)
    except ValueError:
        return None
    if not 250.0 <= route.length <= 350.0:
        return None
    # pick an intersection the route passes in its middle part and send a car through it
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
    obs = timed_obstacle(path, speed, s_ref=s_ref, t_ref=float(route.t[k]))
    try:
        scenario = check_scenario(static.with_moving_obstacles((obs,)))
    except ValueError:  # the car starts on the ego
        return None
    if check_trajectory(scenario, route).collision_free:
        return None
    if not any(check_trajectory(scenario, route.with_times_at_speed(f * route.length / route.duration))
               .collision_free for f in (0.6, 0.75, 1.3)):
        return None
    return scenario


def random_city(seed: int) -> Scenario:
    """A random city grid (blocks 40-90 m, 14 m roads) with one random moving car.

    Start and goal are random lane poses 250-350 m of A* route apart; the car drives straight
    through an intersection on the route (random direction, 5-12 m/s) and is timed to be there
    when the ego driving the A* route at the desired speed is, so that route collides, while
    the same route at 0.6x, 0.75x or 1.3x the speed is collision-free. Draws that miss these
    properties are redrawn from seeds derived from ``seed``; the result depends only on ``seed``.
    """
    if int(seed) != seed:
        raise ValueError(f"seed must be an integer, got {seed!r}")
    ss = np.random.SeedSequence(int(seed))
    for child in ss.spawn(200):
        sc = _try_random_city(int(child.generate_state(1)[0]))
        if sc is not None:
            return _renamed(sc, f"random_city_{seed}")
    raise ValueError(f"random_city({seed}) found no valid layout in 200 draws")


def _renamed(sc: Scenario, name: str) -> Scenario:
    from dataclasses import replace

    return replace(sc, name=name)
