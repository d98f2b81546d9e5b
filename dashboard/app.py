"""The viser dashboard: the fleet in 3-D, live from the bus, and the operator's controls.

Scene (names are paths, as in viser's examples):

- ``/world/floor``, ``/world/grid``, ``/world/static/<name>``: the scenario's floor and
  obstacles; ``/world/dynamic/<i>``: obstacles the sim announces that the scenario file
  does not list (workers, carts), moved as they move.
- ``/robots/<id>``: the body at its pose; ``/robots/<id>/wheel_<fl|fr|rl|rr>`` at its
  real steering angle (``wheel_state``, else ``wheel_cmd``), coloured by rim speed, with
  an arrow along its rolling direction (green forward, red reverse, length ~ speed);
  ``/lidar/<id>``: scan hits (world frame, at the scan's pose); ``/robots/<id>/label``: id and mode.
- ``/trails/<id>``: the path driven, coloured by the mode at each point, fading with
  age; ``/paths/<id>``: the planned path; ``/waypoints/<id>``; ``/goals/<id>``.

GUI: the active mode as a large coloured label with the four fuzzy memberships as
bars, a time plot of vx, vy, wz, speed and mode, teleop sliders (plus keys I/M
forward/back, J/L left/right, U/O turn, K zero, space e-stop), an auto/teleop switch,
the e-stop and its release, goal by clicking on the floor, scenario and robot
selection with reset, and a status panel (services alive, message rates, drops,
latency). GUI state is shared: every browser sees the same fleet.

SAFETY:

- every browser signs in with a token (its own sign-in box, seen by it alone): the
  operator token drives, the monitor token only watches (the roles of the bus's TLS
  certificates; ``swervenav token show`` prints both). Without the operator role every
  control but the e-stop is refused;
- the E-STOP works for every browser, signed in or not: stopping is never refused;
- DEAD-MAN: the sliders and keys set the teleop *target*; the robot drives only while
  an operator holds the DRIVE button (viser sends the hold at :data:`HOLD_HZ`; each
  refresh holds the command for :data:`HOLD_REFRESH` s), and what a browser set is
  zeroed when it goes away;
- the e-stop banner and label show the latch read on the bus (the sim's, the fuzzy's,
  the policy's), not what this dashboard last sent;
- the WebSocket accepts only this dashboard's own pages (``dashboard/origin.py``).
"""

from __future__ import annotations

import html
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import viser
import viser.uplot

from services.common import msgs
from services.common.process import FixedRate
from services.common.robot import WHEELS, RobotConfig
from services.sim.scenario import SHIPPED, Scenario

from dashboard.bridge import Bridge
from dashboard.control import CommandError
from dashboard.state import MODE_COLORS, MODE_TITLES, UNKNOWN_COLOR, RobotState

log = logging.getLogger(__name__)

ROBOT_COLORS = [(59, 130, 246), (234, 179, 8), (20, 184, 166), (168, 85, 247), (239, 68, 68)]
FLOOR_COLOR = (236, 236, 232)
STATIC_COLOR = (150, 130, 110)
WALL_COLOR = (175, 175, 180)
DYNAMIC_COLOR = (234, 88, 12)
PATH_COLOR = (51, 65, 85)  # planned path: slate (the trail carries the mode colours)
ARROW_SCALE = 1.2  # [m per m/s] wheel arrow length
TELEOP_KEY_STEPS = 5  # key presses from zero to a limit
HOLD_HZ = 10.0  # [Hz] the DRIVE button's hold callbacks (viser's client repeats them)
HOLD_REFRESH = 0.5  # [s] each hold refresh drives this long: released, the robot stops within it (a
# software-rendered browser refreshes at 2-3 Hz, not the 10 Hz asked: its main thread renders)
OPERATOR_ONLY = frozenset({"goal", "cancel", "teleop", "set_control", "release", "reset"})


