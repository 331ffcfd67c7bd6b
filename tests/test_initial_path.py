import math

import numpy as np
import pytest
import shapely

from dnfomp_nlp.geometry import check_trajectory
from dnfomp_nlp.initial_path import InitialPathConfig, dubins_words, initial_trajectory, time_profile
from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.scenario import EgoSpec, Scenario, StartGoalPose
from dnfomp_nlp.scenarios import SCENARIOS
from formulations import terms
from formulations.ops import NUMPY


def assert_contract(sc: Scenario, tr, n: int, forward: bool = True) -> None:
    """The output contract: n poses, exact ends, clear, curvature and heading consistent."""
    assert tr.n == n
    st, gl = sc.start, sc.goal
    assert tr.x[0] == st.x and tr.y[0] == st.y and tr.theta[0] == st.theta and tr.t[0] == 0.0
    assert tr.x[-1] == gl.x and tr.y[-1] == gl.y
    assert math.isclose(math.remainder(tr.theta[-1] - gl.theta, 2 * math.pi), 0.0, abs_tol=1e-12)
    assert check_trajectory(sc, tr, include_moving=False).collision_free
    x, y, th = tr.x, tr.y, tr.theta
    # the NLP's curvature condition on consecutive poses, and the heading is the path's tangent:
    # a chord along one arc lies along the mean of its end headings (no sideways slip); a chord
    # over a change of curvature slips by at most kappa ds^2 / 4 (an S-bend at its middle)
    kmax = sc.ego.max_curvature
    chord = np.hypot(np.diff(x), np.diff(y))
    margin = terms.curvature_margin(NUMPY, x, y, th, kmax)
    slip = np.abs(terms.nonholonomic_residual(NUMPY, x, y, th))
    keep = np.ones(chord.size, dtype=bool)
    if not forward:  # a chord over a cusp (forward, then back) is short for its turn: skip those
        sign = np.sign(terms.forward_progress(NUMPY, x, y, th))
        flip = sign[1:] != sign[:-1]
        keep &= ~np.concatenate([[False], flip]) & ~np.concatenate([flip, [False]])
    assert np.min(margin[keep]) >= 0.0
    assert np.all(slip[keep] <= kmax * chord[keep] ** 2 / 4 + 1e-9)
    assert np.median(slip) < 1e-6
    if forward:
        assert np.min(terms.forward_progress(NUMPY, x, y, th)) > 0.0
    assert np.allclose(tr.speeds, sc.ego.desired_speed)
    # uniform in arc length: a chord of an arc is shorter than the arc by at most a few per cent
    assert chord[keep].min() > 0.95 * chord.max()


def test_builtin_city_contract_and_length():
    sc = SCENARIOS["downtown"]()
    tr = initial_trajectory(sc, n_poses=80)
    assert_contract(sc, tr, 80)
    # the route is the city route, no detour (the grid route is ~316 m)
    assert 300.0 < tr.length < 330.0


def _open_square(start_heading: float) -> Scenario:
    # an empty 80 x 80 m square with a wall in the middle; the goal is east, heading east
    wall = [[[38, 20], [42, 20], [42, 60], [38, 60]]]
    return Scenario("square", (0, 0, 80, 80), wall, None, EgoSpec(), StartGoalPose(20, 40, start_heading),
                    StartGoalPose(60, 40, 0.0), ())


def test_start_heading_away_from_the_goal_turns_around_forward():
    sc = _open_square(math.pi)  # facing west, away from the goal
    tr = initial_trajectory(sc)
    assert_contract(sc, tr, 100)
    # it leaves westwards along its heading before turning (no turn on the spot)
    assert tr.x[3] < sc.start.x
    assert path_metrics(tr)["cusps"] == 0


def test_goal_heading_is_met_from_behind():
    # the goal faces west, so the path has to come from its east side
    sc = Scenario("square", (0, 0, 80, 80), [[[38, 20], [42, 20], [42, 60], [38, 60]]], None, EgoSpec(),
                  StartGoalPose(20, 40, 0.0), StartGoalPose(60, 40, math.pi), ())
    tr = initial_trajectory(sc)
    assert_contract(sc, tr, 100)
    assert tr.x[-4] > sc.goal.x


def _dead_end(width: float) -> Scenario:
    # a street closed at x = 60 (the map edge), ``width`` m wide; start facing the dead end, goal behind
    walls = [[[0, 0], [60, 0], [60, 50 - width / 2], [0, 50 - width / 2]],
             [[0, 50 + width / 2], [60, 50 + width / 2], [60, 100], [0, 100]]]
    return Scenario("dead_end", (0, 0, 60, 100), walls, None, EgoSpec(),
                    StartGoalPose(30, 50 - width / 4, 0.0), StartGoalPose(10, 50 + width / 4, math.pi), ())


