"""Grid-search initial trajectory: shortest 8-connected path on an inflated occupancy grid.

The grid's node at a cell centre is free when a disc of radius ``ego.width / 2 + margin`` around
it lies in free space: inside the bounds, off every static polygon and, when given, inside the
drivable area (exact distances from shapely geometry, not a rasterisation). Diagonal moves need
both orthogonal neighbours free, so the path never squeezes between two occupied cells.

Shortest paths come from ``scipy.sparse.csgraph.dijkstra`` on the graph of free cells (C speed;
the whole grid is searched once, which for a 300 x 300 m map at 0.5 m takes a fraction of a
second). The cell path is then shortened by line-of-sight shortcuts through free cells (the 8-
connected staircase is not a useful initial guess), resampled at uniform arc length, and given
headings from the path direction and times at the desired speed.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from dnfomp_nlp.geometry import _static, _truncated_sdf
from dnfomp_nlp.lru import Lru
from dnfomp_nlp.trajectory import Trajectory
from formulations.se2 import cumulative_arclength, wrap_angle

_STEPS = ((1, 0), (0, 1), (1, 1), (1, -1))  # the other four are their reverses


def free_grid(scenario, resolution: float = 0.5, inflation: float = 1.45):
    """Inflated occupancy: a cell is free when a disc of radius ``inflation`` (m) at its centre
    lies in free space.

    Returns ``(free (nx, ny) bool, xs (nx,), ys (ny,))`` with the cell centres in m. Where the
    collision test's distance grid (``dnfomp_nlp.geometry``, cached per map) has nodes ``resolution``
    apart and reaches ``inflation``, its nodes are the cell centres (the same exact distances,
    computed once for both); otherwise the distances are computed here.
    """
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution}")
    xmin, ymin, xmax, ymax = scenario.bounds
    if math.floor((xmax - xmin) / resolution) < 2 or math.floor((ymax - ymin) / resolution) < 2:
        raise ValueError(f"resolution {resolution} m is too coarse for bounds {list(scenario.bounds)}")
    need = float(inflation)
    shared = _shared_nodes(scenario, resolution, need)
    if shared is not None:
        return shared
    nx = int(math.floor((xmax - xmin) / resolution))
    ny = int(math.floor((ymax - ymin) / resolution))
    xs = xmin + (np.arange(nx) + 0.5) * resolution
    ys = ymin + (np.arange(ny) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    edge = np.minimum.reduce([gx - xmin, xmax - gx, gy - ymin, ymax - gy])
    free = edge > need
    for region in _static(scenario).regions:
        free &= _truncated_sdf(region.geom, xs, ys, cutoff=need + 1.0) > need
    return free, xs, ys


def _shared_nodes(scenario, resolution: float, need: float):
    """``free_grid`` on the nodes of geometry's distance grids inside the bounds, or None when those
    grids are spaced differently or truncated below ``need``."""
    geo = _static(scenario)
    grids = [geo.grid_for(region) for region in geo.regions]
    if not grids or abs(grids[0].h - resolution) > 1e-9:
        return None
    xmin, ymin, xmax, ymax = scenario.bounds
    g = grids[0]
    xs_all = g.x0 + g.h * np.arange(g.sd.shape[0])
    ys_all = g.y0 + g.h * np.arange(g.sd.shape[1])
    ii = np.flatnonzero((xs_all > xmin) & (xs_all < xmax))
    jj = np.flatnonzero((ys_all > ymin) & (ys_all < ymax))
    xs, ys = xs_all[ii], ys_all[jj]
    edge = np.minimum(np.minimum(xs - xmin, xmax - xs)[:, None], np.minimum(ys - ymin, ymax - ys)[None, :])
    free = edge > need
    for grid in grids:
        sd = grid.sd[ii[0]:ii[-1] + 1, jj[0]:jj[-1] + 1]
        # the grid stores distances clipped at its cutoff: it cannot tell "far enough" beyond it
        if need >= float(np.max(np.abs(grid.sd))) - 1e-6:
            return None
        free &= sd > need
    return free, xs, ys


#: graphs built per process, by the free mask's bytes and the spacing: a map's free cells are the same
#: for every plan on it (7-14 ms a build for a 300 m city map at 1 m)
_GRAPHS = Lru(8)


def _graph(free: np.ndarray, h: float):
    """:func:`_build_graph`, kept per process for the same free mask and spacing (read-only results)."""
    key = (free.shape, hashlib.sha1(np.packbits(free)).digest(), float(h))
    cached = _GRAPHS.get(key)
    if cached is not None:
        return cached
    graph, ids = _build_graph(free, h)
    ids.setflags(write=False)  # shared between plans
    return _GRAPHS.put(key, (graph, ids))


def _build_graph(free: np.ndarray, h: float):
    """Symmetric 8-connected graph (CSR) of the free cells and the cell -> node id map (-1 occupied)."""
    nx, ny = free.shape
    ids = np.full(free.shape, -1, dtype=np.int64)
    ids[free] = np.arange(int(free.sum()))
    rows, cols, wts = [], [], []
    for di, dj in _STEPS:
        src_i = slice(max(0, -di), nx - max(0, di))
        src_j = slice(max(0, -dj), ny - max(0, dj))
        dst_i = slice(max(0, di), nx + min(0, di))
        dst_j = slice(max(0, dj), ny + min(0, dj))
        ok = free[src_i, src_j] & free[dst_i, dst_j]
        if di and dj:  # no corner cutting: both orthogonal neighbours must be free too
            ok &= free[dst_i, src_j] & free[src_i, dst_j]
        src = ids[src_i, src_j][ok]
        dst = ids[dst_i, dst_j][ok]
        w = h * (math.sqrt(2.0) if di and dj else 1.0)
        rows += [src, dst]
        cols += [dst, src]
        wts.append(np.full(2 * src.size, w))
    n = int(free.sum())
    g = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return g, ids


def _nearest_free(free: np.ndarray, xs: np.ndarray, ys: np.ndarray, x: float, y: float, what: str,
                  radius: float) -> tuple[int, int]:
    h = xs[1] - xs[0]
    i = int(np.clip(np.rint((x - xs[0]) / h), 0, xs.size - 1))
    j = int(np.clip(np.rint((y - ys[0]) / h), 0, ys.size - 1))
    if free[i, j]:
        return i, j
    r = int(math.ceil(radius / h))
    i0, i1, j0, j1 = max(0, i - r), min(xs.size, i + r + 1), max(0, j - r), min(ys.size, j + r + 1)
    win = free[i0:i1, j0:j1]
    if not win.any():
        raise ValueError(
            f"no A* path: the {what} ({x:.2f}, {y:.2f}) has no cell with room for the car within {radius} m"
        )
    wi, wj = np.nonzero(win)
    d = np.hypot(xs[i0 + wi] - x, ys[j0 + wj] - y)
    k = int(np.argmin(d))
    return i0 + int(wi[k]), j0 + int(wj[k])


def _segment_free(free, xs, ys, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which segments a -> b[j] (b: (M, 2)) stay on free cells (sampled at a quarter cell)."""
    h = xs[1] - xs[0]
    lengths = np.hypot(b[:, 0] - a[0], b[:, 1] - a[1])
    m = max(2, int(math.ceil(lengths.max() / (0.25 * h))) + 1)
    u = np.linspace(0.0, 1.0, m)
    px = a[0] + u[None, :] * (b[:, 0:1] - a[0])
    py = a[1] + u[None, :] * (b[:, 1:2] - a[1])
    i = np.clip(np.rint((px - xs[0]) / h).astype(np.int64), 0, xs.size - 1)
    j = np.clip(np.rint((py - ys[0]) / h).astype(np.int64), 0, ys.size - 1)
    return free[i, j].all(axis=1)


