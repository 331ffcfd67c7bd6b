"""Second-order forward-mode jets in numpy, and one small op namespace per backend.

An input encoding written once against an :class:`Ops` namespace runs on three backends:

- torch (training): values ``(K, n)`` tensors;
- :class:`Jet` (the fast export's numerics): value ``(K, n)``, gradient and Hessian of every
  feature with respect to the inputs of its sample it depends on, float64;
- CasADi (the plain export): one sample at a time, values ``(n x 1)`` MX column vectors.

Samples never mix, so a jet's derivatives are per sample. Constants broadcast along the feature
axis: a ``(K, 1)`` value times a constant row of length n gives ``(K, n)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
import torch


class Jet:
    """Value, gradient and Hessian of ``n`` features of each of ``K`` samples.

    Derivatives are kept only with respect to the inputs ``idx`` the features depend on (sorted
    input indices, m of the sample's d inputs): ``g (K, n, m)``, ``h (K, n, m, m)``. Most
    intermediate quantities of an encoding depend on a few inputs, which keeps the Hessian arrays
    small; :meth:`full` expands to all d inputs.
    """

    __slots__ = ("v", "g", "h", "idx")
    __array_ufunc__ = None  # ``ndarray op Jet`` defers to Jet's reflected operators

    def __init__(self, v: np.ndarray, g: np.ndarray, h: np.ndarray, idx: tuple[int, ...]):
        self.v, self.g, self.h, self.idx = v, g, h, idx

    @staticmethod
    def variable(x: np.ndarray, i: int) -> Jet:
        """Input column ``i`` of ``x (K, d)`` as a ``(K, 1)`` jet."""
        k = x.shape[0]
        return Jet(x[:, i : i + 1].copy(), np.ones((k, 1, 1)), np.zeros((k, 1, 1, 1)), (i,))

    def on(self, idx: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Gradient and Hessian with respect to the inputs ``idx`` (a superset of ``self.idx``)."""
        if idx == self.idx:
            return self.g, self.h
        k, n = self.v.shape
        g = np.zeros((k, n, len(idx)))
        h = np.zeros((k, n, len(idx), len(idx)))
        if self.idx:
            pos = np.array([idx.index(i) for i in self.idx], dtype=np.int64)
            g[:, :, pos] = self.g
            h[:, :, pos[:, None], pos[None, :]] = self.h
        return g, h

    def full(self, d: int) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ``(K, n, d)`` and Hessian ``(K, n, d, d)`` with respect to all d inputs."""
        return self.on(tuple(range(d)))

    # -- arithmetic ---------------------------------------------------------------------------
    def __add__(self, o):
        if isinstance(o, Jet):
            idx = _union(self.idx, o.idx)
            (ga, ha), (gb, hb) = self.on(idx), o.on(idx)
            return Jet(self.v + o.v, ga + gb, ha + hb, idx)
        v = self.v + o
        if v.shape == self.v.shape:
            return Jet(v, self.g, self.h, self.idx)
        return Jet(
            v,
            np.broadcast_to(self.g, v.shape + self.g.shape[-1:]),
            np.broadcast_to(self.h, v.shape + self.h.shape[-2:]),
            self.idx,
        )

    __radd__ = __add__

    def __neg__(self):
        return Jet(-self.v, -self.g, -self.h, self.idx)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, Jet):
            idx = _union(self.idx, o.idx)
            (ga, ha), (gb, hb) = self.on(idx), o.on(idx)
            cross = ga[..., :, None] * gb[..., None, :]
            h = ha * o.v[..., None, None] + hb * self.v[..., None, None] + cross + np.swapaxes(cross, -1, -2)
            return Jet(self.v * o.v, ga * o.v[..., None] + gb * self.v[..., None], h, idx)
        c = np.asarray(o, dtype=np.float64)
        return Jet(self.v * c, self.g * c[..., None], self.h * c[..., None, None], self.idx)

    __rmul__ = __mul__

    def __truediv__(self, o):
        if isinstance(o, Jet):
            return self * o.reciprocal()
        return self * (1.0 / np.asarray(o, dtype=np.float64))

    def __rtruediv__(self, o):
        return self.reciprocal() * o

    def reciprocal(self) -> Jet:
        return self.apply(lambda y: (1 / y, -1 / y**2, 2 / y**3))

    # -- element-wise functions ---------------------------------------------------------------
    def apply(self, fn) -> Jet:
        """``f`` applied element-wise; ``fn(v) -> (f(v), f'(v), f''(v))``."""
        f0, f1, f2 = fn(self.v)
        g = self.g * f1[..., None]
        h = self.h * f1[..., None, None] + (f2[..., None, None] * self.g[..., :, None]) * self.g[..., None, :]
        return Jet(f0, g, h, self.idx)

    def linear(self, w: np.ndarray) -> Jet:
        """Per-sample ``w @ features`` for ``w (m, n)``: a ``(K, m)`` jet."""
        return Jet(
            self.v @ w.T, np.einsum("knd,mn->kmd", self.g, w), np.einsum("knab,mn->kmab", self.h, w), self.idx
        )


def _union(a: tuple[int, ...], b: tuple[int, ...]) -> tuple[int, ...]:
    return a if a == b else tuple(sorted(set(a) | set(b)))


def _sin(v):
    s = np.sin(v)
    return s, np.cos(v), -s


def _cos(v):
    c = np.cos(v)
    return c, -np.sin(v), -c


def _tanh(v):
    t = np.tanh(v)
    d1 = 1 - t * t
    return t, d1, -2 * t * d1


def _sqrt(v):
    r = np.sqrt(v)
    return r, 0.5 / r, -0.25 / (r * v)


class Ops:
    """The operations an encoding may use; one subclass per backend."""

    def col(self, x, i: int):
        raise NotImplementedError

    def const(self, values: Sequence[float] | np.ndarray):
        raise NotImplementedError

    def cat(self, parts: list):
        raise NotImplementedError

    def linear(self, x, w: np.ndarray | torch.Tensor):
        raise NotImplementedError

    def sin(self, x):
        raise NotImplementedError

    def cos(self, x):
        raise NotImplementedError

    def tanh(self, x):
        raise NotImplementedError

    def sqrt(self, x):
        raise NotImplementedError


class TorchOps(Ops):
    """Batched torch tensors ``(K, n)``; ``dtype`` of the constants (the model's)."""

    def __init__(self, dtype: torch.dtype):
        self.dtype = dtype

    def col(self, x, i):
        return x[:, i : i + 1]

    def const(self, values):
        return torch.as_tensor(np.asarray(values, dtype=np.float64), dtype=self.dtype).reshape(1, -1)

    def cat(self, parts):
        return torch.cat(parts, dim=1)

    def linear(self, x, w):
        return x @ w.T

    def sin(self, x):
        return torch.sin(x)

    def cos(self, x):
        return torch.cos(x)

    def tanh(self, x):
        return torch.tanh(x)

    def sqrt(self, x):
        return torch.sqrt(x)


def _as_jet(p, k: int) -> Jet:
    """A constant ``(K, n)`` array as a jet with no inputs."""
    if isinstance(p, Jet):
        return p
    v = np.broadcast_to(np.asarray(p, dtype=np.float64), (k, np.shape(p)[-1]))
    return Jet(v, np.zeros(v.shape + (0,)), np.zeros(v.shape + (0, 0)), ())


def _unary(x, jet_fn, np_fn):
    return x.apply(jet_fn) if isinstance(x, Jet) else np_fn(x)


class JetOps(Ops):
    """Batched float64 jets (see :class:`Jet`); inputs that are constants stay plain arrays."""

    def col(self, x, i):
        return x[i]

    def const(self, values):
        return np.asarray(values, dtype=np.float64).reshape(1, -1)

    def cat(self, parts):
        k = max(p.v.shape[0] if isinstance(p, Jet) else np.shape(p)[0] for p in parts)
        parts = [_as_jet(p, k) for p in parts]
        idx = tuple(sorted(set().union(*(p.idx for p in parts))))
        gh = [p.on(idx) for p in parts]
        return Jet(
            np.concatenate([p.v for p in parts], axis=1),
            np.concatenate([g for g, _ in gh], axis=1),
            np.concatenate([h for _, h in gh], axis=1),
            idx,
        )

    def linear(self, x, w):
        w = np.asarray(w, dtype=np.float64)
        return x.linear(w) if isinstance(x, Jet) else x @ w.T

    def sin(self, x):
        return _unary(x, _sin, np.sin)

    def cos(self, x):
        return _unary(x, _cos, np.cos)

    def tanh(self, x):
        return _unary(x, _tanh, np.tanh)

    def sqrt(self, x):
        return _unary(x, _sqrt, np.sqrt)


class CasadiOps(Ops):
    """One sample: a ``(d x 1)`` MX input, ``(n x 1)`` MX features."""

    def col(self, x, i):
        return x[i]

    def const(self, values):
        return ca.DM(np.asarray(values, dtype=np.float64).reshape(-1, 1))

    def cat(self, parts):
        return ca.vertcat(*parts)

    def linear(self, x, w):
        return ca.mtimes(ca.DM(np.asarray(w, dtype=np.float64)), x)

    def sin(self, x):
        return ca.sin(x)

    def cos(self, x):
        return ca.cos(x)

    def tanh(self, x):
        return ca.tanh(x)

    def sqrt(self, x):
        return ca.sqrt(x)


def jet_inputs(x: np.ndarray, n_var: int | None = None) -> list:
    """The columns of ``x (K, d)`` for :class:`JetOps` (``ops.col(inputs, i)``): the first ``n_var``
    (default all) as jets, the others as constant ``(K, 1)`` arrays (no derivatives carried)."""
    n_var = x.shape[1] if n_var is None else n_var
    return [Jet.variable(x, i) if i < n_var else x[:, i : i + 1] for i in range(x.shape[1])]
