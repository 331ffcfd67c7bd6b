"""Map field: encodings, sampling, training to whole-map accuracy, export and parity."""

import math

import casadi as ca
import numpy as np
import pytest
import torch

import field
from field import synthetic as syn
from field.encodings import GridMapEncoding
from field.map_field import (
    Labeller,
    MapField,
    MapTrainConfig,
    boundary_pool,
    build_map_field,
    evaluate_map_field,
    near_boundary,
    train_map_field,
    uniform_poses,
)

torch.set_num_threads(1)

BOUNDS = syn.BOUNDS  # 100 x 100 m, a static box, leaving the map collides


def _label(poses):
    """The synthetic static map for an ego of three discs (symmetric under a half turn)."""
    p = np.column_stack([poses[:, :3], np.zeros(len(poses))])
    return syn.label(p, dynamic=False)


def _label_asymmetric(poses):
    """Discs at 0, 1.5 and 3 m ahead of the pose: turning by pi changes the footprint."""
    out = np.zeros(len(poses), dtype=bool)
    for off in (0.0, 1.5, 3.0):
        cx = poses[:, 0] + off * np.cos(poses[:, 2])
        cy = poses[:, 1] + off * np.sin(poses[:, 2])
        out |= (cx < 1.2) | (cx > 98.8) | (cy < 1.2) | (cy > 98.8)
        out |= syn._dist_to_box(cx, cy) < 1.2
    return out


SMALL = dict(
    steps=800,
    batch=1024,
    n_boundary_set=60_000,
    n_uniform_set=40_000,
    pool_size=60_000,
    n_heldout=8000,
    n_heldout_boundary=4000,
    hidden=(32, 32),
    grid_lr=5e-2,
    lr=5e-3,
)


def test_grid_bspline_interpolates_a_linear_function_and_clamps_outside():
    enc = GridMapEncoding(bounds=(0, 0, 10, 6), spacing=1.0, channels=1, init_std=0.0)
    nx, ny = enc.nodes
    # control values of f(x, y) = 2 x - y on nodes at x_i = (i - 1) h: a cubic B-spline reproduces it
    xs, ys = (np.arange(nx) - 1.0), (np.arange(ny) - 1.0)
    with torch.no_grad():
        enc.grid[:, 0] = torch.from_numpy((2 * xs[:, None] - ys[None, :]).ravel())
    p = np.array([[0.0, 0.0, 0.3], [3.3, 2.7, 1.0], [10.0, 6.0, -2.0], [7.25, 0.5, 0.0]])
    z = enc(torch.from_numpy(p)).detach().numpy()
    np.testing.assert_allclose(z[:, 0], 2 * p[:, 0] - p[:, 1], atol=1e-5)
    outside = enc(torch.tensor([[-5.0, 3.0, 0.0], [0.0, 3.0, 0.0]])).detach().numpy()
    np.testing.assert_allclose(outside[0, 0], outside[1, 0], atol=1e-6)
    assert enc.n_features == 1 + 2 * 4


