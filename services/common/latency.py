"""Loop latency bookkeeping: the newest latencies of a control loop and its missed deadlines.

The sim records, for each robot, the time from publishing a scan to receiving the first
wheel command whose ``origin`` is that scan's stamp (both wall clock, one machine):

    latency = t_received(wheel_cmd) - origin,    late  <=>  latency > deadline

with the deadline one scan period (the next scan is due then). Percentiles are over the
newest ``size`` answers; the counts are over the whole run.
"""

from __future__ import annotations

import threading

import numpy as np


class LatencyWindow:
    """A ring of the newest ``size`` latencies [s] and the count of answers past ``deadline``."""

    def __init__(self, deadline: float, size: int = 4096):
        self.deadline = deadline  # [s]
        self._ring = np.zeros(size)
        self._lock = threading.Lock()
        self.answers = 0
        self.late = 0

    def add(self, latency: float) -> None:
        with self._lock:
            self._ring[self.answers % len(self._ring)] = latency
            self.answers += 1
            self.late += latency > self.deadline

    def values(self) -> np.ndarray:
        """The retained latencies [s], oldest first is not guaranteed."""
        with self._lock:
            return self._ring[: min(self.answers, len(self._ring))].copy()

    def counters(self, prefix: str = "loop") -> dict[str, int]:
        """``answers``, ``late`` and the p50 / p99 / max latency in integer microseconds."""
        v = self.values()
        out = {f"{prefix}.answers": self.answers, f"{prefix}.late": self.late}
        if v.size:
            p50, p99 = np.percentile(v, [50, 99])
            out.update({f"{prefix}.p50_us": int(p50 * 1e6), f"{prefix}.p99_us": int(p99 * 1e6),
                        f"{prefix}.max_us": int(v.max() * 1e6)})
        return out
