"""A small thread-safe memory of validation answers, by what they depend on.

Validation repeats the same expensive checks for every member of a batch, whose members
mostly differ in weights: compiling the scene (``scene.check_scene``) and solving the Kalman
filter's Riccati equation (``linear.model``'s design checks). Each such check keeps its
answers here, keyed by exactly the inputs it reads, the least recently used dropped first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable

Issues = list[tuple[str, str]]


class IssueMemo:
    """Issues lists by key; ``get(key, compute)`` computes on a miss (outside the lock, so
    two threads may both compute a new key: the answers are equal)."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self._items: OrderedDict[Hashable, Issues] = OrderedDict()
        self._lock = threading.Lock()  # the API validates in several threads

    def get(self, key: Hashable, compute: Callable[[], Issues]) -> Issues:
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                return list(hit)
        issues = list(compute())
        with self._lock:
            self._items[key] = issues
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return list(issues)

    def __len__(self) -> int:
        return len(self._items)
