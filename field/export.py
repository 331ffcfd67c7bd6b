"""Export of a frozen collision field to CasADi, and the parity check against torch.

Two forms map a ``d x k`` matrix of samples to a ``1 x k`` row of logits: for the per-plan
:class:`field.CollisionField` d = 4 (rows x, y, theta, t); for a :class:`field.network.FieldNetwork`
d is its encoding's input count (7 for the pair field, 3 for the map field). Below, "pose" means
one column, and 4 reads d for a FieldNetwork:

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

CasADi keeps only a raw pointer to a Python callback: a callback collected by Python while a
function built from it is still used makes that function raise "Callback object has been
deleted". Ownership is therefore explicit, and nothing lives longer than its owner: the fast form
is returned as the value callback itself (which holds its derivative callbacks), or as an MX
function of chunk callbacks that holds them (``_field_chunks``); whoever builds a function from an
export keeps the export (``formulations.nlp.Nlp.field_fn``; :func:`keep_alive` for composites).
An export is collected with its last owner (one copy of the weights, about 0.3 MB for 3 x 128;
earlier every export was pinned for the life of the process, which leaked that much per plan).

``smooth_relu=beta`` exports a ReLU network with softplus of that beta in place of each ReLU (the
torch model is unchanged; :func:`check_field_parity` with the same argument compares against a
torch copy with the same substitution).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import casadi as ca
import numpy as np
import torch

from field.activations import smoothed
from field.kernels import CachedEvaluator, FrozenField, FrozenNetwork, freeze
from field.model import CollisionField
from field.network import FieldNetwork

PARITY_TOL = 1e-6
FUNCTION_NAME = "collision_field"


class FieldParityError(ValueError):
    """The CasADi export disagrees with the torch field by more than the tolerance."""


# ---------------------------------------------------------------------------------------------
# plain form


def _plain_encoding(ff: FrozenField | FrozenNetwork, pmat: ca.MX) -> ca.MX:
    """MX ``nz x k`` features of the ``d x k`` input matrix."""
    if isinstance(ff, FrozenNetwork):
        return ff.encoding.casadi(pmat)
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
    return ca.vertcat(*rows)


def _plain_expression(ff: FrozenField | FrozenNetwork, pmat: ca.MX) -> ca.MX:
    """MX ``1 x k`` logits of the ``d x k`` input matrix, layer by layer from constant weights."""
    k = pmat.size2()
    h = _plain_encoding(ff, pmat)
    for w, b in zip(ff.weights, ff.biases, strict=True):
        a = ca.mtimes(ca.DM(w), h) + ca.repmat(ca.DM(b), 1, k)
        h = ff.act.casadi_fn(a)
    return ca.mtimes(ca.DM(ff.w_out).T, h) + ff.b_out


def _plain_function(ff: FrozenField | FrozenNetwork, k: int, name: str) -> ca.Function:
    pmat = ca.MX.sym("P", ff.n_in, k)
    pin = pmat
    if ff.n_var < ff.n_in:  # the same constant rows as the fast form: no derivatives through them
        pin = ca.vertcat(pmat[: ff.n_var, :], ca.stop_diff(pmat[ff.n_var :, :], 1))
    return ca.Function(name, [pmat], [_plain_expression(ff, pin)], ["P"], ["logits"])


# ---------------------------------------------------------------------------------------------
# fast form


def _jac_sparsity(k: int, d: int = 4, m: int | None = None) -> ca.Sparsity:
    """``k x dk``: row i (pose i's logit) depends on columns di..di+m-1 (pose i's first m inputs;
    m = d unless the last inputs are declared constant)."""
    m = d if m is None else m
    rows = np.repeat(np.arange(k), m)
    cols = (d * np.arange(k)[:, None] + np.arange(m)).ravel()
    return ca.Sparsity.triplet(k, d * k, rows.tolist(), cols.tolist())


def _hess_sparsity(k: int, d: int = 4, m: int | None = None) -> ca.Sparsity:
    """``(k * dk) x dk``: d vec(J) / d vec(P); entry J[i, di+a] depends on P[b, i] (a, b < m)."""
    m = d if m is None else m
    i, a, b = np.meshgrid(np.arange(k), np.arange(m), np.arange(m), indexing="ij")
    rows = (i + (d * i + a) * k).ravel()
    cols = (d * i + b).ravel()
    return ca.Sparsity.triplet(k * d * k, d * k, rows.tolist(), cols.tolist())


def _poses_from(buf, d: int = 4) -> np.ndarray:
    """The (d, k) input's column-major nonzero buffer as a (k, d) float64 array."""
    return np.frombuffer(buf, dtype=np.float64).reshape(-1, d)


