"""The message types: one frozen dataclass per message, with its fields' ranges and its
cross-field checks (which key carries which: :mod:`services.common.msgs`)."""

from __future__ import annotations

import math
import re
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Union

from services.common.msgs.wire import BadMessage, Limits, Message, from_wire, spec, unpack

MAX_ROBOTS = 64  # robots one world may host
N_WHEELS = 4
SCAN_BEAMS = 36
MAX_PATH_POINTS = 20_000
MAX_SCAN_POINTS = 4096
MAX_OBSTACLES = 10_000
MAX_EXTENT = 1e4  # [m] obstacle coordinates and sizes: larger ones overflow the planner's grid maths

ModeName = Literal["SM", "OM", "LM", "RM"]
MODE_NAMES: tuple[str, ...] = typing.get_args(ModeName)
CmdSource = Literal["policy", "teleop"]
WheelSource = Literal["policy", "teleop", "watchdog"]
ControlMode = Literal["auto", "teleop"]
ServiceState = Literal["starting", "running", "protective_stop", "stopping", "error"]
ParamValue = Union[bool, int, float, str]

_ANGLE = math.pi + 1e-6  # [rad] a wrapped angle, with float slack
NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")  # a robot id or a service name


def _stamp() -> Any:
    return spec(lo=0.0)  # [s]


def _check_abs(where: str, value: float, bound: float) -> None:
    if abs(value) > bound:
        raise BadMessage("range", f"{where} = {value:.4g} beyond +-{bound:.4g}")


# ---- messages ------------------------------------------------------------------------
@dataclass(frozen=True)
class Scan(Message):
    """The policy's 36 LiDAR sectors: sector k covers body angles [-180 + 10 k, -170 + 10 k) deg.

    ``ranges[k]`` = n(c) = log(1 + c / c0) / log(1 + range_max / c0), c0 = 0.5 m, with c the
    sector's smallest clearance [m] from the robot's footprint (``services.sim.lidar``).
    """

    TYPE: ClassVar[str] = "scan"
    stamp: float = _stamp()
    ranges: tuple[float, ...] = spec(0.0, 1.0, length=SCAN_BEAMS)  # normalised clearance, 1 = nothing seen
    range_max: float = spec(lo=1e-6)  # [m] what 1.0 in ``ranges`` means
    min_clearance: float = spec(lo=0.0)  # [m] raw distance from the footprint to the nearest return


@dataclass(frozen=True)
class Odom(Message):
    """Pose in the world frame and body-frame twist."""

    TYPE: ClassVar[str] = "odom"
    stamp: float = _stamp()
    x: float = spec()  # [m]
    y: float = spec()  # [m]
    yaw: float = spec(-_ANGLE, _ANGLE)  # [rad] wrapped
    vx: float = spec()  # [m/s] body frame
    vy: float = spec()  # [m/s] body frame
    wz: float = spec()  # [rad/s]


@dataclass(frozen=True)
class Imu(Message):
    """Body-frame planar acceleration and yaw rate."""

    TYPE: ClassVar[str] = "imu"
    stamp: float = _stamp()
    ax: float = spec()  # [m/s^2]
    ay: float = spec()  # [m/s^2]
    wz: float = spec()  # [rad/s]


@dataclass(frozen=True)
class Goal(Message):
    """A navigation goal in the world frame; ``id`` increases with each new goal."""

    TYPE: ClassVar[str] = "goal"
    stamp: float = _stamp()
    x: float = spec()  # [m]
    y: float = spec()  # [m]
    id: int = spec(lo=0)  # a counter


@dataclass(frozen=True)
class Path(Message):
    """A planned path in the world frame and its length."""

    TYPE: ClassVar[str] = "path"
    stamp: float = _stamp()
    points: tuple[tuple[float, float], ...] = spec(max_len=MAX_PATH_POINTS)  # [m] (x, y)
    length: float = spec(lo=0.0)  # [m]


@dataclass(frozen=True)
class Waypoint(Message):
    """The path point the robot is heading for now (``index`` into the current path);
    ``dock``: it is the goal and the robot has arrived, the final approach onto it
    (services/planner/dock.py) drives instead of the local method."""

    TYPE: ClassVar[str] = "waypoint"
    stamp: float = _stamp()
    x: float = spec()  # [m]
    y: float = spec()  # [m]
    index: int = spec(0, MAX_PATH_POINTS)
    dock: bool = False


