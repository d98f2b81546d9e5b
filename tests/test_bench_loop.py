"""`swervenav bench loop` end to end at a small scale: real router, policy and fuzzy processes."""

from __future__ import annotations

import json
import subprocess
import sys

from benchmarks import bench_loop


def test_every_scan_is_answered_by_a_wheel_command_carrying_its_stamp():
    rows = bench_loop._loop_rows((10, 50), seconds=1.0)
    for r in rows:
        # Answers are matched by origin. A scan overtaken by the next one before the policy woke is
        # skipped by design (only the newest is answered): a stall of one scan period on a busy
        # 2-core machine does that (20 ms at 50 Hz, 100 ms at 10 Hz), so allow one such at 10 Hz
        # and a tenth at 50 Hz; a policy that answers nothing, or every other scan, still fails.
        assert r["sent"] >= 9 and r["answered"] >= min(r["sent"] - 1, 0.9 * r["sent"]), r
        assert 0 < r["median_ms"] < 50, r


def test_max_rate_stops_at_the_first_rate_with_a_miss():
    rows = [{"rate_hz": 10, "sent": 5, "answered": 5, "missed": 0},
            {"rate_hz": 50, "sent": 5, "answered": 5, "missed": 0},
            {"rate_hz": 100, "sent": 5, "answered": 4, "missed": 1},
            {"rate_hz": 200, "sent": 5, "answered": 5, "missed": 0}]
    assert bench_loop._max_rate(rows) == 50
    assert bench_loop._max_rate(rows[2:]) == 0


def test_bench_loop_cli_json_has_the_issue_keys():
    out = subprocess.run([sys.executable, "-m", "services.cli", "bench", "loop", "--quick", "--json"],
                         capture_output=True, text=True, timeout=240, check=True).stdout
    figures = json.loads(out)
    assert {"median_ms", "p99_ms", "max_rate_hz"} <= set(figures)
    assert figures["p99_ms"] >= figures["median_ms"] > 0 and figures["max_rate_hz"] >= 10
