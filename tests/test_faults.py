"""Faults injected into the real stack: a router process, sim, fuzzy, planner and policy
processes on a free loopback port, robot 0 driving up and down S1's north corridor.

- a stalled policy (SIGSTOP: inference stalled beyond the deadline) -> the fuzzy
  watchdog stops the wheels, the others stay responsive, driving resumes on SIGCONT;
- a stuck sim clock (SIGSTOP on the sim) -> no fresh scan, so the policy commands
  nothing, and the fuzzy service holds its protective stop, so all the sim finds queued
  when it wakes are zero-speed stops; then driving resumes;
- a 10 kHz storm on cmd_vel for 2 s (half of it invalid) -> every invalid sample is
  dropped and counted, the fuzzy service keeps answering its status and its tick rate
  stays bounded, and the policy drives again once the storm ends;
- mutated payloads on every subscribed key through the router -> no service dies;
- kill -9 of the router -> the services live on and retry, the robot stops, and
  everything reconnects and drives again when a router is back on the same port.

(Kill -9 of each service under the launcher: tests/test_launcher.py.)
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time

import msgpack
import pytest
from conftest import Bus, Processes, free_loopback_port, wait_for, wait_listening
from fuzz_corpus import payloads

from services.common import msgs
from services.common.msgs import CmdVel, Goal, Odom, Progress, WheelCmd, WheelState, encode, key
from services.launcher import Stack

pytestmark = pytest.mark.slow

RATE = 2.0  # sim speed
DEADLINE = 0.3  # [s] fuzzy and sim watchdogs, the policy's staleness limit (defaults)
LEGS = ((3.0, 17.0), (8.5, 17.0))  # a straight, open stretch of S1's north corridor
SERVICES = ("sim", "fuzzy", "planner", "policy")


class FaultStack:
    """The processes, the test's bus session, and the goal robot 0 is driving to."""

    def __init__(self, procs: Processes, endpoint: str):
        self.procs = procs
        self.endpoint = endpoint
        self.router = None
        self.bus: Bus | None = None
        self.session = None
        self.goal_id = 10
        self.proc: dict[str, object] = {}

    def start_router(self) -> None:
        self.router = self.procs.start("router", [sys.executable, "-m", "services.common.router",
                                                  "--listen", self.endpoint])

    def start(self) -> None:
        from services.common.bus import open_session

        self.start_router()
        wait_listening(self.endpoint)
        r = str(RATE)
        self.proc["sim"] = self.procs.service("sim", "services.sim", self.endpoint, "--scenario", "S1", "--rate", r)
        self.proc["fuzzy"] = self.procs.service("fuzzy", "services.fuzzy", self.endpoint, "--time-scale", r)
        self.proc["planner"] = self.procs.service("planner", "services.planner", self.endpoint, "--scenario", "S1",
                                                  "--rate", r)
        self.proc["policy"] = self.procs.service("policy", "services.policy", self.endpoint, "--method", "dwa",
                                                 "--rate", r)
        self.session = open_session(mode="client", connect=(self.endpoint,))
        self.bus = Bus(self.session)
        for t, cls in (("progress", Progress), ("odom", Odom), ("wheel_state", WheelState),
                       ("wheel_cmd", WheelCmd)):
            self.bus.watch(key("0", t), cls)
        wait_for(lambda: {f"{s}/0" for s in SERVICES} <= self.bus.alive(), 40.0, "every service's token")

    def all_alive(self) -> bool:
        return all(p.poll() is None for p in self.proc.values())

    def speed_since(self, t0: float) -> list[tuple[float, float]]:
        """(monotonic receive time, max |rim speed|) of the wheel states since ``t0``."""
        with self.bus._lock:
            return [(t, max(map(abs, w.speed))) for t, w in self.bus.history.get(key("0", "wheel_state"), [])
                    if t > t0]

    def moving(self, since: float | None = None) -> bool:
        recent = self.speed_since(since if since is not None else time.monotonic() - 0.3)
        return bool(recent) and recent[-1][1] > 0.1

    def drive(self) -> None:
        """Send the next leg as a new goal and wait until robot 0 is moving."""
        o = self.bus.get(key("0", "odom"))
        far = max(LEGS, key=lambda g: math.dist(g, (o.x, o.y)) if o else 0.0)
        self.goal_id += 1
        gid = self.goal_id
        self.bus.put(key("0", "goal"), Goal(time.time(), *far, gid))
        wait_for(lambda: (p := self.bus.get(key("0", "progress"))) is not None and p.goal_id == gid, 10.0,
                 "the planner to take the goal")
        wait_for(self.moving, 20.0, "robot 0 to drive")

    def stopped_within(self, t0: float, limit: float) -> float:
        t = wait_for(lambda: next((t for t, s in self.speed_since(t0) if s < 0.02), None), limit + 5.0,
                     "the wheels to stop")
        assert t - t0 < limit, f"the wheels stopped {t - t0:.2f} s after the fault (limit {limit:.2f} s)"
        return t - t0

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


