"""Export of a frozen collision field to CasADi, and the parity check against torch.

Two forms map a ``4 x k`` matrix of poses (rows x, y, theta, t) to a ``1 x k`` row of logits:

- ``"plain"``: every layer mirrored as CasADi MX operations on constant float64 weights. CasADi's
  own AD gives exact derivatives of every order; it is the parity reference, and slow (tens of ms
  for the Hessian of 100 poses).
- ``"fast"``: a chain of ``casadi.Callback`` objects whose numerics are the hand-batched float64
  passes of :mod:`field.kernels`. The value callback's Jacobian is a callback returning the
  ``k x 4k`` block-row Jacobian (one 1 x 4 block per pose), whose Jacobian in turn is a callback
  returning each pose's 4 x 4 Hessian block in the sparse layout CasADi asks for. The sparsity
  of both is declared, so an NLP's Lagrangian Hessian stays block-diagonal in the field part.
  Third derivatives are not provided (IPOPT needs two). The callbacks share a one-batch cache
  (:class:`field.kernels.CachedEvaluator`), so the Hessian at the poses of the last gradient
  costs only the second-order pass. Being Python callbacks, the fast form works in MX graphs
  only (not SX, not ``expand``, code generation or serialisation); use the plain form there.

CasADi keeps only a raw pointer to a Python callback, so a callback collected by Python while an
NLP still uses it would crash the process. The fast form is therefore returned as the value
callback itself (which holds its derivative callbacks) and is additionally pinned for the life of
the process: the cost is one copy of the weights (about 0.3 MB for 3 x 128) per export.
"""

from __future__ import annotations

import copy
import ctypes
from collections.abc import Callable

import casadi as ca
import numpy as np
import torch

from field.kernels import CachedEvaluator, FrozenField, freeze
from field.model import CollisionField

PARITY_TOL = 1e-6
FUNCTION_NAME = "collision_field"


class FieldParityError(ValueError):
    """The CasADi export disagrees with the torch field by more than the tolerance."""


# ---------------------------------------------------------------------------------------------
# plain form


def _plain_expression(ff: FrozenField, pmat: ca.MX) -> ca.MX:
    """MX ``1 x k`` logits of the ``4 x k`` pose matrix, layer by layer from constant weights."""
    k = pmat.size2()
    u = (pmat[0, :] - ff.centre[0]) * ff.scale[0]
    v = (pmat[1, :] - ff.centre[1]) * ff.scale[1]
    rows = [u, v]
    q = [u, v]
    if ff.dynamic:
        tau = (pmat[3, :] - ff.centre[2]) * ff.scale[2]
        rows.append(tau)
        q.append(tau)
    harm = [float(h) for h in ff.harmonics]
    rows += [ca.cos(h * pmat[2, :]) for h in harm]
    rows += [ca.sin(h * pmat[2, :]) for h in harm]
    if ff.fourier is not None:
        s = ca.mtimes(ca.DM(ff.fourier), ca.vertcat(*q[: ff.fourier.shape[1]]))
        rows += [ca.sin(s), ca.cos(s)]
    h = ca.vertcat(*rows)
    for w, b in zip(ff.weights, ff.biases, strict=True):
        a = ca.mtimes(ca.DM(w), h) + ca.repmat(ca.DM(b), 1, k)
        h = ff.act.casadi_fn(a)
    return ca.mtimes(ca.DM(ff.w_out).T, h) + ff.b_out


def _plain_function(ff: FrozenField, k: int) -> ca.Function:
    pmat = ca.MX.sym("P", 4, k)
    return ca.Function(FUNCTION_NAME, [pmat], [_plain_expression(ff, pmat)], ["P"], ["logits"])


# ---------------------------------------------------------------------------------------------
# fast form


def _jac_sparsity(k: int) -> ca.Sparsity:
    """``k x 4k``: row i (pose i's logit) depends on columns 4i..4i+3 (pose i's x, y, theta, t)."""
    rows = np.repeat(np.arange(k), 4)
    return ca.Sparsity.triplet(k, 4 * k, rows.tolist(), np.arange(4 * k).tolist())


def _hess_sparsity(k: int) -> ca.Sparsity:
    """``(k * 4k) x 4k``: d vec(J) / d vec(P); entry J[i, 4i+a] depends on P[b, i] (b = 0..3)."""
    i, a, b = np.meshgrid(np.arange(k), np.arange(4), np.arange(4), indexing="ij")
    rows = (i + (4 * i + a) * k).ravel()
    cols = (4 * i + b).ravel()
    return ca.Sparsity.triplet(k * 4 * k, 4 * k, rows.tolist(), cols.tolist())


def _poses_from(buf) -> np.ndarray:
    """The (4, k) pose input's column-major nonzero buffer as a (k, 4) float64 array."""
    return np.frombuffer(buf, dtype=np.float64).reshape(-1, 4)


def _write(buf, values: np.ndarray) -> None:
    """Copy ``values`` (in nonzero order) into an output buffer; CasADi passes None if unused."""
    if buf is not None:
        np.frombuffer(buf, dtype=np.float64)[:] = values.reshape(-1)


