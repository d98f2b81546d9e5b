"""``up --goal X,Y`` / ``--task N``: drive robot 0 there and judge the run.

:class:`GoalRun` follows the robot on the bus (the planner's progress, collisions, odometry,
modes); :class:`GoalSender` is the main loop's side: it waits until the required services
are up, publishes the goal (again every ``GOAL_REPEAT`` until the planner takes it), and
ends on the planner's ``reached`` (exit 0) or ``failed``, a collision, or the timeout
(exit 1), with one summary line: time, path length travelled, modes used."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from services.common import msgs

STARTUP_TIMEOUT = 90.0  # [s] --goal/--task: required services must be up within this
GOAL_REPEAT = 1.0  # [s] the goal is re-published until the planner takes it


class GoalRun:
    """Robot 0's goal: progress, collisions, distance travelled and modes (bus callbacks)."""

    def __init__(self, x: float, y: float, goal_id: int = 1, robot: str = "0"):
        self.x, self.y = x, y
        self.goal_id = goal_id
        self.robot = robot
        self._lock = threading.Lock()
        self.progress: msgs.Progress | None = None
        self.taken = False  # the planner reports this goal
        self.resent = 0  # times the goal went out again (the planner restarted)
        self.collision: str | None = None
        self.travelled = 0.0  # [m] while the goal is taken
        self.planned: float | None = None  # [m] the first path's length
        self.modes: dict[str, int] = {}
        self._last_xy: tuple[float, float] | None = None
        self.drops = msgs.DropCounter()

    def on_progress(self, sample) -> None:
        try:
            p = msgs.decode(msgs.Progress, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if p.goal_id == 0 and self.taken:  # a restarted planner holds no goal: send ours again
                self.taken = False
                self.resent += 1
            if p.goal_id == self.goal_id and p.state != "idle":
                self.taken = True
                if self.planned is None and p.state == "active" and p.remaining > 0:
                    self.planned = p.remaining
                self.progress = p

    def on_collision(self, sample) -> None:
        try:
            c = msgs.decode(msgs.Collision, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken and self.collision is None:
                self.collision = c.other

    def on_odom(self, sample) -> None:
        try:
            o = msgs.decode(msgs.Odom, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken and self._last_xy is not None:
                self.travelled += math.hypot(o.x - self._last_xy[0], o.y - self._last_xy[1])
            self._last_xy = (o.x, o.y)

    def on_mode(self, sample) -> None:
        try:
            m = msgs.decode(msgs.ModeMsg, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken:
                self.modes[m.mode] = self.modes.get(m.mode, 0) + 1

    def outcome(self) -> tuple[str, str] | None:
        """("reached" | "failed" | "collision", detail) once the run is over, else None."""
        with self._lock:
            if self.collision is not None:
                return "collision", f"collision with {self.collision}"
            p = self.progress
            if p is not None and p.state == "reached":
                return "reached", p.detail
            if p is not None and p.state == "failed":
                return "failed", p.detail
        return None

    def modes_text(self) -> str:
        with self._lock:
            total = sum(self.modes.values())
            if not total:
                return "none"
            parts = sorted(self.modes.items(), key=lambda kv: -kv[1])
            return " ".join(f"{m} {100 * n / total:.0f}%" for m, n in parts)


@dataclass
class GoalSender:
    """Sending robot 0's goal and watching its deadline, one main-loop step at a time."""

    run: GoalRun
    startup_timeout: float  # [s] the required services must be up within this
    timeout: float | None  # [s] after sending the goal; None: from the planned path's length
    say: Callable[[str], None]
    publisher: Any = None
    sent_at: float | None = None  # [s] monotonic
    last_put: float | None = None
    last_report: float = 0.0
    deadline: float | None = None
    limit: float | None = None
    sim_t0: float | None = None  # [s] robot 0's sim time when the goal was sent
    summary: str = ""

    def step(self, session, now: float, t0: float, missing: set[str], values: dict[str, str],
             restarts: int) -> int | None:
        """An exit status once the run is over (``summary`` says how), else None. ``missing``:
        the required services not up; ``restarts``: of every service so far."""
        run = self.run
        if self.sent_at is None:
            if missing:
                if now - t0 > self.startup_timeout:
                    self.summary = (f"FAILED: services not up after {self.startup_timeout:g} s: "
                                    f"{' '.join(sorted(missing))}")
                    return 1
                return None
            self.publisher = session.declare_publisher(msgs.key(run.robot, "goal"))
            self.sent_at = now
            self.sim_t0 = _sim_time(session, run.robot)
            self.say(f"goal {run.goal_id}: robot {run.robot} to ({run.x:g}, {run.y:g})")
        if not run.taken and (self.last_put is None or now - self.last_put >= GOAL_REPEAT):
            self.publisher.put(msgs.encode(msgs.Goal(time.time(), run.x, run.y, run.goal_id)))
            self.last_put = now
        if self.deadline is None and run.planned is not None:
            limit = self.timeout
            if limit is None:  # evaluate.py's limit T = 20 s + 4 s/m x L*, in wall seconds
                limit = (20.0 + 4.0 * run.planned) / float(values["rate"]) + 10.0
            self.deadline = now + limit
            self.limit = limit
        if self.deadline is None and self.timeout is not None and now - self.sent_at > self.timeout:
            self.deadline = now  # never planned within the timeout
        outcome = run.outcome()
        wall = now - self.sent_at
        if outcome is None and self.deadline is not None and now > self.deadline:
            outcome = ("timeout", f"not reached within {self.limit or self.timeout:g} s")
        if outcome is None:
            if now - self.last_report >= 5.0 and run.progress is not None:
                p = run.progress
                self.say(f"goal {run.goal_id}: {p.state}, {p.remaining:.2f} m to go ({p.distance:.2f} m straight)")
                self.last_report = now
            return None
        kind, detail = outcome
        sim_t1 = _sim_time(session, run.robot)
        sim = (sim_t1 - self.sim_t0) if sim_t1 is not None and self.sim_t0 is not None else None
        sim_text = f"{sim:.1f} s sim, " if sim is not None else ""
        planned = f" (planned {run.planned:.2f} m)" if run.planned is not None else ""
        head = "REACHED" if kind == "reached" else "FAILED"
        self.summary = (f"{head} ({run.x:g}, {run.y:g}) {values['scenario']} {values['method']}: "
                        f"{sim_text}{wall:.1f} s wall, travelled {run.travelled:.2f} m{planned}, "
                        f"modes {run.modes_text()}, restarts {restarts}; {detail}")
        return 0 if kind == "reached" else 1


def _sim_time(session, robot: str) -> float | None:
    """Robot ``robot``'s sim time [s] from the sim's status queryable, or None."""
    try:
        for reply in session.get(msgs.status_key(robot, "sim"), timeout=1.0):
            if reply.ok is not None:
                st = msgs.decode(msgs.Status, reply.ok.payload.to_bytes())
                if "sim_time_ms" in st.counters:
                    return st.counters["sim_time_ms"] / 1e3
    except msgs.BadMessage:
        return None
    return None
