"""Plane geometry for the CommonRoad conversion (shapely; metres, radians).

Lanelet polygons and their merge into hole-free drivable polygons, circle covers, and the largest
box centred at a point, aligned with a heading, inside a region (the goal box of a GoalRegion).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box

_MIN_PIECE_AREA = 1e-6  # m^2; pieces of a cut smaller than this are numerical dust


def ring(poly: Polygon) -> list[list[float]]:
    """Exterior ring of ``poly`` as [[x, y], ...] without the closing point."""
    return [[float(x), float(y)] for x, y in np.asarray(poly.exterior.coords)[:-1]]


def polygons_of(geom) -> list[Polygon]:
    """All non-degenerate polygons in a shapely geometry (Polygon, MultiPolygon, collection)."""
    if isinstance(geom, Polygon):
        return [geom] if geom.area > _MIN_PIECE_AREA else []
    return [p for g in getattr(geom, "geoms", []) for p in polygons_of(g)]


def circumscribed_polygon(cx: float, cy: float, radius: float, sides: int) -> list[list[float]]:
    """A regular ``sides``-gon (m) that contains the circle of ``radius`` around (cx, cy)."""
    if sides < 3:
        raise ValueError(f"circle_sides must be at least 3, got {sides}")
    r = radius / math.cos(math.pi / sides)
    a = 2.0 * math.pi * np.arange(sides) / sides
    return [[cx + r * math.cos(t), cy + r * math.sin(t)] for t in a]


def hole_free_pieces(poly: Polygon) -> list[Polygon]:
    """Cut ``poly`` into polygons without holes whose union is ``poly``.

    Each hole is opened by a vertical cut through the middle of its x-extent (a vertical line strictly
    inside a hole's x-extent crosses it, so both sides of the cut lose that hole); pieces that still
    have holes are cut again. The pieces share their cut edges exactly.
    """
    if not poly.interiors:
        return [poly]
    hxmin, _, hxmax, _ = Polygon(poly.interiors[0]).bounds
    xc = 0.5 * (hxmin + hxmax)
    xmin, ymin, xmax, ymax = poly.bounds
    halves = (box(xmin - 1.0, ymin - 1.0, xc, ymax + 1.0), box(xc, ymin - 1.0, xmax + 1.0, ymax + 1.0))
    return [q for half in halves for p in polygons_of(poly.intersection(half)) for q in hole_free_pieces(p)]


def lanelet_polygon(left: np.ndarray, right: np.ndarray) -> Polygon:
    """The lanelet area between its left (n, 2) and right (m, 2) bounds, made valid."""
    poly = Polygon(np.vstack([left, right[::-1]]))
    if not poly.is_valid:
        poly = shapely.union_all(polygons_of(shapely.make_valid(poly)))
    return poly


def merge_drivable(polygons: list[Polygon], merge_tolerance: float) -> list[Polygon]:
    """Merge polygons into hole-free polygons (closing by ``merge_tolerance`` m, then cuts).

    The closing (grow by the tolerance, union, shrink back) removes the slivers that rounding leaves
    between neighbouring lanelets while the outer road edge stays where it is.
    """
    if merge_tolerance < 0.0:
        raise ValueError(f"merge_tolerance must be >= 0 m, got {merge_tolerance}")
    grown = shapely.union_all([p.buffer(merge_tolerance, join_style="mitre") for p in polygons])
    merged = grown.buffer(-merge_tolerance, join_style="mitre") if merge_tolerance > 0.0 else grown
    return [q for p in polygons_of(merged) for q in hole_free_pieces(p)]


def heading_along(center: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Nearest point (2,) on polyline ``center`` (n, 2) to ``point``, the polyline heading there (rad)
    and the distance (m) from ``point`` to it."""
    a, b = center[:-1], center[1:]
    d = b - a
    seg2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    s = np.clip(np.sum((point - a) * d, axis=1) / seg2, 0.0, 1.0)
    foot = a + s[:, None] * d
    dist2 = np.sum((foot - point) ** 2, axis=1)
    i = int(np.argmin(dist2))
    return foot[i], math.atan2(d[i, 1], d[i, 0]), float(math.sqrt(dist2[i]))


def _to_local(geom, x: float, y: float, heading: float):
    """``geom`` in the frame with origin (x, y) and u axis along ``heading``."""
    moved = affinity.translate(geom, -x, -y)
    return affinity.rotate(moved, -heading, origin=(0.0, 0.0), use_radians=True)


def _half_width_limit(local, reach: float) -> float:
    """Largest h with the segment u = 0, |v| <= h inside ``local`` (a region containing the origin)."""
    axis = LineString([(0.0, -reach), (0.0, reach)]).intersection(local)
    best = 0.0
    for part in getattr(axis, "geoms", [axis]):
        if isinstance(part, LineString) and not part.is_empty:
            vs = [c[1] for c in part.coords]
            if min(vs) <= 1e-12 and max(vs) >= -1e-12:
                best = max(best, min(-min(vs), max(vs)))
    return best


def _half_length_at(local, hw: float, reach: float) -> float:
    """Largest hl with the box |u| <= hl, |v| <= hw inside ``local``: the nearest |u| of what lies
    outside ``local`` within the strip |v| <= hw (a polygon not crossing u = 0 is nearest at a vertex)."""
    strip = box(-reach, -hw, reach, hw)
    outside = strip.difference(local)
    if outside.is_empty:
        return reach
    if outside.intersects(LineString([(0.0, -hw), (0.0, hw)])):
        return 0.0
    best = reach
    for p in polygons_of(outside) if not isinstance(outside, Polygon) else [outside]:
        for r in [p.exterior, *p.interiors]:
            best = min(best, float(np.min(np.abs(np.asarray(r.coords)[:, 0]))))
    return best


def largest_box(
    region, x: float, y: float, heading: float, margin: float = 0.02, n_widths: int = 24
) -> tuple[float, float]:
    """Half extents (half_length, half_width) in m of the largest-area box centred at (x, y) with
    its long side along ``heading`` (rad) that lies inside ``region`` (shapely), shrunk by
    ``margin`` m on each side; (0, 0) when the point is not inside. Searches ``n_widths`` half widths
    and refines around the best; for each width the length is exact."""
    if not region.covers(Point(x, y)):
        return 0.0, 0.0
    local = _to_local(region, x, y, heading)
    xmin, ymin, xmax, ymax = local.bounds
    reach = 2.0 * math.hypot(xmax - xmin, ymax - ymin) + 1.0
    hw_max = _half_width_limit(local, reach)
    if hw_max <= margin:
        return 0.0, 0.0

    def area(hw: float) -> tuple[float, float, float]:
        hl = _half_length_at(local, hw, reach)
        return (hl - margin) * (hw - margin), hl, hw

    widths = hw_max * np.linspace(1.0 / n_widths, 1.0 - 1e-9, n_widths)
    scored = [area(float(hw)) for hw in widths]
    i = int(np.argmax([s[0] for s in scored]))
    lo, hi = widths[max(i - 1, 0)], widths[min(i + 1, n_widths - 1)]
    scored += [area(float(hw)) for hw in np.linspace(lo, hi, 9)]
    _, hl, hw = max(scored, key=lambda s: s[0])
    return max(hl - margin, 0.0), max(hw - margin, 0.0)
