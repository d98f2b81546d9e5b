"""Test harness of the dashboard (tests/test_api.py, tests/test_dashboard_browser.py).

- :func:`start_dashboard`: a real ``python -m dashboard`` process on free loopback ports;
- :class:`Recorder`: every decoded message on a key expression;
- :class:`FakeStack`: a small stand-in for the sim, planner and policy services around
  the REAL fuzzy service, for when the real stack is not wanted (fast, 2 cores). It runs ``services.fuzzy.service`` in a
thread (so teleop, control and e-stop really go through the fuzzy controller) and,
in its own loop at ``rate`` Hz, for one robot:

- integrates the fuzzy ``wheel_cmd`` with the forward kinematics into a pose and
  publishes ``odom``, ``wheel_state``, a 36-beam ``scan`` and its hit ``points`` cast
  against the scenario;
- on a ``goal``: plans with :class:`GlobalPlanner` (``path``), follows it with a
  proportional controller (``cmd_vel``, source policy) and publishes the ``waypoint``;
- publishes ``swervenav/world/obstacles`` once a second and holds liveliness tokens
  ``swervenav/alive/<sim|planner|policy>/<robot>``.

All its messages are valid (constructed by ``services.common.msgs``), with wall-clock
stamps; nothing here leaves the loopback endpoint it is given.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from services.common import kinematics, msgs
from services.common.bus import open_session
from services.common.msgs import CmdVel, Goal, Obstacles, Odom, Scan, ScanPoints, Waypoint, WheelCmd, WheelState, encode
from services.common.msgs import Path as PathMsg
from services.common.robot import default_robot
from services.planner.astar import GlobalPlanner, PlanningError
from services.sim.scenario import load_scenario

from conftest import free_loopback_port

RANGE_MAX = 8.0  # [m]
ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-operator-token-0123456789"  # the operator's (dashboard/auth.py: >= 24 characters)
MONITOR_TOKEN = "test-monitor-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MONITOR_AUTH = {"Authorization": f"Bearer {MONITOR_TOKEN}"}


class Recorder:
    """Decoded messages on a key expression, as they arrive (Zenoh's thread appends)."""

    def __init__(self, session, key_expr: str):
        self.items: list[tuple[str, msgs.Message]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        try:
            msg = msgs.decode_any(sample.payload.to_bytes())
        except msgs.BadMessage:
            return
        with self.lock:
            self.items.append((str(sample.key_expr), msg))

    def of(self, key_expr: str, cls: type | None = None) -> list:
        with self.lock:
            return [m for k, m in self.items if k == key_expr and (cls is None or isinstance(m, cls))]

    def clear(self) -> None:
        with self.lock:
            self.items.clear()

    def close(self) -> None:
        self.sub.undeclare()


def wait_for(pred: Callable[[], object], timeout: float = 5.0, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"condition not met within {timeout} s")


def start_dashboard(endpoint: str, tmp: Path, robots: int = 3, extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, str, str]:
    """``python -m dashboard`` on free ports; returns (process, api url, ui url) once ready.

    Its tokens (TOKEN, MONITOR_TOKEN) are in ``tmp/api-token`` (0600), as a user's would be."""
    from dashboard.auth import Credentials

    port, api_port = free_loopback_port(), free_loopback_port()
    Credentials(TOKEN, MONITOR_TOKEN).save(tmp / "api-token")
    log = open(tmp / "dashboard.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "dashboard", "--connect", endpoint, "--scenario", "S1", "--robots", str(robots),
         "--host", "127.0.0.1", "--port", str(port), "--api-port", str(api_port),
         "--token-file", str(tmp / "api-token"), "--log-level", "WARNING", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 30.0
    ui = api = None
    while time.monotonic() < deadline and proc.poll() is None:
        line = proc.stdout.readline()
        if line.startswith("dashboard ready:"):
            fields = dict(f.split("=", 1) for f in line.split()[2:])
            ui, api = fields["ui"], fields["api"]
            break
    if api is None:
        proc.kill()
        raise RuntimeError(f"dashboard did not start: {(tmp / 'dashboard.log').read_text()[-2000:]}")
    threading.Thread(target=lambda: proc.stdout.read(), daemon=True).start()  # keep the pipe drained
    return proc, api, ui



def stop_process(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)




def cast_scan(segments: np.ndarray, circles: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """36 ranges [m] (beam i at 10 i deg from the heading) against segments and circles."""
    ang = yaw + np.radians(10.0 * np.arange(msgs.SCAN_BEAMS))
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (36, 2)
    best = np.full(msgs.SCAN_BEAMS, RANGE_MAX)
    if len(segments):
        p = segments[:, :2] - [x, y]  # (S, 2)
        e = segments[:, 2:] - segments[:, :2]
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (36, S)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (p[None, :, 0] * e[None, :, 1] - p[None, :, 1] * e[None, :, 0]) / den
            u = (p[None, :, 0] * d[:, None, 1] - p[None, :, 1] * d[:, None, 0]) / den
        ok = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    for cx, cy, r in circles:
        f = np.array([x - cx, y - cy])
        b = d @ f
        disc = b * b - (f @ f - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        best = np.where((disc >= 0) & (t > 0), np.minimum(best, t), best)
    return best


class FakeStack:
    """Kinematic sim + planner + policy for one robot, with the real fuzzy service (see above)."""

    def __init__(self, endpoint: str, robot_id: str = "0", scenario: str = "S1",
                 start: tuple[float, float, float] = (2.0, 1.8, 0.0), rate: float = 20.0,
                 run_fuzzy: bool = True):
        self.endpoint = endpoint
        self.robot_id = robot_id
        self.robot = default_robot()
        self.scenario = load_scenario(scenario)
        self.planner = GlobalPlanner(self.scenario, self.robot)
        self.segments = self.scenario.segments()
        self.circles = self.scenario.circles()
        self.pose = list(start)  # x [m], y [m], yaw [rad]
        self.twist = (0.0, 0.0, 0.0)
        self.period = 1.0 / rate
        self.run_fuzzy = run_fuzzy
        self.lock = threading.Lock()
        self.wheel: WheelCmd | None = None
        self.wheel_t = -math.inf
        self.goal: Goal | None = None
        self.path: np.ndarray | None = None
        self.wp_index = 0
        self.received: dict[str, int] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ---- callbacks (Zenoh's threads) ------------------------------------------------
    def _on_wheel(self, sample: zenoh.Sample) -> None:
        try:
            msg = msgs.decode(WheelCmd, sample.payload.to_bytes())
        except msgs.BadMessage:
            return
        with self.lock:
            self.wheel, self.wheel_t = msg, time.monotonic()
            self.received["wheel_cmd"] = self.received.get("wheel_cmd", 0) + 1

    def _on_goal(self, sample: zenoh.Sample) -> None:
        try:
            goal = msgs.decode(Goal, sample.payload.to_bytes())
        except msgs.BadMessage:
            return
        with self.lock:
            self.goal, self.path, self.wp_index = goal, None, 0
            self.received["goal"] = self.received.get("goal", 0) + 1

    def _on_cancel(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.goal, self.path = None, None

    # ---- lifecycle ------------------------------------------------------------------
    def __enter__(self) -> "FakeStack":
        self.session = open_session(mode="client", connect=(self.endpoint,))
        s, rid = self.session, self.robot_id
        self.pubs = {t: s.declare_publisher(msgs.key(rid, t))
                     for t in ("odom", "wheel_state", "scan", "points", "path", "waypoint", "cmd_vel")}
        self.pubs["obstacles"] = s.declare_publisher(msgs.WORLD_OBSTACLES)
        self.handles = [
            s.declare_subscriber(msgs.key(rid, "wheel_cmd"), self._on_wheel),
            s.declare_subscriber(msgs.key(rid, "goal"), self._on_goal),
            s.declare_subscriber(msgs.key(rid, "cancel"), self._on_cancel),
        ]
        self.handles += [s.liveliness().declare_token(msgs.alive_key(n, rid)) for n in ("sim", "planner", "policy")]
        if self.run_fuzzy:
            from services.fuzzy import service as fuzzy

            t = threading.Thread(target=fuzzy.main, name="fake-fuzzy", daemon=True,
                                 args=(["--robot-id", rid, "--connect", self.endpoint, "--rate-hz", "25",
                                        "--log-level", "WARNING"], self._stop))
            t.start()
            self._threads.append(t)
        t = threading.Thread(target=self._loop, name="fake-stack", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.session.close()

    # ---- the loop -------------------------------------------------------------------
    def _policy(self, now_wall: float) -> None:
        """Plan on a new goal, follow the path with a P controller (cmd_vel, source policy)."""
        with self.lock:
            goal, path = self.goal, self.path
        if goal is None:
            return
        x, y, yaw = self.pose
        if path is None:
            try:
                plan = self.planner.plan((x, y), (goal.x, goal.y))
            except PlanningError:
                with self.lock:
                    self.goal = None
                return
            path = np.asarray(plan.waypoints(0.5), dtype=float)
            with self.lock:
                self.path, self.wp_index = path, 0
            self.pubs["path"].put(encode(PathMsg(now_wall, [tuple(p) for p in path], float(plan.length))))
        i = self.wp_index
        while i < len(path) - 1 and math.hypot(path[i][0] - x, path[i][1] - y) < 0.8:
            i += 1
        self.wp_index = i
        wx, wy = path[i]
        self.pubs["waypoint"].put(encode(Waypoint(now_wall, float(wx), float(wy), int(i))))
        dx, dy = wx - x, wy - y
        if i == len(path) - 1 and math.hypot(dx, dy) < 0.3:
            cmd = (0.0, 0.0, 0.0)
        else:
            bx = math.cos(yaw) * dx + math.sin(yaw) * dy
            by = -math.sin(yaw) * dx + math.cos(yaw) * dy
            heading = math.atan2(by, bx)
            r = self.robot
            vx = max(-r.vx_max, min(r.vx_max, 0.8 * bx))
            vy = max(-r.vy_max, min(r.vy_max, 0.8 * by)) if abs(heading) < 0.6 else 0.0
            wz = max(-r.wz_max, min(r.wz_max, 0.8 * heading))
            if abs(heading) > 0.6:
                vx = 0.0  # turn on the spot first
            cmd = (vx, vy, wz)
        self.pubs["cmd_vel"].put(encode(CmdVel(now_wall, *cmd, "policy")))

    def _loop(self) -> None:
        next_tick = time.monotonic()
        last_obstacles = -math.inf
        ticks = 0
        while not self._stop.is_set():
            now, wall = time.monotonic(), time.time()
            with self.lock:
                wheel = self.wheel if now - self.wheel_t < 0.5 else None
            if wheel is not None:
                vx, vy, wz = kinematics.forward(self.robot, np.asarray(wheel.steer), np.asarray(wheel.speed))
                self.twist = (float(vx), float(vy), float(wz))
            else:
                self.twist = (0.0, 0.0, 0.0)
            x, y, yaw = self.pose
            vx, vy, wz = self.twist
            dt = self.period
            x += (math.cos(yaw) * vx - math.sin(yaw) * vy) * dt
            y += (math.sin(yaw) * vx + math.cos(yaw) * vy) * dt
            yaw = math.atan2(math.sin(yaw + wz * dt), math.cos(yaw + wz * dt))
            self.pose = [x, y, yaw]
            self.pubs["odom"].put(encode(Odom(wall, x, y, yaw, vx, vy, wz)))
            if wheel is not None:
                self.pubs["wheel_state"].put(encode(WheelState(wall, wheel.steer, wheel.speed)))
            if ticks % 2 == 0:
                ranges = cast_scan(self.segments, self.circles, x, y, yaw)
                self.pubs["scan"].put(encode(Scan(wall, np.clip(ranges / RANGE_MAX, 0.0, 1.0), RANGE_MAX,
                                                  float(max(0.0, ranges.min() - 0.65)))))
                ang = np.radians(10.0 * np.arange(msgs.SCAN_BEAMS))
                hit = ranges < RANGE_MAX
                pts = np.stack([ranges[hit] * np.cos(ang[hit]), ranges[hit] * np.sin(ang[hit])], axis=1)
                self.pubs["points"].put(encode(ScanPoints(wall, pts)))
                self._policy(wall)
            if now - last_obstacles > 1.0:
                last_obstacles = now
                boxes = [(b.center[0], b.center[1], b.size[0], b.size[1], b.yaw) for b in self.scenario.boxes(True)]
                circles = [(c.center[0], c.center[1], c.radius) for c in self.scenario.cylinders()]
                self.pubs["obstacles"].put(encode(Obstacles(wall, circles, boxes)))
            ticks += 1
            next_tick += self.period
            delay = next_tick - time.monotonic()
            if delay < 0:
                next_tick = time.monotonic()
            self._stop.wait(max(0.0, delay))
