"""One small cache for values derived from a tensor (a cube atlas, world normals, a
channels-last copy): a static input used by many renders pays for the derivation once.

Entries are keyed by the source tensor's identity and in-place version (plus any extra key
parts) and hold it through a weak reference, so an edited tensor misses, a tensor whose id
was reused by a new one misses, and a dead source's entry is the first to go.
"""

from __future__ import annotations

import threading
import weakref
from typing import Any

import torch


class TensorCache:
    """At most ``capacity`` derived values; stale entries (dead sources) are dropped first,
    then the oldest.  Thread-safe (renders on several threads share the caches)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._entries: dict[tuple, tuple] = {}
        # renders on several user threads share one cache: put iterates the entries
        self._lock = threading.Lock()

    def _key(self, source: torch.Tensor, extra: tuple) -> tuple:
        return (id(source), source._version, *extra)

    def get(self, source: torch.Tensor, extra: tuple = ()) -> Any | None:
        """The value stored for ``source`` (and ``extra``) at its current version, or None."""
        with self._lock:
            hit = self._entries.get(self._key(source, extra))
        if hit is not None and hit[0]() is source:
            return hit[1]
        return None

    def put(self, source: torch.Tensor, value: Any, extra: tuple = ()) -> Any:
        """Store ``value`` for ``source`` (and ``extra``); returns ``value``."""
        with self._lock:
            for stale in [k for k, v in self._entries.items() if v[0]() is None]:
                del self._entries[stale]
            while len(self._entries) >= self.capacity:
                del self._entries[next(iter(self._entries))]
            self._entries[self._key(source, extra)] = (weakref.ref(source), value)
        return value
