"""The factored collision model: nothing is retrained per plan.

``F(x, y, theta, t) = [F_map(x, y, theta), F_pair(ego pose in obstacle m's frame at t) for each m]``:

- the map field ``F_map`` (``field.map_field``): the static obstacles and drivable area for one ego
  footprint (grown by the safety margin), trained once per map and cached on disk, keyed by the
  static geometry's hash (``geometry.static_key``) and the field configuration;
- the pair field ``F_pair`` (``field.pair``): trained once, offline, on exact rectangle geometry and
  shipped with the package; its inputs are the ego's pose in the obstacle's frame and both sizes;
- each moving obstacle's pose at the plan's times comes from its known trajectory, sampled on a
  uniform grid of the obstacle clock and interpolated in the NLP by a cubic B-spline whose values
  are NLP parameters (smooth in t, exact at the samples for a car at constant velocity); so time
  enters exactly and a new schedule changes parameters, not fields.

An obstacle "slot" of the NLP holds one obstacle: its sampled poses (x, y, unwrapped heading), its
size and its existence interval; outside that interval its logits are pushed far below the decision
boundary by a smooth gate (``gate_depth`` x (1 - window(t))). Empty slots are gated off everywhere.
Which obstacles get a slot: those that come within ``obstacle_radius`` of the initial path, at any
time (the plan stays near its initial path: the NLP's trust region, the road).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from dnfomp_nlp.geometry import collision_mask, static_key

#: parameters per obstacle slot after its sampled poses: length, width (m), existence start, end (s)
_SLOT_TAIL = 4
_FAR = 1e9  # s: "always" for an existence interval


def _map_train_config():
    from field.map_field import MapTrainConfig

    return MapTrainConfig()


@dataclass(frozen=True)
class FactoredConfig:
    """Settings of the factored collision model (lengths m, times s).

    max_obstacles: obstacle slots in the NLP (the nearest obstacles first when more qualify).
    obstacle_radius: an obstacle gets a slot when it comes within this distance of the initial path.
    obstacle_dt: spacing of the obstacle-clock grid the trajectories are sampled on (CommonRoad's
    0.1 s steps are smoothed over 0.2 s; the built-in cars drive straight lines or gentle arcs).
    horizon_pad: the grid extends this far past the scenario's horizon (the plan may arrive later).
    gate_sharpness (1/s), gate_depth (logit units): the existence gate's sigmoid and how far below the
    boundary an absent obstacle's logit goes. use_cache: read and write map fields in the user cache
    (``field.cache``); False trains afresh every time (``--no-cache``). map: the map field's training.
    """

    max_obstacles: int = 8
    obstacle_radius: float = 30.0
    obstacle_dt: float = 0.2
    horizon_pad: float = 10.0
    gate_sharpness: float = 10.0
    gate_depth: float = 50.0
    use_cache: bool = True
    map: Any = field(default_factory=_map_train_config)

    def __post_init__(self) -> None:
        if isinstance(self.max_obstacles, bool) or self.max_obstacles < 1:
            raise ValueError(f"max_obstacles must be a positive integer, got {self.max_obstacles}")
        for name in ("obstacle_radius", "obstacle_dt", "gate_sharpness", "gate_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.horizon_pad >= 0:
            raise ValueError(f"horizon_pad must be >= 0, got {self.horizon_pad}")


def map_field_for(scenario, config: FactoredConfig):
    """The cached (or freshly trained) map field of ``scenario``'s static map and ego footprint.

    Returns ``field.cache.CacheResult`` (``.model``, ``.loaded``, ``.meta`` with the training report).
    """
    from field.map_field import load_or_train_map_field

    def labels(poses: np.ndarray) -> np.ndarray:
        return collision_mask(scenario, poses, include_moving=False)

    return load_or_train_map_field(
        labels, scenario.bounds, static_key(scenario), config.map, use_cache=config.use_cache
    )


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
    """``(P 4 x k, q) -> logits 1 x k (1 + n_slots)``: the map field at the poses, then the pair field of
    every slot at the poses' times (obstacle clock), gated by each obstacle's existence.

    map_fn: 3 x k -> 1 x k; pair_fn: 7 x (k n_slots) -> 1 x (k n_slots) (None when n_slots = 0);
    q: :func:`slot_params` of the slots. ego_size: (length, width) m the pair field sees (grown by the
    safety margin).
    """
    n_grid = grid.size
    per_slot = 3 * n_grid + _SLOT_TAIL
    pts, q = ca.MX.sym("P", 4, k), ca.MX.sym("q", per_slot * n_slots)
    logits = [map_fn(pts[0:3, :])]
    if n_slots:
        spline = ca.interpolant("obstacle", "linear", [grid], 3).map(k)
        t = ca.fmin(ca.fmax(pts[3, :], float(grid[0])), float(grid[-1]))
        rel, gates = [], []
        for m in range(n_slots):
            base = m * per_slot
            values = q[base : base + 3 * n_grid]
            size = q[base + 3 * n_grid : base + 3 * n_grid + 2]
            t0, t1 = q[base + 3 * n_grid + 2], q[base + 3 * n_grid + 3]
            obstacle = spline(t, values)  # 3 x k
            rel.append(_pair_inputs(pts[0:3, :], obstacle, size, ego_size))
            b = config.gate_sharpness
            window = 1 / (1 + ca.exp(-b * (pts[3, :] - t0))) / (1 + ca.exp(-b * (t1 - pts[3, :])))
            gates.append(config.gate_depth * (1 - window))
        logits.append(pair_fn(ca.horzcat(*rel)) - ca.horzcat(*gates))
    return ca.Function("factored_field", [pts, q], [ca.horzcat(*logits)], ["P", "q"], ["logits"])


def _pair_inputs(ego: ca.MX, obstacle: ca.MX, size: ca.MX, ego_size: tuple[float, float]) -> ca.MX:
    from field.pair import pair_inputs_casadi

    return pair_inputs_casadi(ego, obstacle, size, tuple(float(v) for v in ego_size))
