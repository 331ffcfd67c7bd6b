"""The neural collision field F(x, y, theta, t) -> collision logit (positive = collision).

Inputs are normalised to [-1, 1] by the map bounds and the time range; theta enters only through
sin/cos of integer harmonics 1..H, so F is exactly 2*pi periodic in theta. Optionally (x, y) also
go through a learnable Fourier-feature layer (a bias-free linear map with N(0, scale^2) weights,
then sin and cos), as NFOMP does. NFOMP's learnable per-harmonic phases are left out: the first
linear layer sees both sin and cos of each harmonic, so a phase is already a linear combination.
The feature vector, in this order, is what both CasADi exports mirror:
``[u, v, (tau if dynamic), cos(h theta) h=1..H, sin(h theta) h=1..H, sin(B q), cos(B q)]``
with ``q = (u, v)``, or ``q = (u, v, tau)`` for a dynamic field with ``fourier_time``.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from field.activations import get_activation

FILE_FORMAT = "field.CollisionField/1"


def _check_range(name: str, lo: float, hi: float) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"{name} must be finite with max > min, got ({lo}, {hi})")


class CollisionField(nn.Module):
    """MLP collision field over poses ``(x, y, theta, t)``.

    Args:
        activation: name in ``field.activations.ACTIVATIONS`` ("relu" is the paper's).
        hidden: widths of the hidden layers (paper: three of 128).
        bounds: ``(xmin, ymin, xmax, ymax)`` of the map, metres; used for normalisation only.
        t_range: ``(t0, T)`` seconds; used for normalisation only (poses outside still evaluate).
        dynamic: when False the t column is ignored (static field of the NFOMP baseline).
        fourier_features: number m of Fourier frequencies on (x, y); 0 disables them. Default 16:
            on the synthetic problem (scripts/bench_field_training.py) they cut the held-out
            false-negative rate from 3-11 % to 1-3 % and let the softplus field reach 0.98.
        fourier_scale: standard deviation of the initial frequencies, in 1 / normalised unit.
        fourier_time: for a dynamic field, the Fourier layer also takes the normalised time, so its
            features are plane waves in (x, y, t): a car moving at constant velocity is a slanted
            band in space-time, which such features express directly (our addition; NFOMP is static).
            On crossing it raised the accuracy around the moving car after 600 steps from 0.70-0.73
            to 0.86-0.89 (see the README). Off by default (the paper's field has no such features);
            the NLP planners switch it on.
        theta_harmonics: number H of sin/cos harmonics of theta (at least 1).
        seed: seed of the weight initialisation.
    """

    def __init__(
        self,
        activation: str = "relu",
        hidden: tuple[int, ...] = (128, 128, 128),
        bounds: tuple[float, float, float, float] = (0.0, 0.0, 100.0, 100.0),
        t_range: tuple[float, float] = (0.0, 30.0),
        dynamic: bool = True,
        fourier_features: int = 16,
        fourier_scale: float = 4.0,
        theta_harmonics: int = 4,
        seed: int = 0,
        fourier_time: bool = False,
    ):
        super().__init__()
        self.act = get_activation(activation)
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {hidden}")
        bounds = tuple(float(b) for b in bounds)
        t_range = tuple(float(t) for t in t_range)
        if len(bounds) != 4 or len(t_range) != 2:
            raise ValueError("bounds must be (xmin, ymin, xmax, ymax) and t_range (t0, T)")
        _check_range("bounds x", bounds[0], bounds[2])
        _check_range("bounds y", bounds[1], bounds[3])
        _check_range("t_range", *t_range)
        if int(theta_harmonics) < 1 or int(fourier_features) < 0:
            raise ValueError("theta_harmonics must be >= 1 and fourier_features >= 0")
        self.config = {
            "activation": activation,
            "hidden": list(hidden),
            "bounds": list(bounds),
            "t_range": list(t_range),
            "dynamic": bool(dynamic),
            "fourier_features": int(fourier_features),
            "fourier_scale": float(fourier_scale),
            "theta_harmonics": int(theta_harmonics),
            "seed": int(seed),
            "fourier_time": bool(fourier_time),
        }
        self.dynamic = bool(dynamic)
        self.n_harmonics = int(theta_harmonics)
        self.n_fourier = int(fourier_features)
        self.fourier_time = bool(fourier_time) and self.dynamic
        # normalisation u = (x - centre) * scale, scale = 2 / width
        self.centre = (
            (bounds[0] + bounds[2]) / 2,
            (bounds[1] + bounds[3]) / 2,
            (t_range[0] + t_range[1]) / 2,
        )
        self.scale = (2 / (bounds[2] - bounds[0]), 2 / (bounds[3] - bounds[1]), 2 / (t_range[1] - t_range[0]))
        self.register_buffer("harmonics", torch.arange(1, self.n_harmonics + 1, dtype=torch.float32))

        gen = torch.Generator().manual_seed(int(seed))
        self.fourier = None
        if self.n_fourier:
            q = 3 if self.fourier_time else 2
            self.fourier = nn.Linear(q, self.n_fourier, bias=False)
            with torch.no_grad():
                self.fourier.weight.copy_(torch.randn(self.n_fourier, q, generator=gen) * fourier_scale)
        widths = (self.n_features, *hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.out = nn.Linear(hidden[-1], 1)
        with torch.no_grad():
            for lin in (*self.layers, self.out):
                bound = 1 / math.sqrt(lin.in_features)
                lin.weight.copy_((torch.rand(lin.weight.shape, generator=gen) * 2 - 1) * bound)
                lin.bias.copy_((torch.rand(lin.bias.shape, generator=gen) * 2 - 1) * bound)

    @property
    def n_features(self) -> int:
        """Length of the encoded input vector fed to the first layer."""
        return 2 + int(self.dynamic) + 2 * self.n_harmonics + 2 * self.n_fourier

    def encode(self, poses: torch.Tensor) -> torch.Tensor:
        """Encode ``(K, 4)`` poses into ``(K, n_features)`` network inputs (see module docstring)."""
        if poses.ndim != 2 or poses.shape[1] != 4:
            raise ValueError(
                f"poses must have shape (K, 4) with columns x, y, theta, t; got {tuple(poses.shape)}"
            )
        dtype = self.out.weight.dtype
        poses = poses.to(dtype)
        u = (poses[:, 0:1] - self.centre[0]) * self.scale[0]
        v = (poses[:, 1:2] - self.centre[1]) * self.scale[1]
        parts = [u, v]
        if self.dynamic:
            tau = (poses[:, 3:4] - self.centre[2]) * self.scale[2]
            parts.append(tau)
        ht = poses[:, 2:3] * self.harmonics.to(dtype)
        parts += [torch.cos(ht), torch.sin(ht)]
        if self.fourier is not None:
            s = self.fourier(torch.cat([u, v, tau] if self.fourier_time else [u, v], dim=1))
            parts += [torch.sin(s), torch.cos(s)]
        return torch.cat(parts, dim=1)

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        """``(K, 4)`` poses ``(x m, y m, theta rad, t s)`` -> ``(K,)`` collision logits."""
        h = self.encode(poses)
        for lin in self.layers:
            h = self.act.torch_fn(lin(h))
        return self.out(h)[:, 0]


def save_field(model: CollisionField, path: str | Path) -> None:
    """Write weights and constructor arguments as a plain dict (loadable with ``weights_only=True``)."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save({"format": FILE_FORMAT, "config": dict(model.config), "state_dict": state}, Path(path))


def load_field(path: str | Path) -> CollisionField:
    """Rebuild a field saved by :func:`save_field`; ValueError if the file is not one."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != FILE_FORMAT:
        raise ValueError(f"{path} is not a field saved by field.save_field (format {FILE_FORMAT})")
    cfg = dict(blob["config"])
    cfg["hidden"] = tuple(cfg["hidden"])
    cfg["bounds"] = tuple(cfg["bounds"])
    cfg["t_range"] = tuple(cfg["t_range"])
    model = CollisionField(**cfg)
    model.load_state_dict(blob["state_dict"])
    return model