@dataclass(frozen=True)
class CmdVel(Message):
    """A body twist command; ``source`` must match its key (cmd_vel: policy, teleop: teleop)."""

    TYPE: ClassVar[str] = "cmd_vel"
    stamp: float = _stamp()
    vx: float = spec()  # [m/s]
    vy: float = spec()  # [m/s]
    wz: float = spec()  # [rad/s]
    source: CmdSource = "policy"
    origin: float = spec(lo=0.0, default=0.0)  # [s] stamp of the scan this answers; 0: none

    def check_limits(self, limits: Limits) -> None:
        k = limits.tolerance
        _check_abs("cmd_vel.vx", self.vx, limits.vx_max * k)
        _check_abs("cmd_vel.vy", self.vy, limits.vy_max * k)
        _check_abs("cmd_vel.wz", self.wz, limits.wz_max * k)


@dataclass(frozen=True)
class Control(Message):
    """Who drives: ``auto`` (the policy's cmd_vel) or ``teleop`` (the operator's teleop)."""

    TYPE: ClassVar[str] = "control"
    stamp: float = _stamp()
    mode: ControlMode


def _check_wheels(name: str, steer: tuple[float, ...], speed: tuple[float, ...], limits: Limits) -> None:
    steer_bound = limits.steer_range + math.radians(1.0)
    speed_bound = limits.wheel_speed_max * limits.tolerance
    for i in range(N_WHEELS):
        _check_abs(f"{name}.steer[{i}]", steer[i], steer_bound)
        _check_abs(f"{name}.speed[{i}]", speed[i], speed_bound)


@dataclass(frozen=True)
class WheelCmd(Message):
    """The 8 wheel commands (fl, fr, rl, rr); ``source`` ``watchdog`` marks a protective stop."""

    TYPE: ClassVar[str] = "wheel_cmd"
    stamp: float = _stamp()
    steer: tuple[float, ...] = spec(-_ANGLE, _ANGLE, length=N_WHEELS)  # [rad]
    speed: tuple[float, ...] = spec(length=N_WHEELS)  # [m/s] signed rim speed
    mode: ModeName
    source: WheelSource = "policy"
    origin: float = spec(lo=0.0, default=0.0)  # [s] the executed cmd_vel's origin; 0: none

    def check_limits(self, limits: Limits) -> None:
        _check_wheels("wheel_cmd", self.steer, self.speed, limits)


@dataclass(frozen=True)
class WheelState(Message):
    """Measured wheel angles and rim speeds (fl, fr, rl, rr)."""

    TYPE: ClassVar[str] = "wheel_state"
    stamp: float = _stamp()
    steer: tuple[float, ...] = spec(-_ANGLE, _ANGLE, length=N_WHEELS)  # [rad]
    speed: tuple[float, ...] = spec(length=N_WHEELS)  # [m/s]

    def check_limits(self, limits: Limits) -> None:
        _check_wheels("wheel_state", self.steer, self.speed, limits)


@dataclass(frozen=True)
class ModeMsg(Message):
    """The fuzzy controller's motion mode and the membership degree of every mode, and what
    it carries to the next command (a Markov policy's state, services.task.observation):
    the time ``dwell_left`` before its ``min_dwell`` lets it leave the mode, and the
    rate-limited twist ``command`` it drives (the acceleration limit's state). These three
    are optional on the wire: a payload without them (an older fuzzy service) decodes as
    free to switch and at rest."""

    TYPE: ClassVar[str] = "mode"
    stamp: float = _stamp()
    mode: ModeName
    memberships: dict[str, float] = spec(0.0, 1.0, keys=MODE_NAMES)
    dwell_left: float = spec(lo=0.0, default=0.0, optional=True)  # [s] 0: free to switch
    min_dwell: float = spec(lo=0.0, default=0.0, optional=True)  # [s] the controller's minimum time in a mode
    command: tuple[float, ...] = spec(length=3, default=(0.0, 0.0, 0.0), optional=True)  # [m/s, m/s, rad/s]

    def check_limits(self, limits: Limits) -> None:
        k = limits.tolerance
        for name, v, bound in zip(("vx", "vy", "wz"), self.command, (limits.vx_max, limits.vy_max, limits.wz_max)):
            _check_abs(f"mode.command.{name}", v, bound * k)


@dataclass(frozen=True)
class Collision(Message):
    """The robot touched something (``other``: an obstacle name, ``wall``, a robot id);
    ``struck``: it was the other body's doing (services.sim.movers.struck)."""

    TYPE: ClassVar[str] = "collision"
    stamp: float = _stamp()
    other: str
    struck: bool = False

    def _validate(self) -> None:
        if not self.other:
            raise BadMessage("range", "collision.other is empty")


