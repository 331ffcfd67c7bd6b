"""Time the CasADi exports of the collision field: value, Jacobian and Hessian of
``sum_i softplus(F(p_i))`` over k poses, single-threaded; median and minimum over repeats (ms).

    python scripts/bench_field_export.py [--k 100] [--repeats 30] [--activations relu,softplus]

Calls alternate between two pose sets so that the fast form's one-batch cache never hits, except
in the last column, which times the Hessian right after the gradient at the same poses (the order
in which IPOPT asks for them at an accepted iterate).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # must precede the numpy / torch imports

import argparse  # noqa: E402
import time  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import field  # noqa: E402
from field.activations import ACTIVATIONS  # noqa: E402


def _softplus(x):
    return ca.fmax(x, 0) + ca.log1p(ca.exp(-ca.fabs(x)))


def _stats_ms(times: list[float]) -> tuple[float, float]:
    """(median, min) in ms: the median under whatever else runs on the machine, the minimum as
    the estimate of an uncontended core."""
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def _time_ms(fn, inputs, repeats: int) -> tuple[float, float]:
    fn(inputs[0])
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        fn(inputs[i % len(inputs)])
        times.append(time.perf_counter() - start)
    return _stats_ms(times)


def _after_gradient_ms(grad, hess, inputs, repeats: int) -> tuple[float, float]:
    times = []
    for i in range(repeats):
        p = inputs[i % len(inputs)]
        grad(p)
        start = time.perf_counter()
        hess(p)
        times.append(time.perf_counter() - start)
    return _stats_ms(times)


def bench(model, k: int, form: str, repeats: int, seed: int = 0) -> dict[str, tuple[float, float]]:
    """(median, min) ms of value, gradient, Hessian and Hessian-after-gradient for one export."""
    fun = field.to_casadi(model, k, form)
    pmat = ca.MX.sym("P", 4, k)
    total = ca.sum2(_softplus(fun(pmat)))
    value = ca.Function("value", [pmat], [total])
    grad = ca.Function("gradient", [pmat], [ca.gradient(total, pmat)])
    hess = ca.Function("hessian", [pmat], [ca.hessian(total, pmat)[0]])
    rng = np.random.default_rng(seed)
    lo = np.array([[0.0], [0.0], [-np.pi], [0.0]])
    hi = np.array([[100.0], [100.0], [np.pi], [20.0]])
    inputs = [lo + (hi - lo) * rng.random((4, k)) for _ in range(2)]
    return {
        "value": _time_ms(value, inputs, repeats),
        "jacobian": _time_ms(grad, inputs, repeats),
        "hessian": _time_ms(hess, inputs, repeats),
        "hessian_after_grad": _after_gradient_ms(grad, hess, inputs, repeats),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, default=100, help="poses per call")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--activations", default="relu,softplus", help=f"comma list of {sorted(ACTIVATIONS)}")
    parser.add_argument("--fourier", type=int, default=0, help="Fourier features of the field")
    parser.add_argument("--forms", default="plain,fast")
    args = parser.parse_args()
    field.set_torch_threads(1)
    print(
        f"k = {args.k} poses, 3 x 128, fourier = {args.fourier}, ms per call: median (min) of {args.repeats}"
    )
    print("| form | activation | value | Jacobian | Hessian | Hessian after gradient |")
    print("|---|---|---|---|---|---|")
    for act in args.activations.split(","):
        model = field.CollisionField(activation=act, fourier_features=args.fourier, t_range=(0.0, 20.0))
        for form in args.forms.split(","):
            r = bench(model, args.k, form, args.repeats)
            cells = " | ".join(f"{med:.2f} ({low:.2f})" for med, low in r.values())
            print(f"| {form} | {act} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
