"""One config tree per method, set by dotted paths with typed values.

A method's configuration is a tree of frozen dataclasses (e.g. ``IpoptPlanConfig`` holds ``field``,
``train``, ``nlp``, ``loop``, ``weights`` and ``solver``); every knob is declared once, in the
dataclass that uses it, with its one default. ``override(config, {"solver.max_iter": 50})`` returns a
new tree; a key may also be a leaf's bare name when that name is unique in the tree
(``{"max_iter": 50}``), and a value for a subtree may be an instance of its class or a dict.

Values are checked against the field's annotation before the dataclass's own range checks run:
an ``int`` field takes an int (not a bool, not 1.5, not "3"), a ``float`` field an int or float
(not a bool, not a string; NaN only where the class allows it), ``X | None`` also None, tuples a
list or tuple of such items. With ``parse_strings=True`` string values (from a command line) are
first read by the field's type (JSON for tuples). Every error is a ValueError or TypeError whose
message names the path.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any

from dnfomp_nlp.lru import Lru

__all__ = ["FieldConfig", "config_to_dict", "leaf_paths", "override", "resolves"]


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cfg: Any) -> dict[str, Any]:
    return {f.name: _hints(type(cfg))[f.name] for f in dataclasses.fields(cfg) if f.init}


def leaf_paths(cfg: Any, prefix: str = "") -> list[str]:
    """Every settable dotted path of ``cfg`` (leaves only; subtrees are dataclass-valued fields)."""
    out = []
    for name in _fields(cfg):
        value = getattr(cfg, name)
        path = f"{prefix}{name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out += leaf_paths(value, f"{path}.")
        else:
            out.append(path)
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The whole tree as JSON-ready nested dicts (tuples become lists); a new dict every call."""
    try:
        text = _CONFIG_JSON.get(cfg)
    except TypeError:  # an unhashable tree (a list somewhere): no memo
        return json.loads(_config_json(cfg))
    if text is None:
        text = _CONFIG_JSON.put(cfg, _config_json(cfg))
    return json.loads(text)


def _config_json(cfg: Any) -> str:
    return json.dumps(dataclasses.asdict(cfg), default=_jsonable)


#: config tree -> its JSON text: every plan and replan records its config, and walking the tree with
#: dataclasses.asdict was 1.2 ms of each replan; the trees are frozen, so equal trees give equal text
_CONFIG_JSON = Lru(32)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    raise TypeError(f"{type(v).__name__} is not JSON-serialisable")


def _flatten(options: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in options.items():
        if not isinstance(key, str) or not key:
            raise TypeError(f"option names must be non-empty strings, got {key!r}")
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{path}."))
        else:
            flat[path] = value
    return flat


def _resolve(cfg: Any, path: str, owner: str) -> str:
    """The full dotted path for ``path`` (itself, or the unique leaf or subtree of that bare name)."""
    leaves = leaf_paths(cfg)
    subtrees = {p.rsplit(".", 1)[0] for p in leaves if "." in p}
    subtrees |= {".".join(p.split(".")[:i]) for p in subtrees for i in range(1, p.count(".") + 1)}
    if path in leaves or path in subtrees:
        return path
    if "." not in path:
        matches = [p for p in leaves + sorted(subtrees) if p.rsplit(".", 1)[-1] == path]
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise ValueError(f"option {path!r} of {owner} is ambiguous: use one of {matches}")
    last = path.rsplit(".", 1)[-1]
    near = difflib.get_close_matches(path, leaves, n=3, cutoff=0.75) or [
        p
        for p in leaves
        if p.rsplit(".", 1)[-1] in difflib.get_close_matches(last, [q.rsplit(".", 1)[-1] for q in leaves])
    ]
    hint = f"; did you mean {near}?" if near else f"; known options: {leaves}"
    raise ValueError(f"unknown option {path!r} for {owner}{hint}")


def resolves(cfg: Any, path: str) -> bool:
    """Does ``path`` (dotted, or a unique bare name) name a setting of the tree ``cfg``?"""
    try:
        _resolve(cfg, path, "")
    except ValueError:
        return False
    return True


def _is_optional(tp: Any) -> tuple[bool, Any]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        inner = rest[0]
        for alt in rest[1:]:
            inner = inner | alt
        return True, inner
    return False, tp


def _parse_string(path: str, tp: Any, raw: str) -> Any:
    optional, inner = _is_optional(tp)
    if optional and raw.strip().lower() in ("none", "null"):
        return None
    if inner is str:
        return raw
    if inner is bool:
        low = raw.strip().lower()
        if low in ("true", "1", "yes"):
            return True
        if low in ("false", "0", "no"):
            return False
        raise ValueError(f"option {path} must be true or false, got {raw!r}")
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        raise TypeError(f"option {path} must be {_describe(inner)}, got {raw!r}") from None


def _describe(tp: Any) -> str:
    optional, inner = _is_optional(tp)
    base = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(inner)
    if base is None:
        origin = typing.get_origin(inner)
        if origin is tuple:
            base = "a list " + str(list(typing.get_args(inner))).replace("<class '", "").replace("'>", "")
        elif dataclasses.is_dataclass(inner):
            base = f"a {inner.__name__} or a dict of its fields"
        else:
            base = str(inner)
    return base + (" or null" if optional else "")


def _check_value(path: str, tp: Any, value: Any) -> Any:
    """``value`` as the annotated type ``tp`` (coerced only int -> float, list -> tuple)."""
    optional, inner = _is_optional(tp)
    if value is None:
        if optional:
            return None
        raise TypeError(f"option {path} must be {_describe(tp)}, got None")
    if typing.get_origin(inner) in (typing.Union, types.UnionType):
        for alt in typing.get_args(inner):
            try:
                return _check_value(path, alt, value)
            except (TypeError, ValueError):
                continue
        raise TypeError(f"option {path} must be {_describe(tp)}, got {value!r}")
    if inner is bool:
        if not isinstance(value, bool):
            raise TypeError(f"option {path} must be true or false, got {type(value).__name__} {value!r}")
        return value
    if inner is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer() and math.isfinite(value):
                return int(value)
            raise TypeError(f"option {path} must be an integer, got {type(value).__name__} {value!r}")
        return value
    if inner is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"option {path} must be a number, got {type(value).__name__} {value!r}")
        if math.isnan(value):
            raise ValueError(f"option {path} must be a number, got NaN")
        return float(value)
    if inner is str:
        if not isinstance(value, str):
            raise TypeError(f"option {path} must be a string, got {type(value).__name__} {value!r}")
        return value
    if typing.get_origin(inner) is tuple:
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
            raise TypeError(f"option {path} must be {_describe(inner)}, got {type(value).__name__} {value!r}")
        args = typing.get_args(inner)
        items = list(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_value(f"{path}[{i}]", args[0], v) for i, v in enumerate(items))
        if len(items) != len(args):
            raise ValueError(f"option {path} must have {len(args)} entries, got {len(items)}")
        pairs = enumerate(zip(args, items, strict=True))
        return tuple(_check_value(f"{path}[{i}]", a, v) for i, (a, v) in pairs)
    if dataclasses.is_dataclass(inner):
        if not isinstance(value, inner):
            raise TypeError(f"option {path} must be {_describe(inner)}, got {type(value).__name__}")
        return value
    return value


