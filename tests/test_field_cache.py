"""Field cache: stable keys, load-or-train, atomic files, corrupt / incompatible files retrain."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from field import cache
from field import synthetic as syn
from field.map_field import MapField, MapTrainConfig, load_or_train_map_field
from field.pair import PairField

torch.set_num_threads(1)


@dataclasses.dataclass(frozen=True)
class _Ego:
    length: float = 4.9
    width: float = 1.9


def test_cache_key_is_stable_and_sensitive():
    poly = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    k = cache.cache_key(poly, _Ego(), {"b": 1, "a": [1, 2.5]}, None, "x")
    assert k == cache.cache_key(poly.copy(), _Ego(), {"a": (1, 2.5), "b": 1}, None, "x")  # order, tuple/list
    assert len(k) == 32 and all(c in "0123456789abcdef" for c in k)
    assert k == cache.cache_key(
        poly.astype(np.float32).astype(np.float64), _Ego(), {"b": 1, "a": [1, 2.5]}, None, "x"
    )
    assert cache.cache_key(-0.0) == cache.cache_key(0.0)
    different = [
        cache.cache_key(poly + 1e-12, _Ego(), {"b": 1, "a": [1, 2.5]}, None, "x"),
        cache.cache_key(poly, _Ego(width=2.0), {"b": 1, "a": [1, 2.5]}, None, "x"),
        cache.cache_key(poly, _Ego(), {"b": 2, "a": [1, 2.5]}, None, "x"),
        cache.cache_key(poly.T, _Ego(), {"b": 1, "a": [1, 2.5]}, None, "x"),
        cache.cache_key(poly, _Ego(), {"b": 1, "a": [1, 2.5]}, None, "y"),
        cache.cache_key("1"),
        cache.cache_key(1),
        cache.cache_key(1.0),
        cache.cache_key(True),
    ]
    assert len(set(different + [k])) == len(different) + 1
    # pinned: the serialisation must not drift between versions (that would silently retrain)
    assert cache.cache_key(1, "a", [2.5]) == cache.cache_key(1, "a", (2.5,))
    with pytest.raises(TypeError, match="cannot hash"):
        cache.cache_key(object())


def test_default_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DNFOMP_CACHE_DIR", str(tmp_path / "c"))
    assert cache.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("DNFOMP_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache.default_cache_dir() == tmp_path / "x" / "dnfomp_nlp"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache.default_cache_dir().parts[-2:] == (".cache", "dnfomp_nlp")


def _trainer(counter, seed=0):
    def train():
        counter.append(1)
        model = PairField(hidden=(8,), seed=seed)
        return model, {"accuracy": 0.5, "train_seconds": 0.01, "fnr": math.nan}

    return train


def test_load_or_train_trains_once_then_loads(tmp_path):
    calls = []
    first = cache.load_or_train("k1", _trainer(calls), cache_dir=tmp_path, classes={"PairField": PairField})
    assert not first.loaded and first.retrained_because == "missing" and len(calls) == 1
    assert first.path.exists() and first.path.with_suffix(".json").exists()
    meta = json.loads(first.path.with_suffix(".json").read_text())
    assert meta["accuracy"] == 0.5 and meta["cache_key"] == "k1" and "model" in meta
    second = cache.load_or_train("k1", _trainer(calls), cache_dir=tmp_path, classes={"PairField": PairField})
    assert second.loaded and second.retrained_because is None and len(calls) == 1
    assert isinstance(second.model, PairField) and second.meta["train_seconds"] == 0.01
    x = torch.randn(5, 7).abs() + 1
    assert torch.equal(first.model(x), second.model(x))
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temporary files
    off = cache.load_or_train("k1", _trainer(calls), use_cache=False, cache_dir=tmp_path)
    assert not off.loaded and off.retrained_because == "disabled" and off.path is None and len(calls) == 2


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_format", "other_class"])
def test_unusable_files_are_retrained_with_a_warning(tmp_path, damage):
    calls = []
    res = cache.load_or_train(
        "k2", _trainer(calls), cache_dir=tmp_path, expected_class=PairField, classes={"PairField": PairField}
    )
    path = res.path
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "garbage":
        path.write_bytes(b"not a torch file")
    elif damage == "other_format":
        torch.save({"format": "something/else"}, path)
    else:
        cache.save_cached(path, MapField(field_encoding()), {"x": 1})
    with pytest.warns(cache.FieldCacheWarning, match="retraining"):
        again = cache.load_or_train(
            "k2",
            _trainer(calls),
            cache_dir=tmp_path,
            expected_class=PairField,
            classes={"PairField": PairField, "MapField": MapField},
        )
    assert not again.loaded and len(calls) == 2
    assert again.retrained_because.startswith(
        "corrupt" if damage in ("truncate", "garbage") else "incompatible"
    )
    assert cache.load_or_train(
        "k2", _trainer(calls), cache_dir=tmp_path, expected_class=PairField, classes={"PairField": PairField}
    ).loaded  # the retrained file replaced it


def field_encoding():
    from field.encodings import GridMapEncoding

    return GridMapEncoding(bounds=(0, 0, 10, 10), spacing=5.0, channels=2)


def test_bad_keys_raise(tmp_path):
    for key in ("", "a/b", "../x", "x" * 201):
        with pytest.raises(ValueError, match="cache key"):
            cache.load_or_train(key, _trainer([]), cache_dir=tmp_path)


def _label(poses):
    return syn.label(np.column_stack([poses, np.zeros(len(poses))]), dynamic=False)


def test_map_field_cache_round_trip_and_config_in_the_key(tmp_path):
    cfg = MapTrainConfig(
        steps=30,
        batch=512,
        n_boundary_set=5000,
        n_uniform_set=5000,
        pool_size=5000,
        n_heldout=500,
        n_heldout_boundary=200,
        hidden=(8,),
        spacing=5.0,
    )
    a = load_or_train_map_field(_label, syn.BOUNDS, "synthetic", cfg, cache_dir=tmp_path)
    b = load_or_train_map_field(_label, syn.BOUNDS, "synthetic", cfg, cache_dir=tmp_path)
    assert not a.loaded and b.loaded and isinstance(b.model, MapField)
    assert b.meta["accuracy"]["overall"]["n"] == 500 and b.meta["train_seconds"] > 0
    c = load_or_train_map_field(
        _label, syn.BOUNDS, "synthetic", dataclasses.replace(cfg, steps=31), cache_dir=tmp_path
    )
    assert not c.loaded and c.path != a.path


def test_public_names_resolve_lazily():
    import field

    assert field.load_or_train is cache.load_or_train and field.cache_key is cache.cache_key
    assert field.PairField is PairField and field.MapField is MapField
    for name in field.__all__:
        assert getattr(field, name) is not None
