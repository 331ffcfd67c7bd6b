"""What comes back from every solver, whatever it is (rockit's 'what comes back', kept apart)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formulations.status import Status


@dataclass
class SolveResult:
    """One solve of one formulation.

    poses: (N, 4) best iterate [x m, y m, theta rad, t s]; for a failed solve this is the best iterate
    found and ``status`` says it failed. trace: one dict per iteration with at least ``iter``,
    ``wall_s`` (seconds since the solve started), ``objective`` and ``violation`` (max constraint
    residual). warm: solver-specific data to warm-start the next solve (primal, multipliers).
    """

    poses: np.ndarray
    status: Status
    iterations: int
    objective: float
    seconds: float
    trace: list[dict[str, float]] = field(default_factory=list)
    warm: dict[str, Any] | None = None
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