def _set(cfg: Any, parts: list[str], value: Any, path: str) -> Any:
    name, rest = parts[0], parts[1:]
    tp = _fields(cfg)[name]
    if rest:
        child = _set(getattr(cfg, name), rest, value, path)
    else:
        child = _check_value(path, tp, value)
    try:
        return dataclasses.replace(cfg, **{name: child})
    except (ValueError, TypeError) as err:
        msg = str(err)
        raise type(err)(msg if path in msg else f"option {path}: {msg}") from None


def override(cfg: Any, options: Mapping[str, Any], *, parse_strings: bool = False, owner: str = "") -> Any:
    """A copy of the config tree ``cfg`` with ``options`` applied (see the module docstring).

    options: {dotted path or unique leaf name: value}, nested dicts allowed. parse_strings: read
    string values by the field's type first (for command lines). owner: a label for messages
    (default the config class name). Raises ValueError (unknown/ambiguous path, out-of-range value)
    or TypeError (wrong type), naming the path.
    """
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"cfg must be a dataclass instance, got {type(cfg).__name__}")
    if not isinstance(options, Mapping):
        raise TypeError(f"options must be a mapping of option names to values, got {type(options).__name__}")
    owner = owner or type(cfg).__name__
    for raw_path, value in _flatten(options).items():
        path = _resolve(cfg, raw_path, owner)
        parts = path.split(".")
        node = cfg
        for part in parts[:-1]:
            node = getattr(node, part)
        tp = _fields(node)[parts[-1]]
        if parse_strings and isinstance(value, str):
            value = _parse_string(path, tp, value)
        if isinstance(value, Mapping) and dataclasses.is_dataclass(getattr(node, parts[-1])):
            cfg = override(cfg, {f"{path}.{k}": v for k, v in value.items()}, owner=owner)
            continue
        cfg = _set(cfg, parts, value, path)
    return cfg


@dataclass(frozen=True)
class FieldConfig:
    """The per-plan collision field network ``field.CollisionField`` (the paper's F(x, y, theta, t)).

    activation: "relu" (the paper), "tanh", "softplus" or "silu". hidden: layer widths (paper: three
    of 128). fourier_features: Fourier frequencies on (x, y), 0 = the paper's plain MLP;
    fourier_time: the Fourier layer also takes the time (plane waves in x, y, t; only for a field
    that sees time). Defaults are the paper's; a method's config may preset others (the NLP planners
    do, see ``planners_nlp.NLP_FIELD``). Whether the field sees time is the method's (NFOMP's does not).
    """

    activation: str = "relu"
    hidden: tuple[int, ...] = (128, 128, 128)
    fourier_features: int = 0
    fourier_time: bool = False

    def __post_init__(self) -> None:
        from field.activations import ACTIVATIONS  # torch comes with it: only when a config is made

        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not self.hidden or any(int(h) != h or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive layer widths, got {self.hidden}")
        if self.fourier_features < 0:
            raise ValueError(f"fourier_features must be >= 0, got {self.fourier_features}")

    def build(self, scenario: Any, seed: int, dynamic: bool = True) -> Any:
        """A fresh ``field.CollisionField`` for ``scenario``, normalised by its bounds and time horizon.

        dynamic: the field sees time (DNFOMP); False is NFOMP's static field.
        """
        from field.model import CollisionField

        if self.fourier_time and not dynamic:
            raise ValueError("field.fourier_time needs a field that sees time (a dynamic method)")
        return CollisionField(
            activation=self.activation,
            hidden=tuple(self.hidden),
            bounds=tuple(scenario.bounds),
            t_range=(0.0, float(scenario.horizon_hint())),
            dynamic=dynamic,
            fourier_features=self.fourier_features,
            fourier_time=self.fourier_time,
            seed=seed,
        )