def test_no_forward_path_is_a_clear_error_and_reverse_finds_a_turn():
    sc = _dead_end(9.0)  # too narrow for a U-turn at radius 1 / 0.19 m
    with pytest.raises(ValueError, match="no forward path.*reverse=True"):
        initial_trajectory(sc)
    tr = initial_trajectory(sc, reverse=True)
    assert_contract(sc, tr, 100, forward=False)
    progress = terms.forward_progress(NUMPY, tr.x, tr.y, tr.theta)
    assert (progress < 0).any() and (progress > 0).any()  # a turn with a reversed leg


def test_wide_street_allows_a_forward_u_turn():
    sc = _dead_end(14.0)
    tr = initial_trajectory(sc)
    assert_contract(sc, tr, 100)


def _road_polygon(centre: np.ndarray, half_width: float) -> np.ndarray:
    poly = shapely.LineString(centre).buffer(half_width, cap_style="flat", join_style="round", quad_segs=16)
    return np.asarray(poly.exterior.coords)[:-1]


def _s_curve() -> np.ndarray:
    """Centre line (P, 3) x, y, heading: 30 m straight, a left arc (R 40 m, 90 deg), a right arc
    (R 30 m, 90 deg), 30 m straight."""
    pts = [(0.0, 0.0, 0.0)]
    for k, length in ((0.0, 30.0), (1 / 40, 20 * math.pi), (-1 / 30, 15 * math.pi), (0.0, 30.0)):
        for _ in range(80):
            x, y, th = pts[-1]
            ds = length / 80
            th2 = th + k * ds
            if k:
                pts.append((x + (math.sin(th2) - math.sin(th)) / k, y - (math.cos(th2) - math.cos(th)) / k,
                            th2))
            else:
                pts.append((x + ds * math.cos(th), y + ds * math.sin(th), th2))
    return np.array(pts)


@pytest.mark.parametrize("lanes, lane_width", [(2, 3.5), (1, 3.5), (1, 3.0)])
def test_curved_road_stays_on_the_drivable_area(lanes, lane_width):
    c = _s_curve()
    half = lanes * lane_width / 2
    offset = lane_width / 2 if lanes == 2 else 0.0  # right-hand lane centre
    normal = np.stack([-np.sin(c[:, 2]), np.cos(c[:, 2])], axis=1)
    lane = c[:, :2] - offset * normal
    lo, hi = c[:, :2].min(axis=0) - 15, c[:, :2].max(axis=0) + 15
    sc = Scenario("s_curve", (lo[0], lo[1], hi[0], hi[1]), [], [_road_polygon(c[:, :2], half)], EgoSpec(),
                  StartGoalPose(lane[16, 0], lane[16, 1], c[16, 2]),
                  StartGoalPose(lane[-17, 0], lane[-17, 1], c[-17, 2]), ())
    tr = initial_trajectory(sc)
    assert_contract(sc, tr, 100)
    rep = check_trajectory(sc, tr, include_moving=False)
    assert rep.min_clearance_static > 0.0  # inside the road all the way


def test_disconnected_map_and_bad_input():
    walls = [[[45, 0], [55, 0], [55, 100], [45, 100]]]
    sc = Scenario("split", (0, 0, 100, 100), walls, None, EgoSpec(), StartGoalPose(20, 50, 0.0),
                  StartGoalPose(80, 50, 0.0), ())
    with pytest.raises(ValueError, match="does not connect"):
        initial_trajectory(sc)
    ok = _open_square(0.0)
    with pytest.raises(ValueError, match="n_poses"):
        initial_trajectory(ok, n_poses=1)
    with pytest.raises(ValueError, match="n_poses"):
        initial_trajectory(ok, n_poses=10.0)
    with pytest.raises(ValueError, match="reverse"):
        initial_trajectory(ok, reverse="yes")
    with pytest.raises(ValueError, match="unknown initial-path settings"):
        InitialPathConfig.from_dict({"stepp": 2.0})
    with pytest.raises(ValueError, match="curvature_factor"):
        InitialPathConfig(curvature_factor=1.5)


def test_a_colliding_start_is_named():
    try:
        sc = Scenario("blocked", (0, 0, 80, 80), [[[15, 35], [25, 35], [25, 45], [15, 45]]], None, EgoSpec(),
                      StartGoalPose(20, 40, 0.0), StartGoalPose(70, 70, 0.0), ())
    except ValueError:
        pytest.skip("this Scenario model rejects a colliding start itself")
    with pytest.raises(ValueError, match="start pose .* collides"):
        initial_trajectory(sc)


