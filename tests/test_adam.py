"""The Adam/Lagrange baseline: preconditioner, schedule, multipliers, reparametrisation, end to end.

The end-to-end runs use the real field (``field.FieldTrainer``, online training) and the exact
geometry on a small synthetic map: a 70 x 20 m corridor with a block across the straight line.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dnfomp_nlp.geometry import check_trajectory, label_function
from dnfomp_nlp.planners_adam import (
    AdamPlannerConfig,
    NfompConfig,
    ReplanConfig,
    frozen_at,
    run_adam,
    run_nfomp,
)
from dnfomp_nlp.planning import make_config
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import EgoSpec, Scenario, StartGoalPose, load_scenario
from field import CollisionField
from field.training import FieldTrainer
from formulations.adam import AdamConfig, cyclic_lr, solve, update_multipliers
from formulations.precondition import preconditioner, smoothness_hessian
from formulations.problem import Problem, residuals
from formulations.reparam import cumulative_arclength, reparam_arclength, reparam_time, times_at_speed
from formulations.status import Status

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- preconditioner
def _sum_sq_diff(v: torch.Tensor) -> torch.Tensor:
    return torch.sum((v[1:] - v[:-1]) ** 2)


def test_spatial_hessian_is_that_of_the_smoothness_term_with_fixed_ends() -> None:
    n = 7

    def f(interior: torch.Tensor) -> torch.Tensor:
        return _sum_sq_diff(torch.cat([torch.tensor([1.0]), interior, torch.tensor([-2.0])]))

    hess = torch.autograd.functional.hessian(f, torch.randn(n, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(smoothness_hessian(n), hess, atol=1e-12)
    assert smoothness_hessian(n)[0, 0] == 4 and smoothness_hessian(n)[0, 1] == -2


def test_time_hessian_is_that_of_the_smoothness_term_with_a_free_goal_time() -> None:
    n = 6

    def f(times: torch.Tensor) -> torch.Tensor:  # t_1 .. t_N, t_0 = 0 fixed, t_N free
        return _sum_sq_diff(torch.cat([torch.zeros(1, dtype=times.dtype), times]))

    hess = torch.autograd.functional.hessian(f, torch.rand(n, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(smoothness_hessian(n, free_end=True), hess, atol=1e-12)


@pytest.mark.parametrize("free_end", [False, True])
def test_preconditioner_is_the_inverse_and_a_smoothing_kernel(free_end: bool) -> None:
    n, alpha = 98, 5.0
    p = preconditioner(n, alpha, free_end)
    a = alpha * smoothness_hessian(n, free_end) + np.eye(n)
    np.testing.assert_allclose(p @ a, np.eye(n), atol=1e-10)
    np.testing.assert_allclose(p, p.T, atol=1e-12)
    assert np.all(p > 0)
    # rows sum to 1 where H has zero row sums; next to a fixed end the leak is exactly alpha P H 1
    h1 = smoothness_hessian(n, free_end) @ np.ones(n)
    np.testing.assert_allclose(p.sum(axis=1) + alpha * p @ h1, 1.0, atol=1e-10)
    np.testing.assert_allclose(p.sum(axis=1)[n // 2 - 5 : n // 2 + 5], 1.0, atol=1e-6)
    if free_end:
        assert p.sum(axis=1)[-1] == pytest.approx(1.0, abs=1e-6)
    else:
        assert p.sum(axis=1)[-1] < 0.9  # the fixed goal absorbs part of the last pose's gradient


def test_preconditioner_alpha_zero_is_identity_and_negative_is_rejected() -> None:
    np.testing.assert_allclose(preconditioner(5, 0.0), np.eye(5))
    with pytest.raises(ValueError, match="alpha"):
        preconditioner(5, -1.0)


# ----------------------------------------------------------------------------- schedule
def test_cyclic_lr_bounds_and_period() -> None:
    lo, hi, period = 1e-2, 1e-1, 50
    lrs = np.array([cyclic_lr(i, lo, hi, period) for i in range(400)])
    assert lrs.min() >= lo - 1e-15 and lrs.max() <= hi + 1e-15
    assert lrs[0] == pytest.approx(lo) and lrs[period // 2] == pytest.approx(hi)
    np.testing.assert_allclose(lrs[period:], lrs[:-period])
    # triangular: linear up, linear down
    assert np.all(np.diff(lrs[: period // 2 + 1]) > 0) and np.all(np.diff(lrs[period // 2 : period]) < 0)


# ----------------------------------------------------------------------------- multipliers
def test_multipliers_ascend_on_their_lagrangian_at_rate() -> None:
    rng = np.random.default_rng(0)
    d_nh, d_vel = rng.normal(size=20), rng.normal(size=20)
    lam_nh, lam_vel = rng.normal(size=20), rng.normal(size=20)
    new_nh, new_vel = update_multipliers(lam_nh, lam_vel, d_nh, d_vel, 0.1, "equality")
    np.testing.assert_allclose(new_nh - lam_nh, 0.1 * d_nh)  # term +lambda delta: d/dlambda = +delta
    np.testing.assert_allclose(new_vel - lam_vel, -0.1 * d_vel)  # term -lambda delta: d/dlambda = -delta
    # the step increases each multiplier term of the loss (ascent), for the paper's signs
    assert np.all((new_nh - lam_nh) * d_nh >= 0)
    assert np.all((new_vel - lam_vel) * -d_vel >= 0)


def test_max_speed_multipliers_are_clipped_at_zero() -> None:
    d_vel = np.array([-1.0, 1.0, -0.2])  # delta < 0: faster than v_e
    _, new = update_multipliers(np.zeros(3), np.zeros(3), np.zeros(3), d_vel, 0.1, "max_speed")
    np.testing.assert_allclose(new, [0.1, 0.0, 0.02])


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="velocity_mode"):
        AdamConfig(velocity_mode="pinned")
    with pytest.raises(ValueError, match="iterations"):
        AdamConfig(iterations=0)
    with pytest.raises(ValueError, match="lr_min"):
        AdamConfig(lr_min=0.2, lr_max=0.1)


# ----------------------------------------------------------------------------- reparametrisation
def _wiggly(n: int, cross_pi: bool = False) -> np.ndarray:
    """A curve driven unevenly, with headings along it; optionally driving west (theta near pi)."""
    rng = np.random.default_rng(3)
    s = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, n - 2)]))
    x, y = 40.0 * s, 4.0 * np.sin(3 * s)
    if cross_pi:
        x = -x
    theta = np.arctan2(np.gradient(y), np.gradient(x))
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(0.1, 0.4, n - 1)]))
    return np.stack([x, y, theta, t], axis=1)


@pytest.mark.parametrize("reparam", [reparam_arclength, reparam_time])
@pytest.mark.parametrize("cross_pi", [False, True])
def test_reparametrisation_invariants(reparam, cross_pi: bool) -> None:
    poses = _wiggly(60, cross_pi)
    lam = [np.full(59, 2.5), np.linspace(-1.0, 1.0, 59)]
    out, (lam_const, lam_lin) = reparam(poses, lam, 1.0)
    np.testing.assert_array_equal(out[0, :3], poses[0, :3])
    np.testing.assert_array_equal(out[-1, :3], poses[-1, :3])
    np.testing.assert_allclose(out[:, 3], np.linspace(0.0, poses[-1, 3], 60), atol=1e-12)
    length = cumulative_arclength(poses)[-1]
    assert cumulative_arclength(out)[-1] == pytest.approx(length, rel=2e-3)
    np.testing.assert_allclose(lam_const, 2.5)
    assert np.all(np.diff(lam_lin) >= -1e-12)  # an increasing multiplier profile stays increasing
    # headings interpolated the short way: no jump to the opposite direction when crossing +-pi
    steps = np.arctan2(np.sin(np.diff(out[:, 2])), np.cos(np.diff(out[:, 2])))
    assert np.max(np.abs(steps)) < 0.2


def test_arclength_reparametrisation_spaces_poses_uniformly() -> None:
    out, _ = reparam_arclength(_wiggly(80), [np.zeros(79)], 1.0)
    ds = np.diff(cumulative_arclength(out))
    assert ds.std() / ds.mean() < 0.02


def test_time_reparametrisation_keeps_the_speed_profile() -> None:
    n = 41
    t = 10.0 * np.linspace(0.0, 1.0, n) ** 2  # unevenly sampled times
    poses = np.stack([t**2 / 5.0, np.zeros(n), np.zeros(n), t], axis=1)  # accelerating: x = t^2 / 5
    out, _ = reparam_time(poses, [np.zeros(n - 1)], 1.0)
    np.testing.assert_allclose(out[:, 0], out[:, 3] ** 2 / 5.0, atol=0.2)
    assert np.all(np.diff(out[:, 0], 2) > 0)  # still accelerating at uniform times


def test_goal_time_floor_and_times_at_speed() -> None:
    poses = _wiggly(20)
    poses[-1, 3] = -1.0  # a goal time pushed below the start
    out, _ = reparam_arclength(poses, [np.zeros(19)], 2.0)
    assert out[-1, 3] == pytest.approx(2.0)
    timed = times_at_speed(out, 10.0)
    np.testing.assert_allclose(np.diff(timed[:, 3]), np.diff(cumulative_arclength(out)) / 10.0)


# ----------------------------------------------------------------------------- end to end
EGO = EgoSpec()
N = 30


@pytest.fixture(scope="module")
def corridor() -> Scenario:
    # the straight start's footprint (y 9-11) overlaps the block by about 1 m, so the way around (below)
    # is what the field's gradient says. With the block from y = 8 (3 m of overlap, the start deep inside)
    # the paper's optimiser, its field trained only around the current trajectory, got out in 1 of 5
    # static seeds on an AMD EPYC machine and in seed 0 on the machine this test was written on: a
    # chaotic run, not a test. From y = 9: 10 of 10 (seeds 0-4, static and dynamic), lowest pose 5.9-7.1 m.
    block = np.array([[30.0, 9.0], [38.0, 9.0], [38.0, 20.0], [30.0, 20.0]])
    return Scenario(
        "corridor",
        (0.0, 0.0, 70.0, 20.0),
        [block],
        None,
        EGO,
        StartGoalPose(5.0, 10.0, 0.0),
        StartGoalPose(65.0, 10.0, 0.0),
    )


@pytest.fixture(scope="module")
def runs(corridor: Scenario) -> dict:
    """One static and one dynamic 200-iteration run, shared by the tests below (a few seconds each)."""
    return {dynamic: _run(corridor, dynamic) for dynamic in (False, True)}


def _straight_start() -> np.ndarray:
    """The straight line through the block, at v_e, with noisy headings (non-holonomic residual)."""
    x = np.linspace(5.0, 65.0, N)
    theta = np.concatenate([[0.0], np.random.default_rng(0).normal(0.0, 0.2, N - 2), [0.0]])
    return np.stack([x, np.full(N, 10.0), theta, (x - 5.0) / EGO.desired_speed], axis=1)


def _run(scenario: Scenario, dynamic: bool, seed: int = 0):
    model = CollisionField(
        bounds=scenario.bounds, t_range=(0.0, scenario.horizon_hint()), dynamic=dynamic, seed=seed
    )
    trainer = FieldTrainer(model, label_function(scenario), seed=seed)
    problem = Problem(
        (5.0, 10.0, 0.0), (65.0, 10.0, 0.0), EGO.desired_speed, EGO.max_curvature, scenario.bounds, N
    )
    config = AdamConfig(iterations=200, check_from=50, check_every=25, dynamic=dynamic)

    def checker(poses: np.ndarray) -> bool:
        return check_trajectory(scenario, poses).collision_free

    return problem, solve(problem, _straight_start(), trainer, checker, config, seed=seed)


@pytest.mark.parametrize("dynamic", [False, True])
def test_end_to_end_loss_decreases_and_residuals_shrink(
    corridor: Scenario, runs: dict, dynamic: bool
) -> None:
    problem, res = runs[dynamic]
    assert not check_trajectory(corridor, _straight_start()).collision_free  # the start collides
    objective = np.array([row["objective"] for row in res.trace])
    assert objective[-25:].mean() < 0.5 * objective[:25].mean()
    before = residuals(_straight_start(), problem).nonholonomic
    assert res.extra["residuals"]["nonholonomic"] < 0.5 * before
    assert len(res.trace) == 200 and {"iter", "wall_s", "objective", "col", "violation", "lr"} <= set(
        res.trace[0]
    )
    timings = res.extra["timings"]
    assert timings["field_training"] > 0 and timings["solve"] > 0
    assert res.poses.shape == (N, 4) and np.all(np.diff(res.poses[:, 3]) > 0)
    if res.status == Status.SOLVED:  # never claims success for a colliding trajectory
        assert check_trajectory(corridor, res.poses).collision_free


def test_static_end_to_end_finds_the_way_around(corridor: Scenario, runs: dict) -> None:
    _, res = runs[False]
    assert res.status == Status.SOLVED
    assert check_trajectory(corridor, res.poses).collision_free
    # it went around the block (below it): some pose clearly off the straight line
    assert res.poses[:, 1].min() < 9.0 - 1.0


def test_failure_is_reported_with_the_last_iterate(corridor: Scenario) -> None:
    # a checker that never accepts: the result must say FAILED, never success
    model = CollisionField(bounds=corridor.bounds, t_range=(0.0, 20.0), dynamic=True)
    trainer = FieldTrainer(model, label_function(corridor), seed=0)
    problem = Problem(
        (5.0, 10.0, 0.0), (65.0, 10.0, 0.0), EGO.desired_speed, EGO.max_curvature, corridor.bounds, N
    )
    config = AdamConfig(iterations=20, check_from=10, check_every=10, field_warmup=0)
    res = solve(problem, _straight_start(), trainer, lambda p: False, config)
    assert res.status == Status.FAILED and not res.status.converged
    assert "no collision-free" in res.message
    np.testing.assert_allclose(res.poses, res.warm["poses"])


# ----------------------------------------------------------------------------- planning methods
def test_methods_are_registered_with_their_configs() -> None:
    assert METHODS["adam"].config_cls is AdamPlannerConfig and METHODS["nfomp"].config_cls is NfompConfig
    assert METHODS["replan"].config_cls is ReplanConfig
    assert make_config("nfomp", {}).solver.dynamic is False and make_config("adam", {}).solver.dynamic is True
    assert make_config("adam", {"iterations": 5}).solver.iterations == 5
    assert make_config("replan", {"replan.interval_s": 1.0}).replan.interval_s == 1.0
    # the paper's field: ReLU, plain MLP (the NLP planners preset tanh and Fourier features)
    paper = make_config("adam", {}).field
    assert paper.activation == "relu" and paper.fourier_features == 0
    with pytest.raises(ValueError, match="unknown option"):
        make_config("adam", {"iteration": 5})
    with pytest.raises(ValueError, match="nfomp"):
        run_adam(None, None, 0, AdamPlannerConfig(solver=AdamConfig(dynamic=False)))
    with pytest.raises(ValueError, match="adam"):
        run_nfomp(None, None, 0, NfompConfig(solver=AdamConfig(dynamic=True)))
    with pytest.raises(ValueError, match="interval_s"):
        make_config("replan", {"replan.interval_s": 0.0})


def test_frozen_snapshot_holds_every_obstacle_at_its_current_pose() -> None:
    sc = load_scenario("crossing")
    snap = frozen_at(sc, 7.5)
    now = sc.moving_obstacles[0].pose_at(np.array([7.5]))
    for t in (0.0, 7.5, 30.0):
        np.testing.assert_allclose(snap.moving_obstacles[0].pose_at(np.array([t])), now)


def test_an_iterate_whose_times_do_not_increase_is_not_collision_free() -> None:
    # between two reparametrisations the optimised times may cross; the exact check must not be asked
    # (Trajectory rejects it with a ValueError, which once ended a dynamic run) and it is no plan
    from types import SimpleNamespace

    from formulations.adam import _check
    from formulations.problem import Weights

    poses = _straight_start()
    poses[10, 3] = poses[9, 3] - 0.1
    asked: list = []
    problem = Problem(
        (5.0, 10.0, 0.0), (65.0, 10.0, 0.0), EGO.desired_speed, EGO.max_curvature, (0, 0, 70, 20), N
    )
    checks: list = []
    best = _check(SimpleNamespace(poses=lambda: poses), lambda p: asked.append(p) or True, problem, Weights(),
                  75, checks, None)
    assert best is None and not asked
    assert [(c["iter"], c["collision_free"]) for c in checks] == [(75, False)]
