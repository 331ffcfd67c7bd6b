"""The goal heading on the branch of the start heading (``commonroad.loader.goal_branch``).

The NLP's heading is continuous from the start and its goal row bounds theta_N - goal_theta without
wrapping. A car driving west (heading near pi) towards a goal whose lane heading CommonRoad gives
as -pi would have to turn by 2 pi to meet a goal heading on that branch. The road here, written
with commonroad-io, is one westbound lane; the last test runs IPOPT with a small map field.
"""

import math

import numpy as np
import pytest
import torch

pytest.importorskip("commonroad")
torch.set_num_threads(1)

from commonroad.common.file_writer import CommonRoadFileWriter, FileFormat, OverwriteExistingFile  # noqa: E402
from commonroad.planning.goal import GoalRegion  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet  # noqa: E402
from commonroad.scenario.lanelet import Lanelet, LaneletType  # noqa: E402
from commonroad.scenario.scenario import Scenario as CrScenario  # noqa: E402
from commonroad.scenario.scenario import ScenarioID, Tag  # noqa: E402
from commonroad_files import DT, LANE, goal_state, rect, state  # noqa: E402
from small_fields import SMALL_MAP_FIELD  # noqa: E402

from dnfomp_nlp.commonroad import load_commonroad  # noqa: E402
from dnfomp_nlp.commonroad.loader import goal_branch  # noqa: E402
from dnfomp_nlp.planning import initial_path, plan  # noqa: E402
from dnfomp_nlp.scenario import problem_from_scenario  # noqa: E402

START_THETA = math.pi - 0.02  # rad: heading west, a little to the left of it


@pytest.fixture
def westbound(tmp_path):
    """One lane, y in [-1.75, 1.75], x from 100 to 0 (driving direction -x); the ego at (90, 0) at
    10 m/s heading ``START_THETA``; goal: x in [25, 35] of the lane, no orientation, steps 10..100."""
    sc = CrScenario(DT, ScenarioID(map_name="West", map_id=1))
    x = np.linspace(100.0, 0.0, 11)
    left = np.column_stack([x, np.full_like(x, -0.5 * LANE)])  # the left of a westbound car is -y
    right = np.column_stack([x, np.full_like(x, 0.5 * LANE)])
    sc.add_objects(Lanelet(left, 0.5 * (left + right), right, 1, lanelet_type={LaneletType.URBAN}))
    goal = GoalRegion([goal_state(rect(10.0, 3.0, (30.0, 0.0)), orientation=None, steps=(10, 100))])
    problem = PlanningProblem(100, state(0, 90.0, 0.0, START_THETA, 10.0, initial=True), goal)
    out = str(tmp_path / "west.xml")
    meta = {"author": "tests", "affiliation": "tests", "source": "tests", "tags": {Tag.SIMULATED}}
    writer = CommonRoadFileWriter(sc, PlanningProblemSet([problem]), file_format=FileFormat.XML, **meta)
    writer.write_to_file(out, OverwriteExistingFile.ALWAYS)
    return out


def test_goal_branch_is_within_pi_of_the_start():
    assert goal_branch(-math.pi + 0.01, math.pi - 0.02) == pytest.approx(math.pi + 0.01)
    assert goal_branch(0.3, 0.1) == pytest.approx(0.3)
    assert goal_branch(-3.1096, 1.5217) == pytest.approx(-3.1096 + 2 * math.pi)  # USA_Peach-4_8_T-1
    for g in np.linspace(-7.0, 7.0, 29):
        for s in (-3.0, 0.0, 2.5):
            b = goal_branch(g, s)
            assert abs(b - s) <= math.pi + 1e-12
            assert math.isclose(math.remainder(b - g, 2 * math.pi), 0.0, abs_tol=1e-9)


def test_the_initial_path_meets_the_nlp_goal_row(westbound):
    sc = load_commonroad(westbound)
    assert abs(sc.goal.theta - sc.start.theta) <= math.pi
    assert sc.goal.theta == pytest.approx(math.pi)  # the lane heading, on the start's branch
    problem = problem_from_scenario(sc, 100)
    start = initial_path(sc, 100)
    tol = problem.goal_box[2]
    # the NLP's goal row: theta_N - goal_theta within the tolerance, unwrapped
    assert abs(start.theta[-1] - problem.goal[2]) <= tol


def test_ipopt_drives_west_without_a_loop(westbound):
    sc = load_commonroad(westbound)
    result = plan(sc, method="ipopt", seed=0, **SMALL_MAP_FIELD)
    assert result.status == "solved", (result.status, result.message)
    theta = result.trajectory.theta
    assert np.max(np.abs(theta - math.pi)) < 0.5  # it keeps heading west: no turn by 2 pi
    assert result.metrics["length"] < 70.0  # 55-65 m from x = 90 into the goal box at x in [25, 35]
