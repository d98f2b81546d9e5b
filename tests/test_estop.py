"""The e-stop holds where the wheels are driven, and survives restarts (issue 28's attacks).

Pure cores first (no bus): the latch table, the sim refusing wheel commands, the fuzzy
publishing protective stops, the policy publishing nothing. Then the real processes on
a loopback router: a sim and a fuzzy service (S1, real time) and the real dashboard.

- 143 wheel commands at 0.5 m/s injected by a foreign session do not move an
  e-stopped robot (they moved it 0.60 m when only the fuzzy held the latch);
- a fuzzy service killed (-9) while e-stopped comes back stopped, though an operator
  stream of 0.3 m/s teleop goes on and nobody repeats the e-stop (it sent non-zero
  wheel commands for 0.3 s before): it adopted the sim's latch;
- after kill -9 of the dashboard and then of the fuzzy service, the new dashboard
  reads the latch (it showed "not stopped" and accepted a goal before): goals are
  refused, only the operator token releases it;
- an e-stop engages without a token and with a broken body; a release does not;
- the dashboard's WebSocket refuses a foreign Origin (it drove the robot before).
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time

import httpx
import pytest
import viser
import websockets
from conftest import Bus, Processes, free_loopback_port, wait_for, wait_listening
from dashboard_harness import AUTH, MONITOR_AUTH, start_dashboard, stop_process
from test_services import policy_inputs

from services.common.latch import LatchTable
from services.common.msgs import CmdVel, Control, EStop, Odom, WheelCmd, WheelState, encode, key
from services.common.robot import default_robot
from services.fuzzy.node import FuzzyNode
from services.policy.service import PolicyNode, PolicyServiceConfig
from services.sim.service import SimNode, SimServiceConfig

ROBOT = default_robot()


# ---- pure cores ------------------------------------------------------------------------
def test_the_latch_table_starts_stopped_adopts_any_engaged_holder_and_releases_only_on_release():
    t = LatchTable()
    assert t.engaged("0") and t.reply("0", 1.0) is None  # starting: stopped, and silent
    assert t.adopt([("0", EStop(1.0, False)), ("0", EStop(1.0, True, "sim says")), ("1", EStop(1.0, False))]) == ["0"]
    assert t.engaged("0") and not t.engaged("1") and t.reason("0") == "sim says"
    assert t.reply("0", 2.0) == EStop(2.0, True, "sim says")
    assert not t.apply("0", EStop(3.0, True, "again"))  # no change
    assert t.apply("0", EStop(3.0, False)) and not t.engaged("0")
    assert t.engage("1", "x" * 500) and len(t.reason("1")) == 200  # a long reason is cut, never refused
    fresh = LatchTable()
    assert fresh.adopt([]) == [] and not fresh.engaged("0")  # no other holder: a fresh stack starts released


def _wheels(speed: float) -> bytes:
    return encode(WheelCmd(time.time(), (0.0,) * 4, (speed,) * 4, "SM", "policy"))


def test_the_sim_refuses_every_wheel_command_of_an_estopped_robot():
    node = SimNode(SimServiceConfig(scenario="S1"), ROBOT)
    wheel, estop = key("0", "wheel_cmd"), key("0", "estop")

    def drive(n: int) -> float:
        s0 = node.world.bodies[0].state
        for i in range(n):
            node.handle(wheel, _wheels(0.5), time.monotonic())
            node.step(time.monotonic(), time.time())
        s1 = node.world.bodies[0].state
        return math.hypot(s1.x - s0.x, s1.y - s0.y)

    try:
        assert node.handle(estop, encode(EStop(1.0, True, "test")), 0.0) is not None
        assert drive(143) < 1e-3 and node.counters.get("refused.estop") == 143
        assert node.handle(estop, b"\x93garbage", 0.0) is None  # garbage does not release it
        assert drive(10) < 1e-3
        node.handle(estop, encode(EStop(2.0, False, "released")), 0.0)
        assert drive(80) > 0.3  # the same commands drive once released (the test can fail)
        assert "estop=False" in node.status("0", 1.0, "running", {}).detail
    finally:
        node.close()


def test_a_starting_sim_refuses_wheel_commands_until_it_has_read_the_latch():
    node = SimNode(SimServiceConfig(scenario="S1"), ROBOT, latches=LatchTable())
    try:
        assert node.handle(key("0", "wheel_cmd"), _wheels(0.5), time.monotonic()) is None
        assert node.counters.get("refused.estop") == 1
        node.latches.adopt([])
        assert node.handle(key("0", "wheel_cmd"), _wheels(0.5), time.monotonic()) is not None
    finally:
        node.close()


def test_the_fuzzy_node_publishes_only_protective_stops_while_the_latch_holds():
    node = FuzzyNode(ROBOT, 0.3, 50.0, latches=LatchTable())  # as the service starts it
    node.handle("control", encode(Control(0.0, "teleop")), 0.0)
    t = 0.0
    for _ in range(20):
        t += 0.02
        node.handle("teleop", encode(CmdVel(t, 0.3, 0.0, 0.0, "teleop")), t)
        out = node.tick(t, t)
        assert out.stopped and max(map(abs, out.wheel.speed)) == 0.0 and out.wheel.source == "watchdog"
    node.latches.adopt([])
    for _ in range(30):
        t += 0.02
        node.handle("teleop", encode(CmdVel(t, 0.3, 0.0, 0.0, "teleop")), t)
        out = node.tick(t, t)
    assert not out.stopped and max(map(abs, out.wheel.speed)) > 0.05  # released: the stream drives


def test_the_policy_sends_no_command_while_the_robot_is_estopped():
    node = PolicyNode(PolicyServiceConfig(method="dwa"), ROBOT)
    policy_inputs(node, "0", 0.0)
    assert node.tick(0.05, 1.0)
    node.handle(key("0", "estop"), encode(EStop(1.0, True, "test")), 0.06)
    policy_inputs(node, "0", 0.1)
    assert node.tick(0.15, 1.0) == [] and node.counters.get("held.estop") == 1
    assert node.status("0", 1.0, "running", {}).state == "protective_stop"
    node.handle(key("0", "estop"), encode(EStop(2.0, False)), 0.2)
    policy_inputs(node, "0", 0.2)
    assert node.tick(0.25, 1.0)


# ---- the real processes ------------------------------------------------------------------
class Robot:
    """A router, a sim (S1, real time) and the fuzzy service of robot 0, and the test's session."""

    def __init__(self, procs: Processes):
        from services.common.bus import open_session

        self.procs = procs
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        procs.start("router", [sys.executable, "-m", "services.common.router", "--listen", self.endpoint])
        wait_listening(self.endpoint)
        self.sim = procs.service("sim", "services.sim", self.endpoint, "--scenario", "S1")
        self.fuzzy = self.start_fuzzy()
        self.session = open_session(mode="client", connect=(self.endpoint,))
        self.bus = Bus(self.session)
        for t, cls in (("odom", Odom), ("wheel_cmd", WheelCmd), ("wheel_state", WheelState)):
            self.bus.watch(key("0", t), cls)
        wait_for(lambda: {"sim/0", "fuzzy/0"} <= self.bus.alive(), 40.0, "the sim's and the fuzzy's tokens")

    def start_fuzzy(self):
        return self.procs.service("fuzzy", "services.fuzzy", self.endpoint)

    def pose(self) -> tuple[float, float]:
        o = wait_for(lambda: self.bus.get(key("0", "odom")), 10.0, "odometry")
        return o.x, o.y

    def latch(self, service: str) -> bool:
        return "estop=True" in self.bus.status(service).detail

    def estop(self, engaged: bool) -> None:
        self.bus.put(key("0", "estop"), EStop(time.time(), engaged, "test" if engaged else "released"))
        wait_for(lambda: self.latch("sim") == engaged and self.latch("fuzzy") == engaged, 10.0,
                 f"the latch {'engaged' if engaged else 'released'} in sim and fuzzy")


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    procs = Processes(tmp_path_factory.mktemp("estop"))
    r = None
    try:
        r = Robot(procs)
        yield r
    finally:
        if r is not None:
            r.session.close()
        procs.stop()


