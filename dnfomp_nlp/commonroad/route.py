"""A route along the lanelet network from the start: our own graph walk, for goals without a position.

Why not commonroad-route-planner: it needs commonroad-clcs, which pins osqp ~= 0.6.5 (our SQP uses
osqp 1.x) and the planner's release requires Python < 3.12; a goal without a position needs no
shortest path to a target, only "keep driving along the road", which a walk along lanelet
successors gives.

The walk starts on the lanelet under the start (the one whose direction is closest to the start
heading; the nearest one when the start is off every lanelet) at the start's foot point on its
centre line, and follows successors, at a fork the one that continues straightest, until the route
is long enough, has no successor, or would revisit a lanelet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dnfomp_nlp.commonroad.shapes import heading_along
from formulations.se2 import cumulative_arclength, wrap_angle


@dataclass(frozen=True)
class Route:
    """lanelet_ids: the lanelets in driving order. centre: (n, 2) centre line from the start's foot
    point on, m. arclength: (n,) cumulative length along it, m."""

    lanelet_ids: tuple[int, ...]
    centre: np.ndarray
    arclength: np.ndarray

    @property
    def length(self) -> float:
        return float(self.arclength[-1])

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length ``s`` (m, clipped to the route)."""
        s = float(np.clip(s, 0.0, self.length))
        i = int(np.clip(np.searchsorted(self.arclength, s, side="right") - 1, 0, len(self.centre) - 2))
        a, b = self.centre[i], self.centre[i + 1]
        seg = max(self.arclength[i + 1] - self.arclength[i], 1e-12)
        f = (s - self.arclength[i]) / seg
        p = a + f * (b - a)
        return float(p[0]), float(p[1]), math.atan2(b[1] - a[1], b[0] - a[0])


def _foot(centre: np.ndarray, point: np.ndarray) -> tuple[int, np.ndarray]:
    """Index i of the segment [i, i+1] of polyline ``centre`` (n, 2) nearest to ``point`` and the
    foot point (2,) on it."""
    a, b = centre[:-1], centre[1:]
    d = b - a
    s = np.clip(np.sum((point - a) * d, axis=1) / np.maximum(np.sum(d * d, axis=1), 1e-12), 0.0, 1.0)
    foot = a + s[:, None] * d
    i = int(np.argmin(np.sum((foot - point) ** 2, axis=1)))
    return i, foot[i]


def _entry_turn(network, lanelet_id: int, heading: float) -> float:
    """How far (rad) the first segment of lanelet ``lanelet_id`` turns away from ``heading``."""
    c = np.asarray(network.find_lanelet_by_id(lanelet_id).center_vertices, dtype=float)
    return _angle_gap(math.atan2(c[1, 1] - c[0, 1], c[1, 0] - c[0, 0]), heading)


def _angle_gap(a: float, b: float) -> float:
    return abs(float(wrap_angle(a - b)))


def start_lanelet(network, xy: np.ndarray, heading: float) -> int:
    """Id of the lanelet to start on: among those containing ``xy`` (else the nearest ones, within
    1 m of the nearest), the one whose centre-line direction at the foot point is closest to
    ``heading`` (rad)."""
    if not network.lanelets:
        raise ValueError("the lanelet network is empty: there is no road to follow")
    under = list(network.find_lanelet_by_position([np.asarray(xy, dtype=float)])[0])
    scored = []
    for ln in network.lanelets:
        _, h, dist = heading_along(np.asarray(ln.center_vertices, dtype=float), np.asarray(xy, dtype=float))
        scored.append((ln.lanelet_id, h, dist))
    if under:
        pool = [s for s in scored if s[0] in under]
    else:
        nearest = min(s[2] for s in scored)
        pool = [s for s in scored if s[2] <= nearest + 1.0]
    return min(pool, key=lambda s: (_angle_gap(s[1], heading), s[2]))[0]


def lane_route(network, xy, heading: float, length: float) -> Route:
    """The route (see the module docstring) of at least ``length`` m where the road allows."""
    xy = np.asarray(xy, dtype=float)
    lid = start_lanelet(network, xy, heading)
    ln = network.find_lanelet_by_id(lid)
    centre = np.asarray(ln.center_vertices, dtype=float)
    i, foot = _foot(centre, xy)
    pts = [foot, *centre[i + 1 :]]
    ids = [lid]
    total = float(np.sum(np.hypot(*np.diff(np.asarray(pts), axis=0).T))) if len(pts) > 1 else 0.0
    while total < length:
        succ = [s for s in (ln.successor or []) if s not in ids]
        if not succ:
            break
        end_heading = math.atan2(*(np.asarray(ln.center_vertices[-1]) - ln.center_vertices[-2])[::-1])

        lid = min(succ, key=lambda sid, h=end_heading: _entry_turn(network, sid, h))
        ln = network.find_lanelet_by_id(lid)
        nxt = np.asarray(ln.center_vertices, dtype=float)
        start = 1 if np.hypot(*(nxt[0] - pts[-1])) < 1e-6 else 0
        for c in nxt[start:]:
            total += float(np.hypot(*(c - pts[-1])))
            pts.append(c)
        ids.append(lid)
    centre_line = np.asarray(pts, dtype=float)
    if len(centre_line) < 2:
        raise ValueError(f"lanelet {ids[0]}: the start is at its very end and it has no successor to follow")
    keep = np.concatenate([[True], np.hypot(*np.diff(centre_line, axis=0).T) > 1e-9])
    centre_line = centre_line[keep]
    arclength = cumulative_arclength(centre_line[:, 0], centre_line[:, 1])
    return Route(tuple(ids), centre_line, arclength)
