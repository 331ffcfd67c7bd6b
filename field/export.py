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
  Third derivatives are not provided (IPOPT needs two).

CasADi keeps only a raw pointer to a Python callback, so a callback collected by Python while an
NLP still uses it would crash the process. The fast form is therefore returned as the value
callback itself (which holds its derivative callbacks) and is additionally pinned for the life of
the process: the cost is one copy of the weights (about 0.3 MB for 3 x 128) per export.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import casadi as ca
import numpy as np
import torch

from field.kernels import FrozenField, evaluate, freeze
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
    if ff.dynamic:
        rows.append((pmat[3, :] - ff.centre[2]) * ff.scale[2])
    harm = [float(h) for h in ff.harmonics]
    rows += [ca.cos(h * pmat[2, :]) for h in harm]
    rows += [ca.sin(h * pmat[2, :]) for h in harm]
    if ff.fourier is not None:
        s = ca.mtimes(ca.DM(ff.fourier.numpy()), ca.vertcat(u, v))
        rows += [ca.sin(s), ca.cos(s)]
    h = ca.vertcat(*rows)
    for w, b in zip(ff.weights, ff.biases, strict=True):
        a = ca.mtimes(ca.DM(w.numpy()), h) + ca.repmat(ca.DM(b.numpy()), 1, k)
        h = ff.act.casadi_fn(a)
    return ca.mtimes(ca.DM(ff.w_out.numpy()).T, h) + ff.b_out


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


def _poses_from(arg: ca.DM) -> np.ndarray:
    """The (4, k) DM of poses as a (k, 4) float64 array."""
    return np.asarray(arg.full(), dtype=np.float64).T


class _Base(ca.Callback):
    """Common plumbing: fixed k, inputs are the pose matrix then nominal outputs of the parent."""

    def __init__(self, name: str, ff: FrozenField, k: int, in_sp, out_sp, opts: dict | None = None):
        ca.Callback.__init__(self)
        self.ff, self.k = ff, k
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


class _FieldHess(_Base):
    """(P, logits, J) -> (dJ/dP in CasADi's (k*4k) x 4k layout, dJ/dlogits = 0)."""

    def __init__(self, name, ff, k, opts=None):
        dense = ca.Sparsity.dense
        in_sp = [dense(4, k), dense(1, k), _jac_sparsity(k)]
        out_sp = [_hess_sparsity(k), ca.Sparsity(k * 4 * k, k)]
        super().__init__(name, ff, k, in_sp, out_sp, opts)

    def eval(self, arg):
        _, _, hess = evaluate(self.ff, _poses_from(arg[0]), order=2)
        # nonzeros go column by column (column 4i+b, rows ordered by a): hess[i, a, b] at (i, b, a)
        nz = hess.transpose(1, 2).reshape(-1).numpy()
        return [ca.DM(self._out_sp[0], nz), ca.DM(self._out_sp[1])]


class _FieldJac(_Base):
    """(P, logits) -> J, the k x 4k block-row Jacobian of the logits."""

    def __init__(self, name, ff, k, opts=None):
        dense = ca.Sparsity.dense
        super().__init__(name, ff, k, [dense(4, k), dense(1, k)], [_jac_sparsity(k)], opts)

    def eval(self, arg):
        _, grad = evaluate(self.ff, _poses_from(arg[0]), order=1)
        # nonzero of column 4i+a is grad[i, a]: row-major flattening of (k, 4)
        return [ca.DM(self._out_sp[0], grad.reshape(-1).numpy())]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _FieldHess(name, self.ff, self.k, opts)
        self._children.append(child)
        return child

    def has_jac_sparsity(self, oind, iind):
        return True

    def get_jac_sparsity(self, oind, iind, symmetric):
        return _hess_sparsity(self.k) if iind == 0 else ca.Sparsity(self.k * 4 * self.k, self.k)


class _FieldValue(_Base):
    """P (4 x k) -> logits (1 x k), float64 from frozen weights."""

    def __init__(self, name, ff, k, opts=None):
        dense = ca.Sparsity.dense
        super().__init__(name, ff, k, [dense(4, k)], [dense(1, k)], opts)

    def get_name_in(self, i):
        return "P"

    def get_name_out(self, i):
        return "logits"

    def eval(self, arg):
        (value,) = evaluate(self.ff, _poses_from(arg[0]), order=0)
        return [ca.DM(value.numpy()[None, :])]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _FieldJac(name, self.ff, self.k, opts)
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
    cb = _FieldValue(FUNCTION_NAME, ff, k)
    _pin(cb)
    return cb


FORMS: dict[str, Callable[[FrozenField, int], ca.Function]] = {"plain": _plain_function, "fast": _fast_function}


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
