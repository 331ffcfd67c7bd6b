"""The NLP evaluates the shared cost terms, has the declared structure, and packs/unpacks losslessly."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from formulations import terms
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.ops import NUMPY
from formulations.problem import Problem, Weights, trajectory_cost

N = 20
SPEED = 40 / 3.6
PROBLEM = Problem(
    start=(0.0, 0.0, 0.0),
    goal=(40.0, 5.0, 0.3),
    desired_speed=SPEED,
    max_curvature=0.2,
    bounds=(-10.0, -20.0, 60.0, 20.0),
    n_poses=N,
)
W = Weights()


def disc_field(k: int, centre=(20.0, 1.0), speed=0.5, radius=3.0) -> ca.Function:
    """Analytic stand-in field: a smooth logit of a disc moving along +x at ``speed`` m/s."""
    p = ca.SX.sym("P", 4, k)
    d2 = (p[0, :] - centre[0] - speed * p[3, :]) ** 2 + (p[1, :] - centre[1]) ** 2
    return ca.Function("disc", [p], [4.0 * (1.0 - d2 / radius**2)])


def disc_numpy(pts: np.ndarray, centre=(20.0, 1.0), speed=0.5, radius=3.0) -> np.ndarray:
    d2 = (pts[:, 0] - centre[0] - speed * pts[:, 3]) ** 2 + (pts[:, 1] - centre[1]) ** 2
    return 4.0 * (1.0 - d2 / radius**2)


def wiggly_poses(seed: int = 0) -> np.ndarray:
    """A generic (infeasible) trajectory with the problem's end poses and increasing times."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, N)
    x = 40.0 * s + rng.normal(0, 0.5, N)
    y = 5.0 * s + rng.normal(0, 0.5, N)
    th = 0.3 * s + rng.normal(0, 0.2, N)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.1, 0.4, N - 1)])
    p = np.c_[x, y, th, t]
    p[0, :3], p[-1, :3] = PROBLEM.start, PROBLEM.goal
    return p


def build(config: NlpConfig):
    k = n_field_points(PROBLEM, config)
    return build_nlp(PROBLEM, W, disc_field(k) if k else None, config)


def numpy_segment_points(p: np.ndarray, u: float) -> np.ndarray:
    return np.c_[terms.segment_points(NUMPY, p[:, 0], p[:, 1], p[:, 2], p[:, 3], u)]


def test_pack_unpack_round_trip():
    nlp = build(NlpConfig())
    p = wiggly_poses()
    z = nlp.pack(p)
    assert z.shape == (nlp.nz,) == (4 * (N - 1),)
    np.testing.assert_array_equal(nlp.unpack(z), p)
    np.testing.assert_array_equal(nlp.pack(nlp.unpack(z)), z)
    with pytest.raises(ValueError, match="shape"):
        nlp.pack(p[:-1])


@pytest.mark.parametrize("velocity", ["max_speed", "equality"])
def test_objective_and_constraints_equal_the_numpy_terms(velocity):
    config = NlpConfig(velocity=velocity, collision="constraint", segment_u=(0.3, 0.7))
    nlp = build(config)
    p = wiggly_poses(1)
    x, y, th, t = p.T
    z = nlp.pack(p)
    f = W.dist * terms.smoothness(NUMPY, x, y, th, W.angle_weight)
    f += W.time * terms.time_regularisation(NUMPY, t)
    delta = terms.velocity_residual(NUMPY, x, y, th, t, PROBLEM.desired_speed)
    if velocity == "max_speed":
        f += W.vel * terms.velocity_loss(NUMPY, delta)
    assert float(nlp.f(z)) == pytest.approx(f, rel=1e-12)
    assert 0.5 * float(ca.sumsqr(nlp.residual(z))) == pytest.approx(f, rel=1e-12)
    g = np.asarray(nlp.g(z)).ravel()
    step = terms.step_length(NUMPY, x, y)
    expected = {
        "nonholonomic": terms.nonholonomic_residual(NUMPY, x, y, th),
        "velocity": delta if velocity == "equality" else terms.speed_margin(NUMPY, x, y, t, SPEED),
        "curvature": terms.curvature_margin(NUMPY, x, y, th, PROBLEM.max_curvature),
        "forward": terms.forward_progress(NUMPY, x, y, th),
        "dt": np.diff(t),
        "acceleration": terms.longitudinal_acceleration(NUMPY, x, y, t),
        # the free start speed and the point goal: the rows exist, their bounds decide
        "start_speed": np.r_[step[0] + 0.5 * 3.0 * t[1] ** 2, 0.5 * 3.0 * t[1] ** 2 - step[0]],
        "goal": np.r_[0.0, 0.0, 0.0],
        "goal_speed": np.r_[step[-1], -step[-1]],
        "collision": disc_numpy(np.vstack([p[1:-1]] + [numpy_segment_points(p, u) for u in (0.3, 0.7)])),
    }
    assert set(nlp.g_slices) == set(expected)
    for name, value in expected.items():
        np.testing.assert_allclose(g[nlp.g_slices[name]], value, rtol=1e-12, atol=1e-12, err_msg=name)
    assert nlp.ng == g.size == sum(v.size for v in expected.values())


