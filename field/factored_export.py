"""One CasADi callback for the whole factored collision field, with exact first and second derivatives.

``(P 4 x k, q) -> logits 1 x k (1 + M)``: the map field at every column of P (x, y, theta) plus an
offset, then, for each of M obstacle slots, the pair field at the column's pose in the obstacle's
frame at the column's time t, minus the slot's existence gate. Everything between P and the two
networks is written out by hand in numpy here (the obstacle pose, piecewise linear in t on the
obstacle grid; the relative pose; the gate), with the chain rule to second order, and the networks'
passes are :mod:`field.kernels`' (the fast export's numerics). It replaces an MX graph of two fast
exports, a mapped linear interpolant and the transform, which CasADi differentiated at every call
(``dnfomp_nlp.factored.field_function(form="mx")``), with the same values.

The parameters ``q`` (:class:`FactoredLayout`): ``q[0]`` the map logits' offset, then per slot the
obstacle's poses at the grid (L x 3: x, y, unwrapped heading; pose-major), its length and width (m)
and its existence interval ``[t_start, t_end]`` (s). Logit ``g k + i`` is group g (0: map, m + 1:
slot m) at column i. A slot's logit is ``F_pair(dx, dy, dtheta, length, width, ego_length,
ego_width) - depth (1 - window(t))``, ``window = sigmoid(b (t - t_start)) sigmoid(b (t_end - t))``.

Derivatives are taken with respect to P only: the parameters q are declared constant (structurally
zero derivatives), as the pair export with ``n_var=3`` already declared the sizes. Each logit depends
on one column of P, so its gradient is a 4-vector (3 for the map group: no t) and its Hessian a 4 x 4
block. Three ways to get second derivatives:

- the value callback's Jacobian callback has a Jacobian too (CasADi's ``(m 4k) x 4k`` layout), so
  ``ca.hessian`` of any expression of the logits works as with a fast export;
- ``fun.field_hessian``: ``(P, q, a (m x 1), b (m x 1)) -> H (4k x 4k)``, block-diagonal,
  ``H = sum_j a_j g_j g_j' + b_j Hess(F_j)``, the Hessian of ``sum_j phi_j(F_j)`` for ``a = phi''(F)``,
  ``b = phi'(F)``: an NLP hands over its penalty's (or constraint multipliers') weights and gets the
  field's share of the Lagrangian Hessian in one numpy call (``formulations.nlp`` uses it when a
  field function has it);
- :meth:`FactoredEvaluator.blocks` in numpy.

All callbacks share one :class:`FactoredEvaluator` that remembers the last (P, q): IPOPT's value,
gradient and Hessian at one point cost one forward, one first-order and one second-order pass.
Like the fast export, the callbacks work in MX graphs only and are pinned for the life of the process
(CasADi holds only a raw pointer to a Python callback).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from field.export import BufferCallback, _write
from field.kernels import FrozenNetwork, first_order, forward, freeze, second_order

#: parameters before the slots: the map logits' offset
HEAD = 1
#: parameters of a slot after its L x 3 poses: length, width (m), existence start, end (s)
SLOT_TAIL = 4


@dataclass(frozen=True)
class FactoredLayout:
    """Shapes and constants of a factored field function.

    k: columns of P (poses); n_slots: obstacle slots M (0: the map field only); grid: the obstacle
    clock's sample times (s, increasing, at least 2 when n_slots > 0); ego_size: (length, width) m the
    pair field sees; gate_sharpness b (1/s) and gate_depth (logit units) of the existence gate.
    pair_cutoff, pair_band (m), far_logit (logit units): the far field (:func:`far_weight`). Where the
    centres are more than ``reach + pair_cutoff`` apart (reach: the two half-diagonals, so the
    rectangles are at least pair_cutoff apart), the pair logit is blended over ``pair_band`` m into
    the constant far_logit and beyond that is that constant, so the network is evaluated only near
    the obstacle. None: the network everywhere. track: how the obstacle poses between the grid's
    samples are interpolated (:data:`TRACKS`; "bspline" needs a uniform grid).
    """

    k: int
    n_slots: int
    grid: tuple[float, ...]
    ego_size: tuple[float, float]
    gate_sharpness: float
    gate_depth: float
    pair_cutoff: float | None = None
    pair_band: float = 1.0
    far_logit: float = -8.0
    track: str = "linear"

    def __post_init__(self) -> None:
        if isinstance(self.k, bool) or int(self.k) != self.k or self.k < 1:
            raise ValueError(f"k must be a positive number of poses, got {self.k!r}")
        if isinstance(self.n_slots, bool) or int(self.n_slots) != self.n_slots or self.n_slots < 0:
            raise ValueError(f"n_slots must be a non-negative integer, got {self.n_slots!r}")
        g = np.asarray(self.grid, dtype=float)
        if self.n_slots and (g.ndim != 1 or g.size < 2 or not np.all(np.diff(g) > 0)):
            raise ValueError("grid must hold at least 2 increasing times (s) when there are slots")
        if len(self.ego_size) != 2 or not all(v > 0 for v in self.ego_size):
            raise ValueError(f"ego_size must be (length, width) > 0 m, got {self.ego_size}")
        if not (self.gate_sharpness > 0 and self.gate_depth > 0):
            raise ValueError("gate_sharpness and gate_depth must be positive")
        if self.pair_cutoff is not None and not (self.pair_cutoff >= 0 and self.pair_band > 0):
            raise ValueError("pair_cutoff must be >= 0 m (or None) and pair_band > 0 m")
        if self.track not in TRACKS:
            raise ValueError(f"track must be one of {tuple(TRACKS)}, got {self.track!r}")
        if self.n_slots and self.track == "bspline" and not is_uniform(g):
            raise ValueError("track 'bspline' needs a uniformly spaced grid")

    @property
    def n_grid(self) -> int:
        return len(self.grid)

    @property
    def per_slot(self) -> int:
        return 3 * self.n_grid + SLOT_TAIL

    @property
    def n_params(self) -> int:
        """Entries of q."""
        return HEAD + self.per_slot * self.n_slots

    @property
    def n_groups(self) -> int:
        return 1 + self.n_slots

    @property
    def n_logits(self) -> int:
        return self.k * self.n_groups


# ---------------------------------------------------------------------------------------------
# the transform from P to the pair field's inputs, by hand


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-x)), as the MX graph writes it (exp may overflow to inf: the value is then 0)."""
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


