"""Exact collision ground truth for the ego rectangle, vectorised over many poses.

A pose is a row ``(x, y, theta, t)`` (m, m, rad, s) giving the centre and heading of the ego
rectangle (length along the heading). It collides when its closed footprint

- reaches outside the map bounds ("bounds"),
- intersects a static restricted polygon ("static"),
- leaves the union of the drivable polygons, when the scenario has them ("drivable"),
- intersects moving obstacle i's rectangle at the same time t ("moving:i").

Speed: the static part goes through a per-scenario signed-distance grid (exact distances from the
grid nodes to the restricted set, computed once by shapely and cached on the scenario). The ego
rectangle is covered by a few discs and contains a few smaller ones; since a distance function is
1-Lipschitz, a node's distance minus half a cell diagonal bounds the distance at any pose near
it, which decides most poses as certainly free or certainly colliding. Only the poses in the thin
undecided band go to shapely's exact polygon intersection. Moving obstacles are rectangles: an
exact separating-axis test in numpy.
"""

from __future__ import annotations

import hashlib
import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
import shapely

from dnfomp_nlp.lru import Lru
from formulations.se2 import as_poses

#: prepared static maps kept, least recently used first out (a replanning loop reuses one)
_STATIC_CACHE_SIZE = 8
#: a node grid is worth building from this many poses on; fewer go straight to shapely
_GRID_MIN_POSES = 256
#: at most this many nodes per grid axis (keeps the one-off build cost bounded on large maps)
_GRID_MAX_NODES_PER_AXIS = 700
_GRID_SPACING = 0.5  # m
#: the drivable union is closed morphologically (grown, then shrunk back, mitred corners) by this
#: much, so that lanelets which share an edge up to rounding leave no sliver of "non-drivable"
#: between them, while the outer edges stay where they are
_DRIVABLE_WELD = 1e-3  # m


# ----------------------------------------------------------------------------- footprints
def _as_poses(poses) -> np.ndarray:
    return as_poses(poses)


def rectangle_corners(x, y, theta, length: float, width: float) -> np.ndarray:
    """Corners (K, 4, 2) of rectangles centred at (x, y) with heading theta, counter-clockwise."""
    c, s = np.cos(theta), np.sin(theta)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    cx = x[:, None] + c[:, None] * local[:, 0] - s[:, None] * local[:, 1]
    cy = y[:, None] + s[:, None] * local[:, 0] + c[:, None] * local[:, 1]
    return np.stack([cx, cy], axis=2)


def _rect_polygons(corners: np.ndarray) -> np.ndarray:
    return shapely.polygons(corners)


