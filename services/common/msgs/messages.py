"""Every Zenoh key expression and every wire message of swervenav, in one module.

A message is a frozen dataclass; on the wire it is a msgpack map of its fields plus
``v`` (the schema version, :data:`SCHEMA_VERSION`) and ``type`` (its :attr:`TYPE`).
:func:`encode` packs a message, :func:`decode` unpacks *and validates* one: anything
that is not exactly a message of the expected schema raises :class:`BadMessage`,
whose ``reason`` is one short word (``garbage``, ``too_large``, ``version``, ``kind``,
``fields``, ``type``, ``nonfinite``, ``range``, ``length``) that services count drops by
(:class:`DropCounter`). Construction validates the same way, so a producer cannot put
an invalid message on the bus.

Robot-dependent ranges (body twist and wheel limits) are checked when ``decode`` is
given :class:`Limits` (a robot's limits times a tolerance); the rest (finite floats,
normalised scan values, 4 wheels, 36 beams, wrapped angles, membership degrees in
[0, 1]) always.

Keys (``<robot>`` is a robot id such as ``0``; rates are nominal):

=====================================  ==========  ==========  ====================  ==========  ==================================================
key                                    message     publisher   subscribers           rate        fields
=====================================  ==========  ==========  ====================  ==========  ==================================================
swervenav/<robot>/scan                 Scan        sim         policy, dashboard     10 Hz       stamp, ranges[36] in [0,1], range_max, min_clearance
swervenav/<robot>/points               ScanPoints  sim         policy, dashboard     10 Hz       stamp, points[[x, y]] (body frame)
swervenav/<robot>/odom                 Odom        sim         policy, planner,      40 Hz       stamp, x, y, yaw, vx, vy, wz
                                                               launcher, dashboard
swervenav/<robot>/imu                  Imu         sim         policy, dashboard     40 Hz       stamp, ax, ay, wz
swervenav/<robot>/goal                 Goal        dashboard,  planner, policy,      on change   stamp, x, y, id
                                                   launcher    dashboard
swervenav/<robot>/path                 Path        planner     policy, dashboard     on replan   stamp, points[[x, y]], length
swervenav/<robot>/waypoint             Waypoint    planner     policy, dashboard     10 Hz       stamp, x, y, index
swervenav/<robot>/cmd_vel              CmdVel      policy      fuzzy, dashboard      10 Hz       stamp, vx, vy, wz, source="policy", origin
swervenav/<robot>/teleop               CmdVel      dashboard   fuzzy, dashboard      10-20 Hz    stamp, vx, vy, wz, source="teleop", origin=0
swervenav/<robot>/control              Control     dashboard   fuzzy, dashboard      on change   stamp, mode "auto"|"teleop"
swervenav/<robot>/wheel_cmd            WheelCmd    fuzzy       sim, dashboard        50 Hz       stamp, steer[4], speed[4], mode, source, origin
swervenav/<robot>/wheel_state          WheelState  sim         fuzzy, dashboard,     40 Hz       stamp, steer[4], speed[4]
                                                               policy
swervenav/<robot>/mode                 ModeMsg     fuzzy       dashboard, policy,    50 Hz       stamp, mode, memberships{SM, OM, LM, RM}
                                                               launcher
swervenav/<robot>/collision            Collision   sim         dashboard, launcher,  on event    stamp, other
                                                               planner
swervenav/<robot>/progress             Progress    planner     launcher, dashboard   10 Hz       stamp, goal_id, state, remaining, distance, replans,
                                                                                                 detail
swervenav/<robot>/estop                EStop       dashboard   sim, fuzzy, policy,   on change,  stamp, engaged, reason
                                                               dashboard             2 Hz
swervenav/<robot>/cancel               Cancel      dashboard   planner, policy,      on request  stamp, id (the goal's)
                                                               dashboard
swervenav/<robot>/status/<service>     Status      <service>   dashboard, launcher,  on query    stamp, service, state, counters, detail, params
                                       (queryable)             cli
swervenav/<robot>/latch/<service>      EStop       sim, fuzzy, sim, fuzzy, policy,   on query    the service's e-stop latch (services/common/latch.py)
                                       (queryable) policy,     dashboard
                                                   dashboard
swervenav/world/obstacles              Obstacles   sim         planner, dashboard    on change   stamp, circles[[x, y, r]], boxes[[x, y, l, w, yaw]]
swervenav/world/reset                  Reset       dashboard   sim, planner,         on request  stamp, scenario, robots, id
                                                               policy, launcher,
                                                               dashboard
swervenav/alive/<service>/<robot>      liveliness  <service>   launcher, dashboard   -           (token, no payload)
=====================================  ==========  ==========  ====================  ==========  ==================================================

Units: stamps [s] (wall clock or sim time, >= 0), positions [m], angles [rad] wrapped
to [-pi, pi], linear speeds [m/s], yaw rates [rad/s], accelerations [m/s^2]. Body frame
x forward, y left; wheel order fl, fr, rl, rr. Control: while ``control`` is
``teleop`` only fresh ``teleop`` commands drive the robot; while ``auto`` only fresh
``cmd_vel`` commands do (see ``services/fuzzy/node.py``). EStop: while the newest
``estop`` says ``engaged`` the robot must not move whatever the control mode: the sim
refuses its wheel commands, the fuzzy service publishes protective stops, the policy
no ``cmd_vel``, the dashboard refuses goals and teleop; it is latched until an
``EStop(engaged=False)``, and a restarted service adopts it from the others' ``latch``
queryables (``services/common/latch.py``). Cancel: drop goal ``id`` (or any goal, ``id`` 0) and stop.
Reset: restart the world as scenario ``scenario`` with ``robots`` robots.
Progress: the planner's view of robot ``<robot>``'s goal ``goal_id``: ``idle`` (no goal,
or cancelled), ``active`` (driving), ``reached`` (within the goal tolerance) or
``failed`` (no path: ``detail`` says why). Scan: ``ranges[k]`` is the policy's sector
``k`` (``services/sim/lidar.py``): the body-frame sector [-180 + 10 k, -170 + 10 k) deg,
its smallest clearance c [m] from the footprint, log-normalised
n = log(1 + c / c0) / log(1 + range_max / c0) with c0 = 0.5 m (``lidar.normalise``;
``lidar.denormalise`` gives metres back); 1 = nothing within ``range_max``. ScanPoints:
the raw LiDAR hit points [m] in the body frame (what DWA and TEB need). Origin: a
policy ``cmd_vel`` carries the ``stamp`` of the scan it answers, the ``wheel_cmd``
that executes it carries the same value, so the sim measures the scan-to-wheel loop
latency (``swervenav bench loop``); 0 where no scan is behind a command.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import threading
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Union

import msgpack

SCHEMA_VERSION = 2  # 2: cmd_vel and wheel_cmd carry ``origin`` (loop latency)
PREFIX = "swervenav"
WORLD_OBSTACLES = f"{PREFIX}/world/obstacles"
WORLD_RESET = f"{PREFIX}/world/reset"
MAX_ROBOTS = 64  # robots one world may host

N_WHEELS = 4
SCAN_BEAMS = 36
MAX_PAYLOAD = 1 << 20  # [bytes] larger payloads are rejected before unpacking
MAX_PATH_POINTS = 20_000
MAX_SCAN_POINTS = 4096
MAX_OBSTACLES = 10_000
MAX_EXTENT = 1e4  # [m] obstacle coordinates and sizes: larger ones overflow the planner's grid maths
MAX_STR = 4096  # [chars]
MAX_MAP = 256  # entries in a counters / params map
DEFAULT_TOLERANCE = 1.5  # limits x this before a command counts as out of range

ModeName = Literal["SM", "OM", "LM", "RM"]
MODE_NAMES: tuple[str, ...] = typing.get_args(ModeName)
CmdSource = Literal["policy", "teleop"]
WheelSource = Literal["policy", "teleop", "watchdog"]
ControlMode = Literal["auto", "teleop"]
ServiceState = Literal["starting", "running", "protective_stop", "stopping", "error"]
ParamValue = Union[bool, int, float, str]

_ANGLE = math.pi + 1e-6  # [rad] a wrapped angle, with float slack
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_RESERVED_ROBOTS = {"world", "alive"}


class BadMessage(ValueError):
    """A payload that is not a valid message; ``reason`` is one short word to count by."""

    REASONS = ("garbage", "too_large", "version", "kind", "fields", "type", "nonfinite", "range", "length")

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Robot-dependent ranges a decoded message must respect (the robot's limits x tolerance)."""

    vx_max: float  # [m/s]
    vy_max: float  # [m/s]
    wz_max: float  # [rad/s]
    wheel_speed_max: float  # [m/s]
    steer_range: float  # [rad] mechanical steering range, symmetric
    tolerance: float = DEFAULT_TOLERANCE  # factor on the speed limits

    @classmethod
    def from_robot(cls, robot: Any, tolerance: float = DEFAULT_TOLERANCE) -> "Limits":
        """Limits of a :class:`services.common.robot.RobotConfig`."""
        return cls(robot.vx_max, robot.vy_max, robot.wz_max, robot.wheel_speed_max,
                   robot.steer_range, tolerance)


