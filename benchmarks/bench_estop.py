"""How fast the robot stops: the e-stop against the teleop dead-man, real processes.

Topology (loopback, scouting off, a free port): a Zenoh router, the sim (S1, real time)
and the fuzzy service of robot 0 as their own processes; this process is the operator.
It streams ``Control(teleop)`` and a 0.3 m/s teleop twist at 20 Hz until the wheels
turn, then

- e-stop trial: puts one ``EStop(engaged=True)``; the time to the fuzzy's first
  zero-speed ``wheel_cmd``, to the first measured ``wheel_state`` with every |rim
  speed| < 0.02 m/s (the sim refuses wheel commands at once; the rest is the wheels
  braking in the physics), and the distance driven after it; then releases;
- dead-man trial (the peer): stops streaming, as an operator who let go or whose link
  died; the time until the wheels stop (the fuzzy's 300 ms command deadline).

Ratio: e-stop stop time / dead-man stop time (below 1: the e-stop does not wait for
any timeout). The cross-host figures over a poor link are tests/test_netns.py's.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from benchmarks.bench_loop import _session, _Stack
from benchmarks.common import table

STOPPED = 0.02  # [m/s] every rim speed below this: stopped
TELEOP_VX = 0.3  # [m/s]


class _Operator:
    """The bench's session: a switchable teleop stream and the newest wheel states."""

    def __init__(self, endpoint: str):
        from services.common.msgs import Odom, WheelCmd, WheelState, decode, key

        self.session = _session(endpoint)
        self.key = key
        self.streaming = threading.Event()
        self.vx = TELEOP_VX  # flips sign at each drive: back and forth, the robot stays clear of the walls
        self._stop = threading.Event()
        self.lock = threading.Lock()
        self.states: list[tuple[float, float]] = []  # (receive time, max |rim speed|)
        self.odom: list[tuple[float, float, float]] = []  # (receive time, x, y)
        self.cmds: list[tuple[float, float]] = []  # (receive time, max |commanded speed|) from the fuzzy
        self._pubs = {t: self.session.declare_publisher(key("0", t)) for t in ("teleop", "control", "estop")}

        def on_state(sample) -> None:
            w = decode(WheelState, sample.payload.to_bytes())
            with self.lock:
                self.states.append((time.perf_counter(), max(map(abs, w.speed))))

        def on_cmd(sample) -> None:
            w = decode(WheelCmd, sample.payload.to_bytes())
            with self.lock:
                self.cmds.append((time.perf_counter(), max(map(abs, w.speed))))

        def on_odom(sample) -> None:
            o = decode(Odom, sample.payload.to_bytes())
            with self.lock:
                self.odom.append((time.perf_counter(), o.x, o.y))

        self._subs = [self.session.declare_subscriber(key("0", "wheel_state"), on_state),
                      self.session.declare_subscriber(key("0", "odom"), on_odom),
                      self.session.declare_subscriber(key("0", "wheel_cmd"), on_cmd)]
        self._thread = threading.Thread(target=self._stream, daemon=True)
        self._thread.start()

    def put(self, topic: str, msg) -> None:
        from services.common.msgs import encode

        self._pubs[topic].put(encode(msg))

    def _stream(self) -> None:
        from services.common.msgs import CmdVel, Control

        while not self._stop.wait(0.05):
            if self.streaming.is_set():
                self.put("control", Control(time.time(), "teleop"))
                self.put("teleop", CmdVel(time.time(), self.vx, 0.0, 0.0, "teleop"))

    def wait_speed(self, pred, since: float, timeout: float) -> float:
        """The receive time of the first wheel state after ``since`` whose speed satisfies ``pred``."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            with self.lock:
                hit = next((t for t, s in self.states if t > since and pred(s)), None)
            if hit is not None:
                return hit
            time.sleep(0.005)
        raise RuntimeError(f"no wheel state within {timeout:g} s")

    def first_zero_cmd(self, since: float) -> float:
        with self.lock:
            return next(t for t, s in self.cmds if t > since and s == 0.0)

    def travel(self, t0: float, t1: float) -> float:
        with self.lock:
            pts = [(x, y) for t, x, y in self.odom if t0 <= t <= t1]
        return math.dist(pts[0], pts[-1]) if len(pts) >= 2 else 0.0

    def drive(self) -> None:
        self.vx = -self.vx
        self.streaming.set()
        self.wait_speed(lambda s: s > 0.1, time.perf_counter(), 20.0)
        time.sleep(0.3)  # at speed

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.session.close()


def _trials(n: int) -> dict[str, list[float]]:
    from services.common.msgs import EStop

    out: dict[str, list[float]] = {f"{kind}_{f}": [] for kind in ("estop", "deadman")
                                   for f in ("ms", "cmd_ms", "travel_mm")}
    with _Stack() as stack:
        stack.start("-m", "services.sim", "--scenario", "S1", "--connect", stack.endpoint, "--log-level", "WARNING")
        stack.start("-m", "services.fuzzy", "--connect", stack.endpoint, "--log-level", "WARNING")
        op = _Operator(stack.endpoint)
        try:
            op.wait_speed(lambda s: True, 0.0, 60.0)  # the sim is up
            for i in range(n):
                for kind in ("estop", "deadman"):
                    stack.check()
                    op.drive()
                    t0 = time.perf_counter()
                    if kind == "estop":
                        op.put("estop", EStop(time.time(), True, "bench"))
                    else:
                        op.streaming.clear()
                    t1 = op.wait_speed(lambda s: s < STOPPED, t0, 5.0)
                    time.sleep(0.5)
                    out[f"{kind}_ms"].append((t1 - t0) * 1e3)
                    out[f"{kind}_cmd_ms"].append((op.first_zero_cmd(t0) - t0) * 1e3)
                    out[f"{kind}_travel_mm"].append(op.travel(t0, time.perf_counter()) * 1e3)
                    if kind == "estop":
                        op.streaming.clear()
                        op.put("estop", EStop(time.time(), False, "released"))
                        time.sleep(0.3)
        finally:
            op.close()
    return out


def measure(quick: bool = False) -> dict[str, float]:
    t = _trials(2 if quick else 8)
    est, dm = np.array(t["estop_ms"]), np.array(t["deadman_ms"])
    return {
        "trials": len(est),
        "estop_median_ms": float(np.median(est)), "estop_max_ms": float(est.max()),
        "estop_travel_mm": float(np.median(t["estop_travel_mm"])),
        "estop_cmd_median_ms": float(np.median(t["estop_cmd_ms"])),
        "deadman_cmd_median_ms": float(np.median(t["deadman_cmd_ms"])),
        "deadman_median_ms": float(np.median(dm)), "deadman_max_ms": float(dm.max()),
        "deadman_travel_mm": float(np.median(t["deadman_travel_mm"])),
        "ratio": float(np.median(est) / np.median(dm)),
    }


def render(f: dict[str, float]) -> str:
    rows = [
        ("zero wheel command after the command, median [ms]", f"{f['estop_cmd_median_ms']:.1f}",
         f"{f['deadman_cmd_median_ms']:.1f}", f"{f['estop_cmd_median_ms'] / f['deadman_cmd_median_ms']:.2f}x"),
        ("wheels measured stopped, median [ms]", f"{f['estop_median_ms']:.0f}", f"{f['deadman_median_ms']:.0f}",
         f"{f['ratio']:.2f}x"),
        ("wheels measured stopped, max [ms]", f"{f['estop_max_ms']:.0f}", f"{f['deadman_max_ms']:.0f}",
         f"{f['estop_max_ms'] / f['deadman_max_ms']:.2f}x"),
        ("driven after the command, median [mm]", f"{f['estop_travel_mm']:.0f}", f"{f['deadman_travel_mm']:.0f}",
         f"{f['estop_travel_mm'] / max(f['deadman_travel_mm'], 1e-9):.2f}x"),
    ]
    return table(rows, f"stopping at 0.3 m/s teleop (loopback, real sim and fuzzy, {f['trials']} trials each): "
                       "swervenav = e-stop, peer = the dead-man (teleop stream stops)")
