"""The config tree: one default per knob, dotted paths, strict types, messages that name the option."""

from __future__ import annotations

import dataclasses

import pytest

from dnfomp_nlp.config import config_to_dict, leaf_paths, override
from dnfomp_nlp.planning import make_config
from dnfomp_nlp.registry import METHODS


@dataclasses.dataclass(frozen=True)
class Inner:
    rate: float = 1.0
    steps: int = 3
    name: str = "a"
    limit: float | None = None
    sizes: tuple[int, ...] = (1, 2)

    def __post_init__(self):
        if self.rate <= 0:
            raise ValueError(f"rate must be positive, got {self.rate}")


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    other: Inner = Inner(rate=2.0)
    flag: bool = False


def test_dotted_paths_unique_names_and_subtrees():
    cfg = override(Outer(), {"inner.rate": 3, "flag": True, "other": {"steps": 7}})
    assert cfg.inner.rate == 3.0 and isinstance(cfg.inner.rate, float) and cfg.flag is True
    assert cfg.other.steps == 7 and cfg.other.rate == 2.0  # the rest of the subtree keeps its defaults
    assert override(Outer(), {"other": Inner(steps=9)}).other.steps == 9
    assert override(Outer(), {"inner.sizes": [4, 5, 6]}).inner.sizes == (4, 5, 6)
    assert override(Outer(), {"inner.limit": None}).inner.limit is None
    assert Outer() == override(Outer(), {})  # a copy, the original untouched
    assert "inner.rate" in leaf_paths(Outer()) and "flag" in leaf_paths(Outer())
    assert config_to_dict(Outer())["other"]["rate"] == 2.0


@pytest.mark.parametrize(
    "options, error, match",
    [
        ({"inner.steps": 1.5}, TypeError, "inner.steps must be an integer, got float"),
        ({"inner.steps": True}, TypeError, "inner.steps must be an integer, got bool"),
        ({"inner.steps": "3"}, TypeError, "inner.steps must be an integer, got str"),
        ({"inner.rate": "fast"}, TypeError, "inner.rate must be a number"),
        ({"inner.rate": float("nan")}, ValueError, "inner.rate must be a number, got NaN"),
        ({"inner.rate": -1.0}, ValueError, "option inner.rate: rate must be positive"),
        ({"flag": 1}, TypeError, "flag must be true or false"),
        ({"inner.sizes": 3}, TypeError, "inner.sizes must be a list"),
        ({"inner": 5}, TypeError, "inner must be a Inner or a dict"),
        ({"rate": 1.0}, ValueError, "ambiguous.*inner.rate.*other.rate"),
        ({"inner.rat": 1.0}, ValueError, "unknown option 'inner.rat'.*did you mean.*inner.rate"),
    ],
)
def test_bad_values_name_the_option(options, error, match):
    with pytest.raises(error, match=match):
        override(Outer(), options)


def test_strings_from_a_command_line_are_read_by_the_field_type():
    cfg = override(
        Outer(),
        {
            "inner.steps": "5",
            "inner.rate": "0.5",
            "flag": "true",
            "inner.sizes": "[3]",
            "inner.limit": "none",
            "inner.name": "b",
        },
        parse_strings=True,
    )
    assert (cfg.inner.steps, cfg.inner.rate, cfg.flag, cfg.inner.sizes, cfg.inner.limit, cfg.inner.name) == (
        5,
        0.5,
        True,
        (3,),
        None,
        "b",
    )
    with pytest.raises(TypeError, match="inner.steps must be an integer, got 'notanumber'"):
        override(Outer(), {"inner.steps": "notanumber"}, parse_strings=True)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_config_is_one_tree_with_no_knob_declared_twice(method):
    cfg = make_config(method)
    paths = leaf_paths(cfg)
    assert len(paths) == len(set(paths))
    # the tree round-trips through its own dict (what experiment.json records)
    again = make_config(method, config_to_dict(cfg))
    assert again == cfg


def test_the_solver_limits_have_one_default():
    from formulations.ipopt import IpoptConfig
    from formulations.nlp import NlpConfig

    assert make_config("ipopt").solver == IpoptConfig() and IpoptConfig().max_iter == 200
    assert make_config("ipopt").nlp == NlpConfig() and NlpConfig().collision == "penalty"