def is_uniform(grid: np.ndarray) -> bool:
    """Are the grid's times equally spaced (to 1e-9 of the spacing)?"""
    d = np.diff(np.asarray(grid, dtype=float))
    return d.size > 0 and bool(np.all(np.abs(d - d[0]) <= 1e-9 * abs(d[0])))


def bspline_controls(values):
    """The control points of :func:`bspline_track`: (M, L, 3) samples -> (M, L + 3, 3), the samples
    extended linearly by one before and two after (so that a straight track at constant speed stays
    exactly that up to the grid's ends). numpy arrays, or for one slot a CasADi (3 L) column (pose-major)
    -> (3 (L + 3)) column."""
    if isinstance(values, np.ndarray):
        first, last = values[:, :1], values[:, -1:]
        step0, step1 = values[:, 1:2] - first, last - values[:, -2:-1]
        return np.concatenate([first - step0, values, last + step1, last + 2 * step1], axis=1)
    first, last = values[0:3], values[-3:]
    step0, step1 = values[3:6] - first, last - values[-6:-3]
    return ca.vertcat(first - step0, values, last + step1, last + 2 * step1)


def bspline_knots(grid: np.ndarray) -> list[float]:
    """Knots (s) of :func:`bspline_track`'s spline: the grid's spacing h from t_0 - 3 h to t_0 + (L + 3) h
    (L + 7 knots for L + 3 control points), the form ``casadi.bspline`` takes."""
    g = np.asarray(grid, dtype=float)
    h = g[1] - g[0]
    return [float(v) for v in g[0] + h * (np.arange(g.size + 7) - 3)]


