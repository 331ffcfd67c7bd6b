"""The learned part of dnfomp-nlp: the neural collision field, its training and its CasADi export.

Works on numpy pose arrays ``(K, 4)`` with columns ``x, y, theta, t`` (m, m, rad, s), a labelling
callable and torch; it never imports the scenario code. Besides the per-plan field, the reusable
fields of issue 14 (see field/README.md): the pair field (``load_pair_field``, shipped weights), the
map field (``train_map_field``, ``load_or_train_map_field``) and their on-disk cache (``cache_key``,
``load_or_train``).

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
    "keep_alive": "field.export",
    "to_casadi": "field.export",
    "CollisionField": "field.model",
    "load_field": "field.model",
    "save_field": "field.model",
    "FieldTrainer": "field.training",
    "TrainConfig": "field.training",
    "TrainReport": "field.training",
    "FieldNetwork": "field.network",
    "load_network": "field.network",
    "save_network": "field.network",
    "PairField": "field.pair",
    "PairTrainConfig": "field.pair",
    "evaluate_pair_field": "field.pair",
    "load_pair_field": "field.pair",
    "pair_field_report": "field.pair",
    "pair_inputs": "field.pair",
    "pair_inputs_casadi": "field.pair",
    "train_pair_field": "field.pair",
    "MapField": "field.map_field",
    "MapTrainConfig": "field.map_field",
    "evaluate_map_field": "field.map_field",
    "load_or_train_map_field": "field.map_field",
    "train_map_field": "field.map_field",
    "CacheResult": "field.cache",
    "FieldCacheWarning": "field.cache",
    "cache_key": "field.cache",
    "default_cache_dir": "field.cache",
    "load_or_train": "field.cache",
}

__all__ = [
    "ACTIVATIONS",
    "CacheResult",
    "CollisionField",
    "DEFAULT_TORCH_THREADS",
    "FieldCacheWarning",
    "FieldNetwork",
    "FieldParityError",
    "FieldTrainer",
    "MapField",
    "MapTrainConfig",
    "PairField",
    "PairTrainConfig",
    "THREADS_ENV",
    "TrainConfig",
    "TrainReport",
    "cache_key",
    "check_field_parity",
    "default_cache_dir",
    "evaluate_map_field",
    "evaluate_pair_field",
    "load_field",
    "load_network",
    "keep_alive",
    "load_or_train",
    "load_or_train_map_field",
    "load_pair_field",
    "pair_field_report",
    "pair_inputs",
    "pair_inputs_casadi",
    "refresh_casadi",
    "save_field",
    "save_network",
    "set_torch_threads",
    "to_casadi",
    "train_map_field",
    "train_pair_field",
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
