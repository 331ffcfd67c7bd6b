import math
import pickle

import numpy as np
import pytest
import shapely

from dnfomp_nlp.geometry import (
    check_trajectory,
    clearances,
    collision_mask,
    component_masks,
    label_function,
    rectangle_corners,
)
from dnfomp_nlp.scenario import EgoSpec, MovingObstacle, Scenario, StartGoalPose
from dnfomp_nlp.scenarios import SCENARIOS
from dnfomp_nlp.trajectory import Trajectory


def _brute_force(sc: Scenario, poses: np.ndarray, include_moving=True) -> np.ndarray:
    """Shapely, one predicate per cause, no shortcuts."""
    ego = sc.ego
    rects = shapely.polygons(rectangle_corners(poses[:, 0], poses[:, 1], poses[:, 2], ego.length, ego.width))
    hit = ~shapely.within(rects, shapely.box(*sc.bounds))
    if sc.static_obstacles:
        hit |= shapely.intersects(rects, shapely.union_all([shapely.Polygon(p) for p in sc.static_obstacles]))
    if sc.drivable is not None:
        hit |= ~shapely.covered_by(rects, shapely.union_all([shapely.Polygon(p) for p in sc.drivable]))
    if include_moving:
        for ob in sc.moving_obstacles:
            q = ob.pose_at(poses[:, 3])
            orects = shapely.polygons(rectangle_corners(q[:, 0], q[:, 1], q[:, 2], ob.length, ob.width))
            hit |= shapely.intersects(rects, orects)
    return hit


def _nonconvex_with_drivable() -> Scenario:
    # a U-shaped building and a star inside a plus-shaped road network made of overlapping pieces
    u_shape = [[40, 40], [70, 40], [70, 70], [62, 70], [62, 48], [48, 48], [48, 70], [40, 70]]
    radii = 8.0 * np.array([1.0, 0.4] * 5)
    angles = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    star = np.column_stack([20 + radii * np.cos(angles), 80 + radii * np.sin(angles)])
    drivable = [[[0, 30], [100, 30], [100, 50], [0, 50]], [[30, 0], [50, 0], [50, 100], [30, 100]],
                [[10, 60], [80, 60], [80, 95], [10, 95]]]
    mover = MovingObstacle(4.9, 1.9, [0, 10, 20], [0, 50, 90], [40, 40, 70], [0.0, 0.5, 1.5])
    return Scenario("nonconvex", (0, 0, 100, 100), [u_shape, star], drivable, EgoSpec(),
                    StartGoalPose(5, 40, 0), StartGoalPose(40, 5, -math.pi / 2), (mover,))


def _random_poses(sc, k, seed, t_max=30.0):
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = sc.bounds
    return np.column_stack([rng.uniform(xmin - 3, xmax + 3, k), rng.uniform(ymin - 3, ymax + 3, k),
                            rng.uniform(-math.pi, math.pi, k), rng.uniform(0, t_max, k)])


def _near_route_poses(sc, k, seed):
    """Poses near the roads and the moving car, where the answers are hard."""
    rng = np.random.default_rng(seed)
    ob = sc.moving_obstacles[0]
    t = rng.uniform(0, 30, k)
    q = ob.pose_at(t)
    near_car = np.column_stack([q[:, 0] + rng.normal(0, 3, k), q[:, 1] + rng.normal(0, 3, k),
                                rng.uniform(-math.pi, math.pi, k), t])
    near_start = np.column_stack([sc.start.x + rng.uniform(-20, 280, k), sc.start.y + rng.normal(0, 8, k),
                                  rng.normal(0, 0.6, k), t])
    return np.concatenate([near_car, near_start])


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_mask_matches_brute_force_city(name):
    sc = SCENARIOS[name]()
    poses = np.concatenate([_random_poses(sc, 3000, 1), _near_route_poses(sc, 3000, 2)])
    truth = _brute_force(sc, poses)
    assert 0.1 < truth.mean() < 0.9
    assert np.array_equal(collision_mask(sc, poses), truth)
    assert np.array_equal(collision_mask(sc, poses, include_moving=False), _brute_force(sc, poses, False))
    # the small-batch path (no grid) agrees too
    assert np.array_equal(collision_mask(sc, poses[:100]), truth[:100])


def test_mask_matches_brute_force_nonconvex_and_drivable():
    sc = _nonconvex_with_drivable()
    poses = _random_poses(sc, 8000, 3, t_max=20)
    truth = _brute_force(sc, poses)
    assert 0.2 < truth.mean() < 0.95
    assert np.array_equal(collision_mask(sc, poses), truth)
    masks = component_masks(sc, poses)
    assert set(masks) == {"bounds", "static", "drivable", "moving:0"}
    assert all(m.any() for m in masks.values())


def test_label_function_ignores_time_without_moving():
    sc = SCENARIOS["crossing"]()
    labels = label_function(sc, include_moving=False)
    poses = _near_route_poses(sc, 500, 4)
    shifted = poses.copy()
    shifted[:, 3] += 7.0
    assert np.array_equal(labels(poses), labels(shifted))
    assert labels(poses).dtype == bool and labels(poses).shape == (1000,)
    with pytest.raises(ValueError, match="shape"):
        labels(np.zeros((3, 5)))


