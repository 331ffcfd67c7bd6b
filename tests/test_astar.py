import math

import numpy as np
import pytest

from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.scenario import EgoSpec, Scenario, StartGoalPose


def _wall_scenario(gap_top: float) -> Scenario:
    # a wall at x in [45, 55] with a gap between y = 80 and gap_top
    walls = [[[45, 0], [55, 0], [55, 80], [45, 80]], [[45, gap_top], [55, gap_top], [55, 100], [45, 100]]]
    return Scenario("wall", (0, 0, 100, 100), walls, None, EgoSpec(), StartGoalPose(20, 20, 0.3),
                    StartGoalPose(80, 20, -0.2), ())


def test_path_through_gap_has_the_contract_shape():
    sc = _wall_scenario(95.0)
    tr = astar_trajectory(sc, n_poses=60)
    assert tr.n == 60
    assert np.allclose(tr.poses[0, :3], [20, 20, 0.3]) and np.allclose(tr.poses[-1, :3], [80, 20, -0.2])
    assert tr.t[0] == 0.0 and np.allclose(tr.speeds, sc.ego.desired_speed)
    seg = np.hypot(np.diff(tr.x), np.diff(tr.y))
    # uniform arc length along the path; a chord across a corner of the path is shorter (by the
    # cosine of half the corner's turn, here at most ~60 degrees)
    assert seg.min() > 0.8 * seg.max() and np.mean(np.isclose(seg, seg.max())) > 0.9
    assert check_trajectory(sc, tr).collision_free
    # it goes through the gap, and not much longer than the taut string around the wall ends
    assert tr.y.max() > 80.0
    taut = 2 * math.hypot(50 - 20, 80 + 2.63 - 20)
    assert tr.length < 1.1 * taut
    # headings follow the direction of travel in the middle
    mid = slice(5, -5)
    d = np.arctan2(np.gradient(tr.y), np.gradient(tr.x))
    assert np.max(np.abs(np.angle(np.exp(1j * (tr.theta[mid] - d[mid]))))) < 0.5


def test_no_path_is_a_clear_error():
    with pytest.raises(ValueError, match="no A\\* path"):
        astar_trajectory(_wall_scenario(81.0))  # a 1 m gap: the car does not fit
    with pytest.raises(ValueError, match="n_poses"):
        astar_trajectory(_wall_scenario(95.0), n_poses=1)


def test_narrow_corridor_uses_the_tight_inflation():
    # a 4 m corridor: too narrow for the circumscribed disc, fine for half the width plus margin
    walls = [[[0, 0], [100, 0], [100, 48], [0, 48]], [[0, 52], [100, 52], [100, 100], [0, 100]]]
    sc = Scenario("corridor", (0, 0, 100, 100), walls, None, EgoSpec(), StartGoalPose(10, 50, 0),
                  StartGoalPose(90, 50, 0), ())
    tr = astar_trajectory(sc, n_poses=20)
    assert np.allclose(tr.y, 50.0) and check_trajectory(sc, tr).collision_free


