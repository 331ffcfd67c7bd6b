"""Time the CasADi exports of the collision field: value, Jacobian and Hessian of
``sum_i softplus(F(p_i))`` over k poses, single-threaded: median and minimum wall time and mean
CPU time over repeats (ms).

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


def _stats_ms(walls: list[float], cpus: list[float]) -> tuple[float, float, float]:
    """(median wall, min wall, mean CPU) in ms. On a shared machine the wall median includes time
    spent waiting for the core; the minimum and this process's CPU time estimate a free core."""
    return 1e3 * float(np.median(walls)), 1e3 * float(np.min(walls)), 1e3 * float(np.mean(cpus))


def _timed(fn, arg, walls: list[float], cpus: list[float]) -> None:
    wall, cpu = time.perf_counter(), time.process_time()
    fn(arg)
    cpus.append(time.process_time() - cpu)
    walls.append(time.perf_counter() - wall)


def _time_ms(fn, inputs, repeats: int) -> tuple[float, float, float]:
    fn(inputs[0])
    walls, cpus = [], []
    for i in range(1, repeats + 1):  # start at 1: inputs[0] was just evaluated
        _timed(fn, inputs[i % len(inputs)], walls, cpus)
    return _stats_ms(walls, cpus)


def _after_gradient_ms(grad, hess, inputs, repeats: int) -> tuple[float, float, float]:
    walls, cpus = [], []
    for i in range(repeats):
        p = inputs[i % len(inputs)]
        grad(p)
        _timed(hess, p, walls, cpus)
    return _stats_ms(walls, cpus)


def bench(model, k: int, form: str, repeats: int, seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """(median wall, min wall, mean CPU) ms of value, gradient, Hessian, Hessian after gradient."""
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
        f"k = {args.k} poses, 3 x 128, fourier = {args.fourier}; "
        f"ms per call: median wall / min wall / mean CPU of {args.repeats}"
    )
    print("| form | activation | value | Jacobian | Hessian | Hessian after gradient |")
    print("|---|---|---|---|---|---|")
    for act in args.activations.split(","):
        model = field.CollisionField(activation=act, fourier_features=args.fourier, t_range=(0.0, 20.0))
        for form in args.forms.split(","):
            r = bench(model, args.k, form, args.repeats)
            cells = " | ".join(f"{med:.2f} / {low:.2f} / {cpu:.2f}" for med, low, cpu in r.values())
            print(f"| {form} | {act} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
