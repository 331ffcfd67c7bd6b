"""Hand-batched float64 passes of a frozen field: value, gradient and per-sample d x d Hessian.

These are the fast export's numerics. Each sample's logit depends only on its own d inputs (4 for
the per-plan :class:`CollisionField`'s pose, 7 for the pair field, 3 for the map field), so the
gradient is one d-vector per sample and the Hessian one d x d block per sample. Everything is
written as batched products over all K samples at once:

- forward: ``a_l = h_{l-1} W_l^T + b_l``, ``h_l = s(a_l)``;
- reverse: ``da_l = s'(a_l) * dh_l``, ``dh_{l-1} = da_l W_l``;
- Hessian: forward tangents ``Ta_l`` of the pre-activations along the d input directions, then
  ``sum_l Ta_l diag(s''(a_l) * dh_l) Ta_l^T`` plus the encoding's own curvature contracted with the
  feature adjoint ``dz`` (see :func:`_network_curvature`).

Element-wise work is numpy (its exp/tanh are several times faster than torch's in float64 here);
matrix products go through torch (zero-copy views) so that their thread count is the package's
``set_torch_threads`` setting rather than OpenBLAS's default of one thread per core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from field.activations import Activation, smoothed
from field.encodings import FrozenEncoding
from field.model import CollisionField
from field.network import FieldNetwork


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for 2-D float64 arrays, on torch's (thread-controlled) BLAS."""
    return (torch.from_numpy(np.ascontiguousarray(a)) @ torch.from_numpy(b)).numpy()


