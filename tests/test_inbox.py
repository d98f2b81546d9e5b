"""The bounded inbox between Zenoh's threads and a service loop (services/common/inbox.py)."""

from __future__ import annotations

import threading

import pytest

from services.common.inbox import Inbox


def test_drain_returns_everything_in_arrival_order_across_keys():
    box: Inbox[str] = Inbox(10)
    for k, item in [("a", "a1"), ("b", "b1"), ("a", "a2"), ("c", "c1"), ("b", "b2")]:
        assert box.put(k, item) == 0
    assert len(box) == 5
    assert box.drain() == ["a1", "b1", "a2", "c1", "b2"]
    assert len(box) == 0 and box.drain() == []


def test_a_storm_evicts_its_own_oldest_never_the_newest_nor_a_rare_key():
    """Size 4; an e-stop between 10 commands survives, and so do the 3 newest commands."""
    box: Inbox[str] = Inbox(4)
    evicted = 0
    for i in range(5):
        evicted += box.put("cmd_vel", f"c{i}")
    evicted += box.put("estop", "stop")
    for i in range(5, 10):
        evicted += box.put("cmd_vel", f"c{i}")
    assert evicted == 11 - 4
    assert box.drain() == ["stop", "c7", "c8", "c9"]


def test_concurrent_producers_lose_nothing_they_are_not_told_about():
    box: Inbox[int] = Inbox(64)
    evicted = [0, 0]
    drained: list[int] = []
    stop = threading.Event()

    def produce(j: int) -> None:
        for i in range(5000):
            evicted[j] += box.put(f"k{j}", i)

    def consume() -> None:
        while not stop.is_set():
            drained.extend(box.drain())

    threads = [threading.Thread(target=produce, args=(j,)) for j in (0, 1)]
    reader = threading.Thread(target=consume)
    reader.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    reader.join()
    drained.extend(box.drain())
    assert len(drained) + sum(evicted) == 10000
    assert len(box) == 0


def test_size_must_be_positive():
    with pytest.raises(ValueError, match="inbox size"):
        Inbox(0)
