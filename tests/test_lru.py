"""dnfomp_nlp.lru.Lru: the per-process memo of prepared data."""

import pytest

from dnfomp_nlp.lru import Lru


def test_the_least_recently_used_entry_goes_first():
    memo = Lru(2)
    memo.put("a", 1)
    memo.put("b", 2)
    assert memo.get("a") == 1  # now "b" is the least recently used
    memo.put("c", 3)
    assert "b" not in memo and memo.get("a") == 1 and memo.get("c") == 3 and len(memo) == 2
    assert memo.get("b", "missing") == "missing"
    assert memo.put("d", None) is None and "d" in memo  # None is a value like any other


def test_size_must_be_positive():
    with pytest.raises(ValueError, match="size"):
        Lru(0)
