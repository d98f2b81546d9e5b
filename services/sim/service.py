"""`python -m services.sim`: the pybullet world as a bus service, one or more robots.

A thin process around :class:`SimNode` (bus-free: worlds, commands, watchdog, outputs),
which runs :class:`services.sim.world.PybulletWorld` for a scenario:

==============  ===================================  ==========================================
subscribes      swervenav/<robot>/wheel_cmd          WheelCmd, applied at the next step
                swervenav/<robot>/estop              EStop: the latch (refuses wheel commands)
                swervenav/world/reset                Reset: rebuild / restart the world
publishes       swervenav/<robot>/odom               Odom, every step (``--dt``, 40 Hz sim)
                swervenav/<robot>/imu                Imu, every step
                swervenav/<robot>/wheel_state        WheelState (measured), every step
                swervenav/<robot>/scan               Scan (36 sectors), every ``--scan-every``
                swervenav/<robot>/points             ScanPoints (hit points), with the scan
                swervenav/<robot>/collision          Collision, when a new contact starts
                swervenav/world/obstacles            Obstacles (static + movers), 1 Hz sim,
                                                     or with every scan when movers exist
queryable       swervenav/<robot>/status/sim         Status: counters, sim time, parameters
                swervenav/<robot>/latch/sim          EStop: this drive controller's latch
liveliness      swervenav/alive/sim/<robot>          while the robot is in the world
==============  ===================================  ==========================================

Robots are named ``0`` .. ``N-1`` and share one :class:`PybulletWorld`: their chassis
collide with each other and each one's LiDAR sees the others. Robot i starts at the
start pose of a task of the scenario: task (``--task`` + i), or the next one whose
start is at least a robot length plus a margin from every robot placed before it
(:func:`fleet_starts`; too many robots for the scenario's starts is a ConfigError).

Timing: one step advances every world by ``--dt`` (default 1/40 s = 3 physics substeps
at 120 Hz). Real time: a step every dt / ``--rate`` wall seconds (``--rate 4``: four
times faster than real time; an overrun is counted and skipped, never burst).
``--lockstep``: a step only once every robot has a new wheel command, or after
``--tick-ms`` without one (tests). Stamps are wall-clock times; the status carries
each robot's sim time (``sim_time_ms``).

LOOP LATENCY: a wheel command whose ``origin`` is a new scan stamp answers that scan;
the time from the scan's stamp to its arrival here is recorded per robot
(:class:`services.common.latency.LatencyWindow`, deadline one scan period of wall time)
and reported in the status as ``loop.p50_us``, ``loop.p99_us``, ``loop.max_us``,
``loop.answers``, ``loop.late`` beside ``scans``.

E-STOP: the sim stands in for the drive controller, so the latch is enforced here too
(``services/common/latch.py``): while a robot's e-stop is engaged, or before the sim
has read the latch from the bus at its start, every wheel command of that robot is
refused (counted as ``refused.estop``) and its wheel speeds are 0, the steering kept.

WATCHDOG: a wheel command is applied while it is fresh (received within
``--deadline-ms``, local monotonic time); after that every wheel speed is 0 (the
steering angles stay where they were commanded) until a fresh command arrives.

Zenoh callbacks only copy the payload into a bounded :class:`~services.common.inbox.Inbox`
(full: the busiest key's oldest sample is evicted and counted, ``dropped.queue_full``);
the loop validates (bad payloads are counted by reason, never applied) and steps.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh

from services.common import msgs
from services.common.args import integer, positive
from services.common.bus import BusConfig, Publishers, add_bus_args, bus_from_args, open_session
from services.common.latch import LatchTable
from services.common.latency import LatencyWindow
from services.common.kinematics import wrap_angle
from services.common.msgs import (
    BadMessage,
    Collision,
    Counters,
    DropCounter,
    EStop,
    Imu,
    Limits,
    Message,
    Obstacles,
    Odom,
    Reset,
    Scan,
    ScanPoints,
    ServiceState,
    Status,
    WheelCmd,
    WheelState,
    encode,
    key,
)
from services.common.process import FixedRate, FleetService, service_main
from services.common.robot import ConfigError, RobotConfig
from services.sim.lidar import LidarConfig, beams_body, normalise, reduce_scan
from services.sim.scenario import Scenario, load_scenario

log = logging.getLogger(__name__)

SERVICE = "sim"
SUBSCRIBES = ("wheel_cmd", "estop", "reset")
PUBLISHES = ("odom", "imu", "wheel_state", "scan", "points", "collision", "obstacles")
INBOX_SIZE = 1024  # queued input samples between two steps
OBSTACLES_PERIOD = 1.0  # [s sim] static-only worlds re-announce their obstacles this often


@dataclass(frozen=True)
class SimServiceConfig:
    """Options of the sim service (``--help`` lists them with units)."""

    scenario: str = "S1"  # shipped name (S1, S2, S3) or a scenario YAML
    robots: int = 1  # robots "0" .. "N-1"
    task: int = 0  # robot i starts at task (task + i) mod the scenario's task count
    rate: float = 1.0  # sim seconds per wall second (1: real time)
    lockstep: bool = False  # step on wheel commands (or every tick_ms) instead of the clock
    tick_ms: float = 100.0  # [ms] lockstep: step anyway after this long without commands
    dt: float = 1.0 / 40.0  # [s] sim time per step
    scan_every: int = 4  # steps per scan (10 Hz at the default dt)
    deadline_ms: float = 300.0  # [ms] a wheel command older than this is stale: wheels stop
    physics_hz: float = 120.0  # [Hz] pybullet substep rate
    seed: int = 0  # sensor noise seed (robot i uses seed + i)
    robot: str | None = None  # robot config file; None: the shipped robot
    bus: BusConfig = field(default_factory=BusConfig)


# ---- the core, no bus ------------------------------------------------------------------
START_CLEARANCE = 0.5  # [m] between two robots' footprint circles at their starts


def fleet_starts(scenario: Scenario, robot: RobotConfig, robots: int, first_task: int) -> list[int]:
    """Task indices whose start poses hold ``robots`` robots without overlap.

    Robot i takes task (first_task + i) mod T, or the next task in order whose start is
    at least d = L_diag + START_CLEARANCE from every start already taken (L_diag the
    footprint's diagonal, so two footprint circles never touch).
    """
    n = len(scenario.tasks)
    if not n:
        raise ConfigError(f"{scenario.source}: the scenario has no tasks (no start poses)")
    d_min = math.hypot(robot.footprint_length, robot.footprint_width) + START_CLEARANCE
    taken: list[int] = []
    for i in range(robots):
        for k in range(n):
            t = (first_task + i + k) % n
            start = scenario.tasks[t].start
            if t not in taken and all(math.dist(start[:2], scenario.tasks[u].start[:2]) >= d_min for u in taken):
                taken.append(t)
                break
        else:
            raise ConfigError(f"{scenario.source}: its {n} task starts hold only {len(taken)} robots "
                              f"{d_min:.2f} m apart, asked for {robots}")
    return taken


class RobotSlot:
    """One robot of the world: its newest wheel command, its watchdog and event state."""

    def __init__(self, robot_id: str, index: int, task: int, start: tuple[float, float, float],
                 loop_deadline: float = 0.1):
        self.id = robot_id
        self.index = index  # the robot's index in the world
        self.task = task
        self.start = start
        self.cmd: WheelCmd | None = None
        self.cmd_received = -math.inf  # [s] monotonic receive time of ``cmd``
        self.new_cmd = False  # a command arrived since the last step (lockstep)
        self.steer = np.zeros(4)  # [rad] last commanded steering, kept through a watchdog stop
        self.fresh = False  # the last step applied a fresh command
        self.touching: str | None = None  # obstacle in contact at the last step
        self.loop = LatencyWindow(loop_deadline)  # scan -> answering wheel command
        self.answered = 0.0  # origin of the newest answer seen
        self.scan_stamps: deque[float] = deque(maxlen=16)  # the newest scans' stamps: what an origin may name
        self.scans = 0

    def reset(self) -> None:
        self.cmd, self.cmd_received, self.new_cmd, self.fresh = None, -math.inf, False, False
        self.steer = np.zeros(4)
        self.touching = None


class SimNode:
    """Worlds, wheel commands, the watchdog and the outputs of one sim (no Zenoh here).

    :meth:`handle` takes one input payload, :meth:`step` advances every world by ``dt``
    and returns the ``(key, message)`` pairs to publish. Thread-safe where the service
    needs it: :meth:`status` and :meth:`robot_ids` may be called from Zenoh's threads.
    """

    def __init__(self, config: SimServiceConfig, robot: RobotConfig, lidar: LidarConfig = LidarConfig(),
                 latches: LatchTable | None = None):
        if not 1 <= config.robots <= msgs.MAX_ROBOTS:
            raise ConfigError(f"--robots must be in [1, {msgs.MAX_ROBOTS}], got {config.robots}")
        self.config = config
        self.robot = robot
        self.lidar = lidar
        self.limits = Limits.from_robot(robot)
        self.deadline = config.deadline_ms / 1e3  # [s]
        self.clock = time.time  # [s wall] stamps the scans
        self.scan_period = config.scan_every * config.dt / config.rate  # [s wall] the loop's deadline
        self.counters = Counters()
        self.drops = DropCounter()
        # The e-stop latch; a bare node (tests, tools) starts released, the service stopped.
        self.latches = latches if latches is not None else LatchTable.released()
        self._lock = threading.Lock()
        self._origins, self._dirs = beams_body(robot, lidar)
        self.steps = 0
        self.last_step = -math.inf  # [s] monotonic time of the last step
        self.reset_id = -1
        self.task = config.task  # robot 0's task (a reset may move it)
        self.scenario: Scenario = load_scenario(config.scenario)
        self.scenario_name = config.scenario
        self.slots: dict[str, RobotSlot] = {}
        self.world = None  # the PybulletWorld of every robot
        self._build(self.scenario, config.robots)

    # ---- worlds ----------------------------------------------------------------------
    def _build(self, scenario: Scenario, robots: int) -> None:
        """(Re)create the world with every robot at its task start."""
        from services.sim.world import PybulletWorld

        tasks = fleet_starts(scenario, self.robot, robots, self.task)
        slots: dict[str, RobotSlot] = {}
        for i, task in enumerate(tasks):
            start = tuple(float(v) for v in scenario.tasks[task].start)
            slots[str(i)] = RobotSlot(str(i), i, task, start, self.scan_period)
        world = PybulletWorld(self.robot, scenario, self.lidar, self.config.physics_hz, seed=self.config.seed,
                              robots=robots)
        try:
            world.reset_all([sl.start for sl in slots.values()])
        except BaseException:
            world.close()
            raise
        with self._lock:
            old, self.world = self.world, world
            self.slots = slots
            self.scenario = scenario
        if old is not None:
            old.close()
        self._static = _static_obstacles(scenario)
        self._next_obstacles = 0.0  # [s sim] announce at the next step

    def _move_task(self, task: int) -> None:
        """Robot 0 to task ``task``'s start, the others to the next free starts (as at start-up)."""
        if task >= len(self.scenario.tasks):
            raise ConfigError(f"reset: {self.scenario_name} has tasks 0..{len(self.scenario.tasks) - 1}, not {task}")
        tasks = fleet_starts(self.scenario, self.robot, len(self.slots), task)
        with self._lock:
            for sl, t in zip(self.slots.values(), tasks):
                sl.task, sl.start = t, tuple(float(v) for v in self.scenario.tasks[t].start)
        self.task = task

    def robot_ids(self) -> list[str]:
        with self._lock:
            return list(self.slots)

    def close(self) -> None:
        with self._lock:
            world, self.world, self.slots = self.world, None, {}
        if world is not None:
            world.close()

    def apply_reset(self, msg: Reset) -> None:
        """Restart every robot at its task start (robot 0 at task ``msg.task`` if given); a new
        scenario or robot count rebuilds."""
        if msg.scenario == self.scenario_name and msg.robots == len(self.slots):
            if 0 <= msg.task != self.task:
                self._move_task(msg.task)
            self.world.reset_all([sl.start for sl in self.slots.values()])
            for sl in self.slots.values():
                sl.reset()
            self._next_obstacles = 0.0
        else:
            scenario = load_scenario(msg.scenario)  # ConfigError: the caller drops the message
            if msg.task >= len(scenario.tasks):
                raise ConfigError(f"reset: {msg.scenario} has tasks 0..{len(scenario.tasks) - 1}, not {msg.task}")
            self.task = msg.task if msg.task >= 0 else self.task
            self._build(scenario, msg.robots)
            self.scenario_name = msg.scenario
        self.reset_id = msg.id
        self.counters.add("resets")
        log.info("world reset %d: scenario %s, %d robot(s)", msg.id, self.scenario_name, len(self.slots))

    # ---- inputs ----------------------------------------------------------------------
    def handle(self, key_expr: str, payload: bytes, received: float,
               received_wall: float | None = None) -> Message | None:
        """Validate and take one input sample (received at monotonic ``received``, wall
        ``received_wall``); return the message, or None if dropped."""
        try:
            robot_id, topic = msgs.parse_key(key_expr)
        except ValueError:
            self.drops.drop("key")
            return None
        if topic == "reset":
            try:
                reset = msgs.decode(Reset, payload)
                if reset.id == self.reset_id:
                    self.counters.add("received.reset")
                    self.counters.add("duplicate.reset")
                    return reset
                self.apply_reset(reset)
            except BadMessage as exc:
                self._drop(topic, exc)
                return None
            except ConfigError as exc:
                self._drop(topic, BadMessage("scenario", str(exc)))
                return None
            self.counters.add("received.reset")
            return reset
        if topic == "estop":
            return self._estop(robot_id, payload)
        if topic != "wheel_cmd":
            self.drops.drop("key")
            return None
        slot = self.slots.get(robot_id)
        try:
            cmd = msgs.decode(WheelCmd, payload, limits=self.limits)
        except BadMessage as exc:
            self._drop(topic, exc)
            return None
        if slot is None:
            self.drops.drop("robot")
            return None
        if self.latches.engaged(robot_id):  # the drive controller's own latch: never applied
            slot.cmd, slot.new_cmd = None, True
            self.counters.add("refused.estop")
            return None
        slot.cmd, slot.cmd_received, slot.new_cmd = cmd, received, True
        self.counters.add("received.wheel_cmd")
        # The first answer to a scan this sim published (a forged origin is no latency).
        if cmd.origin > slot.answered and received_wall is not None and cmd.origin in slot.scan_stamps:
            slot.answered = cmd.origin
            slot.loop.add(received_wall - cmd.origin)
        return cmd

    def _estop(self, robot_id: str, payload: bytes) -> EStop | None:
        try:
            msg = msgs.decode(EStop, payload)
        except BadMessage as exc:
            self._drop("estop", exc)
            return None
        self.counters.add("received.estop")
        if self.latches.apply(robot_id, msg):
            self.counters.add("estop.engaged" if msg.engaged else "estop.released")
            (log.warning if msg.engaged else log.info)("robot %s: e-stop %s (%s)", robot_id,
                                                      "ENGAGED" if msg.engaged else "released", msg.reason)
        slot = self.slots.get(robot_id)
        if msg.engaged and slot is not None:
            slot.cmd = None  # a command taken before the stop is not applied after it
        return msg

    def _drop(self, topic: str, exc: BadMessage) -> None:
        first = self.drops.get(exc.reason) == 0
        self.drops.drop(exc)
        (log.warning if first else log.debug)("dropped a %s message: %s", topic, exc)

    def due(self, now: float) -> bool:
        """Lockstep: every robot has a new command, or ``tick_ms`` passed since the last step."""
        if now - self.last_step >= self.config.tick_ms / 1e3:
            return True
        return all(s.new_cmd for s in self.slots.values())

    # ---- one step --------------------------------------------------------------------
    def step(self, now: float, stamp: float) -> list[tuple[str, Message]]:
        """Advance every world by ``dt`` at monotonic time ``now``; the messages to publish."""
        self.last_step = now
        self.steps += 1
        self.counters.add("steps")
        out: list[tuple[str, Message]] = []
        scan_due = (self.steps - 1) % self.config.scan_every == 0
        slots = list(self.slots.values())
        steer, speed = np.zeros((len(slots), 4)), np.zeros((len(slots), 4))
        for i, slot in enumerate(slots):
            engaged = self.latches.engaged(slot.id)
            fresh = not engaged and slot.cmd is not None and now - slot.cmd_received <= self.deadline
            if fresh:
                slot.steer = np.asarray(slot.cmd.steer, dtype=float)
                speed[i] = slot.cmd.speed
            elif slot.fresh and not engaged:
                self.counters.add("watchdog_stops")
                log.warning("robot %s: no fresh wheel command for %.0f ms, wheels stopped",
                            slot.id, self.deadline * 1e3)
            steer[i] = slot.steer
            slot.fresh, slot.new_cmd = fresh, False
        states = self.world.step_all(steer, speed, self.config.dt) if slots else []
        for slot, state in zip(slots, states):
            try:
                out += self._robot_outputs(slot, state, stamp, scan_due)
            except BadMessage as exc:  # a non-finite physics state: nothing is published
                self.counters.add("errors.state")
                log.error("robot %s: invalid state, not published: %s", slot.id, exc)
        world_time = self.world.time if self.world is not None else 0.0
        if world_time >= self._next_obstacles or (self.scenario.dynamic and scan_due):
            out.append((msgs.WORLD_OBSTACLES, self.obstacles(stamp)))
            self._next_obstacles = world_time + OBSTACLES_PERIOD
        return out

    def _robot_outputs(self, slot: RobotSlot, state, stamp: float, scan_due: bool) -> list[tuple[str, Message]]:
        rid = slot.id
        out: list[tuple[str, Message]] = [
            (key(rid, "odom"), Odom(stamp, state.x, state.y, float(wrap_angle(state.yaw)),
                                    state.vx, state.vy, state.wz)),
            (key(rid, "imu"), Imu(stamp, *map(float, self.world.imu(slot.index)))),
            (key(rid, "wheel_state"), WheelState(stamp, state.steer, state.speed)),
        ]
        if state.collision is not None and state.collision != slot.touching:
            out.append((key(rid, "collision"), Collision(stamp, state.collision, state.struck)))
            self.counters.add("collisions")
            log.warning("robot %s: collision with %s", rid, state.collision)
        slot.touching = state.collision
        if scan_due:
            ranges = self.world.scan_ranges(slot.index)
            sectors, min_clear = reduce_scan(self.robot, self.lidar, ranges)
            # The world adds range noise to misses too (they read max_range - |noise|): only a
            # range short of max_range by 5 sigma is a hit (issue 29: misses drawn at ~10 m).
            hit = ranges < self.lidar.max_range - 5 * self.lidar.noise_std - 1e-6
            pts = self._origins[hit] + ranges[hit, None] * self._dirs[hit]
            # Stamped once the ray cast is done, so the loop latency starts at publishing.
            scan_stamp = max(stamp, self.clock())
            out.append((key(rid, "scan"), Scan(scan_stamp, normalise(sectors, self.lidar), self.lidar.max_range,
                                               float(min_clear))))
            out.append((key(rid, "points"), ScanPoints(scan_stamp, pts)))
            slot.scan_stamps.append(scan_stamp)
            slot.scans += 1
        return out

    def obstacles(self, stamp: float) -> Obstacles:
        """Every obstacle now: the static ones (walls included) and the movers at their poses."""
        circles, boxes = list(self._static[0]), list(self._static[1])
        if self.world is not None:
            for d, (_, x, y, yaw) in zip(self.scenario.dynamic, self.world.dynamic_poses()):
                if d.type == "worker":
                    circles.append((x, y, d.radius))
                else:
                    boxes.append((x, y, d.size[0], d.size[1], float(wrap_angle(yaw))))
        return Obstacles(stamp, circles, boxes)

    # ---- health ----------------------------------------------------------------------
    def status(self, robot_id: str, stamp: float, state: ServiceState,
               params: dict[str, bool | int | float | str]) -> Status:
        counters = self.counters.snapshot()
        drops = self.drops.snapshot()
        counters.update({f"dropped.{k}": v for k, v in drops.items()})
        counters["dropped"] = sum(drops.values())
        with self._lock:
            slot = self.slots.get(robot_id)
        if slot is None:
            return Status(stamp, SERVICE, "error", counters, f"robot {robot_id} is not in the world", params)
        counters["sim_time_ms"] = int(round(self.world.time * 1e3))
        counters["scans"] = slot.scans
        counters.update(slot.loop.counters())
        if state == "running" and not slot.fresh:
            state = "protective_stop"
        s = self.world.bodies[slot.index].state
        commands = "fresh" if slot.fresh else "stale: wheels stopped"
        detail = (f"scenario={self.scenario_name} task={slot.task} t={self.world.time:.2f}s "
                  f"pose=({s.x:.2f}, {s.y:.2f}, {s.yaw:.2f}) wheel_cmd={commands} "
                  f"estop={self.latches.engaged(robot_id)}")
        return Status(stamp, SERVICE, state, counters, detail, {**params, "task": slot.task})


def _static_obstacles(scn: Scenario) -> tuple[list[tuple[float, float, float]], list[tuple[float, ...]]]:
    circles = [(float(c.center[0]), float(c.center[1]), float(c.radius)) for c in scn.cylinders()]
    boxes = [(float(b.center[0]), float(b.center[1]), float(b.size[0]), float(b.size[1]),
              float(wrap_angle(b.yaw))) for b in scn.boxes()]
    return circles, boxes


# ---- the process -----------------------------------------------------------------------




def build_parser() -> argparse.ArgumentParser:
    d = SimServiceConfig()
    p = argparse.ArgumentParser(
        prog="python -m services.sim",
        description="Simulator service: pybullet world(s), wheel_cmd in; odom, imu, wheel_state, "
        "scan, points, collisions and obstacles out, with a stale-command watchdog.",
    )
    p.add_argument("--scenario", default=d.scenario, help=f"shipped name or scenario YAML (default: {d.scenario})")
    p.add_argument("--robots", type=integer(1, msgs.MAX_ROBOTS), default=d.robots,
                   help=f"robots 0..N-1, all in one world (default: {d.robots})")
    p.add_argument("--task", type=integer(0, 1_000_000), default=d.task,
                   help=f"robot i starts at task (TASK + i) of the scenario (default: {d.task})")
    p.add_argument("--rate", type=positive, default=d.rate,
                   help=f"sim seconds per wall second, 1 = real time (default: {d.rate:g})")
    p.add_argument("--lockstep", action="store_true",
                   help="step only when every robot has a new wheel command (or every --tick-ms)")
    p.add_argument("--tick-ms", type=positive, default=d.tick_ms,
                   help=f"[ms] lockstep: step anyway after this long (default: {d.tick_ms:g})")
    p.add_argument("--dt", type=positive, default=d.dt, help=f"[s] sim time per step (default: {d.dt:g})")
    p.add_argument("--scan-every", type=integer(1, 1000), default=d.scan_every,
                   help=f"steps per scan (default: {d.scan_every})")
    p.add_argument("--deadline-ms", type=positive, default=d.deadline_ms,
                   help=f"[ms] wheel commands older than this stop the wheels (default: {d.deadline_ms:g})")
    p.add_argument("--physics-hz", type=positive, default=d.physics_hz,
                   help=f"[Hz] physics substep rate (default: {d.physics_hz:g})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"sensor noise seed (default: {d.seed})")
    p.add_argument("--robot", default=None, metavar="FILE", help="robot config file (default: the shipped robot)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)
    return p


def config_from_args(args: argparse.Namespace) -> SimServiceConfig:
    return SimServiceConfig(args.scenario, args.robots, args.task, args.rate, args.lockstep, args.tick_ms,
                            args.dt, args.scan_every, args.deadline_ms, args.physics_hz, args.seed,
                            args.robot, bus_from_args(args))


class SimService(FleetService):
    """The node, its inbox and the bus handles of one running sim."""

    service = SERVICE

    def __init__(self, config: SimServiceConfig, node: SimNode):
        self.config = config
        self.wake = threading.Event()  # lockstep: a command arrived
        super().__init__(node, INBOX_SIZE, {
            "scenario": config.scenario, "robots": config.robots, "rate": float(config.rate),
            "lockstep": config.lockstep, "dt": float(config.dt), "scan_every": config.scan_every,
            "deadline_ms": float(config.deadline_ms), "physics_hz": float(config.physics_hz),
            "robot": node.robot.name, "inbox_size": INBOX_SIZE,
        })
        self._publishers: Publishers | None = None  # declared in serve()

    # ---- Zenoh callbacks (Zenoh's threads: copy and return) ---------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        key_expr = str(sample.key_expr)
        # Full: the busiest key's oldest sample is evicted, never the newest command.
        if self.inbox.put(key_expr, (key_expr, sample.payload.to_bytes(), time.monotonic(), time.time())):
            self.node.drops.drop("queue_full")
        self.wake.set()

    def live_params(self) -> dict[str, bool | int | float | str]:
        return {**super().live_params(), "scenario": self.node.scenario_name}

    # ---- loop ------------------------------------------------------------------------
    def publish(self, session: zenoh.Session, out: list[tuple[str, Message]]) -> None:
        if self._publishers is None:
            self._publishers = Publishers(session)
        for k, msg in out:
            self._publishers.put(k, encode(msg))
            self.node.counters.add(f"published.{msgs.parse_key(k)[1]}")

    def serve(self, session: zenoh.Session, stop_event: threading.Event) -> None:
        handles: list[object] = [
            session.declare_subscriber(msgs.any_robot_key("wheel_cmd"), self.on_sample),
            session.declare_subscriber(msgs.any_robot_key("estop"), self.on_sample),
            session.declare_subscriber(msgs.WORLD_RESET, self.on_sample),
            session.declare_queryable(msgs.any_status_key(SERVICE), self.on_query),
        ]
        self.start(session)
        log.info("sim: %s, robot(s) %s, %s", self.node.scenario_name, ", ".join(self.node.robot_ids()),
                 "lockstep" if self.config.lockstep else f"rate x{self.config.rate:g}")
        pace = FixedRate(self.config.dt / self.config.rate)  # [s wall]
        try:
            while not stop_event.is_set():
                self.drain_and_sync(session)
                now = time.monotonic()
                if self.config.lockstep:
                    if self.node.due(now):
                        self.publish(session, self.node.step(now, time.time()))
                    self.wake.clear()
                    self.wake.wait(max(self.config.tick_ms / 1e3 - (time.monotonic() - self.node.last_step), 0.0))
                    continue
                self.publish(session, self.node.step(now, time.time()))
                if pace.sleep(stop_event):
                    self.node.counters.add("overruns")
        finally:
            self.stop()


def run(config: SimServiceConfig, stop_event: threading.Event) -> None:
    """Build the worlds, open the session and serve until ``stop_event`` is set."""
    robot = RobotConfig.load(config.robot)
    node = SimNode(config, robot, latches=LatchTable())  # stopped until the latch is read
    try:
        with open_session(config.bus) as session:
            SimService(config, node).serve(session, stop_event)
    finally:
        node.close()


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    """Run the service; set ``stop_event`` (or SIGINT/SIGTERM) to stop it."""
    return service_main(argv, stop_event, build_parser, config_from_args, run)


if __name__ == "__main__":
    sys.exit(main())