def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` [rad] about +z."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def floor_hit(origin, direction) -> tuple[float, float] | None:
    """Where a ray meets the floor plane z = 0, or None if it points away from it."""
    oz, dz = float(origin[2]), float(direction[2])
    if abs(dz) < 1e-9:
        return None
    t = -oz / dz
    if t <= 0:
        return None
    return float(origin[0] + t * direction[0]), float(origin[1] + t * direction[1])


LIDAR_Z = 0.45  # [m] height the LiDAR hit points are drawn at


def lidar_points(points: msgs.ScanPoints, pose: msgs.Odom) -> np.ndarray:
    """The LiDAR hit points (N, 3) [m] in the world frame, at :data:`LIDAR_Z`.

    p_w = R(yaw) p_b + (x, y) with the pose the scan was taken at (the odometry nearest
    to its stamp): drawn in the robot's frame instead, old hits would swing with every
    turn until the next scan arrives.
    """
    xy = np.asarray(points.points, dtype=np.float64).reshape(-1, 2)
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    world = xy @ np.array([[c, s], [-s, c]]) + (pose.x, pose.y)
    return np.concatenate([world, np.full((len(xy), 1), LIDAR_Z)], axis=1).astype(np.float32)


def speed_color(speed: float, vmax: float) -> tuple[int, int, int]:
    """Wheel colour: dark grey at rest to orange-red at the rim-speed limit."""
    k = max(0.0, min(1.0, abs(speed) / max(vmax, 1e-6)))
    base, hot = np.array([45, 45, 50]), np.array([249, 115, 22])
    return tuple(int(v) for v in base + k * (hot - base))  # type: ignore[return-value]


def mode_html(robot_id: str, mode: str | None, memberships: dict[str, float] | None,
              control: str, estop: bool) -> str:
    """The big mode label and the membership bars (ids for the browser test)."""
    color = MODE_COLORS.get(mode or "", UNKNOWN_COLOR)
    title = MODE_TITLES.get(mode or "", "no mode yet")
    rgb = "rgb({},{},{})".format(*color)
    banner = ("<div style='margin-top:6px;background:#dc2626;color:#fff;font:700 16px sans-serif;"
              "padding:4px;border-radius:6px;text-align:center' id='swervenav-estop'>E-STOP ENGAGED</div>"
              if estop else "")
    bars = []
    for name in msgs.MODE_NAMES:
        v = 0.0 if memberships is None else float(memberships.get(name, 0.0))
        c = "rgb({},{},{})".format(*MODE_COLORS[name])
        bars.append(
            f"<div style='display:flex;align-items:center;gap:6px;font:12px monospace;margin:2px 0'>"
            f"<span style='width:24px'>{name}</span>"
            f"<div style='flex:1;background:#e5e7eb;height:10px;border-radius:3px'>"
            f"<div class='swervenav-bar' data-mode='{name}' style='width:{100 * v:.0f}%;background:{c};"
            f"height:10px;border-radius:3px'></div></div><span style='width:34px;text-align:right'>{v:.2f}</span></div>")
    return (
        f"<div id='swervenav-mode' data-mode='{html.escape(mode or '')}' data-robot='{html.escape(robot_id)}' "
        f"style='background:{rgb};color:#fff;border-radius:8px;padding:8px 10px;text-align:center'>"
        f"<div style='font:800 40px/1.05 sans-serif;letter-spacing:2px'>{html.escape(mode or '--')}</div>"
        f"<div style='font:600 14px sans-serif'>{html.escape(title)} &middot; robot {html.escape(robot_id)} "
        f"&middot; {html.escape(control)}</div></div>{banner}<div style='margin-top:6px'>{''.join(bars)}</div>"
    )


def status_html(health: dict, robot: dict | None) -> str:
    """The status panel: services alive, their drops, message rates and latency."""
    rows = []
    seen = set()
    for s in health["services"]:
        seen.add((s["service"], s["robot"]))
        dot = "#16a34a" if s["alive"] else "#dc2626"
        dropped = s["dropped"].get("dropped", sum(v for k, v in s["dropped"].items()))
        rows.append(f"<tr><td><span style='color:{dot}'>&#9679;</span> {html.escape(s['service'])}/"
                    f"{html.escape(s['robot'])}</td><td>{html.escape(s['state'])}</td><td>{dropped}</td></tr>")
    for a in health["alive"]:
        if (a["service"], a["robot"]) not in seen:
            rows.append(f"<tr><td><span style='color:#16a34a'>&#9679;</span> {html.escape(a['service'])}/"
                        f"{html.escape(a['robot'])}</td><td>alive</td><td>-</td></tr>")
    if not rows:
        rows.append("<tr><td colspan='3'>no service alive on the bus</td></tr>")
    rates = ""
    if robot is not None:
        cells = []
        for topic, hz in robot.get("rates_hz", {}).items():
            lat = robot.get("latency_ms", {}).get(topic)
            cells.append(f"<tr><td>{html.escape(topic)}</td><td>{hz:.1f}</td>"
                         f"<td>{'-' if lat is None else f'{lat:.1f}'}</td></tr>")
        rates = ("<table style='width:100%;font:11px monospace'><tr><th align=left>topic</th><th>Hz</th>"
                 f"<th>lat ms</th></tr>{''.join(cells)}</table>")
    drops = health["dropped"]
    drop_text = ", ".join(f"{k} {v}" for k, v in sorted(drops.items())) or "none"
    return (
        "<div id='swervenav-status' style='font:11px monospace'>"
        "<table style='width:100%'><tr><th align=left>service</th><th>state</th><th>drops</th></tr>"
        f"{''.join(rows)}</table>{rates}"
        f"<div>received {health['received']}, dropped here: {html.escape(drop_text)}</div>"
        f"<div>dashboard loop {health['loop_ms']:.1f} ms</div></div>"
    )


@dataclass
class _RobotNodes:
    frame: viser.FrameHandle
    body: viser.BoxHandle
    wheels: list[viser.FrameHandle]
    tyres: list[viser.CylinderHandle]
    arrows: viser.LineSegmentsHandle
    label: viser.LabelHandle
    lidar: viser.PointCloudHandle
    trail: viser.LineSegmentsHandle
    path: viser.LineSegmentsHandle
    waypoint: viser.IcosphereHandle
    goal: viser.CylinderHandle
    goal_label: viser.LabelHandle
    path_version: int = -1
    mode_label: str = ""
    points: object = None  # the ScanPoints drawn
    sent: dict = field(default_factory=dict)  # what was last sent, by kind

    def changed(self, kind: str, value) -> bool:
        """True (and remember ``value``) if ``value`` differs from the last one of ``kind``."""
        if self.sent.get(kind) == value:
            return False
        self.sent[kind] = value
        return True


class DashboardApp:
    """The scene and GUI of one viser server over a :class:`Bridge` (see the module docstring)."""

    def __init__(self, server: viser.ViserServer, bridge: Bridge, robot: RobotConfig, rate_hz: float = 10.0,
                 shadows: bool = True, credentials=None):
        self.server = server
        self.bridge = bridge
        self.robot = robot
        self.period = 1.0 / rate_hz  # [s]
        self._nodes: dict[str, _RobotNodes] = {}
        self._dynamic: list = []
        self._obstacles_version = -1
        self._scenario: Scenario | None = None
        self._syncing = False
        self._tick = 0
        self._lock = threading.RLock()
        # ``credentials.role_of(token) -> "operator" | "monitor" | None`` (dashboard/auth.py);
        # None: nobody can sign in, so nothing but the e-stop works.
        self.credentials = credentials
        self.roles: dict[int, str] = {}  # viser client id -> role of its sign-in
        self.refused = 0  # controls refused for want of the operator role
        server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False,
                                   brand_color=(37, 99, 235))
        server.scene.set_up_direction("+z")
        server.scene.configure_default_lights(enabled=True, cast_shadow=shadows)  # software WebGL: off
        self._build_gui()
        self._build_world()
        server.scene.on_click()(self._on_click)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # ---- helpers -------------------------------------------------------------------
    @property
    def control(self):
        return self.bridge.control

    def selected(self) -> str:
        return self.robot_dd.value

    def _notify(self, client: viser.ClientHandle | None, title: str, body: str, color: str = "red") -> None:
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            c.add_notification(title, body, auto_close_seconds=5.0, color=color)

    def role(self, client: viser.ClientHandle | None) -> str | None:
        return None if client is None else self.roles.get(client.client_id)

    def _run(self, client, name: str, *args, **kwargs) -> bool:
        """Run a FleetControl command for ``client``: the e-stop for anyone, the rest for operators."""
        if name in OPERATOR_ONLY and self.role(client) != "operator":
            self.refused += 1
            role = self.role(client)
            self._notify(client, f"{name} refused",
                         "signed in as a monitor: read-only" if role == "monitor"
                         else "sign in with the operator token first (Sign in, at the top)")
            return False
        try:
            self.bridge.command(name, *args, **kwargs)
            return True
        except CommandError as exc:
            self._notify(client, f"{name} refused", exc.message)
            return False

    def _owner(self, client: viser.ClientHandle) -> str:
        return f"dashboard-client-{client.client_id}"

    def _sign_in(self, client: viser.ClientHandle, text: str, status) -> None:
        role = self.credentials.role_of(text.strip()) if self.credentials is not None and text.strip() else None
        if role is None:
            self.roles.pop(client.client_id, None)
            status.content = "**not signed in**: wrong token (watch only; the E-STOP always works)"
            log.warning("dashboard client %d: sign-in refused", client.client_id)
            return
        self.roles[client.client_id] = role
        status.content = f"signed in: **{role}**" + ("" if role == "operator" else " (read-only)")
        log.info("dashboard client %d signed in as %s", client.client_id, role)

    # ---- GUI -----------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        ids = self.control.robot_ids() or ["0"]
        self.mode_box = gui.add_html(mode_html(ids[0], None, None, "auto", False))
        t = np.linspace(-30.0, 0.0, 2)
        z = np.zeros_like(t)
        vmax = 1.1 * max(self.robot.vx_max, self.robot.vy_max, self.robot.wz_max)
        self.plot = gui.add_uplot(
            data=(t, z, z, z, z, z),
            series=(
                viser.uplot.Series(label="t [s]"),
                viser.uplot.Series(label="vx", stroke="#2563eb", width=2),
                viser.uplot.Series(label="vy", stroke="#16a34a", width=2),
                viser.uplot.Series(label="wz", stroke="#c026d3", width=2),
                viser.uplot.Series(label="speed", stroke="#111827", width=1.5, dash=(4.0, 3.0)),
                viser.uplot.Series(label="mode", stroke="#d97706", width=1.5, scale="mode"),
            ),
            scales={"x": viser.uplot.Scale(time=False, auto=True),
                    "y": viser.uplot.Scale(range=(-vmax, vmax)),
                    "mode": viser.uplot.Scale(range=(-0.5, 3.5))},
            axes=(viser.uplot.Axis(), viser.uplot.Axis(label="m/s | rad/s"),
                  viser.uplot.Axis(scale="mode", side=1, size=30)),
            legend=viser.uplot.Legend(show=True),
            title="twist and mode (0 SM, 1 OM, 2 LM, 3 RM)",
            height=210,
        )
        self.robot_dd = gui.add_dropdown("Robot", ids, initial_value=ids[0])
        self.robot_dd.on_update(lambda _: self._refresh_operator())
        tabs = gui.add_tab_group()

        with tabs.add_tab("Drive", icon=viser.Icon.STEERING_WHEEL):
            self.control_bg = gui.add_button_group("Control", ("auto", "teleop"))
            self.control_bg.on_click(self._on_control)
            self.control_md = gui.add_markdown("control: **auto**")
            r = self.robot
            self.vx = gui.add_slider("vx [m/s]", -r.vx_max, r.vx_max, 0.01, 0.0)
            self.vy = gui.add_slider("vy [m/s]", -r.vy_max, r.vy_max, 0.01, 0.0)
            self.wz = gui.add_slider("wz [rad/s]", -r.wz_max, r.wz_max, 0.01, 0.0)
            for s in (self.vx, self.vy, self.wz):
                s.on_update(self._on_slider)
            self.drive_btn = gui.add_button("DRIVE (hold)", color="green", icon=viser.Icon.STEERING_WHEEL,
                                            hint="drives at the sliders' twist while held (dead-man)")
            self.drive_btn.on_hold(self._on_drive_hold, callback_hz=HOLD_HZ)
            self.zero_btn = gui.add_button("Zero (K)", icon=viser.Icon.PLAYER_PAUSE)
            self.zero_btn.on_click(lambda e: self._set_sliders(0.0, 0.0, 0.0, e.client))
            self.estop_btn = gui.add_button("E-STOP (space)", color="red", icon=viser.Icon.HAND_STOP)
            self.estop_btn.on_click(self._on_estop)
            self.release_btn = gui.add_button("Release e-stop", color="green", icon=viser.Icon.PLAYER_PLAY)
            self.release_btn.on_click(lambda e: self._run(e.client, "release", self.selected()))
            self.estop_all_btn = gui.add_button("E-stop all robots", color="red")
            self.estop_all_btn.on_click(lambda e: self.bridge.estop_all("dashboard"))
            gui.add_markdown("Sliders and keys set the twist; hold **DRIVE** to move (dead-man). "
                             "Keys: **I/M** vx +/-, **J/L** vy +/-, **U/O** wz +/-, **K** zero, **space** e-stop")

        with tabs.add_tab("Goal", icon=viser.Icon.FLAG):
            self.click_goal = gui.add_checkbox("Click on the floor sets the goal", True)
            self.goal_md = gui.add_markdown("goal: none")
            self.cancel_btn = gui.add_button("Cancel goal")
            self.cancel_btn.on_click(lambda e: self._run(e.client, "cancel", self.selected()))

        with tabs.add_tab("World", icon=viser.Icon.WORLD):
            names = list(dict.fromkeys([*SHIPPED, self.control.scenario_name]))
            self.scenario_dd = gui.add_dropdown("Scenario", names, initial_value=self.control.scenario_name)
            self.robots_n = gui.add_number("Robots", len(self.control.configured), min=1, max=msgs.MAX_ROBOTS, step=1)
            self.reset_btn = gui.add_button("Reset world", icon=viser.Icon.REFRESH)
            self.reset_btn.on_click(self._on_reset)
            self.follow = gui.add_checkbox("Camera follows the robot", False)

        with tabs.add_tab("Status", icon=viser.Icon.HEART_RATE_MONITOR):
            self.status_box = gui.add_html(status_html(self.bridge.fleet.health(time.monotonic()), None))

        keys = {"I": ("vx", +1), "M": ("vx", -1), "J": ("vy", +1), "L": ("vy", -1), "U": ("wz", +1), "O": ("wz", -1)}
        for key, (axis, sign) in keys.items():
            cmd = gui.add_command(f"teleop {axis} {'+' if sign > 0 else '-'}", hotkey=key)  # type: ignore[arg-type]
            cmd.on_trigger(lambda e, axis=axis, sign=sign: self._key_step(axis, sign, e.client))
        gui.add_command("teleop zero", hotkey="K").on_trigger(lambda e: self._set_sliders(0.0, 0.0, 0.0, e.client))
        gui.add_command("e-stop", hotkey="space").on_trigger(self._on_estop)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with client.gui.add_folder("Sign in", order=-100):  # this browser's own: no other sees it
            token = client.gui.add_text("Token", "", hint="the operator or monitor token: swervenav token show")
            button = client.gui.add_button("Sign in", icon=viser.Icon.LOGIN)
            status = client.gui.add_markdown("**not signed in** (watch only; the E-STOP always works)")
        button.on_click(lambda _: self._sign_in(client, token.value, status))
        sc = self.control.scenario
        x0, y0, x1, y1 = sc.bounds
        span = max(x1 - x0, y1 - y0)
        cx, cy = (x0 + x1) / 2 + 0.15 * span, (y0 + y1) / 2  # the GUI panel floats over the right
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = (cx, cy - 0.25 * span, 0.78 * span)  # steep: aisles not hidden by shelves
        client.camera.look_at = (cx, cy, 0.0)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.roles.pop(client.client_id, None)
        with self.bridge.lock:  # what this browser was driving stops now, not at the hold's end
            dropped = self.control.drop_owner(self._owner(client))
        if dropped:
            log.info("dashboard client %d left: teleop of robot(s) %s zeroed", client.client_id, ", ".join(dropped))

    def _on_drive_hold(self, event) -> None:
        """The DRIVE button is held: refresh the dead-man with the sliders' twist."""
        client = event.client
        if client is None:
            return
        if self.role(client) != "operator":
            if self._tick != getattr(self, "_hold_refused_tick", None):  # one notice per redraw, not 10 Hz
                self._hold_refused_tick = self._tick
                self._run(client, "teleop", self.selected(), 0.0, 0.0, 0.0)
            return
        self._run(client, "teleop", self.selected(), self.vx.value, self.vy.value, self.wz.value,
                  duration=HOLD_REFRESH, owner=self._owner(client))

    def _on_slider(self, event) -> None:
        if self._syncing:
            return
        if self.role(event.client) != "operator":  # a watcher's slider goes back to the operator's target
            self._notify(event.client, "teleop refused", "sign in with the operator token to set the twist")
            self._refresh_operator()

    def _set_sliders(self, vx: float, vy: float, wz: float, client, publish: bool = True) -> None:
        """Set the teleop target; ``publish``: an operator's zero also stops the robot at once."""
        self._syncing = True
        try:
            self.vx.value, self.vy.value, self.wz.value = vx, vy, wz
        finally:
            self._syncing = False
        if publish and (vx, vy, wz) == (0.0, 0.0, 0.0) and self.role(client) == "operator":
            self._run(client, "teleop", self.selected(), 0.0, 0.0, 0.0, owner=self._owner(client))

    def _key_step(self, axis: str, sign: int, client) -> None:
        if self.role(client) != "operator":
            self._notify(client, "teleop refused", "sign in with the operator token to set the twist")
            return
        slider = {"vx": self.vx, "vy": self.vy, "wz": self.wz}[axis]
        step = slider.max / TELEOP_KEY_STEPS
        value = max(slider.min, min(slider.max, round(slider.value + sign * step, 3)))
        values = {"vx": self.vx.value, "vy": self.vy.value, "wz": self.wz.value, axis: value}
        self._set_sliders(values["vx"], values["vy"], values["wz"], client)

    def _on_control(self, event) -> None:
        mode = self.control_bg.value
        if self._run(event.client, "set_control", self.selected(), mode):
            self._set_sliders(0.0, 0.0, 0.0, None, publish=False)

    def _on_estop(self, event) -> None:
        self._run(event.client, "estop", self.selected(), reason="dashboard")
        self._set_sliders(0.0, 0.0, 0.0, None, publish=False)

    def _on_reset(self, event) -> None:
        if self._run(event.client, "reset", self.scenario_dd.value, int(self.robots_n.value)):
            self._set_sliders(0.0, 0.0, 0.0, None, publish=False)
            with self._lock:
                self._build_world()
            self._notify(None, "world reset", f"{self.scenario_dd.value} with {int(self.robots_n.value)} robot(s)",
                         color="blue")

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        if not self.click_goal.value:
            return
        hit = floor_hit(event.ray_origin, event.ray_direction)
        if hit is None:
            return
        if self._run(event.client, "goal", self.selected(), hit[0], hit[1]):
            self._notify(event.client, "goal set", f"robot {self.selected()} -> ({hit[0]:.2f}, {hit[1]:.2f}) m",
                         color="green")

    def _refresh_operator(self) -> None:
        rid = self.selected()
        try:
            op = self.control.operator_snapshot(rid, time.monotonic())
        except CommandError:
            return
        t = op["teleop"]
        self._set_sliders(t["vx"], t["vy"], t["wz"], None, publish=False)

    # ---- world ---------------------------------------------------------------------
    def _build_world(self) -> None:
        """(Re)draw the scenario: floor, grid, static obstacles; forget robots and movers."""
        scene = self.server.scene
        sc = self.control.scenario
        self._scenario = sc
        for name in ("/world", "/robots", "/lidar", "/trails", "/paths", "/waypoints", "/goals"):
            scene.remove_by_name(name)
        self._nodes.clear()
        self._dynamic = []
        self._obstacles_version = -1
        x0, y0, x1, y1 = sc.bounds
        w, h = x1 - x0, y1 - y0
        scene.add_box("/world/floor", color=FLOOR_COLOR, dimensions=(w, h, 0.02),
                      position=((x0 + x1) / 2, (y0 + y1) / 2, -0.011), cast_shadow=False)
        scene.add_grid("/world/grid", width=w, height=h, cell_size=1.0, section_size=5.0,
                       position=((x0 + x1) / 2, (y0 + y1) / 2, 0.001), shadow_opacity=0.0)
        for i, b in enumerate(sc.boxes(with_boundary=True)):
            wall = b.name.startswith("wall")
            scene.add_box(f"/world/static/{b.name or i}", color=WALL_COLOR if wall else STATIC_COLOR,
                          dimensions=(b.size[0], b.size[1], b.height),
                          position=(b.center[0], b.center[1], b.height / 2), wxyz=yaw_wxyz(b.yaw),
                          opacity=0.55 if wall else None)
        for i, c in enumerate(sc.cylinders()):
            scene.add_cylinder(f"/world/static/{c.name or f'cyl_{i}'}", radius=c.radius, height=c.height,
                               color=STATIC_COLOR, position=(c.center[0], c.center[1], c.height / 2))
        self.scenario_dd.value = self.control.scenario_name

    def _robot_nodes(self, rid: str) -> _RobotNodes:
        nodes = self._nodes.get(rid)
        if nodes is not None:
            return nodes
        scene, r = self.server.scene, self.robot
        color = ROBOT_COLORS[len(self._nodes) % len(ROBOT_COLORS)]
        base = f"/robots/{rid}"
        frame = scene.add_frame(base, show_axes=False, visible=False)  # shown from the first odom
        z_body = r.body_clearance + r.body_height / 2
        body = scene.add_box(f"{base}/body", color=color, dimensions=(r.footprint_length, r.footprint_width,
                                                                       r.body_height),
                             position=(0.0, 0.0, z_body), opacity=0.45)
        scene.add_box(f"{base}/nose", color=(250, 250, 250), dimensions=(0.12, r.footprint_width * 0.6, 0.04),
                      position=(r.footprint_length / 2 - 0.1, 0.0, r.body_clearance + r.body_height + 0.02))
        wheels, tyres = [], []
        for (wx, wy), name in zip(r.wheel_xy, WHEELS):
            wf = scene.add_frame(f"{base}/wheel_{name}", show_axes=False, position=(wx, wy, r.wheel_radius))
            tyre = scene.add_cylinder(f"{base}/wheel_{name}/tyre", radius=r.wheel_radius, height=r.wheel_width,
                                      color=speed_color(0.0, 1.0), wxyz=(math.cos(math.pi / 4), math.sin(math.pi / 4),
                                                                         0.0, 0.0))
            wheels.append(wf)
            tyres.append(tyre)
        empty = np.zeros((0, 2, 3), dtype=np.float32)
        arrows = scene.add_line_segments(f"{base}/wheel_arrows", empty, (22, 163, 74), thickness=0.06)
        label = scene.add_label(f"{base}/label", f"robot {rid}", position=(0.0, 0.0, 1.3),
                                font_screen_scale=1.1, anchor="bottom-center")
        lidar = scene.add_point_cloud(f"/lidar/{rid}", np.zeros((0, 3), dtype=np.float32), (220, 38, 38),
                                      point_size=0.12, point_shape="circle",
                                      precision="float32")  # float16 rounds 16-32 m world coordinates to 1.6 cm
        trail = scene.add_line_segments(f"/trails/{rid}", empty, (0, 0, 0), thickness=0.16)
        path = scene.add_line_segments(f"/paths/{rid}", empty, PATH_COLOR, thickness=0.05)
        waypoint = scene.add_icosphere(f"/waypoints/{rid}", radius=0.18, color=(250, 204, 21), visible=False)
        goal = scene.add_cylinder(f"/goals/{rid}", radius=0.35, height=0.06, color=(22, 163, 74), visible=False)
        goal_label = scene.add_label(f"/goals/{rid}/label", f"goal {rid}", position=(0.0, 0.0, 0.6),
                                     anchor="bottom-center")
        nodes = self._nodes[rid] = _RobotNodes(frame, body, wheels, tyres, arrows, label, lidar, trail, path,
                                               waypoint, goal, goal_label)
        return nodes

    # ---- updates -------------------------------------------------------------------
    def update(self) -> None:
        """Redraw from the fleet state (call at ``rate_hz``)."""
        t0 = time.monotonic()
        self._tick += 1
        fleet = self.bridge.fleet
        with self._lock, fleet.lock:
            if self._scenario is not self.control.scenario:
                self._build_world()
            ids = self.control.robot_ids()
            if ids and list(self.robot_dd.options) != ids:
                current = self.selected()
                self.robot_dd.options = ids
                if current in ids:
                    self.robot_dd.value = current
            for rid in ids:
                r = fleet.robots.get(rid)
                if r is not None:
                    self._update_robot(rid, r)
            self._update_dynamic()
            now = time.monotonic()
            self._update_panels(now)
            if self.follow.value:
                self._follow(fleet.robots.get(self.selected()))
        fleet.record_loop(time.monotonic() - t0)

    def _update_robot(self, rid: str, r: RobotState) -> None:
        nodes = self._robot_nodes(rid)
        cfg = self.robot
        # Only what changed is sent (viser renders on demand: a still robot costs no frames).
        moved = False
        if r.odom is not None and nodes.changed("pose", (round(r.odom.x, 3), round(r.odom.y, 3),
                                                         round(r.odom.yaw, 3))):
            moved = True
            nodes.frame.position = (r.odom.x, r.odom.y, 0.0)
            nodes.frame.wxyz = yaw_wxyz(r.odom.yaw)
            nodes.frame.visible = True
        wheels = r.wheel_state or r.wheel_cmd
        if wheels is not None and nodes.changed("wheels", tuple(round(v, 2) for v in (*wheels.steer, *wheels.speed))):
            segs, cols = [], []
            for i, (wx, wy) in enumerate(cfg.wheel_xy):
                steer, speed = wheels.steer[i], wheels.speed[i]
                nodes.wheels[i].wxyz = yaw_wxyz(steer)
                nodes.tyres[i].color = speed_color(speed, cfg.wheel_speed_max)
                if abs(speed) > 1e-3:
                    d = ARROW_SCALE * speed
                    z = cfg.body_clearance + cfg.body_height + 0.06
                    segs.append([[wx, wy, z], [wx + d * math.cos(steer), wy + d * math.sin(steer), z]])
                    c = (22, 163, 74) if speed > 0 else (220, 38, 38)
                    cols.append([c, c])
            nodes.arrows.points = np.asarray(segs, dtype=np.float32).reshape(-1, 2, 3)
            nodes.arrows.colors = np.asarray(cols, dtype=np.uint8).reshape(-1, 2, 3)
        mode = r.mode.mode if r.mode is not None else None
        text = f"robot {rid} · {mode or '--'}" + (" · E-STOP" if self._estopped(rid) else "")
        text += " · REPLAY" if self.bridge.fleet.replayed(rid) else ""
        if text != nodes.mode_label:
            nodes.label.text = text
            nodes.mode_label = text
        lidar_due = self._tick % (2 if moved else 10) == 0  # <= 5 Hz moving, 1 Hz still
        pose = r.pose_at(r.points.stamp) if r.points is not None else None
        # Redrawn when the scan or the odom it is matched to changes: the odom of the scan's
        # own step is at times taken in just after the points (1 scan in 200 measured).
        if (r.points is not None and pose is not None and lidar_due
                and nodes.changed("lidar", (r.points.stamp, pose.stamp))):
            nodes.points = r.points
            nodes.lidar.points = lidar_points(r.points, pose)
        if nodes.path_version != r.path_version:
            nodes.path_version = r.path_version
            pts = np.asarray(r.path.points if r.path is not None else [], dtype=np.float32).reshape(-1, 2)
            if len(pts) >= 2:
                p3 = np.concatenate([pts, np.full((len(pts), 1), 0.03, np.float32)], axis=1)
                nodes.path.points = np.stack([p3[:-1], p3[1:]], axis=1)
            else:
                nodes.path.points = np.zeros((0, 2, 3), np.float32)
        if r.waypoint is not None and r.path is not None:
            nodes.waypoint.position = (r.waypoint.x, r.waypoint.y, 0.2)
            nodes.waypoint.visible = True
        else:
            nodes.waypoint.visible = False
        if r.goal is not None:
            nodes.goal.position = (r.goal.x, r.goal.y, 0.03)
            nodes.goal.visible = True
        else:
            nodes.goal.visible = False
        if self._tick % 3 == 0 and nodes.changed("trail", r.trail_version):
            self._draw_trail(nodes, r)

    def _follow(self, r: RobotState | None) -> None:
        """Keep every browser's camera on the selected robot, at its present offset."""
        if r is None or r.odom is None:
            return
        target = np.array([r.odom.x, r.odom.y, 0.0])
        clients = self.server.get_clients()
        if not self._follow_changed((round(r.odom.x, 2), round(r.odom.y, 2), tuple(sorted(clients)))):
            return
        for client in clients.values():
            cam = client.camera
            offset = np.asarray(cam.position) - np.asarray(cam.look_at)
            if np.linalg.norm(offset) > 14.0:  # first use: come down to a close view from the south
                offset = np.array([-3.0, -7.0, 7.5])
            with client.atomic():
                cam.position = target + offset  # viser: position first (it drags look_at), then look_at
                cam.look_at = target

    def _follow_changed(self, key) -> bool:
        if key == getattr(self, "_follow_key", None):
            return False
        self._follow_key = key
        return True

    def _estopped(self, rid: str) -> bool:
        """The latch as read on the bus (the services' replies and the EStop messages)."""
        r = self.bridge.fleet.robots.get(rid)
        return bool(r is not None and r.latch(time.monotonic())["engaged"])

    def _draw_trail(self, nodes: _RobotNodes, r: RobotState) -> None:
        pts = list(r.trail)
        if r.odom is not None:
            pts.append((r.odom.x, r.odom.y, r.mode.mode if r.mode is not None else "?"))
        if len(pts) < 2:
            nodes.trail.points = np.zeros((0, 2, 3), np.float32)
            return
        xy = np.asarray([(p[0], p[1]) for p in pts], dtype=np.float32)
        z = np.full((len(xy), 1), 0.05, np.float32)
        p3 = np.concatenate([xy, z], axis=1)
        n = len(pts)
        age = np.linspace(1.0, 0.0, n - 1)[:, None]  # 1 = oldest
        mode_rgb = np.asarray([MODE_COLORS.get(p[2], UNKNOWN_COLOR) for p in pts[1:]], dtype=float)
        rgb = mode_rgb * (1 - 0.65 * age) + np.asarray(FLOOR_COLOR, dtype=float) * 0.65 * age
        cols = np.repeat(rgb[:, None, :], 2, axis=1).astype(np.uint8)
        nodes.trail.points = np.stack([p3[:-1], p3[1:]], axis=1)
        nodes.trail.colors = cols

    def _update_dynamic(self) -> None:
        fleet = self.bridge.fleet
        if fleet.obstacles is None or fleet.obstacles_version == self._obstacles_version:
            return
        self._obstacles_version = fleet.obstacles_version
        # The sim lists the static obstacles first, then the movers of the scenario in order
        # (workers as circles, carts as boxes): the last ones are the movers.
        sc = self.control.scenario
        workers = sum(d.type == "worker" for d in sc.dynamic)
        carts = len(sc.dynamic) - workers
        circles = list(fleet.obstacles.circles[len(fleet.obstacles.circles) - workers:]) if workers else []
        boxes = list(fleet.obstacles.boxes[len(fleet.obstacles.boxes) - carts:]) if carts else []
        shapes = [("c", c) for c in circles] + [("b", b) for b in boxes]
        kinds = [k for k, _ in shapes]
        if kinds != [k for k, _ in self._dynamic]:
            self.server.scene.remove_by_name("/world/dynamic")
            self._dynamic = []
            for i, (kind, s) in enumerate(shapes):
                if kind == "c":
                    h = self.server.scene.add_cylinder(f"/world/dynamic/{i}", radius=s[2], height=1.7,
                                                       color=DYNAMIC_COLOR)
                else:
                    h = self.server.scene.add_box(f"/world/dynamic/{i}", color=DYNAMIC_COLOR,
                                                  dimensions=(s[2], s[3], 1.0))
                self._dynamic.append((kind, h))
        for (kind, h), (_, s) in zip(self._dynamic, shapes):
            if kind == "c":
                h.position = (s[0], s[1], 0.85)
            else:
                h.position = (s[0], s[1], 0.5)
                h.wxyz = yaw_wxyz(s[4])

    def _update_panels(self, now: float) -> None:
        rid = self.selected()
        fleet = self.bridge.fleet
        r = fleet.robots.get(rid)
        op = self.control.operators.get(rid)
        control = op.control if op is not None else (r.control if r is not None else "auto") or "auto"
        estop = self._estopped(rid)
        mode = r.mode.mode if r is not None and r.mode is not None else None
        memberships = dict(r.mode.memberships) if r is not None and r.mode is not None else None
        content = mode_html(rid, mode, memberships, control, estop)
        if content != self.mode_box.content:
            self.mode_box.content = content
        md = f"control: **{control}**" + (" &middot; **E-STOP**" if estop else "")
        if fleet.replayed(rid):
            md += " &middot; **REPLAY** (recorded data: commands refused)"
        if md != self.control_md.content:
            self.control_md.content = md
        goal = "none"
        if r is not None and r.goal is not None:
            prog = r.progress()
            goal = f"#{r.goal.id} ({r.goal.x:.2f}, {r.goal.y:.2f}) m"
            if prog is not None:
                left = prog["remaining"] if prog["remaining"] is not None else prog["distance_to_goal"]
                goal += f", {left:.2f} m to go"
                if prog["state"] is not None:
                    goal += f" &middot; planner: **{prog['state']}**"
                    if prog["detail"] and prog["state"] == "failed":
                        goal += f" ({html.escape(prog['detail'][:120])})"
                elif prog["reached"]:
                    goal += " &middot; reached"
        goal_md = f"goal: {goal}"
        if goal_md != self.goal_md.content:
            self.goal_md.content = goal_md
        if self._tick % 3 == 0 and r is not None and len(r.history) >= 2:
            h = np.asarray(r.history, dtype=np.float64)
            t = h[:, 0] - now
            self.plot.data = (t, h[:, 1], h[:, 2], h[:, 3], h[:, 4], h[:, 5])
        if self._tick % 10 == 1:
            snap = fleet.robot_snapshot(rid, now) if r is not None else None
            self.status_box.content = status_html(fleet.health(now), snap)

    def run(self, stop_event: threading.Event) -> None:
        """Update at ``rate_hz`` until ``stop_event`` is set."""
        pace = FixedRate(self.period)
        while not stop_event.is_set():
            try:
                self.update()
            except Exception:  # a drawing bug must not kill the dashboard; log it and go on
                log.exception("dashboard update failed")
            pace.sleep(stop_event)

