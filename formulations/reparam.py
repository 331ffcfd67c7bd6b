"""Trajectory reparametrisation of the Adam baseline (numpy, pose arrays (N, 4): x m, y m, theta rad, t s).

DNFOMP (paper eq. 5) first aligns the times uniformly, ``t_i = i t_N / (N - 1)``, then re-samples the
poses by interpolation. Two readings of 'interpolation' are offered:

- ``arclength`` (NFOMP's re-sampling): poses uniform in (x, y) arc length, so with uniform times every
  segment is driven at the same speed ``L / t_N``; the speed profile is reset at each reparametrisation.
- ``time``: poses interpolated at the uniform times from the current (t_i, pose_i) curve, which keeps
  the speed profile in the spacing of the poses.

Headings are interpolated on the unwrapped sequence and wrapped back to [-pi, pi). Start and goal poses
and the start time are kept exactly. Segment quantities (Lagrange multipliers, one per segment) move
with the segment midpoints.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from formulations import se2


def cumulative_arclength(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative (x, y) path length from the start, m."""
    return se2.cumulative_arclength(poses[:, 0], poses[:, 1])


def _interp_poses(param: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at ``query`` values of a non-decreasing parameter ``param`` (N,), heading the short way;
    the end poses exactly."""
    out = se2.interp_poses(query, param, poses)
    out[0], out[-1] = poses[0], poses[-1]
    return out


def _segment_values(values: np.ndarray, old_param: np.ndarray, new_param: np.ndarray) -> np.ndarray:
    """Move per-segment values (N - 1,) from old to new segment midpoints (both in the old parameter)."""
    old_mid = (old_param[1:] + old_param[:-1]) / 2
    new_mid = (new_param[1:] + new_param[:-1]) / 2
    return np.interp(new_mid, old_mid, values)


def _uniform_times(poses: np.ndarray, t_end: float) -> np.ndarray:
    return poses[0, 3] + (t_end - poses[0, 3]) * np.linspace(0.0, 1.0, poses.shape[0])


def reparam_arclength(
    poses: np.ndarray, segment_values: list[np.ndarray], min_duration: float
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Uniform times over [t_0, t_N], then poses uniform in (x, y) arc length.

    min_duration (s): floor on t_N - t_0, so that a goal time pushed below the start stays usable.
    Returns the new poses (N, 4) and the segment values moved with their segments.
    """
    s = cumulative_arclength(poses)
    if s[-1] <= 0.0:
        return poses.copy(), [v.copy() for v in segment_values]
    target = np.linspace(0.0, s[-1], poses.shape[0])
    out = _interp_poses(s, poses, target)
    out[:, 3] = _uniform_times(poses, max(poses[-1, 3], poses[0, 3] + min_duration))
    return out, [_segment_values(v, s, target) for v in segment_values]


def reparam_time(
    poses: np.ndarray, segment_values: list[np.ndarray], min_duration: float
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Uniform times over [t_0, t_N], poses interpolated at them (the speed profile is kept).

    Times that went out of order during the Adam steps are made non-decreasing first.
    """
    t = np.maximum.accumulate(poses[:, 3])
    t_end = max(t[-1], t[0] + min_duration)
    target = _uniform_times(poses, t_end)
    out = _interp_poses(t, poses, target)
    out[:, 3] = target
    return out, [_segment_values(v, t, target) for v in segment_values]


ReparamFn = Callable[[np.ndarray, list[np.ndarray], float], tuple[np.ndarray, list[np.ndarray]]]

REPARAMETRISATIONS: dict[str, ReparamFn] = {"arclength": reparam_arclength, "time": reparam_time}


def times_at_speed(poses: np.ndarray, speed: float) -> np.ndarray:
    """Poses with t_i = t_0 + s_i / speed (s_i the arc length): the static NFOMP timing, speed in m/s.

    Repeated positions get a tiny time step so that the times stay strictly increasing.
    """
    s = cumulative_arclength(poses)
    ds = np.maximum(np.diff(s), 1e-6 * max(s[-1], 1.0))
    out = poses.copy()
    out[:, 3] = poses[0, 3] + np.concatenate([[0.0], np.cumsum(ds)]) / speed
    return out
