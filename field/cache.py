"""On-disk cache of trained fields: load-or-train by a key the caller builds.

Files live under the user cache directory (``$DNFOMP_CACHE_DIR``, else
``$XDG_CACHE_HOME/dnfomp_nlp``, else ``~/.cache/dnfomp_nlp``), in ``fields/<key>.pt`` (weights,
config and metadata, loadable with ``weights_only=True``) with ``fields/<key>.json`` beside it (the
metadata alone, for people: config, accuracy, training seconds). Writes are atomic (a temporary
file in the same directory, then ``os.replace``), so a crash or a concurrent writer never leaves
a half-written file under the final name. A file that cannot be read, or that holds another kind
of field, is retrained over (with a :class:`FieldCacheWarning` and ``retrained_because`` saying why).

Keys: :func:`cache_key` hashes numpy arrays, dataclasses and JSON-like values stably (the same
value gives the same key in every process and on every machine with the same byte order).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import struct
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from field.network import FieldNetwork, network_blob, network_from_blob

CACHE_ENV = "DNFOMP_CACHE_DIR"
CACHE_FORMAT = "field.cache/1"
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,200}$")


class FieldCacheWarning(UserWarning):
    """A cached field could not be used and is being retrained."""


def default_cache_dir() -> Path:
    """``$DNFOMP_CACHE_DIR``, else ``$XDG_CACHE_HOME/dnfomp_nlp``, else ``~/.cache/dnfomp_nlp``."""
    env = os.environ.get(CACHE_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "dnfomp_nlp"


# ---------------------------------------------------------------------------------------------
# keys


def _feed(h, obj) -> None:
    """Feed a canonical, type-tagged serialisation of ``obj`` into the hash ``h``."""
    if obj is None:
        h.update(b"N")
    elif isinstance(obj, bool | np.bool_):
        h.update(b"B1" if obj else b"B0")
    elif isinstance(obj, int | np.integer):
        h.update(b"I" + str(int(obj)).encode() + b";")
    elif isinstance(obj, float | np.floating):
        v = float(obj)
        # -0.0 and 0.0 are the same geometry; NaN has one spelling
        v = 0.0 if v == 0 else v
        h.update(b"F" + (b"nan" if math.isnan(v) else struct.pack("<d", v)))
    elif isinstance(obj, str):
        b = obj.encode()
        h.update(b"S" + str(len(b)).encode() + b":" + b)
    elif isinstance(obj, bytes):
        h.update(b"Y" + str(len(obj)).encode() + b":" + obj)
    elif isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        if a.dtype.kind in "fc":
            a = a.astype(np.float64 if a.dtype.kind == "f" else np.complex128) + 0.0  # -0.0 -> 0.0
        elif a.dtype.kind in "iu":
            a = a.astype(np.int64)
        elif a.dtype.kind == "b":
            a = a.astype(np.bool_)
        else:
            raise TypeError(f"cache_key cannot hash numpy arrays of dtype {a.dtype}")
        h.update(b"A" + a.dtype.str.encode() + str(a.shape).encode())
        h.update(a.astype(a.dtype.newbyteorder("<")).tobytes())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(b"D" + type(obj).__qualname__.encode() + b"{")
        for f in dataclasses.fields(obj):
            _feed(h, f.name)
            _feed(h, getattr(obj, f.name))
        h.update(b"}")
    elif isinstance(obj, dict):
        h.update(b"M{")
        for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, k)
            _feed(h, obj[k])
        h.update(b"}")
    elif isinstance(obj, list | tuple):
        h.update(b"L[")
        for v in obj:
            _feed(h, v)
        h.update(b"]")
    elif isinstance(obj, Path):
        _feed(h, str(obj))
    else:
        raise TypeError(
            f"cache_key cannot hash {type(obj).__name__}; pass numpy arrays, dataclasses, dicts, lists, "
            "tuples, str, bytes, numbers or None"
        )


def cache_key(*parts) -> str:
    """A stable 32-hex-digit key of ``parts`` (numpy arrays, dataclasses, dicts, lists, scalars...).

    Tuples and lists hash alike (JSON round trips turn one into the other); floats hash by their
    float64 bits (``-0.0`` as ``0.0``); arrays by dtype kind, shape and values (float arrays as
    float64, so float32 and float64 copies of the same numbers agree only when they are equal in
    float64). Raises TypeError for anything else.
    """
    h = hashlib.sha256(CACHE_FORMAT.encode())
    _feed(h, list(parts))
    return h.hexdigest()[:32]


# ---------------------------------------------------------------------------------------------
# load or train


@dataclass(frozen=True)
class CacheResult:
    """What :func:`load_or_train` did.

    Attributes:
        model: the field (loaded or freshly trained), in eval mode.
        meta: its metadata (the training report: config, accuracy, seconds...) plus ``cache_key``.
        path: the weights file (None when the cache was not used).
        loaded: True when the model came from the cache.
        retrained_because: None when loaded; else "disabled" (use_cache=False), "missing", or
            "corrupt: ..." / "incompatible: ..." (the file was unusable; a warning said so).
        seconds: wall time of the load or of the training.
    """

    model: FieldNetwork
    meta: dict
    path: Path | None
    loaded: bool
    retrained_because: str | None
    seconds: float


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise ValueError(f"cache key must be 1-200 characters of [A-Za-z0-9_.-] (see cache_key), got {key!r}")
    return key


def _try_load(path: Path, classes, expected: type | None) -> tuple[FieldNetwork | None, dict, str | None]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a cache miss
        return None, {}, f"corrupt: {type(e).__name__}: {e}"
    if not isinstance(blob, dict) or blob.get("cache_format") != CACHE_FORMAT:
        return None, {}, f"incompatible: not a {CACHE_FORMAT} file"
    try:
        model = network_from_blob(blob, classes)
    except Exception as e:  # noqa: BLE001 - unknown encoding, wrong shapes...: retrain
        return None, {}, f"incompatible: {type(e).__name__}: {e}"
    if expected is not None and not isinstance(model, expected):
        return None, {}, f"incompatible: holds a {type(model).__name__}, expected {expected.__name__}"
    return model, dict(blob.get("meta", {})), None


def save_cached(path: Path, model: FieldNetwork, meta: dict) -> None:
    """Write ``model`` and ``meta`` atomically to ``path`` (.pt) and its ``.json`` beside it."""
    blob = network_blob(model, meta)
    blob["cache_format"] = CACHE_FORMAT
    _atomic_write(path, lambda tmp: torch.save(blob, tmp))
    text = json.dumps(
        {"cache_format": CACHE_FORMAT, "model": model.config, **meta},
        indent=2,
        sort_keys=True,
        default=_json_default,
    )
    _atomic_write(path.with_suffix(".json"), lambda tmp: tmp.write_text(text + "\n"))


def load_or_train(
    key: str,
    train: Callable[[], tuple[FieldNetwork, dict]],
    *,
    use_cache: bool = True,
    cache_dir: str | Path | None = None,
    classes: dict[str, type[FieldNetwork]] | None = None,
    expected_class: type[FieldNetwork] | None = None,
) -> CacheResult:
    """The field cached under ``key``, or ``train()``'s ``(model, meta)`` (then cached).

    Args:
        key: from :func:`cache_key` (or any 1-200 characters of ``[A-Za-z0-9_.-]``); the caller
            makes it cover everything the field depends on.
        train: trains the field when there is no usable cached one; ``meta`` must be JSON-able.
        use_cache: False trains and neither reads nor writes the cache.
        cache_dir: instead of :func:`default_cache_dir`.
        classes: FieldNetwork subclasses by name (see :func:`field.network.network_from_blob`).
        expected_class: a cached file holding another class counts as incompatible.
    """
    _check_key(key)
    start = time.perf_counter()
    path = None
    reason = "disabled"
    if use_cache:
        path = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        path = path / "fields" / f"{key}.pt"
        reason = "missing"
        if path.exists():
            model, meta, reason = _try_load(path, classes, expected_class)
            if model is not None:
                return CacheResult(model.eval(), meta, path, True, None, time.perf_counter() - start)
            warnings.warn(
                f"cached field {path} is unusable ({reason}); retraining", FieldCacheWarning, stacklevel=2
            )
    model, meta = train()
    if not isinstance(model, FieldNetwork):
        raise TypeError(f"train() must return (FieldNetwork, dict), got {type(model).__name__}")
    meta = {**dict(meta), "cache_key": key}
    if path is not None:
        save_cached(path, model, meta)
    return CacheResult(model.eval(), meta, path, False, reason, time.perf_counter() - start)