def _rects_overlap(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangle pairs (K, 4, 2) vs (K, 4, 2); touching counts as overlap."""
    overlap = np.ones(ca.shape[0], dtype=bool)
    for corners in (ca, cb):
        for e in (1, 3):  # two edge directions give the two normals of a rectangle
            axis = corners[:, e, :] - corners[:, 0, :]
            pa = np.einsum("kij,kj->ki", ca, axis)
            pb = np.einsum("kij,kj->ki", cb, axis)
            overlap &= (pa.max(axis=1) >= pb.min(axis=1)) & (pb.max(axis=1) >= pa.min(axis=1))
    return overlap


# ----------------------------------------------------------------------------- static prepared data
@dataclass
class _Grid:
    x0: float
    y0: float
    h: float
    sd: np.ndarray  # (nx, ny) signed distance at nodes, m (negative inside the restricted set)


class _Region:
    """One restricted area ("static" or "drivable") with its exact geometry and a lazy SDF grid."""

    def __init__(self, what: str, geom) -> None:
        self.what = what
        self.geom = geom
        shapely.prepare(self.geom)
        self.pieces = np.asarray(shapely.get_parts(geom))
        self.tree = shapely.STRtree(self.pieces)
        self.grid: _Grid | None = None

    def distance(self, geoms: np.ndarray) -> np.ndarray:
        """Distance (K,) from each geometry to this region (0 when they intersect)."""
        idx, dist = self.tree.query_nearest(geoms, return_distance=True, all_matches=False)
        out = np.full(len(geoms), np.inf)
        np.minimum.at(out, idx[0], dist)
        return out

    def build_grid(self, bounds: tuple, pad: float, reach: float) -> _Grid:
        """Signed distance at the nodes of a grid over bounds + pad, truncated beyond what a test
        of radius ``reach`` (m) can use."""
        if self.grid is None:
            xmin, ymin, xmax, ymax = bounds
            extent = max(xmax - xmin, ymax - ymin) + 2 * pad
            h = max(_GRID_SPACING, extent / (_GRID_MAX_NODES_PER_AXIS - 1))
            xs = np.arange(xmin - pad, xmax + pad + h, h)
            ys = np.arange(ymin - pad, ymax + pad + h, h)
            # a node's value matters only while |sd| < reach + slack (slack < h)
            cutoff = reach + 2.0 * h + 1.0
            self.grid = _Grid(float(xs[0]), float(ys[0]), h, _truncated_sdf(self.geom, xs, ys, cutoff))
        return self.grid


def _truncated_sdf(geom, xs: np.ndarray, ys: np.ndarray, cutoff: float) -> np.ndarray:
    """Exact signed distance to ``geom`` at nodes (xs x ys), clipped to [-cutoff, cutoff].

    Only nodes within ``cutoff`` of an edge need a distance, so each boundary edge updates the
    window of nodes around its bounding box: the cost scales with the boundary length, not
    with the number of nodes times the number of edges.
    """
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    dist = np.full(gx.shape, cutoff)
    h = xs[1] - xs[0]
    rings = shapely.get_rings(shapely.get_parts(geom))
    for ring in rings:
        pts = shapely.get_coordinates(ring)
        for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:], strict=True):
            i0 = max(0, int(np.floor((min(ax, bx) - cutoff - xs[0]) / h)))
            i1 = min(xs.size, int(np.ceil((max(ax, bx) + cutoff - xs[0]) / h)) + 1)
            j0 = max(0, int(np.floor((min(ay, by) - cutoff - ys[0]) / h)))
            j1 = min(ys.size, int(np.ceil((max(ay, by) + cutoff - ys[0]) / h)) + 1)
            if i0 >= i1 or j0 >= j1:
                continue
            px = gx[i0:i1, j0:j1] - ax
            py = gy[i0:i1, j0:j1] - ay
            ex, ey = bx - ax, by - ay
            ee = ex * ex + ey * ey
            u = np.clip((px * ex + py * ey) / ee, 0.0, 1.0) if ee > 0 else np.zeros_like(px)
            d = np.hypot(px - u * ex, py - u * ey)
            np.minimum(dist[i0:i1, j0:j1], d, out=dist[i0:i1, j0:j1])
    inside = shapely.contains_xy(geom, gx.ravel(), gy.ravel()).reshape(gx.shape)
    return np.where(inside, -dist, dist)


class _StaticGeometry:
    """Everything about a scenario's static map that collision tests need, built once."""

    def __init__(self, scenario) -> None:
        self.bounds = tuple(scenario.bounds)
        self.length = float(scenario.ego.length)
        self.width = float(scenario.ego.width)
        self.regions: list[_Region] = []
        if scenario.static_obstacles:
            polys = shapely.make_valid(np.array([shapely.Polygon(q) for q in scenario.static_obstacles]))
            self.regions.append(_Region("static", shapely.union_all(polys)))
        if scenario.drivable is not None:
            polys = shapely.make_valid(np.array([shapely.Polygon(q) for q in scenario.drivable]))
            driv = shapely.union_all(polys)
            driv = shapely.buffer(shapely.buffer(driv, _DRIVABLE_WELD, join_style="mitre"), -_DRIVABLE_WELD,
                                  join_style="mitre")
            outside = shapely.difference(shapely.box(*self.bounds), driv)
            if not outside.is_empty:
                self.regions.append(_Region("drivable", outside))
        # discs along the long axis: covering discs (free test) and inscribed discs (hit test)
        n = max(1, math.ceil(self.length / self.width))
        offsets = (np.arange(n) + 0.5) * self.length / n - 0.5 * self.length
        self.cover_offsets = offsets
        self.cover_radius = math.hypot(0.5 * self.length / n, 0.5 * self.width)
        reach = 0.5 * (self.length - self.width)
        self.inner_offsets = np.clip(offsets, -reach, reach)
        self.inner_radius = 0.5 * self.width

    def grid_for(self, region: _Region) -> _Grid:
        return region.build_grid(self.bounds, pad=self.length, reach=self.cover_radius)

    def region_masks(self, poses: np.ndarray, use_grid: bool) -> dict[str, np.ndarray]:
        """Exact mask (K,) per region for poses (K, 4)."""
        out = {}
        for region in self.regions:
            out[region.what] = self._region_mask(region, poses, use_grid)
        return out

    def _region_mask(self, region: _Region, poses: np.ndarray, use_grid: bool) -> np.ndarray:
        k = poses.shape[0]
        hit = np.zeros(k, dtype=bool)
        undecided = np.ones(k, dtype=bool)
        if use_grid and k:
            grid = self.grid_for(region)
            x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
            c, s = np.cos(th), np.sin(th)
            slack = grid.h * math.sqrt(0.5)
            nx, ny = grid.sd.shape
            free_all = np.ones(k, dtype=bool)
            on_grid = np.ones(k, dtype=bool)
            for off_c, off_i in zip(self.cover_offsets, self.inner_offsets, strict=True):
                sd_c, ok_c = _lookup(grid, x + c * off_c, y + s * off_c, nx, ny)
                free_all &= sd_c - slack > self.cover_radius
                on_grid &= ok_c
                sd_i, ok_i = _lookup(grid, x + c * off_i, y + s * off_i, nx, ny)
                hit |= ok_i & (sd_i + slack < self.inner_radius)
                on_grid &= ok_i
            free_all &= on_grid
            undecided = ~(free_all | hit)
        if np.any(undecided):
            p = poses[undecided]
            rects = _rect_polygons(rectangle_corners(p[:, 0], p[:, 1], p[:, 2], self.length, self.width))
            hit[undecided] = shapely.intersects(region.geom, rects)
        return hit

    def region_distances(self, rects: np.ndarray) -> np.ndarray:
        d = np.full(len(rects), np.inf)
        for region in self.regions:
            d = np.minimum(d, region.distance(rects))
        return d


def _lookup(grid: _Grid, x: np.ndarray, y: np.ndarray, nx: int, ny: int):
    i = np.rint((x - grid.x0) / grid.h).astype(np.int64)
    j = np.rint((y - grid.y0) / grid.h).astype(np.int64)
    ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    sd = grid.sd[np.clip(i, 0, nx - 1), np.clip(j, 0, ny - 1)]
    return sd, ok


_STATIC = Lru(_STATIC_CACHE_SIZE)  # static key -> _StaticGeometry
_KEYS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def static_key(scenario) -> str:
    """A hash (hex) of what the static collision test depends on: bounds, static polygons, drivable
    polygons and the ego footprint (length, width). Scenarios with equal keys share prepared data."""
    key = _KEYS.get(scenario)
    if key is None:
        h = hashlib.sha256()
        h.update(np.asarray(scenario.bounds, dtype=float).tobytes())
        h.update(np.asarray([scenario.ego.length, scenario.ego.width], dtype=float).tobytes())
        for tag, polys in (("static", scenario.static_obstacles), ("drivable", scenario.drivable or ())):
            h.update(tag.encode())
            for poly in polys:
                h.update(np.ascontiguousarray(poly, dtype=float).tobytes())
                h.update(b"|")
        h.update(b"none" if scenario.drivable is None else b"some")
        key = h.hexdigest()
        _KEYS[scenario] = key
    return key


def _static(scenario) -> _StaticGeometry:
    key = static_key(scenario)
    geo = _STATIC.get(key)
    return geo if geo is not None else _STATIC.put(key, _StaticGeometry(scenario))


# ----------------------------------------------------------------------------- masks
def _bounds_mask(bounds: tuple, corners: np.ndarray) -> np.ndarray:
    xmin, ymin, xmax, ymax = bounds
    cx, cy = corners[..., 0], corners[..., 1]
    return ((cx < xmin) | (cx > xmax) | (cy < ymin) | (cy > ymax)).any(axis=1)


def _moving_mask(scenario, poses: np.ndarray, index: int) -> np.ndarray:
    obs = scenario.moving_obstacles[index]
    ego = scenario.ego
    op = obs.pose_at(poses[:, 3])
    reach = math.hypot(ego.length, ego.width) / 2 + math.hypot(obs.length, obs.width) / 2
    near = (np.hypot(op[:, 0] - poses[:, 0], op[:, 1] - poses[:, 1]) <= reach) & obs.exists_at(poses[:, 3])
    hit = np.zeros(poses.shape[0], dtype=bool)
    if np.any(near):
        p, q = poses[near], op[near]
        ca = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], ego.length, ego.width)
        cb = rectangle_corners(q[:, 0], q[:, 1], q[:, 2], obs.length, obs.width)
        hit[near] = _rects_overlap(ca, cb)
    return hit


