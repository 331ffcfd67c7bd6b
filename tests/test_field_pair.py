"""Pair field: exact rectangle geometry, symmetry of the encoding, the shipped weights, export."""

import dataclasses
import json
import math
from importlib import resources

import casadi as ca
import numpy as np
import pytest
import shapely
import torch

import field
from field import rectangles
from field.encodings import PairEncoding
from field.pair import (
    PairField,
    PairTrainConfig,
    evaluate_pair_field,
    load_pair_field,
    pair_field_report,
    pair_inputs,
    pair_inputs_casadi,
    sample_boundary,
    sample_uniform,
    save_pair_field,
    train_pair_field,
)

torch.set_num_threads(1)


def _samples(n, seed=0):
    rng = np.random.default_rng(seed)
    x = sample_uniform(PairEncoding().ranges, n, rng, 3.0)
    x[: n // 10, 2] = rng.choice([0.0, np.pi / 2, -np.pi, 3 * np.pi / 2], n // 10)  # degenerate headings
    return x


def _corners(x, y, th, length, width):
    c, s = np.cos(th), np.sin(th)
    loc = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx, ly = loc[None, :, 0] * length[:, None], loc[None, :, 1] * width[:, None]
    return np.stack(
        [x[:, None] + c[:, None] * lx - s[:, None] * ly, y[:, None] + s[:, None] * lx + c[:, None] * ly], 2
    )


def _polygons(x):
    z = np.zeros(len(x))
    obstacle = _corners(z, z, z, x[:, 3], x[:, 4])
    ego = _corners(x[:, 0], x[:, 1], x[:, 2], x[:, 5], x[:, 6])
    return obstacle, ego


def test_overlap_matches_the_scenario_geometry_and_shapely():
    from dnfomp_nlp.geometry import _rects_overlap

    x = _samples(5000)
    obstacle, ego = _polygons(x)
    expected = _rects_overlap(obstacle, ego)
    assert 0.05 < expected.mean() < 0.6
    np.testing.assert_array_equal(rectangles.overlap(x), expected)
    sd = rectangles.signed_distance(x)
    np.testing.assert_array_equal(sd <= 0, expected)
    apart = ~expected
    dist = shapely.distance(shapely.polygons(obstacle[apart]), shapely.polygons(ego[apart]))
    np.testing.assert_allclose(sd[apart], dist, atol=1e-9)


def test_penetration_depth_is_the_shortest_separating_translation():
    x = _samples(3000, seed=1)
    inside = x[rectangles.signed_distance(x) < -0.05][:40]
    sd = rectangles.signed_distance(inside)
    obstacle, ego = _polygons(inside)
    for i in range(len(inside)):
        # moving the ego by |sd| along the best direction separates (touches); 0.99 |sd| in none does
        a = shapely.Polygon(obstacle[i])
        dirs = np.linspace(0, 2 * np.pi, 720, endpoint=False)
        moved = [
            shapely.affinity.translate(
                shapely.Polygon(ego[i]), 0.99 * -sd[i] * np.cos(t), 0.99 * -sd[i] * np.sin(t)
            )
            for t in dirs
        ]
        assert all(shapely.intersects(a, m) for m in moved)
    # and along the boundary normal, exactly |sd| reaches the boundary of the Minkowski sum
    pts, normals = rectangles.boundary_points(inside, np.random.default_rng(0))
    on = inside.copy()
    on[:, :2] = pts
    np.testing.assert_allclose(rectangles.signed_distance(on), 0.0, atol=1e-9)


def test_boundary_samples_are_near_the_boundary():
    x = sample_boundary(PairEncoding().ranges, 4000, np.random.default_rng(2), (0.1,))
    sd = rectangles.signed_distance(x)
    assert np.quantile(np.abs(sd), 0.95) < 0.25
    assert 0.35 < (sd <= 0).mean() < 0.65


def test_bad_samples_raise():
    with pytest.raises(ValueError, match="shape"):
        rectangles.signed_distance(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="> 0"):
        rectangles.overlap(np.array([[0, 0, 0, 4, 0, 4, 2.0]]))


def test_encoding_is_exactly_invariant_under_the_rectangle_symmetries():
    model = PairField(hidden=(16, 16), seed=3).double()
    x = _samples(500, seed=4)
    base = model.predict(x)
    for sx, sy, st, shift in (
        (1, -1, -1, 0),
        (-1, 1, -1, 0),
        (-1, -1, 1, 0),
        (1, 1, 1, np.pi),
        (1, 1, 1, -4 * np.pi),
    ):
        y = x.copy()
        y[:, 0] *= sx
        y[:, 1] *= sy
        y[:, 2] = st * y[:, 2] + shift
        np.testing.assert_allclose(model.predict(y), base, atol=1e-10)
    assert np.std(base) > 1e-3  # not trivially constant


def test_shipped_field_is_small_documented_and_accurate():
    weights = resources.files("field") / "data" / "pair_field.pt"
    assert weights.is_file() and len(weights.read_bytes()) < 200_000
    report = pair_field_report()
    for key in ("command", "seed", "size_ranges_m", "accuracy", "train_seconds", "export_cpu_ms", "config"):
        assert key in report, key
    model = load_pair_field()
    assert isinstance(model, PairField)
    assert {k: list(v) for k, v in model.ranges.items()} == report["size_ranges_m"]
    # a fresh held-out draw (another seed than the report's) reproduces the claims
    acc = evaluate_pair_field(model, n=20000, seed=77)
    assert acc["uniform"]["accuracy"] > 0.998
    assert acc["|sd|<0.25"]["accuracy"] > 0.98 and acc["|sd|<0.25"]["fnr"] < 0.02
    assert acc["penetration>=0.25"]["fnr"] == 0.0
    assert acc["far>1m"]["fpr"] == 0.0
    assert abs(acc["|sd|<0.25"]["accuracy"] - report["accuracy"]["|sd|<0.25"]["accuracy"]) < 0.01


def test_shipped_field_far_away_is_free():
    model = load_pair_field()
    rng = np.random.default_rng(5)
    x = sample_uniform(model.ranges, 2000, rng, 0.0)
    r = rng.uniform(60, 5000, 2000)
    a = rng.uniform(-np.pi, np.pi, 2000)
    x[:, 0], x[:, 1] = r * np.cos(a), r * np.sin(a)
    assert np.all(model.predict(x) < 0)


def test_shipped_field_parity_and_hessian_blocks():
    model = load_pair_field()
    report = field.check_field_parity(model, n=200, k=100)
    assert report["max"] <= 1e-6
    fun = field.to_casadi(model, 30, "fast")
    assert fun.name() == "pair_field" and fun.size_in(0) == (7, 30) and fun.size_out(0) == (1, 30)
    pmat = ca.MX.sym("P", 7, 30)
    hess = ca.Function("h", [pmat], [ca.hessian(ca.sum2(fun(pmat)), pmat)[0]])(_samples(30).T)
    rows, cols = hess.sparsity().get_triplet()
    assert all(r // 7 == c // 7 for r, c in zip(rows, cols, strict=True))


@pytest.mark.parametrize("n", [1, 17, 96, 97, 300])
def test_encoding_derivatives_from_casadi_sx_equal_the_jets(n):
    """The encoding's derivatives three ways: the compiled SX function (``field.compiled``, used when a
    C compiler is there), CasADi's SX machine (small batches without one, encodings.SX_BATCH_MAX) and
    the numpy jets: the same features, tangents and Hessians."""
    from field.jet import JetOps, jet_inputs
    from field.kernels import freeze

    enc = freeze(load_pair_field(), None, 3).encoding
    x = _samples(n)
    jet = enc.formula(JetOps(), jet_inputs(x, 3), enc.params)
    g, hj = jet.full(3)
    ways = [enc.encode(x, True), enc._sx_encode(x)]
    for z, tz, h in ways:
        np.testing.assert_allclose(z, jet.v, rtol=0, atol=1e-12)
        np.testing.assert_allclose(tz, np.swapaxes(g, 1, 2), rtol=0, atol=1e-11)
        np.testing.assert_allclose(h, hj, rtol=0, atol=1e-10 * max(1.0, float(np.abs(hj).max())))


def test_smooth_relu_export_matches_torch_with_the_same_substitution():
    model = PairField(activation="relu", hidden=(16, 16), seed=1)
    report = field.check_field_parity(model, n=100, k=50, smooth_relu=5.0)
    assert report["max"] <= 1e-9
    relu = np.asarray(field.to_casadi(model, 50, "fast")(_samples(50).T))
    soft = np.asarray(field.to_casadi(model, 50, "fast", smooth_relu=5.0)(_samples(50).T))
    assert 1e-4 < np.max(np.abs(soft - relu))  # the substitution does change the function
    with pytest.raises(field.FieldParityError):  # the unsmoothed export is not the smoothed model
        field.check_field_parity(
            model, n=100, k=50, smooth_relu=5.0, functions={"fast": field.to_casadi(model, 50, "fast")}
        )
    with pytest.raises(ValueError, match="ReLU"):
        field.to_casadi(PairField(activation="tanh", hidden=(8,)), 5, smooth_relu=5.0)


def test_pair_inputs_numpy_casadi_and_world_geometry_agree():
    rng = np.random.default_rng(6)
    n = 400
    ego = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)])
    obs = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)])
    x = pair_inputs(ego, obs, (4.5, 1.8), (4.9, 1.9))
    xc = np.asarray(ca.DM(pair_inputs_casadi(ca.DM(ego.T), ca.DM(obs.T), (4.5, 1.8), (4.9, 1.9)))).T
    np.testing.assert_allclose(xc, x, atol=1e-12)
    from dnfomp_nlp.geometry import _rects_overlap, rectangle_corners

    world = _rects_overlap(
        rectangle_corners(ego[:, 0], ego[:, 1], ego[:, 2], 4.9, 1.9),
        rectangle_corners(obs[:, 0], obs[:, 1], obs[:, 2], 4.5, 1.8),
    )
    np.testing.assert_array_equal(rectangles.overlap(x), world)


