"""Activation registry shared by the torch model and both CasADi exports.

Each activation carries three implementations that must agree: the torch one used in training,
a float64 torch one returning the value and its first two derivatives (the fast export's batched
derivative passes need them), and a CasADi one (the plain export mirrors the network with it).
ReLU's second derivative is zero almost everywhere (and undefined at 0, where we take 0), so a
ReLU field contributes curvature only through its input encoding; IPOPT still runs with it but the
field part of the Lagrangian Hessian is then nearly empty.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import torch

# beta of the smooth softplus. Pre-activations of a trained normalised network are O(1); beta = 2
# keeps the kink soft enough that the Hessian is informative without flattening the network.
SOFTPLUS_BETA = 2.0


@dataclass(frozen=True)
class Activation:
    """One activation: torch value (training), (value, d1, d2) in torch (fast export), CasADi value."""

    name: str
    torch_fn: Callable[[torch.Tensor], torch.Tensor]
    derivs: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
    casadi_fn: Callable[[ca.MX], ca.MX]
    zero_curvature: bool  # True when d2 == 0 everywhere: the fast Hessian skips the second-order pass


def _relu_derivs(a):
    d1 = (a > 0).to(a.dtype)
    return torch.relu(a), d1, torch.zeros_like(a)


def _softplus_derivs(a):
    s = torch.sigmoid(SOFTPLUS_BETA * a)
    return torch.nn.functional.softplus(a, beta=SOFTPLUS_BETA, threshold=1e9), s, SOFTPLUS_BETA * s * (1 - s)


def _softplus_casadi(a):
    # overflow-free form: max(a, 0) + log1p(exp(-beta |a|)) / beta
    return ca.fmax(a, 0) + ca.log1p(ca.exp(-SOFTPLUS_BETA * ca.fabs(a))) / SOFTPLUS_BETA


def _tanh_derivs(a):
    y = torch.tanh(a)
    d1 = 1 - y * y
    return y, d1, -2 * y * d1


def _silu_derivs(a):
    s = torch.sigmoid(a)
    d1 = s + a * s * (1 - s)
    d2 = s * (1 - s) * (2 + a * (1 - 2 * s))
    return a * s, d1, d2


def _silu_casadi(a):
    return a / (1 + ca.exp(-a))


ACTIVATIONS: dict[str, Activation] = {
    "relu": Activation("relu", torch.relu, _relu_derivs, lambda a: ca.fmax(a, 0), zero_curvature=True),
    "softplus": Activation(
        "softplus",
        lambda a: torch.nn.functional.softplus(a, beta=SOFTPLUS_BETA),
        _softplus_derivs,
        _softplus_casadi,
        zero_curvature=False,
    ),
    "tanh": Activation("tanh", torch.tanh, _tanh_derivs, ca.tanh, zero_curvature=False),
    "silu": Activation("silu", torch.nn.functional.silu, _silu_derivs, _silu_casadi, zero_curvature=False),
}


def get_activation(name: str) -> Activation:
    """Look up an activation by name; ValueError lists the valid names."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None
