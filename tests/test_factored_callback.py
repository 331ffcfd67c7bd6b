"""The factored field as one numpy callback: the same values, Jacobian and Hessian blocks as the MX graph
of two exports, interpolant and transform (``field_form="mx"``), and the NLP's Lagrangian Hessian from
the callback's own weighted blocks equal to CasADi's AD through that graph."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
import torch

from dnfomp_nlp import factored
from dnfomp_nlp.scenario import MovingObstacle
from field.export import to_casadi
from field.factored_export import FactoredLayout, bspline_track, existence_gate, obstacle_track
from field.map_field import MapTrainConfig, build_map_field
from field.pair import load_pair_field
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.problem import Problem, Weights

torch.set_num_threads(1)

BOUNDS = (-10.0, -20.0, 60.0, 20.0)
CONFIG = factored.FactoredConfig()
GRID = np.arange(0.0, 12.01, 0.2)  # s, the obstacle clock
EGO = (4.8, 2.2)  # m, the grown ego the pair field sees


@pytest.fixture(scope="module")
def fields():
    """An untrained map field with large random grid values (a field with curvature everywhere) and the
    shipped pair field."""
    map_field = build_map_field(BOUNDS, MapTrainConfig(grid_init_std=1.0, hidden=(32, 32)), math.pi)
    return map_field, load_pair_field()


def _car(y0=-15.0, vy=3.0, existence=(-math.inf, math.inf)) -> MovingObstacle:
    """A car turning gently while it crosses the road at x = 20 m (so its heading rate is not zero)."""
    t = np.linspace(0.0, 12.0, 25)
    theta = 1.2 + 0.05 * t
    return MovingObstacle(4.5, 1.9, t, 20.0 + 0.5 * t, y0 + vy * t, theta, existence)


def _q(obstacles, n_slots: int, offset: float = 0.4) -> np.ndarray:
    return np.concatenate([[offset], factored.slot_params(list(obstacles), n_slots, GRID)])


def _poses(k: int, seed: int, car: MovingObstacle) -> np.ndarray:
    """(4, k) poses around the car's track, including times on grid knots, at its ends and beyond."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 12.0, k)
    t[:5] = [GRID[7], GRID[0], GRID[-1], -0.7, GRID[-1] + 1.3]
    near = car.pose_at(np.clip(t, 0.0, 12.0))
    return np.c_[near[:, 0] + rng.normal(0, 2.5, k), near[:, 1] + rng.normal(0, 2.5, k),
                 rng.uniform(-4.0, 4.0, k), t].T


def _both(fields, k: int, n_slots: int, form: str = "fast"):
    map_field, pair_field = fields
    mx = factored.field_function(
        to_casadi(map_field, k, form), to_casadi(pair_field, k * n_slots, form, n_var=3) if n_slots else None,
        k, n_slots, GRID, EGO, CONFIG,
    )
    return mx, factored.field_callback(map_field, pair_field, k, n_slots, GRID, EGO, CONFIG)


def _derivatives(fn: ca.Function, k: int, n_q: int, weights: np.ndarray) -> ca.Function:
    pts, q = ca.MX.sym("P", 4, k), ca.MX.sym("q", n_q)
    out = fn(pts, q)
    hess = ca.hessian(ca.dot(ca.DM(weights), ca.vec(out)), pts)[0]
    return ca.Function("d", [pts, q], [out, ca.jacobian(out, pts), hess])


def _dense(values) -> list[np.ndarray]:
    return [np.asarray(ca.densify(v)) for v in values]


def _close(ours: np.ndarray, ref: np.ndarray, rel: float = 1e-9) -> float:
    err = float(np.max(np.abs(ours - ref)))
    assert err <= rel * max(1.0, float(np.max(np.abs(ref)))), err
    return err


@pytest.mark.parametrize("form", ["fast", "plain"])
def test_values_jacobian_and_hessian_blocks_equal_the_mx_graph(fields, form):
    """Against the MX graph with fast exports (the same kernels) and with plain exports (CasADi's own
    AD through every layer): two slots, one with an existence window, poses on knots and off the grid."""
    k, n_slots = 30, 2
    cars = [_car(), _car(y0=-5.0, vy=-1.0, existence=(2.0, 6.0))]
    q = _q(cars, n_slots)
    mx, cb = _both(fields, k, n_slots, form)
    weights = np.random.default_rng(1).normal(size=k * (1 + n_slots))
    ref_fn, our_fn = _derivatives(mx, k, q.size, weights), _derivatives(cb, k, q.size, weights)
    for seed in range(2):
        pts = _poses(k, seed, cars[0])
        ref, ours = _dense(ref_fn(pts, q)), _dense(our_fn(pts, q))
        for a, b in zip(ours, ref, strict=True):
            _close(a, b)
        jac = ref[1]
        assert np.count_nonzero(jac[:k, 3::4]) == 0  # the map group does not depend on t
        assert np.count_nonzero(jac[k:, 3::4]) > 0  # the slots do, through the track and the gate