def _shortcut(points: np.ndarray, free, xs, ys, window: int = 600, stride: int = 8) -> np.ndarray:
    """Greedy line-of-sight simplification: from each kept point jump to the furthest visible one.

    Candidates are tested coarse to fine (every ``stride``-th point first, then the points up to
    the next coarse one past the furthest visible), which finds the same jump wherever visibility
    does not come back after a blocked stretch shorter than ``stride`` points, at an eighth of
    the cost of testing all of them."""
    keep = [0]
    a = 0
    n = points.shape[0]
    while a < n - 1:
        end = min(n, a + 1 + window)
        coarse = np.unique(np.concatenate([np.arange(a + 1, end, stride), [end - 1]]))
        vis = _segment_free(free, xs, ys, points[a], points[coarse])
        base = int(coarse[np.flatnonzero(vis)[-1]]) if vis.any() else a + 1
        fine = np.arange(base + 1, min(end, base + stride))
        nxt = base
        if fine.size:
            vis = _segment_free(free, xs, ys, points[a], points[fine])
            if vis.any():
                nxt = int(fine[np.flatnonzero(vis)[-1]])
        keep.append(nxt)
        a = nxt
    return points[keep]


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    s = cumulative_arclength(poly[:, 0], poly[:, 1])
    sq = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(sq, s, poly[:, 0]), np.interp(sq, s, poly[:, 1])], axis=1)


