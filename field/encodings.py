"""Input encodings of the reusable fields: torch (training) and frozen float64 (both exports).

An encoding maps a sample of ``n_in`` inputs to ``n_features`` network inputs. Its frozen copy
(:meth:`Encoding.freeze`) gives what the fast export needs: the features, their input tangents
``(K, n_in, n_features)`` and the contraction ``sum_j dz_j Hess(z_j)`` ``(K, n_in, n_in)`` with a
feature adjoint ``dz``; and what the plain export needs, a CasADi expression of the features.

- :class:`PairEncoding`: the ego's pose in an obstacle's frame and both rectangles' sizes,
  encoded so that the field is exactly invariant under the rectangles' symmetries.
- :class:`FourierMapEncoding`: a static map's ``(x, y, theta)`` with Fourier features on (x, y).
- :class:`GridMapEncoding`: a static map's ``(x, y, theta)`` with features interpolated from a
  learned grid (cubic B-spline, so twice continuously differentiable).

The first two are written once against :mod:`field.jet`'s op namespaces; the grid is hand-written
(a B-spline is a gather of 16 control points, which the op namespaces do not express).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import torch
from torch import nn

from field import compiled, grid_kernel
from field.jet import CasadiOps, JetOps, TorchOps, jet_inputs


class NumpyOps(TorchOps):
    """Plain float64 numpy ``(K, n)`` arrays (the value-only pass of the fast export)."""

    def __init__(self):
        super().__init__(torch.float64)

    def const(self, values):
        return np.asarray(values, dtype=np.float64).reshape(1, -1)

    def cat(self, parts):
        return np.concatenate(parts, axis=1)

    def linear(self, x, w):
        return x @ np.asarray(w).T

    def sin(self, x):
        return np.sin(x)

    def cos(self, x):
        return np.cos(x)

    def tanh(self, x):
        return np.tanh(x)

    def sqrt(self, x):
        return np.sqrt(x)


def _check_inputs(x, n_in: int, names: tuple[str, ...]):
    if x.ndim != 2 or x.shape[1] != n_in:
        raise ValueError(
            f"inputs must have shape (K, {n_in}) with columns {', '.join(names)}; got {tuple(x.shape)}"
        )


class Encoding(nn.Module):
    """Base of the encodings: ``forward (K, n_in) -> (K, n_features)``, :meth:`freeze`, config."""

    kind: str = ""
    input_names: tuple[str, ...] = ()

    @property
    def n_in(self) -> int:
        return len(self.input_names)

    @property
    def n_features(self) -> int:
        raise NotImplementedError

    @property
    def config(self) -> dict[str, Any]:
        """JSON-able constructor arguments (``ENCODINGS[kind](**config)`` rebuilds it)."""
        raise NotImplementedError

    def input_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` of the inputs the encoding is meant for (parity checks sample there)."""
        raise NotImplementedError

    def freeze(self, n_var: int | None = None) -> FrozenEncoding:
        """float64 copy; ``n_var``: derivatives with respect to the first n_var inputs only."""
        raise NotImplementedError


class FrozenEncoding:
    """float64 encoding for the exports (see the module docstring for shapes).

    ``n_var`` (<= n_in): derivatives are taken with respect to the first n_var inputs only (the
    others are treated as constants); tangents are then ``(K, n_var, nz)`` and curvatures
    ``(K, n_var, n_var)``.
    """

    n_in: int
    n_features: int
    n_var: int

    def encode(self, x: np.ndarray, with_jac: bool) -> tuple[np.ndarray, np.ndarray | None, Any]:
        """``z (K, nz)``, tangents ``(K, n_var, nz)`` (or None) and what :meth:`curvature` needs."""
        raise NotImplementedError

    def curvature(self, dz: np.ndarray, pieces) -> np.ndarray:
        """``sum_j dz[:, j] * Hess(z_j)`` of each sample, ``(K, n_var, n_var)``."""
        raise NotImplementedError

    def casadi(self, xmat: ca.MX) -> ca.MX:
        """Features ``(nz x k)`` of an ``(n_in x k)`` MX matrix of samples."""
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------
# encodings written once against the op namespaces