def test_short_training_learns_and_is_deterministic(tmp_path):
    cfg = PairTrainConfig(steps=150, batch=1024, n_heldout=3000, lr=1e-2)
    a, rep = train_pair_field(cfg, PairField(hidden=(32, 32), seed=0))
    untrained = evaluate_pair_field(PairField(hidden=(32, 32), seed=0), n=3000, seed=cfg.seed + 1)
    assert rep["accuracy"]["uniform"]["accuracy"] > max(0.9, untrained["uniform"]["accuracy"] + 0.05)
    short = PairTrainConfig(steps=5, batch=256, n_heldout=100)
    b, _ = train_pair_field(short, PairField(hidden=(8,), seed=2))
    c, _ = train_pair_field(short, PairField(hidden=(8,), seed=2))
    x = torch.from_numpy(_samples(50))
    assert torch.equal(b(x), c(x))
    save_pair_field(a, tmp_path / "p.pt", rep)
    assert json.loads((tmp_path / "p.json").read_text())["config"]["steps"] == 150
    assert torch.equal(load_pair_field(tmp_path / "p.pt")(x), a.eval()(x))


def test_config_validation():
    with pytest.raises(ValueError, match="unknown PairTrainConfig keys"):
        PairTrainConfig.from_dict({"step": 3})
    with pytest.raises(ValueError, match="fractions"):
        PairTrainConfig(boundary_fraction=0.9, hard_fraction=0.2)
    with pytest.raises(ValueError, match="obstacle_length"):
        PairEncoding(obstacle_length=(3.0, 1.0))
    with pytest.raises(TypeError, match="PairEncoding"):
        PairField(field.encodings.GridMapEncoding(bounds=(0, 0, 10, 10)))
    assert math.isclose(PairTrainConfig.from_dict({"boundary_sigmas": [0.1]}).boundary_sigmas[0], 0.1)


