"""The fleet as the dashboard sees it: a pure model fed with bus payloads (no Zenoh here).

:class:`FleetState` takes what the bus delivers - ``(key, payload bytes, receive time)``
for every subscribed key, liveliness puts and deletes, status replies - validates each
payload with :func:`services.common.msgs.decode` against the robot's :class:`Limits`
(a bad one is counted by reason and dropped, never shown) and keeps, per robot:

- the newest pose and twist (``odom``), motion mode and memberships (``mode``), wheel
  angles and speeds (``wheel_state``, ``wheel_cmd``), scan and LiDAR hit points, goal,
  path, waypoint, the planner's progress, collisions;
- a trail of positions with the mode at each (for the fading, mode-coloured trail);
- a history of (t, vx, vy, wz, speed, mode) at <= :data:`HISTORY_HZ` (the time plot);
- message rates per topic over a sliding window, and the stamp-to-receive latency of
  topics whose stamps are wall-clock times;

and for the fleet: the obstacles the sim announced (static and moving), the last world
reset, which services hold a liveliness token, their last :class:`Status` reply, drop counts by reason and topic.
Every method is thread-safe (one lock), so a bus thread can feed the model while the
viser loop and the API read :meth:`FleetState.snapshot`.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common import msgs
from services.common.msgs import (
    BadMessage,
    Collision,
    DropCounter,
    EStop,
    Goal,
    Limits,
    Message,
    ModeMsg,
    Obstacles,
    Odom,
    Path,
    Progress,
    Reset,
    Scan,
    ScanPoints,
    Status,
    Waypoint,
    WheelCmd,
    WheelState,
)

# Topics the dashboard subscribes to (per robot), and what each carries.
SUBSCRIBED: tuple[str, ...] = (
    "odom", "mode", "wheel_state", "wheel_cmd", "scan", "points", "goal", "path", "waypoint",
    "progress", "cmd_vel", "teleop", "control", "estop", "collision", "imu", "cancel", "reset",
)

# Motion modes: a colour [RGB 0-255] and a name each (Wang et al.'s four modes).
MODE_COLORS: dict[str, tuple[int, int, int]] = {
    "SM": (37, 99, 235),  # steering: blue
    "OM": (22, 163, 74),  # oblique (crab): green
    "LM": (217, 119, 6),  # lateral: amber
    "RM": (192, 38, 211),  # rotation (spin): magenta
}
MODE_TITLES: dict[str, str] = {
    "SM": "Steering",
    "OM": "Oblique",
    "LM": "Lateral",
    "RM": "Rotation",
}
UNKNOWN_COLOR = (120, 120, 120)

RATE_WINDOW = 2.0  # [s] message rates are counted over this window
TRAIL_LEN = 600  # points kept in a robot's trail
POSE_HISTORY = 40  # odometry kept per robot (1 s at 40 Hz): scans are drawn at the pose they were taken
TRAIL_STEP = 0.05  # [m] a new trail point after moving this far
HISTORY_LEN = 300  # samples in the time plot (30 s at HISTORY_HZ)
HISTORY_HZ = 10.0  # [Hz] history sampling
WALL_CLOCK_SLACK = 60.0  # [s] stamps within this of the wall clock count as wall-clock times
NEAR_GOAL = 0.5  # [m] a robot this close to its goal has reached it
LATCH_STALE = 6.0  # [s] a holder's latch reply counts this long (the bridge asks every 2 s)


class RateMeter:
    """Message rate over a sliding window of receive times."""

    def __init__(self, window: float = RATE_WINDOW, maxlen: int = 512):
        self.window = window  # [s]
        self.times: deque[float] = deque(maxlen=maxlen)
        self.count = 0  # messages ever

    def add(self, t: float) -> None:
        self.times.append(t)
        self.count += 1

    def rate(self, now: float) -> float:
        """Messages per second over the last ``window`` seconds [Hz]."""
        while self.times and now - self.times[0] > self.window:
            self.times.popleft()
        n = len(self.times)
        if n < 2:
            return n / self.window
        return (n - 1) / max(now - self.times[0], 1e-3)


def remaining_length(points, x: float, y: float) -> float:
    """Path length [m] from the point of the polyline nearest to (x, y) to its end, plus
    the distance from (x, y) to that point."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(p) == 0:
        return 0.0
    if len(p) == 1:
        return float(math.hypot(p[0, 0] - x, p[0, 1] - y))
    a, b = p[:-1], p[1:]
    ab = b - a
    seg = np.hypot(ab[:, 0], ab[:, 1])
    t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / np.maximum(seg**2, 1e-12), 0.0, 1.0)
    proj = a + t[:, None] * ab
    d = np.hypot(proj[:, 0] - x, proj[:, 1] - y)
    i = int(np.argmin(d))
    return float(d[i] + (1.0 - t[i]) * seg[i] + seg[i + 1:].sum())