def _write(buf, values: np.ndarray) -> None:
    """Copy ``values`` (in nonzero order) into an output buffer; CasADi passes None if unused."""
    if buf is not None:
        np.frombuffer(buf, dtype=np.float64)[:] = values.reshape(-1)


class BufferCallback(ca.Callback):
    """A ``casadi.Callback`` of fixed input and output sparsities evaluated on raw buffers (the
    plumbing the field exports share); subclasses set their state, then call ``_setup``."""

    def _setup(self, name: str, in_sp, out_sp, opts: dict | None = None) -> None:
        self._in_sp, self._out_sp = list(in_sp), list(out_sp)
        self._children: list = []  # derivative callbacks must outlive this one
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


class _Base(BufferCallback):
    """Fixed k; inputs are the pose matrix then nominal outputs of the parent."""

    def __init__(self, name: str, ev: CachedEvaluator, k: int, in_sp, out_sp, opts: dict | None = None):
        ca.Callback.__init__(self)
        self.ev, self.k, self.d, self.m = ev, k, ev.ff.n_in, ev.ff.n_var
        self._setup(name, in_sp, out_sp, opts)


class _FieldHess(_Base):
    """(P, logits, J) -> (dJ/dP in CasADi's (k*4k) x 4k layout, dJ/dlogits = 0)."""

    def __init__(self, name, ev, k, opts=None):
        dense, d, m = ca.Sparsity.dense, ev.ff.n_in, ev.ff.n_var
        in_sp = [dense(d, k), dense(1, k), _jac_sparsity(k, d, m)]
        out_sp = [_hess_sparsity(k, d, m), ca.Sparsity(k * d * k, k)]
        super().__init__(name, ev, k, in_sp, out_sp, opts)

    def eval_buffer(self, arg, res):
        hess = self.ev.hess(_poses_from(arg[0], self.d))
        # nonzeros go column by column (column di+b, rows ordered by a): hess[i, a, b] at (i, b, a)
        _write(res[0], hess.transpose(0, 2, 1))
        return 0


class _FieldJac(_Base):
    """(P, logits) -> J, the k x dk block-row Jacobian of the logits."""

    def __init__(self, name, ev, k, opts=None):
        dense, d, m = ca.Sparsity.dense, ev.ff.n_in, ev.ff.n_var
        super().__init__(name, ev, k, [dense(d, k), dense(1, k)], [_jac_sparsity(k, d, m)], opts)

    def eval_buffer(self, arg, res):
        # nonzero of column di+a is grad[i, a]: row-major flattening of (k, m)
        _write(res[0], self.ev.grad(_poses_from(arg[0], self.d)))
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
        if iind == 0:
            return _hess_sparsity(self.k, self.d, self.m)
        return ca.Sparsity(self.k * self.d * self.k, self.k)


class _FieldValue(_Base):
    """P (d x k) -> logits (1 x k), float64 from frozen weights."""

    def __init__(self, name, ev, k, opts=None, smooth_relu: float | bool | None = None):
        dense, d = ca.Sparsity.dense, ev.ff.n_in
        self.smooth_relu = smooth_relu  # refresh_casadi freezes new weights the same way
        super().__init__(name, ev, k, [dense(d, k)], [dense(1, k)], opts)

    def get_name_in(self, i):
        return "P"

    def get_name_out(self, i):
        return "logits"

    def eval_buffer(self, arg, res):
        _write(res[0], self.ev.value(_poses_from(arg[0], self.d)))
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
        return _jac_sparsity(self.k, self.d, self.m)