def test_sizes_as_constants_export_declares_only_pose_derivatives():
    model = load_pair_field()
    report = field.check_field_parity(model, n=100, k=50, n_var=3)
    assert report["max"] <= 1e-6
    k = 20
    fast = field.to_casadi(model, k, "fast", n_var=3)
    full = field.to_casadi(model, k, "fast")
    pmat = ca.MX.sym("P", 7, k)
    x0 = _samples(k, seed=8).T
    jac_c = ca.Function("j", [pmat], [ca.jacobian(fast(pmat), pmat)])(x0)
    jac_f = np.asarray(ca.densify(ca.Function("j", [pmat], [ca.jacobian(full(pmat), pmat)])(x0)))
    assert jac_c.nnz() == 3 * k
    dense = np.asarray(ca.densify(jac_c))
    for i in range(k):
        np.testing.assert_allclose(dense[i, 7 * i : 7 * i + 3], jac_f[i, 7 * i : 7 * i + 3], atol=1e-9)
        assert np.all(dense[i, 7 * i + 3 : 7 * i + 7] == 0) and np.any(jac_f[i, 7 * i + 3 : 7 * i + 7] != 0)
    hess = ca.Function("h", [pmat], [ca.hessian(ca.sum2(fast(pmat)), pmat)[0]])(x0)
    assert hess.nnz() <= 9 * k
    with pytest.raises(ValueError, match="differentiated inputs"):
        field.to_casadi(model, k, n_var=8)


