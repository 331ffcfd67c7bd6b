"""Method options from the command line: ``--set METHOD.PATH=VALUE``, typed and checked before any run.

The config tree of a method is ``dnfomp_nlp.planning.make_config``'s business (``dnfomp_nlp.config``:
dotted paths or unique leaf names, values read by the field's type with ``parse_strings=True``,
ValueError / TypeError naming the option). Here the command line is split into
``{method: {path: text}}``, the texts go to ``make_config``, and the typed values are read back from
the config tree it returns, so that ``plan(**options)`` in a worker gets exactly what was checked.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from typing import Any, NoReturn


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error on one stderr line (exit status 2) instead of usage + error:
    the command-line tools' shared convention for bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def split_settings(items: Sequence[str], methods: Sequence[str]) -> dict[str, dict[str, str]]:
    """``--set METHOD.PATH=VALUE`` items -> ``{method: {path: text}}`` (every method present).

    ValueError for an item without ``=`` or a path, for a method not among ``methods``, or for the
    same option set twice.
    """
    out: dict[str, dict[str, str]] = {m: {} for m in methods}
    for item in items:
        target, sep, raw = item.partition("=")
        method, dot, path = target.strip().partition(".")
        if not sep or not dot or not path or any(not part for part in path.split(".")):
            raise ValueError(f"--set expects METHOD.PATH=VALUE (e.g. ipopt.solver.max_iter=100), "
                             f"got {item!r}")
        if method not in out:
            raise ValueError(f"--set {item!r}: method {method!r} is not among --methods "
                             f"({', '.join(methods)})")
        if path in out[method]:
            raise ValueError(f"--set {method}.{path} given twice")
        out[method][path] = raw.strip()
    return out


def get_path(config: Any, path: str) -> Any:
    """The value at dotted ``path`` of a config tree (AttributeError when there is none)."""
    value = config
    for name in path.split("."):
        value = getattr(value, name)
    return value


def find_paths(config: Any, names: Iterable[str]) -> list[str]:
    """Full dotted paths of the leaves of the config tree whose own name is in ``names``."""
    from dnfomp_nlp.config import leaf_paths

    wanted = set(names)
    return [p for p in leaf_paths(config) if p.rsplit(".", 1)[-1] in wanted]


def value_at(config: Any, path: str) -> Any:
    """The value that ``path`` (a dotted path, a subtree, or a unique leaf name) sets in ``config``."""
    try:
        return get_path(config, path)
    except AttributeError:
        from dnfomp_nlp.config import leaf_paths

        matches = [p for p in leaf_paths(config) if p.endswith("." + path)]
        if len(matches) != 1:
            raise ValueError(f"option {path!r} does not name one field of {type(config).__name__}") from None
        return get_path(config, matches[0])


def typed_options(method: str, texts: dict[str, str], make_config) -> dict[str, Any]:
    """``{path: text}`` of one method -> ``{path: typed value}``, checked by
    ``make_config(method, texts, parse_strings=True)`` (ValueError / TypeError naming the option)."""
    try:
        config = make_config(method, dict(texts), parse_strings=True)
    except (ValueError, TypeError) as err:
        raise type(err)(f"--set {method}: {err}") from None
    return {path: value_at(config, path) for path in texts}
