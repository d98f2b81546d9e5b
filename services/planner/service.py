"""`python -m services.planner`: the A* global planner and waypoint follower as a bus service.

A thin process around :class:`PlannerNode` (bus-free), which keeps, per robot, a goal,
its A* path (:class:`services.planner.astar.GlobalPlanner` on the scenario's inflated
grid) and a :class:`services.planner.follower.WaypointFollower` (the carrot
``--lookahead`` metres ahead along the path):

==============  ===================================  ==========================================
subscribes      swervenav/<robot>/goal               Goal: plan from the newest odometry
                swervenav/<robot>/cancel             Cancel: drop the goal (state idle)
                swervenav/<robot>/odom               Odom: where the robot is
                swervenav/<robot>/collision          Collision: re-plan from here
                swervenav/world/obstacles            Obstacles: movers become re-plan blockers
                swervenav/world/reset                Reset: new scenario / robots, all idle
publishes       swervenav/<robot>/path               Path, on every (re)plan and every 2 s
                swervenav/<robot>/waypoint           Waypoint, every tick while driving
                swervenav/<robot>/progress           Progress, every tick (10 Hz sim)
queryable       swervenav/<robot>/status/planner     Status: counters, the last error
liveliness      swervenav/alive/planner/<robot>      for every robot served
==============  ===================================  ==========================================

States (:class:`services.common.msgs.Progress`): ``idle`` (no goal, cancelled, reset),
``active`` (a path, waypoints flowing while the odometry is fresh; once within
``--goal-tol`` of the goal, the final approach: for at most ``--dock-time`` the waypoint
is the goal itself with ``dock`` set, and the policy service drives the docking
controller of :mod:`services.planner.dock` instead of the local method), ``reached``
(within the docking tolerance, 0.05 m, or the approach time is up: no more waypoints, so
the policy goes quiet and the fuzzy watchdog stops the robot), ``failed`` (:class:`PlanningError`: the goal is outside
the map, in an obstacle or unreachable; ``detail`` says which; never a crash).

Re-planning, kept simple: from the robot's pose, for the same goal, when

- the robot collided,
- it made no progress (remaining path length down by ``STUCK_PROGRESS``) for
  ``--stuck-s`` seconds of sim time (ticks x period), or
- it is more than ``OFF_PATH`` metres from its path;

the scenario's movers (the ``obstacles`` the sim announces beyond the static map) near
the robot close their cells for that plan; if no path avoids them, the plan ignores them.

Time: the loop ticks at ``--rate-hz`` x ``--rate`` wall Hz (``--rate`` the sim's time
scale), so rates and the stuck timer hold in sim time.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from services.common import msgs
from services.common.args import non_negative, positive, robots
from services.common.bus import BusConfig, Publishers, add_bus_args, bus_from_args, open_session
from services.common.msgs import (
    BadMessage,
    Cancel,
    Collision,
    Counters,
    DropCounter,
    Goal,
    Message,
    Obstacles,
    Odom,
    Progress,
    Reset,
    ServiceState,
    Status,
    Waypoint,
    encode,
    key,
)
from services.common.process import FixedRate, FleetService, service_main
from services.common.robot import ConfigError, RobotConfig
from services.planner.astar import GlobalPlanner, PlanningError
from services.planner.dock import DockSettings
from services.planner.follower import LOOKAHEAD, WaypointFollower
from services.sim.scenario import Scenario, load_scenario

log = logging.getLogger(__name__)

SERVICE = "planner"
SUBSCRIBES = ("goal", "cancel", "odom", "collision", "obstacles", "reset")
PUBLISHES = ("path", "waypoint", "progress")
INBOX_SIZE = 1024
STUCK_PROGRESS = 0.3  # [m] remaining path length must drop this much within --stuck-s
OFF_PATH = 1.5  # [m] farther than this from the path: re-plan
BLOCKER_RANGE = 6.0  # [m] movers within this distance of the robot block a re-plan
PATH_REPEAT = 2.0  # [s wall] the current path is re-published this often (late joiners)


@dataclass(frozen=True)
class PlannerServiceConfig:
    """Options of the planner service (``--help`` lists them with units)."""

    scenario: str = "S1"  # shipped name or scenario YAML (the sim's)
    robots: int = 1  # robots "0" .. "N-1"
    rate: float = 1.0  # the sim's time scale (sim seconds per wall second)
    rate_hz: float = 10.0  # [Hz sim] waypoint / progress rate
    lookahead: float = LOOKAHEAD  # [m] local goal distance along the path
    goal_tol: float = 0.2  # [m] reached within this distance of the goal
    stuck_s: float = 10.0  # [s sim] no progress for this long: re-plan
    odom_timeout_ms: float = 500.0  # [ms wall] older odometry: no waypoints
    resolution: float = 0.1  # [m] grid cell
    robot: str | None = None  # robot config file; None: the shipped robot
    bus: BusConfig = field(default_factory=BusConfig)
    dock_time: float = 3.0  # [s sim] after arriving, the final approach onto the goal for at most this long (0: none)


# ---- the core, no bus ------------------------------------------------------------------
@dataclass
class RobotPlan:
    """One robot's goal, path, follower and progress."""

    id: str
    odom: Odom | None = None
    odom_received: float = -math.inf  # [s] monotonic
    goal: Goal | None = None
    state: msgs.ProgressState = "idle"
    detail: str = ""
    path: object | None = None  # services.planner.astar.Path
    follower: WaypointFollower | None = None
    arc: np.ndarray | None = None  # [m] arc length at each path point
    replans: int = 0
    replan_reason: str = ""  # non-empty: re-plan at the next tick
    best_remaining: float = math.inf  # [m] stuck detection
    ticks_since_progress: int = 0
    path_sent: float = -math.inf  # [s] monotonic time the path was last published
    dock_ticks: int = -1  # ticks of the final approach so far (-1: not arrived yet)

    def remaining(self) -> float:
        if self.follower is None:
            return 0.0
        return max(self.follower.length - self.follower.s, 0.0)


