"""Compiled kernels (field.compiled, field.grid_kernel): the same numbers as the SX / numpy paths,
cached on disk, and a clean fallback when compiling is off. Real compiles with the system C compiler."""

from __future__ import annotations

import warnings
from dataclasses import replace as dataclasses_replace

import casadi as ca
import numpy as np
import pytest

from field import compiled, grid_kernel
from field.encodings import GridMapEncoding, JetOps, jet_inputs
from field.kernels import freeze
from field.pair import load_pair_field

pytestmark = pytest.mark.skipif(not compiled.enabled(), reason="no C compiler")


def _pair_inputs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-8, 8, (n, 2)), rng.uniform(-4, 4, n), rng.uniform(1.0, 6.0, (n, 2)),
         rng.uniform(2.0, 6.0, n), rng.uniform(1.0, 3.0, n)]
    )


def test_batch_function_equals_casadi_and_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("DNFOMP_CACHE_DIR", str(tmp_path))
    x = ca.SX.sym("x", 3)
    fn = ca.Function("probe_fn", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.exp(x[2]) - x[0] ** 3),
                                       ca.densify(ca.jacobian(ca.sin(x[0]) * x[1], x))])
    ev = compiled.batch_function(fn)
    assert ev is not None
    assert len(list((tmp_path / "compiled").glob("probe_fn-*.so"))) == 1  # written to the cache
    xs = np.random.default_rng(3).normal(size=(37, 3))
    out0, out1 = ev(xs)
    # the mapped outputs side by side (r x 37 c); each sample's block in column-major order
    want = [
        np.asarray(o.full()).reshape(o.size1(), 37, -1).transpose(1, 2, 0).reshape(37, -1)
        for o in fn.map(37)(ca.DM(xs.T))
    ]
    np.testing.assert_allclose(out0, want[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(out1, want[1], rtol=0, atol=1e-14)
    again = compiled.batch_function(fn)  # loaded from the file this time
    np.testing.assert_array_equal(again(xs)[0], out0)
    with pytest.raises(ValueError, match="shape"):
        ev(xs[:, :2])


def test_pair_encoding_compiled_equals_jets():
    enc = freeze(load_pair_field(None), None, 3).encoding
    assert enc._compiled() is not None
    x = _pair_inputs(150)
    z, tz, pieces = enc.encode(x, True)
    jet = enc.formula(JetOps(), jet_inputs(x, enc.n_var), enc.params)
    g, h = jet.full(enc.n_var)
    np.testing.assert_allclose(z, jet.v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tz, np.swapaxes(g, 1, 2), rtol=0, atol=1e-12)
    dz = np.random.default_rng(1).normal(size=z.shape)
    want = np.einsum("kn,knab->kab", dz, h)
    np.testing.assert_allclose(enc.curvature(dz, pieces), want, rtol=0, atol=1e-11)
    value, _, _ = enc.encode(x, False)
    np.testing.assert_allclose(value, jet.v, rtol=0, atol=1e-12)


def test_grid_kernel_equals_numpy_inside_and_clamped(monkeypatch):
    enc = GridMapEncoding(bounds=(0.0, 0.0, 30.0, 20.0), spacing=1.0, channels=8, seed=4).freeze()
    rng = np.random.default_rng(2)
    # a third of the samples outside the bounds: clamped values, zero spatial derivatives
    x = np.column_stack([rng.uniform(-5, 35, 300), rng.uniform(-5, 25, 300), rng.uniform(-4, 4, 300)])
    assert grid_kernel.available()
    fast = enc.encode(x, True), enc.encode(x, False)[0]
    monkeypatch.setenv(compiled.COMPILE_ENV, "0")  # the numpy path
    assert not grid_kernel.available()
    slow = enc.encode(x, True), enc.encode(x, False)[0]
    (zf, tf, pf), vf = fast
    (zs, ts, ps), vs = slow
    np.testing.assert_allclose(zf, zs, rtol=0, atol=1e-14)
    np.testing.assert_allclose(tf, ts, rtol=0, atol=1e-13)
    for a, b in zip(pf, ps, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vf, vs, rtol=0, atol=1e-14)
    outside = (x[:, 0] < 0) | (x[:, 0] > 30)
    assert outside.any() and np.all(tf[outside, 0, :8] == 0)


def test_compile_off_falls_back_with_one_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("DNFOMP_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(compiled.COMPILE_ENV, "0")
    monkeypatch.setattr(compiled, "_WARNED", set())
    x = ca.SX.sym("x", 2)
    fn = ca.Function("probe_off", [x], [x * 2])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert compiled.batch_function(fn) is None
        assert compiled.batch_function(fn) is None
    assert sum(issubclass(w.category, compiled.CompileWarning) for w in seen) == 1
    assert not (tmp_path / "compiled").exists()


def test_compiled_analytic_derivatives_equal_the_sx_ones(road):
    """The NLP's analytic Lagrangian Hessian compiled to C gives the SX function's numbers; the second
    request in the process reuses it (no compile); small Hessians stay SX by default."""
    from dnfomp_nlp import factored
    from dnfomp_nlp.planners_nlp import IpoptPlanConfig

    cfg = IpoptPlanConfig()
    problem = dataclasses_replace(road, n_poses=12)
    on = dataclasses_replace(cfg.factored, compile_derivatives=True, compile_min_instructions=0)
    off = dataclasses_replace(on, compile_derivatives=False)
    sx, s0 = factored.analytic_part(problem, cfg.weights, cfg.nlp, off)
    fast, s1 = factored.analytic_part(problem, cfg.weights, cfg.nlp, on)
    default_size = dataclasses_replace(cfg.factored, compile_derivatives=True)
    small, _ = factored.analytic_part(problem, cfg.weights, cfg.nlp, default_size)  # below the default size
    assert small.hess_lag.class_name() == "SXFunction"
    assert s0 == 0.0 and fast.hess_lag.class_name() == "External" and sx.hess_lag.class_name() == "SXFunction"
    rng = np.random.default_rng(5)
    p = rng.normal(size=sx.functions.size1_in(1))
    ng = sx.jac_g.size1_out(0)
    for _ in range(3):
        z, lam = rng.normal(size=sx.nz), rng.normal(size=ng)
        want, got = sx.hess_lag(z, p, 0.7, lam), fast.hess_lag(z, p, 0.7, lam)
        assert want.sparsity() == got.sparsity()
        np.testing.assert_allclose(np.array(got.nonzeros()), np.array(want.nonzeros()), rtol=1e-12, atol=1e-9)
    other_beta = dataclasses_replace(cfg.weights, softplus_beta=1.0)  # unused by the analytic part
    again, s2 = factored.analytic_part(problem, other_beta, cfg.nlp, on)
    assert s2 == 0.0 and again.hess_lag is fast.hess_lag


def test_plan_with_compiled_derivatives_is_the_same_plan():
    """A factored plan with the compiled derivatives takes the same IPOPT iterations to the same poses
    as with the SX ones (real IPOPT, real fields)."""
    from small_fields import SMALL_MAP_FIELD

    from dnfomp_nlp.planning import plan

    options = [
        {**SMALL_MAP_FIELD, "factored.compile_derivatives": c, "factored.compile_min_instructions": 0}
        for c in (False, True)
    ]
    plans = [plan("crossing", "ipopt", seed=0, n_poses=30, **o) for o in options]
    assert plans[0].status == plans[1].status == "solved"
    assert plans[0].iterations == plans[1].iterations
    compile_s = plans[1].timings.get("compile_one_off", 0.0)  # 0 when this structure was compiled before
    assert compile_s == 0.0 or plans[1].timings["build"] < compile_s  # a first compile is not build time
    np.testing.assert_allclose(plans[1].trajectory.poses, plans[0].trajectory.poses, rtol=0, atol=1e-7)


def test_one_offs_are_summed_by_kind_and_kept_out_of_the_build_time():
    from dnfomp_nlp.planning import one_off_seconds

    assert one_off_seconds({"build": 0.2, "map_field_one_off": 40.0, "compile_one_off": 9.5}) == 49.5
    assert one_off_seconds({"build": 0.2, "solve": 0.1}) == 0.0