@dataclass(frozen=True)
class Status(Message):
    """A service's health: state, event counters and parameters (the reply of its queryable)."""

    TYPE: ClassVar[str] = "status"
    stamp: float = _stamp()
    service: str
    state: ServiceState
    counters: dict[str, int] = spec(lo=0)
    detail: str = ""
    params: dict[str, ParamValue] = field(default_factory=dict)

    def _validate(self) -> None:
        if not NAME.fullmatch(self.service):
            raise BadMessage("range", f"status.service = {self.service!r} is not a service name")


@dataclass(frozen=True)
class Obstacles(Message):
    """The world's static obstacles: circles (x, y, r) and boxes (cx, cy, length, width, yaw)."""

    TYPE: ClassVar[str] = "obstacles"
    stamp: float = _stamp()
    circles: tuple[tuple[float, float, float], ...] = spec(max_len=MAX_OBSTACLES)  # [m]
    boxes: tuple[tuple[float, float, float, float, float], ...] = spec(max_len=MAX_OBSTACLES)  # [m, rad]

    def _validate(self) -> None:
        for name, rows in (("circles", self.circles), ("boxes", self.boxes)):
            for i, row in enumerate(rows):
                if any(abs(v) > MAX_EXTENT for v in row):
                    raise BadMessage("range", f"obstacles.{name}[{i}] = {row} beyond +-{MAX_EXTENT:g} m")
        for i, (_, _, r) in enumerate(self.circles):
            if r <= 0.0:
                raise BadMessage("range", f"obstacles.circles[{i}] radius {r} <= 0")
        for i, (_, _, length, width, _) in enumerate(self.boxes):
            if length <= 0.0 or width <= 0.0:
                raise BadMessage("range", f"obstacles.boxes[{i}] size {length} x {width} not > 0")


@dataclass(frozen=True)
class EStop(Message):
    """Emergency stop of one robot: ``engaged`` latches a stop until an ``engaged=False``."""

    TYPE: ClassVar[str] = "estop"
    stamp: float = _stamp()
    engaged: bool
    reason: str = ""


@dataclass(frozen=True)
class Cancel(Message):
    """Drop the current goal (``id`` the goal's id, 0: whatever goal) and stop."""

    TYPE: ClassVar[str] = "cancel"
    stamp: float = _stamp()
    id: int = spec(lo=0)


@dataclass(frozen=True)
class Reset(Message):
    """Restart the world: scenario ``scenario`` (a shipped name or a file) with ``robots`` robots,
    robot 0 at the start of task ``task`` (the others at the next free starts; -1: as before)."""

    TYPE: ClassVar[str] = "reset"
    stamp: float = _stamp()
    scenario: str
    robots: int = spec(1, MAX_ROBOTS)
    id: int = spec(lo=0)  # a counter
    task: int = spec(-1, 100_000, default=-1, optional=True)  # robot 0's task; -1: the sim's current one

    def _validate(self) -> None:
        if not self.scenario:
            raise BadMessage("range", "reset.scenario is empty")


@dataclass(frozen=True)
class ScanPoints(Message):
    """The LiDAR hit points of one scan in the body frame (beams that hit nothing left out)."""

    TYPE: ClassVar[str] = "points"
    stamp: float = _stamp()
    points: tuple[tuple[float, float], ...] = spec(max_len=MAX_SCAN_POINTS)  # [m] (x, y) body frame


ProgressState = Literal["idle", "active", "reached", "failed"]


@dataclass(frozen=True)
class Progress(Message):
    """Where robot's goal ``goal_id`` stands (the planner's view; see :mod:`services.common.msgs`)."""

    TYPE: ClassVar[str] = "progress"
    stamp: float = _stamp()
    goal_id: int = spec(lo=0)  # the Goal's id (0: none yet)
    state: ProgressState
    remaining: float = spec(lo=0.0)  # [m] path length left to the goal
    distance: float = spec(lo=0.0)  # [m] straight-line distance to the goal
    replans: int = spec(lo=0)  # plans made for this goal after the first
    detail: str = ""  # why it failed, or what it is doing


MESSAGES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (Scan, Odom, Imu, Goal, Path, Waypoint, CmdVel, Control, WheelCmd, WheelState,
                ModeMsg, Collision, Status, Obstacles, EStop, Cancel, Reset, ScanPoints, Progress)
}


def decode_any(payload: bytes, *, limits: Limits | None = None) -> Message:
    """Unpack and validate a message of whatever type its ``type`` tag names."""
    obj = unpack(payload)
    cls = MESSAGES.get(obj.get("type")) if isinstance(obj.get("type"), str) else None
    if cls is None:
        raise BadMessage("kind", f"unknown message type {obj.get('type')!r}")
    return from_wire(cls, obj, limits)
