"""Path quality metrics in the style of Bench-MR, plus timing metrics.

Curvatures (1/m) are measured on a smooth dense version of the (x, y) path: a cubic
spline through the poses over chord length, sampled every ``step`` = 0.3 m of arc length; the
walk takes non-overlapping triples (p1, p2, p3) of consecutive samples (p3 starts the next
triple) and the curvature of a triple is 1 / circumradius (0 when collinear). A spline, not the
polyline, because straight pieces between poses would read as zero curvature and every pose as
a kink. Length, cusps and AOL use the poses' polyline itself, where they are exact:

- length: sum of segment lengths, m
- cusps: vertices where the direction of travel turns by more than 60 degrees
- aol: sum of |wrapped direction change| at the vertices over the length, 1/m
- normalized_curvature: sum over triples of k * (|p2 - p1| + |p3 - p2|) (dimensionless)
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import cumulative_arclength, wrap_angle

CUSP_ANGLE = math.radians(60.0)
CURVATURE_STEP = 0.3  # m between the points of a curvature triple


def _polyline(traj: Trajectory) -> np.ndarray:
    xy = np.stack([traj.x, traj.y], axis=1)
    step = np.hypot(*np.diff(xy, axis=0).T)
    return xy[np.concatenate([[True], step > 1e-9])]


def _turns(xy: np.ndarray) -> np.ndarray:
    """Wrapped direction changes (rad) at the interior vertices of a polyline without repeats."""
    if xy.shape[0] < 3:
        return np.zeros(0)
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return wrap_angle(np.diff(heading))


def _triple_curvatures(xy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Curvature (T,) and |p2 - p1| + |p3 - p2| (T,) of the walk's triples along a polyline."""
    s = cumulative_arclength(xy[:, 0], xy[:, 1])
    if s[-1] < 2 * step:
        return np.zeros(0), np.zeros(0)
    u = s / s[-1]
    spline = CubicSpline(u, xy)  # not-a-knot ends: no artificial straightening
    fine_u = np.linspace(0.0, 1.0, max(200, int(math.ceil(s[-1] / (0.1 * step)))))
    fine = spline(fine_u)
    fine_s = cumulative_arclength(fine[:, 0], fine[:, 1])
    m = int(math.floor(fine_s[-1] / step)) + 1
    uq = np.interp(np.arange(m) * step, fine_s, fine_u)
    pts = spline(uq)
    n_tri = (pts.shape[0] - 1) // 2
    if n_tri < 1:
        return np.zeros(0), np.zeros(0)
    p1, p2, p3 = pts[0 : 2 * n_tri : 2], pts[1 : 2 * n_tri : 2], pts[2 : 2 * n_tri + 1 : 2]
    a = np.hypot(*(p2 - p1).T)
    b = np.hypot(*(p3 - p2).T)
    c = np.hypot(*(p3 - p1).T)
    cross = (p2 - p1)[:, 0] * (p3 - p1)[:, 1] - (p2 - p1)[:, 1] * (p3 - p1)[:, 0]
    denom = a * b * c
    k = np.where(denom > 1e-12, 2.0 * np.abs(cross) / np.where(denom > 1e-12, denom, 1.0), 0.0)
    return k, a + b


def path_metrics(traj, desired_speed: float | None = None, scenario=None) -> dict:
    """Metrics of a trajectory (a Trajectory or (N, 4) poses).

    Keys: length (m), cusps (count), max_curvature (1/m), normalized_curvature, aol (1/m),
    duration (s), mean_speed (m/s, length / duration), max_speed_error (max over segments of
    |speed - desired_speed|, m/s; NaN without ``desired_speed``), min_clearance_static and
    min_clearance_moving (m, from ``check_trajectory``; NaN without ``scenario``).
    """
    tr = traj if isinstance(traj, Trajectory) else Trajectory.from_poses(traj)
    xy = _polyline(tr)
    length = tr.length
    turns = _turns(xy)
    k, spans = _triple_curvatures(xy, CURVATURE_STEP)
    out = {
        "length": float(length),
        "cusps": int(np.sum(np.abs(turns) > CUSP_ANGLE)),
        "max_curvature": float(k.max()) if k.size else 0.0,
        "normalized_curvature": float(np.sum(k * spans)),
        "aol": float(np.sum(np.abs(turns)) / length) if length > 0 else 0.0,
        "duration": tr.duration,
        "mean_speed": float(length / tr.duration),
        "max_speed_error": float("nan"),
        "min_clearance_static": float("nan"),
        "min_clearance_moving": float("nan"),
    }
    if desired_speed is not None:
        out["max_speed_error"] = float(np.max(np.abs(tr.speeds - float(desired_speed))))
    if scenario is not None:
        from dnfomp_nlp.geometry import check_trajectory

        report = check_trajectory(scenario, tr)
        out["min_clearance_static"] = report.min_clearance_static
        out["min_clearance_moving"] = report.min_clearance_moving
    return out
