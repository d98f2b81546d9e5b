"""The bounded inbox between Zenoh's callback threads and a service's loop.

Zenoh calls a subscriber on its own threads; a service only copies the sample into an
:class:`Inbox` there and handles it in its loop. The inbox is bounded (a flood must not
grow memory) and, when full, it evicts the **oldest sample of the key that holds the
most**, never the newest one:

- the newest command is the one that counts (every consumer acts on the latest
  ``cmd_vel``), so a storm that outruns the loop loses stale commands, not the last;
- a flood on one key cannot push out a rare sample on another (an ``estop``, a
  ``control``, a ``goal``): the flooder pays for its own flood.

Each eviction is reported to the caller, who counts it (``dropped.queue_full``).
:meth:`Inbox.drain` hands everything back in arrival order.
"""

from __future__ import annotations

import heapq
import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class Inbox(Generic[T]):
    """At most ``size`` queued items, FIFO per key; overflow evicts the busiest key's oldest."""

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"inbox size must be >= 1, got {size}")
        self.size = size
        self._lock = threading.Lock()
        self._queues: dict[str, deque[tuple[int, T]]] = {}
        self._count = 0
        self._seq = 0

    def __len__(self) -> int:
        return self._count

    def put(self, key: str, item: T) -> int:
        """Queue ``item`` under ``key``; return how many older items were evicted (0 or 1)."""
        with self._lock:
            evicted = 0
            if self._count >= self.size:
                busiest = max(self._queues.values(), key=len)
                busiest.popleft()
                self._count -= 1
                evicted = 1
            self._queues.setdefault(key, deque()).append((self._seq, item))
            self._seq += 1
            self._count += 1
            return evicted

    def drain(self) -> list[T]:
        """Every queued item in arrival order; the inbox is empty afterwards."""
        with self._lock:
            queues, self._queues, self._count = self._queues, {}, 0
        return [item for _, item in heapq.merge(*queues.values(), key=lambda e: e[0])]
