"""A cache keyed by an object's identity (and a small key), for values made from frozen objects.

The fusion path converts the same message or measurement for several filters, and again when a rewind replays
it; each conversion depends on the object and a setup alone. Entries hold their object, so an id is never
reused while it is cached. Two generations of `size` entries: when the newer fills up it becomes the older and
the older is dropped, which is O(1) (a dict emptied from the front instead makes every next(iter()) skip the
deleted slots); a hit comes within one generation of the put.
"""

from __future__ import annotations

from collections.abc import Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class IdentityCache(Generic[V]):
    """Values cached per (object identity, key); the object itself is held with its value."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._new: dict[tuple[int, Hashable], tuple[object, V]] = {}
        self._old: dict[tuple[int, Hashable], tuple[object, V]] = {}

    def get(self, obj: object, key: Hashable) -> V | None:
        """The value cached for this very object and key, or None."""
        k = (id(obj), key)
        entry = self._new.get(k) or self._old.get(k)
        return entry[1] if entry is not None and entry[0] is obj else None

    def put(self, obj: object, key: Hashable, value: V) -> None:
        """Cache the value made from obj for key."""
        if len(self._new) >= self._size:
            self._old, self._new = self._new, {}
        self._new[(id(obj), key)] = (obj, value)
