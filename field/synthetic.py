"""A synthetic collision problem for tests and benchmarks (no scenario code).

A 100 x 100 m map; a disc of radius 5 m moving along y = 50 from x = 0 at t = 0 to x = 100 at
t = 20 s; a static box [55, 70] x [35, 50]; the ego is three discs of radius 1.2 m along its
heading (centres at -1.5, 0, +1.5 m), so labels depend on x, y, theta and t. Leaving the map is a
collision. The reference trajectory drives diagonally from (5, 10) to (95, 90) in 20 s and meets
the moving disc around t = 10 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOUNDS = (0.0, 0.0, 100.0, 100.0)
T_RANGE = (0.0, 20.0)
DISC_RADIUS = 5.0
DISC_SPEED = 5.0  # m/s along +x on y = 50
BOX = (55.0, 35.0, 70.0, 50.0)
EGO_OFFSETS = (-1.5, 0.0, 1.5)
EGO_RADIUS = 1.2


def _dist_to_box(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    dx = np.maximum(np.maximum(BOX[0] - px, px - BOX[2]), 0)
    dy = np.maximum(np.maximum(BOX[1] - py, py - BOX[3]), 0)
    return np.hypot(dx, dy)


def label(poses: np.ndarray, dynamic: bool = True) -> np.ndarray:
    """Exact collision labels ``(K,) bool`` of ``(K, 4)`` poses; ``dynamic=False`` drops the disc."""
    p = np.asarray(poses, dtype=np.float64)
    out = np.zeros(p.shape[0], dtype=bool)
    for off in EGO_OFFSETS:
        cx = p[:, 0] + off * np.cos(p[:, 2])
        cy = p[:, 1] + off * np.sin(p[:, 2])
        out |= (cx < BOUNDS[0] + EGO_RADIUS) | (cx > BOUNDS[2] - EGO_RADIUS)
        out |= (cy < BOUNDS[1] + EGO_RADIUS) | (cy > BOUNDS[3] - EGO_RADIUS)
        out |= _dist_to_box(cx, cy) < EGO_RADIUS
        if dynamic:
            disc_x = DISC_SPEED * p[:, 3]
            out |= np.hypot(cx - disc_x, cy - 50.0) < DISC_RADIUS + EGO_RADIUS
    return out


def _signed_to_box(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points to the static box: positive outside, minus the depth inside."""
    inside = np.minimum.reduce([px - BOX[0], BOX[2] - px, py - BOX[1], BOX[3] - py])
    return np.where(inside > 0, -inside, _dist_to_box(px, py))


def static_distance(poses: np.ndarray) -> np.ndarray:
    """``(K,)`` signed distance (m) of the ego's discs to the static map (the box and the outside of the
    map): the smallest over the discs of (centre's signed distance - radius); negative when colliding,
    so its sign is ``label(poses, dynamic=False)``'s."""
    p = np.asarray(poses, dtype=np.float64)
    out = np.full(p.shape[0], np.inf)
    for off in EGO_OFFSETS:
        cx = p[:, 0] + off * np.cos(p[:, 2])
        cy = p[:, 1] + off * np.sin(p[:, 2])
        edge = np.minimum.reduce([cx - BOUNDS[0], BOUNDS[2] - cx, cy - BOUNDS[1], BOUNDS[3] - cy])
        out = np.minimum(out, np.minimum(edge, _signed_to_box(cx, cy)) - EGO_RADIUS)
    return out


def trajectory(n: int = 100, offset: float = 0.0) -> np.ndarray:
    """``(n, 4)`` reference trajectory; ``offset`` (m) shifts it perpendicular to its direction."""
    s = np.linspace(0.0, 1.0, n)
    start, goal = np.array([5.0, 10.0]), np.array([95.0, 90.0])
    d = goal - start
    normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    xy = start + s[:, None] * d + offset * normal * np.sin(np.pi * s)[:, None]
    theta = np.full(n, np.arctan2(d[1], d[0]))
    return np.column_stack([xy, theta, s * T_RANGE[1]])


@dataclass(frozen=True)
class SyntheticProblem:
    bounds: tuple[float, float, float, float] = BOUNDS
    t_range: tuple[float, float] = T_RANGE

    @staticmethod
    def label_fn(poses: np.ndarray) -> np.ndarray:
        return label(poses)

    @staticmethod
    def trajectory(n: int = 100, offset: float = 0.0) -> np.ndarray:
        return trajectory(n, offset)
