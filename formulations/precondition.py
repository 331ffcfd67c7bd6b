"""The pseudo-Hessian gradient preconditioner of NFOMP/DNFOMP: ``(alpha H + I)^-1``, computed once.

H is the Hessian of the quadratic smoothness term ``sum_i (p_{i+1} - p_i)^2`` with respect to the
optimised values of one coordinate. With both end points fixed (the spatial block: interior poses
between the fixed start and goal) it is ``tridiag(-2, 4, -2)``. The time block optimises
``t_1 .. t_N`` with ``t_0 = 0`` fixed and the goal time free: the consistent Hessian then has 2, not
4, in its last diagonal entry (the goal time has one neighbour only).

The inverse is a smoothing kernel on the gradient (CHOMP's covariant update): all entries are
positive and, where H has zero row sums (a free end, or far from a fixed end), rows sum to 1. Next to
a fixed end the rows sum to less than 1: ``P 1 = 1 - alpha P H 1``, where ``H 1`` is 2 at a row next
to a fixed end point and 0 elsewhere, i.e. part of the gradient leaks into the fixed end.
"""

from __future__ import annotations

import numpy as np


def smoothness_hessian(n: int, free_end: bool = False) -> np.ndarray:
    """Hessian (n, n) of sum of squared differences over n optimised values between fixed neighbours.

    free_end=True: the last value has no fixed neighbour after it (the free goal time).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    h = 4.0 * np.eye(n) - 2.0 * np.eye(n, k=1) - 2.0 * np.eye(n, k=-1)
    if free_end:
        h[-1, -1] = 2.0
    return h


def preconditioner(n: int, alpha: float, free_end: bool = False) -> np.ndarray:
    """``(alpha H + I)^-1`` (n, n), symmetric positive definite; alpha >= 0 (alpha = 0 gives I)."""
    if not (np.isfinite(alpha) and alpha >= 0):
        raise ValueError(f"alpha must be a non-negative number, got {alpha}")
    a = alpha * smoothness_hessian(n, free_end) + np.eye(n)
    return np.linalg.inv(a)
