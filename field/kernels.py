"""Hand-batched float64 passes of a frozen field: value, gradient and per-pose 4 x 4 Hessian.

These are the fast export's numerics. Each pose's logit depends only on its own 4 inputs, so the
gradient is one 4-vector per pose and the Hessian one 4 x 4 block per pose. Everything is written
as batched matrix products over all K poses at once (torch float64 on the CPU, thread count from
``field.set_torch_threads``):

- forward: ``a_l = h_{l-1} W_l^T + b_l``, ``h_l = s(a_l)``;
- reverse: ``da_l = s'(a_l) * dh_l``, ``dh_{l-1} = da_l W_l``;
- Hessian by forward-over-reverse with the 4 input directions as tangents: tangents ``Ta_l`` of the
  pre-activations and ``Tda_l`` of the adjoints, ``Tda_l = s''(a_l) Ta_l dh_l + s'(a_l) Tdh_l``;
  the block is ``Tdz Jz^T`` plus the encoding's own curvature contracted with the adjoint ``dz``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from field.activations import Activation
from field.model import CollisionField


@dataclass(frozen=True)
class FrozenField:
    """float64 copy of a field's weights and normalisation (independent of later training)."""

    act: Activation
    centre: tuple[float, float, float]
    scale: tuple[float, float, float]
    dynamic: bool
    harmonics: torch.Tensor  # (H,)
    fourier: torch.Tensor | None  # (m, 2)
    weights: tuple[torch.Tensor, ...]  # each (out, in)
    biases: tuple[torch.Tensor, ...]  # each (out,)
    w_out: torch.Tensor  # (n_last,)
    b_out: float

    @property
    def n_harmonics(self) -> int:
        return int(self.harmonics.shape[0])

    @property
    def n_fourier(self) -> int:
        return 0 if self.fourier is None else int(self.fourier.shape[0])


def freeze(model: CollisionField) -> FrozenField:
    """Detach the model's parameters into a float64 :class:`FrozenField`."""

    def f64(t):
        return t.detach().to(torch.float64).clone()

    return FrozenField(
        act=model.act,
        centre=tuple(float(c) for c in model.centre),
        scale=tuple(float(s) for s in model.scale),
        dynamic=model.dynamic,
        harmonics=f64(model.harmonics),
        fourier=None if model.fourier is None else f64(model.fourier.weight),
        weights=tuple(f64(lin.weight) for lin in model.layers),
        biases=tuple(f64(lin.bias) for lin in model.layers),
        w_out=f64(model.out.weight[0]),
        b_out=float(model.out.bias.detach()[0]),
    )


def _encode(ff: FrozenField, p: torch.Tensor, with_jac: bool):
    """Features z (K, nz) and, if asked, their input tangents Tz (K, 4, nz) and pieces for curvature."""
    k = p.shape[0]
    u = (p[:, 0] - ff.centre[0]) * ff.scale[0]
    v = (p[:, 1] - ff.centre[1]) * ff.scale[1]
    cols = [u[:, None], v[:, None]]
    if ff.dynamic:
        cols.append(((p[:, 3] - ff.centre[2]) * ff.scale[2])[:, None])
    ht = p[:, 2:3] * ff.harmonics
    cos_h, sin_h = torch.cos(ht), torch.sin(ht)
    cols += [cos_h, sin_h]
    sin_s = cos_s = None
    if ff.fourier is not None:
        s = torch.stack([u, v], dim=1) @ ff.fourier.T
        sin_s, cos_s = torch.sin(s), torch.cos(s)
        cols += [sin_s, cos_s]
    z = torch.cat(cols, dim=1)
    if not with_jac:
        return z, None, None
    nz = z.shape[1]
    tz = torch.zeros(k, 4, nz, dtype=p.dtype)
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
        bx = ff.fourier[:, 0] * ff.scale[0]
        by = ff.fourier[:, 1] * ff.scale[1]
        tz[:, 0, f0 : f0 + m] = cos_s * bx
        tz[:, 1, f0 : f0 + m] = cos_s * by
        tz[:, 0, f0 + m :] = -sin_s * bx
        tz[:, 1, f0 + m :] = -sin_s * by
    return z, tz, (c0, cos_h, sin_h, sin_s, cos_s)