def test_clearances_known_distances():
    sc = Scenario("box", (0, 0, 100, 100), [[[50, 0], [60, 0], [60, 100], [50, 100]]], None, EgoSpec(),
                  StartGoalPose(20, 50, 0), StartGoalPose(80, 50, 0), ())
    # front of the car at x = 20 + 2.45; block edge at 50; top edge of the map 100 - 50.95
    static, moving = clearances(sc, np.array([[20.0, 50.0, 0.0, 0.0], [48.0, 50.0, 0.0, 0.0]]))
    assert np.allclose(static, [20 - 2.45, 0.0])
    assert np.all(np.isinf(moving))
    sc2 = sc.with_moving_obstacles([MovingObstacle(4.0, 2.0, [0.0], [20.0], [60.0], [0.0])])
    _, moving = clearances(sc2, np.array([[20.0, 50.0, 0.0, 0.0]]))
    assert np.isclose(moving[0], 60 - 1 - 50.95)


def test_check_trajectory_finds_planted_collisions():
    sc = Scenario("box", (0, 0, 100, 100), [[[50, 0], [60, 0], [60, 40], [50, 40]]], None, EgoSpec(),
                  StartGoalPose(10, 20, 0), StartGoalPose(90, 80, 0), ())
    # straight through the block: first contact when the front reaches x = 50
    tr = Trajectory([10.0, 90.0], [20.0, 20.0], [0.0, 0.0], [0.0, 8.0])
    rep = check_trajectory(sc, tr)
    assert not rep.collision_free and rep.first_collision["what"] == "static"
    assert 50 - 2.45 <= rep.first_collision["x"] <= 50 - 2.45 + 0.25
    assert rep.min_clearance_static == 0.0 and math.isinf(rep.min_clearance_moving)
    assert rep.n_checked >= 80 / 0.25
    # above the block it is free, with the expected clearance
    free = Trajectory([20.0, 80.0], [50.0, 50.0], [0.0, 0.0], [0.0, 7.0])
    rep = check_trajectory(sc, free)
    assert rep.collision_free and rep.first_collision is None
    assert np.isclose(rep.min_clearance_static, 50 - 40 - 0.95)
    # a car crossing the free line at x = 50 at t = 4 s: hit there, and only with moving obstacles
    car = MovingObstacle(4.9, 1.9, [0.0, 8.0], [50.0, 50.0], [10.0, 90.0], [math.pi / 2] * 2)
    sc2 = sc.with_moving_obstacles([car])
    rep = check_trajectory(sc2, free)
    assert rep.first_collision["what"] == "moving:0" and 3.0 < rep.first_collision["t"] < 4.0
    assert check_trajectory(sc2, free, include_moving=False).collision_free
    # the obstacle passing between two poses 2 s apart is still caught by the sub-steps
    coarse = Trajectory([20.0, 50.0, 80.0], [50.0, 50.0, 50.0], [0.0, 0.0, 0.0], [0.0, 2.0, 8.0])
    car2 = MovingObstacle(4.9, 1.9, [0.0, 2.0], [35.0, 35.0], [40.0, 60.0], [math.pi / 2] * 2)
    assert not collision_mask(sc.with_moving_obstacles([car2]), coarse.poses).any()
    rep = check_trajectory(sc.with_moving_obstacles([car2]), coarse)
    assert rep.first_collision["what"] == "moving:0" and rep.first_collision["segment"] == 0
    # without the clearances: the same verdict and first collision, the clearances not computed
    for world, traj in ((sc, tr), (sc, free), (sc2, free), (sc.with_moving_obstacles([car2]), coarse)):
        full, bare = check_trajectory(world, traj), check_trajectory(world, traj, clearances=False)
        assert (bare.collision_free, bare.first_collision, bare.n_checked) == (
            full.collision_free, full.first_collision, full.n_checked)
        assert math.isnan(bare.min_clearance_static) and math.isnan(bare.min_clearance_moving)


def test_clearances_are_computed_when_first_read_and_pickle_as_numbers():
    """The report's clearances are the exact ones of ``clearances`` (which computes them eagerly),
    computed once, on first read; a pickled report carries them as numbers, not the closure."""
    sc = Scenario("box", (0, 0, 100, 100), [[[50, 0], [60, 0], [60, 40], [50, 40]]], None, EgoSpec(),
                  StartGoalPose(10, 20, 0), StartGoalPose(90, 80, 0), ())
    car = MovingObstacle(4.9, 1.9, [0.0, 8.0], [30.0, 30.0], [10.0, 90.0], [math.pi / 2] * 2)
    world = sc.with_moving_obstacles([car])
    free = Trajectory([20.0, 80.0], [50.0, 50.0], [0.0, 0.0], [0.0, 7.0])
    rep = check_trajectory(world, free)
    assert callable(rep.clearances)  # nothing computed yet
    dense = free.densified(max_ds=0.25, max_dt=0.05).poses
    static, moving = clearances(world, dense)
    assert rep.min_clearance_static == pytest.approx(static.min(), abs=1e-9)
    assert rep.min_clearance_moving == pytest.approx(moving.min(), abs=1e-9)
    assert rep.clearances == (rep.min_clearance_static, rep.min_clearance_moving)  # resolved once
    other = check_trajectory(world, free)
    back = pickle.loads(pickle.dumps(other))
    assert back.clearances == rep.clearances and back.collision_free and back.n_checked == rep.n_checked


def test_rect_rect_touching_and_rotated():
    sc = Scenario("open", (0, 0, 100, 100), [], None, EgoSpec(), StartGoalPose(10, 10, 0),
                  StartGoalPose(90, 90, 0), (MovingObstacle(2.0, 2.0, [0.0], [50.0], [50.0], [math.pi / 4]),))
    # the obstacle's corner reaches sqrt(2) from its centre along x; the ego's back edge is 2.45 behind
    d = 2.45 + math.sqrt(2.0)
    poses = np.array([[50 + d - 1e-6, 50, 0, 0], [50 + d + 1e-6, 50, 0, 0]])
    assert collision_mask(sc, poses).tolist() == [True, False]
