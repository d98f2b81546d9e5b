"""Recorder throughput: the 10-robot bus into MCAP, beside the rate it must keep up with.

The bus rate of a fleet is the sum of the nominal rates of msgs.TOPICS (the keys a
driving robot publishes: odom, imu, wheel_state 40 Hz, wheel_cmd and mode 50 Hz, scan,
points, cmd_vel, waypoint, progress 10 Hz: 270 messages/s a robot), times the robots.
The messages are the real types at their real sizes (180 LiDAR points a scan). Measured:

- **core**: :class:`services.record.log.McapLog` writing that mix in this process
  (validate, JSON, Foxglove views, chunked zstd), messages/s on one core;
- **live**: a real ``swervenav record`` process on a real router while this process
  publishes the 10-robot mix at its nominal rates: messages recorded against sent,
  the recorder's CPU (share of one core) and the file's bytes per second.

Peer: the 10-robot bus rate (2,700 messages/s).
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_load import _cpu_s
from benchmarks.bench_loop import ROOT, _free_port
from benchmarks.common import table

ROBOTS = 10
FULL = {"core_messages": 30_000, "live_seconds": 15.0}
QUICK = {"core_messages": 5_000, "live_seconds": 4.0}


def _hz(rate: str) -> float | None:
    m = re.fullmatch(r"(\d+(?:\.\d+)?) Hz", rate)
    return float(m.group(1)) if m else None


def mix() -> list[tuple[str, float, bytes]]:
    """(topic, rate [Hz], payload) of one driving robot: the keys with a fixed nominal rate."""
    from services.common import msgs

    t = 1000.0
    pts = tuple((3.0 * math.cos(0.035 * k), 3.0 * math.sin(0.035 * k)) for k in range(180))
    mem = {"SM": 0.7, "OM": 0.2, "LM": 0.1, "RM": 0.0}
    samples = {
        "odom": msgs.Odom(t, 5.0, 3.0, 0.4, 0.5, 0.0, 0.1), "imu": msgs.Imu(t, 0.1, 0.0, 0.1),
        "wheel_state": msgs.WheelState(t, [0.1] * 4, [0.5] * 4),
        "wheel_cmd": msgs.WheelCmd(t, [0.1] * 4, [0.5] * 4, "SM", "policy", t),
        "mode": msgs.ModeMsg(t, "SM", mem, 0.2, 0.5, (0.5, 0.0, 0.1)),
        "scan": msgs.Scan(t, [0.6] * 36, 10.0, 1.2), "points": msgs.ScanPoints(t, pts),
        "cmd_vel": msgs.CmdVel(t, 0.5, 0.0, 0.1, "policy", t), "waypoint": msgs.Waypoint(t, 7.0, 3.0, 2),
        "progress": msgs.Progress(t, 1, "active", 6.0, 5.0, 0, ""),
    }
    out = []
    for name, msg in samples.items():
        hz = _hz(msgs.TOPICS[name].rate)
        assert hz is not None, f"msgs.TOPICS[{name!r}].rate is not a fixed rate"
        out.append((name, hz, msgs.encode(msg)))
    return out


def bus_rate(robots: int = ROBOTS) -> float:
    return robots * sum(hz for _, hz, _ in mix())


def _schedule(robots: int) -> list[tuple[float, str, bytes]]:
    """One second of the fleet's messages: (time in the second, key, payload), in time order."""
    from services.common import msgs

    out = []
    for r in range(robots):
        for name, hz, payload in mix():
            n = int(hz)
            out += [((k + r / robots) / hz, msgs.key(str(r), name), payload) for k in range(n)]
    return sorted(out, key=lambda it: it[0])


