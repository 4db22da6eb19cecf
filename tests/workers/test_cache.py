"""The fetch-once cache: each value loaded once, the least recently used dropped beyond the bound."""

from __future__ import annotations

from workers.cache import ArtifactCache


def test_loads_once_and_drops_the_least_recently_used() -> None:
    loads: list[str] = []

    def load(key: str) -> str:
        loads.append(key)
        return key.upper()

    c: ArtifactCache[str, str] = ArtifactCache(2)
    assert c.get("a", lambda: load("a")) == "A" and c.get("a", lambda: load("a")) == "A"
    c.get("b", lambda: load("b"))
    c.get("a", lambda: load("a"))  # a is now the most recently used
    c.get("c", lambda: load("c"))  # drops b
    assert "b" not in c and "a" in c and len(c) == 2
    c.get("b", lambda: load("b"))
    assert loads == ["a", "b", "c", "b"] and c.fetches == 4


def test_pop_and_put_extend_a_value() -> None:
    c: ArtifactCache[str, dict[int, int]] = ArtifactCache(1)
    assert c.pop("x") is None
    c.put("x", {0: 0})
    known = c.pop("x") or {}
    known[1] = 1
    c.put("x", known)
    c.put("y", {})
    assert "x" not in c and c.fetches == 0
    c.clear()
    assert len(c) == 0