def component_masks(scenario, poses, include_moving: bool = True) -> dict[str, np.ndarray]:
    """Collision mask (K,) per cause: "bounds", "static", "drivable" (when present), "moving:i"."""
    p = _as_poses(poses)
    geo = _static(scenario)
    corners = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], geo.length, geo.width)
    out = {"bounds": _bounds_mask(geo.bounds, corners)}
    out.update(geo.region_masks(p, use_grid=p.shape[0] >= _GRID_MIN_POSES))
    if include_moving:
        for i in range(len(scenario.moving_obstacles)):
            out[f"moving:{i}"] = _moving_mask(scenario, p, i)
    return out


def collision_reasons(scenario, poses, include_moving: bool = True) -> list[str]:
    """Names of the causes for which any of ``poses`` collides (empty when all are free)."""
    return [k for k, m in component_masks(scenario, poses, include_moving).items() if np.any(m)]


def collision_mask(scenario, poses, include_moving: bool = True) -> np.ndarray:
    """(K,) bool: does the ego footprint at each pose (K, 4) collide? Exact.

    With ``include_moving=False`` the t column is ignored. Poses already out of bounds skip the
    other tests (the answer is known).
    """
    p = _as_poses(poses)
    geo = _static(scenario)
    corners = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], geo.length, geo.width)
    hit = _bounds_mask(geo.bounds, corners)
    use_grid = p.shape[0] >= _GRID_MIN_POSES
    for region in geo.regions:
        rest = np.flatnonzero(~hit)
        if rest.size == 0:
            break
        hit[rest] = geo._region_mask(region, p[rest], use_grid)
    if include_moving:
        for i in range(len(scenario.moving_obstacles)):
            rest = np.flatnonzero(~hit)
            if rest.size == 0:
                break
            hit[rest] = _moving_mask(scenario, p[rest], i)
    return hit