def test_feasible_trajectory_objective_is_trajectory_cost():
    """On a straight trajectory at the desired speed every constraint holds and f is the shared cost."""
    problem = Problem(
        start=(0.0, 0.0, 0.0),
        goal=(50.0, 0.0, 0.0),
        desired_speed=10.0,
        max_curvature=0.2,
        bounds=(-10.0, -10.0, 60.0, 10.0),
        n_poses=N,
    )
    nlp = build_nlp(problem, W, None, NlpConfig(collision="none"))
    xs = np.linspace(0, 50, N)
    p = np.c_[xs, 0 * xs, 0 * xs, xs / 10.0]
    z = nlp.pack(p)
    assert nlp.violation(z) < 1e-9
    assert float(nlp.f(z)) == pytest.approx(trajectory_cost(p, problem, W), rel=1e-12)


def test_penalty_mode_adds_the_collision_term():
    config = NlpConfig(collision="penalty")
    nlp = build(config)
    p = wiggly_poses(2)
    z = nlp.pack(p)
    smooth = float(build_nlp(PROBLEM, W, None, NlpConfig(collision="none")).f(z))
    logits = disc_numpy(np.vstack([p[1:-1], numpy_segment_points(p, 0.5)]))
    col = W.col * terms.collision_penalty(NUMPY, logits, W.softplus_beta)
    assert float(nlp.f(z)) == pytest.approx(smooth + col, rel=1e-10)
    assert "collision" not in nlp.g_slices


def test_sparsity_is_local():
    """A constraint touches at most two neighbouring poses (the acceleration block three) and the goal
    time; the GN Hessian is banded."""
    nlp = build(NlpConfig())
    z = nlp.pack(wiggly_poses(3))
    jac = nlp.jac_g(z).sparsity()
    assert jac.size() == (nlp.ng, nlp.nz)
    assert max(len(jac.get_col()[jac.colind()[c] : jac.colind()[c + 1]]) for c in range(nlp.nz)) < 20
    rows, cols = np.array(jac.get_triplet())
    pose = cols // 4
    acc = nlp.g_slices["acceleration"]
    for r in np.unique(rows):
        span = pose[rows == r]
        assert span.max() - span.min() <= (2 if acc.start <= r < acc.stop else 1)
    h = np.asarray(ca.DM(nlp.hess_gn(z)).full())
    np.testing.assert_allclose(h, h.T, atol=1e-9)
    assert np.linalg.eigvalsh(h).min() > -1e-8 * np.abs(h).max()
    hr, hc = np.nonzero(h)
    assert np.abs(hr // 4 - hc // 4).max() <= 2


def test_gauss_newton_is_exact_for_linear_residuals():
    """With the velocity as a constraint and no collision term, r(z) is linear except the heading wrap."""
    nlp = build_nlp(PROBLEM, W, None, NlpConfig(velocity="equality", collision="none"))
    z = nlp.pack(wiggly_poses(4))
    exact = ca.Function("h", [nlp.z, nlp.p_sym], [ca.hessian(nlp.f_expr, nlp.z)[0]])
    np.testing.assert_allclose(
        ca.DM(nlp.hess_gn(z)).full(), ca.DM(exact(z, nlp.p_value)).full(), rtol=1e-9, atol=1e-6
    )


def test_penalty_gn_hessian_is_psd():
    nlp = build(NlpConfig(collision="penalty"))
    h = np.asarray(ca.DM(nlp.hess_gn(nlp.pack(wiggly_poses(5)))).full())
    assert np.linalg.eigvalsh(0.5 * (h + h.T)).min() > -1e-8 * np.abs(h).max()


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="velocity"):
        NlpConfig(velocity="fast")
    with pytest.raises(ValueError, match="collision"):
        NlpConfig(collision="maybe")
    with pytest.raises(ValueError, match="segment_u"):
        NlpConfig(segment_u=(1.0,))
    with pytest.raises(ValueError, match="field function"):
        build_nlp(PROBLEM, W, None, NlpConfig())
    with pytest.raises(ValueError, match="4 x"):
        build_nlp(PROBLEM, W, disc_field(5), NlpConfig())