def _edge_factor(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """d clamp(t) / dt as CasADi's AD of ``fmin(fmax(t, lo), hi)`` has it: 1 inside, 0.5 at an end, 0 out."""
    return np.where((t > lo) & (t < hi), 1.0, np.where((t == lo) | (t == hi), 0.5, 0.0))


def bspline_track(
    grid: np.ndarray, values: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle poses at times t on the uniform cubic B-spline whose control points are the grid's
    samples (:func:`bspline_controls`), with their first and second time derivatives.

    grid (L,) s, uniform; values (M, L, 3); t (k,) s. Returns pose, rate, acceleration, each (M, k, 3).
    Twice continuously differentiable in t, as IPOPT assumes, where the piecewise-linear track
    (:func:`obstacle_track`) has a kink at every sample (see ``FactoredConfig.obstacle_track`` for
    what that changed). The spline approximates the samples rather than passing through them: it
    is off by at most h^2 / 6 times the track's second derivative (2 cm at h = 0.2 s and 3 m/s^2)
    and exact where the track is a straight line at constant speed; the plans are still checked
    against the recorded tracks. Times outside the
    grid are clamped to it, with derivatives as CasADi's AD of the clamp gives them
    (:func:`_edge_factor`), so this equals ``casadi.bspline`` on :func:`bspline_knots`.
    """
    lo, hi = grid[0], grid[-1]
    h = grid[1] - grid[0]
    tc = np.clip(t, lo, hi)
    j = np.clip(np.floor((tc - lo) / h).astype(np.int64), 0, grid.size - 2)
    s = (tc - lo) / h - j
    pad = bspline_controls(values)
    s2, s3, r = s * s, s * s * s, 1.0 - s
    weights = (
        (r * r * r / 6, (3 * s3 - 6 * s2 + 4) / 6, (-3 * s3 + 3 * s2 + 3 * s + 1) / 6, s3 / 6),
        (-(r * r) / 2, (3 * s2 - 4 * s) / 2, (-3 * s2 + 2 * s + 1) / 2, s2 / 2),
        (r, 3 * s - 2, 1 - 3 * s, s),
    )
    ctrl = [pad[:, j + a, :] for a in range(4)]  # (M, k, 3) each
    pose, rate, acc = (sum(w[a][None, :, None] * ctrl[a] for a in range(4)) for w in weights)
    f = _edge_factor(t, lo, hi)[None, :, None]
    # (at an end CasADi's AD of the clamp scales the second derivative by 0.5 too, not 0.25)
    return pose, rate * (f / h), acc * (f / (h * h))


def obstacle_track(grid: np.ndarray, values: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear obstacle poses at times t and their rates d/dt (the second derivative is 0).

    grid (L,) s; values (M, L, 3); t (k,) s. Returns poses and rates, each (M, k, 3). Times outside
    the grid are clamped to it (rate 0); at a knot the segment to its right is used and at a grid end
    half the rate is returned, as CasADi's linear interpolant after ``fmin(fmax(t, t_0), t_L)`` does.
    """
    lo, hi = grid[0], grid[-1]
    tc = np.clip(t, lo, hi)
    j = np.clip(np.searchsorted(grid, tc, side="right") - 1, 0, grid.size - 2)
    g0, h = grid[j], grid[j + 1] - grid[j]
    v0, v1 = values[:, j, :], values[:, j + 1, :]  # (M, k, 3)
    slope = (v1 - v0) / h[None, :, None]
    pose = v0 + slope * (tc - g0)[None, :, None]
    return pose, slope * _edge_factor(t, lo, hi)[None, :, None]


def _linear_track(grid: np.ndarray, values: np.ndarray, t: np.ndarray):
    pose, rate = obstacle_track(grid, values, t)
    return pose, rate, None  # no acceleration: the second derivative is 0 between the samples


#: how obstacle poses between the grid's samples are interpolated, name -> (grid, values, t) -> (pose,
#: rate, acceleration or None), each (M, k, 3): "linear" (:func:`obstacle_track`, a kink at every
#: sample) or "bspline" (:func:`bspline_track`, twice differentiable)
TRACKS = {"linear": _linear_track, "bspline": bspline_track}


@dataclass(frozen=True)
class RelativePose:
    """The ego pose in each slot's obstacle frame, and its derivatives with respect to (x, y, theta, t).

    u (M, k, 3): dx, dy (m), dtheta (rad); ju (M, k, 3, 4): du/dv; the second derivatives'
    nonzeros (M, k): d2dx / dx dt, d2dx / dy dt, d2dx / dt2, d2dy / dx dt, d2dy / dy dt, d2dy / dt2,
    d2dtheta / dt2 (None when the obstacle's pose is linear in t: then it is 0).
    """

    u: np.ndarray
    ju: np.ndarray | None = None
    d2: tuple[np.ndarray, ...] | None = None


def relative_pose(
    pts: np.ndarray, pose: np.ndarray, rate: np.ndarray | None = None, acc: np.ndarray | None = None
) -> RelativePose:
    """pts (k, 4) ego poses; pose, rate, acc (M, k, 3) obstacle poses, d/dt (None: values only) and
    d2/dt2 (None: 0)."""
    ox, oy, oth = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = np.cos(oth), np.sin(oth)
    rx, ry = pts[None, :, 0] - ox, pts[None, :, 1] - oy
    dx, dy = c * rx + s * ry, c * ry - s * rx
    u = np.stack([dx, dy, pts[None, :, 2] - oth], axis=-1)
    if rate is None:
        return RelativePose(u)
    vx, vy, w = rate[..., 0], rate[..., 1], rate[..., 2]
    ju = np.zeros(u.shape + (4,))
    ju[..., 0, 0], ju[..., 0, 1] = c, s
    ju[..., 1, 0], ju[..., 1, 1] = -s, c
    ju[..., 2, 2] = 1.0
    along, across = c * vx + s * vy, s * vx - c * vy  # obstacle velocity in its frame (across: minus)
    ju[..., 0, 3] = w * dy - along
    ju[..., 1, 3] = across - w * dx
    ju[..., 2, 3] = -w
    tt, tt2, tt3 = 2 * w * across - w * w * dx, 2 * w * along - w * w * dy, None
    if acc is not None:  # the obstacle's own acceleration (ax, ay) and heading acceleration alpha
        ax, ay, alpha = acc[..., 0], acc[..., 1], acc[..., 2]
        tt = tt + alpha * dy - (c * ax + s * ay)
        tt2 = tt2 - alpha * dx + (s * ax - c * ay)
        tt3 = -alpha
    return RelativePose(u, ju, (-s * w, c * w, tt, -c * w, -s * w, tt2, tt3))


@dataclass(frozen=True)
class Gate:
    """``depth (1 - window(t))`` of every slot and column, (M, k), with d/dt and d2/dt2."""

    value: np.ndarray
    d1: np.ndarray
    d2: np.ndarray


def existence_gate(t: np.ndarray, start: np.ndarray, end: np.ndarray, sharpness: float, depth: float) -> Gate:
    """t (k,) s; start, end (M,) s. window = sigmoid(b (t - start)) sigmoid(b (end - t))."""
    b = sharpness
    s0 = _sigmoid(b * (t[None, :] - start[:, None]))
    s1 = _sigmoid(b * (end[:, None] - t[None, :]))
    w = s0 * s1
    dw = b * w * (s1 - s0)
    d2w = b * b * w * ((s1 - s0) ** 2 + s1 * s1 + s0 * s0 - s1 - s0)
    return Gate(depth * (1.0 - w), -depth * dw, -depth * d2w)


def blend_start(length, width, ego_size: tuple[float, float], cutoff: float):
    """Centre distance (m) where the far-field blend starts for an obstacle of ``length`` x ``width``
    (m; numbers, numpy arrays or CasADi expressions): both half-diagonals plus ``cutoff``, so the
    rectangles are at least ``cutoff`` apart beyond it."""
    return 0.5 * ((length * length + width * width) ** 0.5 + math.hypot(*ego_size)) + cutoff


def _weight(s):
    """``1 - S(s)``, S the quintic smoothstep ``s^3 (10 - 15 s + 6 s^2)`` (numpy or CasADi)."""
    return 1 - s * s * s * (10 + s * (6 * s - 15))


def far_weight(d: np.ndarray, r0: np.ndarray, band: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network's weight ``w`` in the far-field blend ``F = c + w (F_net - c)`` and dw/dd, d2w/dd2.

    d: centre distances (m); r0: where the blend starts (m, broadcast to d, :func:`blend_start`).
    ``w = 1 - S(s)``, ``s = (d - r0) / band`` clipped to [0, 1], S the quintic smoothstep
    ``s^3 (10 - 15 s + 6 s^2)``, whose first and second derivatives vanish at both ends: F stays twice
    continuously differentiable. The shipped pair field is within [-8.3, -7.4] once the rectangles
    are 2 m apart (400k random sizes and poses), next to its training target's clip of -8 there.
    """
    s = np.clip((d - r0) / band, 0.0, 1.0)
    dw = -30.0 * s * s * (1.0 - s) ** 2 / band
    d2w = -60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (band * band)
    return _weight(s), dw, d2w


def far_blend_casadi(net, dist, r0, band: float, far: float):
    """``far + w (net - far)`` with :func:`far_weight`'s w, on CasADi expressions (element-wise)."""
    return far + _weight(ca.fmin(ca.fmax((dist - r0) / band, 0), 1)) * (net - far)


@dataclass(frozen=True)
class _Blend:
    """The far-field blend at the network's samples (n,): the network's values and its weight."""

    net: np.ndarray  # F_net (n,)
    w: np.ndarray
    dw: np.ndarray
    d2w: np.ndarray
    n: np.ndarray  # (n, 2): d d / d (dx, dy), the unit vector
    dist: np.ndarray  # (n,)


def _blend_grad(b: _Blend, g: np.ndarray, c: float) -> np.ndarray:
    """(n, 3) gradient of ``c + w (F_net - c)`` from the network's gradient g (n, 3)."""
    out = g * b.w[:, None]
    out[:, :2] += ((b.net - c) * b.dw)[:, None] * b.n
    return out


def _blend_hess(b: _Blend, g: np.ndarray, h: np.ndarray, c: float) -> np.ndarray:
    """(n, 3, 3) Hessian of ``c + w (F_net - c)`` from the network's gradient g and Hessian h."""
    out = h * b.w[:, None, None]
    outer = b.dw[:, None, None] * (b.n[:, :, None] * g[:, None, :2])  # dw n g' on (dx, dy) rows
    out[:, :2, :2] += outer + np.swapaxes(outer, 1, 2)
    cross = b.dw[:, None] * b.n * g[:, 2:3]  # d2 / d(dx, dy) d dtheta
    out[:, :2, 2] += cross
    out[:, 2, :2] += cross
    nn = b.n[:, :, None] * b.n[:, None, :]
    # the distance's Hessian; it only counts in the band (dw = 0 elsewhere), where d > 0
    curv = (np.eye(2)[None] - nn) / np.maximum(b.dist, 1e-9)[:, None, None]
    out[:, :2, :2] += ((b.net - c) * b.d2w)[:, None, None] * nn + ((b.net - c) * b.dw)[:, None, None] * curv
    return out


# ---------------------------------------------------------------------------------------------
# numerics


@dataclass(frozen=True)
class _Point:
    """What is known at one (P, q): forward passes, then first and second order when asked."""

    pts: np.ndarray  # (k, 4)
    offset: float
    pose: np.ndarray | None  # (M, k, 3)
    rate: np.ndarray | None
    acc: np.ndarray | None  # (M, k, 3) d2/dt2 of the obstacle poses (None: a linear track)
    gate: Gate | None
    pair_x: np.ndarray | None  # (n, 7) pair-field inputs of the evaluated samples
    live: np.ndarray | None  # (n,) their flat indices into the (M k) slot-major samples
    blend: _Blend | None  # the far-field blend at them (None: no cutoff)
    map_fwd: object
    pair_fwd: object
    value: np.ndarray  # (m,)


class FactoredEvaluator:
    """The factored field's values and derivatives in numpy, remembering the last (P, q).

    map_ff: the frozen map field (3 inputs); pair_ff: the frozen pair field differentiated with
    respect to its first 3 inputs (``freeze(pair, n_var=3)``; None without slots).
    """

    def __init__(self, map_ff: FrozenNetwork, pair_ff: FrozenNetwork | None, layout: FactoredLayout):
        if map_ff.n_in != 3:
            raise ValueError(f"the map field must take 3 inputs (x, y, theta), got {map_ff.n_in}")
        if layout.n_slots and (pair_ff is None or pair_ff.n_in != 7 or pair_ff.n_var != 3):
            raise ValueError("slots need a pair field of 7 inputs frozen with n_var=3")
        self.map_ff, self.pair_ff, self.layout = map_ff, pair_ff, layout
        self.grid = np.asarray(layout.grid, dtype=np.float64)
        self._key: bytes | None = None
        self._point: _Point | None = None
        self._first: tuple[np.ndarray, np.ndarray] | None = None
        self._blocks: np.ndarray | None = None
        self._pair_fo = self._map_fo = self._rel = None
        self._pair_grad: np.ndarray | None = None

    # -- inputs -------------------------------------------------------------------------------
    def _check(self, pts: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lay = self.layout
        # copies: a callback's inputs are views of CasADi's buffers, overwritten by later calls
        pts = np.array(pts, dtype=np.float64)
        q = np.array(q, dtype=np.float64).reshape(-1)
        if pts.shape != (lay.k, 4):
            raise ValueError(f"poses must have shape ({lay.k}, 4) (columns x, y, theta, t), got {pts.shape}")
        if q.size != lay.n_params:
            raise ValueError(f"q must have {lay.n_params} entries, got {q.size}")
        return pts, q

    def _slots(self, q: np.ndarray):
        lay = self.layout
        blocks = q[HEAD:].reshape(lay.n_slots, lay.per_slot)
        values = blocks[:, : 3 * lay.n_grid].reshape(lay.n_slots, lay.n_grid, 3)
        tail = blocks[:, 3 * lay.n_grid :]
        return values, tail[:, 0:2], tail[:, 2], tail[:, 3]

    def _at(self, pts: np.ndarray, q: np.ndarray) -> _Point:
        pts, q = self._check(pts, q)
        key = pts.tobytes() + q.tobytes()
        if key == self._key:
            return self._point
        lay = self.layout
        map_fwd = forward(self.map_ff, pts[:, :3])
        parts = [map_fwd.value + q[0]]
        pose = rate = acc = gate = pair_x = pair_fwd = live = blend = None
        if lay.n_slots:
            values, sizes, start, end = self._slots(q)
            pose, rate, acc = TRACKS[lay.track](self.grid, values, pts[:, 3])
            rel = relative_pose(pts, pose)
            m, k = lay.n_slots, lay.k
            pair_x = np.empty((m, k, 7))
            pair_x[..., :3] = rel.u
            pair_x[..., 3:5] = sizes[:, None, :]
            pair_x[..., 5:7] = lay.ego_size
            pair_x = pair_x.reshape(m * k, 7)
            pair = np.full(m * k, lay.far_logit)
            if lay.pair_cutoff is None:
                live = np.arange(m * k)
            else:
                r0 = np.repeat(blend_start(sizes[:, 0], sizes[:, 1], lay.ego_size, lay.pair_cutoff), k)
                dist = np.hypot(pair_x[:, 0], pair_x[:, 1])
                live = np.flatnonzero(dist < r0 + lay.pair_band)
                pair_x = pair_x[live]
            if live.size:
                pair_fwd = forward(self.pair_ff, pair_x)
                pair[live] = pair_fwd.value
                if lay.pair_cutoff is not None:
                    d = dist[live]
                    w, dw, d2w = far_weight(d, r0[live], lay.pair_band)
                    unit = pair_x[:, :2] / np.maximum(d, 1e-12)[:, None]
                    blend = _Blend(pair_fwd.value, w, dw, d2w, unit, d)
                    pair[live] = lay.far_logit + w * (pair_fwd.value - lay.far_logit)
            gate = existence_gate(pts[:, 3], start, end, lay.gate_sharpness, lay.gate_depth)
            parts.append(pair - gate.value.reshape(-1))
        value = np.concatenate(parts)
        self._key = key
        self._point = _Point(
            pts, float(q[0]), pose, rate, acc, gate, pair_x, live, blend, map_fwd, pair_fwd, value
        )
        self._first = self._blocks = self._pair_fo = self._map_fo = self._rel = None
        self._pair_grad = None
        return self._point

    # -- passes -------------------------------------------------------------------------------
    def value(self, pts: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(m,) logits, group-major (map, then each slot), at P (k, 4) = P' of the NLP."""
        return self._at(pts, q).value

    def first(self, pts: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Logits (m,) and gradients (G, k, 4) with respect to each logit's column (x, y, theta, t)."""
        pt = self._at(pts, q)
        if self._first is not None:
            return self._first
        lay = self.layout
        grads = np.zeros((lay.n_groups, lay.k, 4))
        self._map_fo = first_order(self.map_ff, pt.pts[:, :3], pt.map_fwd)
        grads[0, :, :3] = self._map_fo.grad
        if lay.n_slots:
            self._rel = relative_pose(pt.pts, pt.pose, pt.rate, pt.acc)
            gp = np.zeros((lay.n_slots * lay.k, 3))
            if pt.live.size:
                self._pair_fo = first_order(self.pair_ff, pt.pair_x, pt.pair_fwd)
                g = self._pair_fo.grad
                gp[pt.live] = g if pt.blend is None else _blend_grad(pt.blend, g, lay.far_logit)
            self._pair_grad = gp = gp.reshape(lay.n_slots, lay.k, 3)
            grads[1:] = np.einsum("mka,mkav->mkv", gp, self._rel.ju)
            grads[1:, :, 3] -= pt.gate.d1
        self._first = (pt.value, grads)
        return self._first

    def blocks(self, pts: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(G, k, 4, 4): each logit's Hessian with respect to its column (x, y, theta, t)."""
        self.first(pts, q)
        if self._blocks is not None:
            return self._blocks
        lay, pt = self.layout, self._point
        out = np.zeros((lay.n_groups, lay.k, 4, 4))
        out[0, :, :3, :3] = second_order(self.map_ff, self._map_fo)
        if lay.n_slots:
            m, k = lay.n_slots, lay.k
            hp = np.zeros((m * k, 3, 3))
            if pt.live.size:
                h = second_order(self.pair_ff, self._pair_fo)
                if pt.blend is not None:
                    h = _blend_hess(pt.blend, self._pair_fo.grad, h, lay.far_logit)
                hp[pt.live] = h
            hp = hp.reshape(m, k, 3, 3)
            gp = self._pair_grad
            ju = self._rel.ju
            hv = np.swapaxes(ju, -1, -2) @ (hp @ ju)  # Ju' Hp Ju (a 3-operand einsum: 10x slower)
            xt, yt, tt, xt2, yt2, tt2, tt3 = self._rel.d2
            g0, g1 = gp[..., 0], gp[..., 1]
            cross_x, cross_y = g0 * xt + g1 * xt2, g0 * yt + g1 * yt2
            hv[..., 0, 3] += cross_x
            hv[..., 3, 0] += cross_x
            hv[..., 1, 3] += cross_y
            hv[..., 3, 1] += cross_y
            hv[..., 3, 3] += g0 * tt + g1 * tt2 - pt.gate.d2
            if tt3 is not None:
                hv[..., 3, 3] += gp[..., 2] * tt3
            out[1:] = hv
        self._blocks = out
        return out

    def weighted_hessian(self, pts: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(k, 4, 4): ``sum_j a_j g_j g_j' + b_j Hess(F_j)`` per column; a, b (m,) in logit order."""
        lay = self.layout
        a = np.asarray(a, dtype=np.float64).reshape(lay.n_groups, lay.k)
        b = np.asarray(b, dtype=np.float64).reshape(lay.n_groups, lay.k)
        _, grads = self.first(pts, q)
        blocks = self.blocks(pts, q)
        h = np.einsum("gk,gkvw->kvw", b, blocks)
        ag = a[..., None] * grads
        h += np.einsum("gkv,gkw->kvw", ag, grads)
        return h


# ---------------------------------------------------------------------------------------------
# CasADi callbacks


def _csc_order(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Permutation putting (row, col) entries into CasADi's nonzero order (column-major)."""
    return np.lexsort((rows, cols))


@dataclass(frozen=True)
class _Patterns:
    """Sparsity of the Jacobian (m x 4k), its Jacobian ((m 4k) x 4k) and the weighted Hessian (4k x 4k),
    with the gather index taking numpy's natural order of the nonzeros into CasADi's."""

    jac: ca.Sparsity
    jac_take: np.ndarray  # indices into grads (G, k, 4).ravel()
    hess: ca.Sparsity
    hess_take: np.ndarray  # indices into blocks (G, k, 4, 4).ravel()
    whess: ca.Sparsity  # block-diagonal 4 x 4 per column
    whess_take: np.ndarray  # indices into (k, 4, 4).ravel()


def _patterns(lay: FactoredLayout) -> _Patterns:
    k, n_g, m = lay.k, lay.n_groups, lay.n_logits
    g, i, a = np.meshgrid(np.arange(n_g), np.arange(k), np.arange(4), indexing="ij")
    live = (g > 0) | (a < 3)  # the map logits do not depend on t
    flat = np.ravel_multi_index((g, i, a), (n_g, k, 4))[live]
    rows, cols = (g * k + i)[live], (4 * i + a)[live]
    order = _csc_order(rows, cols)
    jac = ca.Sparsity.triplet(m, 4 * k, rows[order].tolist(), cols[order].tolist())
    g, i, a, b = np.meshgrid(np.arange(n_g), np.arange(k), np.arange(4), np.arange(4), indexing="ij")
    live = (g > 0) | ((a < 3) & (b < 3))
    flat_h = np.ravel_multi_index((g, i, a, b), (n_g, k, 4, 4))[live]
    # d vec(J) / d vec(P): J[g k + i, 4 i + a] is entry (g k + i) + (4 i + a) m of vec(J)
    rows_h, cols_h = ((g * k + i) + (4 * i + a) * m)[live], (4 * i + b)[live]
    order_h = _csc_order(rows_h, cols_h)
    hess = ca.Sparsity.triplet(m * 4 * k, 4 * k, rows_h[order_h].tolist(), cols_h[order_h].tolist())
    i, a, b = np.meshgrid(np.arange(k), np.arange(4), np.arange(4), indexing="ij")
    flat_w = np.ravel_multi_index((i, a, b), (k, 4, 4)).ravel()
    rows_w, cols_w = (4 * i + a).ravel(), (4 * i + b).ravel()
    order_w = _csc_order(rows_w, cols_w)
    whess = ca.Sparsity.triplet(4 * k, 4 * k, rows_w[order_w].tolist(), cols_w[order_w].tolist())
    return _Patterns(jac, flat[order], hess, flat_h[order_h], whess, flat_w[order_w])


def _array(buf, shape) -> np.ndarray:
    return np.frombuffer(buf, dtype=np.float64).reshape(shape)


class _Base(BufferCallback):
    """Fixed shapes; the first two inputs are P (4 x k) and q; outputs given by their sparsities."""

    def __init__(self, name: str, ev: FactoredEvaluator, pat: _Patterns, in_sp, out_sp, opts=None):
        ca.Callback.__init__(self)
        self.ev, self.pat = ev, pat
        self.k, self.nq = ev.layout.k, ev.layout.n_params
        self._setup(name, in_sp, out_sp, opts)

    def _pq(self, arg) -> tuple[np.ndarray, np.ndarray]:
        # P's column-major buffer is the (k, 4) array of poses; q a vector
        return _array(arg[0], (self.k, 4)), _array(arg[1], (self.nq,))


class _Hess(_Base):
    """(P, q, logits, J_P, J_q) -> dJ_P/dP in CasADi's (m 4k) x 4k layout; every other block is zero."""

    def __init__(self, name, ev, pat, parent_in, opts=None):
        nq = ev.layout.n_params
        # outputs, output-major: d(J_P, J_q) / d(P, q, logits); only dJ_P / dP is not zero
        n_rows = (pat.jac.numel(), pat.jac.size1() * nq)
        n_cols = [sp.numel() for sp in parent_in]
        outs = [
            pat.hess if (o, i) == (0, 0) else ca.Sparsity(n_rows[o], n_cols[i])
            for o in range(2)
            for i in range(3)
        ]
        in_sp = [*parent_in, pat.jac, ca.Sparsity(pat.jac.size1(), nq)]
        super().__init__(name, ev, pat, in_sp, outs, opts)

    def eval_buffer(self, arg, res):
        pts, q = self._pq(arg)
        _write(res[0], self.ev.blocks(pts, q).reshape(-1)[self.pat.hess_take])
        return 0


class _Jac(_Base):
    """(P, q, logits) -> (J_P (m x 4k), J_q (m x nq, zero))."""

    def __init__(self, name, ev, pat, opts=None):
        lay = ev.layout
        dense = ca.Sparsity.dense
        in_sp = [dense(4, lay.k), dense(lay.n_params, 1), dense(1, lay.n_logits)]
        out_sp = [pat.jac, ca.Sparsity(lay.n_logits, lay.n_params)]
        super().__init__(name, ev, pat, in_sp, out_sp, opts)

    def eval_buffer(self, arg, res):
        pts, q = self._pq(arg)
        _, grads = self.ev.first(pts, q)
        _write(res[0], grads.reshape(-1)[self.pat.jac_take])
        return 0

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _Hess(name, self.ev, self.pat, self._in_sp, opts)
        self._children.append(child)
        return child

    def has_jac_sparsity(self, oind, iind):
        return True

    def get_jac_sparsity(self, oind, iind, symmetric):
        if (oind, iind) == (0, 0):
            return self.pat.hess
        return ca.Sparsity(self._out_sp[oind].numel(), self._in_sp[iind].numel())


class _WeightedHess(_Base):
    """(P, q, a (m x 1), b (m x 1)) -> sum_j a_j g_j g_j' + b_j Hess(F_j), block-diagonal 4k x 4k."""

    def __init__(self, name, ev, pat, opts=None):
        lay = ev.layout
        in_sp = [
            ca.Sparsity.dense(4, lay.k),
            ca.Sparsity.dense(lay.n_params, 1),
            ca.Sparsity.dense(lay.n_logits, 1),
            ca.Sparsity.dense(lay.n_logits, 1),
        ]
        super().__init__(name, ev, pat, in_sp, [pat.whess], opts)

    def get_name_in(self, i):
        return ("P", "q", "a", "b")[i]

    def get_name_out(self, i):
        return "hessian"

    def eval_buffer(self, arg, res):
        pts, q = self._pq(arg)
        m = self.ev.layout.n_logits
        h = self.ev.weighted_hessian(pts, q, _array(arg[2], (m,)), _array(arg[3], (m,)))
        _write(res[0], h.reshape(-1)[self.pat.whess_take])
        return 0


class FactoredFieldFunction(_Base):
    """``(P 4 x k, q) -> logits 1 x k (1 + M)`` (see the module docstring); ``field_hessian`` attribute."""

    def __init__(self, name: str, ev: FactoredEvaluator, opts=None):
        lay = ev.layout
        pat = _patterns(lay)
        in_sp = [ca.Sparsity.dense(4, lay.k), ca.Sparsity.dense(lay.n_params, 1)]
        super().__init__(name, ev, pat, in_sp, [ca.Sparsity.dense(1, lay.n_logits)], opts)
        self.layout = lay
        self.field_hessian = _WeightedHess(f"{name}_hessian", ev, pat)
        self._children.append(self.field_hessian)

    def get_name_in(self, i):
        return ("P", "q")[i]

    def get_name_out(self, i):
        return "logits"

    def eval_buffer(self, arg, res):
        pts, q = self._pq(arg)
        _write(res[0], self.ev.value(pts, q))
        return 0

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        child = _Jac(name, self.ev, self.pat, opts)
        self._children.append(child)
        return child

    def has_jac_sparsity(self, oind, iind):
        return True

    def get_jac_sparsity(self, oind, iind, symmetric):
        return self.pat.jac if iind == 0 else ca.Sparsity(self.ev.layout.n_logits, self.nq)


def factored_to_casadi(map_model, pair_model, layout: FactoredLayout, name: str = "factored_field"):
    """The factored field function of a map field (3 inputs) and a pair field (7 inputs, its sizes
    treated as constants) for ``layout``: a :class:`FactoredFieldFunction` (a ``casadi.Function``;
    keep it while functions built from it are used, see ``field.export``). A snapshot of both
    models' weights (later training does not change it). ``pair_model`` may be None when
    ``layout.n_slots == 0``."""
    map_ff = freeze(map_model)
    pair_ff = freeze(pair_model, None, 3) if layout.n_slots else None
    return FactoredFieldFunction(name, FactoredEvaluator(map_ff, pair_ff, layout))
