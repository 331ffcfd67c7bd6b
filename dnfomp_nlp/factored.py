"""The factored collision model: nothing is retrained per plan.

``F(x, y, theta, t) = [F_map(x, y, theta), F_pair(ego pose in obstacle m's frame at t) for each m]``:

- the map field ``F_map`` (``field.map_field``): the static obstacles and drivable area for one ego
  footprint (grown by the safety margin), trained once per map and cached on disk, keyed by the
  static geometry's hash (``geometry.static_key``) and the field configuration;
- the pair field ``F_pair`` (``field.pair``): trained once, offline, on exact rectangle geometry and
  shipped with the package; its inputs are the ego's pose in the obstacle's frame and both sizes;
- each moving obstacle's pose at the plan's times comes from its known trajectory, sampled on a
  uniform grid of the obstacle clock and interpolated in the NLP piecewise linearly in t between
  samples that are NLP parameters (exact for a car at constant velocity); so time enters exactly and
  a new schedule changes parameters, not fields.

An obstacle "slot" of the NLP holds one obstacle: its sampled poses (x, y, unwrapped heading), its
size and its existence interval; outside that interval its logits are pushed far below the decision
boundary by a smooth gate (``gate_depth`` x (1 - window(t))). Empty slots are gated off everywhere.
Which obstacles get a slot: those that come within ``obstacle_radius`` of the initial path, at any
time (the plan stays near its initial path: the NLP's trust region, the road).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from dnfomp_nlp.geometry import collision_mask, static_key
from dnfomp_nlp.lru import Lru
from field.export import keep_alive

#: parameters per obstacle slot after its sampled poses: length, width (m), existence start, end (s)
_SLOT_TAIL = 4
#: field parameters before the slots: the map field's logit offset
_HEAD = 1
_FAR = 1e9  # s: "always" for an existence interval
#: how the NLP evaluates the factored field (FactoredConfig.field_form)
FIELD_FORMS = ("callback", "mx")


def _map_train_config():
    from field.map_field import MapTrainConfig

    # a distance-like map field (logit about -sd / 0.25 m, clipped to [-8, 12]): a classifier's steep,
    # flat logits left IPOPT without a gradient out of a collision (crossing: 200 iterations and
    # more rounds with the BCE fields, one round of 30-50 with these)
    return MapTrainConfig(loss="distance")


@dataclass(frozen=True)
class FactoredConfig:
    """Settings of the factored collision model (lengths m, times s).

    max_obstacles: obstacle slots in the NLP (the nearest obstacles first when more qualify).
    obstacle_radius: an obstacle gets a slot when it comes within this distance of the initial path.
    obstacle_dt: spacing of the obstacle-clock grid the trajectories are sampled on (CommonRoad's
    0.1 s steps are smoothed over 0.2 s; the built-in cars drive straight lines or gentle arcs).
    obstacle_track: how the NLP interpolates between those samples
    (``field.factored_export.TRACKS``): "bspline", the uniform cubic B-spline with the samples as
    control points (twice differentiable; within h^2 / 6 times the track's second derivative of the
    samples, 2 cm at 3 m/s^2), or "linear", piecewise linear (a kink at every sample). With the
    kinks IPOPT cycled between two iterates 3 ms apart in time until its iterations ran out on
    USA_Peach-4_8's replan after a 1 s advance (600 iterations; 42 with the spline). A cold plan and
    three replans (car schedules -0.5 / +0.5 s, start advanced 1 s) per case, seed 0, spline against
    linear: the 10 CommonRoad files 377 / 1622 cold / replan iterations against 405 / 2192 (38/40
    solved against 37/40; without USA_Peach's advance 1580 against 1592 replan iterations), the
    built-ins and the traffic cases 263 / 431 against 267 / 440 (40/40 either way; downtown's +0.5 s
    shift 32 -> 16), random_city 710-714 253 / 488 against 253 / 449 (19/20 either way; 710's +0.5 s
    shift 54 -> 100). The default: IPOPT assumes a twice-differentiable NLP, the spline removes that
    failure, the other replans took as many iterations within 1 % (2499 against 2481) and the cold
    plans 3 % fewer (893 against 925).
    horizon_pad: the grid extends this far past the scenario's horizon (the plan may arrive later).
    gate_sharpness (1/s), gate_depth (logit units): the existence gate's sigmoid and how far below the
    boundary an absent obstacle's logit goes. use_cache: read and write map fields in the user cache
    (``field.cache``); False trains afresh every time (``--no-cache``). map: the map field's training.
    pair_path: a pair field saved by ``field.pair.save_pair_field`` (None: the shipped one).
    field_form: how the NLP evaluates the fields: "callback" (one numpy callback for the whole
    factored field with exact Jacobian and its own Lagrangian-Hessian blocks,
    ``field.factored_export``) or "mx" (two fast exports, CasADi's linear interpolant and the
    relative-pose transform in an MX graph that CasADi differentiates; the same values, about 2x
    slower per IPOPT iteration).
    softplus_beta: beta of the collision penalty ``softplus_beta(F)`` with these fields (None: the
    method's ``weights.softplus_beta``, 10, which the per-plan field uses). Both fields' logits are
    about -sd / 0.25 m, so beta b spreads the penalty over about 0.25 / b m of clearance. Beta 10
    (a 2.5 cm boundary layer) took more iterations: crossing 69 in 3 rounds against 31 in one
    (scripts/bench_factored.py). Beta 1 leaves a far-field penalty of softplus_1(-8) ~ 3e-4 per
    point whose ripples (the networks are only nearly flat beyond 2 m) made IPOPT zigzag on the
    CommonRoad highways with 12 and 22 cars (US101-3, -4: 200 iterations, no convergence, in every
    round); beta 2 converged on US101-3 only, 3 and 5 on both, and beta 3, the widest of those
    (8 cm), kept random_city 0-49 and the traffic cases at 57/57 solved and bench_factored at 10/10
    cold, 20/20 replans, as beta 1 did (scripts/commonroad_report.py --set
    factored.softplus_beta=..., scripts/bench_robustness.py --set ..., scripts/bench_factored.py
    --factored ...).
    pair_cutoff, pair_band (m), pair_far_logit (logit units): the pair field's far field. Once the
    two rectangles are surely more than pair_cutoff apart (centre distance beyond both
    half-diagonals plus pair_cutoff) the pair logit is blended over pair_band m into the constant
    pair_far_logit (quintic smoothstep: twice differentiable) and is that constant further out, so
    the network runs only near each obstacle (``field.factored_export.far_weight``). -8 is the
    shipped pair field's training target there (its clip_free); its outputs beyond 2 m lie in
    [-8.3, -7.4], where softplus_3 is below 1e-10. None: the network at every pose and slot.
    compile_derivatives, compile_min_instructions: the analytic part's Lagrangian Hessian compiled to
    C when it has at least that many SX instructions (``analytic_part``; N = 100 poses: 81k, N = 50
    about 40k), reported as ``compile_one_off``. Off by default: the compile takes about 10 s per
    machine and NLP structure, and the structure includes the desired speed, curvature limit and
    rear-axle offset, so every CommonRoad scenario would pay it once, for plans of about 1 s; the
    gain is 3-9 % of a replan, 2-8 % of a cold plan (``python scripts/bench_compiled.py``, "compiled"
    against "kernels"): worth it for a long replanning session on one car and road class.
    escape_softplus_beta: the beta of the rounds after one whose plan collided (None: keep
    softplus_beta). A narrow penalty converges well in dense traffic but gives a plan that overlaps
    a car little reason to leave it; beta 1 spreads the penalty over 0.25 m. Measured: the CommonRoad
    end-to-end test road (ego at 20 m/s 20 m behind a car at 10 m/s) collided in all 5 rounds with
    beta 2, 3 or 5 throughout and was solved in round 3 with beta 1; with this switch, US101-3/-4
    still converge at beta 3 in their first round.
    """

    max_obstacles: int = 8
    obstacle_radius: float = 30.0
    obstacle_dt: float = 0.2
    obstacle_track: str = "bspline"
    horizon_pad: float = 10.0
    gate_sharpness: float = 10.0
    gate_depth: float = 50.0
    use_cache: bool = True
    map: Any = field(default_factory=_map_train_config)
    pair_path: str | None = None
    softplus_beta: float | None = 3.0
    escape_softplus_beta: float | None = 1.0
    field_form: str = "callback"
    pair_cutoff: float | None = 2.0
    pair_band: float = 1.0
    pair_far_logit: float = -8.0
    compile_derivatives: bool = False
    compile_min_instructions: int = 40_000

    def __post_init__(self) -> None:
        if self.field_form not in FIELD_FORMS:
            raise ValueError(f"field_form must be one of {FIELD_FORMS}, got {self.field_form!r}")
        from field.factored_export import TRACKS

        if self.obstacle_track not in TRACKS:
            raise ValueError(f"obstacle_track must be one of {tuple(TRACKS)}, got {self.obstacle_track!r}")
        if isinstance(self.max_obstacles, bool) or self.max_obstacles < 1:
            raise ValueError(f"max_obstacles must be a positive integer, got {self.max_obstacles}")
        for name in ("obstacle_radius", "obstacle_dt", "gate_sharpness", "gate_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.escape_softplus_beta is not None and not self.escape_softplus_beta > 0:
            raise ValueError(
                f"escape_softplus_beta must be positive or None, got {self.escape_softplus_beta}"
            )
        if self.softplus_beta is not None and not self.softplus_beta > 0:
            raise ValueError(f"softplus_beta must be positive or None, got {self.softplus_beta}")
        if not self.horizon_pad >= 0:
            raise ValueError(f"horizon_pad must be >= 0, got {self.horizon_pad}")
        if self.pair_cutoff is not None and not self.pair_cutoff >= 0:
            raise ValueError(f"pair_cutoff must be >= 0 m or None, got {self.pair_cutoff}")
        if not self.pair_band > 0:
            raise ValueError(f"pair_band must be positive (m), got {self.pair_band}")
        if isinstance(self.compile_min_instructions, bool) or not self.compile_min_instructions >= 0:
            raise ValueError(f"compile_min_instructions must be >= 0, got {self.compile_min_instructions}")


#: what :class:`FootprintDistance` computes, in the map-field cache key (change it with the definition)
FOOTPRINT_DISTANCE_VERSION = "footprint-distance/1"


class FootprintDistance:
    """The static map's signed distance of the ego footprint: ``poses (K, 3) -> (K,)`` m.

    The minimum, over points on the footprint, of the restricted set's signed distance there: the
    union of the static obstacles, the outside of the drivable area and the outside of the map
    bounds. The points: the footprint's edges every ``edge_spacing`` m (corners included) and, where
    an edge point is inside the set, an interior grid every ``interior_spacing`` m. Positive when
    free (the footprint's distance to the set, overestimated by at most
    ``sqrt(d^2 + (edge_spacing / 2)^2) - d`` at distance d where a corner of the set points at an
    edge), negative when colliding (minus the depth of the deepest sampled footprint point: it grows
    with penetration). A set component wholly inside the footprint, touching no edge, is missed
    (positive): the caller's exact labels overrule the sign (``field.losses.signed_by_label``).

    The static regions' distances come from exact signed-distance grids (``geometry._truncated_sdf``,
    spacing ``grid_spacing`` m, read bilinearly), the bounds' analytically; everything is clipped to
    ``[-cutoff, cutoff]`` m, and poses whose centre is farther than ``cutoff`` plus the footprint's
    circumradius from the set are answered ``cutoff`` without sampling.
    """

    def __init__(
        self,
        scenario,
        cutoff: float,
        grid_spacing: float = 0.2,
        edge_spacing: float = 0.2,
        interior_spacing: float = 0.5,
        chunk: int = 8192,
    ) -> None:
        from dnfomp_nlp.geometry import _static, _truncated_sdf

        for name, v in (("cutoff", cutoff), ("grid_spacing", grid_spacing), ("edge_spacing", edge_spacing),
                        ("interior_spacing", interior_spacing)):
            if not v > 0:
                raise ValueError(f"FootprintDistance {name} must be positive, got {v}")
        geo = _static(scenario)
        self.bounds = tuple(float(b) for b in scenario.bounds)
        self.cutoff, self.chunk = float(cutoff), int(chunk)
        length, width = scenario.ego.length, scenario.ego.width
        self.edge_points = rectangle_edge_points(length, width, edge_spacing)
        self.interior_points = rectangle_interior_points(length, width, interior_spacing)
        self.radius = 0.5 * math.hypot(length, width)
        xmin, ymin, xmax, ymax = self.bounds
        pad = self.radius + 2 * grid_spacing
        self.h = float(grid_spacing)
        self.origin = (xmin - pad, ymin - pad)
        xs = np.arange(xmin - pad, xmax + pad + self.h, self.h)
        ys = np.arange(ymin - pad, ymax + pad + self.h, self.h)
        sd = None
        for region in geo.regions:
            r = _truncated_sdf(region.geom, xs, ys, self.cutoff + 2 * self.h)
            sd = r if sd is None else np.minimum(sd, r)
        self.sd = None if sd is None else sd.astype(np.float32)

    def point_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distance (m) of points ``x, y`` (equal shapes) to the restricted set, clipped."""
        from scipy.ndimage import map_coordinates

        xmin, ymin, xmax, ymax = self.bounds
        d = np.minimum(np.minimum(x - xmin, xmax - x), np.minimum(y - ymin, ymax - y))
        if self.sd is not None:
            coords = [((x - self.origin[0]) / self.h).ravel(), ((y - self.origin[1]) / self.h).ravel()]
            g = map_coordinates(self.sd, coords, order=1, mode="nearest", prefilter=False)
            d = np.minimum(d, g.reshape(np.shape(x)))
        return np.clip(d, -self.cutoff, self.cutoff)

    def _footprint_min(self, p: np.ndarray, local: np.ndarray) -> np.ndarray:
        c, s = np.cos(p[:, 2])[:, None], np.sin(p[:, 2])[:, None]
        lx, ly = local[None, :, 0], local[None, :, 1]
        x = p[:, 0][:, None] + c * lx - s * ly
        y = p[:, 1][:, None] + s * lx + c * ly
        return self.point_distance(x, y).min(axis=1)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        p = np.asarray(poses, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"poses must have shape (K, 3) with columns x, y, theta; got {p.shape}")
        out = self.point_distance(p[:, 0], p[:, 1])
        near = np.flatnonzero(out - self.radius < self.cutoff)
        for start in range(0, near.size, self.chunk):
            idx = near[start : start + self.chunk]
            d = self._footprint_min(p[idx], self.edge_points)
            inside = d <= 0
            if np.any(inside) and len(self.interior_points):
                d[inside] = np.minimum(d[inside], self._footprint_min(p[idx[inside]], self.interior_points))
            out[idx] = d
        return out


def rectangle_edge_points(length: float, width: float, spacing: float) -> np.ndarray:
    """``(M, 2)`` points (m, footprint frame, x along the heading) on the edges of the ``length`` x
    ``width`` rectangle centred at 0, at most ``spacing`` apart, corners included."""
    hl, hw = 0.5 * length, 0.5 * width
    ex = np.linspace(-hl, hl, max(2, math.ceil(length / spacing) + 1))
    ey = np.linspace(-hw, hw, max(2, math.ceil(width / spacing) + 1))[1:-1]
    edges = [np.c_[ex, np.full_like(ex, side * hw)] for side in (-1, 1)]
    edges += [np.c_[np.full_like(ey, side * hl), ey] for side in (-1, 1)]
    return np.concatenate(edges)


def rectangle_interior_points(length: float, width: float, spacing: float) -> np.ndarray:
    """``(M, 2)`` points strictly inside the rectangle on a grid at most ``spacing`` apart (M may be 0)."""
    hl, hw = 0.5 * length, 0.5 * width
    ix = np.linspace(-hl, hl, max(2, math.ceil(length / spacing) + 1))[1:-1]
    iy = np.linspace(-hw, hw, max(2, math.ceil(width / spacing) + 1))[1:-1]
    gx, gy = np.meshgrid(ix, iy, indexing="ij")
    return np.c_[gx.ravel(), gy.ravel()]


def map_field_for(scenario, config: FactoredConfig):
    """The cached (or freshly trained) map field of ``scenario``'s static map and ego footprint.

    With ``config.map.loss == "distance"`` the field regresses :class:`FootprintDistance` (signed by
    the exact labels); its definition is part of the cache key. Returns ``field.cache.CacheResult``
    (``.model``, ``.loaded``, ``.meta`` with the training report).
    """
    from field.map_field import load_or_train_map_field

    def labels(poses: np.ndarray) -> np.ndarray:
        return collision_mask(scenario, poses, include_moving=False)

    key, target = static_key(scenario), None
    if config.map.loss == "distance":
        m = config.map
        # distances beyond what the clipped target can tell apart need no exact value
        reach = max(m.clip_free, m.clip_inside) * m.tau
        key = f"{key}:{FOOTPRINT_DISTANCE_VERSION}"
        target = _LazyTarget(scenario, reach + 0.5)
    memo = (key, tuple(scenario.bounds), config.map)
    known = _MAP_FIELDS.get(memo) if config.use_cache else None
    if known is not None:  # loaded in this process before: no file read
        return dataclasses.replace(known, loaded=True, retrained_because=None, seconds=0.0)
    result = load_or_train_map_field(
        labels, scenario.bounds, key, config.map, use_cache=config.use_cache, target_fn=target
    )
    if config.use_cache and result.path is not None:
        _MAP_FIELDS.put(memo, result)
    return result


#: map fields read from (or written to) the disk cache in this process, by cache identity: a plan on
#: a map planned before skips the file read (8-15 ms a plan); a few MB each
_MAP_FIELDS = Lru(8)


class _LazyTarget:
    """A :class:`FootprintDistance` built on its first call (a cached map field never needs it)."""

    def __init__(self, scenario, cutoff: float) -> None:
        self.scenario, self.cutoff, self.fn = scenario, cutoff, None

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        if self.fn is None:
            self.fn = FootprintDistance(self.scenario, self.cutoff)
        return self.fn(poses)


#: built factored NLPs kept per process (an NLP with its solver instances is a few MB; building one
#: costs 0.6 s, more than a warm solve), by the key of ``FactoredField.build``
_NLP_CACHE = Lru(4)


def cached_nlp(key):
    """The NLP cached under ``key`` (see ``FactoredField.build``), or None."""
    return _NLP_CACHE.get(key)


def cache_nlp(key, nlp) -> None:
    """Keep ``nlp`` under ``key`` (hashable), dropping the least recently used beyond the cache size."""
    _NLP_CACHE.put(key, nlp)


#: compiled Hessians of analytic parts per process (None: it could not be compiled), by structure,
#: weights but the penalty's softplus beta (which the analytic part does not use) and config
_COMPILED_CACHE = Lru(8)


def analytic_part(problem, weights, nlp_config, config: FactoredConfig):
    """The NLP's field-independent part for ``problem`` (``formulations.nlp.build_analytic``) and the
    seconds a first-time C compile took (0 otherwise).

    With ``config.compile_derivatives`` its Lagrangian Hessian, which IPOPT evaluates every iteration,
    is replaced by the same function compiled to C (``field.compiled``: generated by CasADi, compiled
    once per machine and structure, about 10 s at N = 100 with -O1, then loaded from the user cache)
    and kept per process: 0.70 -> 0.18 ms per call at N = 100. Only Hessians of at least
    ``config.compile_min_instructions`` SX instructions are compiled (smaller ones cost the SX machine
    little); the constraint Jacobian is not (0.13 -> 0.09 ms: not worth its 2.6 s compile). Where
    nothing can be compiled the SX function stays (the same numbers, slower).
    """
    from field.compiled import compiled_function
    from formulations.nlp import build_analytic, structure

    part = build_analytic(problem, weights, nlp_config)
    if not config.compile_derivatives or part.hess_lag.n_instructions() < config.compile_min_instructions:
        return part, 0.0
    key = (structure(problem), dataclasses.replace(weights, softplus_beta=0.0), nlp_config)
    seconds = 0.0
    if key in _COMPILED_CACHE:
        hess = _COMPILED_CACHE.get(key)
    else:
        hess, seconds = compiled_function(part.hess_lag)
        _COMPILED_CACHE.put(key, hess)
    return (part if hess is None else dataclasses.replace(part, hess_lag=hess)), seconds


def select_obstacles(scenario, route: np.ndarray, config: FactoredConfig) -> tuple[int, ...]:
    """Indices of the moving obstacles that get a slot: within ``obstacle_radius`` of the route's
    (x, y) at some sampled time they exist, nearest first, at most ``max_obstacles``."""
    if not scenario.moving_obstacles:
        return ()
    ts = obstacle_grid(scenario, config)
    near = []
    for i, ob in enumerate(scenario.moving_obstacles):
        live = ob.exists_at(ts)
        if not np.any(live):
            continue
        p = ob.pose_at(ts[live])
        d2 = (p[:, None, 0] - route[None, :, 0]) ** 2 + (p[:, None, 1] - route[None, :, 1]) ** 2
        d = float(np.sqrt(d2.min()))
        if d <= config.obstacle_radius:
            near.append((d, i))
    return tuple(i for _, i in sorted(near)[: config.max_obstacles])


def obstacle_grid(scenario, config: FactoredConfig) -> np.ndarray:
    """The obstacle-clock times (s) the trajectories are sampled on: [0, horizon + pad]."""
    end = scenario.horizon_hint() + config.horizon_pad
    n = int(math.ceil(end / config.obstacle_dt)) + 1
    return np.arange(n) * config.obstacle_dt


def slot_params(obstacles, n_slots: int, grid: np.ndarray) -> np.ndarray:
    """The NLP parameters of ``n_slots`` slots holding ``obstacles`` (MovingObstacle; the rest empty).

    Per slot: the poses at ``grid`` (L x 3: x, y, unwrapped heading, pose-major), then length, width,
    existence start and end.
    """
    if len(obstacles) > n_slots:
        raise ValueError(f"{len(obstacles)} obstacles do not fit {n_slots} slots")
    blocks = []
    for ob in obstacles:
        heading = np.interp(grid, ob.t, ob._theta_unwrapped)
        poses = np.stack([np.interp(grid, ob.t, ob.x), np.interp(grid, ob.t, ob.y), heading], axis=1)
        t0, t1 = (max(-_FAR, min(_FAR, v)) for v in ob.existence)
        blocks.append(np.concatenate([poses.reshape(-1), [ob.length, ob.width, t0, t1]]))
    empty = np.concatenate([np.zeros(3 * grid.size), [1.0, 1.0, _FAR, -_FAR]])  # never exists
    blocks += [empty] * (n_slots - len(obstacles))
    return np.concatenate(blocks) if blocks else np.zeros(0)


def field_function(
    map_fn: ca.Function,
    pair_fn: ca.Function | None,
    k: int,
    n_slots: int,
    grid: np.ndarray,
    ego_size: tuple[float, float],
    config: FactoredConfig,
) -> ca.Function:
    """``(P 4 x k, q) -> logits 1 x k (1 + n_slots)``: the map field at the poses plus an offset, then
    the pair field of every slot at the poses' times (obstacle clock), gated by each obstacle's
    existence.

    map_fn: 3 x k -> 1 x k; pair_fn: 7 x (k n_slots) -> 1 x (k n_slots) (None when n_slots = 0);
    q: the map offset (logit units; with a distance-like map field, ``g / tau`` grows the footprint's
    margin to the static map by about g m), then :func:`slot_params` of the slots. ego_size: (length,
    width) m the pair field sees (grown by the safety margin).
    """
    n_grid = grid.size
    per_slot = 3 * n_grid + _SLOT_TAIL
    pts, q = ca.MX.sym("P", 4, k), ca.MX.sym("q", _HEAD + per_slot * n_slots)
    logits = [map_fn(pts[0:3, :]) + q[0]]
    if n_slots:
        spline = _TRACK_FUNCTIONS[config.obstacle_track](grid).map(k)
        t = ca.fmin(ca.fmax(pts[3, :], float(grid[0])), float(grid[-1]))
        rel, gates = [], []
        for m in range(n_slots):
            base = _HEAD + m * per_slot
            values = q[base : base + 3 * n_grid]
            size = q[base + 3 * n_grid : base + 3 * n_grid + 2]
            t0, t1 = q[base + 3 * n_grid + 2], q[base + 3 * n_grid + 3]
            obstacle = spline(t, values)  # 3 x k
            rel.append(_pair_inputs(pts[0:3, :], obstacle, size, ego_size))
            b = config.gate_sharpness
            window = 1 / (1 + ca.exp(-b * (pts[3, :] - t0))) / (1 + ca.exp(-b * (t1 - pts[3, :])))
            gates.append(config.gate_depth * (1 - window))
        from field.factored_export import blend_start, far_blend_casadi

        inputs = ca.horzcat(*rel)
        net = pair_fn(inputs)
        if config.pair_cutoff is not None:
            r0 = ca.horzcat(
                *(ca.repmat(blend_start(r[3, 0], r[4, 0], ego_size, config.pair_cutoff), 1, k) for r in rel)
            )
            dist = ca.sqrt(inputs[0, :] ** 2 + inputs[1, :] ** 2)
            net = far_blend_casadi(net, dist, r0, config.pair_band, config.pair_far_logit)
        logits.append(net - ca.horzcat(*gates))
    fun = ca.Function("factored_field", [pts, q], [ca.horzcat(*logits)], ["P", "q"], ["logits"])
    return keep_alive(fun, map_fn, pair_fn)  # the exports live as long as the composite


def field_callback(
    map_field,
    pair_field,
    k: int,
    n_slots: int,
    grid: np.ndarray,
    ego_size: tuple[float, float],
    config: FactoredConfig,
) -> ca.Function:
    """The same function as :func:`field_function` as one numpy callback
    (``field.factored_export.factored_to_casadi``): exact Jacobian, exact Hessian blocks and a
    ``field_hessian`` Function ``(P, q, a, b) -> sum_j a_j g_j g_j' + b_j Hess(F_j)`` for the NLP.
    map_field, pair_field: the torch models (not their exports); pair_field may be None without slots."""
    from field.factored_export import HEAD, SLOT_TAIL, FactoredLayout, factored_to_casadi

    if (HEAD, SLOT_TAIL) != (_HEAD, _SLOT_TAIL):  # slot_params writes the layout the callback reads
        raise RuntimeError("field.factored_export's parameter layout differs from slot_params'")
    layout = FactoredLayout(
        k=int(k),
        n_slots=int(n_slots),
        grid=tuple(float(v) for v in grid),
        ego_size=tuple(float(v) for v in ego_size),
        gate_sharpness=float(config.gate_sharpness),
        gate_depth=float(config.gate_depth),
        pair_cutoff=None if config.pair_cutoff is None else float(config.pair_cutoff),
        pair_band=float(config.pair_band),
        far_logit=float(config.pair_far_logit),
        track=config.obstacle_track,
    )
    return factored_to_casadi(map_field, pair_field if n_slots else None, layout)


def _linear_track_function(grid: np.ndarray) -> ca.Function:
    return ca.interpolant("obstacle", "linear", [grid], 3)


def _bspline_track_function(grid: np.ndarray) -> ca.Function:
    from field.factored_export import bspline_controls, bspline_knots, is_uniform

    if not is_uniform(grid):
        raise ValueError("obstacle_track 'bspline' needs a uniformly spaced grid")
    t, values = ca.MX.sym("t"), ca.MX.sym("values", 3 * len(grid))
    pose = ca.bspline(t, bspline_controls(values), [bspline_knots(grid)], [3], 3, {})
    return ca.Function("obstacle", [t, values], [pose])


#: ``FactoredConfig.obstacle_track`` -> grid -> ``(t, values 3L) -> pose 3 x 1`` for t within the grid:
#: CasADi's linear interpolant, or ``casadi.bspline`` on the samples as control points (the MX form's
#: counterparts of ``field.factored_export.TRACKS``, equal to them in values and derivatives)
_TRACK_FUNCTIONS = {"linear": _linear_track_function, "bspline": _bspline_track_function}


def _pair_inputs(ego: ca.MX, obstacle: ca.MX, size: ca.MX, ego_size: tuple[float, float]) -> ca.MX:
    from field.pair import pair_inputs_casadi

    return pair_inputs_casadi(ego, obstacle, size, tuple(float(v) for v in ego_size))
