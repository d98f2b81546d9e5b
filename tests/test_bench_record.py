"""`swervenav bench record` at a small scale: a real router and recorder process under the fleet's mix."""

from __future__ import annotations

import pytest

from benchmarks import bench_record

pytestmark = pytest.mark.slow


def test_the_fleet_mix_is_what_msgs_topics_says_and_the_recorder_keeps_all_of_it():
    assert bench_record.bus_rate(1) == 270.0  # odom, imu, wheel_state 40 Hz; wheel_cmd, mode 50; five 10 Hz keys
    lv = bench_record.live(seconds=2.0)
    # Every message sent at the 10-robot rate is in the file (no rate limit on a recorder: a timed
    # figure is the benchmark's, not this test's; this one says nothing was lost).
    assert lv["recorded"] == lv["sent"] > 2_000
    assert 0.0 < lv["recorder_cpu_share"] and lv["mb_per_s"] > 0.0
