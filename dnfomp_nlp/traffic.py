"""Traffic cases: small road maps where one or two other cars force the ego to react.

Every case is a function returning a deterministic :class:`Scenario` (keyword parameters change
the situation; the defaults are the registered case), collected in ``TRAFFIC_CASES``. Roads are
CommonRoad-like: 3.5 m lanes given as a ``drivable`` area (the footprint must stay inside it), no
static polygons; the ego is the default EgoSpec (4.9 x 1.9 m, 40 km/h, curvature 0.2 1/m) and
drives east. Each case is built so that the naive plan (the lane route at the desired speed, which
is also what ``astar_trajectory`` and ``initial_trajectory`` return there) collides with a car,
while a plan that brakes, waits or changes lane is collision-free (``tests/test_traffic.py``
builds one per case).

Other cars are MovingObstacles sampled every 0.5 s over 0-60 s at constant speed along a polyline
(``scenarios.timed_obstacle``). The stalled car is a MovingObstacle with a constant pose, not a
static polygon: it is a vehicle (CommonRoad records a stopped car as a dynamic obstacle with zero
speed), and as a polygon the static initial path would already drive around it, so the case would
no longer test that a planner reacts to a car in its lane.

Units: m, s, rad, m/s.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose
from dnfomp_nlp.scenarios import timed_obstacle

LANE = 3.5  # m, lane width
_T_END = 60.0  # s, the cars' trajectories cover [0, _T_END]


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def _lane_change(x_from: float, x_to: float, y_from: float, y_to: float, n: int = 16) -> np.ndarray:
    """Points (n, 2) of a smooth (cosine) lane change from (x_from, y_from) to (x_to, y_to)."""
    u = np.linspace(0.0, 1.0, n)
    y = y_from + (y_to - y_from) * 0.5 * (1 - np.cos(math.pi * u))
    return np.stack([x_from + u * (x_to - x_from), y], axis=1)


def _standing(x: float, y: float, theta: float, length: float = 4.9, width: float = 1.9) -> MovingObstacle:
    t = np.array([0.0, _T_END])
    return MovingObstacle(length, width, t, np.full(2, x), np.full(2, y), np.full(2, theta))


def _scenario(name: str, bounds, drivable, start, goal, cars) -> Scenario:
    return Scenario(name=name, bounds=bounds, static_obstacles=[], drivable=drivable, ego=EgoSpec(),
                    start=StartGoalPose(*start), goal=StartGoalPose(*goal), moving_obstacles=tuple(cars))


# ----------------------------------------------------------------------------- cases
def head_on(oncoming_speed: float = 14.0, merge_x: float = 140.0, shoulder: float = 2.5) -> Scenario:
    """A car overtaking on a two-lane road comes head-on in the ego's lane.

    Road x = 0-250 m, the ego's eastbound lane y in [-3.5, 0], the westbound lane [0, 3.5] and a
    ``shoulder`` (m) right of the ego's lane. A westbound car at ``oncoming_speed`` (m/s) overtakes
    a car doing 8 m/s in its own lane, driving in the ego's lane until x = ``merge_x`` and merging
    back over the next 30 m. Driven at 40 km/h the ego meets it at x ~ 150 m, before it merges. A
    good plan yields: it brakes (to ~5 m/s) so that the car is back in its lane before they meet,
    and/or moves onto the shoulder while the car passes; it never swerves left (the overtaken car).
    """
    v = EgoSpec().desired_speed
    y_ego, y_other = -LANE / 2, LANE / 2
    x_start, x_meet = 10.0, 150.0
    t_meet = (x_meet - x_start) / v
    path = np.concatenate([[[400.0, y_ego]], _lane_change(merge_x, merge_x - 30.0, y_ego, y_other),
                           [[-200.0, y_other]]])
    overtaker = timed_obstacle(path, oncoming_speed, s_ref=400.0 - x_meet, t_ref=t_meet, t_end=_T_END)
    # the overtaken car is 20 m behind the overtaker when the overtaker starts to merge back
    t_merge = t_meet + (x_meet - merge_x) / oncoming_speed
    overtaken = timed_obstacle(np.array([[400.0, y_other], [-200.0, y_other]]), 8.0,
                               s_ref=400.0 - (merge_x + 20.0), t_ref=t_merge, t_end=_T_END)
    drivable = [_box(0.0, -LANE - shoulder, 250.0, LANE)]
    return _scenario("head_on", (0.0, -10.0, 250.0, 10.0), drivable, (x_start, y_ego, 0.0),
                     (240.0, y_ego, 0.0), (overtaker, overtaken))


def _crossing_road_map(cross_x: tuple[float, ...], length: float):
    """A 7 m east-west road along y = 0 crossed by 7 m north-south roads at ``cross_x``."""
    half = 60.0
    drivable = [_box(0.0, -LANE, length, LANE)] + [_box(c - LANE, -half, c + LANE, half) for c in cross_x]
    return (0.0, -half, length, half), drivable


def _crosser(x_road: float, northbound: bool, speed: float, t_at_ego_lane: float) -> MovingObstacle:
    """A car driving straight through the crossing at x_road, in its right lane, reaching the centre
    of the ego's lane (y = -1.75) at ``t_at_ego_lane`` s."""
    y_ego = -LANE / 2
    if northbound:
        lane = x_road + LANE / 2
        path = np.array([[lane, -200.0], [lane, 200.0]])
        s_ref = y_ego + 200.0
    else:
        lane = x_road - LANE / 2
        path = np.array([[lane, 200.0], [lane, -200.0]])
        s_ref = 200.0 - y_ego
    return timed_obstacle(path, speed, s_ref=s_ref, t_ref=t_at_ego_lane, t_end=_T_END)


