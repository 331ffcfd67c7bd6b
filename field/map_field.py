"""The map field: a static map's collision logit ``F_map(x, y, theta)`` for one ego footprint.

Trained once per map (and cached, :mod:`field.cache`) from a label function the caller hands in
(``poses (K, 3) -> (K,) bool``, True where the footprint at ``(x m, y m, theta rad)`` collides
with the static obstacles, leaves the drivable area or the map), to whole-map accuracy rather
than around one route. Sampling:

- a boundary pool, found once before training: uniform poses over the bounds, each paired with
  a nearby partner (Gaussian offset in x, y and theta); pairs with different labels straddle the
  free / collision boundary and are bisected a few times to points on it;
- a training set labelled once: pool points with Gaussian noise, and uniform poses (labels cost
  more than a training step near the boundary, where the caller's exact geometry is slowest, so
  each labelled pose is used several times);
- each batch: a share from each part, and hard examples (poses of the set misclassified in recent
  batches).

Capacity: by default (``encoding="grid"``) a cubic B-spline feature grid on (x, y) (a few
channels per control point, 1 m apart) and theta harmonics, then a small MLP; ``"fourier"`` is
one global MLP on Fourier features of (x, y) (see the README for how the two compare).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from field.cache import CacheResult, cache_key, load_or_train
from field.encodings import FourierMapEncoding, GridMapEncoding
from field.losses import FIELD_LOSSES, distance_target, field_loss, profile, signed_by_label, xy_slopes
from field.network import FieldNetwork

MAP_ENCODINGS = ("grid", "fourier")


class MapField(FieldNetwork):
    """:class:`FieldNetwork` on a map encoding: ``(K, 3)`` poses (x m, y m, theta rad) -> ``(K,)`` logits."""

    casadi_name = "map_field"

    def __init__(
        self,
        encoding: GridMapEncoding | FourierMapEncoding,
        activation: str = "softplus",
        hidden: tuple[int, ...] = (64, 64),
        seed: int = 0,
    ):
        if not isinstance(encoding, GridMapEncoding | FourierMapEncoding):
            raise TypeError(f"a MapField needs a map encoding, got {type(encoding).__name__}")
        super().__init__(encoding, activation, hidden, seed)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(self.encoding.bounds)


@dataclass(frozen=True)
class MapTrainConfig:
    """Architecture and training of a map field (lengths m, angles rad).

    Attributes:
        encoding: "grid" (B-spline feature grid, default) or "fourier" (global MLP).
        spacing, channels: grid control-point spacing and channels per point; grid_init_std: standard
            deviation of the initial control values.
        fourier_features, fourier_scale: for "fourier" (scale in 1 / normalised unit; the
            normalised map is [-1, 1] across).
        theta_harmonics: harmonics of theta; theta_period: pi (a footprint symmetric under a half
            turn, as the centred ego rectangle) or 2 pi; None detects it from the labels (pi when
            turning every pool pose by pi keeps its label, else 2 pi).
        activation, hidden: the MLP.
        steps, batch, lr, grid_lr, lr_final_fraction: Adam steps; the grid's own (larger) step;
            both decay on a cosine to lr_final_fraction of their start.
        boundary_fraction, boundary_sigma, boundary_sigma_theta: share of each batch drawn around
            boundary-pool points and their noise.
        hard_fraction, hard_capacity: hard-example replay (share of the batch, buffer size).
        n_boundary_set, n_uniform_set, uniform_per_m2: sizes of the two parts of the training set
            (the uniform part at least uniform_per_m2 per m^2: on the 2.3 km x 120 m DEU_A9 map a
            fixed 400k uniform poses left deep collision areas under-trained, 1.8 % missed
            collisions overall, against 0.14 % with 1.5 M).
        pool_size, pool_per_m2, pool_sigma, pool_sigma_theta, pool_bisections: the boundary pool's
            uniform poses (at least pool_size, and pool_per_m2 per m^2 of the bounds), partner offsets
            and bisection steps (the boundary is located to pool_sigma / 2^bisections).
        loss: "bce" (a classifier of the labels) or "distance": the logit regressed onto
            ``clip(-sd / tau, -clip_free, clip_inside)`` of the caller's signed distance sd (m, the
            ``target_fn`` of :func:`train_map_field`, signed by the exact labels) plus ``cls_weight``
            times the BCE (:mod:`field.losses`): a distance-like logit, slope 1 / tau per m across the
            boundary, the same zero level set. tau (m per logit unit), clip_free, clip_inside (logit
            units), cls_weight: see above.
        pos_weight: BCE weight of colliding poses (2: fewer missed collisions for a few more false
            alarms; on crossing it took the missed collisions within 1 m of the boundary from 3.0 %
            to 2.4 %, and beyond 0.1 m of it from 0.7 % to 0.3 %).
        n_heldout, n_heldout_boundary: uniform and near-boundary held-out poses of the report
            (:func:`evaluate_map_field`); band: the report's near-boundary band, m.
        seed: seed of everything (weights, sampling, held-out set).
    """

    encoding: str = "grid"
    spacing: float = 1.0
    channels: int = 8
    grid_init_std: float = 0.1
    fourier_features: int = 128
    fourier_scale: float = 64.0
    theta_harmonics: int = 4
    theta_period: float | None = None
    activation: str = "softplus"
    hidden: tuple[int, ...] = (64, 64)
    steps: int = 2000
    batch: int = 4096
    lr: float = 3e-3
    grid_lr: float = 3e-2
    lr_final_fraction: float = 0.03
    boundary_fraction: float = 0.5
    boundary_sigma: float = 0.3
    boundary_sigma_theta: float = 0.1
    hard_fraction: float = 0.15
    hard_capacity: int = 50_000
    n_boundary_set: int = 600_000
    n_uniform_set: int = 400_000
    uniform_per_m2: float = 5.0
    pool_size: int = 400_000
    pool_per_m2: float = 4.5
    pool_sigma: float = 1.0
    pool_sigma_theta: float = 0.3
    pool_bisections: int = 6
    loss: str = "bce"
    tau: float = 0.25
    clip_free: float = 8.0
    clip_inside: float = 12.0
    cls_weight: float = 0.1
    pos_weight: float = 2.0
    n_heldout: int = 50_000
    n_heldout_boundary: int = 20_000
    band: float = 1.0
    seed: int = 0

    def __post_init__(self):
        if self.encoding not in MAP_ENCODINGS:
            raise ValueError(f"MapTrainConfig.encoding must be one of {MAP_ENCODINGS}, got {self.encoding!r}")
        positive = (
            "spacing",
            "channels",
            "fourier_features",
            "fourier_scale",
            "theta_harmonics",
            "steps",
            "batch",
            "lr",
            "grid_lr",
            "lr_final_fraction",
            "hard_capacity",
            "pool_size",
            "pool_sigma",
            "pos_weight",
            "n_heldout",
            "band",
            "n_boundary_set",
            "n_uniform_set",
            "tau",
            "clip_free",
            "clip_inside",
        )
        if self.loss not in FIELD_LOSSES:
            raise ValueError(f"MapTrainConfig.loss must be one of {FIELD_LOSSES}, got {self.loss!r}")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"MapTrainConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "boundary_sigma",
            "boundary_sigma_theta",
            "pool_sigma_theta",
            "pool_bisections",
            "n_heldout_boundary",
            "grid_init_std",
            "pool_per_m2",
            "uniform_per_m2",
            "cls_weight",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MapTrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        shares = (self.boundary_fraction, self.hard_fraction)
        if min(shares) < 0 or sum(shares) >= 1:
            raise ValueError(f"boundary and hard fractions must be >= 0 and sum below 1, got {shares}")
        if self.theta_period is not None and not (
            math.isclose(self.theta_period, math.pi) or math.isclose(self.theta_period, 2 * math.pi)
        ):
            raise ValueError(f"MapTrainConfig.theta_period must be pi, 2 pi or None, got {self.theta_period}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"MapTrainConfig.hidden must be positive widths, got {self.hidden}")

    @classmethod
    def from_dict(cls, d: dict) -> MapTrainConfig:
        """Build from a dict; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown MapTrainConfig keys {sorted(unknown)}; valid keys: {sorted(names)}")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


