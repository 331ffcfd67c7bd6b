"""The cost terms are composed once: the NLP objective, its Gauss-Newton residual, trajectory_cost and
the Adam baseline's loss all sum the same list (formulations.objective.TERMS)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from formulations import objective, terms
from formulations.adam import TERM_NAMES, AdamConfig, _State, loss_terms
from formulations.nlp import NlpConfig, build_nlp
from formulations.ops import NUMPY
from formulations.problem import Problem, Weights, trajectory_cost

N = 15
PROBLEM = Problem(
    start=(0.0, 0.0, 0.0),
    goal=(30.0, 4.0, 0.4),
    desired_speed=10.0,
    max_curvature=0.2,
    bounds=(-10.0, -10.0, 40.0, 10.0),
    n_poses=N,
)
W = Weights(dist=3.0, time=7.0, vel=11.0, constr=13.0)  # distinct weights: a mixed-up term shows


def _poses(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, N)
    p = np.c_[
        30 * s + rng.normal(0, 0.4, N),
        4 * s + rng.normal(0, 0.4, N),
        0.4 * s + rng.normal(0, 0.1, N),
        np.cumsum(np.r_[0.0, rng.uniform(0.2, 0.5, N - 1)]),
    ]
    p[0, :3], p[-1, :3] = PROBLEM.start, PROBLEM.goal
    return p


def _numpy_terms(p: np.ndarray) -> dict[str, float]:
    x, y, th, t = p.T
    nh = terms.nonholonomic_residual(NUMPY, x, y, th)
    vel = terms.velocity_residual(NUMPY, x, y, th, t, PROBLEM.desired_speed)
    return {
        "dist": W.dist * terms.smoothness(NUMPY, x, y, th, W.angle_weight),
        "time": W.time * terms.time_regularisation(NUMPY, t),
        "vel": W.vel * terms.velocity_loss(NUMPY, vel),
        "constr": W.constr * W.constr_quadratic * np.sum(nh**2),
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_every_consumer_sums_the_same_terms(seed):
    p = _poses(seed)
    by_hand = _numpy_terms(p)
    # trajectory_cost: dist + time + vel + constr
    assert trajectory_cost(p, PROBLEM, W) == pytest.approx(sum(by_hand.values()), rel=1e-12)
    # the NLP's objective (max_speed: vel is an objective term; the non-holonomic one a constraint)
    nlp = build_nlp(PROBLEM, W, None, NlpConfig(collision="none"))
    z = nlp.pack(p)
    expected = by_hand["dist"] + by_hand["time"] + by_hand["vel"]
    assert float(nlp.f(z)) == pytest.approx(expected, rel=1e-12)
    assert 0.5 * float(ca.sumsqr(nlp.residual(z))) == pytest.approx(expected, rel=1e-12)
    # equality mode: vel leaves the objective (it is a constraint there)
    eq = build_nlp(PROBLEM, W, None, NlpConfig(collision="none", velocity="equality"))
    assert float(eq.f(eq.pack(p))) == pytest.approx(by_hand["dist"] + by_hand["time"], rel=1e-12)
    # the Adam baseline at zero multipliers: the same four, plus its collision and penalty terms
    pt = torch.as_tensor(p)
    state = _State(
        start=pt[0, :3],
        goal=pt[-1, :3],
        interior=pt[1:-1, :3].clone(),
        times=pt[1:, 3].clone(),
        lam_nh=np.zeros(N - 1),
        lam_vel=np.zeros(N - 1),
    )
    field = torch.nn.Linear(4, 1, dtype=torch.float64)
    parts, _, _ = loss_terms(
        state,
        lambda q: field(q)[:, 0],
        torch.full((N - 1,), 0.5, dtype=torch.float64),
        PROBLEM,
        W,
        AdamConfig(),
    )
    assert set(parts) == set(TERM_NAMES) == {"col"} | {t.name for t in objective.BASELINE_TERMS}
    adam_same = sum(getattr(W, k) * float(parts[k]) for k in ("dist", "time", "vel", "constr"))
    assert adam_same == pytest.approx(sum(by_hand.values()), rel=1e-12)


def test_multiplier_terms_are_the_paper_s():
    p = _poses(2)
    x, y, th, t = p.T
    tr, ctx = objective.Traj(x, y, th, t), objective.context(PROBLEM, W)
    lam = {"vel": np.linspace(-1, 1, N - 1), "constr": np.linspace(2, 0, N - 1)}
    out = objective.lagrangian(NUMPY, tr, ctx, objective.BASELINE_TERMS, lam)
    nh = terms.nonholonomic_residual(NUMPY, x, y, th)
    vel = terms.velocity_residual(NUMPY, x, y, th, t, PROBLEM.desired_speed)
    assert out["vel"] == pytest.approx(terms.velocity_loss(NUMPY, vel, lam["vel"]), rel=1e-12)
    assert out["constr"] == pytest.approx(
        terms.constraint_loss(NUMPY, nh, lam["constr"], W.constr_quadratic), rel=1e-12
    )


def test_roles_decide_the_consumers():
    names = lambda ts: [t.name for t in ts]  # noqa: E731
    assert names(objective.COST_TERMS) == ["dist", "time", "vel", "constr"]
    assert names(objective.objective_terms(velocity_is_constraint=False)) == ["dist", "time", "vel"]
    assert names(objective.objective_terms(velocity_is_constraint=True)) == ["dist", "time"]
    assert all(hasattr(Weights(), t.name) for t in objective.TERMS)