def _headings(xy: np.ndarray, theta0: float, theta1: float, smooth: int = 2) -> np.ndarray:
    d = np.gradient(xy, axis=0)
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    if smooth > 0 and th.size > 2 * smooth + 1:
        k = 2 * smooth + 1
        padded = np.concatenate([np.full(smooth, th[0]), th, np.full(smooth, th[-1])])
        th = np.convolve(padded, np.ones(k) / k, mode="valid")
    # the ends are the fixed start and goal headings, on the branch nearest their neighbours
    th[0] = th[1] + wrap_angle(theta0 - th[1])
    th[-1] = th[-2] + wrap_angle(theta1 - th[-2])
    return th


def _search(scenario, resolution: float, inflation: float):
    """Shortest free-cell polyline (P, 2) from start to goal, or None when they do not connect."""
    free, xs, ys = free_grid(scenario, resolution, inflation)
    st, gl = scenario.start, scenario.goal
    reach = scenario.ego.length
    try:
        si, sj = _nearest_free(free, xs, ys, st.x, st.y, "start", reach)
        gi, gj = _nearest_free(free, xs, ys, gl.x, gl.y, "goal", reach)
    except ValueError:
        return None
    graph, ids = _graph(free, xs[1] - xs[0])
    s_id, g_id = int(ids[si, sj]), int(ids[gi, gj])
    dist, pred = dijkstra(graph, directed=True, indices=s_id, return_predecessors=True)
    if not np.isfinite(dist[g_id]):
        return None
    chain = [g_id]
    while chain[-1] != s_id:
        chain.append(int(pred[chain[-1]]))
    fi, fj = np.nonzero(free)
    order = np.array(chain[::-1])
    cells = np.stack([xs[fi[order]], ys[fj[order]]], axis=1)
    poly = np.concatenate([[[st.x, st.y]], cells, [[gl.x, gl.y]]])
    step = np.hypot(*np.diff(poly, axis=0).T)
    poly = poly[np.concatenate([[True], step > 1e-9])]
    if poly.shape[0] < 2:
        raise ValueError("start and goal positions coincide; nothing to plan")
    return _shortcut(poly, free, xs, ys)


def astar_trajectory(scenario, n_poses: int = 100, resolution: float = 0.5,
                     margin: float = 0.5) -> Trajectory:
    """Shortest grid path from start to goal as a Trajectory of ``n_poses`` poses.

    The search first keeps the car's whole circumscribed disc (plus half a cell diagonal) off the
    static map, so the path is collision-free at any heading, corners included; where that
    leaves no way through (narrow lanes, e.g. CommonRoad lanelets), it falls back to a disc of
    half the car's width plus ``margin`` (m). ``resolution`` (m) is the cell size.
    Poses are uniform in arc length, headings follow the path direction (lightly smoothed; the
    first and last are exactly the start and goal headings), times are arc length over the
    desired speed. Raises ValueError when no path exists.
    """
    if int(n_poses) != n_poses or n_poses < 2:
        raise ValueError(f"n_poses must be an integer >= 2, got {n_poses}")
    ego = scenario.ego
    safe = 0.5 * math.hypot(ego.length, ego.width) + resolution * math.sqrt(0.5)
    tight = 0.5 * ego.width + margin
    poly = None
    for inflation in sorted({safe, tight}, reverse=True):
        poly = _search(scenario, resolution, inflation)
        if poly is not None:
            break
    st, gl = scenario.start, scenario.goal
    if poly is None:
        raise ValueError(
            f"no A* path from start ({st.x:.1f}, {st.y:.1f}) to goal ({gl.x:.1f}, {gl.y:.1f}) in "
            f"scenario {scenario.name!r}: free space with room for half the car's width "
            f"({0.5 * ego.width} m) plus margin {margin} m does not connect them"
        )
    xy = _resample(poly, int(n_poses))
    theta = _headings(xy, st.theta, gl.theta)
    s = cumulative_arclength(xy[:, 0], xy[:, 1])
    return Trajectory(xy[:, 0], xy[:, 1], theta, s / ego.desired_speed)