def keep_alive(fun: ca.Function, *parts) -> ca.Function:
    """``fun`` holding references to ``parts`` (the callbacks or exports it was built from), so that
    they live as long as ``fun`` does (CasADi holds only raw pointers to Python callbacks)."""
    fun._keep_alive = (*getattr(fun, "_keep_alive", ()), *parts)
    return fun


#: the fast form splits more than this many columns into chunks of at most this many (see to_casadi)
DEFAULT_CHUNK = 256


def _fast_function(
    ff: FrozenField | FrozenNetwork,
    k: int,
    name: str,
    smooth_relu: float | bool | None = None,
    chunk: int | None = DEFAULT_CHUNK,
):
    if chunk is not None and (int(chunk) != chunk or chunk < 1):
        raise ValueError(f"chunk must be a positive number of columns or None, got {chunk!r}")
    if chunk is None or k <= chunk:
        return _FieldValue(name, CachedEvaluator(ff), k, smooth_relu=smooth_relu)
    # CasADi's bookkeeping of the Jacobian-of-Jacobian grows with k^2 d (the (k dk) x dk layout):
    # for the pair field at k = 1000 it took 26 of the Hessian's 47 ms; chunks of 250 took 9.5 ms
    edges = list(range(0, k, chunk)) + [k]
    cbs = [
        _fast_function(ff, b - a, f"{name}_{i}", smooth_relu, None)
        for i, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True))
    ]
    pmat = ca.MX.sym("P", ff.n_in, k)
    out = ca.horzcat(*[cb(p) for cb, p in zip(cbs, ca.horzsplit(pmat, edges), strict=True)])
    fun = ca.Function(name, [pmat], [out], ["P"], ["logits"])
    fun._field_chunks = cbs  # refresh_casadi reaches the callbacks through this
    return fun


FORMS: dict[str, Callable[..., ca.Function]] = {
    "plain": _plain_function,
    "fast": _fast_function,
}


def function_name(model: CollisionField | FieldNetwork) -> str:
    """Name of the CasADi function of an export: "collision_field", or the network's ``casadi_name``."""
    if isinstance(model, CollisionField):
        return FUNCTION_NAME
    return getattr(model, "casadi_name", "field_network")


def to_casadi(
    model: CollisionField | FieldNetwork,
    k: int,
    form: str = "fast",
    smooth_relu: float | bool | None = None,
    n_var: int | None = None,
    chunk: int | None = DEFAULT_CHUNK,
) -> ca.Function:
    """CasADi function ``P (d x k) -> logits (1 x k)`` from a snapshot of the model's weights.

    Args:
        model: the trained field (a CollisionField, d = 4, or a FieldNetwork, d = its input count);
            later training does not change the returned function.
        k: number of poses (columns) per call; fixed because the sparsity patterns depend on it.
        form: "fast" (batched float64 callbacks, exact Jacobian and Hessian) or "plain" (MX graph).
        smooth_relu: for a ReLU network, evaluate softplus of this beta (1 / units of the
            pre-activation) in place of each ReLU (True: beta 5); None exports the trained activation.
        n_var: a FieldNetwork's derivatives only with respect to its first n_var input rows; the
            others are declared constant (structurally zero derivatives). For the pair field, 3: the
            sizes are then NLP parameters or constants, and the Jacobian and Hessian cost 2-3x
            less. Only for rows nothing differentiates with respect to. Default: all rows.
        chunk: the fast form evaluates more than ``chunk`` columns as chunks of at most that many,
            one callback each (the returned function is then an MX function of the chunks; CasADi's
            own cost of the Hessian grows with k^2). None: one callback for all k columns.
    """
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {sorted(FORMS)}")
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer number of poses, got {k!r}")
    ff = freeze(model, smooth_relu, n_var)
    if form == "fast":
        return _fast_function(ff, int(k), function_name(model), smooth_relu, chunk)
    return _plain_function(ff, int(k), function_name(model))