class Teleop:
    """An operator stream: Control(teleop) and a teleop twist at 20 Hz, in a thread."""

    def __init__(self, bus: Bus, vx: float = 0.3):
        self.bus, self.vx = bus, vx
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.bus.put(key("0", "control"), Control(time.time(), "teleop"))
            self.bus.put(key("0", "teleop"), CmdVel(time.time(), self.vx, 0.0, 0.0, "teleop"))

    def __enter__(self) -> "Teleop":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)


slow = pytest.mark.slow


@slow
def test_wheel_commands_from_another_session_do_not_move_an_estopped_robot(robot):
    robot.estop(True)
    x0 = robot.pose()
    sent = 0
    for _ in range(143):  # the attack: 143 wheel commands at 0.5 m/s from a foreign session
        robot.bus.put(key("0", "wheel_cmd"), WheelCmd(time.time(), (0.0,) * 4, (0.5,) * 4, "SM", "policy"))
        sent += 1
        time.sleep(0.02)
    time.sleep(0.3)
    moved = math.dist(x0, robot.pose())
    refused = robot.bus.status("sim").counters.get("refused.estop", 0)
    print(f"injected {sent} wheel commands at 0.5 m/s: moved {moved * 1e3:.1f} mm, sim refused {refused}")
    assert moved < 0.01 and refused >= sent
    robot.estop(False)


