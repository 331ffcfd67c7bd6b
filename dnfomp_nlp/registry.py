"""The planning-method registry: each method registers a name, a config dataclass and a run function.

A method module (``planners_nlp``, ``planners_adam``) decorates its run function with
``register_method``; ``plan()`` and the CLI read ``METHODS``. Adding a method touches one file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

from formulations.status import Status


@dataclass
class MethodOutput:
    """What a method's run function returns; ``plan()`` adds verification and metrics.

    trajectory: a ``dnfomp_nlp.trajectory.Trajectory`` (the best iterate, also when the solve failed).
    timings: seconds by phase, at least ``field_training`` and ``solve`` (and ``build`` for NLPs).
    trace: per-iteration dicts with ``iter``, ``wall_s`` (since the method started), ``objective``,
    ``violation`` and optionally a term breakdown. rounds: outer rounds (field refinement) used.
    """

    trajectory: Any
    status: Status
    iterations: int
    objective: float
    timings: dict[str, float]
    trace: list[dict[str, float]] = dc_field(default_factory=list)
    rounds: int = 1
    field: Any = None
    message: str = ""
    extra: dict[str, Any] = dc_field(default_factory=dict)


RunFn = Callable[[Any, Any, int, Any], MethodOutput]


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: ``run(scenario, initial_trajectory, seed, config) -> MethodOutput``."""

    name: str
    config_cls: type
    run: RunFn
    description: str


METHODS: dict[str, MethodSpec] = {}


def register_method(name: str, config_cls: type, description: str) -> Callable[[RunFn], RunFn]:
    """Decorator that adds a run function to ``METHODS`` under ``name``."""

    def deco(fn: RunFn) -> RunFn:
        if name in METHODS:
            raise ValueError(f"method {name!r} registered twice")
        METHODS[name] = MethodSpec(name=name, config_cls=config_cls, run=fn, description=description)
        return fn

    return deco
