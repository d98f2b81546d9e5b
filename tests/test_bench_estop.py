"""`swervenav bench estop` at a small scale: real router, sim and fuzzy processes."""

from __future__ import annotations

import pytest

from benchmarks import bench_estop

pytestmark = pytest.mark.slow


def test_the_estop_stops_the_wheels_without_waiting_for_the_dead_man():
    f = bench_estop.measure(quick=True)
    print(bench_estop.render(f))
    assert f["trials"] == 2
    # The zero command follows the e-stop within a few ms; the dead-man waits for the 300 ms deadline.
    assert f["estop_cmd_median_ms"] < 100 < f["deadman_cmd_median_ms"] < 1000
    assert f["estop_max_ms"] < 1000 and f["ratio"] < 1.0
    assert f["estop_travel_mm"] < f["deadman_travel_mm"]
