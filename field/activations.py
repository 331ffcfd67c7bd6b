"""Activation registry shared by the torch model and both CasADi exports.

Each activation carries three implementations that must agree: the torch one used in training,
a float64 one returning the value and its first two derivatives in numpy (the fast export's
batched derivative passes need them), and a CasADi one (the plain export mirrors the network with it).
ReLU's second derivative is zero almost everywhere (and undefined at 0, where we take 0), so a
ReLU field contributes curvature only through its input encoding; IPOPT still runs with it but the
field part of the Lagrangian Hessian is then nearly empty.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

# beta of the smooth softplus. Pre-activations of a trained normalised network are O(1); beta = 2
# keeps the kink soft enough that the Hessian is informative without flattening the network.
SOFTPLUS_BETA = 2.0


@dataclass(frozen=True)
class Activation:
    """One activation: torch value (training), (value, d1, d2) in numpy (fast export), CasADi value."""

    name: str
    torch_fn: Callable[[torch.Tensor], torch.Tensor]
    # derivs(a, order) -> (value, d1, d2); order 0 returns (value, None, None)
    derivs: Callable[..., tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]
    casadi_fn: Callable[[ca.MX], ca.MX]
    zero_curvature: bool  # True when d2 == 0 everywhere: the fast Hessian skips the second-order pass

    def __reduce__(self):
        # the three implementations are closures; an activation pickles as its name (a trained
        # network inside a pickled plan result or a worker's job comes back with the same functions)
        return _from_name, (self.name,)


def _relu_derivs(a, order=2):
    if order == 0:
        return np.maximum(a, 0), None, None
    d1 = (a > 0).astype(a.dtype)
    return a * d1, d1, np.zeros_like(a)


def _softplus_derivs_beta(beta: float):
    """(value, d1, d2) of ``softplus_beta(a) = log(1 + exp(beta a)) / beta`` in numpy."""

    def derivs(a, order=2):
        # e = exp(-b|a|) in (0, 1]: softplus = max(a, 0) + log(1 + e) / b, never overflows; the
        # logistic is 1/(1+e) for a >= 0 and e/(1+e) = 1 - 1/(1+e) for a < 0 (copysign, no branch);
        # its derivative b s (1 - s) = b e / (1+e)^2 is the same for both signs.
        e = np.abs(a)
        e *= -beta
        np.exp(e, out=e)
        opl = e + 1
        value = np.log(opl)
        value *= 1 / beta
        value += np.maximum(a, 0)
        if order == 0:
            return value, None, None
        inv = 1 / opl
        s = inv - 0.5
        np.copysign(s, a, out=s)
        s += 0.5
        d2 = inv * inv
        d2 *= e
        d2 *= beta
        return value, s, d2

    return derivs


def _softplus_casadi_beta(beta: float):
    def casadi_fn(a):
        # overflow-free form: max(a, 0) + log1p(exp(-beta |a|)) / beta
        return ca.fmax(a, 0) + ca.log1p(ca.exp(-beta * ca.fabs(a))) / beta

    return casadi_fn


def _num(x: float) -> str:
    """``x`` short (``5``, ``0.25``) where that is exact, else in full: names rebuild the activation."""
    return f"{x:g}" if float(f"{x:g}") == x else repr(x)


def softplus_activation(beta: float, name: str | None = None) -> Activation:
    """Softplus ``log(1 + exp(beta a)) / beta`` (beta in 1 / units of the pre-activation ``a``).

    It tends to ReLU as beta grows: its largest gap to ``max(a, 0)`` is ``log(2) / beta`` (at a = 0).
    """
    beta = float(beta)
    if not (np.isfinite(beta) and beta > 0):
        raise ValueError(f"softplus beta must be finite and > 0, got {beta!r}")
    return Activation(
        name if name is not None else f"softplus(beta={_num(beta)})",
        # threshold 80 (in beta * a) instead of torch's 20: above it torch returns a itself, whose
        # derivatives (1, 0) differ from the exact ones by exp(-20) ~ 2e-9, which a trained network
        # with large weights amplified to 3e-4 in its Hessian; exp(-80) is below float64's resolution
        lambda a: torch.nn.functional.softplus(a, beta=beta, threshold=80.0),
        _softplus_derivs_beta(beta),
        _softplus_casadi_beta(beta),
        zero_curvature=False,
    )


#: beta of the softplus that replaces a ReLU when an export asks for ``smooth_relu=True``
SMOOTH_RELU_BETA = 5.0


def smoothed(act: Activation, smooth_relu: float | bool | None) -> Activation:
    """``act`` itself, or for a ReLU and a beta ``smooth_relu`` the softplus of that beta.

    The paper's networks are ReLU; IPOPT wants twice-differentiable functions, so an export may
    evaluate the trained ReLU weights with a softplus in place of each ReLU (issue 14, item 4).
    ``True`` means :data:`SMOOTH_RELU_BETA`; ``None`` or ``False`` keep ``act``.
    """
    if smooth_relu is None or smooth_relu is False:
        return act
    beta = SMOOTH_RELU_BETA if smooth_relu is True else float(smooth_relu)
    if act.name != "relu":
        raise ValueError(f"smooth_relu applies to ReLU networks only; this one uses {act.name!r}")
    return softplus_activation(beta, name=f"relu~softplus(beta={_num(beta)})")


def _tanh_derivs(a, order=2):
    y = np.tanh(a)
    if order == 0:
        return y, None, None
    d1 = y * y
    np.subtract(1, d1, out=d1)
    d2 = y * d1
    d2 *= -2
    return y, d1, d2


def _silu_derivs(a, order=2):
    s = np.tanh(0.5 * a)  # the logistic 0.5 (1 + tanh(a / 2)), without overflow
    s += 1
    s *= 0.5
    if order == 0:
        return a * s, None, None
    ss = s * (1 - s)
    d1 = s + a * ss
    d2 = ss * (2 + a * (1 - 2 * s))
    return a * s, d1, d2


def _silu_casadi(a):
    return a / (1 + ca.exp(-a))


ACTIVATIONS: dict[str, Activation] = {
    "relu": Activation("relu", torch.relu, _relu_derivs, lambda a: ca.fmax(a, 0), zero_curvature=True),
    "softplus": softplus_activation(SOFTPLUS_BETA, name="softplus"),
    "tanh": Activation("tanh", torch.tanh, _tanh_derivs, ca.tanh, zero_curvature=False),
    "silu": Activation("silu", torch.nn.functional.silu, _silu_derivs, _silu_casadi, zero_curvature=False),
}


def get_activation(name: str) -> Activation:
    """Look up an activation by name; ValueError lists the valid names."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None


def _from_name(name: str) -> Activation:
    """The activation called ``name``: a registered one, ``softplus(beta=B)`` or
    ``relu~softplus(beta=B)`` (the names :func:`softplus_activation` and :func:`smoothed` give)."""
    if name in ACTIVATIONS:
        return ACTIVATIONS[name]
    for prefix in ("softplus(beta=", "relu~softplus(beta="):
        if name.startswith(prefix) and name.endswith(")"):
            return softplus_activation(float(name[len(prefix) : -1]), name=name)
    raise ValueError(f"cannot rebuild activation {name!r}")