def build_map_field(bounds, config: MapTrainConfig, theta_period: float) -> MapField:
    """An untrained :class:`MapField` over ``bounds`` (xmin, ymin, xmax, ymax) m as the config says."""
    c = config
    if c.encoding == "grid":
        enc = GridMapEncoding(
            bounds,
            spacing=c.spacing,
            channels=c.channels,
            theta_harmonics=c.theta_harmonics,
            theta_period=theta_period,
            init_std=c.grid_init_std,
            seed=c.seed,
        )
    else:
        enc = FourierMapEncoding(
            bounds,
            fourier_features=c.fourier_features,
            fourier_scale=c.fourier_scale,
            theta_harmonics=c.theta_harmonics,
            theta_period=theta_period,
            seed=c.seed,
        )
    return MapField(enc, activation=c.activation, hidden=c.hidden, seed=c.seed)


# ---------------------------------------------------------------------------------------------
# sampling


class Labeller:
    """Calls the caller's label function with checks, counting calls and time."""

    def __init__(self, label_fn):
        if not callable(label_fn):
            raise TypeError("label_fn must be callable: poses (K, 3) -> (K,) bool")
        self.fn = label_fn
        self.calls = 0
        self.poses = 0
        self.seconds = 0.0

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        lab = np.asarray(self.fn(poses))
        self.seconds += time.perf_counter() - start
        if lab.shape != (poses.shape[0],):
            raise ValueError(f"label_fn returned shape {lab.shape}, expected ({poses.shape[0]},)")
        self.calls += 1
        self.poses += poses.shape[0]
        return lab.astype(bool)