# ---- field validation ----------------------------------------------------------------
def spec(lo: float | None = None, hi: float | None = None, *, length: int | None = None,
         max_len: int | None = None, keys: tuple[str, ...] | None = None,
         default: Any = dataclasses.MISSING) -> Any:
    """A message field with a range: ``lo``/``hi`` bound the value, or every element and
    map value; ``length`` is an exact list length, ``max_len`` a maximum; ``keys`` the
    exact key set of a map. A ``default`` only helps producers: on the wire every field
    is required."""
    return field(default=default,
                 metadata={"lo": lo, "hi": hi, "length": length, "max_len": max_len, "keys": keys})


def _bad_type(where: str, expected: str, value: Any) -> BadMessage:
    return BadMessage("type", f"{where}: expected {expected}, got {type(value).__name__}")


def _coerce(tp: Any, value: Any, where: str, meta: dict[str, Any]) -> Any:
    """Check ``value`` against annotation ``tp`` (and range ``meta``); return its canonical form."""
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _bad_type(where, "a number", value)
        value = float(value)
        if not math.isfinite(value):
            raise BadMessage("nonfinite", f"{where} = {value}")
        _check_range(value, where, meta)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _bad_type(where, "an integer", value)
        value = int(value)
        if not -(1 << 63) <= value < (1 << 63):
            raise BadMessage("range", f"{where} = {value} beyond 64-bit")
        _check_range(value, where, meta)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _bad_type(where, "a bool", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _bad_type(where, "a string", value)
        if len(value) > MAX_STR:
            raise BadMessage("length", f"{where}: string of {len(value)} chars > {MAX_STR}")
        return value
    if origin is Literal:
        allowed = typing.get_args(tp)
        if not isinstance(value, str) or value not in allowed:
            raise BadMessage("range", f"{where} = {value!r}, expected one of {allowed}")
        return value
    if origin is Union:
        # Scalar unions only (ParamValue): the value's kind picks the member, bool first.
        args = typing.get_args(tp)
        if isinstance(value, bool):
            member = bool
        elif isinstance(value, numbers.Integral):
            member = int
        elif isinstance(value, numbers.Real):
            member = float
        else:
            member = type(value)
        if member not in args:
            raise _bad_type(where, " | ".join(a.__name__ for a in args), value)
        return _coerce(member, value, where, {})
    if origin is tuple:
        if hasattr(value, "tolist") and not isinstance(value, (list, tuple)):
            value = value.tolist()  # numpy arrays from producers
        if not isinstance(value, (list, tuple)):
            raise _bad_type(where, "a list", value)
        args = typing.get_args(tp)
        n = len(value)
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = (args[0],) * n
            length, max_len = meta.get("length"), meta.get("max_len")
            if length is not None and n != length:
                raise BadMessage("length", f"{where}: {n} values, expected {length}")
            if max_len is not None and n > max_len:
                raise BadMessage("length", f"{where}: {n} values > {max_len}")
        else:
            elem_types = args
            if n != len(args):
                raise BadMessage("length", f"{where}: {n} values, expected {len(args)}")
        elem_meta = {"lo": meta.get("lo"), "hi": meta.get("hi")}
        fast = _fast_floats(args, value, elem_meta)
        if fast is None:
            fast = _fast_float_rows(args, value, elem_meta)
        if fast is not None:
            return fast
        return tuple(_coerce(t, v, f"{where}[{i}]", elem_meta) for i, (t, v) in enumerate(zip(elem_types, value)))
    if origin is dict:
        key_t, val_t = typing.get_args(tp)
        if not isinstance(value, dict):
            raise _bad_type(where, "a map", value)
        if len(value) > MAX_MAP:
            raise BadMessage("length", f"{where}: {len(value)} entries > {MAX_MAP}")
        keys = meta.get("keys")
        if keys is not None and set(value) != set(keys):
            raise BadMessage("fields", f"{where}: keys {sorted(map(str, value))}, expected {list(keys)}")
        elem_meta = {"lo": meta.get("lo"), "hi": meta.get("hi")}
        out = {}
        for k, v in value.items():
            k = _coerce(key_t, k, f"{where} key", {})
            out[k] = _coerce(val_t, v, f"{where}[{k!r}]", elem_meta)
        return out
    raise TypeError(f"unsupported message field type {tp!r} at {where}")  # a schema bug


def _fast_floats(args: tuple[Any, ...], value: list | tuple, meta: dict[str, Any]) -> tuple[float, ...] | None:
    """The success case of a float tuple without a call per element: every element a
    finite Python ``float`` within the range. None: take the element-wise path, which
    gives the same result or the precise error (scans and paths are mostly floats)."""
    if not all(t is float for t in args if t is not Ellipsis):
        return None
    if not all(type(v) is float for v in value) or not all(map(math.isfinite, value)):
        return None
    lo, hi = meta.get("lo"), meta.get("hi")
    if value and ((lo is not None and min(value) < lo) or (hi is not None and max(value) > hi)):
        return None
    return tuple(value)


def _fast_float_rows(args: tuple[Any, ...], value: list | tuple, meta: dict[str, Any]) -> tuple | None:
    """:func:`_fast_floats` for a variadic tuple of fixed-length float tuples (points)."""
    if len(args) != 2 or args[1] is not Ellipsis or typing.get_origin(args[0]) is not tuple:
        return None
    inner = typing.get_args(args[0])
    if Ellipsis in inner or not all(t is float for t in inner):
        return None
    k, rows = len(inner), []
    for v in value:
        if type(v) not in (list, tuple) or len(v) != k:
            return None
        row = _fast_floats(inner, v, meta)
        if row is None:
            return None
        rows.append(row)
    return tuple(rows)


def _check_range(value: float, where: str, meta: dict[str, Any]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise BadMessage("range", f"{where} = {value} outside [{lo}, {hi}]")


def _check_abs(where: str, value: float, bound: float) -> None:
    if abs(value) > bound:
        raise BadMessage("range", f"{where} = {value:.4g} beyond +-{bound:.4g}")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


@dataclass(frozen=True)
class Message:
    """Base of every wire message: fields are validated and normalised on construction."""

    TYPE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            value = _coerce(hints[f.name], getattr(self, f.name), f"{self.TYPE}.{f.name}", dict(f.metadata))
            object.__setattr__(self, f.name, value)
        self._validate()

    def _validate(self) -> None:
        """Cross-field and element checks beyond the field specs (robot independent)."""

    def check_limits(self, limits: Limits) -> None:
        """Robot-dependent range checks; raise :class:`BadMessage` ``range``."""

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE}
        for f in dataclasses.fields(self):
            out[f.name] = getattr(self, f.name)
        return out


def _stamp() -> Any:
    return spec(lo=0.0)  # [s]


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
    """The fuzzy controller's motion mode and the membership degree of every mode."""

    TYPE: ClassVar[str] = "mode"
    stamp: float = _stamp()
    mode: ModeName
    memberships: dict[str, float] = spec(0.0, 1.0, keys=MODE_NAMES)


@dataclass(frozen=True)
class Collision(Message):
    """The robot touched something (``other``: an obstacle name, ``wall``, a robot id)."""

    TYPE: ClassVar[str] = "collision"
    stamp: float = _stamp()
    other: str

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
        if not _ID.fullmatch(self.service):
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
    """Restart the world: scenario ``scenario`` (a shipped name or a file) with ``robots`` robots."""

    TYPE: ClassVar[str] = "reset"
    stamp: float = _stamp()
    scenario: str
    robots: int = spec(1, MAX_ROBOTS)
    id: int = spec(lo=0)  # a counter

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
    """Where robot's goal ``goal_id`` stands (the planner's view; see the module docstring)."""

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
_M = typing.TypeVar("_M", bound=Message)


# ---- wire ----------------------------------------------------------------------------
def encode(msg: Message) -> bytes:
    """Pack a message (already valid: construction validates) as msgpack bytes."""
    if not isinstance(msg, Message):
        raise TypeError(f"encode() takes a Message, got {type(msg).__name__}")
    return msgpack.packb(msg.to_wire(), use_bin_type=True)


def _unpack(payload: Any) -> dict[str, Any]:
    if isinstance(payload, memoryview):
        payload = payload.tobytes()
    if not isinstance(payload, (bytes, bytearray)):
        raise BadMessage("garbage", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise BadMessage("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, OverflowError, msgpack.UnpackException) as exc:
        raise BadMessage("garbage", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise BadMessage("garbage", f"top level is {type(obj).__name__}, not a map")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise BadMessage("version", f"schema version {version!r}, expected {SCHEMA_VERSION}")
    return obj


def _from_wire(cls: type[_M], obj: dict[str, Any], limits: Limits | None) -> _M:
    kind = obj.get("type")
    if kind != cls.TYPE:
        raise BadMessage("kind", f"message type {kind!r}, expected {cls.TYPE!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    body = {k: v for k, v in obj.items() if k not in ("v", "type")}
    missing = [n for n in names if n not in body]
    extra = sorted(str(k) for k in body if k not in names)
    if missing or extra:
        raise BadMessage("fields", f"{cls.TYPE}: missing {missing}, extra {extra}")
    msg = cls(**body)
    if limits is not None:
        msg.check_limits(limits)
    return msg


def decode(cls: type[_M], payload: bytes, *, limits: Limits | None = None) -> _M:
    """Unpack and validate a ``cls`` message; any defect raises :class:`BadMessage`."""
    return _from_wire(cls, _unpack(payload), limits)


def decode_any(payload: bytes, *, limits: Limits | None = None) -> Message:
    """Unpack and validate a message of whatever type its ``type`` tag names."""
    obj = _unpack(payload)
    cls = MESSAGES.get(obj.get("type")) if isinstance(obj.get("type"), str) else None
    if cls is None:
        raise BadMessage("kind", f"unknown message type {obj.get('type')!r}")
    return _from_wire(cls, obj, limits)


# ---- keys ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Topic:
    """One row of the key table: what flows on a key, from whom, to whom, how often."""

    name: str
    pattern: str  # key expression with {robot} / {service} placeholders
    message: type[Message] | None  # None: a liveliness token
    publisher: str
    subscribers: tuple[str, ...]
    rate: str


def _robot_topic(name: str, message: type[Message], publisher: str, subscribers: tuple[str, ...], rate: str) -> Topic:
    return Topic(name, f"{PREFIX}/{{robot}}/{name}", message, publisher, subscribers, rate)


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        _robot_topic("scan", Scan, "sim", ("policy", "dashboard"), "10 Hz"),
        _robot_topic("points", ScanPoints, "sim", ("policy", "dashboard"), "10 Hz"),
        _robot_topic("odom", Odom, "sim", ("policy", "planner", "launcher", "dashboard"), "40 Hz"),
        _robot_topic("imu", Imu, "sim", ("policy", "dashboard"), "40 Hz"),
        _robot_topic("goal", Goal, "dashboard, launcher", ("planner", "policy", "dashboard"), "on change"),
        _robot_topic("path", Path, "planner", ("policy", "dashboard"), "on replan"),
        _robot_topic("waypoint", Waypoint, "planner", ("policy", "dashboard"), "10 Hz"),
        _robot_topic("cmd_vel", CmdVel, "policy", ("fuzzy", "dashboard"), "10 Hz"),
        _robot_topic("teleop", CmdVel, "dashboard", ("fuzzy", "dashboard"), "10-20 Hz"),
        _robot_topic("control", Control, "dashboard", ("fuzzy", "dashboard"), "on change"),
        _robot_topic("wheel_cmd", WheelCmd, "fuzzy", ("sim", "dashboard"), "50 Hz"),
        _robot_topic("wheel_state", WheelState, "sim", ("fuzzy", "dashboard", "policy"), "40 Hz"),
        _robot_topic("mode", ModeMsg, "fuzzy", ("dashboard", "policy", "launcher"), "50 Hz"),
        _robot_topic("collision", Collision, "sim", ("dashboard", "launcher", "planner"), "on event"),
        _robot_topic("progress", Progress, "planner", ("launcher", "dashboard"), "10 Hz"),
        _robot_topic("estop", EStop, "dashboard", ("sim", "fuzzy", "policy", "dashboard"), "on change, 2 Hz"),
        _robot_topic("cancel", Cancel, "dashboard", ("planner", "policy", "dashboard"), "on request"),
        Topic("status", f"{PREFIX}/{{robot}}/status/{{service}}", Status, "<service>",
              ("dashboard", "launcher", "cli"), "on query"),
        Topic("latch", f"{PREFIX}/{{robot}}/latch/{{service}}", EStop, "sim, fuzzy, policy, dashboard",
              ("sim", "fuzzy", "policy", "dashboard"), "on query"),
        Topic("obstacles", WORLD_OBSTACLES, Obstacles, "sim", ("planner", "dashboard"), "on change"),
        Topic("reset", WORLD_RESET, Reset, "dashboard", ("sim", "planner", "policy", "launcher", "dashboard"),
              "on request"),
        Topic("alive", f"{PREFIX}/alive/{{service}}/{{robot}}", None, "<service>",
              ("launcher", "dashboard"), "-"),
    )
}
ROBOT_TOPICS = tuple(n for n, t in TOPICS.items() if t.pattern == f"{PREFIX}/{{robot}}/{n}")


def check_robot_id(robot: str) -> str:
    """A robot id is 1-64 of [A-Za-z0-9_-], not ``world`` or ``alive``; raise ValueError."""
    if not isinstance(robot, str) or not _ID.fullmatch(robot) or robot in _RESERVED_ROBOTS:
        raise ValueError(f"invalid robot id {robot!r}: use 1-64 of [A-Za-z0-9_-], not world/alive")
    return robot


def _check_service(service: str) -> str:
    if not isinstance(service, str) or not _ID.fullmatch(service):
        raise ValueError(f"invalid service name {service!r}: use 1-64 of [A-Za-z0-9_-]")
    return service


def key(robot: str, topic: str) -> str:
    """Key expression of a per-robot topic, e.g. ``key("0", "cmd_vel") == "swervenav/0/cmd_vel"``."""
    if topic not in ROBOT_TOPICS:
        raise ValueError(f"unknown per-robot topic {topic!r}; one of {', '.join(ROBOT_TOPICS)}")
    return f"{PREFIX}/{check_robot_id(robot)}/{topic}"


def status_key(robot: str, service: str) -> str:
    """Key of a service's status queryable: ``swervenav/<robot>/status/<service>``."""
    return f"{PREFIX}/{check_robot_id(robot)}/status/{_check_service(service)}"


def latch_key(robot: str, service: str) -> str:
    """Key of a service's e-stop latch queryable: ``swervenav/<robot>/latch/<service>``;
    ``*`` matches every robot or every service."""
    robot = robot if robot == "*" else check_robot_id(robot)
    service = service if service == "*" else _check_service(service)
    return f"{PREFIX}/{robot}/latch/{service}"


def parse_latch_key(key_expr: str) -> tuple[str, str]:
    """(robot, service) of a concrete latch key; raise ValueError otherwise."""
    parts = str(key_expr).split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] == "latch":
        return check_robot_id(parts[1]), _check_service(parts[3])
    raise ValueError(f"{key_expr!r} is not a swervenav latch key")


def alive_key(service: str, robot: str = "*") -> str:
    """Liveliness key ``swervenav/alive/<service>/<robot>``; ``*`` (the default) matches all robots."""
    robot = robot if robot == "*" else check_robot_id(robot)
    service = service if service == "*" else _check_service(service)
    return f"{PREFIX}/alive/{service}/{robot}"


def any_robot_key(topic: str) -> str:
    """Key expression of a per-robot topic for every robot: ``swervenav/*/<topic>``."""
    if topic not in ROBOT_TOPICS:
        raise ValueError(f"unknown per-robot topic {topic!r}; one of {', '.join(ROBOT_TOPICS)}")
    return f"{PREFIX}/*/{topic}"


def any_status_key(service: str = "*") -> str:
    """Key expression of the status queryables of every robot: ``swervenav/*/status/<service>``."""
    service = service if service == "*" else _check_service(service)
    return f"{PREFIX}/*/status/{service}"


def parse_key(key_expr: str) -> tuple[str, str]:
    """(robot, topic) of a concrete per-robot key, e.g. ``("0", "odom")``; ``("world",
    "obstacles")`` and ``("world", "reset")`` for the world keys; raise ValueError otherwise."""
    parts = str(key_expr).split("/")
    if len(parts) == 3 and parts[0] == PREFIX:
        if parts[1] == "world" and parts[2] in ("obstacles", "reset"):
            return "world", parts[2]
        if parts[2] in ROBOT_TOPICS:
            return check_robot_id(parts[1]), parts[2]
    raise ValueError(f"{key_expr!r} is not a swervenav per-robot or world key")


def message_of(topic: str) -> type[Message]:
    """The message class carried on a topic."""
    msg = TOPICS[topic].message
    if msg is None:
        raise ValueError(f"topic {topic!r} carries no message (liveliness token)")
    return msg


# ---- counting ------------------------------------------------------------------------
class Counters:
    """Named event counters, safe to bump from Zenoh's threads and read from any other."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class DropCounter(Counters):
    """Dropped messages per reason (a :class:`BadMessage` reason, or a service's own)."""

    def drop(self, reason: str | BadMessage, n: int = 1) -> None:
        self.add(reason.reason if isinstance(reason, BadMessage) else reason, n)
