"""A small backend shim so that each cost term is written once.

The same term function runs on numpy arrays (evaluation, metrics), torch tensors (the Adam/Lagrange
baseline, autograd) and CasADi expressions (the IPOPT/SQP NLP, exact derivatives). Only the handful of
operations the terms need are here; vectors are 1-D numpy/torch arrays or CasADi column vectors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import torch


@dataclass(frozen=True)
class Ops:
    """One backend: elementwise maths plus reductions on 1-D vectors."""

    name: str
    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    atan2: Callable[[Any, Any], Any]
    sqrt: Callable[[Any], Any]
    exp: Callable[[Any], Any]
    log1p: Callable[[Any], Any]
    sum: Callable[[Any], Any]
    relu: Callable[[Any], Any]
    fabs: Callable[[Any], Any]
    size: Callable[[Any], int]
    concat: Callable[[list], Any]

    def mean(self, v: Any) -> Any:
        return self.sum(v) / self.size(v)

    def wrap(self, a: Any) -> Any:
        """Angle wrapped to (-pi, pi]; smooth away from +-pi, which is why atan2 and not a modulo."""
        return self.atan2(self.sin(a), self.cos(a))

    def softplus(self, z: Any, beta: float = 1.0) -> Any:
        """(1/beta) log(1 + exp(beta z)) in the overflow-safe form relu(z) + log1p(exp(-beta |z|)) / beta."""
        return self.relu(z) + self.log1p(self.exp(-beta * self.fabs(z))) / beta


def _casadi_size(v: Any) -> int:
    return int(v.numel())


NUMPY = Ops(
    name="numpy",
    sin=np.sin,
    cos=np.cos,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    exp=np.exp,
    log1p=np.log1p,
    sum=np.sum,
    relu=lambda v: np.maximum(v, 0.0),
    fabs=np.abs,
    size=lambda v: int(np.size(v)),
    concat=np.concatenate,
)

TORCH = Ops(
    name="torch",
    sin=torch.sin,
    cos=torch.cos,
    atan2=torch.atan2,
    sqrt=torch.sqrt,
    exp=torch.exp,
    log1p=torch.log1p,
    sum=torch.sum,
    relu=torch.relu,
    fabs=torch.abs,
    size=lambda v: int(v.numel()),
    concat=torch.cat,
)

CASADI = Ops(
    name="casadi",
    sin=ca.sin,
    cos=ca.cos,
    atan2=ca.atan2,
    sqrt=ca.sqrt,
    exp=ca.exp,
    log1p=ca.log1p,
    sum=ca.sum1,
    relu=lambda v: ca.fmax(v, 0),
    fabs=ca.fabs,
    size=_casadi_size,
    concat=lambda vs: ca.vertcat(*vs),
)

BACKENDS: dict[str, Ops] = {o.name: o for o in (NUMPY, TORCH, CASADI)}


def ops_for(v: Any) -> Ops:
    """The backend matching a value: torch tensors, CasADi SX/MX/DM, else numpy."""
    if isinstance(v, torch.Tensor):
        return TORCH
    if isinstance(v, (ca.SX, ca.MX, ca.DM)):
        return CASADI
    return NUMPY