def uniform_poses(bounds, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` poses uniform over the bounds and all headings."""
    xmin, ymin, xmax, ymax = bounds
    return np.column_stack(
        [rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n), rng.uniform(-np.pi, np.pi, n)]
    )


def _clip_to(bounds, p: np.ndarray) -> np.ndarray:
    p[:, 0] = np.clip(p[:, 0], bounds[0], bounds[2])
    p[:, 1] = np.clip(p[:, 1], bounds[1], bounds[3])
    return p


def boundary_pool(
    label: Labeller,
    bounds,
    n: int,
    sigma: float,
    sigma_theta: float,
    bisections: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Poses ``(M, 3)`` on the free / collision boundary, found by bisecting straddling pairs.

    ``n`` uniform poses each get a partner offset by N(0, sigma^2) in x, y and N(0, sigma_theta^2)
    in theta; the pairs whose labels differ are bisected ``bisections`` times.
    """
    a = uniform_poses(bounds, n, rng)
    b = _clip_to(bounds, a + rng.standard_normal((n, 3)) * np.array([sigma, sigma, sigma_theta]))
    la, lb = label(a), label(b)
    cross = la != lb
    a, b, la = a[cross], b[cross], la[cross]
    for _ in range(bisections):
        m = 0.5 * (a + b)
        lm = label(m)
        same = lm == la  # the boundary lies between m and b
        a = np.where(same[:, None], m, a)
        b = np.where(same[:, None], b, m)
    return 0.5 * (a + b)


def _detect_period(label: Labeller, bounds, rng, n: int = 20000) -> float:
    """pi if turning poses by pi never changes their label (centred, symmetric footprint), else 2 pi."""
    p = uniform_poses(bounds, n, rng)
    q = p.copy()
    q[:, 2] += np.pi
    return math.pi if np.array_equal(label(p), label(q)) else 2 * math.pi


def near_boundary(
    label: Labeller, poses: np.ndarray, labels: np.ndarray, radius: float, n_dirs: int = 16, n_rings: int = 4
) -> np.ndarray:
    """``(K,)`` bool: does a pose within ``radius`` m in (x, y) (same heading) have the other label?

    Probes ``n_dirs`` directions on ``n_rings`` circles up to ``radius``: an estimate of "within
    ``radius`` of the boundary" from the label function alone.
    """
    ang = np.linspace(0, 2 * np.pi, n_dirs, endpoint=False)
    rings = radius * np.arange(1, n_rings + 1) / n_rings
    off = np.stack([np.outer(rings, np.cos(ang)).ravel(), np.outer(rings, np.sin(ang)).ravel()], axis=1)
    k, m = poses.shape[0], off.shape[0]
    probes = np.repeat(poses, m, axis=0)
    probes[:, :2] += np.tile(off, (k, 1))
    other = label(probes).reshape(k, m)
    return np.any(other != labels[:, None], axis=1)


# ---------------------------------------------------------------------------------------------
# training and evaluation


def _rates(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    pos, neg = int(label.sum()), int((~label).sum())
    return {
        "n": int(label.size),
        "n_collide": pos,
        "accuracy": float((pred == label).mean()) if label.size else math.nan,
        "fnr": float((~pred & label).sum() / pos) if pos else math.nan,
        "fpr": float((pred & ~label).sum() / neg) if neg else math.nan,
    }


def evaluate_map_field(
    model: MapField,
    label_fn,
    n: int = 50_000,
    band: float = 1.0,
    seed: int = 1,
    n_boundary: int = 20_000,
    fine: float = 0.1,
) -> dict:
    """Held-out accuracy of a map field against ``label_fn`` (fresh poses from ``seed``).

    - ``"overall"``: ``n`` poses uniform over the field's bounds and headings;
    - ``"near_boundary"``: those of them within ``band`` m of the boundary (:func:`near_boundary`);
    - ``"boundary_set"``: ``n_boundary`` poses drawn around a fresh boundary pool (N(0, 0.5^2) m in
      x, y), kept when within ``band`` m of the boundary: many more near-boundary poses than the
      uniform draw has; ``"boundary_set_beyond_fine"``: those more than ``fine`` m from it.

    Each entry: ``{"n", "n_collide", "accuracy", "fnr", "fpr"}`` (fnr: missed collisions /
    colliding poses; fpr: false alarms / free poses; NaN where undefined).
    """
    label = label_fn if isinstance(label_fn, Labeller) else Labeller(label_fn)
    rng = np.random.default_rng(seed)
    poses = uniform_poses(model.bounds, n, rng)
    truth = label(poses)
    pred = model.predict(poses) > 0
    near = near_boundary(label, poses, truth, band)
    out = {
        "overall": _rates(pred, truth),
        "near_boundary": _rates(pred[near], truth[near]),
        "share_near_boundary": float(near.mean()),
        "band_m": float(band),
        "fine_m": float(fine),
    }
    if n_boundary:
        pool = boundary_pool(label, model.bounds, max(10 * n_boundary, 100_000), 1.0, 0.3, 6, rng)
        if len(pool):
            bp = pool[rng.integers(len(pool), size=n_boundary)]
            bp[:, :2] += 0.5 * rng.standard_normal((n_boundary, 2))
            bp = _clip_to(model.bounds, bp)
            bt = label(bp)
            bpred = model.predict(bp) > 0
            in_band = near_boundary(label, bp, bt, band)
            beyond = in_band & ~near_boundary(label, bp, bt, fine)
            out["boundary_set"] = _rates(bpred[in_band], bt[in_band])
            out["boundary_set_beyond_fine"] = _rates(bpred[beyond], bt[beyond])
    return out


def _adam(groups) -> torch.optim.Optimizer:
    """Adam, fused where this torch supports it on the CPU (a 740k-parameter grid: 1.6 ms instead of 5)."""
    try:
        return torch.optim.Adam(groups, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups, foreach=True)


def _lr_factor(cfg: MapTrainConfig, step: int) -> float:
    frac = step / max(1, cfg.steps - 1)
    lo = cfg.lr_final_fraction
    return lo + 0.5 * (1 - lo) * (1 + math.cos(math.pi * frac))


def train_map_field(
    label_fn,
    bounds,
    config: MapTrainConfig | None = None,
    log_every: int = 0,
    evaluate: bool = True,
    target_fn=None,
) -> tuple[MapField, dict]:
    """Train a map field over ``bounds`` (xmin, ymin, xmax, ymax, m) on ``label_fn``'s labels.

    ``label_fn``: ``poses (K, 3) ndarray (x, y, theta) -> (K,) bool``, True = collision (the
    caller's exact geometry; a safety margin is the caller's choice of footprint).
    ``target_fn``: ``poses (K, 3) -> (K,)`` signed distance (m, positive when free, a penetration
    measure when colliding) of the same footprint, needed by ``config.loss == "distance"``; its sign
    is overruled by the labels (:func:`field.losses.signed_by_label`).

    Returns ``(model, report)``: the report holds the config, the detected theta period, the
    boundary-pool size, training seconds (wall and CPU of this process; label time apart), the
    final loss and, with ``evaluate``, :func:`evaluate_map_field` on a held-out set.
    """
    cfg = config if config is not None else MapTrainConfig()
    if cfg.loss == "distance" and not callable(target_fn):
        raise ValueError(
            "MapTrainConfig.loss='distance' needs target_fn: poses (K, 3) -> (K,) signed distance, m"
        )
    bounds = tuple(float(b) for b in bounds)
    label = Labeller(label_fn)
    rng = np.random.default_rng(cfg.seed)
    wall, cpu = time.perf_counter(), time.process_time()
    period = cfg.theta_period if cfg.theta_period is not None else _detect_period(label, bounds, rng)
    model = build_map_field(bounds, cfg, period)
    area = (bounds[2] - bounds[0]) * (bounds[3] - bounds[1])
    n_pool = max(cfg.pool_size, round(cfg.pool_per_m2 * area))
    n_uniform = max(cfg.n_uniform_set, round(cfg.uniform_per_m2 * area))
    pool = boundary_pool(
        label, bounds, n_pool, cfg.pool_sigma, cfg.pool_sigma_theta, cfg.pool_bisections, rng
    )
    pool_seconds = time.perf_counter() - wall
    noise = np.array([cfg.boundary_sigma, cfg.boundary_sigma, cfg.boundary_sigma_theta])
    n_bset = cfg.n_boundary_set if len(pool) else 0
    xb = (
        pool[rng.integers(len(pool), size=n_bset)] + rng.standard_normal((n_bset, 3)) * noise
        if n_bset
        else None
    )
    xs = _clip_to(
        bounds,
        np.concatenate([p for p in (xb, uniform_poses(bounds, n_uniform, rng)) if p is not None]),
    )
    ys = label(xs)
    data_x, data_y = torch.from_numpy(xs).float(), torch.from_numpy(ys).float()
    data_t, target_seconds = None, 0.0
    if cfg.loss == "distance":
        t0 = time.perf_counter()
        sd = signed_by_label(_call_target(target_fn, xs), ys)
        data_t = torch.from_numpy(distance_target(sd, cfg.tau, cfg.clip_free, cfg.clip_inside)).float()
        target_seconds = time.perf_counter() - t0
    data_seconds = time.perf_counter() - wall
    grid_params = [p for name, p in model.named_parameters() if name == "encoding.grid"]
    other = [p for name, p in model.named_parameters() if name != "encoding.grid"]
    groups = [{"params": other, "lr": cfg.lr, "base": cfg.lr}]
    if grid_params:
        groups.append({"params": grid_params, "lr": cfg.grid_lr, "base": cfg.grid_lr})
    opt = _adam(groups)
    pos_weight = torch.tensor(cfg.pos_weight)
    n_b = round(cfg.boundary_fraction * cfg.batch) if n_bset else 0
    n_h = round(cfg.hard_fraction * cfg.batch)
    hard = np.zeros(0, dtype=np.int64)
    loss_value, history = math.nan, []
    for step in range(cfg.steps):
        parts = [rng.integers(n_bset, size=n_b)] if n_b else []
        if len(hard) and n_h:
            parts.append(hard[rng.integers(len(hard), size=n_h)])
        parts.append(rng.integers(n_bset, len(xs), size=cfg.batch - sum(len(p) for p in parts)))
        idx = np.concatenate(parts)
        f = _lr_factor(cfg, step)
        for g in opt.param_groups:
            g["lr"] = g["base"] * f
        logits = model(data_x[idx])
        y = data_y[idx]
        loss = field_loss(logits, y, None if data_t is None else data_t[idx], pos_weight, cfg.cls_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        wrong = ((logits.detach() > 0) != (y > 0.5)).numpy()
        hard = np.concatenate([hard, idx[wrong]])[-cfg.hard_capacity :]
        loss_value = float(loss.detach())
        if log_every and (step % log_every == 0 or step == cfg.steps - 1):
            history.append((step, loss_value, float(wrong.mean())))
            print(f"step {step:5d}  loss {loss_value:.4f}  batch error {wrong.mean():.4f}", flush=True)
    model.eval()
    report = {
        "config": cfg.to_dict(),
        "bounds": list(bounds),
        "theta_period": period,
        "boundary_pool": int(len(pool)),
        "train_seconds": time.perf_counter() - wall,
        "train_cpu_seconds": time.process_time() - cpu,
        "pool_seconds": pool_seconds,
        "data_seconds": data_seconds,
        "target_seconds": target_seconds,
        "n_train_set": int(len(xs)),
        "label_seconds": label.seconds,
        "label_poses": label.poses,
        "final_loss": loss_value,
        "history": history,
        "n_parameters": int(sum(p.numel() for p in model.parameters())),
    }
    if evaluate:
        report["accuracy"] = evaluate_map_field(
            model, label, cfg.n_heldout, cfg.band, seed=cfg.seed + 1, n_boundary=cfg.n_heldout_boundary
        )
        if target_fn is not None and cfg.n_heldout_boundary:
            report["logit_profile"] = map_logit_profile(
                model, label, target_fn, cfg.tau, cfg.n_heldout_boundary, seed=cfg.seed + 2
            )
    return model, report


def _call_target(target_fn, poses: np.ndarray) -> np.ndarray:
    sd = np.asarray(target_fn(poses), dtype=np.float64)
    if sd.shape != (poses.shape[0],):
        raise ValueError(f"target_fn returned shape {sd.shape}, expected ({poses.shape[0]},)")
    if not np.all(np.isfinite(sd)):
        raise ValueError("target_fn returned non-finite distances")
    return sd


def map_logit_profile(
    model: MapField, label_fn, target_fn, tau: float, n: int = 20_000, seed: int = 2
) -> dict:
    """How distance-like a map field is (:func:`field.losses.profile`) on ``n`` poses drawn around a
    fresh boundary pool (N(0, 1.5^2) m in x, y): sd from ``target_fn``, signed by ``label_fn``."""
    label = label_fn if isinstance(label_fn, Labeller) else Labeller(label_fn)
    rng = np.random.default_rng(seed)
    pool = boundary_pool(label, model.bounds, max(10 * n, 100_000), 1.0, 0.3, 6, rng)
    if not len(pool):
        return {}
    p = pool[rng.integers(len(pool), size=n)]
    p[:, :2] += 1.5 * rng.standard_normal((n, 2))
    p = _clip_to(model.bounds, p)
    sd = signed_by_label(_call_target(target_fn, p), label(p))
    logits, slopes = xy_slopes(model, p)
    return profile(logits, slopes, sd, tau)


def load_or_train_map_field(
    label_fn,
    bounds,
    key: str,
    config: MapTrainConfig | None = None,
    *,
    use_cache: bool = True,
    cache_dir=None,
    log_every: int = 0,
    target_fn=None,
) -> CacheResult:
    """The map field of ``key`` from the cache, or trained by :func:`train_map_field` and cached.

    ``key``: the caller's hash of what the labels depend on (static geometry, ego footprint and
    margin, and the target function's definition when it is used; see :func:`field.cache.cache_key`).
    The file name also hashes ``bounds`` and ``config``,
    so a changed field configuration never loads a stale field. ``result.meta`` is the training
    report (config, accuracy, seconds); ``result.loaded`` says whether training was skipped.
    """
    cfg = config if config is not None else MapTrainConfig()
    bounds = tuple(float(b) for b in bounds)
    full_key = cache_key("map_field", key, bounds, cfg)
    return load_or_train(
        full_key,
        lambda: train_map_field(label_fn, bounds, cfg, log_every=log_every, target_fn=target_fn),
        use_cache=use_cache,
        cache_dir=cache_dir,
        classes={"MapField": MapField},
        expected_class=MapField,
    )
