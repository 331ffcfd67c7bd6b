"""The learned part of dnfomp-nlp: the neural collision field, its training and its CasADi export.

Works on numpy pose arrays ``(K, 4)`` with columns ``x, y, theta, t`` (m, m, rad, s), a labelling
callable and torch; it never imports the scenario code.
"""

from field.activations import ACTIVATIONS
from field.export import FieldParityError, check_field_parity, refresh_casadi, to_casadi
from field.model import CollisionField, load_field, save_field
from field.threads import DEFAULT_TORCH_THREADS, set_torch_threads
from field.training import FieldTrainer, TrainConfig, TrainReport

__all__ = [
    "ACTIVATIONS",
    "DEFAULT_TORCH_THREADS",
    "CollisionField",
    "FieldParityError",
    "FieldTrainer",
    "TrainConfig",
    "TrainReport",
    "check_field_parity",
    "load_field",
    "refresh_casadi",
    "save_field",
    "set_torch_threads",
    "to_casadi",
]