@pytest.fixture(scope="module")
def fault_stack(tmp_path_factory):
    procs = Processes(tmp_path_factory.mktemp("faults"))
    stack = FaultStack(procs, f"tcp/127.0.0.1:{free_loopback_port()}")
    try:
        stack.start()
        yield stack
    finally:
        stack.close()
        procs.stop()


def test_a_stalled_policy_stops_the_robot_and_driving_resumes(fault_stack):
    s = fault_stack
    s.drive()
    t0 = time.monotonic()
    os.kill(s.proc["policy"].pid, signal.SIGSTOP)
    try:
        took = s.stopped_within(t0, DEADLINE + 0.45)
        fuzzy = s.bus.status("fuzzy")  # the others answer while the policy hangs
        assert fuzzy.state == "protective_stop" and s.bus.status("sim").state == "running"
    finally:
        os.kill(s.proc["policy"].pid, signal.SIGCONT)
    t1 = time.monotonic()
    wait_for(lambda: s.moving(t1), 10.0, "robot 0 to drive again")
    assert s.all_alive()
    print(f"stalled policy: wheels stopped {took:.2f} s after SIGSTOP")


def test_a_stuck_sim_clock_gets_no_commands_and_no_stale_command_is_applied(fault_stack):
    s = fault_stack
    s.drive()
    os.kill(s.proc["sim"].pid, signal.SIGSTOP)  # no scans, no odometry
    t_freeze = time.monotonic()
    try:
        time.sleep(DEADLINE + 0.2)
        during = s.bus.status("policy").counters.get("commands", 0)
        time.sleep(1.0)
        policy, fuzzy = s.bus.status("policy"), s.bus.status("fuzzy")
    finally:
        t_wake = time.monotonic()
        os.kill(s.proc["sim"].pid, signal.SIGCONT)
    assert policy.counters.get("commands", 0) == during  # nothing to answer, nothing commanded
    assert fuzzy.state == "protective_stop"
    # What waits for the sim when it wakes: protective stops only, no stale driving command.
    queued = [m for t, m in s.bus.history[key("0", "wheel_cmd")] if t_freeze + DEADLINE + 0.15 < t < t_wake]
    assert queued and all(m.source == "watchdog" and max(map(abs, m.speed)) == 0.0 for m in queued)
    t1 = time.monotonic()
    wait_for(lambda: s.moving(t1), 10.0, "robot 0 to drive again")
    assert s.all_alive()