def two_crossing(speed: float = 8.0, lag: float = 1.0) -> Scenario:
    """Two cars cross an intersection at once, one from each side.

    The ego drives east through the intersection of a 7 m east-west road with a 7 m north-south
    road at x = 100 (start x = 10, goal x = 190, 180 m). A car from the ego's left (southbound) and
    one from its right (northbound), both at ``speed`` m/s, reach the ego's lane when the ego at
    40 km/h does, the second ``lag`` s later: slowing down a little meets the second car. A good
    plan brakes enough to let both pass (arrives ~3 s later) and then drives on.
    """
    v = EgoSpec().desired_speed
    x_start, x_c = 10.0, 100.0
    bounds, drivable = _crossing_road_map((x_c,), 200.0)
    t_left = (x_c - LANE / 2 - x_start) / v  # the ego's centre at the southbound lane
    t_right = (x_c + LANE / 2 - x_start) / v
    cars = (_crosser(x_c, False, speed, t_left), _crosser(x_c, True, speed, t_right + lag))
    return _scenario("two_crossing", bounds, drivable, (x_start, -LANE / 2, 0.0), (190.0, -LANE / 2, 0.0),
                     cars)


def double_crossing(speed: float = 8.0, slowdown: float = 0.8) -> Scenario:
    """Crossings at two intersections in a row, each timed against the ego.

    The ego drives east along a 7 m road with 7 m crossing roads at x = 70 and x = 150 (start x = 10,
    goal x = 210). A northbound car reaches the ego's lane at the first crossing when the ego at
    40 km/h does; a southbound car reaches it at the second crossing when an ego that drove the
    whole way at ``slowdown`` x 40 km/h does: the naive plan hits the first car, the obvious fix
    (a constant slower speed) the second. A good plan slows down further (or brakes before the
    first crossing and speeds up again) so that both cars pass.
    """
    v = EgoSpec().desired_speed
    x_start, x1, x2 = 10.0, 70.0, 150.0
    bounds, drivable = _crossing_road_map((x1, x2), 220.0)
    t1 = (x1 + LANE / 2 - x_start) / v
    t2 = (x2 - LANE / 2 - x_start) / (slowdown * v)
    cars = (_crosser(x1, True, speed, t1), _crosser(x2, False, speed, t2))
    return _scenario("double_crossing", bounds, drivable, (x_start, -LANE / 2, 0.0), (210.0, -LANE / 2, 0.0),
                     cars)


def stalled(stalled_x: float = 100.0, oncoming_speed: float = 10.0) -> Scenario:
    """A car stalled in the ego's lane; the ego goes around it in the oncoming lane.

    Two-lane road x = 0-200 m; the ego drives east in y in [-3.5, 0] from x = 10 to x = 190. A car
    stands in the ego's lane at x = ``stalled_x`` (a MovingObstacle with a constant pose: see the
    module doc). An oncoming car in the westbound lane at ``oncoming_speed`` m/s passes the stalled
    car 5 s before the ego at 40 km/h reaches it, so pulling out early meets it head-on. A good plan
    stays in its lane until the oncoming car has passed, goes round the stalled car in the
    westbound lane (a ~3.5 m lateral move, within the curvature limit) and returns to its lane.
    """
    v = EgoSpec().desired_speed
    x_start, y_ego, y_other = 10.0, -LANE / 2, LANE / 2
    t_reach = (stalled_x - x_start) / v
    oncoming = timed_obstacle(np.array([[400.0, y_other], [-200.0, y_other]]), oncoming_speed,
                              s_ref=400.0 - stalled_x, t_ref=t_reach - 5.0, t_end=_T_END)
    drivable = [_box(0.0, -LANE, 200.0, LANE)]
    return _scenario("stalled", (0.0, -10.0, 200.0, 10.0), drivable, (x_start, y_ego, 0.0),
                     (190.0, y_ego, 0.0), (_standing(stalled_x, y_ego, 0.0), oncoming))