def _same_architecture(ff, old) -> bool:
    if type(ff) is not type(old) or ff.act.name != old.act.name or len(ff.weights) != len(old.weights):
        return False
    if not all(a.shape == b.shape for a, b in zip(ff.weights, old.weights, strict=True)):
        return False
    if isinstance(ff, FrozenNetwork):
        return type(ff.encoding) is type(old.encoding) and ff.n_in == old.n_in and ff.n_var == old.n_var
    return (
        (ff.fourier is None) == (old.fourier is None)
        and (ff.fourier is None or ff.fourier.shape == old.fourier.shape)
        and ff.dynamic == old.dynamic
    )


def refresh_casadi(fun: ca.Function, model: CollisionField | FieldNetwork) -> None:
    """Load the model's current weights into a fast-form export, in place.

    Every CasADi graph and solver instance that holds ``fun`` (and its derivative callbacks, which
    share the same evaluator) then evaluates the new weights, so an outer loop that refines the field
    between solves keeps its NLP and its IPOPT instance (building one costs about 0.2 s, a warm
    solve a few tens of ms). The architecture must be the one ``fun`` was exported from.
    """
    chunks = getattr(fun, "_field_chunks", None)
    if chunks is not None:
        for cb in chunks:
            refresh_casadi(cb, model)
        return
    if not isinstance(fun, _FieldValue):
        raise ValueError("only a fast-form export (to_casadi(..., form='fast')) can be refreshed in place")
    ff = freeze(model, fun.smooth_relu, fun.ev.ff.n_var if isinstance(fun.ev.ff, FrozenNetwork) else None)
    if not _same_architecture(ff, fun.ev.ff):
        raise ValueError("refresh_casadi needs a model with the architecture the export was made from")
    fun.ev.set_field(ff)


# ---------------------------------------------------------------------------------------------
# parity check


def _random_poses(model: CollisionField | FieldNetwork, n: int, seed: int) -> np.ndarray:
    """``(n, d)`` samples uniform over the model's input box.

    CollisionField: its bounds, theta in [-2 pi, 2 pi], t over t_range; FieldNetwork: its
    ``input_box()``.
    """
    rng = np.random.default_rng(seed)
    if isinstance(model, FieldNetwork):
        lo, hi = model.input_box()
    else:
        xmin, ymin, xmax, ymax = model.config["bounds"]
        t0, t1 = model.config["t_range"]
        lo = np.array([xmin, ymin, -2 * np.pi, t0])
        hi = np.array([xmax, ymax, 2 * np.pi, t1])
    return lo + (hi - lo) * rng.random((n, lo.size))


def torch_reference(model: CollisionField | FieldNetwork, smooth_relu: float | bool | None = None):
    """A float64 copy of ``model`` in eval mode, with the export's activation substitution."""
    ref = copy.deepcopy(model).to(torch.float64).eval()
    ref.act = smoothed(ref.act, smooth_relu)
    return ref