class _Base(ca.Callback):
    """Common plumbing: fixed k, inputs are the pose matrix then nominal outputs of the parent."""

    def __init__(self, name: str, ev: CachedEvaluator, k: int, in_sp, out_sp, opts: dict | None = None):
        ca.Callback.__init__(self)
        self.ev, self.k = ev, k
        self._in_sp, self._out_sp = in_sp, out_sp
        self._children = []  # derivative callbacks must outlive this one
        self.construct(name, dict(opts or {}))

    def get_n_in(self):
        return len(self._in_sp)

    def get_n_out(self):
        return len(self._out_sp)

    def get_sparsity_in(self, i):
        return self._in_sp[i]

    def get_sparsity_out(self, i):
        return self._out_sp[i]

    # eval_buffer hands over CasADi's raw nonzero buffers: building DM objects instead cost about
    # 0.8 ms per Hessian of 100 poses, as much as the numerics
    def has_eval_buffer(self):
        return True


class _FieldHess(_Base):
    """(P, logits, J) -> (dJ/dP in CasADi's (k*4k) x 4k layout, dJ/dlogits = 0)."""

    def __init__(self, name, ev, k, opts=None):
        dense = ca.Sparsity.dense
        in_sp = [dense(4, k), dense(1, k), _jac_sparsity(k)]
        out_sp = [_hess_sparsity(k), ca.Sparsity(k * 4 * k, k)]
        super().__init__(name, ev, k, in_sp, out_sp, opts)

    def eval_buffer(self, arg, res):
        hess = self.ev.hess(_poses_from(arg[0]))
        # nonzeros go column by column (column 4i+b, rows ordered by a): hess[i, a, b] at (i, b, a)
        _write(res[0], hess.transpose(0, 2, 1))
        return 0


class _FieldJac(_Base):
    """(P, logits) -> J, the k x 4k block-row Jacobian of the logits."""

    def __init__(self, name, ev, k, opts=None):
        dense = ca.Sparsity.dense
        super().__init__(name, ev, k, [dense(4, k), dense(1, k)], [_jac_sparsity(k)], opts)

    def eval_buffer(self, arg, res):
        # nonzero of column 4i+a is grad[i, a]: row-major flattening of (k, 4)
        _write(res[0], self.ev.grad(_poses_from(arg[0])))
        return 0

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _FieldHess(name, self.ev, self.k, opts)
        self._children.append(child)
        return child

    def has_jac_sparsity(self, oind, iind):
        return True

    def get_jac_sparsity(self, oind, iind, symmetric):
        return _hess_sparsity(self.k) if iind == 0 else ca.Sparsity(self.k * 4 * self.k, self.k)


class _FieldValue(_Base):
    """P (4 x k) -> logits (1 x k), float64 from frozen weights."""

    def __init__(self, name, ev, k, opts=None):
        dense = ca.Sparsity.dense
        super().__init__(name, ev, k, [dense(4, k)], [dense(1, k)], opts)

    def get_name_in(self, i):
        return "P"

    def get_name_out(self, i):
        return "logits"

    def eval_buffer(self, arg, res):
        _write(res[0], self.ev.value(_poses_from(arg[0])))
        return 0

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _FieldJac(name, self.ev, self.k, opts)
        self._children.append(child)
        return child

    def has_jac_sparsity(self, oind, iind):
        return True

    def get_jac_sparsity(self, oind, iind, symmetric):
        return _jac_sparsity(self.k)


def _pin(obj) -> None:
    """Keep ``obj`` alive for the life of the process (CasADi holds only a raw pointer to it)."""
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


def _fast_function(ff: FrozenField, k: int) -> ca.Function:
    cb = _FieldValue(FUNCTION_NAME, CachedEvaluator(ff), k)
    _pin(cb)
    return cb


FORMS: dict[str, Callable[[FrozenField, int], ca.Function]] = {
    "plain": _plain_function,
    "fast": _fast_function,
}


def to_casadi(model: CollisionField, k: int, form: str = "fast") -> ca.Function:
    """CasADi function ``P (4 x k) -> logits (1 x k)`` from a snapshot of the model's weights.

    Args:
        model: the trained field; later training does not change the returned function.
        k: number of poses (columns) per call; fixed because the sparsity patterns depend on it.
        form: "fast" (batched float64 callbacks, exact Jacobian and Hessian) or "plain" (MX graph).
    """
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {sorted(FORMS)}")
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer number of poses, got {k!r}")
    return FORMS[form](freeze(model), int(k))


def refresh_casadi(fun: ca.Function, model: CollisionField) -> None:
    """Load the model's current weights into a fast-form export, in place.

    Every CasADi graph and solver instance that holds ``fun`` (and its derivative callbacks, which
    share the same evaluator) then evaluates the new weights, so an outer loop that refines the field
    between solves keeps its NLP and its IPOPT instance (building one costs about 0.2 s, a warm
    solve a few tens of ms). The architecture must be the one ``fun`` was exported from.
    """
    if not isinstance(fun, _FieldValue):
        raise ValueError("only a fast-form export (to_casadi(..., form='fast')) can be refreshed in place")
    ff = freeze(model)
    old = fun.ev.ff
    same = (
        len(ff.weights) == len(old.weights)
        and all(a.shape == b.shape for a, b in zip(ff.weights, old.weights, strict=True))
        and (ff.fourier is None) == (old.fourier is None)
        and (ff.fourier is None or ff.fourier.shape == old.fourier.shape)
        and ff.act.name == old.act.name
        and ff.dynamic == old.dynamic
    )
    if not same:
        raise ValueError("refresh_casadi needs a model with the architecture the export was made from")
    fun.ev.set_field(ff)


