"""`python -m services.policy`: the local planner (SAC policy, DWA or TEB) as a bus service.

Inference only: the SAC actor is loaded with :meth:`services.policy.networks.Policy.load`
(the training code is never imported). A thin process around :class:`PolicyNode`:

==============  ===================================  ==========================================
subscribes      swervenav/<robot>/scan               Scan: the 36 sectors of the state
                swervenav/<robot>/points             ScanPoints: obstacles for DWA / TEB
                swervenav/<robot>/imu                Imu: the state's last three values
                swervenav/<robot>/odom               Odom: pose (goal polar) and twist
                swervenav/<robot>/waypoint           Waypoint: the local goal (planner)
                swervenav/<robot>/wheel_state        WheelState: wheel angles (steer_in_state)
                swervenav/<robot>/mode               ModeMsg: the fuzzy layer (fuzzy_in_state)
                swervenav/<robot>/cancel             Cancel: forget the waypoint at once
                swervenav/<robot>/estop              EStop: the latch (no command while engaged)
                swervenav/world/reset                Reset: the robots served
publishes       swervenav/<robot>/cmd_vel            CmdVel (source policy), every tick
queryable       swervenav/<robot>/status/policy      Status: counters, parameters
                swervenav/<robot>/latch/policy       EStop: this service's latch
liveliness      swervenav/alive/policy/<robot>       for every robot served
==============  ===================================  ==========================================

When each robot gets a command (``--trigger``):

- ``scan`` (default): as soon as a new scan of that robot arrives (the sim scans at the
  method's 10 Hz of sim time), so the answer leaves within the inference time and the
  scan-to-wheel loop latency is not padded by a timer phase; robots whose scans arrive
  together are batched; a scan overtaken by a newer one before the loop woke is
  skipped (counted as ``overtaken.scan``): only the newest is worth answering;
- ``timer``: every tick of ``--control-hz`` (sim time, x ``--rate`` on the wall clock),
  from the newest inputs.

Each command carries the answered scan's stamp as ``origin``. A robot with a fresh
waypoint gets:

- ``proposed``: the 41-value state of :func:`services.task.observation.make_obs` (the
  scan's sectors back in metres with :func:`services.sim.lidar.denormalise`, the goal
  polar of the waypoint from the odometry, the IMU), one batched ``Policy.act`` for all
  robots, twist = action x (vx_max, vy_max, wz_max); a variant state's values come from
  the odometry's twist, ``wheel_state``'s angles and the newest ``mode`` message (the
  fuzzy service's mode, dwell left and rate-limited command), as its ``policy.json``
  says; with ``--shield`` each twist then passes
  :class:`services.planner.shield.SafetyShield` on the robot's hit points
  (``points`` becomes a needed input; changed commands counted as ``shield.interventions``;
  ``--shield dwa``: DWA drives for shield.yaml's ``hold`` after a command fails the check);
- ``dwa`` / ``teb``: :func:`services.planner.local.make_local_planner` on the waypoint
  and the hit points in the body frame, one planner per robot.

SAFETY: no command at all (so the fuzzy watchdog stops the robot) while an input the
method needs is stale - older than ``--deadline-ms`` (local receive time) - counted as
``stale.<topic>``; nor without an active waypoint (none yet, older than
``--waypoint-timeout-ms``, or cancelled), counted as ``idle``; nor while the robot's
e-stop is engaged (or not read from the bus yet at the start), counted as ``held.estop``
(``services/common/latch.py``).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections import deque
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from services.common import msgs
from services.common.args import positive, robots
from services.common.bus import BusConfig, Publishers, add_bus_args, bus_from_args, open_session
from services.common.msgs import (
    BadMessage,
    Cancel,
    CmdVel,
    Counters,
    DropCounter,
    EStop,
    Imu,
    MODE_NAMES,
    Message,
    ModeMsg,
    Odom,
    Reset,
    Scan,
    ScanPoints,
    ServiceState,
    Status,
    Waypoint,
    encode,
    key,
)
from services.common.latch import LatchTable
from services.common.process import FixedRate, FleetService, service_main
from services.common.robot import ConfigError, RobotConfig
from services.planner.dock import DockSettings, dock_clear, dock_twist
from services.planner.local import LocalContext, make_local_planner, to_body, to_world
from services.planner.shield import SHIELD_MODES, shield_wanted
from services.policy import DEFAULT_POLICY
from services.sim.lidar import LidarConfig, denormalise
from services.task.observation import FuzzyState, TaskConfig, goal_polar, make_obs, obs_dim, policy_state

log = logging.getLogger(__name__)

SERVICE = "policy"
METHODS = ("proposed", "dwa", "teb")
TRIGGERS = ("scan", "timer")
SUBSCRIBES = ("scan", "points", "imu", "odom", "waypoint", "wheel_state", "mode", "cancel", "estop", "reset")
PUBLISHES = ("cmd_vel",)
# per-robot data kept with its receive time
INPUTS = ("scan", "points", "imu", "odom", "waypoint", "wheel_state", "mode")
NEEDS = {"proposed": ("scan", "imu", "odom"), "dwa": ("scan", "points", "odom"), "teb": ("scan", "points", "odom")}
INBOX_SIZE = 1024


@dataclass(frozen=True)
class PolicyServiceConfig:
    """Options of the policy service (``--help`` lists them with units)."""

    method: str = "proposed"  # proposed (SAC) | dwa | teb
    policy: str = str(DEFAULT_POLICY)  # proposed: the policy directory (policy.pt + policy.json)
    robots: int = 1  # robots "0" .. "N-1"
    rate: float = 1.0  # the sim's time scale (sim seconds per wall second)
    control_hz: float = 10.0  # [Hz sim] command rate (the method's 10 Hz)
    deadline_ms: float = 300.0  # [ms wall] inputs older than this are stale: no command
    waypoint_timeout_ms: float = 500.0  # [ms wall] no waypoint for this long: idle
    robot: str | None = None  # robot config file; None: the shipped robot
    bus: BusConfig = field(default_factory=BusConfig)
    trigger: str = "scan"  # scan: answer every new scan at once | timer: every control tick
    shield: bool | str = False  # proposed: SafetyShield on the policy's command: False/"off", True/"on", "dwa"
    # (needs ``points``; not the method's)


# ---- the core, no bus ------------------------------------------------------------------
@dataclass
class RobotInputs:
    """The newest message of every input topic of one robot, with its monotonic receive time."""

    id: str
    latest: dict[str, tuple[Message, float]] = field(default_factory=dict)
    planner: object | None = None  # DWA / TEB instance of this robot
    shield: object | None = None  # SafetyShield of this robot (proposed --shield)
    driving: bool = False
    why: str = "no waypoint yet"
    answered: float = -1.0  # stamp of the last scan a tick looked at
    imu_window: deque = field(default_factory=lambda: deque(maxlen=64))  # the newest Imu samples
    odom_window: deque = field(default_factory=lambda: deque(maxlen=16))  # the newest Odom (the pose at a scan)

    def odom_at(self, stamp: float) -> Odom | None:
        """The newest Odom not after ``stamp`` (the pose the scan was taken from), if any is held.

        The sim publishes odom at its step rate (40 Hz) and scans every 4th step, so the
        newest odom can be up to 75 ms younger than the points: at 0.3 rad/s a point 5 m
        off moves 0.11 m, which the mover tracker would read as motion.
        """
        for msg in reversed(self.odom_window):
            if msg.stamp <= stamp:
                return msg
        return None

    def new_scan(self) -> bool:
        hit = self.latest.get("scan")
        return hit is not None and hit[0].stamp != self.answered

    def fresh(self, topic: str, now: float, limit: float) -> Message | None:
        hit = self.latest.get(topic)
        if hit is None or now - hit[1] > limit:
            return None
        return hit[0]


class PolicyNode:
    """Inputs -> body twist commands for every robot, by the chosen method (no Zenoh here)."""

    def __init__(self, config: PolicyServiceConfig, robot: RobotConfig, policy=None,
                 lidar: LidarConfig = LidarConfig(), task: TaskConfig = TaskConfig(),
                 latches: LatchTable | None = None):
        if config.method not in METHODS:
            raise ConfigError(f"unknown method {config.method!r}; one of {', '.join(METHODS)}")
        if config.trigger not in TRIGGERS:
            raise ConfigError(f"unknown trigger {config.trigger!r}; one of {', '.join(TRIGGERS)}")
        self.config = config
        self.robot = robot
        self.lidar = lidar
        self.task = task
        self.limits = msgs.Limits.from_robot(robot)
        self.deadline = config.deadline_ms / 1e3  # [s]
        self.waypoint_timeout = config.waypoint_timeout_ms / 1e3  # [s]
        self.dt = 1.0 / config.control_hz  # [s sim] control period
        self.counters = Counters()
        self.drops = DropCounter()
        self.latches = latches if latches is not None else LatchTable.released()  # the service: stopped
        self._lock = threading.Lock()
        self.policy = policy
        if config.method == "proposed" and policy is None:
            self.policy = load_policy(config.policy)
        self.needs = NEEDS[config.method]
        if self.policy is not None:  # a variant state: + the odometry's twist, + the wheels' angles, + the fuzzy layer
            self.task = policy_state(self.policy.meta, self.task)
            if self.task.steer_in_state:
                self.needs = self.needs + ("wheel_state",)
            if self.task.fuzzy_in_state:
                self.needs = self.needs + ("mode",)
        self.shielded = shield_wanted(config.shield)
        if self.shielded and config.method != "proposed":
            raise ConfigError(f"--shield applies to --method proposed, not {config.method}")
        if self.shielded:
            self.needs = self.needs + ("points",)
        self.reset_id = -1
        self.robots: dict[str, RobotInputs] = {}
        self._set_robots(config.robots)

    def _set_robots(self, n: int) -> None:
        with self._lock:
            self.robots = {str(i): self.robots.get(str(i)) or self._new_robot(str(i)) for i in range(n)}

    def _new_robot(self, rid: str) -> RobotInputs:
        r = RobotInputs(rid)
        if self.config.method in ("dwa", "teb"):
            r.planner = make_local_planner(self.config.method, self.robot)
            r.planner.reset()
        if self.shielded:
            from services.planner.shield import make_shield

            r.shield = make_shield(self.robot, self.config.shield)
        return r

    def robot_ids(self) -> list[str]:
        with self._lock:
            return list(self.robots)

    # ---- inputs ----------------------------------------------------------------------
    def handle(self, key_expr: str, payload: bytes, received: float) -> Message | None:
        """Validate and take one input sample; return the message, or None if dropped."""
        try:
            robot_id, topic = msgs.parse_key(key_expr)
        except ValueError:
            self.drops.drop("key")
            return None
        if topic not in SUBSCRIBES:
            self.drops.drop("key")
            return None
        try:
            msg = msgs.decode(msgs.message_of(topic), payload, limits=self.limits)
        except BadMessage as exc:
            first = self.drops.get(exc.reason) == 0
            self.drops.drop(exc)
            (log.warning if first else log.debug)("dropped a %s message: %s", topic, exc)
            return None
        self.counters.add(f"received.{topic}")
        if isinstance(msg, Reset):
            if msg.id != self.reset_id:
                self.reset_id = msg.id
                self._set_robots(msg.robots)
                for r in self.robots.values():
                    r.latest.clear()
                    r.imu_window.clear()
                    r.odom_window.clear()
            return msg
        r = self.robots.get(robot_id)
        if r is None:
            self.drops.drop("robot")
            return None
        if isinstance(msg, EStop):
            self.latches.apply(robot_id, msg)
        elif isinstance(msg, Cancel):
            r.latest.pop("waypoint", None)
        else:
            if topic == "waypoint" and r.fresh("waypoint", received, self.waypoint_timeout) is None:
                for fresh in (r.planner, r.shield):  # a new stream of waypoints: a fresh local layer
                    if fresh is not None:
                        fresh.reset()
            if topic == "scan" and r.new_scan():  # the previous scan was never looked at: skipped
                self.counters.add("overtaken.scan")
            r.latest[topic] = (msg, received)
            if isinstance(msg, Imu):
                r.imu_window.append(msg)
            elif isinstance(msg, Odom):
                r.odom_window.append(msg)
        return msg

    # ---- one tick --------------------------------------------------------------------
    def pending(self) -> list[str]:
        """Robots with a scan no tick has answered yet (the ``scan`` trigger)."""
        with self._lock:
            return [rid for rid, r in self.robots.items() if r.new_scan()]

    def tick(self, now: float, stamp: float, only: list[str] | None = None) -> list[tuple[str, CmdVel]]:
        """Commands for every robot (or those in ``only``) with a fresh waypoint and inputs."""
        self.counters.add("ticks")
        ready: list[tuple[RobotInputs, dict[str, Message]]] = []
        robots = list(self.robots.values()) if only is None else [self.robots[i] for i in only if i in self.robots]
        for r in robots:
            if "scan" in r.latest:
                r.answered = r.latest["scan"][0].stamp
            if self.latches.engaged(r.id):
                self._set(r, False, "e-stop engaged")
                self.counters.add("held.estop")
                continue
            wp = r.fresh("waypoint", now, self.waypoint_timeout)
            if wp is None:
                self._set(r, False, "no active waypoint")
                self.counters.add("idle")
                continue
            inputs: dict[str, Message] = {"waypoint": wp}
            for topic in self.needs:
                msg = r.fresh(topic, now, self.deadline)
                if msg is None:
                    self.counters.add(f"stale.{topic}")
                    self._set(r, False, f"stale {topic}")
                    break
                inputs[topic] = msg
            else:
                if r.imu_window:
                    inputs["imu_mean"] = self.imu_mean(r)  # type: ignore[assignment]
                if wp.dock and "points" not in inputs:  # the final approach checks its way against them
                    points = r.fresh("points", now, self.deadline)
                    if points is not None:
                        inputs["points"] = points
                if "points" in inputs:
                    at_scan = r.odom_at(inputs["points"].stamp)
                    if at_scan is not None:
                        inputs["odom_at_scan"] = at_scan
                ready.append((r, inputs))
        if not ready:
            return []
        try:
            twists = self._act(ready)
        except Exception as exc:  # a method bug must not take the service down: no command
            self.counters.add("errors.act")
            log.exception("the %s method failed: %s", self.config.method, exc)
            for r, _ in ready:
                self._set(r, False, f"method error: {type(exc).__name__}")
            return []
        out: list[tuple[str, CmdVel]] = []
        for (r, inputs), twist in zip(ready, twists):
            if not np.all(np.isfinite(twist)):
                self.counters.add("errors.nonfinite")
                self._set(r, False, "non-finite command")
                continue
            v = np.clip(twist, -self.robot.limits, self.robot.limits)
            out.append((key(r.id, "cmd_vel"), CmdVel(stamp, float(v[0]), float(v[1]), float(v[2]), "policy",
                                                     origin=inputs["scan"].stamp)))
            self._set(r, True, "driving")
        self.counters.add("commands", len(out))
        return out

    def _set(self, r: RobotInputs, driving: bool, why: str) -> None:
        if driving != r.driving:
            log.info("robot %s: %s", r.id, why)
        r.driving, r.why = driving, why

    def observation(self, inputs: dict[str, Message]) -> np.ndarray:
        """The policy's state (1, obs_dim) from the bus messages: the 41 values, and its variant's."""
        scan: Scan = inputs["scan"]  # type: ignore[assignment]
        odom: Odom = inputs["odom"]  # type: ignore[assignment]
        imu = np.asarray(inputs["imu_mean"] if "imu_mean" in inputs else
                         [inputs["imu"].ax, inputs["imu"].ay, inputs["imu"].wz])  # type: ignore[union-attr]
        wp: Waypoint = inputs["waypoint"]  # type: ignore[assignment]
        lidar = LidarConfig(max_range=scan.range_max, c0=self.lidar.c0)
        sectors = denormalise(np.asarray(scan.ranges), lidar)
        d, b = goal_polar(np.array([odom.x, odom.y, odom.yaw]), np.array([wp.x, wp.y]))
        twist = np.array([[odom.vx, odom.vy, odom.wz]]) if self.task.velocity_in_state else None
        steer = np.asarray(inputs["wheel_state"].steer)[None] if self.task.steer_in_state else None  # type: ignore[union-attr]
        fuzzy = self.fuzzy_state(inputs["mode"]) if self.task.fuzzy_in_state else None  # type: ignore[arg-type]
        return make_obs(self.robot, lidar, self.task, sectors[None], np.atleast_1d(d), np.atleast_1d(b), imu[None],
                        twist, steer, fuzzy)

    @staticmethod
    def fuzzy_state(msg: ModeMsg) -> FuzzyState:
        """The fuzzy layer's state of one robot from its fuzzy service's newest ``mode``."""
        return FuzzyState(np.array([MODE_NAMES.index(msg.mode)]), np.array([msg.dwell_left]), msg.min_dwell,
                          np.array([msg.command]))

    def imu_mean(self, r: RobotInputs) -> np.ndarray:
        """The IMU over the last control period: the mean of the samples stamped within it.

        The policy was trained on a = (v(t) - v(t - dt)) / dt over its whole control
        step dt (0.1 s); the sim's IMU comes every physics step (25 ms), so one sample
        is the acceleration of a quarter of the step: the mean of the last dt's samples
        is the trained quantity again (for a constant yaw rate, exactly).
        """
        window = self.dt / self.config.rate  # [s wall] one control period
        newest = r.imu_window[-1].stamp
        got = [(m.ax, m.ay, m.wz) for m in r.imu_window if m.stamp > newest - window + 1e-6]
        return np.mean(np.asarray(got, dtype=float), axis=0)

    def _act(self, ready: list[tuple[RobotInputs, dict[str, Message]]]) -> np.ndarray:
        docking = [k for k, (_, inputs) in enumerate(ready) if inputs["waypoint"].dock]  # type: ignore[union-attr]
        if not docking:
            return self._act_method(ready)
        twists = np.zeros((len(ready), 3))
        rest = [k for k in range(len(ready)) if k not in docking]
        if rest:
            twists[rest] = self._act_method([ready[k] for k in rest])
        for k in docking:
            twists[k] = self.dock(ready[k][1])
        return twists

    def dock(self, inputs: dict[str, Message]) -> np.ndarray:
        """The final approach onto a ``dock`` waypoint (the goal), or zero where the footprint
        would pass within the margin of a LiDAR point on the way."""
        odom: Odom = inputs["odom"]  # type: ignore[assignment]
        wp: Waypoint = inputs["waypoint"]  # type: ignore[assignment]
        pose, goal = np.array([odom.x, odom.y, odom.yaw]), np.array([wp.x, wp.y])
        if "points" not in inputs:
            self.counters.add("dock.no_points")
            return np.zeros(3)
        if math.dist(pose[:2], goal) > DockSettings.reach:  # the planner docks from 0.2 m: not a path to drive
            self.counters.add("dock.too_far")
            return np.zeros(3)
        if not dock_clear(self.robot, pose, goal, self.context(inputs).points):
            self.counters.add("dock.blocked")
            return np.zeros(3)
        self.counters.add("dock")
        return dock_twist(pose, goal)

    def _act_method(self, ready: list[tuple[RobotInputs, dict[str, Message]]]) -> np.ndarray:
        if self.config.method == "proposed":
            obs = np.concatenate([self.observation(inputs) for _, inputs in ready])
            twists = np.asarray(self.policy.act(obs), dtype=float).reshape(len(ready), -1) * self.robot.limits
            if self.shielded:
                for k, (r, inputs) in enumerate(ready):
                    before = r.shield.interventions
                    twists[k] = r.shield.filter(self.context(inputs), twists[k])
                    self.counters.add("shield.interventions", r.shield.interventions - before)
            return twists
        return np.asarray([np.asarray(r.planner.act(self.context(inputs)), dtype=float)[:3] for r, inputs in ready])

    def context(self, inputs: dict[str, Message]) -> LocalContext:
        """What DWA, TEB and the shield see: waypoint and hit points in the body frame of the
        newest odom, the twist, and that pose with the scan's stamp for the mover tracker.

        The points were taken up to 75 ms before the newest odom (odom at 40 Hz, scans at
        10 Hz), in the frame of the odom of their stamp: they are moved into the newest
        frame, w = t_s + R(th_s) p, then p' = R(-th_n) (w - t_n), so an obstacle ahead of a
        robot at 0.75 m/s is not seen 5.6 cm further off than it is.
        """
        odom: Odom = inputs["odom"]  # type: ignore[assignment]
        wp: Waypoint = inputs["waypoint"]  # type: ignore[assignment]
        pts: ScanPoints = inputs["points"]  # type: ignore[assignment]
        pose = np.array([odom.x, odom.y, odom.yaw])
        points = np.asarray(pts.points, dtype=float).reshape(-1, 2)
        scan_odom: Odom | None = inputs.get("odom_at_scan")  # type: ignore[assignment]
        if scan_odom is None:
            self.counters.add("points.no_scan_odom")  # nothing that old held: taken as the newest frame
        elif scan_odom is not odom and len(points):
            points = to_body(pose, to_world((scan_odom.x, scan_odom.y, scan_odom.yaw), points))
        return LocalContext(to_body(pose, [(wp.x, wp.y)])[0], np.array([odom.vx, odom.vy, odom.wz]),
                            points, None, self.dt, pose, stamp=float(pts.stamp))

    # ---- health ----------------------------------------------------------------------
    def status(self, robot_id: str, stamp: float, state: ServiceState,
               params: dict[str, bool | int | float | str]) -> Status:
        counters = self.counters.snapshot()
        drops = self.drops.snapshot()
        counters.update({f"dropped.{k}": v for k, v in drops.items()})
        counters["dropped"] = sum(drops.values())
        r = self.robots.get(robot_id)
        if r is None:
            return Status(stamp, SERVICE, "error", counters, f"robot {robot_id} is not served", params)
        if state == "running" and not r.driving:
            state = "protective_stop"
        return Status(stamp, SERVICE, state, counters, f"method={self.config.method} {r.why}", params)


def load_policy(directory: str | Path):
    """The deployed SAC actor of ``directory``; ConfigError if missing, corrupt or not 41 (44) -> 3."""
    from services.policy.networks import Policy, PolicyError  # torch: only for the proposed method

    path = Path(directory)
    if not path.exists():
        raise ConfigError(f"{path}: no trained policy here (train one with `swervenav train`, "
                          f"pass --policy DIR, or use --method dwa|teb)")
    try:
        policy = Policy.load(path)
    except PolicyError as exc:
        raise ConfigError(str(exc)) from exc
    act_dim = int(policy.meta.get("act_dim", -1))
    want = obs_dim(policy_state(policy.meta))
    if policy.obs_dim != want or act_dim != 3 or policy.action_mode != "hierarchical":
        raise ConfigError(f"{path}: policy maps {policy.obs_dim} -> {act_dim} ({policy.action_mode}); "
                          f"the service needs the hierarchical {want} -> 3 policy")
    return policy


# ---- the process -----------------------------------------------------------------------




def build_parser() -> argparse.ArgumentParser:
    d = PolicyServiceConfig()
    p = argparse.ArgumentParser(
        prog="python -m services.policy",
        description="Local planner service: scan, imu, odom and waypoint in; cmd_vel out at 10 Hz "
        "(the SAC policy, DWA or TEB). No command on stale inputs.",
    )
    p.add_argument("--method", choices=METHODS, default=d.method, help=f"local planner (default: {d.method})")
    p.add_argument("--policy", default=d.policy, metavar="DIR",
                   help="proposed: policy directory with policy.pt and policy.json (default: services/policy/trained)")
    p.add_argument("--robots", type=robots, default=d.robots, help=f"robots 0..N-1 (default: {d.robots})")
    p.add_argument("--rate", type=positive, default=d.rate,
                   help=f"the sim's time scale, sim s per wall s (default: {d.rate:g})")
    p.add_argument("--trigger", choices=TRIGGERS, default=d.trigger,
                   help=f"scan: answer each new scan at once; timer: every --control-hz tick (default: {d.trigger})")
    p.add_argument("--control-hz", type=positive, default=d.control_hz,
                   help=f"[Hz sim] timer trigger: command rate (default: {d.control_hz:g})")
    p.add_argument("--deadline-ms", type=positive, default=d.deadline_ms,
                   help=f"[ms] inputs older than this are stale: no command (default: {d.deadline_ms:g})")
    p.add_argument("--waypoint-timeout-ms", type=positive, default=d.waypoint_timeout_ms,
                   help=f"[ms] no waypoint for this long: idle (default: {d.waypoint_timeout_ms:g})")
    p.add_argument("--shield", nargs="?", const="on", default="off", choices=SHIELD_MODES,
                   help="proposed: replace a command that would come within the margin of a LiDAR point by the "
                   "nearest safe one; 'dwa': let DWA drive for a while instead (services/planner/shield.yaml; "
                   "not part of the method; default: off)")
    p.add_argument("--robot", default=None, metavar="FILE", help="robot config file (default: the shipped robot)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)
    return p


def config_from_args(args: argparse.Namespace) -> PolicyServiceConfig:
    return PolicyServiceConfig(args.method, args.policy, args.robots, args.rate, args.control_hz,
                               args.deadline_ms, args.waypoint_timeout_ms, args.robot, bus_from_args(args),
                               args.trigger, False if args.shield == "off" else args.shield)


class PolicyService(FleetService):
    """The node, its inbox and the bus handles of one running policy service."""

    service = SERVICE

    def __init__(self, config: PolicyServiceConfig, node: PolicyNode):
        self.config = config
        self.wake = threading.Event()  # scan trigger: a scan arrived
        super().__init__(node, INBOX_SIZE, {
            "method": config.method, "robots": config.robots, "rate": float(config.rate),
            "trigger": config.trigger,
            "control_hz": float(config.control_hz), "deadline_ms": float(config.deadline_ms),
            "waypoint_timeout_ms": float(config.waypoint_timeout_ms), "robot": node.robot.name,
            "inbox_size": INBOX_SIZE,
        })
        if config.method == "proposed":
            self.params["policy"] = str(config.policy)[: msgs.MAX_STR]
            self.params["shield"] = {False: "off", True: "on"}.get(config.shield, config.shield)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key_expr = str(sample.key_expr)
        # Full: the busiest key's oldest sample is evicted, never the newest one.
        if self.inbox.put(key_expr, (key_expr, sample.payload.to_bytes(), time.monotonic())):
            self.node.drops.drop("queue_full")
        if key_expr.endswith("/scan"):
            self.wake.set()

    def serve(self, session: zenoh.Session, stop_event: threading.Event) -> None:
        handles: list[object] = [
            session.declare_subscriber(msgs.any_robot_key(t), self.on_sample)
            for t in SUBSCRIBES if t in msgs.ROBOT_TOPICS
        ]
        handles += [session.declare_subscriber(msgs.WORLD_RESET, self.on_sample),
                    session.declare_queryable(msgs.any_status_key(SERVICE), self.on_query)]
        self.start(session)
        log.info("policy: method %s, robot(s) %s, %g Hz x%g", self.config.method,
                 ", ".join(self.node.robot_ids()), self.config.control_hz, self.config.rate)
        period = 1.0 / (self.config.control_hz * self.config.rate)  # [s wall]
        pace = FixedRate(period)
        publishers = Publishers(session)
        by_scan = self.config.trigger == "scan"
        try:
            while not stop_event.is_set():
                if by_scan:  # cleared before the drain: a scan arriving during it wakes the next wait
                    self.wake.wait(period)
                    self.wake.clear()
                self.drain_and_sync(session)
                only = self.node.pending() if by_scan else None
                if only == []:
                    continue
                for k, msg in self.node.tick(time.monotonic(), time.time(), only):
                    publishers.put(k, encode(msg))
                    self.node.counters.add("published.cmd_vel")
                if not by_scan:
                    pace.sleep(stop_event)
        finally:
            self.stop()


def run(config: PolicyServiceConfig, stop_event: threading.Event) -> None:
    """Load the method, open the session and serve until ``stop_event`` is set."""
    robot = RobotConfig.load(config.robot)
    node = PolicyNode(config, robot, latches=LatchTable())  # stopped until the latch is read
    with open_session(config.bus) as session:
        PolicyService(config, node).serve(session, stop_event)


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    """Run the service; set ``stop_event`` (or SIGINT/SIGTERM) to stop it."""
    return service_main(argv, stop_event, build_parser, config_from_args, run)


if __name__ == "__main__":
    sys.exit(main())