class _OpsEncoding(Encoding):
    """An encoding given by :meth:`features` ``(ops, x, params) -> features``."""

    def params(self) -> dict[str, Any]:
        """Learnable or fixed arrays the formula reads (torch tensors in training)."""
        return {}

    def features(self, ops, x, params):
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_inputs(x, self.n_in, self.input_names)
        dtype = next(iter(self.parameters()), torch.zeros((), dtype=x.dtype)).dtype
        return self.features(TorchOps(dtype), x.to(dtype), self.params())

    def freeze(self, n_var: int | None = None) -> FrozenEncoding:
        params = {
            k: np.array(v.detach().cpu().numpy(), dtype=np.float64) if torch.is_tensor(v) else v
            for k, v in self.params().items()
        }
        return _FrozenOps(self.features, params, self.n_in, self.n_features, _n_var(n_var, self.n_in))


#: batches of at most this many samples get their derivatives from CasADi's SX virtual machine (about
#: 17 us a sample) instead of the numpy jets (about 1.8 ms for any batch up to a hundred samples, most
#: of it per numpy operation, then about 4 us a sample): the pair encoding, 10 / 30 / 100 samples
#: took 0.19 / 0.53 / 1.7 ms against 1.8 / 1.9 / 2.3 ms
SX_BATCH_MAX = 96
#: the SX batches are padded to a multiple of this (one mapped CasADi function per padded size)
SX_BUCKET = 16


@dataclass(frozen=True)
class _FrozenOps(FrozenEncoding):
    formula: Any
    params: dict
    n_in: int
    n_features: int
    n_var: int

    def encode(self, x, with_jac):
        kernels = self._compiled()
        if kernels is not None:
            return self._compiled_encode(kernels, x, with_jac)
        if not with_jac:
            return self.formula(NumpyOps(), x, self.params), None, None
        if x.shape[0] <= SX_BATCH_MAX:
            return self._sx_encode(x)
        jet = self.formula(JetOps(), jet_inputs(x, self.n_var), self.params)
        g, h = jet.full(self.n_var)
        return jet.v, np.ascontiguousarray(np.swapaxes(g, 1, 2)), h

    def __getstate__(self):
        # the CasADi functions of _sx_encode are rebuilt on demand, not pickled
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_sx")}

    def _sx_functions(self) -> dict:
        """Per batch size, the formula's features, Jacobian and Hessian as one mapped SX Function."""
        if "_sx_cache" not in self.__dict__:
            xs = ca.SX.sym("x", self.n_in)
            z = self.formula(CasadiOps(), xs, self.params)
            v = xs[: self.n_var]
            jac = ca.jacobian(z, v)
            hess = ca.jacobian(ca.vec(jac), v)
            one = ca.Function("encoding_derivatives", [xs], [z, ca.densify(jac), ca.densify(hess)])
            value = ca.Function("encoding_features", [xs], [z])
            self.__dict__["_sx_cache"] = {"one": one, "value": value}
        return self.__dict__["_sx_cache"]

    def _compiled(self):
        """The features alone and with derivatives as compiled batch functions (``field.compiled``),
        or None where compiled code is off or cannot be built (then the jets and the SX machine serve)."""
        if not compiled.enabled():
            return None
        if "_sx_compiled" not in self.__dict__:
            fns = self._sx_functions()
            value, derivs = compiled.batch_function(fns["value"]), compiled.batch_function(fns["one"])
            self.__dict__["_sx_compiled"] = None if value is None or derivs is None else (value, derivs)
        return self.__dict__["_sx_compiled"]

    def _compiled_encode(self, kernels, x, with_jac):
        """:meth:`encode` by the compiled functions: the same expression graph as the SX path, in C."""
        n, d, nz = x.shape[0], self.n_var, self.n_features
        if not with_jac:
            return kernels[0](x)[0], None, None
        z, jac, hess = kernels[1](x)
        # per sample, column-major: jac[f + nz a] (nz x d), hess[(f + nz a) + nz d b] (nz d x d)
        tz = jac.reshape(n, d, nz)
        pieces = hess.reshape(n, d, d, nz).transpose(0, 3, 2, 1)  # (n, nz, d, d): [i, f, a, b]
        return z, tz, pieces

    def _sx_encode(self, x: np.ndarray):
        """:meth:`encode` with derivatives from CasADi's SX virtual machine: for a few dozen samples several
        times faster than the jets, whose cost is mostly per numpy operation (see SX_BATCH_MAX)."""
        n, d, nz = x.shape[0], self.n_var, self.n_features
        size = -(-n // SX_BUCKET) * SX_BUCKET  # padded to a multiple of SX_BUCKET: few mapped functions
        cache = self._sx_functions()
        if size not in cache:
            cache[size] = cache["one"].map(size, "serial")
        xp = np.empty((size, x.shape[1]))
        xp[:n], xp[n:] = x, x[:1]
        z, jac, hess = (o.full() for o in cache[size](ca.DM(xp.T)))
        # jac: the samples' (nz x d) blocks side by side; hess: their (nz d x d) blocks, row f + nz a
        tz = np.ascontiguousarray(jac.reshape(nz, size, d)[:, :n].transpose(1, 2, 0))
        h = np.ascontiguousarray(hess.reshape(d, nz, size, d)[:, :, :n].transpose(2, 1, 0, 3))
        return np.ascontiguousarray(z[:, :n].T), tz, h

    def curvature(self, dz, pieces):
        return np.einsum("kn,knab->kab", dz, pieces)

    def casadi(self, xmat):
        xs = ca.MX.sym("x", self.n_in)
        one = ca.Function("encoding", [xs], [self.formula(CasadiOps(), xs, self.params)])
        return one.map(xmat.size2())(xmat)


def _n_var(n_var: int | None, n_in: int) -> int:
    if n_var is None:
        return n_in
    if isinstance(n_var, bool) or int(n_var) != n_var or not 1 <= n_var <= n_in:
        raise ValueError(f"the number of differentiated inputs must be in 1..{n_in}, got {n_var!r}")
    return int(n_var)


def _harmonics(ops, theta, mult: np.ndarray):
    ht = theta * ops.const(mult)
    return ops.cos(ht), ops.sin(ht)


def _interval(name: str, lo: float, hi: float) -> tuple[float, float]:
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"{name} must be a range (min, max) with 0 < min < max, got ({lo}, {hi})")
    return lo, hi


