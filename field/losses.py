"""Losses of the reusable fields: a classifier's BCE, or a distance-like regression.

A BCE-trained field is a classifier: its logits grow steep across the boundary (80-250 per m for the
pair field) and flat and large away from it (+30 inside, -20..-70 outside), so a penalty
``softplus_beta(F)`` of it has no gradient where a trajectory overlaps an obstacle and a huge
Hessian at the boundary. The distance loss regresses the logit onto a clipped, scaled signed distance
``F* = clip(-sd / tau, -clip_free, clip_inside)`` (sd in m, positive when free): slope 1 / tau per m
across the boundary, growing with penetration, flat at ``-clip_free`` far away; a small BCE share keeps
the zero level set (the collision boundary) where the exact labels put it.
"""

from __future__ import annotations

import numpy as np
import torch

FIELD_LOSSES = ("bce", "distance")


def distance_target(sd, tau: float, clip_free: float, clip_inside: float) -> np.ndarray:
    """``clip(-sd / tau, -clip_free, clip_inside)`` (logit units) of signed distances ``sd`` (m, > 0 free)."""
    return np.clip(-np.asarray(sd, dtype=np.float64) / tau, -clip_free, clip_inside)


def signed_by_label(sd, label) -> np.ndarray:
    """``sd`` (m) with the sign the exact labels say (True = collision: <= 0; free: >= 0).

    A sampled distance can disagree with the exact label within its sampling error of the boundary;
    there the target is 0, on the boundary, rather than on the wrong side of it.
    """
    sd, label = np.asarray(sd, dtype=np.float64), np.asarray(label, dtype=bool)
    return np.where(label, np.minimum(sd, 0.0), np.maximum(sd, 0.0))


CLS_LOSSES = ("bce", "hinge")


def field_loss(
    logits: torch.Tensor,
    label: torch.Tensor,
    target: torch.Tensor | None,
    pos_weight: torch.Tensor,
    cls_weight: float,
    cls_loss: str = "bce",
    cls_margin: float = 0.25,
) -> torch.Tensor:
    """BCE of ``logits`` against ``label`` (0 / 1, or soft) when ``target`` is None; else the Huber loss
    (threshold 1 logit unit) of ``logits - target`` plus ``cls_weight`` times a classification share:
    ``"bce"``, that BCE (it keeps pushing correct logits away from 0, so the logit steepens at the
    boundary as training goes on), or ``"hinge"``, the squared hinge ``relu(cls_margin - s F)^2``
    (s = +1 colliding, -1 free, weighted like the BCE), which acts only on logits on the wrong side or
    within ``cls_margin`` of 0."""
    if target is None:
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, label, pos_weight=pos_weight)
    reg = torch.nn.functional.smooth_l1_loss(logits, target, beta=1.0)
    if cls_weight <= 0:
        return reg
    if cls_loss == "hinge":
        y = (label > 0.5).to(logits.dtype)
        sign, w = 2 * y - 1, 1 + (pos_weight - 1) * y
        cls = (w * torch.relu(cls_margin - sign * logits) ** 2).mean()
    else:
        cls = torch.nn.functional.binary_cross_entropy_with_logits(logits, label, pos_weight=pos_weight)
    return reg + cls_weight * cls


PROFILE_BINS = (-2.0, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.0, 4.0)  # m, signed distance


def profile(logits, slopes, sd, tau: float, bins=PROFILE_BINS) -> dict:
    """How distance-like a field is, from samples: per band of the signed distance ``sd`` (m), the
    median logit and the median / 95th percentile of the logit's gradient norm ``slopes`` (1 / m);
    ``distance_error_m``: median / 95th percentile of ``|-tau F - sd|`` where ``|sd| < 1 m``."""
    logits, slopes, sd = (np.asarray(a, dtype=np.float64) for a in (logits, slopes, sd))
    bands = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        sel = (sd >= lo) & (sd < hi)
        if np.any(sel):
            bands.append(
                {
                    "sd_m": [lo, hi],
                    "n": int(sel.sum()),
                    "logit_median": float(np.median(logits[sel])),
                    "slope_median": float(np.median(slopes[sel])),
                    "slope_p95": float(np.percentile(slopes[sel], 95)),
                }
            )
    near = np.abs(sd) < 1.0
    err = np.abs(-tau * logits[near] - sd[near]) if np.any(near) else np.array([np.nan])
    return {
        "tau_m": float(tau),
        "bands": bands,
        "distance_error_m": {"median": float(np.median(err)), "p95": float(np.percentile(err, 95))},
    }


def xy_slopes(model, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(logits (K,), |d logit / d(x0, x1)| (K,))`` of a field network at inputs ``x`` (K, n_in),
    in float64 on a copy of the model (the first two inputs are the metric ones, m)."""
    import copy

    xt = torch.as_tensor(np.asarray(x, dtype=np.float64)).requires_grad_(True)
    f = copy.deepcopy(model).double()(xt)
    (g,) = torch.autograd.grad(f.sum(), xt)
    g = g.detach().numpy()
    return f.detach().numpy(), np.hypot(g[:, 0], g[:, 1])