def core_rate(n: int, foxglove: bool = True) -> float:
    """Messages/s McapLog writes the fleet mix (one core, this process)."""
    from services.record.log import McapLog

    sched = _schedule(ROBOTS)
    with tempfile.TemporaryDirectory() as tmp:
        log = McapLog(Path(tmp) / "core.mcap", foxglove=foxglove)
        t0 = time.perf_counter()
        for i in range(n):
            _, key_expr, payload = sched[i % len(sched)]
            log.write(key_expr, payload, i)
        log.close()
        return n / (time.perf_counter() - t0)


def live(seconds: float) -> dict[str, float]:
    """A recorder process on a router while the fleet mix is published at its rates."""
    from services.common import msgs
    from services.common.bus import open_session
    from services.record.inspect import summarise

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="swervenav-bench-record-"))
    out = tmp / "live.mcap"
    procs = [subprocess.Popen([sys.executable, "-m", "services.common.router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(1.0)
        rec = subprocess.Popen([sys.executable, "-m", "services.record", "--out", str(out), "--quiet",
                                "--connect", endpoint], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
        procs.append(rec)
        sched = _schedule(ROBOTS)
        sent = 0
        with open_session(connect=(endpoint,)) as session:
            end = time.monotonic() + 30.0
            while not list(session.liveliness().get(msgs.alive_key("recorder", "all"), timeout=0.5)):
                if time.monotonic() > end or rec.poll() is not None:
                    raise RuntimeError(f"the recorder did not come up: {rec.stderr.read().decode()[-500:]}")
            pubs = {k: session.declare_publisher(k) for _, k, _ in sched}
            cpu0, t0 = _cpu_s(rec.pid), time.monotonic()
            second = 0
            while time.monotonic() - t0 < seconds:
                base = t0 + second
                for dt, key_expr, payload in sched:
                    wait = base + dt - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    pubs[key_expr].put(payload)
                    sent += 1
                second += 1
            wall = time.monotonic() - t0
            time.sleep(1.0)  # what is in flight lands
            cpu = _cpu_s(rec.pid) - cpu0
        rec.send_signal(signal.SIGINT)
        rec.wait(30)
        summary, _ = summarise(out)
        return {"sent": sent, "recorded": summary.messages, "seconds": wall, "sent_per_s": sent / wall,
                "recorder_cpu_share": cpu / (wall + 1.0), "mb_per_s": out.stat().st_size / 1e6 / wall}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


def measure(quick: bool = False) -> dict[str, object]:
    cfg = QUICK if quick else FULL
    need = bus_rate()
    core = core_rate(cfg["core_messages"])
    core_raw = core_rate(cfg["core_messages"], foxglove=False)
    return {"robots": ROBOTS, "bus_rate": need, "core_per_s": core, "core_per_s_no_views": core_raw,
            "live": live(cfg["live_seconds"])}


def render(f: dict[str, object]) -> str:
    need = f["bus_rate"]
    lv = f["live"]
    rows = [
        ("writer, one core (validate, JSON, views, zstd) [msg/s]", f"{f['core_per_s']:,.0f}",
         f"bus {need:,.0f}", f"{f['core_per_s'] / need:.2f}x"),
        ("writer without the Foxglove views [msg/s]", f"{f['core_per_s_no_views']:,.0f}", f"bus {need:,.0f}",
         f"{f['core_per_s_no_views'] / need:.2f}x"),
        ("live recorder: recorded of sent", f"{lv['recorded']:,} of {lv['sent']:,}", "all",
         f"{lv['recorded'] / max(lv['sent'], 1):.4f}x"),
        ("live: sent rate [msg/s]", f"{lv['sent_per_s']:,.0f}", f"bus {need:,.0f}", f"{lv['sent_per_s'] / need:.2f}x"),
        ("live: recorder CPU [share of one core]", f"{lv['recorder_cpu_share']:.2f}", "1.00",
         f"{lv['recorder_cpu_share']:.2f}x"),
        ("live: file growth [MB/s]", f"{lv['mb_per_s']:.2f}", "", ""),
    ]
    return table(rows, f"record: the {f['robots']}-robot bus mix into MCAP ({lv['seconds']:.0f} s live)")