class PairEncoding(_OpsEncoding):
    """Ego pose in an obstacle's frame plus both sizes, invariant under the rectangles' symmetries.

    Inputs (m, m, rad, m, m, m, m): ``dx, dy`` the ego centre in the obstacle's centre frame (x along
    the obstacle's heading), ``dtheta`` ego heading minus obstacle heading, the obstacle's length and
    width, the ego's length and width. Overlap is unchanged when either rectangle turns by pi
    (``dtheta + pi``; both together negate ``dx, dy``) and under mirroring in the obstacle's axes
    (``(dx, -dy, -dtheta)``, ``(-dx, dy, -dtheta)``). The features are functions of the orbit only:

    - ``|dx|, |dy|`` and the ego-frame ``|ex|, |ey|`` (``ex = dx cos + dy sin``,
      ``ey = -dx sin + dy cos``), each as ``sqrt(q^2 + eps^2)`` (smooth, and a bijection of ``|q|``),
      then saturated as ``R tanh(s / R)`` so that far away the network sees what it saw at the
      edge of its training region (far poses stay free), divided by ``scale``;
    - ``cos(2 h dtheta)`` and ``sigma sin(2 h dtheta)`` for h = 1..H, ``sigma = dx dy / (|dx| |dy|)``
      smoothed (the sign of the quadrant; at ``dx = 0`` or ``dy = 0`` the true overlap is even in
      dtheta, which is what ``sigma = 0`` gives);
    - the four sizes normalised to [-1, 1] by their ranges;
    - optionally (``gaps``) smooth approximations g of the four separating-axis gaps
      (``|dx| - Lo/2 - support of the ego along the obstacle's x axis``, etc.) as
      ``tanh(g / gap_scale)``.

    Args:
        obstacle_length, obstacle_width, ego_length, ego_width: ranges (min, max), m, the field is
            trained for (normalisation and the parity box).
        eps: smoothing length of the absolute values, m.
        saturation: R, m.
        scale: length unit of the metric features, m.
        harmonics: H.
        gaps: add the separating-axis gap features.
        gap_scale: m, see above.
        support_smoothing: delta of the gap features' smoothed ``|cos|, |sin|`` (dimensionless):
            the smoothed support overestimates the exact one by at most ``delta * length / 2`` (at
            perpendicular or parallel headings), its curvature in dtheta there is about
            ``length / (2 delta)``.
        max_gap: (with ``gaps``) add the smooth maximum of the four gaps, in m, saturated as
            ``R tanh(m / R)`` with R = ``max_gap_saturation``: when the rectangles overlap the
            exact maximum gap is the signed distance (minus the penetration depth), when apart a
            lower bound of it, so a distance-like field has its target nearly as a feature. The
            smooth maximum of two is ``(a + b + sqrt((a - b)^2 + mu^2)) / 2``, mu =
            ``max_gap_smoothing`` m (it exceeds the maximum by at most mu / 2 per pair).
    """

    kind = "pair"
    input_names = ("dx", "dy", "dtheta", "obstacle_length", "obstacle_width", "ego_length", "ego_width")

    def __init__(
        self,
        obstacle_length=(0.5, 20.0),
        obstacle_width=(0.5, 3.5),
        ego_length=(2.0, 12.0),
        ego_width=(1.0, 3.5),
        eps: float = 0.25,
        saturation: float = 40.0,
        scale: float = 10.0,
        harmonics: int = 3,
        gaps: bool = True,
        support_smoothing: float = 0.05,
        gap_scale: float = 0.5,
        max_gap: bool = False,
        max_gap_smoothing: float = 0.05,
        max_gap_saturation: float = 4.0,
    ):
        super().__init__()
        self.ranges = {
            "obstacle_length": _interval("obstacle_length", *obstacle_length),
            "obstacle_width": _interval("obstacle_width", *obstacle_width),
            "ego_length": _interval("ego_length", *ego_length),
            "ego_width": _interval("ego_width", *ego_width),
        }
        for name, v in (
            ("eps", eps),
            ("saturation", saturation),
            ("scale", scale),
            ("support_smoothing", support_smoothing),
            ("gap_scale", gap_scale),
            ("max_gap_smoothing", max_gap_smoothing),
            ("max_gap_saturation", max_gap_saturation),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"PairEncoding {name} must be > 0, got {v}")
        if int(harmonics) < 1:
            raise ValueError(f"harmonics must be >= 1, got {harmonics}")
        self.eps, self.saturation, self.scale = float(eps), float(saturation), float(scale)
        self.harmonics, self.gaps = int(harmonics), bool(gaps)
        self.support_smoothing, self.gap_scale = float(support_smoothing), float(gap_scale)
        if max_gap and not gaps:
            raise ValueError("PairEncoding max_gap needs gaps=True")
        self.max_gap = bool(max_gap)
        self.max_gap_smoothing, self.max_gap_saturation = float(max_gap_smoothing), float(max_gap_saturation)

    @property
    def n_features(self) -> int:
        return 4 + 2 * self.harmonics + 4 + (4 if self.gaps else 0) + (1 if self.max_gap else 0)

    @property
    def config(self):
        return {
            **{k: list(v) for k, v in self.ranges.items()},
            "eps": self.eps,
            "saturation": self.saturation,
            "scale": self.scale,
            "harmonics": self.harmonics,
            "gaps": self.gaps,
            "support_smoothing": self.support_smoothing,
            "gap_scale": self.gap_scale,
            "max_gap": self.max_gap,
            "max_gap_smoothing": self.max_gap_smoothing,
            "max_gap_saturation": self.max_gap_saturation,
        }

    def input_box(self):
        reach = (
            max(self.ranges["obstacle_length"]) / 2
            + math.hypot(max(self.ranges["ego_length"]), max(self.ranges["ego_width"])) / 2
        )
        r = [self.ranges[k] for k in self.input_names[3:]]
        lo = np.array([-reach - 5, -reach - 5, -2 * math.pi] + [a for a, _ in r])
        hi = np.array([reach + 5, reach + 5, 2 * math.pi] + [b for _, b in r])
        return lo, hi

    def features(self, ops, x, params):
        dx, dy, th = ops.col(x, 0), ops.col(x, 1), ops.col(x, 2)
        sizes = [ops.col(x, i) for i in range(3, 7)]
        e2, big_r, inv = self.eps**2, self.saturation, 1 / self.scale
        c, s = ops.cos(th), ops.sin(th)
        ex, ey = dx * c + dy * s, dy * c - dx * s
        absx, absy, absex, absey = (ops.sqrt(q * q + e2) for q in (dx, dy, ex, ey))
        sat = [ops.tanh(q * (1 / big_r)) * (big_r * inv) for q in (absx, absy, absex, absey)]
        sigma = dx * dy / (absx * absy)
        cos_h, sin_h = _harmonics(ops, th, 2.0 * np.arange(1, self.harmonics + 1))
        parts = sat + [cos_h, sin_h * sigma]
        for q, name in zip(sizes, self.input_names[3:], strict=True):
            lo, hi = self.ranges[name]
            parts.append((q - 0.5 * (lo + hi)) * (2 / (hi - lo)))
        if self.gaps:
            lo_, wo, le, we = sizes
            # support of one rectangle's half-extents (a, b) along the other's axis, a |c| + b |s|,
            # with |q| smoothed as sqrt(q^2 + delta^2): the exact one has kinks
            d2 = self.support_smoothing**2
            ac, as_ = ops.sqrt(c * c + d2), ops.sqrt(s * s + d2)
            sup_e_x = (le * ac + we * as_) * 0.5
            sup_e_y = (le * as_ + we * ac) * 0.5
            sup_o_x = (lo_ * ac + wo * as_) * 0.5
            sup_o_y = (lo_ * as_ + wo * ac) * 0.5
            gaps = [
                absx - lo_ * 0.5 - sup_e_x,
                absy - wo * 0.5 - sup_e_y,
                absex - le * 0.5 - sup_o_x,
                absey - we * 0.5 - sup_o_y,
            ]
            # tanh(g / gap_scale) keeps the order of the gaps, so the sign of their maximum (the
            # exact answer up to the smoothing) is unchanged, and is steep where it matters
            parts += [ops.tanh(g * (1 / self.gap_scale)) for g in gaps]
            if self.max_gap:
                mu2, big = self.max_gap_smoothing**2, self.max_gap_saturation

                def smax(a, b):
                    return (a + b + ops.sqrt((a - b) * (a - b) + mu2)) * 0.5

                m = smax(smax(gaps[0], gaps[1]), smax(gaps[2], gaps[3]))
                parts.append(ops.tanh(m * (1 / big)) * big)
        return ops.cat(parts)


