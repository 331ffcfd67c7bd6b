"""The pair field: ego pose in a moving obstacle's frame (and both sizes) -> collision logit.

``F_pair(dx, dy, dtheta, lo, wo, le, we)`` is positive where the ego rectangle (length ``le``,
width ``we``, m) centred at ``(dx, dy)`` in the obstacle's centre frame with heading ``dtheta``
relative to the obstacle's overlaps the obstacle rectangle (``lo`` x ``wo``). Sizes are inputs, so
one network serves any ego and obstacle in its trained ranges, and a safety margin is a grown ego
(or obstacle). Trained once, offline, on exact geometry (:mod:`field.rectangles`); shipped as
``field/data/pair_field.pt`` with its measured accuracy in ``field/data/pair_field.json``
(``python scripts/train_pair_field.py`` rebuilds both).

Training batches mix: points near the contact boundary (a point on the boundary of the
Minkowski sum of the two rectangles, moved along its normal by a Gaussian offset), points uniform
in a box around the contact region, a few far points, and hard examples (misclassified points of
earlier batches, re-jittered and relabelled).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np
import torch

from field import rectangles
from field.encodings import PairEncoding
from field.losses import CLS_LOSSES, FIELD_LOSSES, distance_target, field_loss, profile, xy_slopes
from field.network import FieldNetwork, load_network, save_network

PAIR_INPUTS = PairEncoding.input_names
PAIR_LOSSES = FIELD_LOSSES


class PairField(FieldNetwork):
    """:class:`FieldNetwork` on a :class:`field.encodings.PairEncoding`: ``(K, 7) -> (K,)`` logits.

    Columns: dx, dy (m, ego centre in the obstacle's centre frame), dtheta (rad, ego heading minus
    obstacle heading), obstacle length, obstacle width, ego length, ego width (m).
    """

    casadi_name = "pair_field"

    def __init__(
        self,
        encoding: PairEncoding | None = None,
        activation: str = "softplus",
        hidden: tuple[int, ...] = (64, 64, 64),
        seed: int = 0,
    ):
        encoding = PairEncoding() if encoding is None else encoding
        if not isinstance(encoding, PairEncoding):
            raise TypeError(f"a PairField needs a PairEncoding, got {type(encoding).__name__}")
        super().__init__(encoding, activation, hidden, seed)

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        """Trained size ranges (m): obstacle_length, obstacle_width, ego_length, ego_width."""
        return dict(self.encoding.ranges)


# ---------------------------------------------------------------------------------------------
# relative poses


def pair_inputs(ego_pose, obstacle_pose, obstacle_size, ego_size) -> np.ndarray:
    """``(K, 7)`` pair-field inputs from world poses ``(K, 3)`` (x m, y m, theta rad) and sizes.

    ``obstacle_size``, ``ego_size``: ``(length, width)`` m, or ``(K, 2)`` arrays.
    """
    e = np.atleast_2d(np.asarray(ego_pose, dtype=np.float64))
    o = np.atleast_2d(np.asarray(obstacle_pose, dtype=np.float64))
    if e.shape[1] < 3 or o.shape[1] < 3:
        raise ValueError("ego_pose and obstacle_pose need columns x, y, theta")
    e, o = np.broadcast_arrays(e[:, :3], o[:, :3])
    c, s = np.cos(o[:, 2]), np.sin(o[:, 2])
    rx, ry = e[:, 0] - o[:, 0], e[:, 1] - o[:, 1]
    so = np.broadcast_to(np.asarray(obstacle_size, dtype=np.float64), (len(e), 2))
    se = np.broadcast_to(np.asarray(ego_size, dtype=np.float64), (len(e), 2))
    return np.column_stack([c * rx + s * ry, -s * rx + c * ry, e[:, 2] - o[:, 2], so, se])


def pair_inputs_casadi(ego_pose, obstacle_pose, obstacle_size, ego_size):
    """CasADi ``(7 x k)`` pair-field inputs from ``(3 x k)`` ego and obstacle poses (SX, MX or DM).

    ``obstacle_size``, ``ego_size``: ``(length, width)`` numbers or ``(2 x 1)`` / ``(2 x k)``
    symbols (NLP parameters). Differentiable in all of them.
    """
    k = ego_pose.size2()
    c, s = ca.cos(obstacle_pose[2, :]), ca.sin(obstacle_pose[2, :])
    rx, ry = ego_pose[0, :] - obstacle_pose[0, :], ego_pose[1, :] - obstacle_pose[1, :]

    def rows(size):
        size = ca.DM(list(size)) if isinstance(size, tuple | list) else size
        return size if size.size2() == k else ca.repmat(size, 1, k)

    return ca.vertcat(
        c * rx + s * ry,
        -s * rx + c * ry,
        ego_pose[2, :] - obstacle_pose[2, :],
        rows(obstacle_size),
        rows(ego_size),
    )


# ---------------------------------------------------------------------------------------------
# training


@dataclass(frozen=True)
class PairTrainConfig:
    """Settings of :func:`train_pair_field` (lengths in m).

    Attributes:
        steps, batch, lr, lr_final: Adam steps of ``batch`` samples, learning rate decayed from lr
            to lr_final on a cosine.
        boundary_fraction: share of each batch drawn near the contact boundary, with normal
            offsets ~ N(0, sigma^2), sigma drawn from ``boundary_sigmas``.
        uniform_margin: the uniform share is drawn in a box reaching this far beyond the largest
            contact distance of the sample's sizes.
        far_fraction, far_radius: share drawn uniformly in a disc of far_radius (the far field must
            be free).
        hard_fraction, hard_capacity, hard_jitter: share re-drawn from a buffer of the last
            hard_capacity misclassified samples, moved by N(0, hard_jitter^2) in (dx, dy).
        loss: "bce" trains a classifier (binary cross-entropy on the labels: logits grow steep and
            large, +-20..80); "distance" regresses the logit onto the clipped scaled signed distance
            ``F* = clip(-sd / tau, -clip_free, clip_inside)`` (Huber loss, unit threshold) plus
            ``cls_weight`` times the BCE, so that the logit is distance-like (slope 1 / tau per m
            across the contact boundary, growing with the penetration depth) with the same zero
            level set. tau (m per logit unit), clip_free, clip_inside (logit units): see above.
            cls_loss, cls_margin: the classification share, "bce" or "hinge" (a squared hinge with
            that margin in logit units, :func:`field.losses.field_loss`).
        label_temperature: with loss "bce": 0 trains on hard labels; t > 0 on the soft label
            sigmoid(-sd / t) of the exact signed distance sd, so that near the boundary the logit
            approaches -sd / t.
        pos_weight: BCE weight of overlapping samples.
        n_heldout: size of each held-out set of the accuracy report.
        seed: seed of the sampling and of the held-out sets' generator (seed + 1).
    """

    steps: int = 12000
    batch: int = 4096
    lr: float = 3e-3
    lr_final: float = 5e-5
    boundary_fraction: float = 0.6
    boundary_sigmas: tuple[float, ...] = (0.05, 0.2, 0.6)
    uniform_margin: float = 4.0
    far_fraction: float = 0.03
    far_radius: float = 100.0
    hard_fraction: float = 0.1
    hard_capacity: int = 20000
    hard_jitter: float = 0.02
    loss: str = "distance"
    tau: float = 0.25
    clip_free: float = 8.0
    clip_inside: float = 40.0
    cls_weight: float = 4.0
    cls_loss: str = "hinge"
    cls_margin: float = 0.25
    label_temperature: float = 0.0
    pos_weight: float = 1.0
    n_heldout: int = 100_000
    seed: int = 0

    def __post_init__(self):
        for name in (
            "steps",
            "batch",
            "lr",
            "lr_final",
            "far_radius",
            "hard_capacity",
            "pos_weight",
            "n_heldout",
            "tau",
            "clip_free",
            "clip_inside",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"PairTrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.cls_loss not in CLS_LOSSES:
            raise ValueError(f"PairTrainConfig.cls_loss must be one of {CLS_LOSSES}, got {self.cls_loss!r}")
        if not self.cls_margin >= 0:
            raise ValueError(f"PairTrainConfig.cls_margin must be >= 0, got {self.cls_margin}")
        if self.loss not in PAIR_LOSSES:
            raise ValueError(f"PairTrainConfig.loss must be one of {PAIR_LOSSES}, got {self.loss!r}")
        for name in ("uniform_margin", "hard_jitter", "label_temperature", "cls_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PairTrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        shares = (self.boundary_fraction, self.far_fraction, self.hard_fraction)
        if min(shares) < 0 or sum(shares) >= 1:
            raise ValueError(f"boundary, far and hard fractions must be >= 0 and sum below 1, got {shares}")
        if not self.boundary_sigmas or min(self.boundary_sigmas) <= 0:
            raise ValueError("PairTrainConfig.boundary_sigmas must be a non-empty tuple of sigmas > 0")

    @classmethod
    def from_dict(cls, d: dict) -> PairTrainConfig:
        """Build from a dict; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PairTrainConfig keys {sorted(unknown)}; valid keys: {sorted(names)}")
        d = dict(d)
        if "boundary_sigmas" in d:
            d["boundary_sigmas"] = tuple(d["boundary_sigmas"])
        return cls(**d)