def _bmm(t: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(K, d, n) @ (n, m) -> (K, d, m)`` as one matrix product."""
    k, d, n = t.shape
    return _mm(t.reshape(k * d, n), b).reshape(k, d, -1)


@dataclass(frozen=True)
class FrozenField:
    """float64 copy of a field's weights and normalisation (independent of later training)."""

    act: Activation
    centre: tuple[float, float, float]
    scale: tuple[float, float, float]
    dynamic: bool
    harmonics: np.ndarray  # (H,)
    fourier: np.ndarray | None  # (m, 2) on (u, v) or (m, 3) on (u, v, tau)
    weights: tuple[np.ndarray, ...]  # each (out, in)
    weights_t: tuple[np.ndarray, ...]  # each (in, out), contiguous, for the forward products
    biases: tuple[np.ndarray, ...]  # each (out,)
    w_out: np.ndarray  # (n_last,)
    b_out: float

    @property
    def n_harmonics(self) -> int:
        return int(self.harmonics.shape[0])

    @property
    def n_fourier(self) -> int:
        return 0 if self.fourier is None else int(self.fourier.shape[0])

    def fourier_rates(self) -> list[tuple[int, np.ndarray]]:
        """(pose column, d(B q)/d(that column) of shape (m,)) for each input of the Fourier layer."""
        cols = (0, 1, 3)[: self.fourier.shape[1]]
        return [(c, self.fourier[:, j] * self.scale[j]) for j, c in enumerate(cols)]

    n_in = 4
    n_var = 4

    def encode(self, p: np.ndarray, with_jac: bool):
        return _encode(self, p, with_jac)

    def curvature(self, dz: np.ndarray, pieces) -> np.ndarray:
        return _encoding_curvature(self, dz, pieces)


@dataclass(frozen=True)
class FrozenNetwork:
    """float64 copy of a :class:`field.network.FieldNetwork`: its frozen encoding and MLP weights."""

    act: Activation
    encoding: FrozenEncoding
    weights: tuple[np.ndarray, ...]  # each (out, in)
    weights_t: tuple[np.ndarray, ...]  # each (in, out), contiguous
    biases: tuple[np.ndarray, ...]
    w_out: np.ndarray
    b_out: float

    @property
    def n_in(self) -> int:
        return self.encoding.n_in

    @property
    def n_var(self) -> int:
        """Derivatives are taken with respect to the first n_var inputs (the others are constants)."""
        return self.encoding.n_var

    def encode(self, x: np.ndarray, with_jac: bool):
        return self.encoding.encode(x, with_jac)

    def curvature(self, dz: np.ndarray, pieces) -> np.ndarray:
        return self.encoding.curvature(dz, pieces)


def _f64(t) -> np.ndarray:
    return np.array(t.detach().cpu().numpy(), dtype=np.float64)


def freeze(
    model: CollisionField | FieldNetwork, smooth_relu: float | bool | None = None, n_var: int | None = None
) -> FrozenField | FrozenNetwork:
    """Copy the model's parameters into a float64 :class:`FrozenField` / :class:`FrozenNetwork`.

    ``smooth_relu``: evaluate a ReLU network with softplus of this beta instead (see
    :func:`field.activations.smoothed`); None keeps the trained activation. ``n_var``: take
    derivatives with respect to the first n_var inputs only (a FieldNetwork; default all).
    """
    act = smoothed(model.act, smooth_relu)
    weights = tuple(_f64(lin.weight) for lin in model.layers)
    if isinstance(model, FieldNetwork):
        return FrozenNetwork(
            act=act,
            encoding=model.encoding.freeze(n_var),
            weights=weights,
            weights_t=tuple(np.ascontiguousarray(w.T) for w in weights),
            biases=tuple(_f64(lin.bias) for lin in model.layers),
            w_out=_f64(model.out.weight[0]),
            b_out=float(model.out.bias.detach()[0]),
        )
    if not isinstance(model, CollisionField):
        raise TypeError(f"model must be a CollisionField or FieldNetwork, got {type(model).__name__}")
    if n_var not in (None, 4):
        raise ValueError("a CollisionField is differentiated with respect to all of x, y, theta, t")
    return FrozenField(
        act=act,
        centre=tuple(float(c) for c in model.centre),
        scale=tuple(float(s) for s in model.scale),
        dynamic=model.dynamic,
        harmonics=_f64(model.harmonics),
        fourier=None if model.fourier is None else _f64(model.fourier.weight),
        weights=weights,
        weights_t=tuple(np.ascontiguousarray(w.T) for w in weights),
        biases=tuple(_f64(lin.bias) for lin in model.layers),
        w_out=_f64(model.out.weight[0]),
        b_out=float(model.out.bias.detach()[0]),
    )


def _encode(ff: FrozenField, p: np.ndarray, with_jac: bool):
    """Features z (K, nz) and, if asked, their input tangents Tz (K, 4, nz) and pieces for curvature."""
    k = p.shape[0]
    u = (p[:, 0] - ff.centre[0]) * ff.scale[0]
    v = (p[:, 1] - ff.centre[1]) * ff.scale[1]
    cols = [u[:, None], v[:, None]]
    q = [u, v]
    if ff.dynamic:
        tau = (p[:, 3] - ff.centre[2]) * ff.scale[2]
        cols.append(tau[:, None])
        q.append(tau)
    ht = p[:, 2:3] * ff.harmonics
    cos_h, sin_h = np.cos(ht), np.sin(ht)
    cols += [cos_h, sin_h]
    sin_s = cos_s = None
    if ff.fourier is not None:
        s = np.stack(q[: ff.fourier.shape[1]], axis=1) @ ff.fourier.T
        sin_s, cos_s = np.sin(s), np.cos(s)
        cols += [sin_s, cos_s]
    z = np.concatenate(cols, axis=1)
    if not with_jac:
        return z, None, None
    tz = np.zeros((k, 4, z.shape[1]))
    tz[:, 0, 0] = ff.scale[0]
    tz[:, 1, 1] = ff.scale[1]
    c0 = 2
    if ff.dynamic:
        tz[:, 3, 2] = ff.scale[2]
        c0 = 3
    nh = ff.n_harmonics
    tz[:, 2, c0 : c0 + nh] = -ff.harmonics * sin_h
    tz[:, 2, c0 + nh : c0 + 2 * nh] = ff.harmonics * cos_h
    if ff.fourier is not None:
        f0, m = c0 + 2 * nh, ff.n_fourier
        for col, rate in ff.fourier_rates():
            tz[:, col, f0 : f0 + m] = cos_s * rate
            tz[:, col, f0 + m :] = -sin_s * rate
    return z, tz, (c0, cos_h, sin_h, sin_s, cos_s)


def _encoding_curvature(ff: FrozenField, dz: np.ndarray, pieces) -> np.ndarray:
    """sum_j dz_j * Hessian(z_j) wrt the pose, (K, 4, 4): theta-theta and the Fourier inputs' block."""
    c0, cos_h, sin_h, sin_s, cos_s = pieces
    nh = ff.n_harmonics
    h2 = ff.harmonics**2
    out = np.zeros((dz.shape[0], 4, 4))
    out[:, 2, 2] = -((dz[:, c0 : c0 + nh] * cos_h + dz[:, c0 + nh : c0 + 2 * nh] * sin_h) @ h2)
    if ff.fourier is not None:
        f0, m = c0 + 2 * nh, ff.n_fourier
        g = -(dz[:, f0 : f0 + m] * sin_s + dz[:, f0 + m :] * cos_s)
        rates = ff.fourier_rates()
        for ca_, ra in rates:
            for cb, rb in rates:
                out[:, ca_, cb] = g @ (ra * rb)
    return out


@dataclass(frozen=True)
class FirstOrder:
    """Value, gradient and what the second-order pass reuses, for one batch of poses."""

    value: np.ndarray  # (K,)
    grad: np.ndarray  # (K, d)
    tz: np.ndarray  # (K, d, nz) input tangents of the features
    pieces: tuple  # encoding terms for its curvature
    dz: np.ndarray  # (K, nz) adjoint of the features
    d1s: tuple[np.ndarray, ...]  # s'(a_l), each (K, n_l)
    d2s: tuple[np.ndarray, ...]  # s''(a_l)
    dhs: tuple[np.ndarray, ...]  # adjoint of each layer's output


def _as_poses(poses, d: int = 4) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != d:
        what = "x, y, theta, t" if d == 4 else f"{d} inputs"
        raise ValueError(f"poses must have shape (K, {d}) with columns {what}; got {p.shape}")
    return p


@dataclass(frozen=True)
class Forward:
    """Logits and activation derivatives of one batch (the reverse pass starts from these)."""

    value: np.ndarray  # (K,)
    d1s: tuple[np.ndarray, ...]  # s'(a_l), each (K, n_l)
    d2s: tuple[np.ndarray, ...]  # s''(a_l)


def forward(ff: FrozenField, poses) -> Forward:
    """Forward pass keeping s'(a_l) and s''(a_l) for the derivative passes."""
    h, _, _ = ff.encode(_as_poses(poses, ff.n_in), with_jac=False)
    d1s, d2s = [], []
    for wt, b in zip(ff.weights_t, ff.biases, strict=True):
        a = _mm(h, wt)
        a += b
        h, d1, d2 = ff.act.derivs(a, 2)
        d1s.append(d1)
        d2s.append(d2)
    return Forward(h @ ff.w_out + ff.b_out, tuple(d1s), tuple(d2s))


def field_value(ff: FrozenField, poses) -> np.ndarray:
    """``(K,)`` logits at ``(K, d)`` inputs; the activations' derivatives are not computed."""
    h, _, _ = ff.encode(_as_poses(poses, ff.n_in), with_jac=False)
    for wt, b in zip(ff.weights_t, ff.biases, strict=True):
        a = _mm(h, wt)
        a += b
        h, _, _ = ff.act.derivs(a, 0)
    return h @ ff.w_out + ff.b_out


def first_order(ff: FrozenField, poses, fwd: Forward | None = None) -> FirstOrder:
    """Batched reverse pass (after :func:`forward`, reused when given for the same poses)."""
    p = _as_poses(poses, ff.n_in)
    if fwd is None:
        fwd = forward(ff, p)
    _, tz, pieces = ff.encode(p, with_jac=True)
    dh = np.broadcast_to(ff.w_out, (p.shape[0], ff.w_out.shape[0]))
    dhs = []
    for w, d1 in zip(reversed(ff.weights), reversed(fwd.d1s), strict=True):
        dhs.append(dh)
        dh = _mm(d1 * dh, w)
    dhs.reverse()  # dhs[l]: adjoint of the output of layer l
    grad = np.einsum("kaj,kj->ka", tz, dh)
    return FirstOrder(fwd.value, grad, tz, pieces, dh, fwd.d1s, fwd.d2s, tuple(dhs))


def second_order(ff: FrozenField, fo: FirstOrder) -> np.ndarray:
    """``(K, d, d)`` per-sample Hessian blocks from a :class:`FirstOrder` of the same samples."""
    hess = ff.curvature(fo.dz, fo.pieces)
    if not ff.act.zero_curvature:
        hess += _network_curvature(ff, fo.tz, fo.d1s, fo.d2s, fo.dhs)
    return hess


def evaluate(ff: FrozenField, poses, order: int = 0):
    """Logits and derivatives of a frozen field at ``(K, d)`` inputs (poses for d = 4), float64.

    Returns ``(value (K,),)`` for order 0, ``(value, grad (K, d))`` for 1 and
    ``(value, grad, hess (K, d, d))`` for 2, all numpy float64.
    """
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order}")
    if order == 0:
        return (field_value(ff, poses),)
    fo = first_order(ff, poses)
    if order == 1:
        return fo.value, fo.grad
    return fo.value, fo.grad, second_order(ff, fo)


