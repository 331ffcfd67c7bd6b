"""A bounded per-process memo, least recently used first out: the one shape of every cache here of
prepared per-map or per-structure data (static geometry, grid graphs, map fields, NLPs, compiled
derivatives)."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any


class Lru:
    """At most ``size`` entries; ``get`` and ``put`` make an entry the most recently used."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"size must be at least 1, got {size}")
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()

    def __contains__(self, key) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key, default: Any = None) -> Any:
        """The value under ``key`` (now the most recently used), else ``default``."""
        if key not in self._items:
            return default
        self._items.move_to_end(key)
        return self._items[key]

    def put(self, key, value: Any) -> Any:
        """Keep ``value`` under ``key``, dropping the least recently used beyond ``size``; returns it."""
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        self._items.clear()


__all__ = ["Lru"]
