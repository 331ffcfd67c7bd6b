"""CPU time of a field export's value, Jacobian and Hessian (used by the field scripts).

Times ``F(P)``, the Jacobian ``dF/dP`` (``k x dk``) and the Hessian of ``lambda^T F`` (as in a
Lagrangian) over ``k`` columns, rotating three input sets so that the fast form's one-batch cache
never hits; ``hessian_after_jacobian`` times the Hessian right after the Jacobian
at the same inputs (the order IPOPT asks at an accepted iterate, where the cache does hit).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from field.export import DEFAULT_CHUNK, to_casadi


def _cpu_ms(fn, arg) -> float:
    cpu = time.process_time()
    fn(arg)
    return 1e3 * (time.process_time() - cpu)


def time_export(
    model,
    k: int,
    form: str = "fast",
    repeats: int = 20,
    seed: int = 0,
    smooth_relu: float | bool | None = None,
    n_var: int | None = None,
    chunk: int | None = DEFAULT_CHUNK,
) -> dict[str, float]:
    """Median CPU ms per call: ``value``, ``jacobian``, ``hessian``, ``hessian_after_jacobian``.

    Inputs are drawn uniformly over ``model.input_box()`` (a FieldNetwork); ``smooth_relu`` and
    ``n_var`` and ``chunk`` as in :func:`field.export.to_casadi`.
    """
    fun = to_casadi(model, k, form, smooth_relu, n_var, chunk)
    lo, hi = model.input_box()
    d = lo.size
    pmat = ca.MX.sym("P", d, k)
    lam = ca.DM(np.linspace(0.5, 1.5, k)).T
    out = fun(pmat)
    value = ca.Function("value", [pmat], [out])
    jac = ca.Function("jacobian", [pmat], [ca.jacobian(out, pmat)])
    hess = ca.Function("hessian", [pmat], [ca.hessian(ca.dot(lam, out), pmat)[0]])
    rng = np.random.default_rng(seed)
    inputs = [(lo[:, None] + (hi - lo)[:, None] * rng.random((d, k))) for _ in range(3)]
    res: dict[str, list[float]] = {"value": [], "jacobian": [], "hessian": [], "hessian_after_jacobian": []}
    for fn in (value, jac, hess):
        fn(inputs[0])  # warm-up
    for i in range(repeats):
        # every timed call but the last sees other inputs than the call before it
        a, b, c = inputs[i % 3], inputs[(i + 1) % 3], inputs[(i + 2) % 3]
        res["value"].append(_cpu_ms(value, a))
        res["jacobian"].append(_cpu_ms(jac, b))
        res["hessian"].append(_cpu_ms(hess, c))
        jac(a)
        res["hessian_after_jacobian"].append(_cpu_ms(hess, a))
    return {key: float(np.median(v)) for key, v in res.items()}