@pytest.mark.parametrize("collision", ["penalty", "constraint", "none"])
@pytest.mark.parametrize("velocity", ["max_speed", "equality"])
def test_hand_built_lagrangian_hessian_matches_casadi_ad(collision, velocity):
    """The hess_lag handed to IPOPT equals CasADi's own Hessian of lam_f f + lam_g' g (upper triangle)."""
    nlp = build(NlpConfig(collision=collision, velocity=velocity, segment_u=(0.3, 0.7)))
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nlp.ng)
    lag = lam_f * nlp.f_expr + ca.dot(lam_g, nlp.g_expr)
    reference = ca.Function("ref", [nlp.z, nlp.p_sym, lam_f, lam_g], [ca.triu(ca.hessian(lag, nlp.z)[0])])
    rng = np.random.default_rng(3)
    for seed in range(3):
        z = nlp.pack(wiggly_poses(seed))
        lf, lg = rng.uniform(0.5, 2.0), rng.normal(size=nlp.ng)
        ours = np.asarray(ca.densify(nlp.hess_lag_fn(z, nlp.p_value, lf, lg)))
        ref = np.asarray(ca.densify(reference(z, nlp.p_value, lf, lg)))
        assert np.max(np.abs(ours - ref)) <= 1e-8 * max(1.0, np.max(np.abs(ref)))


@pytest.mark.parametrize("collision", ["penalty", "constraint", "none"])
def test_the_explicit_constraint_jacobian_is_casadis_ad(collision):
    """IPOPT's jac_g (the analytic block from its own SX function, then the field rows) equals
    CasADi's AD of the whole constraint vector."""
    nlp = build(NlpConfig(collision=collision, segment_u=(0.5,)))
    z = nlp.pack(wiggly_poses(3))
    g, jac = nlp.jac_g_fn(z, nlp.p_value)
    ref = ca.Function("ref", [nlp.z, nlp.p_sym], [nlp.g_expr, ca.jacobian(nlp.g_expr, nlp.z)])(z, nlp.p_value)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref[0]), rtol=0, atol=1e-12)
    dense = [np.asarray(ca.densify(j)) for j in (jac, ref[1])]
    np.testing.assert_allclose(dense[0], dense[1], rtol=0, atol=1e-10)
    assert jac.size1() == nlp.ng and jac.nnz() > 0


def test_acceleration_block_bounds_and_known_value():
    """A straight line whose second half is driven at twice the speed: one jump of dv / mean dt."""
    nlp = build(NlpConfig(collision="none", accel_limit=2.5))
    sl = nlp.g_slices["acceleration"]
    assert np.all(nlp.lbg[sl] == -2.5) and np.all(nlp.ubg[sl] == 2.5) and sl.stop - sl.start == N - 2
    x = np.linspace(0.0, 40.0, N)
    dt = np.where(np.arange(N - 1) < (N - 1) // 2, 0.4, 0.2)
    t = np.r_[0.0, np.cumsum(dt)]
    a = terms.longitudinal_acceleration(NUMPY, x, np.zeros(N), t)
    ds = 40.0 / (N - 1)
    jump = (N - 1) // 2 - 1
    assert a[jump] == pytest.approx((ds / 0.2 - ds / 0.4) / 0.3, rel=1e-6)
    assert np.allclose(np.delete(a, jump), 0.0, atol=1e-6)
    assert "acceleration" not in build(NlpConfig(collision="none", accel_limit=None)).g_slices
