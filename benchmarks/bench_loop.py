"""Control loop latency over Zenoh: scan published -> wheel command back, real processes.

Topology (all on loopback, scouting off, a free port): a Zenoh router process, the
policy service (the shipped SAC policy, ``--trigger scan``) and the fuzzy service as
their own processes, and this process in the sim's place (a probe). Every period the
probe publishes robot 0's odom, imu, wheel_state and waypoint, then a scan stamped t_s; the policy
answers the scan with a cmd_vel whose ``origin`` is t_s, the fuzzy service executes it
at once and its wheel_cmd carries the same origin. The probe records

    latency = t_received(first wheel_cmd with origin t_s) - t_s

for every scan; a scan whose answer comes later than one period, or never, is a missed
deadline. Rates are swept upwards; ``max_rate_hz`` is the highest with no miss.

Peer: the same three hops with no work in them (two relay processes that copy the
payload to the next key), i.e. what Zenoh and Python cost for this chain through the
router; and the method's budget (100 ms per cycle at 10 Hz).
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import table

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "0"
METHOD_BUDGET_MS = 100.0  # the method's 10 Hz cycle
RATES = (10, 25, 50, 100, 200, 400)  # [Hz] swept upwards
RELAY_IN, RELAY_MID, RELAY_OUT = "swervenav/bench/ping", "swervenav/bench/relay", "swervenav/bench/pong"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Stack:
    """Router + processes on a free loopback port; stopped (and reaped) on exit."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.procs: list[subprocess.Popen] = []

    def start(self, *argv: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.procs.append(subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))

    def __enter__(self) -> _Stack:
        self.start("-m", "services.common.router", "--listen", self.endpoint, "--log-level", "WARNING")
        port = int(self.endpoint.rsplit(":", 1)[1])
        end = time.monotonic() + 30.0
        while True:  # a router takes 0.2 s to several seconds to listen on a loaded machine
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return self
            except OSError:
                if time.monotonic() > end or self.procs[0].poll() is not None:
                    raise RuntimeError(f"the router did not listen on {self.endpoint}") from None
                time.sleep(0.1)

    def __exit__(self, *exc: object) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def check(self) -> None:
        for p in self.procs:
            if p.poll() is not None:
                err = p.stderr.read().decode(errors="replace")[-2000:] if p.stderr else ""
                raise RuntimeError(f"{' '.join(map(str, p.args))} exited {p.returncode}:\n{err}")


def _session(endpoint: str):
    from services.common.bus import open_session

    return open_session(mode="client", connect=(endpoint,))


def _sweep(send, answers: dict[float, float], rates: tuple[int, ...], seconds: float,
           ready) -> list[dict[str, float]]:
    """Publish at each rate for ``seconds``; the latencies [ms] and misses per rate."""
    rows = []
    for rate in rates:
        period = 1.0 / rate
        sent: list[float] = []
        t_next = time.perf_counter()
        end = t_next + seconds
        while t_next < end:
            now = time.perf_counter()
            if now < t_next:
                time.sleep(t_next - now)
            sent.append(send())
            t_next += period
        time.sleep(0.3)  # the last answers
        lat = np.array([answers.get(s, np.inf) - s for s in sent]) * 1e3
        missed = int(np.sum(lat > period * 1e3))
        ok = lat[np.isfinite(lat)]
        rows.append({"rate_hz": rate, "sent": len(sent), "answered": int(ok.size), "missed": missed,
                     "median_ms": float(np.median(ok)) if ok.size else float("nan"),
                     "p99_ms": float(np.percentile(ok, 99)) if ok.size else float("nan"),
                     "max_ms": float(ok.max()) if ok.size else float("nan")})
        ready()
    return rows


