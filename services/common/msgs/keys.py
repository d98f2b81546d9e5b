"""The keys: :data:`TOPICS`, the key table of :mod:`services.common.msgs` as data (each
key's message, publisher, subscribers and rate), and the functions that build and parse
key expressions."""

from __future__ import annotations

from dataclasses import dataclass

from services.common.msgs.messages import (NAME, Cancel, CmdVel, Collision, Control, EStop, Goal, Imu, Message,
                                           ModeMsg, Obstacles, Odom, Path, Progress, Reset, Scan, ScanPoints, Status,
                                           Waypoint, WheelCmd, WheelState)

PREFIX = "swervenav"
WORLD_OBSTACLES = f"{PREFIX}/world/obstacles"
WORLD_RESET = f"{PREFIX}/world/reset"
_RESERVED_ROBOTS = {"world", "alive"}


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
    if not isinstance(robot, str) or not NAME.fullmatch(robot) or robot in _RESERVED_ROBOTS:
        raise ValueError(f"invalid robot id {robot!r}: use 1-64 of [A-Za-z0-9_-], not world/alive")
    return robot


def _check_service(service: str) -> str:
    if not isinstance(service, str) or not NAME.fullmatch(service):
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

