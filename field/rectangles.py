"""Exact rectangle-rectangle geometry in numpy: overlap, signed distance, boundary samples.

The ego (length ``le``, width ``we``, m) sits at ``(dx, dy)`` in the centre frame of an obstacle
(``lo`` x ``wo``, length along x) with relative heading ``dtheta`` (rad). The two overlap exactly
when the ego centre lies in the Minkowski sum ``M = A + B(dtheta)`` of the obstacle rectangle A
and the ego rectangle B turned by dtheta (B is centrally symmetric, so ``-B = B``). M is a convex
octagon (a rectangle when the headings are parallel or perpendicular) whose edge normals are the
four normals of each rectangle, so

- overlap (touching counts) iff every separating-axis gap is <= 0,
- the signed distance of the ego centre to M is the rectangles' signed distance: the Euclidean
  separation when apart, minus the penetration depth (the shortest translation that separates
  them) when they overlap.

Rows of the ``(K, 7)`` sample arrays: ``dx, dy, dtheta, lo, wo, le, we``.
"""

from __future__ import annotations

import numpy as np


def _check(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 7:
        raise ValueError(
            f"samples must have shape (K, 7) with columns dx, dy, dtheta, lo, wo, le, we; got {x.shape}"
        )
    if np.any(x[:, 3:] <= 0):
        raise ValueError("rectangle lengths and widths must be > 0")
    return x


def sat_gaps(x) -> np.ndarray:
    """``(K, 4)`` separating-axis gaps (m) along the obstacle's x, y and the ego's x, y axes.

    A positive gap is a separating axis; the rectangles overlap iff all four are <= 0.
    """
    x = _check(x)
    dx, dy, th, lo, wo, le, we = x.T
    c, s = np.abs(np.cos(th)), np.abs(np.sin(th))
    ex = dx * np.cos(th) + dy * np.sin(th)
    ey = -dx * np.sin(th) + dy * np.cos(th)
    return np.stack(
        [
            np.abs(dx) - 0.5 * (lo + le * c + we * s),
            np.abs(dy) - 0.5 * (wo + le * s + we * c),
            np.abs(ex) - 0.5 * (le + lo * c + wo * s),
            np.abs(ey) - 0.5 * (we + lo * s + wo * c),
        ],
        axis=1,
    )


def overlap(x) -> np.ndarray:
    """``(K,)`` bool: do the rectangles overlap (touching counts, as in the scenario geometry)?"""
    return np.all(sat_gaps(x) <= 0, axis=1)


def minkowski_polygon(x) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(K, 8, 2)`` (counter-clockwise, in the obstacle frame) of M and the outward unit
    normal ``(K, 8, 2)`` of edge j, which runs from vertex j - 1 to vertex j.

    With parallel or perpendicular headings some edges have zero length (M is a rectangle).
    """
    x = _check(x)
    th, lo, wo, le, we = x[:, 2], x[:, 3], x[:, 4], x[:, 5], x[:, 6]
    quarter = np.floor(th / (0.5 * np.pi))
    psi = th - quarter * 0.5 * np.pi  # in [0, pi/2); B turned by a quarter is B with swapped sides
    odd = (quarter.astype(np.int64) % 2) == 1
    b1 = np.where(odd, 0.5 * we, 0.5 * le)
    b2 = np.where(odd, 0.5 * le, 0.5 * we)
    a1, a2 = 0.5 * lo, 0.5 * wo
    q = np.arange(4) * 0.5 * np.pi
    normals_ang = np.stack([q[None, :].repeat(len(th), 0), psi[:, None] + q], axis=2).reshape(-1, 8)
    nxt = np.concatenate([normals_ang[:, 1:], normals_ang[:, :1] + 2 * np.pi], axis=1)
    mid = 0.5 * (normals_ang + nxt)  # direction of the vertex between normals j and j + 1
    dxv, dyv = np.cos(mid), np.sin(mid)
    # support points of A and of B (turned by psi) in the direction (dxv, dyv)
    ax, ay = a1[:, None] * np.sign(np.round(dxv, 12)), a2[:, None] * np.sign(np.round(dyv, 12))
    cp, sp = np.cos(psi)[:, None], np.sin(psi)[:, None]
    lx, ly = cp * dxv + sp * dyv, -sp * dxv + cp * dyv
    ux, uy = b1[:, None] * np.sign(np.round(lx, 12)), b2[:, None] * np.sign(np.round(ly, 12))
    bx, by = cp * ux - sp * uy, sp * ux + cp * uy
    # vertex j lies between normals j and j + 1: going counter-clockwise it ends edge j
    verts = np.stack([ax + bx, ay + by], axis=2)
    return verts, np.stack([np.cos(normals_ang), np.sin(normals_ang)], axis=2)


def _edges(x):
    ends, normals = minkowski_polygon(x)
    starts = np.roll(ends, 1, axis=1)
    return starts, ends, normals


def signed_distance(x) -> np.ndarray:
    """``(K,)`` exact signed distance (m): separation when apart, -penetration depth when overlapping."""
    x = _check(x)
    gaps = sat_gaps(x)
    inside = np.all(gaps <= 0, axis=1)
    starts, ends, _ = _edges(x)
    p = x[:, None, 0:2]
    e = ends - starts
    ee = np.einsum("kjd,kjd->kj", e, e)
    u = np.clip(np.einsum("kjd,kjd->kj", p - starts, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    dist = np.linalg.norm(p - starts - u[..., None] * e, axis=2).min(axis=1)
    return np.where(inside, gaps.max(axis=1), dist)


def boundary_points(x, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A point uniform (by length) on the boundary of M for every sample, and its outward normal.

    Only the sizes and dtheta of ``x`` are used. Returns ``(points (K, 2), normals (K, 2))``.
    """
    starts, ends, normals = _edges(x)
    lengths = np.linalg.norm(ends - starts, axis=2)
    cum = np.cumsum(lengths, axis=1)
    pick = rng.random(len(cum)) * cum[:, -1]
    j = np.minimum((cum < pick[:, None]).sum(axis=1), 7)
    t = rng.random(len(cum))[:, None]
    rows = np.arange(len(cum))
    pts = starts[rows, j] + t * (ends[rows, j] - starts[rows, j])
    return pts, normals[rows, j]