class PlannerNode:
    """Goals -> A* paths -> waypoints and progress for every robot (no Zenoh here)."""

    def __init__(self, config: PlannerServiceConfig, robot: RobotConfig):
        self.config = config
        self.robot = robot
        self.counters = Counters()
        self.drops = DropCounter()
        self._lock = threading.Lock()
        self.period = 1.0 / config.rate_hz  # [s sim] per tick
        self.stuck_ticks = max(1, int(round(config.stuck_s / self.period)))
        self.dock_ticks = int(round(config.dock_time / self.period))
        self.odom_timeout = config.odom_timeout_ms / 1e3  # [s]
        self.scenario_name = config.scenario
        self.scenario = load_scenario(config.scenario)
        self.planner = self._make_planner(self.scenario)
        self.movers: np.ndarray = np.zeros((0, 3))  # (M, 3) x, y, radius [m] of non-static obstacles
        self.reset_id = -1
        self.robots: dict[str, RobotPlan] = {}
        self._set_robots(config.robots)

    def _make_planner(self, scenario: Scenario) -> GlobalPlanner:
        planner = GlobalPlanner(scenario, self.robot, resolution=self.config.resolution)
        statics = scenario.circles()
        self._static_circles = {tuple(np.round(c, 2)) for c in statics}
        self._static_boxes = {(round(b.center[0], 2), round(b.center[1], 2)) for b in scenario.boxes()}
        return planner

    def _set_robots(self, n: int) -> None:
        with self._lock:
            self.robots = {str(i): self.robots.get(str(i), RobotPlan(str(i))) for i in range(n)}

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
            msg = msgs.decode(msgs.message_of(topic), payload)
        except BadMessage as exc:
            first = self.drops.get(exc.reason) == 0
            self.drops.drop(exc)
            (log.warning if first else log.debug)("dropped a %s message: %s", topic, exc)
            return None
        if isinstance(msg, Reset):  # counted once: received, or dropped (an unknown scenario)
            if self._reset(msg):
                self.counters.add("received.reset")
            return msg
        if isinstance(msg, Obstacles):
            self.counters.add("received.obstacles")
            self._movers(msg)
            return msg
        r = self.robots.get(robot_id)
        if r is None:
            self.drops.drop("robot")
            return None
        self.counters.add(f"received.{topic}")
        if isinstance(msg, Odom):
            r.odom, r.odom_received = msg, received
        elif isinstance(msg, Goal):
            self._new_goal(r, msg)
        elif isinstance(msg, Cancel):
            if r.goal is not None and msg.id in (0, r.goal.id) and r.state in ("active", "failed"):
                log.info("robot %s: goal %d cancelled", r.id, r.goal.id)
                self._idle(r, "cancelled")
                self.counters.add("cancelled")
        elif isinstance(msg, Collision):
            if r.state == "active":
                r.replan_reason = f"collision with {msg.other}"
        return msg

    def _new_goal(self, r: RobotPlan, goal: Goal) -> None:
        old = r.goal
        if old is not None and (old.id, old.x, old.y) == (goal.id, goal.x, goal.y):
            self.counters.add("duplicate.goal")
            return
        log.info("robot %s: goal %d at (%.2f, %.2f)", r.id, goal.id, goal.x, goal.y)
        r.goal, r.state, r.detail = goal, "active", "planning"
        r.path = r.follower = r.arc = None
        r.replans, r.replan_reason = 0, "new goal"
        r.best_remaining, r.ticks_since_progress = math.inf, 0

    def _idle(self, r: RobotPlan, detail: str) -> None:
        r.state, r.detail = "idle", detail
        r.path = r.follower = r.arc = None
        r.replan_reason = ""

    def _reset(self, msg: Reset) -> bool:
        """Apply a reset; False if it names a scenario that cannot be loaded (dropped)."""
        if msg.id == self.reset_id:
            self.counters.add("duplicate.reset")
            return True
        if msg.scenario != self.scenario_name:
            try:
                scenario = load_scenario(msg.scenario)
                planner = self._make_planner(scenario)  # ConfigError too: a grid beyond MAX_GRID_CELLS
            except ConfigError as exc:
                self.drops.drop("scenario")
                log.warning("reset %d ignored: %s", msg.id, exc)
                return False
            self.scenario, self.scenario_name, self.planner = scenario, msg.scenario, planner
        self.reset_id = msg.id
        self._set_robots(msg.robots)
        for r in self.robots.values():
            r.goal = None
            r.odom, r.odom_received = None, -math.inf
            self._idle(r, "reset")
        self.movers = np.zeros((0, 3))
        log.info("reset %d: scenario %s, %d robot(s)", msg.id, self.scenario_name, msg.robots)
        return True

    def _movers(self, msg: Obstacles) -> None:
        """Obstacles the scenario's static map does not hold: circles (x, y, r) [m]."""
        out = [c for c in msg.circles if tuple(np.round(c, 2)) not in self._static_circles]
        for cx, cy, length, width, _ in msg.boxes:
            if (round(cx, 2), round(cy, 2)) not in self._static_boxes:
                out.append((cx, cy, 0.5 * math.hypot(length, width)))
        self.movers = np.asarray(out, dtype=float).reshape(-1, 3)

    # ---- planning --------------------------------------------------------------------
    def _plan(self, r: RobotPlan, reason: str) -> bool:
        """Plan from the robot's pose to its goal; False (state failed) on a PlanningError."""
        assert r.goal is not None and r.odom is not None
        start, goal = (r.odom.x, r.odom.y), (r.goal.x, r.goal.y)
        first = r.path is None and reason == "new goal"
        near = self.movers[np.hypot(self.movers[:, 0] - start[0], self.movers[:, 1] - start[1])
                           <= BLOCKER_RANGE] if len(self.movers) and not first else np.zeros((0, 3))
        path = None
        try:
            if len(near):
                self.planner.clear_blocked()
                for x, y, radius in near:
                    self.planner.blocked([(x, y)], radius)
                try:
                    path = self.planner.plan(start, goal)
                except PlanningError:
                    path = None  # no way around the movers now: plan on the static map
                finally:
                    self.planner.clear_blocked()
            if path is None:
                path = self.planner.plan(start, goal)
        except PlanningError as exc:
            r.state, r.detail = "failed", str(exc)
            r.path = r.follower = r.arc = None
            self.counters.add("planning_errors")
            log.warning("robot %s: goal %d: %s", r.id, r.goal.id, exc)
            return False
        r.path = path
        r.follower = WaypointFollower(path, lookahead=self.config.lookahead)
        seg = np.linalg.norm(np.diff(path.points, axis=0), axis=1)
        r.arc = np.concatenate([[0.0], np.cumsum(seg)])
        r.state, r.detail = "active", f"path {path.length:.2f} m ({reason})"
        if not first:
            r.replans += 1
            self.counters.add("replans")
        r.best_remaining, r.ticks_since_progress = math.inf, 0
        r.path_sent = -math.inf
        r.dock_ticks = -1
        self.counters.add("plans")
        log.info("robot %s: goal %d: %s, %d points", r.id, r.goal.id, r.detail, len(path.points))
        return True

    # ---- one tick --------------------------------------------------------------------
    def tick(self, now: float, stamp: float) -> list[tuple[str, Message]]:
        """One planner tick at monotonic time ``now``; the ``(key, message)`` pairs to publish."""
        out: list[tuple[str, Message]] = []
        self.counters.add("ticks")
        for r in list(self.robots.values()):
            out += self._tick_robot(r, now, stamp)
        return out

    def _tick_robot(self, r: RobotPlan, now: float, stamp: float) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        fresh = r.odom is not None and now - r.odom_received <= self.odom_timeout
        distance = math.hypot(r.goal.x - r.odom.x, r.goal.y - r.odom.y) if r.goal and r.odom else 0.0
        if r.state == "active" and fresh:
            if r.replan_reason:
                reason, r.replan_reason = r.replan_reason, ""
                self._plan(r, reason)
            if r.state == "active" and (r.dock_ticks >= 0 or distance <= self.config.goal_tol):
                out += self._arrive(r, distance, stamp)
            elif r.state == "active" and r.follower is not None:
                out += self._follow(r, now, stamp)
        elif r.state == "active":
            r.detail = "waiting for odometry"
        if r.path is not None and now - r.path_sent >= PATH_REPEAT:
            pts = np.asarray(r.path.points)
            out.append((key(r.id, "path"), msgs.Path(stamp, pts, float(r.path.length))))
            r.path_sent = now
        remaining = r.remaining() if r.state == "active" else 0.0
        goal_id = r.goal.id if r.goal is not None else 0
        out.append((key(r.id, "progress"), Progress(stamp, goal_id, r.state, remaining, distance,
                                                      r.replans, r.detail[: msgs.MAX_STR])))
        return out

    def _arrive(self, r: RobotPlan, distance: float, stamp: float) -> list[tuple[str, Message]]:
        """Arrived within the goal tolerance: the final approach (a ``dock`` waypoint on the goal)
        until within DockSettings.tol or ``dock_time``, then reached (the policy service idles:
        no waypoint, zero command)."""
        if r.dock_ticks < 0:
            log.info("robot %s: goal %d: arrived (%.2f m), final approach", r.id, r.goal.id, distance)
            r.dock_ticks = 0
        if distance <= DockSettings.tol or r.dock_ticks >= self.dock_ticks:
            r.state, r.detail = "reached", f"within {distance:.2f} m of the goal"
            r.follower = None
            self.counters.add("reached")
            log.info("robot %s: goal %d reached (%.2f m)", r.id, r.goal.id, distance)
            return []
        r.dock_ticks += 1
        r.detail = f"final approach, {distance:.2f} m"
        index = min(len(r.arc) - 1 if r.arc is not None else 0, msgs.MAX_PATH_POINTS)
        return [(key(r.id, "waypoint"), Waypoint(stamp, float(r.goal.x), float(r.goal.y), index, dock=True))]

    def _follow(self, r: RobotPlan, now: float, stamp: float) -> list[tuple[str, Message]]:
        f = r.follower
        x, y = r.odom.x, r.odom.y
        carrot = f.local_goal(x, y)
        remaining = r.remaining()
        if remaining < r.best_remaining - STUCK_PROGRESS:
            r.best_remaining, r.ticks_since_progress = remaining, 0
        else:
            r.ticks_since_progress += 1
        off = float(np.linalg.norm(f.point_at(f.s) - (x, y)))
        if r.ticks_since_progress >= self.stuck_ticks:
            r.replan_reason = f"no progress for {self.config.stuck_s:g} s"
        elif off > OFF_PATH:
            r.replan_reason = f"{off:.1f} m off the path"
        s_carrot = min(f.s + f.lookahead, f.length)
        index = int(min(np.searchsorted(r.arc, s_carrot - 1e-9), len(r.arc) - 1))
        return [(key(r.id, "waypoint"), Waypoint(stamp, float(carrot[0]), float(carrot[1]),
                                                 min(index, msgs.MAX_PATH_POINTS)))]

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
        goal = f"goal {r.goal.id} ({r.goal.x:.2f}, {r.goal.y:.2f})" if r.goal else "no goal"
        detail = f"{r.state}: {goal}; {r.detail}; replans {r.replans}"
        return Status(stamp, SERVICE, state, counters, detail[: msgs.MAX_STR], params)