def _encoding_curvature(ff: FrozenField, dz: torch.Tensor, pieces) -> torch.Tensor:
    """sum_j dz_j * Hessian(z_j) wrt the pose, (K, 4, 4); only theta-theta and the (x, y) block."""
    c0, cos_h, sin_h, sin_s, cos_s = pieces
    nh = ff.n_harmonics
    h2 = ff.harmonics**2
    out = torch.zeros(dz.shape[0], 4, 4, dtype=dz.dtype)
    out[:, 2, 2] = -((dz[:, c0 : c0 + nh] * cos_h + dz[:, c0 + nh : c0 + 2 * nh] * sin_h) @ h2)
    if ff.fourier is not None:
        f0, m = c0 + 2 * nh, ff.n_fourier
        g = -(dz[:, f0 : f0 + m] * sin_s + dz[:, f0 + m :] * cos_s)
        bx = ff.fourier[:, 0] * ff.scale[0]
        by = ff.fourier[:, 1] * ff.scale[1]
        out[:, 0, 0] = g @ (bx * bx)
        out[:, 1, 1] = g @ (by * by)
        out[:, 0, 1] = out[:, 1, 0] = g @ (bx * by)
    return out


def evaluate(ff: FrozenField, poses, order: int = 0):
    """Logits and derivatives of a frozen field at ``(K, 4)`` poses (numpy or tensor, float64).

    Returns ``(value (K,),)`` for order 0, ``(value, grad (K, 4))`` for 1 and
    ``(value, grad, hess (K, 4, 4))`` for 2, all float64 torch tensors.
    """
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order}")
    p = torch.as_tensor(poses, dtype=torch.float64)
    with torch.no_grad():
        z, tz, pieces = _encode(ff, p, with_jac=order > 0)
        pre, d1s, d2s = [], [], []
        h = z
        for w, b in zip(ff.weights, ff.biases, strict=True):
            a = torch.addmm(b, h, w.T)
            h, d1, d2 = ff.act.derivs(a)
            pre.append(a)
            d1s.append(d1)
            d2s.append(d2)
        value = h @ ff.w_out + ff.b_out
        if order == 0:
            return (value,)
        dh = ff.w_out.expand(p.shape[0], -1)
        dhs = []
        for w, d1 in zip(reversed(ff.weights), reversed(d1s), strict=True):
            dhs.append(dh)
            dh = (d1 * dh) @ w
        dhs.reverse()  # dhs[l]: adjoint of the output of layer l
        dz = dh
        grad = torch.einsum("kaj,kj->ka", tz, dz)
        if order == 1:
            return value, grad
        hess = _encoding_curvature(ff, dz, pieces)
        if not ff.act.zero_curvature:
            hess = hess + _network_curvature(ff, tz, d1s, d2s, dhs)
        return value, grad, hess


def _network_curvature(ff, tz, d1s, d2s, dhs) -> torch.Tensor:
    """Tdz Jz^T: the network's own second-order part of the per-pose Hessian, (K, 4, 4)."""
    ta = tz @ ff.weights[0].T  # (K, 4, n1)
    tas = []
    for i, d1 in enumerate(d1s):
        tas.append(ta)
        if i + 1 < len(d1s):
            ta = (d1[:, None, :] * ta) @ ff.weights[i + 1].T
    tdh = None  # the output adjoint w_out is constant, so its tangent is zero
    for i in reversed(range(len(d1s))):
        tda = d2s[i][:, None, :] * tas[i] * dhs[i][:, None, :]
        if tdh is not None:
            tda = tda + d1s[i][:, None, :] * tdh
        tdh = tda @ ff.weights[i]
    return tdh @ tz.transpose(1, 2)
