"""Training-point samplers around a trajectory (NFOMP's batch composition), pure numpy.

All functions take an explicit ``numpy.random.Generator`` and return ``(K, 4)`` float64 poses
``(x m, y m, theta rad, t s)``.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def check_poses(poses, name: str = "poses", min_rows: int = 1) -> np.ndarray:
    """``poses`` as a finite ``(K, 4)`` float64 array; ValueError otherwise."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < min_rows:
        raise ValueError(
            f"{name} must have shape (K >= {min_rows}, 4) with columns x, y, theta, t; got {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or inf")
    return p


def add_noise(
    poses: np.ndarray, rng: np.random.Generator, sigma_xy: float, sigma_theta: float, sigma_t: float
):
    """Gaussian noise on (x, y), theta and t (metres, radians, seconds), independent per pose."""
    k = poses.shape[0]
    sig = np.array([sigma_xy, sigma_xy, sigma_theta, sigma_t])
    return poses + rng.standard_normal((k, 4)) * sig


def segment_points(traj: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniformly random point on each of the N - 1 segments, ``(N - 1, 4)``.

    Interpolates between consecutive poses (theta along the short way), never past the segment
    end (the dynamic prototype's ``p[i+1] + u (p[i+1] - p[i])`` extrapolated).
    """
    u = rng.random((traj.shape[0] - 1, 1))
    d = np.diff(traj, axis=0)
    d[:, 2] = wrap_angle(d[:, 2])
    return traj[:-1] + u * d


def uniform_points(n: int, bounds, t_range, rng: np.random.Generator) -> np.ndarray:
    """``(n, 4)`` poses uniform over the map bounds, all headings and the time range."""
    xmin, ymin, xmax, ymax = bounds
    lo = np.array([xmin, ymin, -np.pi, t_range[0]])
    hi = np.array([xmax, ymax, np.pi, t_range[1]])
    return lo + (hi - lo) * rng.random((n, 4))


def replay_weights(prob: np.ndarray, age: np.ndarray, decay: float) -> np.ndarray:
    """NFOMP's resampling weight of a buffered point: ``sigmoid(F) * exp(-decay * age)``."""
    return prob * np.exp(-decay * age)


def resample_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices drawn with replacement in proportion to ``weights`` (uniform if all zero)."""
    total = float(np.sum(weights))
    if total <= 0 or not np.isfinite(total):
        return rng.integers(0, weights.shape[0], size=n)
    return rng.choice(weights.shape[0], size=n, replace=True, p=weights / total)