def _check_bounds(bounds) -> tuple[float, float, float, float]:
    b = tuple(float(v) for v in bounds)
    if len(b) != 4 or not all(math.isfinite(v) for v in b) or not (b[2] > b[0] and b[3] > b[1]):
        raise ValueError(f"bounds must be finite (xmin, ymin, xmax, ymax) with max > min, got {bounds}")
    return b


def _theta_multipliers(harmonics: int, period: float) -> np.ndarray:
    if int(harmonics) < 1:
        raise ValueError(f"theta_harmonics must be >= 1, got {harmonics}")
    if not (math.isclose(period, math.pi) or math.isclose(period, 2 * math.pi)):
        raise ValueError(f"theta_period must be pi or 2 pi, got {period}")
    return (2 * math.pi / period) * np.arange(1, int(harmonics) + 1, dtype=np.float64)


class FourierMapEncoding(_OpsEncoding):
    """``(x, y, theta)`` -> ``[u, v, cos(m theta), sin(m theta), sin(B q), cos(B q)]``, q = (u, v).

    ``u, v`` are x, y normalised to [-1, 1] by ``bounds``; ``m`` the harmonics of ``theta_period``
    (pi for a footprint that is symmetric under a half turn, as a centred rectangle is); B a
    learnable ``(fourier_features, 2)`` matrix initialised N(0, fourier_scale^2) per entry.
    """

    kind = "map_fourier"
    input_names = ("x", "y", "theta")

    def __init__(
        self,
        bounds=(0.0, 0.0, 100.0, 100.0),
        fourier_features: int = 64,
        fourier_scale: float = 16.0,
        theta_harmonics: int = 4,
        theta_period: float = math.pi,
        seed: int = 0,
    ):
        super().__init__()
        self.bounds = _check_bounds(bounds)
        self.mult = _theta_multipliers(theta_harmonics, float(theta_period))
        if int(fourier_features) < 1:
            raise ValueError(f"fourier_features must be >= 1, got {fourier_features}")
        self._cfg = {
            "bounds": list(self.bounds),
            "fourier_features": int(fourier_features),
            "fourier_scale": float(fourier_scale),
            "theta_harmonics": int(theta_harmonics),
            "theta_period": float(theta_period),
            "seed": int(seed),
        }
        gen = torch.Generator().manual_seed(int(seed))
        self.B = nn.Parameter(torch.randn(int(fourier_features), 2, generator=gen) * float(fourier_scale))

    @property
    def n_features(self):
        return 2 + 2 * self.mult.size + 2 * self.B.shape[0]

    @property
    def config(self):
        return dict(self._cfg)

    def input_box(self):
        b = self.bounds
        return np.array([b[0], b[1], -2 * math.pi]), np.array([b[2], b[3], 2 * math.pi])

    def params(self):
        return {"B": self.B}

    def features(self, ops, x, params):
        b = self.bounds
        u = (ops.col(x, 0) - 0.5 * (b[0] + b[2])) * (2 / (b[2] - b[0]))
        v = (ops.col(x, 1) - 0.5 * (b[1] + b[3])) * (2 / (b[3] - b[1]))
        cos_h, sin_h = _harmonics(ops, ops.col(x, 2), self.mult)
        s = ops.linear(ops.cat([u, v]), params["B"])
        return ops.cat([u, v, cos_h, sin_h, ops.sin(s), ops.cos(s)])