@pytest.mark.parametrize("encoding", ["grid", "fourier"])
def test_map_field_parity_fast_and_plain(encoding):
    cfg = MapTrainConfig(encoding=encoding, hidden=(16, 16), fourier_features=8, spacing=4.0, channels=3)
    model = build_map_field(BOUNDS, cfg, math.pi)
    report = field.check_field_parity(model, n=120, k=60)
    assert report["max"] <= 1e-9
    fun = field.to_casadi(model, 20, "fast")
    assert fun.name() == "map_field" and fun.size_in(0) == (3, 20)
    pmat = ca.MX.sym("P", 3, 20)
    hess = ca.Function("h", [pmat], [ca.hessian(ca.sum2(fun(pmat)), pmat)[0]])(
        uniform_poses(BOUNDS, 20, np.random.default_rng(0)).T
    )
    rows, cols = hess.sparsity().get_triplet()
    assert all(r // 3 == c // 3 for r, c in zip(rows, cols, strict=True))


def test_theta_period_pi_makes_a_half_turn_invisible():
    model = build_map_field(BOUNDS, MapTrainConfig(hidden=(8,), spacing=5.0), math.pi).double()
    p = uniform_poses(BOUNDS, 50, np.random.default_rng(1))
    q = p.copy()
    q[:, 2] += math.pi
    np.testing.assert_allclose(model.predict(p), model.predict(q), atol=1e-10)


def test_boundary_pool_lies_on_the_boundary():
    label = Labeller(_label)
    pool = boundary_pool(label, BOUNDS, 20000, 1.0, 0.3, 8, np.random.default_rng(2))
    assert len(pool) > 300
    truth = label(pool)
    near = near_boundary(label, pool, truth, 0.05)
    assert near.mean() > 0.95
    assert label.calls >= 10 and label.poses > 20000


def test_bad_label_fn_and_config_raise():
    with pytest.raises(ValueError, match="label_fn returned shape"):
        train_map_field(lambda p: np.zeros(3, bool), BOUNDS, MapTrainConfig(**{**SMALL, "steps": 2}))
    with pytest.raises(TypeError, match="callable"):
        Labeller(3)
    with pytest.raises(ValueError, match="unknown MapTrainConfig keys"):
        MapTrainConfig.from_dict({"spacings": 1.0})
    with pytest.raises(ValueError, match="encoding"):
        MapTrainConfig(encoding="hash")
    with pytest.raises(ValueError, match="theta_period"):
        MapTrainConfig(theta_period=1.0)
    with pytest.raises(TypeError, match="map encoding"):
        MapField(field.encodings.PairEncoding())


def test_short_training_is_accurate_deterministic_and_detects_the_period():
    cfg = MapTrainConfig(**SMALL)
    model, report = train_map_field(_label, BOUNDS, cfg)
    assert report["theta_period"] == pytest.approx(math.pi)
    acc = report["accuracy"]
    assert acc["overall"]["accuracy"] > 0.98
    assert acc["near_boundary"]["n"] > 200 and acc["near_boundary"]["accuracy"] > 0.9
    assert acc["boundary_set"]["n"] > 1000 and acc["boundary_set_beyond_fine"]["accuracy"] > 0.9
    # a fresh draw from another seed agrees
    again = evaluate_map_field(model, _label, n=6000, seed=42, n_boundary=0)
    assert abs(again["overall"]["accuracy"] - acc["overall"]["accuracy"]) < 0.01
    field.check_field_parity(model, n=100, k=50)
    # determinism: the same config trains the same weights
    tiny = MapTrainConfig(**{**SMALL, "steps": 5, "n_heldout": 100})
    a, _ = train_map_field(_label, BOUNDS, tiny, evaluate=False)
    b, _ = train_map_field(_label, BOUNDS, tiny, evaluate=False)
    x = torch.from_numpy(uniform_poses(BOUNDS, 30, np.random.default_rng(3)))
    assert torch.equal(a(x), b(x))
    _, rep2 = train_map_field(_label_asymmetric, BOUNDS, tiny, evaluate=False)
    assert rep2["theta_period"] == pytest.approx(2 * math.pi)


def _scenario_label(name):
    pytest.importorskip("shapely")
    from dnfomp_nlp.geometry import label_function
    from dnfomp_nlp.scenarios import SCENARIOS

    sc = SCENARIOS[name]()
    return label_function(sc, include_moving=False), sc.bounds


@pytest.mark.slow
def test_city_map_field_is_accurate_near_roads():
    label, bounds = _scenario_label("crossing")
    cfg = MapTrainConfig(n_heldout=10000, n_heldout_boundary=5000)  # the default training
    model, report = train_map_field(label, bounds, cfg)
    acc = report["accuracy"]
    assert acc["overall"]["accuracy"] > 0.99
    assert acc["boundary_set"]["accuracy"] > 0.96 and acc["boundary_set"]["fnr"] < 0.04
    beyond = acc["boundary_set_beyond_fine"]  # 0.1-1 m from the boundary
    assert beyond["accuracy"] > 0.99 and beyond["fnr"] < 0.01
    # the exported trained field says the same as torch
    field.check_field_parity(model, n=200, k=100)


DISTANCE = dict(SMALL, loss="distance", tau=0.25, clip_free=8.0, clip_inside=12.0, cls_weight=1.0)


def test_distance_loss_needs_a_target_and_gives_a_distance_like_logit():
    with pytest.raises(ValueError, match="target_fn"):
        train_map_field(_label, BOUNDS, MapTrainConfig(**{**DISTANCE, "steps": 2}))
    with pytest.raises(ValueError, match="loss"):
        MapTrainConfig(loss="mse")
    with pytest.raises(ValueError, match="target_fn returned shape"):
        tiny = MapTrainConfig(**{**DISTANCE, "steps": 2})
        train_map_field(_label, BOUNDS, tiny, target_fn=lambda p: p[:3, 0])
    model, report = train_map_field(_label, BOUNDS, MapTrainConfig(**DISTANCE), target_fn=syn.static_distance)
    acc = report["accuracy"]
    assert acc["overall"]["accuracy"] > 0.98 and acc["boundary_set_beyond_fine"]["accuracy"] > 0.9
    bands = {tuple(b["sd_m"]): b for b in report["logit_profile"]["bands"]}
    # across the boundary the slope is about 1 / tau = 4 per m (a classifier's is 50-250)
    for band in ((-0.25, 0.0), (0.0, 0.25)):
        assert 2.0 < bands[band]["slope_median"] < 8.0
    # the logit keeps growing with penetration and falls with clearance, moderately
    assert bands[(-1.0, -0.5)]["logit_median"] > bands[(-0.25, 0.0)]["logit_median"] + 1.0
    assert bands[(0.5, 1.0)]["logit_median"] < bands[(0.0, 0.25)]["logit_median"] - 1.0
    assert report["logit_profile"]["distance_error_m"]["median"] < 0.15
    field.check_field_parity(model, n=100, k=50)


def test_footprint_distance_matches_the_exact_clearance_and_the_labels():
    pytest.importorskip("shapely")
    from dnfomp_nlp.factored import FootprintDistance
    from dnfomp_nlp.geometry import clearances, collision_mask
    from dnfomp_nlp.scenario import EgoSpec, Scenario, StartGoalPose

    # a road with a block (corners the footprint can point at) and a drivable area
    walls = [[[0, -10], [120, -10], [120, 0], [0, 0]], [[40, 8], [60, 8], [70, 20], [40, 20]]]
    drivable = [[[0, -10], [120, -10], [120, 24], [0, 24]]]
    sc = Scenario("road", (0.0, -10.0, 120.0, 24.0), walls, drivable, EgoSpec(),
                  StartGoalPose(10.0, 3.5, 0.0), StartGoalPose(100.0, 3.5, 0.0), ())
    fd = FootprintDistance(sc, cutoff=3.0)
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(0, 120, 3000), rng.uniform(-10, 24, 3000), rng.uniform(-3, 3, 3000)])
    d = fd(p)
    hit = collision_mask(sc, p, include_moving=False)
    free = ~hit
    exact, _ = clearances(sc, np.column_stack([p, np.zeros(len(p))]))
    err = d[free] - np.minimum(exact[free], 3.0)
    # free: the footprint's clearance (overestimated by at most ~ edge spacing / 2 at corners)
    assert np.all(err > -1e-3) and np.all(err < 0.11) and np.median(np.abs(err)) < 1e-3
    assert np.all(d[free] > 0)
    # colliding: a penetration depth, 0 < -d <= cutoff, larger deeper in
    assert np.mean(d[hit] <= 0) > 0.99 and d.min() >= -3.0
    deep = np.array([[50.0, 14.0, 0.0], [50.0, 9.5, 0.0]])  # centre 6 m / 1.5 m inside the block
    dd = fd(deep)
    assert dd[0] < dd[1] < 0
    with pytest.raises(ValueError, match="cutoff"):
        FootprintDistance(sc, cutoff=0.0)