def _rings(k: int, car: MovingObstacle, radii: np.ndarray, seed: int) -> np.ndarray:
    """(4, k) poses at the given centre distances (m) from the car at their times, any heading."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.5, 11.5, k)
    centre = car.pose_at(t)
    a = rng.uniform(0, 2 * math.pi, k)
    return np.c_[centre[:, 0] + radii * np.cos(a), centre[:, 1] + radii * np.sin(a),
                 rng.uniform(-4.0, 4.0, k), t].T


@pytest.mark.parametrize("form", ["fast", "plain"])
def test_the_far_field_blend_is_the_same_in_both_forms_and_exact_near_the_car(fields, form):
    """Poses from inside the car to well beyond the blend band (``pair_cutoff``): the callback, which
    evaluates the pair network only at poses inside the band's outer edge, equals the MX graph, which
    evaluates it everywhere and blends, to 1e-9 in values, Jacobian and Hessian; inside the band's
    inner edge both are the network itself, beyond its outer edge the constant far logit."""
    car = _car()
    reach = 0.5 * (math.hypot(car.length, car.width) + math.hypot(*EGO))
    r0, r1 = reach + CONFIG.pair_cutoff, reach + CONFIG.pair_cutoff + CONFIG.pair_band
    radii = np.r_[np.linspace(0.05, r0 - 0.01, 10), np.linspace(r0 + 0.02, r1 - 0.02, 12),
                  np.linspace(r1 + 0.01, r1 + 10.0, 8)]
    k = radii.size
    q = _q([car], 1)
    mx, cb = _both(fields, k, 1, form)
    w = np.random.default_rng(7).normal(size=2 * k)
    pts = _rings(k, car, radii, 8)
    ours = _dense(_derivatives(cb, k, q.size, w)(pts, q))
    ref = _dense(_derivatives(mx, k, q.size, w)(pts, q))
    for a, b in zip(ours, ref, strict=True):
        _close(a, b)
    uncut = factored.field_callback(*fields, k, 1, GRID, EGO, dataclasses.replace(CONFIG, pair_cutoff=None))
    plain = np.asarray(uncut(pts, q)).ravel()[k:]
    blended = ours[0].ravel()[k:]
    gate = existence_gate(pts[3], np.array([-1e9]), np.array([1e9]), CONFIG.gate_sharpness,
                          CONFIG.gate_depth).value.ravel()
    near, band, far = radii < r0, (radii > r0) & (radii < r1), radii > r1
    np.testing.assert_allclose(blended[near], plain[near], rtol=0, atol=1e-12)
    np.testing.assert_allclose(blended[far] + gate[far], CONFIG.pair_far_logit, rtol=0, atol=1e-12)
    gap = np.abs(plain[band] + gate[band] - CONFIG.pair_far_logit)  # the network's own distance to c
    assert np.all(np.abs(blended[band] - plain[band]) <= gap)
    assert np.count_nonzero(ours[1][k:][:, 4 * np.flatnonzero(far)]) == 0  # no pose derivative far away


def test_weighted_hessian_is_the_hessian_of_a_sum_of_functions_of_the_logits(fields):
    """field_hessian(P, q, a, b) = J' diag(a) J + sum_j b_j Hess(F_j), block-diagonal 4 x 4 per pose."""
    k, n_slots = 25, 1
    car = _car()
    q = _q([car], n_slots)
    mx, cb = _both(fields, k, n_slots)
    m = k * (1 + n_slots)
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=m), rng.normal(size=m)
    pts = _poses(k, 2, car)
    ref_fn = _derivatives(mx, k, q.size, b)
    _, jac, hess_b = _dense(ref_fn(pts, q))
    ours = cb.field_hessian(pts, q, a, b)
    _close(np.asarray(ca.densify(ours)), jac.T @ np.diag(a) @ jac + hess_b)
    assert ours.sparsity().nnz() == 16 * k  # one dense 4 x 4 block per pose, nothing else


