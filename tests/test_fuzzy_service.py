"""The fuzzy service: its bus-free core with a fake clock, then the real process on a
loopback Zenoh router (``zenoh_router`` / ``zenoh_client`` in conftest.py)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time
from typing import Callable

import msgpack
import pytest
import zenoh

from services.fuzzy.controller import ControllerSettings

from services.common import msgs
from services.common.msgs import CmdVel, Control, ModeMsg, Status, WheelCmd, WheelState, encode
from services.common.robot import default_robot
from services.fuzzy import service
from services.fuzzy.node import FuzzyNode

DEADLINE = 0.3  # [s] the service default
RATE = 50.0  # [Hz]


# ---- the core, no bus ----------------------------------------------------------------
@pytest.fixture
def node() -> FuzzyNode:
    # no acceleration ramp: these tests check the arbiter and watchdog, not the ramp
    return FuzzyNode(default_robot(), DEADLINE, RATE, ControllerSettings(accel_limit=False))


def run_ticks(node: FuzzyNode, t0: float, seconds: float, feed: Callable[[float], None] | None = None):
    """Tick at RATE from t0 for ``seconds``, calling ``feed(t)`` before each tick."""
    outs = []
    for i in range(int(round(seconds * RATE))):
        t = t0 + i / RATE
        if feed is not None:
            feed(t)
        outs.append((t, node.tick(t, t)))
    return outs


def test_node_starts_stopped_and_drives_a_fresh_command(node):
    first = node.tick(0.0, 0.0)
    assert first.stopped and first.wheel.source == "watchdog" and first.wheel.speed == (0.0,) * 4
    node.handle("cmd_vel", encode(CmdVel(0.0, 0.5, 0.0, 0.0)), received=0.0)
    out = node.tick(0.02, 0.02)
    assert not out.stopped and out.wheel.mode == "SM" and out.wheel.source == "policy"
    assert out.wheel.speed == pytest.approx((0.5,) * 4)
    assert node.counters.get("watchdog_stops") == 0  # the start is not a watchdog trip


def test_node_watchdog_stops_after_the_deadline_keeping_wheel_angles(node):
    om = encode(CmdVel(0.0, 0.3, 0.2, 0.0))  # oblique: wheels at atan(0.2 / 0.3)
    outs = run_ticks(node, 0.0, 1.0, lambda t: node.handle("cmd_vel", om, t))
    driving = outs[-1][1].wheel
    assert driving.mode == "OM" and min(driving.speed) > 0.3
    last = outs[-1][0]
    later = run_ticks(node, last + 1 / RATE, 0.6)
    stops = [t for t, o in later if o.stopped]
    assert stops and stops[0] - last == pytest.approx(DEADLINE, abs=1.5 / RATE)
    assert all(o.stopped for t, o in later if t > last + DEADLINE + 1e-9)
    stop = later[-1][1].wheel
    assert stop.speed == (0.0,) * 4 and stop.source == "watchdog"
    assert stop.steer == pytest.approx(driving.steer, abs=1e-6)  # angles kept
    assert node.counters.get("watchdog_stops") == 1
    assert node.status(0.0).state == "protective_stop"


def test_node_drops_bad_inputs_without_acting(node):
    bad = [b"", b"\xff\xfe", msgpack.packb({"v": msgs.SCHEMA_VERSION + 1}), encode(CmdVel(0.0, 100.0, 0.0, 0.0)),
           encode(CmdVel(0.0, 0.5, 0.0, 0.0, "teleop")), encode(msgs.Odom(0, 0, 0, 0, 0, 0, 0))]
    for payload in bad:
        assert node.handle("cmd_vel", payload, 0.0) is None
    assert node.handle("teleop", encode(CmdVel(0.0, 0.5, 0.0, 0.0, "policy")), 0.0) is None
    assert node.tick(0.01, 0.01).stopped
    status = node.status(1.0)
    assert status.counters["dropped"] == 7 and "received.cmd_vel" not in status.counters
    assert {k: v for k, v in status.counters.items() if k.startswith("dropped.")} == {
        "dropped.garbage": 2, "dropped.version": 1, "dropped.range": 1, "dropped.source": 2, "dropped.kind": 1}


def test_node_teleop_drives_only_in_teleop_mode(node):
    policy, teleop = encode(CmdVel(0.0, 0.5, 0.0, 0.0)), encode(CmdVel(0.0, 0.0, 0.3, 0.0, "teleop"))

    def both(t):
        node.handle("cmd_vel", policy, t)
        node.handle("teleop", teleop, t)

    assert run_ticks(node, 0.0, 0.2, both)[-1][1].wheel.source == "policy"  # auto: teleop ignored
    node.handle("control", encode(Control(0.2, "teleop")), 0.2)
    out = run_ticks(node, 0.2, 1.5, both)[-1][1].wheel
    assert out.source == "teleop" and out.mode == "LM"
    # The operator goes quiet: stop, even though the policy is still fresh.
    quiet = run_ticks(node, 1.7, 0.5, lambda t: node.handle("cmd_vel", policy, t))
    assert quiet[-1][1].stopped and node.counters.get("watchdog_stops") == 1
    node.handle("control", encode(Control(2.2, "auto")), 2.2)
    assert run_ticks(node, 2.2, 0.1, both)[-1][1].wheel.source == "policy"


def test_the_acceleration_limit_steps_once_per_command_as_in_training():
    """A command that wakes the node 2 ms after a tick, from rest, is limited over the
    command's period (as the 10 Hz training loop does), not over the 2 ms: clipped per
    component over 2 ms, (0.109, 0, 0.003) became (0.002, 0, 0.002), a 1 m radius that
    the selector reads as RM (the demo's live start, traced), and the robot locked in RM."""
    node = FuzzyNode(default_robot(), DEADLINE, RATE)  # the service's default settings
    node.tick(0.0, 0.0)  # no command yet: protective stop
    cmd = CmdVel(0.002, 0.109, 0.0, 0.003)
    node.handle("cmd_vel", encode(cmd), received=0.002)
    first = node.tick(0.002, 0.002)  # woken by the command
    assert first.mode.mode == "SM" and first.mode.memberships["RM"] == 0.0
    want = node.controller.twist
    assert want == pytest.approx((min(0.109, 0.1), 0.0, 0.003))  # one 0.1 s step of 1 m/s^2
    for t in (0.02, 0.04, 0.06):  # the same command on the next ticks: held, not advanced
        out = node.tick(t, t)
        assert out.mode.mode == "SM" and node.controller.twist == want
    node.handle("cmd_vel", encode(CmdVel(0.1, 0.3, 0.0, 0.0)), received=0.1)
    node.tick(0.1, 0.1)  # the next command advances by the 98 ms since the last one
    assert node.controller.twist[0] == pytest.approx(0.1 + 0.098)


def test_node_uses_fresh_measured_wheel_angles(node):
    rm = encode(CmdVel(0.0, 0.0, 0.0, 0.2))
    aligned = (-1.1, 1.1, 1.1, -1.1)  # close to the RM shape
    node.handle("wheel_state", encode(WheelState(0.0, aligned, (0.0,) * 4)), 0.0)
    node.handle("cmd_vel", rm, 0.0)
    out = node.tick(0.0, 0.0).wheel
    assert out.mode == "RM" and max(map(abs, out.speed)) > 0.1  # no wait for alignment


# ---- the service on a real router ------------------------------------------------------
_robot_ids = itertools.count()


class Harness:
    """One fuzzy service in a thread, and the test's side of its robot's keys."""

    def __init__(self, session, endpoint: str, *args: str):
        self.session = session
        self.robot = f"t{next(_robot_ids)}"
        self.stop_event = threading.Event()
        self.rc: list[int] = []
        argv = ["--robot-id", self.robot, "--connect", endpoint, "--log-level", "ERROR", *args]
        self.thread = threading.Thread(target=lambda: self.rc.append(service.main(argv, self.stop_event)),
                                       name=f"fuzzy-{self.robot}", daemon=True)
        self._lock = threading.Lock()
        self.wheel: list[tuple[float, WheelCmd]] = []
        self.mode: list[tuple[float, ModeMsg]] = []
        self._streams: dict[str, bytes] = {}
        self._handles = [
            session.declare_subscriber(msgs.key(self.robot, "wheel_cmd"),
                                       lambda s: self._record(self.wheel, WheelCmd, s)),
            session.declare_subscriber(msgs.key(self.robot, "mode"),
                                       lambda s: self._record(self.mode, ModeMsg, s)),
        ]
        # BLOCK: the test's own sends are never dropped in Zenoh's queues, so a missing
        # answer is the service's doing.
        block = zenoh.CongestionControl.BLOCK
        self.pub = {t: session.declare_publisher(msgs.key(self.robot, t), congestion_control=block)
                    for t in ("cmd_vel", "teleop", "control")}
        self._pump_stop = threading.Event()
        self._pump = threading.Thread(target=self._pump_loop, daemon=True)

    def _record(self, into: list, cls: type, sample) -> None:
        msg = msgs.decode(cls, sample.payload.to_bytes())
        with self._lock:
            into.append((time.monotonic(), msg))

    def start(self) -> "Harness":
        self.thread.start()
        self._pump.start()
        deadline = time.monotonic() + 10.0
        while not self.alive():
            assert time.monotonic() < deadline, "the fuzzy service never declared its liveliness token"
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self._pump_stop.set()
        self.stop_event.set()
        self.thread.join(10.0)
        assert not self.thread.is_alive(), "the fuzzy service did not stop"
        self._pump.join(2.0)

    def alive(self) -> bool:
        replies = self.session.liveliness().get(msgs.alive_key("fuzzy", self.robot), timeout=0.5)
        return any(r.ok is not None for r in replies)

    # ---- inputs --------------------------------------------------------------------
    def put(self, topic: str, payload: bytes | msgs.Message) -> float:
        """Publish once; return the monotonic time just before (the service receives it later)."""
        t = time.monotonic()
        self.pub[topic].put(payload if isinstance(payload, bytes) else encode(payload))
        return t

    def stream(self, topic: str, msg: msgs.Message | None) -> None:
        """Publish ``msg`` on ``topic`` at 20 Hz from now on, stamped anew each time as a
        live sender does (the service drops a command that arrives old); None: stop."""
        with self._lock:
            if msg is None:
                self._streams.pop(topic, None)
            else:
                self._streams[topic] = msg
        if msg is not None:
            self.put(topic, dataclasses.replace(msg, stamp=time.time()))

    def _pump_loop(self) -> None:
        while not self._pump_stop.wait(0.05):
            with self._lock:
                streams = list(self._streams.items())
            for topic, msg in streams:
                self.pub[topic].put(encode(dataclasses.replace(msg, stamp=time.time())))

    # ---- outputs -------------------------------------------------------------------
    def wait_wheel(self, pred: Callable[[WheelCmd], bool], timeout: float = 5.0, after: float = 0.0):
        """The first (time, WheelCmd) received after ``after`` that satisfies ``pred``."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            with self._lock:
                batch = self.wheel[seen:]
            seen += len(batch)
            for t, w in batch:
                if t > after and pred(w):
                    return t, w
            time.sleep(0.01)
        last = self.wheel[-1][1] if self.wheel else None
        raise AssertionError(f"no matching wheel_cmd within {timeout} s; last: {last}")

    def wheels_since(self, t0: float) -> list[WheelCmd]:
        with self._lock:
            return [w for t, w in self.wheel if t > t0]

    def status(self) -> Status:
        replies = list(self.session.get(msgs.status_key(self.robot, "fuzzy"), timeout=2.0))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        return msgs.decode(Status, replies[0].ok.payload.to_bytes())


@pytest.fixture
def fuzzy(zenoh_router, zenoh_client):
    """Start a fuzzy service (extra CLI args optional) for a fresh robot id; stopped after."""
    started: list[Harness] = []

    def start(*args: str) -> Harness:
        h = Harness(zenoh_client, zenoh_router, *args).start()
        started.append(h)
        return h

    yield start
    for h in started:
        h.stop()
        assert h.rc == [0]


def moving(w: WheelCmd) -> bool:
    return max(map(abs, w.speed)) > 1e-3


def test_vx_only_drives_in_sm(fuzzy):
    f = fuzzy()
    f.stream("cmd_vel", CmdVel(time.time(), 0.5, 0.0, 0.0))
    _, w = f.wait_wheel(moving)
    assert w.mode == "SM" and w.source == "policy"
    assert max(map(abs, w.speed)) < 0.5  # the acceleration ramp starts it gently ...
    _, w = f.wait_wheel(lambda w: min(map(abs, w.speed)) > 0.5 - 1e-6, timeout=3.0)  # ... to full speed
    # (the same 1e-6 as the wait: the wall-clock ramp may end a hair below 0.5 on its last tick)
    assert w.speed == pytest.approx((0.5,) * 4, abs=1e-6) and w.steer == pytest.approx((0.0,) * 4)
    with f._lock:
        modes = [m for _, m in f.mode]
    assert modes[-1].mode == "SM" and max(modes[-1].memberships, key=modes[-1].memberships.get) == "SM"


def test_wz_only_drives_in_rm_after_the_wheels_align(fuzzy):
    f = fuzzy()
    t0 = f.put("cmd_vel", CmdVel(time.time(), 0.0, 0.0, 0.2))
    f.stream("cmd_vel", CmdVel(time.time(), 0.0, 0.0, 0.2))
    t_rm, first = f.wait_wheel(lambda w: w.mode == "RM", after=t0)
    # the supervisor holds the speeds back while the wheels steer: each scrubs < 2 cm/s
    assert max(map(abs, first.speed)) <= 0.05
    full = 0.2 * default_robot().spin_radius  # [m/s] rim speed of a wheel on the spin circle
    t_go, w = f.wait_wheel(lambda w: min(map(abs, w.speed)) > full - 1e-6, after=t_rm, timeout=3.0)
    assert [abs(s) for s in w.speed] == pytest.approx([full] * 4, rel=1e-6) and w.mode == "RM"
    # Steering from 0 to the RM shape takes |d| / steer_rate before full speed.
    d = abs(math.atan2(default_robot().wheelbase, default_robot().track))
    assert t_go - t_rm >= 0.5 * d / default_robot().steer_rate
    assert f.status().counters["mode_switches"] == 1


def test_watchdog_stops_within_the_deadline(fuzzy):
    f = fuzzy("--deadline-ms", "300")
    f.stream("cmd_vel", CmdVel(time.time(), 0.3, 0.2, 0.0))  # OM, wheels steered
    full = math.hypot(0.3, 0.2)  # [m/s] every wheel once the ramp has settled
    _, driving = f.wait_wheel(lambda w: w.mode == "OM" and min(map(abs, w.speed)) > full - 1e-6, timeout=3.0)
    f.stream("cmd_vel", None)
    t_last = f.put("cmd_vel", CmdVel(time.time(), 0.3, 0.2, 0.0))
    t_stop, stop = f.wait_wheel(lambda w: not moving(w), after=t_last, timeout=3.0)
    assert DEADLINE < t_stop - t_last < DEADLINE + 0.4
    assert stop.source == "watchdog" and stop.speed == (0.0,) * 4
    assert stop.steer == pytest.approx(driving.steer, abs=1e-6)  # wheel angles kept
    time.sleep(0.1)
    assert not any(moving(w) for w in f.wheels_since(t_stop))
    status = f.status()
    assert status.state == "protective_stop" and status.counters["watchdog_stops"] >= 1


def test_garbage_on_cmd_vel_is_counted_and_never_moves_a_wheel(fuzzy):
    f = fuzzy()
    t0 = time.monotonic()
    payloads = [b"", b"\x00garbage", b"\xc1\xc1", msgpack.packb([1, 2]),
                msgpack.packb({**msgpack.unpackb(encode(CmdVel(1.0, 0.5, 0.0, 0.0))), "v": 99}),
                msgpack.packb({**msgpack.unpackb(encode(CmdVel(1.0, 0.5, 0.0, 0.0))), "vx": math.nan}),
                encode(CmdVel(1.0, 50.0, 0.0, 0.0)),  # beyond the robot's limits
                encode(CmdVel(1.0, 0.5, 0.0, 0.0, "teleop"))]  # teleop on the policy key
    for p in payloads:
        f.put("cmd_vel", p)
    end = time.monotonic() + 5.0
    while (status := f.status()).counters.get("dropped", 0) < len(payloads):
        assert time.monotonic() < end, status
        time.sleep(0.05)
    c = status.counters
    assert c["dropped.garbage"] == 4 and c["dropped.version"] == 1 and c["dropped.nonfinite"] == 1
    assert c["dropped.range"] == 1 and c["dropped.source"] == 1
    assert c["dropped"] == len(payloads) and c.get("received.cmd_vel", 0) == 0
    time.sleep(0.1)
    wheels = f.wheels_since(t0)
    assert wheels and not any(moving(w) for w in wheels)
    assert all(w.source == "watchdog" for w in wheels)
    assert status.state == "protective_stop"


def test_teleop_override(fuzzy):
    f = fuzzy()
    f.stream("cmd_vel", CmdVel(time.time(), 0.5, 0.0, 0.0))
    f.stream("teleop", CmdVel(time.time(), 0.0, 0.3, 0.0, "teleop"))
    t, w = f.wait_wheel(moving)
    assert w.source == "policy"  # control starts in auto: teleop is ignored
    t = f.put("control", Control(time.time(), "teleop"))
    _, w = f.wait_wheel(lambda w: w.source == "teleop" and w.mode == "LM" and min(w.speed) > 0.3 - 1e-6,
                        after=t)
    assert w.speed == pytest.approx((0.3,) * 4) and w.steer == pytest.approx((math.pi / 2,) * 4)
    f.stream("teleop", None)  # the operator goes quiet: stop, not back to the policy
    _, w = f.wait_wheel(lambda w: w.source == "watchdog", after=time.monotonic())
    assert w.speed == (0.0,) * 4
    t = f.put("control", Control(time.time(), "auto"))
    f.wait_wheel(lambda w: w.source == "policy", after=t)
    status = f.status()
    assert status.counters["received.control"] == 2 and "control=auto" in status.detail


def test_liveliness_status_parameters_and_shutdown(fuzzy, zenoh_client):
    f = fuzzy("--deadline-ms", "250", "--rate-hz", "40", "--min-dwell", "2")
    tokens = [str(r.ok.key_expr) for r in zenoh_client.liveliness().get(msgs.alive_key("fuzzy"), timeout=1.0)
              if r.ok is not None]
    assert msgs.alive_key("fuzzy", f.robot) in tokens
    status = f.status()
    assert status.service == "fuzzy" and status.state == "protective_stop"
    wildcard = [r.ok for r in zenoh_client.get(f"swervenav/{f.robot}/status/*", timeout=2.0) if r.ok]
    assert [str(s.key_expr) for s in wildcard] == [msgs.status_key(f.robot, "fuzzy")]
    assert status.params["deadline_ms"] == 250.0 and status.params["rate_hz"] == 40.0
    assert status.params["min_dwell"] == 2.0  # reaches the controller the node drives
    assert status.params["robot_id"] == f.robot and status.counters["published.wheel_cmd"] > 0
    f.stream("cmd_vel", CmdVel(time.time(), 0.5, 0.0, 0.0))
    f.wait_wheel(moving)
    t = time.monotonic()
    f.stop()
    assert f.rc == [0]
    end = time.monotonic() + 3.0
    while f.alive():  # the router drops the token once it sees the session close
        assert time.monotonic() < end, "liveliness token still visible after the service stopped"
        time.sleep(0.05)
    time.sleep(0.05)
    last = f.wheels_since(t)[-1]
    assert last.source == "watchdog" and not moving(last)  # a last protective stop on exit


def test_cli_help_and_bad_options(capsys):
    with pytest.raises(SystemExit) as info:
        service.main(["--help"])
    assert info.value.code == 0 and "--deadline-ms" in capsys.readouterr().out
    for bad in (["--deadline-ms", "-1"], ["--rate-hz", "nan"], ["--robot-id", "a/b"],
                ["--connect", "tcp/10.0.0.1:7447"], ["--deadline-ms", "10", "--rate-hz", "50"],
                ["--mode", "client", "--listen", "tcp/127.0.0.1:0"], ["--min-dwell", "-0.5"], ["--min-dwell", "inf"]):
        with pytest.raises(SystemExit) as info:
            service.main(bad)
        assert info.value.code == 2, bad


def test_missing_robot_file_is_an_error(tmp_path, zenoh_router, capsys):
    rc = service.main(["--robot", str(tmp_path / "nope.yaml"), "--connect", zenoh_router])
    assert rc == 2 and "not found" in capsys.readouterr().err


def test_a_full_inbox_evicts_the_oldest_commands_counts_them_and_keeps_the_newest():
    config = service.FuzzyServiceConfig(robot_id="q")
    svc = service.FuzzyService(config, default_robot())

    def sample(origin: float):  # what the callback reads of a zenoh.Sample
        class Sample:
            class payload:  # noqa: N801
                @staticmethod
                def to_bytes() -> bytes:
                    return encode(CmdVel(0.0, 0.1, 0.0, 0.0, origin=origin))
        return Sample

    for i in range(service.INBOX_SIZE + 3):
        svc.on_sample("cmd_vel", sample(1.0 + i))
    assert svc.node.drops.get("queue_full") == 3
    svc.drain()
    assert svc.node.counters.get("received.cmd_vel") == service.INBOX_SIZE and len(svc.inbox) == 0
    newest = svc.node.arbiter.select(time.monotonic())
    assert newest is not None and newest.origin == service.INBOX_SIZE + 3.0


def test_estop_latches_a_stop_until_released(node):
    from services.common.msgs import EStop

    node.handle("cmd_vel", encode(CmdVel(0.0, 0.5, 0.0, 0.0)), received=0.0)
    assert not node.tick(0.02, 0.02).stopped
    node.handle("estop", encode(EStop(0.03, True, "test")), received=0.03)
    for k in range(5):  # fresh commands keep coming: the stop holds anyway
        node.handle("cmd_vel", encode(CmdVel(0.04 + k * 0.02, 0.5, 0.0, 0.0)), received=0.04 + k * 0.02)
        out = node.tick(0.04 + k * 0.02, 0.04 + k * 0.02)
        assert out.stopped and out.wheel.speed == (0.0,) * 4
    node.handle("control", encode(Control(0.2, "auto")), received=0.2)
    assert node.tick(0.2, 0.2).stopped  # switching control does not release it
    node.handle("estop", encode(EStop(0.21, False, "")), received=0.21)
    node.handle("cmd_vel", encode(CmdVel(0.22, 0.5, 0.0, 0.0)), received=0.22)
    assert not node.tick(0.22, 0.22).stopped
    c = node.status(0.3).counters
    assert c["estop.engaged"] == 1 and c["estop.released"] == 1


def test_a_command_is_executed_at_once_not_at_the_next_tick(fuzzy):
    """At --rate-hz 2 a tick is 500 ms away; a new cmd_vel reaches the wheels within 100 ms,
    carrying its origin (the scan it answers) on to the wheel command."""
    f = fuzzy("--rate-hz", "2", "--deadline-ms", "1000")
    ticks0, t_first = f.status().counters["ticks"], time.monotonic()  # start-up ticks are not counted below
    lags = []
    for i in range(3):
        origin = 1000.0 + i
        t0 = f.put("cmd_vel", CmdVel(time.time(), 0.3, 0.0, 0.0, origin=origin))
        t, w = f.wait_wheel(lambda w: w.origin == origin, timeout=2.0, after=t0)
        lags.append(t - t0)
        assert w.source == "policy"
        time.sleep(0.17)
    # Well within the 500 ms to the next periodic tick (a loaded machine may add 100 ms or so).
    assert max(lags) < 0.25, lags
    periodic = 2.0 * (time.monotonic() - t_first) + 1  # the 2 Hz timer's ticks meanwhile
    assert f.status().counters["ticks"] - ticks0 <= 3 + periodic + 1  # the 3 event ticks, not a faster timer


def test_a_cmd_vel_storm_is_coalesced(fuzzy):
    """2,000 commands in about 0.2 s tick the controller at most every 2 ms, and it keeps answering."""
    f = fuzzy()
    t0 = time.monotonic()
    for i in range(2000):
        f.put("cmd_vel", CmdVel(time.time(), 0.2, 0.0, 0.0, origin=1.0 + i))
    storm = time.monotonic() - t0
    f.wait_wheel(lambda w: w.origin == 2000.0, timeout=3.0)
    ticks = f.status().counters["ticks"]
    assert ticks <= (time.monotonic() - t0 + 1.0) / service.MIN_GAP, (ticks, storm)


def test_commands_held_up_in_a_stalled_link_are_dropped_whatever_the_clock_offset():
    """A link that stalls for 1 s and then delivers its queue in a burst must not replay
    the queued twists; the sender's clock may be off by any constant amount."""
    node = FuzzyNode(default_robot(), DEADLINE, RATE)
    node.handle("control", encode(Control(0.0, "teleop")), 0.0)
    skew = 1234.5  # [s] the operator's clock runs ahead of the robot's
    t = 100.0
    for _ in range(20):  # 20 Hz, 5 ms transit
        t += 0.05
        assert node.handle("teleop", encode(CmdVel(t + skew, 0.3, 0.0, 0.0, "teleop")), t + 0.005, t + 0.005)
    stall_end = t + 1.0
    for k in range(20):  # sent during the stall, all delivered when it ends
        sent = t + 0.05 * (k + 1)
        late = node.handle("teleop", encode(CmdVel(sent + skew, 0.3, 0.0, 0.0, "teleop")), stall_end, stall_end)
        assert (late is None) == (stall_end - sent > DEADLINE), (k, stall_end - sent)
    assert node.counters.get("late.teleop") == sum(stall_end - (t + 0.05 * (k + 1)) > DEADLINE for k in range(20))
    # After the burst, fresh commands drive again (the floor did not move).
    assert node.handle("teleop", encode(CmdVel(stall_end + 0.05 + skew, 0.3, 0.0, 0.0, "teleop")),
                       stall_end + 0.055, stall_end + 0.055) is not None
    # Without a wall receive time (a bare node in a tool), nothing is judged late.
    assert node.handle("teleop", encode(CmdVel(0.0, 0.3, 0.0, 0.0, "teleop")), stall_end + 0.1) is not None