# ---- the process -----------------------------------------------------------------------




def build_parser() -> argparse.ArgumentParser:
    d = PlannerServiceConfig()
    p = argparse.ArgumentParser(
        prog="python -m services.planner",
        description="Global planner service: goal + odom in; A* path, waypoint and progress out.",
    )
    p.add_argument("--scenario", default=d.scenario, help=f"shipped name or scenario YAML (default: {d.scenario})")
    p.add_argument("--robots", type=robots, default=d.robots, help=f"robots 0..N-1 (default: {d.robots})")
    p.add_argument("--rate", type=positive, default=d.rate,
                   help=f"the sim's time scale, sim s per wall s (default: {d.rate:g})")
    p.add_argument("--rate-hz", type=positive, default=d.rate_hz,
                   help=f"[Hz sim] waypoint and progress rate (default: {d.rate_hz:g})")
    p.add_argument("--lookahead", type=positive, default=d.lookahead,
                   help=f"[m] local goal distance along the path (default: {d.lookahead:g})")
    p.add_argument("--goal-tol", type=positive, default=d.goal_tol,
                   help=f"[m] goal reached within this distance (default: {d.goal_tol:g})")
    p.add_argument("--dock-time", type=non_negative, default=d.dock_time,
                   help=f"[s sim] after arriving, the final approach onto the goal for at most this long "
                        f"(0: reached on arrival; default: {d.dock_time:g})")
    p.add_argument("--stuck-s", type=positive, default=d.stuck_s,
                   help=f"[s sim] re-plan after this long without progress (default: {d.stuck_s:g})")
    p.add_argument("--odom-timeout-ms", type=positive, default=d.odom_timeout_ms,
                   help=f"[ms] no waypoints on older odometry (default: {d.odom_timeout_ms:g})")
    p.add_argument("--resolution", type=positive, default=d.resolution,
                   help=f"[m] planning grid cell (default: {d.resolution:g})")
    p.add_argument("--robot", default=None, metavar="FILE", help="robot config file (default: the shipped robot)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)
    return p


def config_from_args(args: argparse.Namespace) -> PlannerServiceConfig:
    return PlannerServiceConfig(args.scenario, args.robots, args.rate, args.rate_hz, args.lookahead,
                                args.goal_tol, args.stuck_s, args.odom_timeout_ms, args.resolution,
                                args.robot, bus_from_args(args), args.dock_time)


class PlannerService(FleetService):
    """The node, its inbox and the bus handles of one running planner."""

    service = SERVICE

    def __init__(self, config: PlannerServiceConfig, node: PlannerNode):
        self.config = config
        super().__init__(node, INBOX_SIZE, {
            "scenario": config.scenario, "robots": config.robots, "rate": float(config.rate),
            "rate_hz": float(config.rate_hz), "lookahead": float(config.lookahead),
            "goal_tol": float(config.goal_tol), "stuck_s": float(config.stuck_s), "dock_time": float(config.dock_time),
            "odom_timeout_ms": float(config.odom_timeout_ms), "resolution": float(config.resolution),
            "inflation": float(node.planner.inflation), "inbox_size": INBOX_SIZE,
        })

    def on_sample(self, sample: zenoh.Sample) -> None:
        key_expr = str(sample.key_expr)
        # Full: the busiest key's oldest sample is evicted, never the newest one.
        if self.inbox.put(key_expr, (key_expr, sample.payload.to_bytes(), time.monotonic())):
            self.node.drops.drop("queue_full")

    def live_params(self) -> dict[str, bool | int | float | str]:
        return {**super().live_params(), "scenario": self.node.scenario_name}

    def serve(self, session: zenoh.Session, stop_event: threading.Event) -> None:
        handles: list[object] = [
            session.declare_subscriber(msgs.any_robot_key(t), self.on_sample)
            for t in SUBSCRIBES if t in msgs.ROBOT_TOPICS
        ]
        handles += [session.declare_subscriber(msgs.WORLD_OBSTACLES, self.on_sample),
                    session.declare_subscriber(msgs.WORLD_RESET, self.on_sample),
                    session.declare_queryable(msgs.any_status_key(SERVICE), self.on_query)]
        self.start(session)
        log.info("planner: %s, robot(s) %s, %g Hz x%g", self.node.scenario_name,
                 ", ".join(self.node.robot_ids()), self.config.rate_hz, self.config.rate)
        pace = FixedRate(1.0 / (self.config.rate_hz * self.config.rate))  # [s wall]
        publishers = Publishers(session)
        try:
            while not stop_event.is_set():
                self.drain_and_sync(session)
                for k, msg in self.node.tick(time.monotonic(), time.time()):
                    publishers.put(k, encode(msg))
                    self.node.counters.add(f"published.{msgs.parse_key(k)[1]}")
                pace.sleep(stop_event)
        finally:
            self.stop()


def run(config: PlannerServiceConfig, stop_event: threading.Event) -> None:
    """Build the planner, open the session and serve until ``stop_event`` is set."""
    robot = RobotConfig.load(config.robot)
    node = PlannerNode(config, robot)
    with open_session(config.bus) as session:
        PlannerService(config, node).serve(session, stop_event)


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    """Run the service; set ``stop_event`` (or SIGINT/SIGTERM) to stop it."""
    return service_main(argv, stop_event, build_parser, config_from_args, run)


if __name__ == "__main__":
    sys.exit(main())