@slow
def test_a_fuzzy_service_killed_while_estopped_comes_back_stopped(robot):
    with Teleop(robot.bus):
        wait_for(lambda: (w := robot.bus.get(key("0", "wheel_cmd"))) and max(map(abs, w.speed)) > 0.1, 15.0,
                 "the teleop stream to drive")
        robot.estop(True)  # once: nobody repeats it below
        time.sleep(0.5)
        robot.fuzzy.kill()
        robot.fuzzy.wait(5)
        t_kill = time.monotonic()
        robot.fuzzy = robot.start_fuzzy()
        wait_for(lambda: robot.bus.since(key("0", "wheel_cmd"), t_kill), 30.0, "the new fuzzy's wheel commands")
        x0 = robot.pose()
        time.sleep(2.0)
        cmds = robot.bus.since(key("0", "wheel_cmd"), t_kill)
        moving = [c for c in cmds if max(map(abs, c.speed)) > 1e-6]
        print(f"restarted fuzzy: {len(cmds)} wheel commands, {len(moving)} non-zero, while teleop streams 0.3 m/s")
        assert cmds and not moving, "the restarted fuzzy drove an e-stopped robot"
        assert robot.latch("fuzzy") and math.dist(x0, robot.pose()) < 0.01
        robot.estop(False)  # the same stream drives again once released: the check above can fail
        wait_for(lambda: (w := robot.bus.get(key("0", "wheel_cmd"))) and max(map(abs, w.speed)) > 0.1, 15.0,
                 "the stream to drive after the release")


@slow
def test_a_restarted_dashboard_reads_the_latch_and_only_the_operator_releases_it(robot, tmp_path):
    dash, api, ui = start_dashboard(robot.endpoint, tmp_path, robots=1)
    try:
        # An e-stop engages with no token and a body the API cannot read.
        r = httpx.post(f"{api}/robots/0/estop", content=b"{not json", timeout=5.0,
                       headers={"Content-Type": "application/json"})
        assert r.status_code == 202, r.text
        wait_for(lambda: robot.latch("sim") and robot.latch("fuzzy"), 10.0, "the latch in sim and fuzzy")
        dash.kill()
        dash.wait(5)
        robot.fuzzy.kill()
        robot.fuzzy.wait(5)
        robot.fuzzy = robot.start_fuzzy()
        wait_for(lambda: "fuzzy/0" in robot.bus.alive(), 30.0, "the new fuzzy")
        assert robot.latch("fuzzy")  # adopted from the sim: no dashboard repeated it
        dash, api, ui = start_dashboard(robot.endpoint, tmp_path, robots=1)
        status = httpx.get(f"{api}/robots/0", timeout=5.0).json()
        assert status["operator"]["estop"] is True, status["operator"]  # read on the bus, at the start
        wait_for(lambda: httpx.get(f"{api}/robots/0", timeout=5.0).json()["estop"], 10.0, "the bus's latch shown")
        goal = httpx.post(f"{api}/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=AUTH, timeout=5.0)
        assert goal.status_code == 409, goal.text
        assert httpx.post(f"{api}/robots/0/release", timeout=5.0).status_code == 401
        assert httpx.post(f"{api}/robots/0/release", headers=MONITOR_AUTH, timeout=5.0).status_code == 403
        assert robot.latch("sim") and robot.latch("fuzzy")
        assert httpx.post(f"{api}/robots/0/release", headers=AUTH, timeout=5.0).status_code == 202
        wait_for(lambda: not robot.latch("sim") and not robot.latch("fuzzy"), 10.0, "the release in sim and fuzzy")
    finally:
        stop_process(dash)


@slow
def test_the_dashboard_websocket_refuses_a_foreign_origin(robot, tmp_path):
    dash, api, ui = start_dashboard(robot.endpoint, tmp_path, robots=1)
    port = int(ui.rsplit(":", 1)[1])

    async def handshake(origin: str | None) -> str:
        headers = {"Origin": origin} if origin else {}
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", additional_headers=headers, open_timeout=10,
                                          subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")]):
                return "open"
        except websockets.InvalidStatus as exc:
            return f"refused {exc.response.status_code}"

    try:
        assert asyncio.run(handshake("http://evil.example.com")) == "refused 403"
        assert asyncio.run(handshake(f"http://localhost:{port + 1}")) == "refused 403"  # another local page
        assert asyncio.run(handshake(f"http://127.0.0.1:{port}")) == "open"  # its own page
        assert asyncio.run(handshake(f"http://localhost:{port}")) == "open"
    finally:
        stop_process(dash)