def check_scenario(scenario):
    """``scenario`` itself, once its start is free at t = 0 (moving obstacles included) and its goal
    pose is free of the static map (the arrival time is free, so moving obstacles there are fine).

    Raises ValueError naming the pose and what it hits. ``plan()`` and the file loaders call it
    before any work; the Scenario constructor checks only the data.
    """
    for key, t in (("start", 0.0), ("goal", None)):
        p = getattr(scenario, key)
        pose = np.array([[p.x, p.y, p.theta, 0.0 if t is None else t]])
        reasons = collision_reasons(scenario, pose, include_moving=t is not None)
        if reasons:
            raise ValueError(
                f"{key} pose ({p.x:.3f}, {p.y:.3f}, {p.theta:.3f}) of scenario {scenario.name!r} is in "
                f"collision: {', '.join(reasons)}" + (" at t = 0" if t is not None else "")
            )
    return scenario


def label_function(scenario, include_moving: bool = True):
    """A labelling callable ``f(poses (K, 4) ndarray) -> (K,) bool`` for the field trainer.

    Builds the scenario's distance grids up front so the first training step is not slow.
    """
    geo = _static(scenario)
    for region in geo.regions:
        geo.grid_for(region)

    def labels(poses: np.ndarray) -> np.ndarray:
        return collision_mask(scenario, poses, include_moving=include_moving)

    return labels


def moving_focus_poses(scenario, route_poses, radius: float = 15.0, dt: float = 0.25) -> np.ndarray:
    """Where and when a moving obstacle comes near a route: ``(M, 4)`` poses for the field's focus.

    Samples every obstacle's centre every ``dt`` seconds over ``[0, horizon_hint]`` and keeps the
    samples within ``radius`` metres of some pose of ``route_poses (N, 4)``; each kept pose gets the
    heading of the nearest route pose (the ego's heading there) and the obstacle's time. Empty
    ``(0, 4)`` when nothing comes near.
    """
    route = _as_poses(route_poses)
    if not scenario.moving_obstacles:
        return np.zeros((0, 4))
    ts = np.arange(0.0, scenario.horizon_hint() + dt, dt)
    out = []
    for ob in scenario.moving_obstacles:
        p = ob.pose_at(ts)
        d2 = (p[:, None, 0] - route[None, :, 0]) ** 2 + (p[:, None, 1] - route[None, :, 1]) ** 2
        nearest = np.argmin(d2, axis=1)
        keep = (d2[np.arange(p.shape[0]), nearest] <= radius**2) & ob.exists_at(ts)
        out.append(np.stack([p[keep, 0], p[keep, 1], route[nearest[keep], 2], ts[keep]], axis=1))
    return np.concatenate(out, axis=0)


