"""What differs between the commonroad-io lines 2024.3 and 2026.1, in one place.

The loader reads shapes only through ``primitives``, which turns either line's shape or occupancy
into plain tuples, so that nothing else needs to know which commonroad-io is installed:

=====================  =======================================  =========================================
                       2024.3 (``commonroad.geometry.shape``)   2026.1 (``commonroad.geometry.occupancy``)
=====================  =======================================  =========================================
occupancy_at_time()    ``Occupancy`` wrapper, shape in .shape   the occupancy itself
rectangle              ``Rectangle.center`` (ndarray)           ``RectOccupancy.rect_center`` (Point)
circle                 ``Circle.center`` (ndarray)              ``CircleOccupancy.center`` (Point)
group                  ``ShapeGroup.shapes``, no shapely_object ``OccupancyGroup.occupancies``
=====================  =======================================  =========================================
"""

from __future__ import annotations

import contextlib
import io
import logging
import math

import numpy as np
from shapely.geometry import Point
from shapely.geometry import Polygon as ShapelyPolygon

INSTALL_HINT = "pip install '.[commonroad]'  (commonroad-io 2024.3 with the drivability checker, or 2026.1)"

log = logging.getLogger("dnfomp_nlp.commonroad")


def require_commonroad():
    """The commonroad package, or an ImportError that names the extra to install."""
    try:
        import commonroad  # noqa: F401
        from commonroad.common.file_reader import CommonRoadFileReader  # noqa: F401
    except ImportError as err:
        raise ImportError(f"reading CommonRoad files needs commonroad-io: {INSTALL_HINT}") from err
    import commonroad

    return commonroad


def commonroad_version() -> str:
    """The installed commonroad-io version ("2024.3", "2026.1", ...) or "" when it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("commonroad-io")
    except PackageNotFoundError:
        return ""


def quietly(fn, *args, **kwargs):
    """Call ``fn`` with stdout captured: commonroad-io prints notes (deprecated lanelet formats) to
    stdout while reading; they are passed on to the debug log instead."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        out = fn(*args, **kwargs)
    for line in buf.getvalue().splitlines():
        if line.strip():
            log.debug("commonroad-io: %s", line)
    return out


def _xy(p) -> tuple[float, float]:
    """(x, y) of a shapely Point or a numpy point."""
    if hasattr(p, "x") and hasattr(p, "y"):
        return float(p.x), float(p.y)
    a = np.asarray(p, dtype=float).ravel()
    return float(a[0]), float(a[1])


def _members(obj):
    """The members of a shape group (either line), or None when ``obj`` is no group."""
    for attr in ("occupancies", "shapes"):
        members = getattr(obj, attr, None)
        if members is not None and not isinstance(members, (str, bytes)):
            return list(members)
    return None


def unwrap_occupancy(obj):
    """The shape inside a 2024.3 ``Occupancy`` wrapper; any other object unchanged."""
    if type(obj).__name__ == "Occupancy" and hasattr(obj, "shape") and hasattr(obj, "time_step"):
        return obj.shape
    return obj


def primitives(obj) -> list[tuple]:
    """A shape, occupancy or group of either commonroad-io line as a flat list of primitives.

    ("rect", cx, cy, length, width, orientation) (m, rad), ("circle", cx, cy, radius) (m), or
    ("polygon", shapely Polygon). Unknown objects with a shapely_object become polygons.
    """
    obj = unwrap_occupancy(obj)
    members = _members(obj)
    if members is not None:
        return [p for m in members for p in primitives(m)]
    radius = getattr(obj, "radius", None)
    if radius is not None:
        centre = getattr(obj, "center", None)
        if centre is None or callable(centre):
            centre = obj.circle_center
        return [("circle", *_xy(centre), float(radius))]
    if hasattr(obj, "length") and hasattr(obj, "width") and hasattr(obj, "orientation"):
        centre = getattr(obj, "rect_center", None)
        if centre is None:
            centre = obj.center
        return [("rect", *_xy(centre), float(obj.length), float(obj.width), float(obj.orientation))]
    geom = getattr(obj, "shapely_object", None)
    if geom is None and hasattr(obj, "vertices"):
        geom = ShapelyPolygon(np.asarray(obj.vertices, dtype=float))
    if geom is None:
        raise ValueError(f"unsupported CommonRoad shape {type(obj).__name__}")
    polys = [geom] if isinstance(geom, ShapelyPolygon) else list(getattr(geom, "geoms", []))
    return [("polygon", p) for p in polys if isinstance(p, ShapelyPolygon)]


def rect_polygon(cx: float, cy: float, length: float, width: float, orientation: float) -> ShapelyPolygon:
    """The rectangle (m, rad) as a shapely polygon, counter-clockwise."""
    c, s = math.cos(orientation), math.sin(orientation)
    hl, hw = 0.5 * length, 0.5 * width
    local = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
    return ShapelyPolygon([(cx + c * u - s * v, cy + s * u + c * v) for u, v in local])


def primitive_geometry(prim: tuple, circle_resolution: int = 64):
    """A primitive as a shapely polygon (circles as a fine inscribed polygon)."""
    kind = prim[0]
    if kind == "rect":
        return rect_polygon(*prim[1:])
    if kind == "circle":
        return Point(prim[1], prim[2]).buffer(prim[3], quad_segs=circle_resolution // 4)
    return prim[1]


def shapely_of(obj):
    """The union of a shape / occupancy / group (either line) as shapely geometry."""
    from shapely import union_all

    return union_all([primitive_geometry(p) for p in primitives(obj)])