def test_an_empty_slot_has_finite_derivatives(fields):
    """An empty slot (existence [+1e9, -1e9]) is gated off everywhere: its logits are the pair field
    minus the gate depth, with finite derivatives (the MX graph's exp overflow gives NaN there)."""
    k = 12
    q = _q([], 1)
    mx, cb = _both(fields, k, 1)
    pts = _poses(k, 3, _car())
    w = np.ones(2 * k)
    ours = _dense(_derivatives(cb, k, q.size, w)(pts, q))
    ref = _dense(_derivatives(mx, k, q.size, w)(pts, q))
    _close(ours[0], ref[0])
    assert all(np.all(np.isfinite(v)) for v in ours)
    assert np.all(ours[0][0, k:] < -CONFIG.gate_depth + 50.0)  # pair logit (< 50) minus the depth


def test_the_cache_follows_new_inputs(fields):
    """The evaluator remembers one point; values at another point, or with other parameters, are new
    (a callback's inputs are views of CasADi's buffers, which later calls overwrite)."""
    k = 15
    car = _car()
    _, cb = _both(fields, k, 1)
    p1, p2 = _poses(k, 5, car), _poses(k, 6, car)
    q1, q2 = _q([car], 1), _q([car], 1, offset=-1.0)
    pts, q = ca.MX.sym("P", 4, k), ca.MX.sym("q", q1.size)
    jac = ca.Function("j", [pts, q], [ca.jacobian(cb(pts, q), pts)])
    j2_fresh = np.asarray(ca.densify(jac(p2, q1)))
    v1 = np.asarray(cb(p1, q1)).ravel()
    j1 = np.asarray(ca.densify(jac(p1, q1)))
    assert np.max(np.abs(np.asarray(ca.densify(jac(p2, q1))) - j2_fresh)) == 0.0
    assert np.max(np.abs(j1 - j2_fresh)) > 0.0
    v1_offset = np.asarray(cb(p1, q2)).ravel()
    np.testing.assert_allclose(v1_offset[:k], v1[:k] - 1.4, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(v1_offset[k:], v1[k:])


def test_track_and_gate_match_their_definitions():
    """Piecewise-linear track (right segment at a knot, half rate at a clamped end, 0 beyond) and the
    gate's derivatives against central differences."""
    grid = np.array([0.0, 1.0, 3.0])
    values = np.array([[[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [5.0, 2.0, 0.5]]])
    t = np.array([0.5, 1.0, 2.0, 0.0, 3.0, -1.0, 4.0])
    pose, rate = obstacle_track(grid, values, t)
    np.testing.assert_allclose(pose[0, :, 0], [0.5, 1.0, 3.0, 0.0, 5.0, 0.0, 5.0])
    np.testing.assert_allclose(rate[0, :, 0], [1.0, 2.0, 2.0, 0.5, 1.0, 0.0, 0.0])
    ts, h = np.linspace(-1.0, 5.0, 13), 1e-5
    start, end = np.array([1.0, -1e9]), np.array([3.5, 1e9])
    g = existence_gate(ts, start, end, 4.0, 50.0)
    gp, gm = existence_gate(ts + h, start, end, 4.0, 50.0), existence_gate(ts - h, start, end, 4.0, 50.0)
    np.testing.assert_allclose(g.d1, (gp.value - gm.value) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(g.d2, (gp.d1 - gm.d1) / (2 * h), atol=1e-4)
    assert np.all(g.value[1] == 0.0)  # always there: never gated


def test_bspline_track_is_twice_differentiable_and_close_to_its_samples():
    """The B-spline track: rate and acceleration are its central differences, both continuous across
    a knot (the linear track's rate jumps there), a straight track at constant speed is reproduced
    exactly to the grid's ends, and a curved one stays within h^2 / 6 times its second derivative."""
    grid = np.arange(0.0, 6.01, 0.2)
    h = grid[1] - grid[0]
    curved = np.stack([3.0 * grid + 0.75 * grid**2, np.sin(grid), 0.1 * grid**2], axis=1)[None]  # (1, L, 3)
    t = np.array([0.37, 1.9, 3.33, 5.5])
    pose, rate, acc = bspline_track(grid, curved, t)
    e = 1e-5
    (pp, rp, _), (pm, rm, _) = bspline_track(grid, curved, t + e), bspline_track(grid, curved, t - e)
    np.testing.assert_allclose(rate, (pp - pm) / (2 * e), atol=1e-6)
    np.testing.assert_allclose(acc, (rp - rm) / (2 * e), atol=1e-5)
    knot = np.array([grid[10] - 1e-9, grid[10] + 1e-9])
    _, r_knot, a_knot = bspline_track(grid, curved, knot)
    np.testing.assert_allclose(r_knot[0, 0], r_knot[0, 1], atol=1e-6)
    np.testing.assert_allclose(a_knot[0, 0], a_knot[0, 1], atol=1e-6)
    _, r_lin = obstacle_track(grid, curved, knot)
    assert abs(r_lin[0, 0, 0] - r_lin[0, 1, 0]) > 0.2  # the kink the spline removes (1.5 * 0.2 m/s)
    ts = np.linspace(grid[0], grid[-1], 301)  # the ends included (where the rate is halved, see above)

    def line(t):
        return np.stack([2.0 + 5.0 * t, -1.0 + 0.5 * t, 0.3 + 0.0 * t], axis=1)

    p_s, r_s, a_s = bspline_track(grid, line(grid)[None], ts)
    np.testing.assert_allclose(p_s[0], line(ts), atol=1e-12)
    np.testing.assert_allclose(r_s[0, 1:-1], np.broadcast_to([5.0, 0.5, 0.0], (299, 3)), atol=1e-10)
    np.testing.assert_allclose(a_s[0], 0.0, atol=1e-9)
    p_c, _, _ = bspline_track(grid, curved, grid[1:-1])
    bound = h * h / 6 * np.array([1.5, 1.0, 0.2])  # max |second derivative| of each column
    assert np.all(np.abs(p_c[0] - curved[0, 1:-1]) <= bound + 1e-12)


def test_layout_rejects_bad_shapes():
    with pytest.raises(ValueError, match="k must"):
        FactoredLayout(0, 1, tuple(GRID), EGO, 10.0, 50.0)
    with pytest.raises(ValueError, match="grid"):
        FactoredLayout(5, 1, (0.0,), EGO, 10.0, 50.0)
    with pytest.raises(ValueError, match="field_form"):
        factored.FactoredConfig(field_form="sx")
    with pytest.raises(ValueError, match="obstacle_track"):
        factored.FactoredConfig(obstacle_track="cubic")
    with pytest.raises(ValueError, match="uniformly"):
        FactoredLayout(5, 1, (0.0, 0.2, 0.5), EGO, 10.0, 50.0, track="bspline")


PROBLEM = Problem(start=(0.0, 0.0, 0.0), goal=(40.0, 5.0, 0.3), desired_speed=40 / 3.6, max_curvature=0.2,
                  bounds=BOUNDS, n_poses=16)


def _trajectory(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, PROBLEM.n_poses)
    p = np.c_[40.0 * s + rng.normal(0, 0.5, s.size), 5.0 * s + rng.normal(0, 0.5, s.size),
              0.3 * s + rng.normal(0, 0.2, s.size), 8.0 * s + rng.uniform(0, 0.05, s.size)]
    p[0, :3], p[-1, :3] = PROBLEM.start, PROBLEM.goal
    return p


@pytest.mark.parametrize("collision", ["penalty", "constraint"])
def test_the_nlp_takes_the_callbacks_own_hessian(fields, collision):
    """build_nlp with the callback (its field_hessian) and with the MX graph (CasADi's AD): the same
    objective, gradient, constraints and Lagrangian Hessian."""
    config = NlpConfig(collision=collision)
    k = n_field_points(PROBLEM, config)
    car = _car(y0=-12.0)  # crosses the route near x = 22 m at t = 4 s
    q = _q([car], 1)
    mx, cb = _both(fields, k, 1)
    weights = Weights(softplus_beta=1.0)
    ours, ref = (build_nlp(PROBLEM, weights, fn, config, field_params=q) for fn in (cb, mx))
    rng = np.random.default_rng(7)
    for seed in range(2):
        z = ours.pack(_trajectory(seed))
        lam_f, lam_g = rng.uniform(0.5, 2.0), rng.normal(size=ours.ng)
        for name in ("f", "grad_f", "g"):
            _close(np.asarray(getattr(ours, name)(z)), np.asarray(getattr(ref, name)(z)))
        h_ours = ours.hess_lag_fn(z, ours.p_value, lam_f, lam_g)
        h_ref = ref.hess_lag_fn(z, ref.p_value, lam_f, lam_g)
        _close(np.asarray(ca.densify(h_ours)), np.asarray(ca.densify(h_ref)))


def test_a_malformed_own_hessian_is_rejected(fields):
    config = NlpConfig()
    k = n_field_points(PROBLEM, config)
    _, cb = _both(fields, k, 1)
    bad = ca.Function("bad", [ca.MX.sym("P", 4, k)], [ca.MX.zeros(1, 1)])

    class Wrapped:  # a field function whose field_hessian has the wrong signature
        def __init__(self, fn):
            self.fn, self.field_hessian = fn, bad

        def __getattr__(self, name):
            return getattr(self.fn, name)

        def __call__(self, *args):
            return self.fn(*args)

    with pytest.raises(ValueError, match="field_hessian"):
        build_nlp(PROBLEM, Weights(), Wrapped(cb), config, field_params=_q([_car()], 1))
