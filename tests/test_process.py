"""The shared loop pacing: fixed-rate ticks that events may pre-empt without shifting them."""

from __future__ import annotations

import threading
import time

from services.common.process import FixedRate


def test_wait_returns_on_the_period_and_skips_missed_ticks():
    # Lower bounds are exact (a wait never returns early); upper ones leave a loaded
    # machine half a period or more, and still fail on the bugs: a wait a period too
    # long, or a burst of the missed ticks.
    period = 0.2
    pace = FixedRate(period)
    wake = threading.Event()
    t0 = time.monotonic()
    assert pace.wait(wake) is True
    assert period - 0.01 <= time.monotonic() - t0 < 2 * period
    time.sleep(5 * period)  # five periods late: the next tick is due now, then one period later
    t1 = time.monotonic()
    assert pace.wait(wake) is True and time.monotonic() - t1 < period / 2  # at once, not a period on
    t2 = time.monotonic()
    assert pace.wait(wake) is True and period - 0.01 <= time.monotonic() - t2 < 2 * period  # no burst


def test_an_event_wakes_early_without_moving_the_schedule():
    pace = FixedRate(1.0)
    wake = threading.Event()
    t0 = time.monotonic()
    threading.Timer(0.05, wake.set).start()
    assert pace.wait(wake) is False  # woken by the event
    assert 0.04 <= time.monotonic() - t0 < 0.5 and not wake.is_set()
    assert pace.wait(wake) is True  # the periodic tick still comes at 1.0 s, not 1.0 s after the event
    assert 0.99 <= time.monotonic() - t0 < 1.5
