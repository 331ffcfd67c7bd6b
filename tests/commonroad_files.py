"""Small CommonRoad files written with commonroad-io itself, for the CommonRoad tests (helpers, no tests).

The same code writes them under commonroad-io 2024.3 (``commonroad.geometry.shape``) and 2026.1
(``commonroad.geometry.occupancy`` / ``obstacle_shapes``): the few shape constructors that differ
are chosen here by what the installed version has.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

with warnings.catch_warnings():  # commonroad-io 2024.3's protobuf modules warn on import
    warnings.simplefilter("ignore", DeprecationWarning)
    pytest.importorskip("commonroad")
    import commonroad.common.file_reader  # noqa: F401

from commonroad.common.file_writer import CommonRoadFileWriter, FileFormat, OverwriteExistingFile  # noqa: E402
from commonroad.common.util import AngleInterval, Interval  # noqa: E402
from commonroad.planning.goal import GoalRegion  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet  # noqa: E402
from commonroad.prediction.prediction import TrajectoryPrediction  # noqa: E402
from commonroad.scenario.lanelet import Lanelet, LaneletType  # noqa: E402
from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType, StaticObstacle  # noqa: E402
from commonroad.scenario.scenario import Scenario as CrScenario  # noqa: E402
from commonroad.scenario.scenario import ScenarioID, Tag  # noqa: E402
from commonroad.scenario.state import CustomState, InitialState, KSState  # noqa: E402
from commonroad.scenario.trajectory import Trajectory as CrTrajectory  # noqa: E402
from shapely.geometry import Point  # noqa: E402
from shapely.geometry import Polygon as ShapelyPolygon  # noqa: E402

try:  # commonroad-io 2026.1
    from commonroad.geometry.obstacle_shapes.circle_obstacle_shape import CircleObstacleShape
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.geometry.occupancy.circle_occupancy import CircleOccupancy
    from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup
    from commonroad.geometry.occupancy.polygon_occupancy import PolygonOccupancy
    from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy

    NEW_API = True
except ImportError:  # commonroad-io 2024.3
    from commonroad.geometry.shape import Circle, Rectangle, ShapeGroup
    from commonroad.geometry.shape import Polygon as CrPolygon

    NEW_API = False

DT = 0.1
ROAD_LENGTH = 100.0
LANE = 3.5
OBS_X0, OBS_V, OBS_STEPS = 20.0, 10.0, 20  # moving car in the left lane: x = 20 + 10 t, t <= 2 s
OBS_LENGTH, OBS_WIDTH = 4.5, 2.0


# --------------------------------------------------------------------------- shapes, either line
def rect(length: float, width: float, center=(0.0, 0.0), orientation: float = 0.0):
    """A goal-position rectangle (m, rad)."""
    if NEW_API:
        return RectOccupancy(rect_center=Point(*center), width=width, length=length, orientation=orientation)
    return Rectangle(length, width, center=np.array(center, dtype=float), orientation=orientation)


def circle(radius: float, center=(0.0, 0.0)):
    if NEW_API:
        return CircleOccupancy(radius=radius, circle_center=Point(*center))
    return Circle(radius, center=np.array(center, dtype=float))


def polygon(vertices):
    if NEW_API:
        return PolygonOccupancy(ShapelyPolygon(vertices))
    return CrPolygon(np.asarray(vertices, dtype=float))


def group(shapes):
    if NEW_API:
        return OccupancyGroup(tuple(shapes))
    return ShapeGroup(list(shapes))


def rect_shape(length: float, width: float):
    """An obstacle shape (centred at the obstacle's position)."""
    if NEW_API:
        return RectObstacleShape(width=width, length=length)
    return Rectangle(length, width)


def circle_shape(radius: float):
    if NEW_API:
        return CircleObstacleShape(radius=radius)
    return Circle(radius)


# --------------------------------------------------------------------------- scenario pieces
def lanelet(lid: int, y_right: float, x0: float = 0.0, length: float = ROAD_LENGTH, **adj) -> Lanelet:
    x = np.linspace(x0, x0 + length, 11)
    right = np.column_stack([x, np.full_like(x, y_right)])
    left = right + [0.0, LANE]
    return Lanelet(left, 0.5 * (left + right), right, lid, lanelet_type={LaneletType.URBAN}, **adj)


def state(step: int, x: float, y: float, theta: float, v: float, initial: bool = False):
    cls = InitialState if initial else KSState
    extra = {"yaw_rate": 0.0, "slip_angle": 0.0, "acceleration": 0.0} if initial else {"steering_angle": 0.0}
    return cls(time_step=step, position=np.array([x, y]), orientation=theta, velocity=v, **extra)


def goal_state(position="rect", orientation=(0.1, 0.3), velocity=None, steps=(10, 100)) -> CustomState:
    """A goal state; position: "rect" (x in [75, 85], y in [2, 5]), "circle" (radius 3 at (80, 3.5)),
    "polygon" (a triangle), "group" (two rectangles), None (time only) or a shape."""
    attrs = {"time_step": Interval(*steps)}
    shapes = {
        "rect": lambda: rect(10.0, 3.0, (80.0, 3.5)),
        "circle": lambda: circle(3.0, (80.0, 3.5)),
        "polygon": lambda: polygon([(74.0, 2.0), (86.0, 2.0), (80.0, 5.0)]),
        "group": lambda: group([rect(4.0, 3.0, (72.0, 3.5)), rect(4.0, 3.0, (88.0, 3.5))]),
    }
    if isinstance(position, str):
        attrs["position"] = shapes[position]()
    elif position is not None:
        attrs["position"] = position
    if orientation is not None:
        attrs["orientation"] = AngleInterval(*orientation)
    if velocity is not None:
        attrs["velocity"] = Interval(*velocity)
    return CustomState(**attrs)


def write_road(
    path,
    goal=None,
    v0=10.0,
    obstacle_start_step=0,
    lanelet_goal=False,
    obs_x0=OBS_X0,
    obs_y=LANE,
    start=(10.0, 0.0, 0.0),
    extra_problems=0,
    moving=True,
    static=True,
    name="road.xml",
) -> str:
    """A straight two-lane road (lanelets 1: y in [-1.75, 1.75], 2: y in [1.75, 5.25], x in [0, 100],
    lanelet 3 continuing lane 1 to x = 200), one car driving in lane 2 from ``obs_x0`` at 10 m/s for
    2 s, a circular static obstacle (r 0.8 m at (60, 4)), the ego starting at ``start`` with ``v0``."""
    sc = CrScenario(DT, ScenarioID(map_name="Test", map_id=1))
    sc.add_objects(lanelet(1, -0.5 * LANE, adjacent_left=2, adjacent_left_same_direction=True, successor=[3]))
    sc.add_objects(lanelet(2, 0.5 * LANE, adjacent_right=1, adjacent_right_same_direction=True))
    sc.add_objects(lanelet(3, -0.5 * LANE, x0=ROAD_LENGTH, predecessor=[1]))
    if moving:
        shape = rect_shape(OBS_LENGTH, OBS_WIDTH)
        k0 = obstacle_start_step
        states = [
            state(k, obs_x0 + OBS_V * DT * (k - k0), obs_y, 0.0, OBS_V)
            for k in range(k0 + 1, k0 + OBS_STEPS + 1)
        ]
        first = state(k0, obs_x0, obs_y, 0.0, OBS_V, initial=True)
        prediction = TrajectoryPrediction(CrTrajectory(k0 + 1, states), shape)
        sc.add_objects(DynamicObstacle(42, ObstacleType.CAR, shape, first, prediction))
    if static:
        sc.add_objects(StaticObstacle(7, ObstacleType.PARKED_VEHICLE, circle_shape(0.8),
                                      state(0, 60.0, 4.0, 0.0, 0.0, initial=True)))  # fmt: skip
    if lanelet_goal:
        lane2 = sc.lanelet_network.find_lanelet_by_id(2)
        poly = polygon(np.vstack([lane2.left_vertices, lane2.right_vertices[::-1]]))
        goal_region = GoalRegion([CustomState(time_step=Interval(10, 100), position=group([poly]))],
                                 lanelets_of_goal_position={0: [2]})  # fmt: skip
    else:
        goal_region = GoalRegion([goal if goal is not None else goal_state()])
    problems = [PlanningProblem(100, state(0, *start, v0, initial=True), goal_region)]
    for i in range(extra_problems):
        problems.append(PlanningProblem(200 + i, state(0, 10.0, LANE, 0.0, v0, initial=True),
                                        GoalRegion([goal_state()])))  # fmt: skip
    out = str(path / name)
    meta = {"author": "tests", "affiliation": "tests", "source": "tests", "tags": {Tag.SIMULATED}}
    writer = CommonRoadFileWriter(sc, PlanningProblemSet(problems), file_format=FileFormat.XML, **meta)
    writer.write_to_file(out, OverwriteExistingFile.ALWAYS)
    return out
