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

    def position(self) -> tuple[float, float] | None:
        """Robot ``robot``'s newest odometry position [m], or None before the first."""
        with self._lock:
            return self._last_xy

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


TOUR_SETTLE = 10.0  # [s wall] a leg's world reset must have moved robot 0 to its start within this
START_TOL = 0.3  # [m] robot 0 is at its task's start


def draw_tour(n_tasks: int, legs: int, seed: int) -> list[int]:
    """``legs`` distinct task indices of ``n_tasks``, drawn by ``seed`` (not picked by outcome)."""
    import numpy as np

    return [int(t) for t in np.random.default_rng(seed).choice(n_tasks, size=min(legs, n_tasks), replace=False)]


@dataclass
class TourSender:
    """``up --tour N``: robot 0 through N tasks of the scenario, one after another.

    Each leg resets the world with robot 0 at its task's start (``Reset.task``), waits for
    the odometry to say so, then runs a :class:`GoalSender` to the task's goal; the summary
    has one line per leg and a total. Exit 0 when every service stayed up (no restart) and
    more than half of the legs reached their goal."""

    tasks: list[int]
    starts: list[tuple[float, float]]
    goals: list[tuple[float, float]]
    startup_timeout: float
    timeout: float | None
    say: Callable[[str], None]
    leg: int = -1
    run: GoalRun | None = None
    sender: GoalSender | None = None
    reset_put: float | None = None
    reset_since: float | None = None
    reset_publisher: Any = None
    results: list[tuple[int, bool, str]] | None = None  # (task, reached, summary line)
    summary: str = ""

    def _next_leg(self) -> None:
        self.leg += 1
        gx, gy = self.goals[self.leg]
        self.run = GoalRun(gx, gy, goal_id=self.leg + 1)
        self.sender = None
        self.reset_put = self.reset_since = None

    # the bus callbacks of the leg in progress (one subscription each for the whole tour)
    def on_progress(self, sample) -> None:
        if self.run is not None:
            self.run.on_progress(sample)

    def on_collision(self, sample) -> None:
        if self.run is not None:
            self.run.on_collision(sample)

    def on_odom(self, sample) -> None:
        if self.run is not None:
            self.run.on_odom(sample)

    def on_mode(self, sample) -> None:
        if self.run is not None:
            self.run.on_mode(sample)

    def step(self, session, now: float, t0: float, missing: set[str], values: dict[str, str],
             restarts: int) -> int | None:
        if self.results is None:
            self.results = []
            self._next_leg()
        run = self.run
        if self.sender is None:  # reset the world to this leg's start, then send its goal
            if missing:
                if now - t0 > self.startup_timeout:
                    self.summary = f"FAILED: services not up after {self.startup_timeout:g} s: {' '.join(sorted(missing))}"
                    return 1
                return None
            if self.reset_publisher is None:
                self.reset_publisher = session.declare_publisher(msgs.WORLD_RESET)
            task = self.tasks[self.leg]
            if self.reset_put is None or now - self.reset_put >= GOAL_REPEAT:  # the sim drops a repeated id
                self.reset_publisher.put(msgs.encode(msgs.Reset(time.time(), values["scenario"],
                                                                int(values["robots"]), 1000 + self.leg, task)))
                self.reset_put = now
                self.reset_since = self.reset_since or now
            xy = run.position()
            sx, sy = self.starts[self.leg]
            if xy is not None and math.hypot(xy[0] - sx, xy[1] - sy) < START_TOL:
                self.say(f"tour leg {self.leg + 1} of {len(self.tasks)}: {values['scenario']} task {task}")
                self.sender = GoalSender(run, self.startup_timeout, self.timeout, self.say)
            elif now - self.reset_since > TOUR_SETTLE:
                self.summary = f"FAILED: the world reset to task {task} did not move robot 0 to its start"
                return 1
            else:
                return None
        rc = self.sender.step(session, now, t0, missing, values, restarts)
        if rc is None:
            return None
        task = self.tasks[self.leg]
        self.results.append((task, rc == 0, self.sender.summary))
        print(f"task {task:3d}: {self.sender.summary}", flush=True)
        if self.leg + 1 < len(self.tasks):
            self._next_leg()
            return None
        reached = sum(ok for _, ok, _ in self.results)
        n = len(self.results)
        self.summary = (f"TOUR {'PASSED' if reached * 2 > n and not restarts else 'FAILED'}: reached {reached} of {n} "
                        f"{values['scenario']} tasks ({', '.join(str(t) for t, ok, _ in self.results if ok) or 'none'}"
                        f"; missed {', '.join(str(t) for t, ok, _ in self.results if not ok) or 'none'}) "
                        f"with {values['method']}, restarts {restarts}")
        return 0 if reached * 2 > n and not restarts else 1