def _loop_rows(rates: tuple[int, ...], seconds: float) -> list[dict[str, float]]:
    from services.common import msgs
    from services.common.msgs import Imu, Odom, Scan, Waypoint, WheelCmd, WheelState, decode, encode, key

    with _Stack() as stack:
        bus = ("--connect", stack.endpoint, "--log-level", "WARNING")
        stack.start("-m", "services.policy", "--method", "proposed", "--trigger", "scan", *bus)
        stack.start("-m", "services.fuzzy", "--robot-id", ROBOT, *bus)
        answers: dict[float, float] = {}
        with _session(stack.endpoint) as session:
            def on_wheel(sample) -> None:
                t = time.time()
                cmd = decode(WheelCmd, sample.payload.to_bytes())
                if cmd.origin > 0 and cmd.origin not in answers:
                    answers[cmd.origin] = t

            sub = session.declare_subscriber(key(ROBOT, "wheel_cmd"), on_wheel)  # noqa: F841 (kept alive)
            pubs = {t: session.declare_publisher(key(ROBOT, t))
                    for t in ("odom", "imu", "wheel_state", "waypoint", "scan")}
            ranges = [1.0] * msgs.SCAN_BEAMS

            def send() -> float:
                now = time.time()
                pubs["odom"].put(encode(Odom(now, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
                pubs["imu"].put(encode(Imu(now, 0.0, 0.0, 0.0)))
                # the shipped policy's state holds the wheel angles: it answers only with them fresh
                pubs["wheel_state"].put(encode(WheelState(now, (0.0,) * 4, (0.0,) * 4)))
                pubs["waypoint"].put(encode(Waypoint(now, 1.5, 0.5, 0)))
                stamp = time.time()
                pubs["scan"].put(encode(Scan(stamp, ranges, 10.0, 5.0)))
                return stamp

            _wait_alive(session, stack, ("policy", "fuzzy"))
            _warm(send, answers, stack)
            return _sweep(send, answers, rates, seconds, stack.check)


def _relay_rows(rates: tuple[int, ...], seconds: float) -> list[dict[str, float]]:
    import struct

    with _Stack() as stack:
        for src, dst in ((RELAY_IN, RELAY_MID), (RELAY_MID, RELAY_OUT)):
            stack.start("-m", "benchmarks.bench_loop", "relay", src, dst, "--connect", stack.endpoint)
        answers: dict[float, float] = {}
        with _session(stack.endpoint) as session:
            def on_pong(sample) -> None:
                t = time.time()
                answers.setdefault(struct.unpack("d", sample.payload.to_bytes()[:8])[0], t)

            sub = session.declare_subscriber(RELAY_OUT, on_pong)  # noqa: F841 (kept alive)
            pub = session.declare_publisher(RELAY_IN)

            def send() -> float:
                stamp = time.time()
                pub.put(struct.pack("d", stamp) + bytes(400))  # about a scan's size
                return stamp

            time.sleep(1.0)
            _warm(send, answers, stack)
            return _sweep(send, answers, rates, seconds, stack.check)


def _wait_alive(session, stack: _Stack, services: tuple[str, ...], timeout: float = 30.0) -> None:
    from services.common.msgs import alive_key

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        stack.check()
        up = {s for s in services if list(session.liveliness().get(alive_key(s, ROBOT), timeout=1.0))}
        if len(up) == len(services):
            return
        time.sleep(0.2)
    raise RuntimeError(f"services not up within {timeout:.0f} s: {services}")


def _warm(send, answers: dict[float, float], stack: _Stack, timeout: float = 20.0) -> None:
    """Send until the first answer comes back (routes declared, the policy loaded)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        stamp = send()
        time.sleep(0.1)
        if stamp in answers:
            for _ in range(20):
                send()
                time.sleep(0.02)
            return
        stack.check()
    raise RuntimeError(f"no wheel command answered a scan within {timeout:.0f} s")


def _max_rate(rows: list[dict[str, float]]) -> int:
    best = 0
    for r in rows:
        if r["missed"] or r["answered"] < r["sent"]:
            break
        best = int(r["rate_hz"])
    return best


def measure(quick: bool = False) -> dict[str, object]:
    rates = RATES[:4] if quick else RATES
    seconds = 1.5 if quick else 5.0
    loop = _loop_rows(rates, seconds)
    relay = _relay_rows(rates, seconds)
    at10 = next(r for r in loop if r["rate_hz"] == 10)
    relay10 = next(r for r in relay if r["rate_hz"] == 10)
    return {
        "median_ms": at10["median_ms"], "p99_ms": at10["p99_ms"], "max_rate_hz": _max_rate(loop),
        "zenoh_chain_median_ms": relay10["median_ms"], "zenoh_chain_p99_ms": relay10["p99_ms"],
        "zenoh_chain_max_rate_hz": _max_rate(relay), "method_budget_ms": METHOD_BUDGET_MS,
        "seconds_per_rate": seconds, "loop": loop, "zenoh_chain": relay,
    }


def render(f: dict[str, object]) -> str:
    ratio = lambda a, b: f"{a / b:.2f}x" if b else "-"  # noqa: E731
    rows = [
        ("median scan->wheel_cmd at 10 Hz [ms]", f"{f['median_ms']:.2f}", f"{f['zenoh_chain_median_ms']:.2f}",
         ratio(f["median_ms"], f["zenoh_chain_median_ms"])),
        ("p99 scan->wheel_cmd at 10 Hz [ms]", f"{f['p99_ms']:.2f}", f"{f['zenoh_chain_p99_ms']:.2f}",
         ratio(f["p99_ms"], f["zenoh_chain_p99_ms"])),
        ("p99 vs the method's 100 ms cycle", f"{f['p99_ms']:.2f}", f"{METHOD_BUDGET_MS:.0f}",
         ratio(f["p99_ms"], METHOD_BUDGET_MS)),
        ("max rate, no missed deadline [Hz]", str(f["max_rate_hz"]), str(f["zenoh_chain_max_rate_hz"]),
         ratio(f["max_rate_hz"], f["zenoh_chain_max_rate_hz"])),
    ]
    out = [table(rows, "loop: scan -> policy -> fuzzy -> wheel_cmd over Zenoh (peer: 3 bare relay hops)")]
    out.append("")
    out.append(f"per rate ({f['seconds_per_rate']:g} s each): rate  sent  answered  missed  median  p99  max [ms]")
    for name in ("loop", "zenoh_chain"):
        for r in f[name]:  # type: ignore[union-attr]
            out.append(f"  {name:<11} {r['rate_hz']:>4} Hz {r['sent']:>5} {r['answered']:>6} {r['missed']:>6}"
                       f"  {r['median_ms']:6.2f} {r['p99_ms']:6.2f} {r['max_ms']:7.2f}")
    return "\n".join(out)


def _relay(argv: list[str]) -> int:
    """``python -m benchmarks.bench_loop relay IN OUT --connect E``: copy IN's payloads to OUT."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_loop relay")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--connect", required=True)
    args = p.parse_args(argv)
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with _session(args.connect) as session:
        pub = session.declare_publisher(args.dst)
        sub = session.declare_subscriber(args.src, lambda s: pub.put(s.payload.to_bytes()))  # noqa: F841
        stop.wait()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["relay"]:
        sys.exit(_relay(sys.argv[2:]))
    print(render(measure(quick="--quick" in sys.argv)))
