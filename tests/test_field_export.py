"""CasADi export: shapes, parity for every activation and form, Hessian structure, use in IPOPT."""

import copy
import gc

import casadi as ca
import numpy as np
import pytest
import torch

import field
from field import synthetic as syn
from field.activations import ACTIVATIONS
from field.kernels import evaluate, freeze

torch.set_num_threads(1)

K = 30


def _model(activation="softplus", fourier=8, seed=1):
    return field.CollisionField(
        activation=activation, fourier_features=fourier, bounds=syn.BOUNDS, t_range=syn.T_RANGE, seed=seed
    )


def _pose_matrix(k, seed=0):
    rng = np.random.default_rng(seed)
    return np.vstack(
        [rng.uniform(0, 100, k), rng.uniform(0, 100, k), rng.uniform(-np.pi, np.pi, k), rng.uniform(0, 20, k)]
    )


@pytest.mark.parametrize("form", ["plain", "fast"])
def test_shapes_and_name(form):
    fun = field.to_casadi(_model(), K, form)
    assert fun.name() == "collision_field"
    assert fun.size_in(0) == (4, K) and fun.size_out(0) == (1, K)
    out = fun(_pose_matrix(K))
    assert out.shape == (1, K)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="form"):
        field.to_casadi(_model(), K, "jit")
    with pytest.raises(ValueError, match="k"):
        field.to_casadi(_model(), 0)


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("fourier", [0, 8])
def test_parity_every_activation(activation, fourier):
    report = field.check_field_parity(_model(activation, fourier), n=120, k=40)
    for key in ("plain_value", "plain_grad", "fast_value", "fast_grad", "fast_hess_vs_plain"):
        assert report[key] <= 1e-9, key


@pytest.mark.parametrize("form", ["plain", "fast"])
def test_parity_detects_a_wrong_export(form):
    model = _model("tanh")
    bad = copy.deepcopy(model)
    with torch.no_grad():
        bad.layers[1].weight[3, 7] += 0.05
    wrong = field.to_casadi(bad, 40, form)
    with pytest.raises(field.FieldParityError, match=form):
        field.check_field_parity(model, n=80, k=40, functions={form: wrong})
    assert issubclass(field.FieldParityError, ValueError)


def test_kernel_hessian_matches_torch_autograd():
    model = _model("silu")
    ref = copy.deepcopy(model).to(torch.float64)
    p = _pose_matrix(10).T
    _, _, hess = evaluate(freeze(model), p, order=2)
    for i in range(10):
        h = torch.autograd.functional.hessian(lambda q: ref(q[None])[0], torch.from_numpy(p[i]))
        np.testing.assert_allclose(hess[i], h.numpy(), atol=1e-10)