def faster_behind(speed_behind: float = 18.0, gap: float = 30.0) -> Scenario:
    """A faster car comes up from behind in the ego's lane.

    A two-lane eastbound road (x = 0-250 m): right lane y in [-3.5, 0], left (passing) lane [0, 3.5].
    The ego starts in the left lane at x = 30 (goal: left lane, x = 240); a car ``gap`` m behind
    (centre to centre) in the same lane does ``speed_behind`` m/s, faster than the ego may drive
    (40 km/h is its speed limit), and would run into it after ~3.5 s. A good plan moves over to
    the right lane within the first ~30 m, lets the car pass and moves back to the left lane for
    the goal.
    """
    x_start, y_left = 30.0, LANE / 2
    behind = timed_obstacle(np.array([[-100.0, y_left], [500.0, y_left]]), speed_behind,
                            s_ref=x_start - gap + 100.0, t_ref=0.0, t_end=_T_END)
    drivable = [_box(0.0, -LANE, 250.0, LANE)]
    return _scenario("faster_behind", (0.0, -10.0, 250.0, 10.0), drivable, (x_start, y_left, 0.0),
                     (240.0, y_left, 0.0), (behind,))


def follow_slower(slow_speed: float = 6.0, turn_x: float = 120.0) -> Scenario:
    """A slower car ahead on a single-lane road; it turns off into a side road.

    A one-lane road (3.5 m: no room to pass) along y = 0, x = 0-250 m, with a one-lane side road
    going north at x = ``turn_x``. The ego drives east from x = 10 to x = 240; a car starts 20 m
    ahead (centre to centre) at ``slow_speed`` m/s and turns left into the side road (radius 7 m).
    Driven at 40 km/h the ego runs into it within ~3 s. A good plan follows it at a safe gap until
    it has cleared the main road, then accelerates to 40 km/h and reaches the goal.
    """
    x_start = 10.0
    r = 7.0
    side_x = turn_x
    turn = np.stack([side_x - r + r * np.sin(np.linspace(0, math.pi / 2, 12)),
                     r - r * np.cos(np.linspace(0, math.pi / 2, 12))], axis=1)
    path = np.concatenate([[[x_start + 20.0, 0.0]], turn, [[side_x, 200.0]]])
    slow = timed_obstacle(path, slow_speed, s_ref=0.0, t_ref=0.0, t_end=_T_END)
    half = LANE / 2
    # the side road widens into the corner so that the turning car stays on the road
    corner = np.array([[side_x - r - 2.0, half], [side_x + half, half], [side_x + half, r + 2.0],
                       [side_x - half, r + 2.0]])
    drivable = [_box(0.0, -half, 250.0, half), _box(side_x - half, half, side_x + half, 60.0), corner]
    return _scenario("follow_slower", (0.0, -10.0, 250.0, 60.0), drivable, (x_start, 0.0, 0.0),
                     (240.0, 0.0, 0.0), (slow,))


def cut_in(speed: float = 8.0, ahead: float = 35.0, cut_gap: float = 9.0) -> Scenario:
    """A car from the adjacent lane cuts in in front of the ego.

    A two-lane eastbound road (x = 0-250 m); the ego drives in the right lane (y = -1.75) from x = 10
    to x = 240. A car ``ahead`` m ahead in the left lane at ``speed`` m/s (slower than the ego)
    moves into the ego's lane over 20 m, starting when the ego at 40 km/h is ``cut_gap`` m (centre
    to centre) behind it, and drives on there at the same speed. A good plan brakes to follow it
    at a safe gap (or moves to the now free left lane and passes it).
    """
    v = EgoSpec().desired_speed
    x_start, y_right, y_left = 10.0, -LANE / 2, LANE / 2
    x_car0 = x_start + ahead
    t_cut = (ahead - cut_gap) / (v - speed)  # the ego at desired speed is cut_gap behind it then
    x_cut = x_car0 + speed * t_cut
    path = np.concatenate([[[x_car0, y_left]], _lane_change(x_cut, x_cut + 20.0, y_left, y_right),
                           [[500.0, y_right]]])
    car = timed_obstacle(path, speed, s_ref=0.0, t_ref=0.0, t_end=_T_END)
    drivable = [_box(0.0, -LANE, 250.0, LANE)]
    return _scenario("cut_in", (0.0, -10.0, 250.0, 10.0), drivable, (x_start, y_right, 0.0),
                     (240.0, y_right, 0.0), (car,))


TRAFFIC_CASES: dict[str, Callable[[], Scenario]] = {
    "head_on": head_on,
    "two_crossing": two_crossing,
    "double_crossing": double_crossing,
    "stalled": stalled,
    "faster_behind": faster_behind,
    "follow_slower": follow_slower,
    "cut_in": cut_in,
}