# ----------------------------------------------------------------------------- clearances
def clearances(scenario, poses) -> tuple[np.ndarray, np.ndarray]:
    """Distances (m) from the ego footprint at each pose (K, 4) to the static map and to moving obstacles.

    Returns ``(static (K,), moving (K,))``; 0 when touching or colliding. The static clearance
    includes the map edge (and the edge of the drivable area), so it is always finite; the moving
    one is ``inf`` when the scenario has no moving obstacles.
    """
    return _clearances(scenario, _as_poses(poses), include_moving=True)


def _clearances(scenario, p: np.ndarray, include_moving: bool) -> tuple[np.ndarray, np.ndarray]:
    geo = _static(scenario)
    corners = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], geo.length, geo.width)
    rects = _rect_polygons(corners)
    static = np.minimum(_edge_distance(geo, corners), geo.region_distances(rects))
    return static, _moving_distances(scenario, p, include_moving)


def _edge_distance(geo: _StaticGeometry, corners: np.ndarray) -> np.ndarray:
    xmin, ymin, xmax, ymax = geo.bounds
    cx, cy = corners[..., 0], corners[..., 1]
    return np.maximum(np.minimum.reduce([cx - xmin, xmax - cx, cy - ymin, ymax - cy]).min(axis=1), 0.0)


def _moving_distances(scenario, p: np.ndarray, include_moving: bool) -> np.ndarray:
    """Exact distance (K,) from the ego at each pose to the nearest existing moving obstacle (0 when
    they touch or overlap; inf when none exists): rectangle-pair signed distances in numpy."""
    from field.rectangles import signed_distance

    ego = scenario.ego
    moving = np.full(p.shape[0], np.inf)
    for obs in scenario.moving_obstacles if include_moving else ():
        live = obs.exists_at(p[:, 3])
        if not np.any(live):
            continue
        q = obs.pose_at(p[live, 3])
        c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
        rx, ry = p[live, 0] - q[:, 0], p[live, 1] - q[:, 1]
        sizes = np.broadcast_to([obs.length, obs.width, ego.length, ego.width], (int(live.sum()), 4))
        pair = np.column_stack([c * rx + s * ry, -s * rx + c * ry, p[live, 2] - q[:, 2], sizes])
        moving[live] = np.minimum(moving[live], np.maximum(signed_distance(pair), 0.0))
    return moving


def _min_static_clearance(geo: _StaticGeometry, p: np.ndarray, batch: int = 64) -> float:
    """The exact smallest footprint distance to the static map over poses (K, 4), computing exact
    distances only where the distance grid's lower bound could still beat the best one found.

    The footprint lies in its covering discs, and a grid node's distance minus half a cell diagonal
    bounds the distance near it (1-Lipschitz), so ``min_i sd(disc_i) - slack - radius`` is a lower bound.
    """
    corners = rectangle_corners(p[:, 0], p[:, 1], p[:, 2], geo.length, geo.width)
    best = float(np.min(_edge_distance(geo, corners)))
    if not geo.regions:
        return best
    lower = np.full(p.shape[0], np.inf)
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    for region in geo.regions:
        grid = geo.grid_for(region)
        nx, ny = grid.sd.shape
        slack = grid.h * math.sqrt(0.5)
        for off in geo.cover_offsets:
            sd, ok = _lookup(grid, p[:, 0] + c * off, p[:, 1] + s * off, nx, ny)
            lower = np.minimum(lower, np.where(ok, sd - slack - geo.cover_radius, -np.inf))
    order = np.argsort(lower)
    for start in range(0, order.size, batch):
        idx = order[start : start + batch]
        if lower[idx[0]] >= best:
            break
        rects = _rect_polygons(corners[idx])
        best = min(best, float(np.min(geo.region_distances(rects))))
    return max(best, 0.0)


