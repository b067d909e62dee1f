"""A bounded memo: values of a pure function of the key, remembered until the memo is full.

The build remembers per-structure values (constraint point times, solver bounds, obstacle trees,
reach margins, ...) that every agent of a scenario asks for with the same key. A full memo is emptied
before the next value is stored, so its size stays bounded in a long-running process (a sweep
building thousands of teams).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["BoundedMemo"]


class BoundedMemo(dict):
    """A ``dict`` of at most ``size`` entries with :meth:`get_or_make` (emptied when full)."""

    def __init__(self, size: int) -> None:
        if int(size) < 1:
            raise ValueError(f"BoundedMemo: size must be at least 1, got {size}")
        super().__init__()
        self.size = int(size)

    def get_or_make(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """The value stored under ``key``, else ``make()`` stored under it (``None`` is a value too)."""
        if key in self:
            return self[key]
        value = make()
        if len(self) >= self.size:
            self.clear()
        self[key] = value
        return value
