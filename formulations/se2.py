"""SE(2) utilities, one of each, for every package (numpy only; the bottom of the dependency graph).

- :func:`wrap_angle`: angles into [-pi, pi). The differentiable backends wrap with atan2 instead
  (``formulations.ops.Ops.wrap``, smooth away from +-pi, range (-pi, pi]).
- :func:`cumulative_arclength`: path length along (x, y) from the first point.
- :func:`interp_poses`: poses at query values of a monotone parameter (time or arc length), heading
  the short way round.
- :func:`as_poses`: a validated ``(K, 4)`` float pose array (x m, y m, theta rad, t s).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a) -> np.ndarray:
    """Angles (rad) wrapped into [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def cumulative_arclength(x, y) -> np.ndarray:
    """(N,) cumulative length (m) of the polyline through the points ``x, y`` (N,), starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])


def interp_poses(query, param, poses) -> np.ndarray:
    """Rows of ``poses`` (N, C >= 3; column 2 the heading) at ``query`` (K,) values of the monotone
    parameter ``param`` (N,): every column linear, the heading on its unwrapped sequence (the short way)
    and wrapped back. Values outside ``param``'s range hold the end rows."""
    p = np.asarray(poses, dtype=float)
    q = np.atleast_1d(np.asarray(query, dtype=float))
    cols = [np.interp(q, param, p[:, j]) for j in range(p.shape[1])]
    cols[2] = wrap_angle(np.interp(q, param, np.unwrap(p[:, 2])))
    return np.stack(cols, axis=1)


def as_poses(poses, name: str = "poses", min_rows: int = 1) -> np.ndarray:
    """``poses`` as a finite float ``(K, 4)`` array; a ``(K, 3)`` array gets t = 0, one pose a row.

    Raises ValueError naming ``name`` for another shape, fewer than ``min_rows`` rows or non-finite values.
    """
    p = np.asarray(poses, dtype=float)
    if p.ndim == 1 and p.size in (3, 4):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] not in (3, 4):
        raise ValueError(f"{name} must have shape (K, 4) with columns x, y, theta, t; got {p.shape}")
    if p.shape[1] == 3:
        p = np.concatenate([p, np.zeros((p.shape[0], 1))], axis=1)
    if p.shape[0] < min_rows:
        raise ValueError(f"{name} needs at least {min_rows} poses, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contain non-finite values")
    return p