# ----------------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class CollisionReport:
    """Result of :func:`check_trajectory`.

    first_collision: None, or a dict with ``index`` (of the dense sample), ``segment`` (index i of
    the trajectory segment [i, i+1] it lies on), ``t``, ``x``, ``y``, ``theta`` and ``what``
    ("bounds", "static", "drivable" or "moving:<i>"). Clearances in m over all dense samples:
    ``min_clearance_static`` and ``min_clearance_moving``, exact, computed when first read (the
    static one is most of a check's time, up to 30 ms on crossing where the whole route runs near
    the road's edge, and a replan's verdict does not need it); NaN for a check without them.
    A pickled report carries its clearances as numbers.
    """

    collision_free: bool
    first_collision: dict | None
    n_checked: int
    #: (static, moving) clearances in m, or a function computing them once
    clearances: tuple[float, float] | Callable[[], tuple[float, float]] = dc_field(
        default=(math.nan, math.nan), repr=False, compare=False
    )

    def _resolved(self) -> tuple[float, float]:
        c = self.clearances
        if callable(c):
            c = tuple(float(v) for v in c())
            object.__setattr__(self, "clearances", c)
        return c

    @property
    def min_clearance_static(self) -> float:
        """Smallest distance (m) of the footprint to the static map and the map's edge (0: touching)."""
        return self._resolved()[0]

    @property
    def min_clearance_moving(self) -> float:
        """Smallest distance (m) to an existing moving obstacle (inf: none ever exists)."""
        return self._resolved()[1]

    def __getstate__(self) -> dict:
        self._resolved()  # a pickle carries numbers, not the closure over the scenario
        return dict(self.__dict__)


def _first_hit(scenario, tr, p: np.ndarray, include_moving: bool) -> dict | None:
    """The first of the dense poses ``p`` (K, 4) of trajectory ``tr`` that collides, as a dict (index,
    segment of ``tr``, t, x, y, theta, what), or None."""
    masks = component_masks(scenario, p, include_moving=include_moving)
    any_hit = np.zeros(p.shape[0], dtype=bool)
    for m in masks.values():
        any_hit |= m
    if not np.any(any_hit):
        return None
    i = int(np.argmax(any_hit))
    what = next(k for k, m in masks.items() if m[i])
    seg = int(np.clip(np.searchsorted(tr.t, p[i, 3], side="right") - 1, 0, tr.n - 2))
    return {"index": i, "segment": seg, "t": float(p[i, 3]), "x": float(p[i, 0]), "y": float(p[i, 1]),
            "theta": float(p[i, 2]), "what": what}


def first_collision(scenario, traj, max_ds: float = 0.25, max_dt: float = 0.05) -> dict | None:
    """Where a Trajectory first collides, on ``check_trajectory``'s sampling (None: collision-free);
    ``check_trajectory`` without the clearances."""
    p = traj.densified(max_ds=max_ds, max_dt=max_dt).poses
    return _first_hit(scenario, traj, p, True)


def check_trajectory(scenario, traj, include_moving: bool = True, max_ds: float = 0.25,
                     max_dt: float = 0.05, clearances: bool = True) -> CollisionReport:
    """Check a trajectory's poses and sub-steps at most ``max_ds`` m and ``max_dt`` s apart.

    ``traj`` is a Trajectory or a (N, 4) pose array. clearances: the report also gives the smallest
    clearances (m) to the static map and the moving obstacles, computed exactly when first read
    (:class:`CollisionReport`); False: they are NaN. The verdict is the same either way.
    """
    from dnfomp_nlp.trajectory import Trajectory

    tr = traj if isinstance(traj, Trajectory) else Trajectory.from_poses(traj)
    p = tr.densified(max_ds=max_ds, max_dt=max_dt).poses
    first = _first_hit(scenario, tr, p, include_moving)
    found = (math.nan, math.nan)
    if clearances:
        found = _clearance_closure(scenario, tr, max_ds, max_dt, include_moving)
    return CollisionReport(first is None, first, int(p.shape[0]), found)


def _clearance_closure(scenario, tr, max_ds: float, max_dt: float, include_moving: bool):
    """The report's clearances, computed when first read; it keeps the (short) trajectory, not its
    dense samples, which are recomputed then."""

    def compute() -> tuple[float, float]:
        p = tr.densified(max_ds=max_ds, max_dt=max_dt).poses
        static = _min_static_clearance(_static(scenario), p)
        return static, float(_moving_distances(scenario, p, include_moving).min())

    return compute
