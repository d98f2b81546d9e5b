"""The shared loop pacing: fixed-rate ticks that events may pre-empt without shifting them."""

from __future__ import annotations

import threading
import time

from services.common.process import FixedRate


def test_wait_returns_on_the_period_and_skips_missed_ticks():
    pace = FixedRate(0.05)
    wake = threading.Event()
    t0 = time.monotonic()
    assert pace.wait(wake) is True
    assert 0.04 <= time.monotonic() - t0 < 0.09
    time.sleep(0.2)  # four periods late: the next tick is due now, then one period later
    t1 = time.monotonic()
    assert pace.wait(wake) is True and time.monotonic() - t1 < 0.01
    assert pace.wait(wake) is True and 0.04 <= time.monotonic() - t1 < 0.09


def test_an_event_wakes_early_without_moving_the_schedule():
    pace = FixedRate(0.2)
    wake = threading.Event()
    t0 = time.monotonic()
    threading.Timer(0.05, wake.set).start()
    assert pace.wait(wake) is False  # woken by the event
    assert 0.04 <= time.monotonic() - t0 < 0.12 and not wake.is_set()
    assert pace.wait(wake) is True  # the periodic tick still comes at 0.2 s
    assert 0.18 <= time.monotonic() - t0 < 0.28