def test_distance_targets_and_loss():
    from field.losses import distance_target, field_loss, signed_by_label

    sd = np.array([-10.0, -0.5, 0.0, 0.25, 5.0])
    np.testing.assert_allclose(distance_target(sd, 0.25, 8.0, 12.0), [12.0, 2.0, 0.0, -1.0, -8.0])
    # the exact labels overrule a sampled distance's sign (there the target is the boundary)
    np.testing.assert_allclose(signed_by_label([0.1, -0.1, 0.2], [True, False, False]), [0.0, 0.0, 0.2])
    logits = torch.tensor([0.5, -2.0])
    label = torch.tensor([1.0, 0.0])
    bce = field_loss(logits, label, None, torch.tensor(1.0), 0.0)
    both = field_loss(logits, label, torch.tensor([0.5, -2.0]), torch.tensor(1.0), 2.0)
    assert torch.isclose(both, 2.0 * bce)  # an exact regression fit leaves the BCE share
    with pytest.raises(ValueError, match="loss"):
        PairTrainConfig(loss="hinge")


def test_distance_training_gives_a_distance_like_logit():
    cfg = PairTrainConfig(steps=400, batch=1024, n_heldout=3000, lr=1e-2, loss="distance", tau=0.25,
                          cls_weight=1.0)
    model, rep = train_pair_field(cfg, PairField(hidden=(32, 32), seed=0))
    assert rep["accuracy"]["uniform"]["accuracy"] > 0.95
    bands = {tuple(b["sd_m"]): b for b in rep["logit_profile"]["bands"]}
    for band in ((-0.25, 0.0), (0.0, 0.25)):  # about 1 / tau = 4 per m across the contact boundary
        assert 1.5 < bands[band]["slope_median"] < 10.0
    # deeper overlaps push harder; far apart is flat near -clip_free
    assert bands[(-2.0, -1.0)]["logit_median"] > bands[(-0.5, -0.25)]["logit_median"] + 1.0
    assert bands[(2.0, 4.0)]["logit_median"] < bands[(0.5, 1.0)]["logit_median"] - 2.0
    # the BCE field of the same budget is a classifier: far steeper at the boundary
    bce, rep_bce = train_pair_field(dataclasses.replace(cfg, loss="bce"), PairField(hidden=(32, 32), seed=0))
    steep = {tuple(b["sd_m"]): b for b in rep_bce["logit_profile"]["bands"]}
    assert steep[(0.0, 0.25)]["slope_median"] > 2 * bands[(0.0, 0.25)]["slope_median"]


def test_shipped_field_is_distance_like():
    from field.pair import logit_profile

    model = load_pair_field()
    prof = logit_profile(model, 0.25, n=20000, seed=78)
    bands = {tuple(b["sd_m"]): b for b in prof["bands"]}
    # a moderate, roughly constant slope across contact (the BCE field had 80-250 per m there) ...
    for band in ((-0.5, -0.25), (-0.25, 0.0), (0.0, 0.25), (0.25, 0.5)):
        assert 3.0 < bands[band]["slope_median"] < 5.5 and bands[band]["slope_p95"] < 8.0
    # ... a logit that keeps growing with the penetration depth and is flat far apart
    medians = [bands[b]["logit_median"] for b in sorted(bands)]
    assert all(a > b for a, b in zip(medians[:-1], medians[1:], strict=True))
    assert bands[(2.0, 4.0)]["logit_median"] == pytest.approx(-8.0, abs=0.2)
    assert prof["distance_error_m"]["median"] < 0.03
    assert pair_field_report()["config"]["loss"] == "distance"