# ---------------------------------------------------------------------------------------------
# B-spline feature grid


def _bspline_weights(s: np.ndarray):
    """Uniform cubic B-spline weights (K, 4) of the 4 control points of a cell, and their first and
    second derivatives with respect to the local coordinate ``s`` in [0, 1]."""
    s2, s3 = s * s, s * s * s
    w = np.stack([(1 - s) ** 3, 3 * s3 - 6 * s2 + 4, -3 * s3 + 3 * s2 + 3 * s + 1, s3], axis=1) / 6
    d1 = np.stack([-((1 - s) ** 2), 3 * s2 - 4 * s, -3 * s2 + 2 * s + 1, s2], axis=1) / 2
    d2 = np.stack([1 - s, 3 * s - 2, 1 - 3 * s, s], axis=1)
    return w, d1, d2


def _torch_bspline_weights(s: torch.Tensor) -> torch.Tensor:
    s2, s3 = s * s, s * s * s
    return torch.stack([(1 - s) ** 3, 3 * s3 - 6 * s2 + 4, -3 * s3 + 3 * s2 + 3 * s + 1, s3], dim=1) / 6


class GridMapEncoding(Encoding):
    """``(x, y, theta)`` -> ``[g(x, y) (channels), cos(m theta), sin(m theta)]``.

    ``g`` is a uniform cubic B-spline over ``bounds`` with control-point spacing ``spacing`` (m) and
    ``channels`` learned values per control point (so it is C2 in (x, y): exact Hessians exist).
    Outside ``bounds`` (x, y) are clamped to them, so the features are constant there. Control
    points: ``n + 3`` per axis for ``n = ceil(extent / spacing)`` cells.
    """

    kind = "map_grid"
    input_names = ("x", "y", "theta")

    def __init__(
        self,
        bounds=(0.0, 0.0, 100.0, 100.0),
        spacing: float = 1.0,
        channels: int = 8,
        theta_harmonics: int = 4,
        theta_period: float = math.pi,
        init_std: float = 0.1,
        seed: int = 0,
    ):
        super().__init__()
        self.bounds = _check_bounds(bounds)
        if not (math.isfinite(spacing) and spacing > 0) or int(channels) < 1:
            raise ValueError(f"spacing must be > 0 m and channels >= 1, got {spacing}, {channels}")
        self.mult = _theta_multipliers(theta_harmonics, float(theta_period))
        self.h = float(spacing)
        self.cells = (
            math.ceil((self.bounds[2] - self.bounds[0]) / self.h - 1e-9),
            math.ceil((self.bounds[3] - self.bounds[1]) / self.h - 1e-9),
        )
        self.nodes = (self.cells[0] + 3, self.cells[1] + 3)
        self._cfg = {
            "bounds": list(self.bounds),
            "spacing": self.h,
            "channels": int(channels),
            "theta_harmonics": int(theta_harmonics),
            "theta_period": float(theta_period),
            "init_std": float(init_std),
            "seed": int(seed),
        }
        gen = torch.Generator().manual_seed(int(seed))
        n = self.nodes[0] * self.nodes[1]
        # control points flattened as ix * ny + iy
        self.grid = nn.Parameter(torch.randn(n, int(channels), generator=gen) * float(init_std))

    @property
    def channels(self) -> int:
        return int(self.grid.shape[1])

    @property
    def n_features(self):
        return self.channels + 2 * self.mult.size

    @property
    def config(self):
        return dict(self._cfg)

    def input_box(self):
        b = self.bounds
        return np.array([b[0], b[1], -2 * math.pi]), np.array([b[2], b[3], 2 * math.pi])

    def _cell(self, coord, lo, n):
        """Cell index in [0, n - 1] and local coordinate in [0, 1] (torch or numpy)."""
        lib = torch if torch.is_tensor(coord) else np
        g = lib.clip((coord - lo) / self.h, 0.0, float(n))
        i = lib.clip(lib.floor(g), 0, n - 1)
        return i, g - i

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_inputs(x, self.n_in, self.input_names)
        x = x.to(self.grid.dtype)
        ix, sx = self._cell(x[:, 0], self.bounds[0], self.cells[0])
        iy, sy = self._cell(x[:, 1], self.bounds[1], self.cells[1])
        wx, wy = _torch_bspline_weights(sx), _torch_bspline_weights(sy)
        off = torch.arange(4)
        idx = (ix.long()[:, None, None] + off[None, :, None]) * self.nodes[1] + (
            iy.long()[:, None, None] + off
        )
        w = (wx[:, :, None] * wy[:, None, :]).reshape(-1, 16, 1)
        g = (self.grid[idx.reshape(-1, 16)] * w).sum(dim=1)
        ht = x[:, 2:3] * torch.as_tensor(self.mult, dtype=x.dtype)
        return torch.cat([g, torch.cos(ht), torch.sin(ht)], dim=1)

    def freeze(self, n_var: int | None = None):
        if _n_var(n_var, 3) != 3:
            raise ValueError("a grid map encoding is differentiated with respect to all of x, y, theta")
        grid = np.array(self.grid.detach().cpu().numpy(), dtype=np.float64)
        return _FrozenGrid(self.bounds, self.h, self.cells, self.nodes, grid, self.mult)


