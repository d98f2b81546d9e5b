"""The load benchmark's bookkeeping on hand-made status counters (the real run: `swervenav bench load`)."""

from __future__ import annotations

from benchmarks.bench_load import _figures


def counters(sim: dict, fuzzy: dict, policy: dict) -> dict:
    return {"sim": {"0": sim, "1": sim}, "fuzzy": {"0": fuzzy, "1": fuzzy}, "policy": policy, "planner": {}}


def test_losses_deadlines_and_memory_from_counter_deltas():
    b = counters({"scans": 0, "loop.answers": 0, "published.scan": 0, "received.wheel_cmd": 0, "steps": 0},
                 {"received.cmd_vel": 0, "published.wheel_cmd": 0}, {"received.scan": 0, "published.cmd_vel": 0})
    a = counters({"scans": 100, "loop.answers": 99, "loop.late": 0, "loop.p50_us": 3000, "loop.p99_us": 9000,
                  "published.scan": 200, "received.wheel_cmd": 990, "steps": 400},
                 {"received.cmd_vel": 95, "published.wheel_cmd": 500}, {"received.scan": 197, "published.cmd_vel": 198})
    f = _figures(2, 10.0, b, a, {"sim": 100 * 1024}, {"sim": 110 * 1024}, goals=4)
    assert f["answers"] == 198 and f["scans"] == 200 and f["answered_share"] == 0.99
    assert f["loss"] == {"scan": 3, "cmd_vel": 198 - 190, "wheel_cmd": 1000 - 990}
    assert f["p99_ms"] == 9.0 and f["sim_steps_per_s"] == 40.0 and f["meets_deadlines"]
    assert f["rss_growth_mb"] == {"sim": 10.0}
    a["sim"]["1"] = {**a["sim"]["1"], "loop.late": 1}
    assert not _figures(2, 10.0, b, a, {}, {}, goals=4)["meets_deadlines"]  # one late answer misses