def sample_sizes(ranges: dict, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 4)`` sizes (lo, wo, le, we) uniform over the ranges, m."""
    names = ("obstacle_length", "obstacle_width", "ego_length", "ego_width")
    return np.column_stack([rng.uniform(*ranges[k], n) for k in names])


def _with_pose(xy: np.ndarray, theta: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, theta, sizes])


def _contact_reach(sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest |dx| and |dy| (m) at which the rectangles can touch, per sample."""
    diag = 0.5 * np.hypot(sizes[:, 2], sizes[:, 3])
    return 0.5 * sizes[:, 0] + diag, 0.5 * sizes[:, 1] + diag


def sample_boundary(ranges, n, rng, sigmas) -> np.ndarray:
    """``(n, 7)`` samples near the contact boundary: normal offsets ~ N(0, sigma^2), sigma from sigmas."""
    sizes = sample_sizes(ranges, n, rng)
    theta = rng.uniform(-math.pi, math.pi, n)
    x = _with_pose(np.zeros((n, 2)), theta, sizes)
    pts, normals = rectangles.boundary_points(x, rng)
    sigma = np.asarray(sigmas)[rng.integers(len(sigmas), size=n)]
    x[:, :2] = pts + normals * (sigma * rng.standard_normal(n))[:, None]
    return x