def _torch_derivatives(ref, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values (n,), gradients (n, d) and per-sample Hessians (n, d, d) by torch autograd.

    Samples are independent, so the gradient of the summed logits is per sample, and the gradient
    of its column a (summed) is row a of every sample's Hessian.
    """
    p = torch.tensor(poses, dtype=torch.float64, requires_grad=True)
    out = ref(p)
    (grad,) = torch.autograd.grad(out.sum(), p, create_graph=True)
    rows = []
    for a in range(p.shape[1]):
        (row,) = torch.autograd.grad(grad[:, a].sum(), p, retain_graph=True, allow_unused=True)
        rows.append(torch.zeros_like(p) if row is None else row)
    hess = torch.stack(rows, dim=1)
    return out.detach().numpy(), grad.detach().numpy(), hess.detach().numpy()


def _casadi_derivatives(fun: ca.Function, k: int, d: int) -> ca.Function:
    """P -> (values 1 x k, Jacobian k x dk, Hessian of the summed logits dk x dk)."""
    pmat = ca.MX.sym("P", d, k)
    out = fun(pmat)
    return ca.Function("parity", [pmat], [out, ca.jacobian(out, pmat), ca.hessian(ca.sum2(out), pmat)[0]])


def check_field_parity(
    model: CollisionField | FieldNetwork,
    n: int = 1000,
    k: int = 100,
    seed: int = 0,
    tol: float = PARITY_TOL,
    functions: dict[str, ca.Function] | None = None,
    smooth_relu: float | bool | None = None,
    n_var: int | None = None,
) -> dict[str, float]:
    """Compare torch (float64 copy, autograd) with the CasADi exports on random samples.

    Checks values, gradients and per-sample Hessian blocks of every form against torch autograd,
    and the fast form's Hessian blocks against the plain form's (CasADi AD). ``n`` samples are
    drawn uniformly over the model's input box (CollisionField: bounds, t_range, theta over two
    turns; FieldNetwork: ``model.input_box()``), in ``ceil(n / k)`` calls of ``k`` samples.

    Args:
        functions: exports to check instead of fresh ``to_casadi(model, k, form, smooth_relu)`` ones,
            by form name (lets a caller check a function it already holds).
        smooth_relu: the export's ReLU substitution (see :func:`to_casadi`); torch gets the same.
        n_var: exports differentiated with respect to the first n_var inputs only (see
            :func:`to_casadi`): those derivatives are compared, the others must be zero.

    Returns:
        ``{"<form>_value": max |diff|, "<form>_grad": ..., "<form>_hess": ..., "fast_hess_vs_plain":
        ..., "max": ...}``.

    Raises:
        FieldParityError (a ValueError) if any difference exceeds ``tol``.
    """
    if n < 1 or k < 1:
        raise ValueError(f"n and k must be positive, got n={n}, k={k}")
    funs = {form: to_casadi(model, k, form, smooth_relu, n_var) for form in FORMS}
    funs.update(functions or {})
    unknown = set(funs) - set(FORMS)
    if unknown:
        raise ValueError(f"unknown forms {sorted(unknown)}; choose among {sorted(FORMS)}")
    n_calls = -(-n // k)
    poses = _random_poses(model, n_calls * k, seed)
    d = poses.shape[1]
    m = d if n_var is None else int(n_var)
    ref_val, ref_grad, ref_hess = _torch_derivatives(torch_reference(model, smooth_relu), poses)
    ref_grad[:, m:] = 0.0  # constant rows carry no derivatives
    ref_hess[:, m:, :] = 0.0
    ref_hess[:, :, m:] = 0.0
    report: dict[str, float] = {}
    blocks: dict[str, list[np.ndarray]] = {}
    for form, fun in funs.items():
        deriv = _casadi_derivatives(fun, k, d)
        dv = dg = dh = 0.0
        blocks[form] = []
        for c in range(n_calls):
            chunk = slice(c * k, (c + 1) * k)
            val, jac, hess = deriv(poses[chunk].T)
            jac, hess = np.asarray(ca.densify(jac)), np.asarray(ca.densify(hess))
            grad = np.stack([jac[i, d * i : d * i + d] for i in range(k)])
            hblocks = np.stack([hess[d * i : d * i + d, d * i : d * i + d] for i in range(k)])
            dv = max(dv, float(np.max(np.abs(np.asarray(val).ravel() - ref_val[chunk]))))
            dg = max(dg, float(np.max(np.abs(grad - ref_grad[chunk]))))
            dh = max(dh, float(np.max(np.abs(hblocks - ref_hess[chunk]))))
            blocks[form].append(hblocks)
        report[f"{form}_value"] = dv
        report[f"{form}_grad"] = dg
        report[f"{form}_hess"] = dh
    if "fast" in blocks and "plain" in blocks:
        report["fast_hess_vs_plain"] = max(
            float(np.max(np.abs(a - b))) for a, b in zip(blocks["fast"], blocks["plain"], strict=True)
        )
    report["max"] = max(report.values())
    bad = {key: v for key, v in report.items() if key != "max" and not v <= tol}
    if bad:
        raise FieldParityError(
            f"CasADi export differs from the torch field by more than {tol:g}: "
            + ", ".join(f"{key}={v:.3g}" for key, v in bad.items())
        )
    return report
