"""The learned part of dnfomp-nlp: the neural collision field, its training and its CasADi export.

Works on numpy pose arrays ``(K, 4)`` with columns ``x, y, theta, t`` (m, m, rad, s), a labelling
callable and torch; it never imports the scenario code.

The names below load on first use (``field.CollisionField`` imports torch then, CasADi with the
export), so that ``import field`` is cheap. torch runs on one thread unless ``DNFOMP_TORCH_THREADS``
says otherwise (:mod:`field.threads`).
"""

from __future__ import annotations

import importlib
from typing import Any

from field.threads import DEFAULT_TORCH_THREADS, THREADS_ENV, apply_default_threads, set_torch_threads

#: public name -> the submodule that defines it
_LAZY = {
    "ACTIVATIONS": "field.activations",
    "FieldParityError": "field.export",
    "check_field_parity": "field.export",
    "refresh_casadi": "field.export",
    "to_casadi": "field.export",
    "CollisionField": "field.model",
    "load_field": "field.model",
    "save_field": "field.model",
    "FieldTrainer": "field.training",
    "TrainConfig": "field.training",
    "TrainReport": "field.training",
}

__all__ = [
    "ACTIVATIONS",
    "CollisionField",
    "DEFAULT_TORCH_THREADS",
    "FieldParityError",
    "FieldTrainer",
    "THREADS_ENV",
    "TrainConfig",
    "TrainReport",
    "check_field_parity",
    "load_field",
    "refresh_casadi",
    "save_field",
    "set_torch_threads",
    "to_casadi",
]

apply_default_threads()


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'field' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