def sample_uniform(ranges, n, rng, margin) -> np.ndarray:
    """``(n, 7)`` samples uniform in the box of contact reach + margin around the obstacle."""
    sizes = sample_sizes(ranges, n, rng)
    rx, ry = _contact_reach(sizes)
    xy = rng.uniform(-1, 1, (n, 2)) * np.column_stack([rx + margin, ry + margin])
    return _with_pose(xy, rng.uniform(-math.pi, math.pi, n), sizes)


def sample_far(ranges, n, rng, radius) -> np.ndarray:
    """``(n, 7)`` samples uniform in a disc of ``radius`` m (mostly far from contact)."""
    r = radius * np.sqrt(rng.random(n))
    a = rng.uniform(-math.pi, math.pi, n)
    xy = np.column_stack([r * np.cos(a), r * np.sin(a)])
    return _with_pose(xy, rng.uniform(-math.pi, math.pi, n), sample_sizes(ranges, n, rng))


def _targets(x: np.ndarray, cfg: PairTrainConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(BCE target, label, regression target or None) of samples ``x``."""
    sd = rectangles.signed_distance(x)
    label = sd <= 0
    reg = distance_target(sd, cfg.tau, cfg.clip_free, cfg.clip_inside) if cfg.loss == "distance" else None
    if cfg.loss == "bce" and cfg.label_temperature > 0:
        return 1 / (1 + np.exp(np.clip(sd / cfg.label_temperature, -50, 50))), label, reg
    return label.astype(np.float64), label, reg


def _lr(cfg: PairTrainConfig, step: int) -> float:
    frac = step / max(1, cfg.steps - 1)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))


def train_pair_field(
    config: PairTrainConfig | None = None, model: PairField | None = None, log_every: int = 0
) -> tuple[PairField, dict]:
    """Train a pair field on exact rectangle geometry; returns ``(model, report)``.

    ``model``: the network to train in place (default ``PairField()``). The report holds the
    config, the training seconds (wall and CPU of this process), the final loss and
    :func:`evaluate_pair_field` of the trained model. Deterministic for a given config and model
    seed (one torch thread).
    """
    cfg = config if config is not None else PairTrainConfig()
    model = model if model is not None else PairField()
    if not isinstance(model, PairField):
        raise TypeError(f"model must be a PairField, got {type(model).__name__}")
    rng = np.random.default_rng(cfg.seed)
    ranges = model.ranges
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    pos_weight = torch.tensor(cfg.pos_weight, dtype=torch.float32)
    n_b = round(cfg.boundary_fraction * cfg.batch)
    n_f = round(cfg.far_fraction * cfg.batch)
    n_h = round(cfg.hard_fraction * cfg.batch)
    hard = np.zeros((0, 7))
    wall, cpu = time.perf_counter(), time.process_time()
    loss_value, history = math.nan, []
    for step in range(cfg.steps):
        parts = [
            sample_boundary(ranges, n_b, rng, cfg.boundary_sigmas),
            sample_far(ranges, n_f, rng, cfg.far_radius),
        ]
        if len(hard) and n_h:
            h = hard[rng.integers(len(hard), size=n_h)].copy()
            h[:, :2] += cfg.hard_jitter * rng.standard_normal((n_h, 2))
            parts.append(h)
        parts.append(sample_uniform(ranges, cfg.batch - sum(len(p) for p in parts), rng, cfg.uniform_margin))
        x = np.concatenate(parts)
        target, label, reg = _targets(x, cfg)
        for group in opt.param_groups:
            group["lr"] = _lr(cfg, step)
        logits = model(torch.from_numpy(x).float())
        loss = field_loss(
            logits,
            torch.from_numpy(target).float(),
            None if reg is None else torch.from_numpy(reg).float(),
            pos_weight,
            cfg.cls_weight,
            cfg.cls_loss,
            cfg.cls_margin,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        wrong = (logits.detach().numpy() > 0) != label
        hard = np.concatenate([hard, x[wrong]])[-cfg.hard_capacity :]
        loss_value = float(loss.detach())
        if log_every and (step % log_every == 0 or step == cfg.steps - 1):
            history.append((step, loss_value, float(wrong.mean())))
            print(
                f"step {step:6d}  loss {loss_value:.4f}  batch error {wrong.mean():.4f}  hard {len(hard)}",
                flush=True,
            )
    seconds, cpu_seconds = time.perf_counter() - wall, time.process_time() - cpu
    report = {
        "config": asdict(cfg),
        "train_seconds": seconds,
        "train_cpu_seconds": cpu_seconds,
        "final_loss": loss_value,
        "history": history,
        "accuracy": evaluate_pair_field(model, n=cfg.n_heldout, seed=cfg.seed + 1),
        "logit_profile": logit_profile(model, cfg.tau, n=min(cfg.n_heldout, 20_000), seed=cfg.seed + 2),
    }
    return model, report


# ---------------------------------------------------------------------------------------------
# evaluation


def _rates(pred: np.ndarray, label: np.ndarray) -> dict[str, float]:
    pos, neg = int(label.sum()), int((~label).sum())
    return {
        "n": int(label.size),
        "n_overlap": pos,
        "accuracy": float((pred == label).mean()) if label.size else math.nan,
        "fnr": float((~pred & label).sum() / pos) if pos else math.nan,
        "fpr": float((pred & ~label).sum() / neg) if neg else math.nan,
    }


def evaluate_pair_field(
    model: PairField, n: int = 100_000, seed: int = 1, ranges: dict | None = None
) -> dict:
    """Held-out accuracy of a pair field against exact geometry, overall and near the boundary.

    Draws ``n`` samples of each kind with sizes uniform over ``ranges`` (default the model's):

    - ``"uniform"``: uniform in the box of contact reach + 4 m (the training box);
    - ``"boundary"``: normal offsets uniform in [-1, 1] m from the contact boundary, reported in
      bands of the exact signed distance sd: ``"|sd|<0.25"``, ``"|sd|<0.5"``, ``"separated<0.25"``
      (0 < sd < 0.25: false alarms), ``"separated<0.5"``, ``"penetration<0.25"`` (-0.25 < sd <= 0:
      missed collisions) and ``"penetration>=0.25"`` from the uniform set (deep overlaps);
    - ``"far"``: uniform in a disc of 100 m, and ``"far>1m"`` the part more than 1 m apart.

    Each entry: ``{"n", "n_overlap", "accuracy", "fnr", "fpr"}`` (NaN where undefined).
    """
    rng = np.random.default_rng(seed)
    ranges = model.ranges if ranges is None else ranges
    uni = sample_uniform(ranges, n, rng, 4.0)
    sizes = sample_sizes(ranges, n, rng)
    bnd = _with_pose(np.zeros((n, 2)), rng.uniform(-math.pi, math.pi, n), sizes)
    pts, normals = rectangles.boundary_points(bnd, rng)
    bnd[:, :2] = pts + normals * rng.uniform(-1, 1, (n, 1))
    far = sample_far(ranges, n, rng, 100.0)
    out = {}
    for name, x in (("uniform", uni), ("boundary", bnd), ("far", far)):
        sd = rectangles.signed_distance(x)
        pred = model.predict(x) > 0
        label = sd <= 0
        out[name] = _rates(pred, label)
        if name == "boundary":
            for band, sel in (
                ("|sd|<0.25", np.abs(sd) < 0.25),
                ("|sd|<0.5", np.abs(sd) < 0.5),
                ("separated<0.25", (sd > 0) & (sd < 0.25)),
                ("separated<0.5", (sd > 0) & (sd < 0.5)),
                ("penetration<0.25", (sd <= 0) & (sd > -0.25)),
            ):
                out[band] = _rates(pred[sel], label[sel])
        if name == "uniform":
            deep = sd <= -0.25
            out["penetration>=0.25"] = _rates(pred[deep], label[deep])
        if name == "far":
            sel = sd > 1.0
            out["far>1m"] = _rates(pred[sel], label[sel])
    return out


def logit_profile(
    model: PairField, tau: float, n: int = 20_000, seed: int = 2, ranges: dict | None = None
) -> dict:
    """How distance-like the logit is (:func:`field.losses.profile`) on ``n`` samples moved from the
    contact boundary along its normal by U(-2, 4) m, sizes uniform over ``ranges`` (the model's)."""
    rng = np.random.default_rng(seed)
    ranges = model.ranges if ranges is None else ranges
    x = _with_pose(np.zeros((n, 2)), rng.uniform(-math.pi, math.pi, n), sample_sizes(ranges, n, rng))
    pts, normals = rectangles.boundary_points(x, rng)
    x[:, :2] = pts + normals * rng.uniform(-2.0, 4.0, (n, 1))
    logits, slopes = xy_slopes(model, x)
    return profile(logits, slopes, rectangles.signed_distance(x), tau)


# ---------------------------------------------------------------------------------------------
# shipped weights


DATA_WEIGHTS = "pair_field.pt"
DATA_REPORT = "pair_field.json"


def save_pair_field(model: PairField, path: str | Path, report: dict | None = None) -> None:
    """Write the weights (and the report as JSON beside them, same stem, ``.json``)."""
    path = Path(path)
    save_network(model, path, meta={"kind": "pair_field"})
    if report is not None:
        path.with_suffix(".json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")


def load_pair_field(path: str | Path | None = None) -> PairField:
    """The shipped pair field (``field/data/pair_field.pt``), or one saved by :func:`save_pair_field`."""
    if path is None:
        with resources.as_file(resources.files("field") / "data" / DATA_WEIGHTS) as p:
            model, _ = load_network(p, {"PairField": PairField})
    else:
        model, _ = load_network(path, {"PairField": PairField})
    if not isinstance(model, PairField):
        raise ValueError(f"{path} holds a {type(model).__name__}, not a PairField")
    return model.eval()


def pair_field_report() -> dict:
    """The shipped pair field's training report and measured accuracy (``field/data/pair_field.json``)."""
    return json.loads((resources.files("field") / "data" / DATA_REPORT).read_text())