@dataclass
class RobotState:
    """Everything known about one robot (the newest message of each kind and derived data)."""

    id: str
    odom: Odom | None = None
    mode: ModeMsg | None = None
    wheel_state: WheelState | None = None
    wheel_cmd: WheelCmd | None = None
    scan: Scan | None = None
    points: ScanPoints | None = None
    planner_progress: Progress | None = None
    goal: Goal | None = None
    path: Path | None = None
    waypoint: Waypoint | None = None
    control: str | None = None  # the last Control seen on the bus
    estop: bool = False  # the last EStop seen on the bus
    estop_reason: str = ""
    estop_seen: float = -math.inf  # [s] receive time of that EStop
    latches: dict[str, tuple[bool, str, float]] = field(default_factory=dict)  # holder -> engaged, reason, t
    collisions: int = 0
    struck: int = 0  # ... of which the other body's doing (a worker, a cart, a robot closed on it)
    last_collision: Collision | None = None
    last_seen: float | None = None  # receive time of the newest valid message [s]
    trail: deque[tuple[float, float, str]] = field(default_factory=lambda: deque(maxlen=TRAIL_LEN))
    poses: deque[Odom] = field(default_factory=lambda: deque(maxlen=POSE_HISTORY))  # for stamp matching
    history: deque[tuple[float, float, float, float, float, int]] = field(
        default_factory=lambda: deque(maxlen=HISTORY_LEN))  # t, vx, vy, wz, speed, mode index
    rates: dict[str, RateMeter] = field(default_factory=dict)
    latency: dict[str, float] = field(default_factory=dict)  # topic -> EWMA latency [s]
    path_version: int = 0  # bumps on every new path (so views redraw only then)
    trail_version: int = 0  # bumps on every new trail point
    goal_version: int = 0
    _last_history: float = -math.inf

    def progress(self) -> dict[str, Any] | None:
        """Distance to the goal, remaining path length, fraction done, the planner's state
        (``idle``, ``active``, ``reached``, ``failed``, or None without a planner); None
        without a goal and a pose."""
        if self.goal is None or self.odom is None:
            return None
        gx, gy = self.goal.x, self.goal.y
        dist = math.hypot(gx - self.odom.x, gy - self.odom.y)
        out: dict[str, Any] = {"distance_to_goal": dist, "path_length": None, "remaining": None,
                               "fraction": None, "reached": dist <= NEAR_GOAL, "state": None,
                               "replans": None, "detail": ""}
        if self.path is not None and len(self.path.points) >= 2 and self.path.length > 0:
            remaining = remaining_length(self.path.points, self.odom.x, self.odom.y)
            out.update(path_length=self.path.length, remaining=remaining,
                       fraction=max(0.0, min(1.0, 1.0 - remaining / self.path.length)))
        p = self.planner_progress
        if p is not None and p.goal_id == self.goal.id:
            out.update(state=p.state, replans=p.replans, detail=p.detail, reached=p.state == "reached")
        return out

    def latch(self, now: float) -> dict[str, Any]:
        """The e-stop latch as read on the bus: per holder the newest word (its latch reply,
        or an EStop message received after it), engaged if any holder is. Replies older
        than :data:`LATCH_STALE` (a holder gone) no longer count."""
        holders = {}
        for service, (engaged, reason, t) in sorted(self.latches.items()):
            if now - t > LATCH_STALE:
                continue
            holders[service] = self.estop if self.estop_seen > t else engaged
        engaged = any(holders.values()) if holders else self.estop
        reason = self.estop_reason if self.estop else next(
            (self.latches[s][1] for s, e in holders.items() if e), "")
        return {"engaged": engaged, "reason": reason if engaged else "", "holders": holders}

    def pose_at(self, stamp: float) -> Odom | None:
        """The pose a scan stamped ``stamp`` was taken at: the newest odometry not after it.

        The sim stamps a step's odom at the step's start and its scan (cast at that same
        state) after the ray cast, up to a step later on a loaded machine, so the nearest
        stamp can be the next step's (issue 29). Older than every odom held: the oldest.
        """
        if not self.poses:
            return self.odom
        before = [o for o in self.poses if o.stamp <= stamp]
        if not before:
            return min(self.poses, key=lambda o: o.stamp)
        return max(before, key=lambda o: o.stamp)


