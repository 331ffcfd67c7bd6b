"""SQP/OSQP: same solutions as IPOPT on generic and real NLPs, warm starts, failures, sparsity bookkeeping."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
import scipy.sparse
from conftest import ROAD, TIGHT_IPOPT, moving_disc, straight_start

from formulations import ipopt, sqp_osqp
from formulations.nlp import NlpConfig, build_nlp, n_field_points
from formulations.problem import Weights, residuals
from formulations.sqp_osqp import SqpConfig, least_squares_nlp, solve
from formulations.status import Status

TIGHT = SqpConfig(tol_stationarity=1e-10, tol_primal=1e-10, tol_complementarity=1e-10)


def ipopt_reference(nlp, z_sym, residual, g, z0):
    """IPOPT (casadi.nlpsol, tight tolerances, no bound relaxation) on the same problem."""
    solver = ca.nlpsol(
        "ref",
        "ipopt",
        {"x": z_sym, "f": 0.5 * ca.dot(residual, residual), "g": g},
        {
            "print_time": 0,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": 1e-12,
            "ipopt.bound_relax_factor": 0.0,
        },
    )
    sol = solver(x0=z0, lbx=nlp.lbz, ubx=nlp.ubz, lbg=nlp.lbg, ubg=nlp.ubg)
    assert solver.stats()["return_status"] == "Solve_Succeeded"
    return np.asarray(sol["x"]).ravel()


def sphere_problem():
    """4 variables, a nonlinear equality (a sphere), a bilinear inequality and a variable bound.

    From z = 0 the sphere's linearisation is inconsistent (zero gradient), so the first step must come
    from the elastic QP.
    """
    z = ca.SX.sym("z", 4)
    r = ca.vertcat(z[0] - 1, 10 * (z[1] - z[0] ** 2), z[2] - 2, z[3] + 1)
    g = ca.vertcat(z[0] ** 2 + z[1] ** 2 + z[2] ** 2 - 4, z[0] * z[3])
    nlp = least_squares_nlp(z, r, g, -np.inf, [np.inf, np.inf, 1.5, np.inf], [0, -0.5], [0, np.inf])
    return nlp, z, r, g


def chain_problem(n: int = 30):
    """A smooth planar chain from (0, 0) to (10, 0): equal segment lengths, outside a disc of radius 2."""
    p = ca.SX.sym("p", 2 * n)
    x, y = p[0::2], p[1::2]
    r = ca.vertcat(x[2:] - 2 * x[1:-1] + x[:-2], y[2:] - 2 * y[1:-1] + y[:-2])
    seg = (x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2
    g = ca.vertcat(seg[1:] - seg[:-1], (x - 5) ** 2 + (y - 0.3) ** 2)
    lbz, ubz = np.full(2 * n, -np.inf), np.full(2 * n, np.inf)
    lbz[:2] = ubz[:2] = 0.0
    lbz[-2:] = ubz[-2:] = (10.0, 0.0)
    lbg = np.r_[np.zeros(n - 2), np.full(n, 4.0)]
    ubg = np.r_[np.zeros(n - 2), np.full(n, np.inf)]
    z0 = np.c_[np.linspace(0, 10, n), np.full(n, 0.01)].ravel()
    return least_squares_nlp(p, r, g, lbz, ubz, lbg, ubg), p, r, g, z0


@pytest.mark.parametrize("hessian", ["gauss_newton", "exact_regularised"])
def test_chain_matches_ipopt(hessian):
    nlp, p, r, g, z0 = chain_problem()
    ref = ipopt_reference(nlp, p, r, g, z0)
    res = solve(nlp, z0, dataclasses.replace(TIGHT, hessian=hessian))
    assert res.status is Status.SOLVED, res.message
    np.testing.assert_allclose(res.warm["x"], ref, atol=1e-6)
    assert res.extra["violation"] < 1e-9
    assert [row["iter"] for row in res.trace] == list(range(1, res.iterations + 1))
    assert all(row["wall_s"] <= res.seconds for row in res.trace)


def test_inconsistent_linearisation_uses_the_elastic_qp_and_matches_ipopt():
    nlp, z, r, g = sphere_problem()
    z0 = np.zeros(4)
    ref = ipopt_reference(nlp, z, r, g, z0)
    res = solve(nlp, z0, TIGHT)
    assert res.status is Status.SOLVED, res.message
    assert res.extra["elastic_steps"] >= 1
    np.testing.assert_allclose(res.warm["x"], ref, atol=1e-6)
    assert res.objective == pytest.approx(float(nlp.f(ref)), abs=1e-9)


def test_warm_start_from_the_solution_converges_at_once():
    nlp, *_, z0 = chain_problem()
    cold = solve(nlp, z0)
    assert cold.status is Status.SOLVED and cold.iterations > 2
    warm = solve(nlp, None, warm=cold.warm)
    assert warm.status is Status.SOLVED and warm.iterations <= 2
    np.testing.assert_allclose(warm.warm["x"], cold.warm["x"], atol=1e-8)
    # Primal point only (no multipliers): one QP recovers them.
    primal = solve(nlp, cold.warm["x"])
    assert primal.status is Status.SOLVED and primal.iterations <= 2


def test_infeasible_nlp_is_not_reported_converged_and_returns_the_best_iterate():
    """Inside the unit disc and on the far side of x + y = 3 at once: no feasible point."""
    z = ca.SX.sym("z", 2)
    nlp = least_squares_nlp(
        z,
        z - np.array([0.2, -0.1]),
        ca.vertcat(ca.dot(z, z), z[0] + z[1]),
        -np.inf,
        np.inf,
        [-np.inf, 3.0],
        [1.0, np.inf],
    )
    res = solve(nlp, np.array([0.5, 0.5]), SqpConfig(max_iter=50))
    assert not res.status.converged
    assert res.status in (Status.INFEASIBLE, Status.NUMERICAL_ERROR, Status.MAX_ITERATIONS)
    assert np.all(np.isfinite(res.poses))
    # The least violation is at (1, 1)/sqrt(2): 3 - sqrt(2) on the line plus 0 on the disc, split somehow.
    assert res.extra["violation"] > 0.5

    def merit(zz):
        return float(nlp.f(zz)) + res.warm["penalty"] * float(
            np.sum(np.maximum(0, np.r_[zz @ zz - 1.0, 3.0 - zz.sum()]))
        )

    assert merit(res.warm["x"]) <= merit(np.array([0.5, 0.5])) + 1e-12


def test_max_iterations_status():
    nlp, *_, z0 = chain_problem()
    res = solve(nlp, z0, SqpConfig(max_iter=1))
    assert res.status is Status.MAX_ITERATIONS and res.iterations == 1


# ------------------------------------------------------------------------------------------------
# The real planning NLP (formulations.nlp) with a smooth analytic moving-disc field.

N = 20
SPEED = 40 / 3.6


def road_nlp(config: NlpConfig, vy: float = 2.0):
    return build_nlp(ROAD, Weights(), moving_disc(n_field_points(ROAD, config), vy=vy), config)


@pytest.mark.parametrize(
    "velocity,collision", [("max_speed", "constraint"), ("equality", "constraint"), ("max_speed", "penalty")]
)
def test_real_nlp_converges_feasible_like_ipopt(velocity, collision):
    config = NlpConfig(velocity=velocity, collision=collision)
    nlp = road_nlp(config)
    z0 = nlp.pack(straight_start(ROAD))
    res = solve(nlp, z0)
    assert res.status is Status.SOLVED, res.message
    r = residuals(res.poses, ROAD)
    assert r.nonholonomic < 1e-6 and r.curvature < 1e-6 and r.backward < 1e-6 and r.min_dt > 0
    assert (r.velocity if velocity == "equality" else r.speed_excess) < 1e-6
    assert nlp.violation(res.warm["x"]) < 1e-6
    if collision == "constraint":
        assert float(np.max(np.asarray(nlp.g(res.warm["x"])).ravel()[nlp.g_slices["collision"]])) <= -1 + 1e-6
    np.testing.assert_allclose(res.poses[[0, -1], :3], np.array([ROAD.start, ROAD.goal]), atol=1e-8)
    ref = ipopt.solve(nlp, z0, TIGHT_IPOPT)
    assert ref.status.converged
    assert res.objective == pytest.approx(ref.objective, rel=1e-6)


def test_real_nlp_warm_start_after_an_obstacle_change():
    config = NlpConfig()
    first = road_nlp(config)
    res = solve(first, first.pack(straight_start(ROAD)))
    moved = road_nlp(config, vy=2.2)
    cold = solve(moved, moved.pack(straight_start(ROAD)))
    warm = solve(moved, None, warm=res.warm)
    assert res.status.converged and cold.status.converged and warm.status.converged
    assert warm.iterations <= cold.iterations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-6)
    # Warm from IPOPT's own solution and multipliers (the same warm keys).
    ip = ipopt.solve(moved, moved.pack(straight_start(ROAD)), TIGHT_IPOPT)
    from_ipopt = solve(moved, None, warm=ip.warm)
    assert from_ipopt.status is Status.SOLVED and from_ipopt.iterations <= 2


# ------------------------------------------------------------------------------------------------
# Bookkeeping and validation.


@pytest.mark.parametrize("store", ["full", "lower", "upper"])
def test_hessian_map_assembles_the_upper_triangle(store):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    h = a @ a.T
    h[0, 3] = h[3, 0] = 0.0
    stored = {"full": h, "lower": np.tril(h), "upper": np.triu(h)}[store]
    dm = ca.DM(scipy.sparse.csc_matrix(stored))
    assert dm.nnz() == np.count_nonzero(stored)
    hmap = sqp_osqp.hessian_map(dm.sparsity(), 5)
    upper = hmap.matrix(np.r_[np.asarray(dm.nonzeros()), np.full(5, 0.5)]).toarray()
    np.testing.assert_allclose(upper, np.triu(h) + 0.5 * np.eye(5), atol=1e-12)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="hessian"):
        SqpConfig(hessian="bfgs")
    with pytest.raises(ValueError, match="backtrack"):
        SqpConfig(backtrack=1.5)
    nlp, *_, z0 = chain_problem()
    with pytest.raises(ValueError, match="shape"):
        solve(nlp, z0[:-1])
    with pytest.raises(ValueError, match="warm"):
        solve(nlp, None)
    with pytest.raises(ValueError, match="lam_g"):
        solve(nlp, z0, warm={"lam_g": np.zeros(3)})


def test_method_is_registered_with_its_solver_options():
    from dnfomp_nlp.planners_sqp import SqpPlanConfig
    from dnfomp_nlp.planning import make_config
    from dnfomp_nlp.registry import METHODS

    assert METHODS["sqp_osqp"].config_cls is SqpPlanConfig
    options = {"max_iter": 7, "hessian": "exact_regularised", "osqp_eps_abs": 1e-4}
    cfg = make_config("sqp_osqp", options).solver
    assert isinstance(cfg, SqpConfig) and (cfg.max_iter, cfg.hessian, cfg.osqp_eps_abs) == tuple(
        options.values()
    )
    with pytest.raises(ValueError, match="unknown option 'solver.max_iters'.*did you mean.*solver.max_iter"):
        make_config("sqp_osqp", {"solver.max_iters": 3})