def test_a_cmd_vel_storm_is_dropped_counted_and_survived(fault_stack):
    s = fault_stack
    s.drive()
    before = s.bus.status("fuzzy").counters
    import zenoh

    # BLOCK: Zenoh itself must not shed the storm (under a loaded CI run its default, drop,
    # lost 5-8 % on the way), so that what is counted is what reached the fuzzy service
    pub = s.session.declare_publisher(key("0", "cmd_vel"), congestion_control=zenoh.CongestionControl.BLOCK)
    bad = msgpack.packb({**CmdVel(1.0, 0.0, 0.0, 0.0).to_wire(), "vx": math.nan})
    good = encode(CmdVel(time.time(), 0.0, 0.0, 0.0))
    sent_bad = sent = 0
    t0 = time.monotonic()
    answered_during = []
    next_status = t0 + 0.5
    period = 1e-4  # 10 kHz
    t_next = t0
    while time.monotonic() - t0 < 2.0:
        pub.put(bad if sent % 2 else good)
        sent_bad += sent % 2
        sent += 1
        t_next += period
        if time.monotonic() > next_status:  # the service answers queries mid-storm
            q0 = time.monotonic()
            s.bus.status("fuzzy")
            answered_during.append(time.monotonic() - q0)
            next_status = time.monotonic() + 0.5
        while time.monotonic() < t_next:
            pass
    storm = time.monotonic() - t0
    t_end = time.monotonic()
    after = wait_for(lambda: (c := s.bus.status("fuzzy").counters).get("dropped.nonfinite", 0)
                     - before.get("dropped.nonfinite", 0) + c.get("dropped.queue_full", 0)
                     - before.get("dropped.queue_full", 0) >= sent_bad * 0.99 and c, 10.0,
                     "the fuzzy service to count the invalid commands")
    nonfinite = after.get("dropped.nonfinite", 0) - before.get("dropped.nonfinite", 0)
    full = after.get("dropped.queue_full", 0) - before.get("dropped.queue_full", 0)
    received = after.get("received.cmd_vel", 0) - before.get("received.cmd_vel", 0)
    assert nonfinite <= sent_bad and nonfinite + full <= sent  # nothing counted twice or invented
    # Every sample that reached the service is accounted for: taken, dropped as NaN, or dropped on a
    # full inbox (the policy's own commands count as received too; Zenoh itself may shed a few).
    assert 0.95 * sent <= received + nonfinite + full <= sent + 100
    ticks = after["ticks"] - before["ticks"]
    assert ticks < (time.monotonic() - t0) * 600  # event ticks are coalesced (<= 500 Hz + the 50 Hz timer)
    assert answered_during and max(answered_during) < 1.0
    assert s.all_alive()
    print(f"storm: {sent} cmd_vel in {storm:.2f} s ({sent / storm:.0f}/s), {received} taken, {nonfinite} NaN dropped, "
          f"{full} dropped on a full inbox, {ticks} ticks, status in {max(answered_during) * 1e3:.0f} ms")
    # The storm's zero twists drove (they were valid); the policy's commands take over again.
    wait_for(lambda: s.moving(t_end), 10.0, "robot 0 to drive after the storm")


def test_mutated_payloads_on_every_key_through_the_router_are_survived(fault_stack):
    s = fault_stack
    graph = Stack.load()
    before = {name: s.bus.status(name).counters.get("dropped", 0) for name in SERVICES}
    topics = sorted({t for name in SERVICES for t in graph.services[name].subscribes} - {"reset"})
    for topic in topics:
        k = msgs.WORLD_OBSTACLES if topic == "obstacles" else key("0", topic)
        pub = s.session.declare_publisher(k)
        for i, p in enumerate(payloads(topic, 300, seed=3)):
            pub.put(p)
            if i % 50 == 0:
                time.sleep(0.005)
    time.sleep(1.0)
    assert s.all_alive()
    after = {name: s.bus.status(name).counters.get("dropped", 0) for name in SERVICES}
    assert all(after[n] > before[n] for n in SERVICES), (before, after)
    s.drive()  # and the stack still drives


def test_a_killed_router_stops_the_robot_and_everything_reconnects(fault_stack):
    s = fault_stack
    s.drive()
    o = s.bus.get(key("0", "odom"))
    sim_stops = s.bus.status("sim").counters.get("watchdog_stops", 0)
    s.router.kill()
    s.router.wait(5)
    time.sleep(3.0)  # 6 s of sim time: a robot still driving would cover about 3 m
    assert s.all_alive(), "a service died with the router"
    s.start_router()
    t1 = time.monotonic()
    first = wait_for(lambda: next((m for m in s.bus.since(key("0", "odom"), t1)), None), 20.0,
                     "odometry through the new router")
    reconnect = time.monotonic() - t1
    # At most the deadline's worth of driving (0.6 m/s x 0.3 s sim) plus braking happened in the dark.
    assert math.dist((o.x, o.y), (first.x, first.y)) < 0.5
    wait_for(lambda: {f"{n}/0" for n in SERVICES} <= s.bus.alive(), 20.0, "every token again")
    assert s.bus.status("sim").counters["watchdog_stops"] > sim_stops
    s.drive()
    print(f"router restart: odometry back after {reconnect:.1f} s")