class FleetState:
    """The robots, the world and the services, fed from the bus; see the module docstring."""

    def __init__(self, limits: Limits | None = None, robot_ids: tuple[str, ...] = ()):
        self.limits = limits
        self.lock = threading.RLock()
        self.robots: dict[str, RobotState] = {}
        self.obstacles: Obstacles | None = None
        self.obstacles_version = 0
        self.reset: Reset | None = None  # the newest world reset seen on the bus
        self.reset_version = 0
        self.alive: set[tuple[str, str]] = set()  # (service, robot)
        self.statuses: dict[tuple[str, str], tuple[Status, float]] = {}  # (robot, service) -> (status, t)
        self.drops = DropCounter()  # by reason
        self.drops_by_topic = DropCounter()  # by topic
        self.received = 0
        self.loop_ms: float = 0.0  # [ms] the dashboard's own update loop, EWMA
        for rid in robot_ids:
            self.robot(rid)

    # ---- feeding -------------------------------------------------------------------
    def robot(self, robot_id: str) -> RobotState:
        """The state of ``robot_id``, created on first use."""
        with self.lock:
            r = self.robots.get(robot_id)
            if r is None:
                r = self.robots[robot_id] = RobotState(msgs.check_robot_id(robot_id))
            return r

    def ingest(self, key_expr: str, payload: bytes, now: float, wall: float | None = None) -> Message | None:
        """Decode and apply one sample; None (and a counted drop) if it is not valid.

        ``now`` is the receive time on a monotonic clock [s], ``wall`` the wall clock
        at receipt (for stamp latency; omit to skip latency).
        """
        try:
            robot_id, topic = msgs.parse_key(key_expr)
        except ValueError:
            self._drop("key", "unknown")
            return None
        if robot_id == "world":
            try:
                world = msgs.decode(Obstacles if topic == "obstacles" else Reset, payload)
            except BadMessage as exc:
                self._drop(exc, topic)
                return None
            with self.lock:
                self.received += 1
                if isinstance(world, Reset):
                    if self.reset is None or self.reset.id != world.id:
                        self.reset_version += 1
                    self.reset = world
                    return world
                if self.obstacles is None or (world.circles, world.boxes) != (self.obstacles.circles,
                                                                              self.obstacles.boxes):
                    self.obstacles_version += 1
                self.obstacles = world
            return world
        cls = msgs.message_of(topic)
        try:
            msg = msgs.decode(cls, payload, limits=self.limits)
        except BadMessage as exc:
            self._drop(exc, topic)
            return None
        with self.lock:
            self.received += 1
            r = self.robot(robot_id)
            r.last_seen = now
            r.rates.setdefault(topic, RateMeter()).add(now)
            stamp = getattr(msg, "stamp", None)
            if wall is not None and stamp is not None and abs(wall - stamp) < WALL_CLOCK_SLACK:
                lat = max(0.0, wall - stamp)
                prev = r.latency.get(topic)
                r.latency[topic] = lat if prev is None else 0.9 * prev + 0.1 * lat
            self._apply(r, topic, msg, now)
        return msg

    def _apply(self, r: RobotState, topic: str, msg: Message, now: float) -> None:
        if topic == "odom":
            assert isinstance(msg, Odom)
            r.odom = msg
            r.poses.append(msg)
            mode = r.mode.mode if r.mode is not None else "?"
            if not r.trail or math.hypot(msg.x - r.trail[-1][0], msg.y - r.trail[-1][1]) >= TRAIL_STEP:
                r.trail.append((msg.x, msg.y, mode))
                r.trail_version += 1
            if now - r._last_history >= 0.99 / HISTORY_HZ:  # (1 % slack: float clocks)
                r._last_history = now
                speed = math.hypot(msg.vx, msg.vy)
                mode_index = msgs.MODE_NAMES.index(mode) if mode in msgs.MODE_NAMES else -1
                r.history.append((now, msg.vx, msg.vy, msg.wz, speed, mode_index))
        elif topic == "mode":
            r.mode = msg  # type: ignore[assignment]
        elif topic == "wheel_state":
            r.wheel_state = msg  # type: ignore[assignment]
        elif topic == "wheel_cmd":
            r.wheel_cmd = msg  # type: ignore[assignment]
        elif topic == "scan":
            r.scan = msg  # type: ignore[assignment]
        elif topic == "points":
            r.points = msg  # type: ignore[assignment]
        elif topic == "progress":
            r.planner_progress = msg  # type: ignore[assignment]
        elif topic == "goal":
            assert isinstance(msg, Goal)
            if r.goal is None or r.goal.id != msg.id or (r.goal.x, r.goal.y) != (msg.x, msg.y):
                r.goal_version += 1
            r.goal = msg
        elif topic == "cancel":
            if r.goal is not None and msg.id in (0, r.goal.id):  # type: ignore[attr-defined]
                r.goal, r.path, r.waypoint = None, None, None
                r.goal_version += 1
                r.path_version += 1
        elif topic == "path":
            r.path = msg  # type: ignore[assignment]
            r.path_version += 1
        elif topic == "waypoint":
            r.waypoint = msg  # type: ignore[assignment]
        elif topic == "control":
            r.control = msg.mode  # type: ignore[attr-defined]
        elif topic == "estop":
            r.estop, r.estop_reason, r.estop_seen = msg.engaged, msg.reason, now  # type: ignore[attr-defined]
        elif topic == "collision":
            r.collisions += 1
            r.struck += int(bool(msg.struck))  # type: ignore[union-attr]
            r.last_collision = msg  # type: ignore[assignment]

    def _drop(self, reason: BadMessage | str, topic: str) -> None:
        self.drops.drop(reason)
        self.drops_by_topic.drop(topic)

    def liveliness(self, key_expr: str, alive: bool) -> None:
        """A liveliness token ``swervenav/alive/<service>/<robot>`` appeared or went away."""
        parts = str(key_expr).split("/")
        if len(parts) != 4 or parts[0] != msgs.PREFIX or parts[1] != "alive":
            self._drop("key", "alive")
            return
        entry = (parts[2], parts[3])
        with self.lock:
            if alive:
                self.alive.add(entry)
            else:
                self.alive.discard(entry)

    def replayed(self, robot_id: str) -> bool:
        """Whether ``swervenav replay`` is showing robot ``robot_id`` (its liveliness token is up)."""
        with self.lock:
            return ("replay", robot_id) in self.alive

    def ingest_status(self, key_expr: str, payload: bytes, now: float) -> Status | None:
        """A status queryable's reply (``swervenav/<robot>/status/<service>``)."""
        parts = str(key_expr).split("/")
        try:
            status = msgs.decode(Status, payload)
        except BadMessage as exc:
            self._drop(exc, "status")
            return None
        robot = parts[1] if len(parts) == 4 else "?"
        with self.lock:
            self.statuses[(robot, status.service)] = (status, now)
        return status

    def ingest_latch(self, key_expr: str, payload: bytes, now: float) -> EStop | None:
        """A latch queryable's reply (``swervenav/<robot>/latch/<service>``)."""
        try:
            robot, service = msgs.parse_latch_key(key_expr)
            latch = msgs.decode(EStop, payload)
        except ValueError as exc:  # BadMessage is a ValueError too
            self._drop(exc if isinstance(exc, BadMessage) else "key", "latch")
            return None
        with self.lock:
            self.robot(robot).latches[service] = (latch.engaged, latch.reason, now)
        return latch

    def reset_robots(self, robot_ids: tuple[str, ...]) -> None:
        """Forget every robot and the moving obstacles (a world reset); start again with ``robot_ids``."""
        with self.lock:
            self.robots.clear()
            self.obstacles = None
            self.obstacles_version += 1
            for rid in robot_ids:
                self.robot(rid)

    def record_loop(self, seconds: float) -> None:
        with self.lock:
            self.loop_ms = 0.9 * self.loop_ms + 0.1 * seconds * 1e3 if self.loop_ms else seconds * 1e3

    # ---- reading -------------------------------------------------------------------
    def robot_ids(self) -> list[str]:
        with self.lock:
            return sorted(self.robots, key=lambda s: (len(s), s))

    def robot_snapshot(self, robot_id: str, now: float) -> dict[str, Any]:
        """A JSON-ready status of one robot (raises KeyError for an unknown robot)."""
        with self.lock:
            r = self.robots[robot_id]
            o, m = r.odom, r.mode
            wheels = r.wheel_state or r.wheel_cmd
            return {
                "id": r.id,
                "pose": None if o is None else {"x": o.x, "y": o.y, "yaw": o.yaw, "stamp": o.stamp},
                "twist": None if o is None else {"vx": o.vx, "vy": o.vy, "wz": o.wz,
                                                 "speed": math.hypot(o.vx, o.vy)},
                "mode": None if m is None else {"name": m.mode, "title": MODE_TITLES[m.mode],
                                                "memberships": dict(m.memberships)},
                "wheels": None if wheels is None else {"steer": list(wheels.steer), "speed": list(wheels.speed),
                                                       "source": getattr(r.wheel_cmd, "source", None)},
                "goal": None if r.goal is None else {"x": r.goal.x, "y": r.goal.y, "id": r.goal.id},
                "waypoint": None if r.waypoint is None else {"x": r.waypoint.x, "y": r.waypoint.y,
                                                             "index": r.waypoint.index},
                "path_points": 0 if r.path is None else len(r.path.points),
                "progress": r.progress(),
                "control": r.control,
                "estop": r.latch(now)["engaged"],
                "estop_latch": r.latch(now),
                "collisions": r.collisions,
                "struck": r.struck,
                "replay": ("replay", r.id) in self.alive,  # recorded data (`swervenav replay`): commands refused
                "age_s": None if r.last_seen is None else max(0.0, now - r.last_seen),
                "rates_hz": {t: round(m_.rate(now), 2) for t, m_ in sorted(r.rates.items())},
                "latency_ms": {t: round(v * 1e3, 2) for t, v in sorted(r.latency.items())},
            }

    def health(self, now: float) -> dict[str, Any]:
        """Services alive, their status, drops, the dashboard loop (JSON-ready)."""
        with self.lock:
            services = []
            for (robot, service), (st, t) in sorted(self.statuses.items()):
                dropped = {k: v for k, v in st.counters.items() if k.startswith("dropped")}
                services.append({"robot": robot, "service": service, "state": st.state,
                                 "alive": (service, robot) in self.alive, "age_s": max(0.0, now - t),
                                 "dropped": dropped, "detail": st.detail})
            return {
                "alive": [{"service": s, "robot": r} for s, r in sorted(self.alive)],
                "services": services,
                "received": self.received,
                "dropped": self.drops.snapshot(),
                "dropped_by_topic": self.drops_by_topic.snapshot(),
                "loop_ms": round(self.loop_ms, 3),
                "robots": self.robot_ids(),
            }

    def snapshot(self, now: float) -> dict[str, Any]:
        """Every robot and the health, JSON-ready (what the WebSocket streams)."""
        with self.lock:
            return {"robots": [self.robot_snapshot(rid, now) for rid in self.robot_ids()],
                    "health": self.health(now)}