# ---------------------------------------------------------------------------------------------
# parity check


def _random_poses(model: CollisionField, n: int, seed: int) -> np.ndarray:
    """``(n, 4)`` poses uniform over the model's bounds, theta in [-2 pi, 2 pi], t over t_range."""
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = model.config["bounds"]
    t0, t1 = model.config["t_range"]
    lo = np.array([xmin, ymin, -2 * np.pi, t0])
    hi = np.array([xmax, ymax, 2 * np.pi, t1])
    return lo + (hi - lo) * rng.random((n, 4))


def _torch_reference(model: CollisionField, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values (n,) and gradients (n, 4) of a float64 copy of the torch model (autograd)."""
    ref = copy.deepcopy(model).to(torch.float64).eval()
    p = torch.tensor(poses, dtype=torch.float64, requires_grad=True)
    out = ref(p)
    (grad,) = torch.autograd.grad(out.sum(), p)  # poses are independent: the sum's gradient is per pose
    return out.detach().numpy(), grad.numpy()


def _casadi_derivatives(fun: ca.Function, k: int, with_hess: bool) -> ca.Function:
    """P -> (values 1 x k, Jacobian k x 4k[, Hessian of the summed logits 4k x 4k])."""
    pmat = ca.MX.sym("P", 4, k)
    out = fun(pmat)
    outs = [out, ca.jacobian(out, pmat)]
    if with_hess:
        outs.append(ca.hessian(ca.sum2(out), pmat)[0])
    return ca.Function("parity", [pmat], outs)


def check_field_parity(
    model: CollisionField,
    n: int = 1000,
    k: int = 100,
    seed: int = 0,
    tol: float = PARITY_TOL,
    functions: dict[str, ca.Function] | None = None,
) -> dict[str, float]:
    """Compare torch (float64 copy, autograd) with the CasADi exports on random poses.

    Checks values and gradients of every form against torch and the fast form's Hessian blocks
    against the plain form's (CasADi AD). ``n`` poses are drawn uniformly within the model's bounds
    and t_range (theta over two turns), in ``ceil(n / k)`` calls of ``k`` poses.

    Args:
        functions: exports to check instead of fresh ``to_casadi(model, k, form)`` ones, by form name
            (lets a caller check a function it already holds).

    Returns:
        ``{"<form>_value": max |diff|, "<form>_grad": ..., "fast_hess_vs_plain": ..., "max": ...}``.

    Raises:
        FieldParityError (a ValueError) if any difference exceeds ``tol``.
    """
    if n < 1 or k < 1:
        raise ValueError(f"n and k must be positive, got n={n}, k={k}")
    funs = {form: to_casadi(model, k, form) for form in FORMS}
    funs.update(functions or {})
    unknown = set(funs) - set(FORMS)
    if unknown:
        raise ValueError(f"unknown forms {sorted(unknown)}; choose among {sorted(FORMS)}")
    n_calls = -(-n // k)
    poses = _random_poses(model, n_calls * k, seed)
    ref_val, ref_grad = _torch_reference(model, poses)
    report: dict[str, float] = {}
    hessians: dict[str, list[np.ndarray]] = {}
    for form, fun in funs.items():
        deriv = _casadi_derivatives(fun, k, with_hess="fast" in funs and "plain" in funs)
        dv = dg = 0.0
        hessians[form] = []
        for c in range(n_calls):
            chunk = slice(c * k, (c + 1) * k)
            res = deriv(poses[chunk].T)
            val = np.asarray(res[0]).ravel()
            jac = np.asarray(ca.densify(res[1]))
            grad = np.stack([jac[i, 4 * i : 4 * i + 4] for i in range(k)])
            dv = max(dv, float(np.max(np.abs(val - ref_val[chunk]))))
            dg = max(dg, float(np.max(np.abs(grad - ref_grad[chunk]))))
            if len(res) > 2:
                hessians[form].append(np.asarray(ca.densify(res[2])))
        report[f"{form}_value"] = dv
        report[f"{form}_grad"] = dg
    if hessians.get("fast") and hessians.get("plain"):
        report["fast_hess_vs_plain"] = max(
            float(np.max(np.abs(a - b))) for a, b in zip(hessians["fast"], hessians["plain"], strict=True)
        )
    report["max"] = max(report.values())
    bad = {key: v for key, v in report.items() if key != "max" and not v <= tol}
    if bad:
        raise FieldParityError(
            f"CasADi export differs from the torch field by more than {tol:g}: "
            + ", ".join(f"{key}={v:.3g}" for key, v in bad.items())
        )
    return report
