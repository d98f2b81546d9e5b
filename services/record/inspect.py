"""``swervenav inspect``: what a recording holds, and a robot's trajectory by mode.

    swervenav inspect FILE.mcap [--plot OUT.png] [--robot R] [--json]

Per key: messages, mean rate, the longest gap between two messages (a stalled
publisher shows here); per robot: the mode switches (from ``mode``), the collisions
(from ``collision``: with what, and whether the robot was struck), the distance driven
(from ``odom``). ``--plot`` draws the robot's path, each stretch coloured by the mode
the fuzzy layer drove in, the obstacles of the recording, collisions as crosses.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from services.common import msgs

if TYPE_CHECKING:  # mcap and foxglove load only when a file is read
    from services.record.log import Record

MODE_COLOURS = {"SM": "#2563eb", "OM": "#16a34a", "LM": "#d97706", "RM": "#dc2626"}


@dataclass
class KeyStats:
    count: int = 0
    first_s: float = 0.0  # [s] after the recording's first message
    last_s: float = 0.0
    max_gap_s: float = 0.0
    rate_hz: float = 0.0


@dataclass
class RobotStats:
    mode_switches: int = 0
    modes: dict[str, int] = field(default_factory=dict)  # mode messages by mode
    collisions: list[dict] = field(default_factory=list)
    distance_m: float = 0.0


@dataclass
class Summary:
    file: str
    complete: bool
    truncated: str
    duration_s: float
    messages: int
    keys: dict[str, KeyStats]
    robots: dict[str, RobotStats]
    views: dict[str, int]  # Foxglove view topics and their counts
    bad: int  # bus records that did not decode

    def table(self) -> str:
        lines = [f"{self.file}: {self.messages} messages over {self.duration_s:.1f} s"
                 + ("" if self.complete else f"  (no summary: {self.truncated or 'not closed'}; read what is whole)")]
        lines.append(f"{'key':34} {'count':>8} {'rate Hz':>8} {'max gap s':>10}")
        for k, s in sorted(self.keys.items()):
            lines.append(f"{k:34} {s.count:8d} {s.rate_hz:8.1f} {s.max_gap_s:10.2f}")
        for r, s in sorted(self.robots.items()):
            modes = ", ".join(f"{m} {n}" for m, n in sorted(s.modes.items())) or "-"
            hits = ", ".join(f"{c['other']}{' (struck)' if c['struck'] else ''} at {c['t']:.1f} s"
                             for c in s.collisions) or "none"
            lines.append(f"robot {r}: {s.distance_m:.1f} m driven, {s.mode_switches} mode switches ({modes}); "
                         f"collisions: {hits}")
        if self.views:
            lines.append("Foxglove views: " + ", ".join(f"{t} {n}" for t, n in sorted(self.views.items())))
        if self.bad:
            lines.append(f"{self.bad} records did not decode (skipped)")
        return "\n".join(lines)


def summarise(path: str | Path) -> tuple[Summary, "list[Record]"]:
    """The :class:`Summary` of a recording and its bus records (sorted by receive time)."""
    from services.record.log import LogInfo, read_log

    info = LogInfo(Path(path))
    records, views = [], {}
    for rec in read_log(path, info):
        if rec.is_bus:
            records.append(rec)
        else:
            views[rec.topic] = views.get(rec.topic, 0) + 1
    records.sort(key=lambda r: r.log_time)
    t0 = records[0].log_time if records else 0
    keys: dict[str, KeyStats] = {}
    robots: dict[str, RobotStats] = {}
    last_mode: dict[str, str] = {}
    last_xy: dict[str, tuple[float, float]] = {}
    bad = 0
    for rec in records:
        t = (rec.log_time - t0) / 1e9
        s = keys.setdefault(rec.topic, KeyStats(first_s=t, last_s=t))
        s.max_gap_s = max(s.max_gap_s, t - s.last_s)
        s.count, s.last_s = s.count + 1, t
        robot, topic = msgs.parse_key(rec.topic)
        if robot == "world" or topic not in ("mode", "collision", "odom"):
            continue
        try:
            m = rec.message()
        except msgs.BadMessage:
            bad += 1
            continue
        r = robots.setdefault(robot, RobotStats())
        if isinstance(m, msgs.ModeMsg):
            r.modes[m.mode] = r.modes.get(m.mode, 0) + 1
            if robot in last_mode and last_mode[robot] != m.mode:
                r.mode_switches += 1
            last_mode[robot] = m.mode
        elif isinstance(m, msgs.Collision):
            r.collisions.append({"t": round(t, 3), "other": m.other, "struck": m.struck})
        elif isinstance(m, msgs.Odom):
            if robot in last_xy:
                r.distance_m += math.dist(last_xy[robot], (m.x, m.y))
            last_xy[robot] = (m.x, m.y)
    for s in keys.values():
        span = s.last_s - s.first_s
        s.rate_hz = (s.count - 1) / span if span > 0 else 0.0
    duration = (records[-1].log_time - t0) / 1e9 if records else 0.0
    return Summary(str(path), info.complete, info.truncated, duration, len(records), keys, robots, views,
                   bad), records


def plot(records: "list[Record]", robot: str, out: Path) -> int:
    """Draw ``robot``'s trajectory coloured by mode into ``out``; the odometry points drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from services.sim.scenario import Box

    mode, xs = "SM", []  # (x, y, mode) per odom message
    obstacles, hits = None, []
    for rec in records:
        r, topic = msgs.parse_key(rec.topic)
        if topic not in ("mode", "odom", "collision", "obstacles") or r not in (robot, "world"):
            continue
        try:
            m = rec.message()
        except msgs.BadMessage:
            continue
        if isinstance(m, msgs.ModeMsg):
            mode = m.mode
        elif isinstance(m, msgs.Odom):
            xs.append((m.x, m.y, mode))
        elif isinstance(m, msgs.Collision) and xs:
            hits.append(xs[-1][:2])
        elif isinstance(m, msgs.Obstacles):
            obstacles = m
    fig, ax = plt.subplots(figsize=(8, 6))
    if obstacles is not None:
        for x, y, l, w, yaw in obstacles.boxes:
            ax.add_patch(Polygon(Box((x, y), (l, w), yaw).corners(), closed=True, color="#9ca3af"))
        for x, y, rad in obstacles.circles:
            ax.add_patch(Circle((x, y), rad, color="#9ca3af"))
    for k in range(1, len(xs)):
        (x0, y0, _), (x1, y1, m1) = xs[k - 1], xs[k]
        ax.plot([x0, x1], [y0, y1], color=MODE_COLOURS[m1], lw=2)
    for name, colour in MODE_COLOURS.items():
        ax.plot([], [], color=colour, lw=2, label=name)
    if hits:
        ax.plot(*zip(*hits), "kx", ms=10, mew=2, label="collision")
    if xs:
        ax.plot(xs[0][0], xs[0][1], "ko", label="start")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"robot {robot}: trajectory by motion mode")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return len(xs)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="summarise a recording (keys, rates, gaps, modes, collisions); plot it",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="draw a robot's trajectory by mode")
    p.add_argument("--robot", default=None, help="the robot to plot (default: the first)")
    p.add_argument("--json", action="store_true", help="the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from services.record.log import LogError

    try:
        summary, records = summarise(args.file)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(asdict(summary), indent=2))
    else:
        print(summary.table())
    if args.plot:
        robot = args.robot or next(iter(sorted(summary.robots, key=lambda s: (len(s), s))), None)
        if robot is None:
            print("error: no robot's odometry in the recording to plot", file=sys.stderr)
            return 2
        n = plot(records, robot, Path(args.plot))
        print(f"plot: {args.plot} ({n} poses of robot {robot})", file=sys.stderr if args.json else sys.stdout)
    return 0
