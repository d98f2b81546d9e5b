"""``swervenav replay``: a recording back on the bus, in time order, as if live.

    swervenav replay FILE.mcap [--rate R] [--loop] [--start S] [--force]

Message k of the recording (sorted by receive time t_k) is published at

    wall(k) = wall_0 + (t_k - t_start) / R        for t_k >= t_start = t_0 + S

Replay is a view, never a driver:

- it publishes only what services *report* (odom, scan, points, imu, wheel_state,
  mode, path, waypoint, progress, collision, obstacles); the keys that command or
  change a machine (:data:`NEVER_REPLAYED`: wheel_cmd, cmd_vel, teleop, control, goal,
  cancel, estop, reset) are skipped, so a replay cannot move a robot;
- it holds a liveliness token ``swervenav/alive/replay/<robot>`` for every robot it
  replays: the dashboard marks that robot REPLAY and refuses its commands;
- it refuses to start when a service of the same robot is alive on the bus (its data
  would mix with the replay's) unless ``--force``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from services.common import msgs
from services.common.args import non_negative, positive
from services.common.process import stop_on_signals
from services.common.bus import BusConfigError, add_bus_args, bus_from_args, open_session

if TYPE_CHECKING:  # mcap and foxglove load only when a replay runs
    from services.record.log import Record

NEVER_REPLAYED = frozenset({"wheel_cmd", "cmd_vel", "teleop", "control", "goal", "cancel", "estop", "reset"})
REPLAY_SERVICE = "replay"  # the liveliness token's service name


@dataclass(frozen=True)
class Plan:
    """What a replay sends: (due [s after start], key, payload), in order; the robots in it."""

    items: list[tuple[float, str, bytes]]
    robots: list[str]
    skipped: dict[str, int]  # by reason: "command" (never replayed), bad-record reasons


def plan(records: "list[Record]", rate: float = 1.0, start: float = 0.0) -> Plan:
    """The schedule of ``records`` (sorted by receive time) at ``rate`` from ``start`` s in."""
    items: list[tuple[float, str, bytes]] = []
    robots: set[str] = set()
    skipped: dict[str, int] = {}
    if not records:
        return Plan(items, [], skipped)
    t_start = records[0].log_time + int(start * 1e9)
    for rec in records:
        if rec.log_time < t_start:
            continue
        try:
            robot, topic = msgs.parse_key(rec.topic)
        except ValueError:
            skipped["key"] = skipped.get("key", 0) + 1
            continue
        if topic in NEVER_REPLAYED:
            skipped["command"] = skipped.get("command", 0) + 1
            continue
        try:
            payload = msgs.encode(rec.message())
        except msgs.BadMessage as exc:
            skipped[exc.reason] = skipped.get(exc.reason, 0) + 1
            continue
        if robot != "world":
            robots.add(robot)
        items.append(((rec.log_time - t_start) / 1e9 / rate, rec.topic, payload))
    return Plan(items, sorted(robots, key=lambda s: (len(s), s)), skipped)


def live_services(session, robots: list[str], timeout: float = 1.0) -> dict[str, list[str]]:
    """The services alive on the bus for each of ``robots`` (replays excluded)."""
    out: dict[str, list[str]] = {}
    for reply in session.liveliness().get(msgs.alive_key("*"), timeout=timeout):
        if reply.ok is None:
            continue
        parts = str(reply.ok.key_expr).split("/")
        if len(parts) == 4 and parts[2] != REPLAY_SERVICE and parts[3] in robots:
            out.setdefault(parts[3], []).append(parts[2])
    return out


def replay(p: Plan, session, stop_event: threading.Event, loop: bool = False, say=print) -> int:
    """Publish ``p`` on ``session`` in time; the messages sent."""
    pubs: dict[str, object] = {}
    sent = 0
    while not stop_event.is_set():
        t0 = time.monotonic()
        for due, key_expr, payload in p.items:
            wait = t0 + due - time.monotonic()
            if wait > 0 and stop_event.wait(wait):
                break
            pub = pubs.get(key_expr)
            if pub is None:
                pub = pubs[key_expr] = session.declare_publisher(key_expr)
            pub.put(payload)
            sent += 1
        if not loop:
            break
        say(f"  replayed {sent} messages; looping")
    return sent


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="republish a recording on the bus (the dashboard shows it as a replay)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--rate", type=positive, default=1.0, help="playback speed, 1 = as recorded (default: 1)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    p.add_argument("--start", type=non_negative, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--force", action="store_true", help="replay even where the same robot is live on the bus")
    add_bus_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    try:
        bus = bus_from_args(args)
    except BusConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from services.record.log import LogError, LogInfo, bus_records

    info = LogInfo(args.file)
    try:
        p = plan(bus_records(args.file, info), args.rate, args.start)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if info.truncated:
        print(f"note: {args.file} was cut short ({info.truncated}); replaying what is whole", file=sys.stderr)
    if not p.items:
        print(f"error: {args.file}: nothing to replay after {args.start:g} s", file=sys.stderr)
        return 2
    stop_event = stop_on_signals(stop_event)
    import zenoh

    try:
        with open_session(bus) as session:
            live = live_services(session, p.robots)
            if live and not args.force:
                who = "; ".join(f"robot {r}: {', '.join(sorted(s))}" for r, s in sorted(live.items()))
                print(f"error: the recorded robots are live on this bus ({who}); a replay would mix with them. "
                      "Replay on another bus (--connect), or pass --force", file=sys.stderr)
                return 2
            tokens = [session.liveliness().declare_token(msgs.alive_key(REPLAY_SERVICE, r)) for r in p.robots]
            print(f"replaying {len(p.items)} messages of robots {', '.join(p.robots) or '-'} "
                  f"over {p.items[-1][0]:.1f} s at {args.rate:g}x (skipped {p.skipped or 0})", flush=True)
            sent = replay(p, session, stop_event, args.loop)
            for t in tokens:
                t.undeclare()
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1
    print(f"replayed {sent} messages", flush=True)
    return 0