def test_too_few_poses_for_the_corners():
    # a tight zig-zag through two gaps: with 6 poses the chords between them cut the walls
    walls = [[[30, 0], [34, 0], [34, 70], [30, 70]], [[60, 30], [64, 30], [64, 100], [60, 100]]]
    sc = Scenario("zigzag", (0, 0, 100, 100), walls, None, EgoSpec(), StartGoalPose(10, 20, 0.0),
                  StartGoalPose(90, 80, 0.0), ())
    assert_contract(sc, initial_trajectory(sc), 100)
    with pytest.raises(ValueError, match="use more poses"):
        initial_trajectory(sc, n_poses=6, strict=True)
    loose = initial_trajectory(sc, n_poses=6)
    assert loose.n == 6 and not check_trajectory(sc, loose, include_moving=False).collision_free


def test_dubins_words_end_at_the_target():
    rng = np.random.default_rng(3)
    for _ in range(300):
        q0 = np.concatenate([rng.uniform(-20, 20, 2), rng.uniform(-4, 4, 1)])
        q1 = np.concatenate([q0[:2] + rng.uniform(-15, 15, 2), rng.uniform(-4, 4, 1)])
        radius = rng.uniform(1.0, 8.0)
        words = dubins_words(q0, q1, radius)
        assert words and all(a[0] <= b[0] for a, b in zip(words, words[1:], strict=False))
        for length, segs in words:
            assert math.isclose(sum(s[2] for s in segs), length, rel_tol=1e-9, abs_tol=1e-9)
            x, y, th = q0
            for d, k, ell in segs:
                assert d == 1.0 and (k == 0.0 or math.isclose(abs(k), 1 / radius))
                th2 = th + k * ell
                if k:
                    x, y = x + (math.sin(th2) - math.sin(th)) / k, y - (math.cos(th2) - math.cos(th)) / k
                else:
                    x, y = x + ell * math.cos(th), y + ell * math.sin(th)
                th = th2
            assert math.hypot(x - q1[0], y - q1[1]) < 1e-6
            assert abs(math.remainder(th - q1[2], 2 * math.pi)) < 1e-6


def test_time_profile():
    s = np.linspace(0.0, 100.0, 201)
    assert np.allclose(time_profile(s, None, 10.0, 2.0), s / 10.0)
    # from rest: s = a t^2 / 2 until 10 m/s (25 m), then cruise
    t = time_profile(s, 0.0, 10.0, 2.0)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert np.allclose(t[s <= 25.0], np.sqrt(2 * s[s <= 25.0] / 2.0))
    assert np.allclose(np.diff(t[s >= 25.0]), 0.5 / 10.0)
    # braking from 14 m/s to 10 m/s at 2 m/s^2 takes (196 - 100) / 4 = 24 m and 2 s
    t = time_profile(s, 14.0, 10.0, 2.0)
    k = int(np.searchsorted(s, 24.0))
    assert math.isclose(t[k], 2.0, rel_tol=1e-9)
    v = np.diff(s) / np.diff(t)
    assert v[0] < 14.0 and np.all(np.diff(v) <= 1e-9) and math.isclose(v[-1], 10.0)
    # at the cruise speed already: plain cruise
    assert np.allclose(time_profile(s, 10.0, 10.0, 2.0), s / 10.0)
    for bad in ({"s": [0.0, 1.0, 1.0]}, {"s": [1.0, 2.0]}, {"v_start": -1.0}, {"v_cruise": 0.0},
                {"accel": float("nan")}, {"v_start": "3"}):
        args = {"s": s, "v_start": 5.0, "v_cruise": 10.0, "accel": 2.0} | bad
        with pytest.raises(ValueError, match=next(iter(bad))):
            time_profile(args["s"], args["v_start"], args["v_cruise"], args["accel"])


def test_rear_axle_reference_point():
    import dataclasses

    base = SCENARIOS["downtown"]()
    if "rear_axle" not in {f.name for f in dataclasses.fields(base.ego)}:
        pytest.skip("this EgoSpec has no rear_axle")
    ra = 1.45
    sc = dataclasses.replace(base, ego=dataclasses.replace(base.ego, rear_axle=ra))
    tr = initial_trajectory(sc)
    assert tr.x[0] == sc.start.x and tr.y[-1] == sc.goal.y
    assert check_trajectory(sc, tr, include_moving=False).collision_free
    # the curvature bound and "heading = tangent" hold for the rear axle, ra behind the centre
    rx, ry = tr.x - ra * np.cos(tr.theta), tr.y - ra * np.sin(tr.theta)
    assert np.min(terms.curvature_margin(NUMPY, rx, ry, tr.theta, sc.ego.max_curvature)) >= 0.0
    assert np.median(np.abs(terms.nonholonomic_residual(NUMPY, rx, ry, tr.theta))) < 1e-6
