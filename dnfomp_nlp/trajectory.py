"""Timed SE(2) trajectories: N poses (x, y, theta, t) with interpolation and re-spacing.

Units: metres, radians, seconds. Headings are interpolated the short way round (the angle
samples are unwrapped first), positions and times linearly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formulations.se2 import cumulative_arclength, interp_poses

_KEYS = ("x", "y", "theta", "t")


def _as_readonly_1d(name: str, values) -> np.ndarray:
    arr = np.array(values, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"Trajectory.{name} must be a 1-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Trajectory.{name} contains non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """N >= 2 poses; index 0 is the start, index N-1 the goal.

    Attributes are read-only 1-D float arrays of equal length: ``x``, ``y`` (m), ``theta`` (rad),
    ``t`` (s, strictly increasing).
    """

    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        for key in _KEYS:
            object.__setattr__(self, key, _as_readonly_1d(key, getattr(self, key)))
        n = self.x.size
        if n < 2:
            raise ValueError(f"Trajectory needs at least 2 poses, got {n}")
        for key in _KEYS[1:]:
            if getattr(self, key).size != n:
                raise ValueError(
                    "Trajectory arrays must have the same length: "
                    f"x has {n}, {key} has {getattr(self, key).size}"
                )
        if np.any(np.diff(self.t) <= 0.0):
            raise ValueError("Trajectory.t must be strictly increasing")

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_poses(cls, poses) -> Trajectory:
        """Build from a (N, 4) array with columns x, y, theta, t."""
        p = np.asarray(poses, dtype=float)
        if p.ndim != 2 or p.shape[1] != 4:
            raise ValueError(f"poses must have shape (N, 4) (x, y, theta, t), got {p.shape}")
        return cls(p[:, 0], p[:, 1], p[:, 2], p[:, 3])

    @classmethod
    def from_dict(cls, d: dict) -> Trajectory:
        """Inverse of :meth:`to_dict`; keys exactly x, y, theta, t."""
        if not isinstance(d, dict):
            raise ValueError(f"trajectory must be a dict with keys {list(_KEYS)}, got {type(d).__name__}")
        unknown = set(d) - set(_KEYS)
        missing = set(_KEYS) - set(d)
        if unknown or missing:
            raise ValueError(
                f"trajectory keys must be exactly {list(_KEYS)}; "
                f"unknown {sorted(unknown)}, missing {sorted(missing)}"
            )
        return cls(*(d[k] for k in _KEYS))

    def to_dict(self) -> dict:
        """JSON-ready ``{"x": [...], "y": [...], "theta": [...], "t": [...]}``."""
        return {k: getattr(self, k).tolist() for k in _KEYS}

    # ----------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        return int(self.x.size)

    @property
    def poses(self) -> np.ndarray:
        """(N, 4) array x, y, theta, t (a copy)."""
        return np.stack([self.x, self.y, self.theta, self.t], axis=1)

    @property
    def arclength(self) -> np.ndarray:
        """(N,) cumulative path length on (x, y), m."""
        return cumulative_arclength(self.x, self.y)

    @property
    def length(self) -> float:
        """Path length on (x, y), m."""
        return float(self.arclength[-1])

    @property
    def duration(self) -> float:
        """t[-1] - t[0], s."""
        return float(self.t[-1] - self.t[0])

    @property
    def speeds(self) -> np.ndarray:
        """(N-1,) segment speeds on (x, y), m/s."""
        return np.hypot(np.diff(self.x), np.diff(self.y)) / np.diff(self.t)

    # ----------------------------------------------------------------- interpolation
    def _interp(self, s_query: np.ndarray, s_nodes: np.ndarray) -> np.ndarray:
        return interp_poses(s_query, s_nodes, self.poses)

    def at(self, t) -> np.ndarray:
        """Poses (K, 4) at times ``t`` (K,), s; holds the end poses outside [t0, tN]."""
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        out = self._interp(tq, self.t)
        out[:, 3] = tq
        return out

    def respaced_time(self, n: int) -> Trajectory:
        """n poses uniformly spaced in time over the same [t0, tN]."""
        n = _check_count(n)
        return Trajectory.from_poses(self.at(np.linspace(self.t[0], self.t[-1], n)))

    def respaced_arclength(self, n: int) -> Trajectory:
        """n poses uniformly spaced in (x, y) arc length; times interpolated along the path.

        Zero-length stretches (the car standing still) collapse, so the times of poses that
        share a position are taken from the first of them.
        """
        n = _check_count(n)
        s = self.arclength
        if s[-1] <= 0.0:
            return self.respaced_time(n)
        keep = np.concatenate([[True], np.diff(s) > 0.0])
        keep[-1] = True
        s_k = s[keep]
        # a final zero-length stretch would make s_k non-increasing at the end
        if s_k.size >= 2 and s_k[-1] <= s_k[-2]:
            keep[np.flatnonzero(keep)[-2]] = False
            s_k = s[keep]
        sub = Trajectory(self.x[keep], self.y[keep], self.theta[keep], self.t[keep])
        return Trajectory.from_poses(sub._interp(np.linspace(0.0, s_k[-1], n), s_k))

    def densified(self, max_ds: float = 0.25, max_dt: float = 0.05) -> Trajectory:
        """Insert sub-steps so consecutive poses are at most ``max_ds`` m and ``max_dt`` s apart.

        The original poses are kept; each segment is split uniformly.
        """
        if not (max_ds > 0.0 and max_dt > 0.0):
            raise ValueError(f"max_ds and max_dt must be positive, got {max_ds}, {max_dt}")
        ds = np.hypot(np.diff(self.x), np.diff(self.y))
        dt = np.diff(self.t)
        pieces = np.maximum(np.ceil(ds / max_ds), np.ceil(dt / max_dt)).astype(int)
        pieces = np.maximum(pieces, 1)
        seg = np.repeat(np.arange(self.n - 1), pieces)
        first = np.concatenate([[0], np.cumsum(pieces)[:-1]])
        frac = (np.arange(seg.size) - np.repeat(first, pieces)) / np.repeat(pieces, pieces)
        u = np.concatenate([seg + frac, [self.n - 1.0]])
        return Trajectory.from_poses(self._interp(u, np.arange(self.n, dtype=float)))

    def with_times_at_speed(self, v: float) -> Trajectory:
        """Same path, times t_i = s_i / v from the (x, y) arc length at constant speed v (m/s)."""
        if not (np.isfinite(v) and v > 0.0):
            raise ValueError(f"speed must be positive and finite, got {v}")
        s = self.arclength
        if np.any(np.diff(s) <= 0.0):
            raise ValueError("with_times_at_speed needs distinct consecutive positions (a pose repeats)")
        return Trajectory(self.x, self.y, self.theta, s / v)


def _check_count(n) -> int:
    if int(n) != n or n < 2:
        raise ValueError(f"pose count must be an integer >= 2, got {n}")
    return int(n)