@pytest.mark.parametrize("activation", ["relu", "softplus"])
def test_fast_hessian_is_block_diagonal_and_matches_finite_differences(activation):
    fun = field.to_casadi(_model(activation), K, "fast")
    pmat = ca.MX.sym("P", 4, K)
    lam = np.linspace(0.5, 2.0, K)
    total = ca.dot(ca.DM(lam).T, fun(pmat))  # lambda^T F, as in a Lagrangian
    hess_fun = ca.Function("h", [pmat], [ca.hessian(total, pmat)[0]])
    grad_fun = ca.Function("g", [pmat], [ca.gradient(total, pmat)])
    p0 = _pose_matrix(K, seed=2)
    hess = hess_fun(p0)
    sp = hess.sparsity()
    rows, cols = sp.get_triplet()
    assert all(r // 4 == c // 4 for r, c in zip(rows, cols, strict=True)), "Hessian leaves the 4x4 blocks"
    assert sp.nnz() <= 16 * K
    dense = np.asarray(ca.densify(hess))
    np.testing.assert_allclose(dense, dense.T, atol=1e-12)
    step = 1e-6
    x0 = np.asarray(ca.vec(ca.DM(p0))).ravel()
    fd = np.zeros((4 * K, 4 * K))
    for j in range(4 * K):
        e = np.zeros(4 * K)
        e[j] = step
        gp = np.asarray(grad_fun(np.reshape(x0 + e, (4, K), order="F"))).ravel(order="F")
        gm = np.asarray(grad_fun(np.reshape(x0 - e, (4, K), order="F"))).ravel(order="F")
        fd[:, j] = (gp - gm) / (2 * step)
    scale = max(1.0, np.abs(dense).max())
    # relu: poses next to a kink make central differences jump; they are rare, so compare almost all
    err = np.abs(fd - dense) / scale
    assert np.quantile(err, 0.999) < 1e-6 and (activation == "relu" or err.max() < 1e-6)


def _small_nlp(fun, p_ref):
    pmat = ca.MX.sym("P", 4, p_ref.shape[1])
    objective = 0.01 * ca.sumsqr(pmat - p_ref) + ca.sum2(ca.log1p(ca.exp(fun(pmat))))
    return ca.nlpsol(
        "s", "ipopt", {"x": ca.vec(pmat), "f": objective}, {"ipopt.print_level": 0, "print_time": 0}
    )


def test_fast_form_solves_like_plain_in_ipopt_and_survives_gc():
    model = _model("softplus")
    p_ref = _pose_matrix(20, seed=3)
    solutions = {}
    for form in ("plain", "fast"):
        # the solver owns the export it was built from (CasADi holds only raw pointers to callbacks)
        solver = field.keep_alive(_small_nlp(fun := field.to_casadi(model, 20, form), p_ref), fun)
        del fun
        gc.collect()
        res = solver(x0=ca.vec(ca.DM(p_ref)))
        assert solver.stats()["success"], form
        solutions[form] = np.asarray(res["x"]).ravel()
    np.testing.assert_allclose(solutions["fast"], solutions["plain"], atol=1e-7)


@pytest.mark.parametrize("chunk", [None, 8])
def test_an_export_is_collected_with_its_last_owner(chunk):
    import weakref

    from formulations.ipopt import IpoptConfig, solve
    from formulations.nlp import NlpConfig, build_nlp, n_field_points
    from formulations.problem import Problem, Weights

    problem = Problem(start=(1.0, 1.0, 0.0), goal=(9.0, 1.5, 0.0), desired_speed=5.0, max_curvature=0.5,
                      bounds=(0.0, 0.0, 10.0, 10.0), n_poses=8)
    k = n_field_points(problem, NlpConfig())
    fun = field.to_casadi(_model("softplus"), k, "fast", chunk=chunk)
    gone = weakref.ref(fun._field_chunks[0] if chunk and k > chunk else fun)
    nlp = build_nlp(problem, Weights(), fun, NlpConfig())
    del fun
    gc.collect()
    x = np.linspace(1.0, 9.0, 8)
    start = np.column_stack([x, np.linspace(1.0, 1.5, 8), np.zeros(8), (x - 1.0) / 4.0])
    assert solve(nlp, nlp.pack(start), IpoptConfig(max_iter=30)).iterations > 0  # the NLP owns it
    assert gone() is not None
    del nlp
    gc.collect()
    assert gone() is None  # no process-lifetime pin: nothing leaks per plan


def test_export_is_a_snapshot():
    model = _model()
    fun = field.to_casadi(model, K, "fast")
    p0 = _pose_matrix(K)
    before = np.asarray(fun(p0))
    with torch.no_grad():
        model.out.bias.add_(1.0)
    np.testing.assert_array_equal(np.asarray(fun(p0)), before)


def test_parity_static_field_and_zero_t_derivative():
    model = field.CollisionField(activation="softplus", dynamic=False, bounds=syn.BOUNDS, seed=2)
    field.check_field_parity(model, n=80, k=40)
    _, grad, hess = evaluate(freeze(model), _pose_matrix(20).T, order=2)
    assert np.all(grad[:, 3] == 0) and np.all(hess[:, 3, :] == 0) and np.all(hess[:, :, 3] == 0)


def test_smooth_relu_export_of_the_per_plan_field_and_its_refresh():
    model = _model("relu")
    report = field.check_field_parity(model, n=80, k=40, smooth_relu=5.0)
    assert report["max"] <= 1e-9
    assert field.check_field_parity(model, n=40, k=40, smooth_relu=True)["max"] <= 1e-9  # True: beta 5
    p0 = _pose_matrix(40)
    smooth = field.to_casadi(model, 40, "fast", smooth_relu=5.0)
    plain = field.to_casadi(model, 40, "plain", smooth_relu=5.0)
    np.testing.assert_allclose(np.asarray(smooth(p0)), np.asarray(plain(p0)), atol=1e-12)
    relu = np.asarray(field.to_casadi(model, 40, "fast")(p0))
    assert np.max(np.abs(np.asarray(smooth(p0)) - relu)) > 1e-4
    with torch.no_grad():
        model.out.bias.add_(1.0)
    field.refresh_casadi(smooth, model)  # new weights, same substitution
    field.check_field_parity(model, n=40, k=40, smooth_relu=5.0, functions={"fast": smooth})
    with pytest.raises(ValueError, match="ReLU"):
        field.to_casadi(_model("tanh"), 10, smooth_relu=5.0)
