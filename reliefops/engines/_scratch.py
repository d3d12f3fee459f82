"""Scratch memory the compiled CPU kernels keep between calls.

A kernel's scratch (whole-image buffers, the vertex grid's projections) made fresh on every
call is fresh pages, paid in first-touch page faults inside the kernel's scattered writes,
which cost more than the work on a 256x256 view.  A :class:`ScratchPool` hands back what an
earlier call of the same shape gave up, one set per concurrently running call.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["ScratchPool"]


class ScratchPool:
    """Scratch items keyed by what makes them interchangeable (a shape, a dtype).

    ``take(key)`` hands back a free item of that key, or ``make(key)`` where none is free;
    ``give(key, item)`` returns it after use.  At most ``keep`` free items are kept (the
    most recently given); thread-safe.
    """

    def __init__(self, make: Callable[[Any], Any], keep: int):
        self._make = make
        self._keep = keep
        self._free: list[tuple[Hashable, Any]] = []
        self._lock = threading.Lock()

    def take(self, key: Hashable) -> Any:
        with self._lock:
            for k, (free_key, item) in enumerate(self._free):
                if free_key == key:
                    del self._free[k]
                    return item
        return self._make(key)

    def give(self, key: Hashable, item: Any) -> None:
        with self._lock:
            self._free.insert(0, (key, item))
            del self._free[self._keep:]