@dataclass(frozen=True)
class _FrozenGrid(FrozenEncoding):
    bounds: tuple
    h: float
    cells: tuple[int, int]
    nodes: tuple[int, int]
    grid: np.ndarray  # (nx * ny, C)
    mult: np.ndarray  # (H,)

    n_in = 3
    n_var = 3

    @property
    def n_features(self):
        return self.grid.shape[1] + 2 * self.mult.size

    def _cell(self, coord, lo, n):
        g = (coord - lo) / self.h
        inside = (g >= 0) & (g <= n)  # the clamp makes the derivative zero outside
        g = np.clip(g, 0.0, float(n))
        i = np.clip(np.floor(g), 0, n - 1)
        return i.astype(np.int64), g - i, inside

    def _gather(self, x):
        ix, sx, in_x = self._cell(x[:, 0], self.bounds[0], self.cells[0])
        iy, sy, in_y = self._cell(x[:, 1], self.bounds[1], self.cells[1])
        off = np.arange(4)
        idx = (ix[:, None, None] + off[None, :, None]) * self.nodes[1] + (iy[:, None, None] + off)
        return self.grid[idx.reshape(-1, 16)].reshape(-1, 4, 4, self.grid.shape[1]), sx, sy, in_x, in_y

    def _spline(self, x, with_jac):
        """g(x, y) (K, C) and, with_jac, its derivatives in the cell-local coordinates (gx, gy, gxx,
        gxy, gyy) and the inside-the-bounds flags: by the compiled kernel (``field.grid_kernel``)
        where it is available, else by numpy (the same sums)."""
        if grid_kernel.available():
            out, inside = grid_kernel.grid_encode(
                x, self.grid, self.nodes[1], self.bounds[0], self.bounds[1], self.h, self.cells,
                int(with_jac),
            )
            if not with_jac:
                return out, None, None
            return out[:, 0], np.moveaxis(out[:, 1:], 1, 0), (inside[:, 0], inside[:, 1])
        ctrl, sx, sy, in_x, in_y = self._gather(x)
        k, c = x.shape[0], self.grid.shape[1]
        ctrl = ctrl.reshape(k, 16, c)
        wx, dwx, d2wx = _bspline_weights(sx)
        wy, dwy, d2wy = _bspline_weights(sy)
        if not with_jac:
            return ((wx[:, :, None] * wy[:, None, :]).reshape(k, 1, 16) @ ctrl)[:, 0, :], None, None
        # the value and its five derivatives as one batched product of the tensor-product weights
        # (K, 6, 16) with the cell's control points (K, 16, C); separate einsums cost 6x more
        ax = np.stack([wx, dwx, wx, d2wx, dwx, wx], axis=1)  # (K, 6, 4)
        ay = np.stack([wy, wy, dwy, wy, dwy, d2wy], axis=1)
        weights = (ax[..., :, None] * ay[..., None, :]).reshape(k, 6, 16)
        g, *rest = np.moveaxis(weights @ ctrl, 1, 0)
        return g, rest, (in_x, in_y)

    def encode(self, x, with_jac):
        k, c = x.shape[0], self.grid.shape[1]
        ht = x[:, 2:3] * self.mult
        cos_h, sin_h = np.cos(ht), np.sin(ht)
        g, rest, flags = self._spline(x, with_jac)
        if not with_jac:
            return np.concatenate([g, cos_h, sin_h], axis=1), None, None
        gx, gy, hxx, hxy, hyy = rest
        in_x, in_y = flags
        z = np.concatenate([g, cos_h, sin_h], axis=1)
        # d/dx = (1 / h) d/ds inside the bounds, 0 outside (clamped)
        fx, fy = (in_x / self.h)[:, None], (in_y / self.h)[:, None]
        nh = self.mult.size
        tz = np.zeros((k, 3, z.shape[1]))
        tz[:, 0, :c], tz[:, 1, :c] = gx * fx, gy * fy
        tz[:, 2, c : c + nh] = -self.mult * sin_h
        tz[:, 2, c + nh :] = self.mult * cos_h
        return z, tz, (hxx * (fx * fx), hxy * (fx * fy), hyy * (fy * fy), cos_h, sin_h)

    def curvature(self, dz, pieces):
        hxx, hxy, hyy, cos_h, sin_h = pieces
        c, nh = self.grid.shape[1], self.mult.size
        out = np.zeros((dz.shape[0], 3, 3))
        g = dz[:, :c]
        out[:, 0, 0] = np.einsum("kc,kc->k", g, hxx)
        out[:, 0, 1] = out[:, 1, 0] = np.einsum("kc,kc->k", g, hxy)
        out[:, 1, 1] = np.einsum("kc,kc->k", g, hyy)
        m2 = self.mult**2
        out[:, 2, 2] = -((dz[:, c : c + nh] * cos_h + dz[:, c + nh :] * sin_h) @ m2)
        return out

    def casadi(self, xmat):
        xmin, ymin, xmax, ymax = self.bounds
        nx, ny = self.nodes
        c = self.grid.shape[1]
        knots = [
            [xmin + (j - 3) * self.h for j in range(nx + 4)],
            [ymin + (j - 3) * self.h for j in range(ny + 4)],
        ]
        # CasADi's order: value index fastest, then x, then y; ours is (ix * ny + iy, c)
        coeffs = self.grid.reshape(nx, ny, c).transpose(1, 0, 2).ravel()
        spline = ca.Function.bspline("grid", knots, coeffs.tolist(), [3, 3], c, {})
        k = xmat.size2()
        px = ca.fmin(ca.fmax(xmat[0, :], xmin), xmin + self.cells[0] * self.h)
        py = ca.fmin(ca.fmax(xmat[1, :], ymin), ymin + self.cells[1] * self.h)
        g = spline.map(k)(ca.vertcat(px, py))
        ht = ca.mtimes(ca.DM(self.mult), xmat[2, :])
        return ca.vertcat(g, ca.cos(ht), ca.sin(ht))


ENCODINGS: dict[str, type[Encoding]] = {
    PairEncoding.kind: PairEncoding,
    FourierMapEncoding.kind: FourierMapEncoding,
    GridMapEncoding.kind: GridMapEncoding,
}


def encoding_from_config(kind: str, config: dict) -> Encoding:
    """Rebuild an encoding from its ``kind`` and ``config``; ValueError for an unknown kind."""
    if kind not in ENCODINGS:
        raise ValueError(f"unknown encoding kind {kind!r}; choose one of {sorted(ENCODINGS)}")
    return ENCODINGS[kind](**config)