class CachedEvaluator:
    """A frozen field with a one-batch memory of its forward and first-order passes.

    IPOPT evaluates the objective at a trial point, then (once accepted) its gradient and the
    Lagrangian Hessian at the same point; CasADi turns these into value, Jacobian (sometimes twice)
    and Hessian calls of the export. Keeping the last batch's passes lets each call reuse the work
    of the previous one. The memory is keyed on the exact bytes of the poses, so a different batch
    always recomputes. The value call keeps the activation derivatives for this reason (about a
    third more work than a bare forward pass).
    """

    def __init__(self, ff: FrozenField):
        self.set_field(ff)

    def set_field(self, ff: FrozenField) -> None:
        """Evaluate ``ff`` from now on (and forget the last batch, computed with the old weights)."""
        self.ff = ff
        self._key: bytes | None = None
        self._fwd: Forward | None = None
        self._fo: FirstOrder | None = None

    def _forward(self, poses: np.ndarray) -> Forward:
        key = np.ascontiguousarray(poses, dtype=np.float64).tobytes()
        if key != self._key:
            self._fwd, self._fo, self._key = forward(self.ff, poses), None, key
        return self._fwd

    def value(self, poses: np.ndarray) -> np.ndarray:
        return self._forward(poses).value

    def first(self, poses: np.ndarray) -> FirstOrder:
        fwd = self._forward(poses)
        if self._fo is None:
            self._fo = first_order(self.ff, poses, fwd)
        return self._fo

    def grad(self, poses: np.ndarray) -> np.ndarray:
        return self.first(poses).grad

    def hess(self, poses: np.ndarray) -> np.ndarray:
        return second_order(self.ff, self.first(poses))


def _network_curvature(ff, tz, d1s, d2s, dhs) -> np.ndarray:
    """The network's own second-order part of the per-sample Hessian, (K, d, d).

    For an MLP the Hessian of the output with respect to its input is exactly
    ``sum_l Ja_l^T diag(s''(a_l) * dh_l) Ja_l`` with ``Ja_l`` the Jacobian of layer l's
    pre-activation (the linear maps contribute no curvature). With the d input directions as
    forward tangents ``Ta_l = Ja_l Jz`` this needs only the forward tangent products, half the
    work of forward-over-reverse.
    """
    ta = _bmm(tz, ff.weights_t[0])  # (K, d, n1)
    hess = np.zeros((tz.shape[0], tz.shape[1], tz.shape[1]))
    for i, d1 in enumerate(d1s):
        c = d2s[i] * dhs[i]
        hess += np.matmul(ta * c[:, None, :], ta.transpose(0, 2, 1))
        if i + 1 < len(d1s):
            ta = _bmm(d1[:, None, :] * ta, ff.weights_t[i + 1])
    return hess
