"""Event counters for the services: :class:`DropCounter` counts dropped messages by the
:class:`BadMessage` reason."""

from __future__ import annotations

import threading

from services.common.msgs.wire import BadMessage


class Counters:
    """Named event counters, safe to bump from Zenoh's threads and read from any other."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class DropCounter(Counters):
    """Dropped messages per reason (a :class:`BadMessage` reason, or a service's own)."""

    def drop(self, reason: str | BadMessage, n: int = 1) -> None:
        self.add(reason.reason if isinstance(reason, BadMessage) else reason, n)
