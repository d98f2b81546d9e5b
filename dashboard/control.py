"""Operator commands, validated, as bus messages (no Zenoh here: the bridge publishes).

:class:`FleetControl` is what the dashboard's buttons and the REST API call. Every
command is checked first - a known robot, finite numbers, a goal inside the map and
clear of obstacles (:class:`services.planner.astar.GlobalPlanner`'s own check), a
teleop twist within the robot's limits, no e-stop engaged - and refused with a
:class:`CommandError` (an HTTP status and a message that says what is wrong). An
accepted command returns the ``(key, message)`` pairs to publish; :meth:`FleetControl.tick`
returns the periodic ones.

Who drives (``services/fuzzy/node.py``): ``Control(auto)`` lets the policy's ``cmd_vel``
drive, ``Control(teleop)`` the operator's ``teleop`` stream. So:

- a goal switches the robot to ``auto``; a teleop command (or a cancel) to ``teleop``;
- while a robot is in ``teleop`` its target twist is streamed at ``teleop_hz`` (zero
  once the command expires), so the fuzzy watchdog never trips on a quiet operator;
- DEAD-MAN: every teleop command expires after its hold (at most
  :data:`MAX_TELEOP_DURATION`, :data:`TELEOP_HOLD` by default) unless the client that
  sent it (its ``owner``: a browser, or ``api``) sends it again; a command is never held
  until changed, and :meth:`FleetControl.drop_owner` zeroes what a departing client set;
- the e-stop latches per robot: ``EStop(engaged)`` (repeated at 2 Hz), ``Control(teleop)``
  and zero twists. The sim, the fuzzy and the policy services hold the latch too
  (``services/common/latch.py``); the operator state follows the latch read on the bus
  (:meth:`FleetControl.adopt_estop`: another dashboard's e-stop, or the latch a restarted
  dashboard reads from the services). Goals, teleop and ``auto`` are refused (409) until
  :meth:`FleetControl.release`; a release leaves the robot in ``teleop`` at zero. Who may
  release (the operator role) is the caller's check: the dashboard's and the API's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from services.common import msgs
from services.common.msgs import Cancel, CmdVel, Control, EStop, Goal, Message, Reset
from services.common.robot import ConfigError, RobotConfig
from services.planner.astar import GlobalPlanner, PlanningError
from services.sim.scenario import SHIPPED, Scenario, load_scenario

from dashboard.state import FleetState

Out = tuple[str, Message]  # (key expression, message) to publish

ESTOP_REPEAT = 0.5  # [s] an engaged e-stop is re-published this often
CONTROL_REPEAT = 1.0  # [s] Control(teleop) is re-published this often while held
TELEOP_HOLD = 0.5  # [s] a teleop command's default hold (the dead-man's release time)
MAX_TELEOP_DURATION = 1.0  # [s] the longest hold: past it the sender must refresh the command


class CommandError(Exception):
    """A refused command: ``status`` is the HTTP status, ``message`` says why."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass
class Operator:
    """The operator's side of one robot: who drives, the e-stop latch, the teleop target."""

    control: str = "auto"  # auto | teleop
    estop: bool = False
    estop_reason: str = ""
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vx [m/s], vy [m/s], wz [rad/s]
    target_until: float = -math.inf  # [s] monotonic expiry of the teleop command (dead-man)
    owner: str = ""  # who sent the teleop command: a dashboard client, or "api"
    goal_id: int = 0  # the last goal id this dashboard sent
    last_teleop: float = -math.inf  # [s] monotonic time of the last teleop sample sent
    last_control: float = -math.inf
    last_estop: float = -math.inf

    def active_target(self, now: float) -> tuple[float, float, float]:
        if self.estop or now > self.target_until:
            return (0.0, 0.0, 0.0)
        return self.target

    def hold_still(self) -> None:
        self.target, self.target_until, self.owner = (0.0, 0.0, 0.0), -math.inf, ""


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CommandError(422, f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise CommandError(422, f"{name} must be a finite number, got {value}")
    return float(value)


def scenario_names(extra: Iterable[str] = ()) -> list[str]:
    """The shipped scenarios plus any other scenario the dashboard was started with."""
    return list(dict.fromkeys([*SHIPPED, *extra]))


class FleetControl:
    """Validated operator commands for every robot of the fleet (see the module docstring)."""

    def __init__(self, robot: RobotConfig, scenario: str | Path, fleet: FleetState,
                 robot_ids: Iterable[str] = ("0",), teleop_hz: float = 20.0):
        self.robot = robot
        self.fleet = fleet
        self.teleop_period = 1.0 / teleop_hz  # [s]
        self.operators: dict[str, Operator] = {}
        self._planners: dict[str, GlobalPlanner] = {}
        self.scenario_name = str(scenario)
        self.scenario: Scenario = self._load(self.scenario_name)
        self.planner = self._planner(self.scenario_name, self.scenario)
        self.configured: list[str] = [msgs.check_robot_id(r) for r in robot_ids]
        self.reset_id = 0  # the last Reset id this dashboard sent
        self._adopted = 0  # the last Reset id applied here
        for rid in self.configured:
            self.operators[rid] = Operator()
            fleet.robot(rid)

    # ---- helpers -------------------------------------------------------------------
    @staticmethod
    def _load(name: str) -> Scenario:
        try:
            return load_scenario(name)
        except ConfigError as exc:
            raise CommandError(422, f"unknown scenario {name!r}: {exc}") from None

    def _planner(self, name: str, scenario: Scenario) -> GlobalPlanner:
        planner = self._planners.get(name)
        if planner is None:
            planner = self._planners[name] = GlobalPlanner(scenario, self.robot)
        return planner

    def robot_ids(self) -> list[str]:
        ids = set(self.configured) | set(self.fleet.robot_ids())
        return sorted(ids, key=lambda s: (len(s), s))

    def operator(self, robot_id: str) -> Operator:
        """The operator state of a known robot; 404 for any other id."""
        if robot_id not in self.robot_ids():
            known = ", ".join(self.robot_ids()) or "none"
            raise CommandError(404, f"unknown robot {robot_id!r} (known robots: {known})")
        op = self.operators.get(robot_id)
        if op is None:
            op = self.operators[robot_id] = Operator()
        return op

    def _not_replayed(self, robot_id: str, what: str) -> None:
        """A replayed robot is a recording: nothing listens to its commands, and a live robot of
        the same id (a forced replay) must not be driven from a view of the past."""
        if self.fleet.replayed(robot_id):
            raise CommandError(409, f"robot {robot_id} is a replay (swervenav replay): {what} is refused")

    def _not_stopped(self, robot_id: str, op: Operator, what: str) -> None:
        self._not_replayed(robot_id, what)
        if op.estop:
            raise CommandError(409, f"robot {robot_id}: e-stop engaged ({op.estop_reason or 'operator'}); "
                                    f"release it before {what}")

    def _control(self, robot_id: str, op: Operator, mode: str, now: float, wall: float) -> list[Out]:
        """Switch who drives; the Control is sent even when unchanged (a restarted fuzzy
        service, or another dashboard, may think otherwise)."""
        op.control = mode
        op.last_control = now
        return [(msgs.key(robot_id, "control"), Control(wall, mode))]

    def _teleop_sample(self, robot_id: str, op: Operator, now: float, wall: float) -> Out:
        vx, vy, wz = op.active_target(now)
        op.last_teleop = now
        return msgs.key(robot_id, "teleop"), CmdVel(wall, vx, vy, wz, "teleop")

    # ---- validation ----------------------------------------------------------------
    def validate_goal(self, x: float, y: float) -> tuple[float, float]:
        """A goal inside the map and clear of the (inflated) obstacles, or 422."""
        x, y = _finite("x", x), _finite("y", y)
        x0, y0, x1, y1 = self.scenario.bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise CommandError(422, f"goal ({x:.2f}, {y:.2f}) is outside the map of {self.scenario.name}: "
                                    f"x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}] m")
        try:
            self.planner.plan((x, y), (x, y))  # the planner's own start/goal checks
        except PlanningError as exc:
            raise CommandError(422, str(exc).replace("start (", "goal (")) from None
        return x, y

    def validate_twist(self, vx: float, vy: float, wz: float) -> tuple[float, float, float]:
        """A body twist within the robot's limits, or 422."""
        vx, vy, wz = _finite("vx", vx), _finite("vy", vy), _finite("wz", wz)
        r = self.robot
        for name, value, limit, unit in (("vx", vx, r.vx_max, "m/s"), ("vy", vy, r.vy_max, "m/s"),
                                         ("wz", wz, r.wz_max, "rad/s")):
            if abs(value) > limit + 1e-9:
                raise CommandError(422, f"{name} = {value:g} {unit} is beyond the robot limit "
                                        f"+-{limit:g} {unit} ({r.name})")
        return vx, vy, wz

    # ---- commands ------------------------------------------------------------------
    def goal(self, robot_id: str, x: float, y: float, now: float, wall: float) -> list[Out]:
        """Send robot ``robot_id`` to (x, y) [m] under the policy (switches to ``auto``)."""
        op = self.operator(robot_id)
        x, y = self.validate_goal(x, y)
        self._not_stopped(robot_id, op, "setting a goal")
        seen = self.fleet.robots.get(robot_id)
        seen_id = seen.goal.id if seen is not None and seen.goal is not None else 0
        op.goal_id = max(op.goal_id, seen_id) + 1
        op.hold_still()
        out = self._control(robot_id, op, "auto", now, wall)
        out.append((msgs.key(robot_id, "goal"), Goal(wall, x, y, op.goal_id)))
        return out

    def cancel(self, robot_id: str, now: float, wall: float) -> list[Out]:
        """Drop the robot's goal and hold it still (``teleop`` at zero)."""
        op = self.operator(robot_id)
        self._not_replayed(robot_id, "cancel")
        seen = self.fleet.robots.get(robot_id)
        goal_id = seen.goal.id if seen is not None and seen.goal is not None else op.goal_id
        op.hold_still()
        out: list[Out] = [(msgs.key(robot_id, "cancel"), Cancel(wall, goal_id))]
        out += self._control(robot_id, op, "teleop", now, wall)
        out.append(self._teleop_sample(robot_id, op, now, wall))
        return out

    def teleop(self, robot_id: str, vx: float, vy: float, wz: float, now: float, wall: float,
               duration: float = TELEOP_HOLD, owner: str = "api") -> list[Out]:
        """Drive with a body twist for ``duration`` s (the dead-man: ``owner`` refreshes it)."""
        op = self.operator(robot_id)
        twist = self.validate_twist(vx, vy, wz)
        duration = _finite("duration", duration)
        if not 0.0 < duration <= MAX_TELEOP_DURATION:
            raise CommandError(422, f"duration = {duration:g} s must be in (0, {MAX_TELEOP_DURATION:g}] s "
                                    "(a teleop command is a dead-man: send it again to keep driving)")
        self._not_stopped(robot_id, op, "teleop")
        op.target, op.target_until, op.owner = twist, now + duration, owner
        out = self._control(robot_id, op, "teleop", now, wall)
        out.append(self._teleop_sample(robot_id, op, now, wall))
        return out

    def set_control(self, robot_id: str, mode: str, now: float, wall: float) -> list[Out]:
        """Switch who drives: ``auto`` (the policy) or ``teleop`` (the operator, at zero)."""
        op = self.operator(robot_id)
        if mode not in ("auto", "teleop"):
            raise CommandError(422, f"control mode must be 'auto' or 'teleop', got {mode!r}")
        self._not_replayed(robot_id, "switching control")
        if mode == "auto":
            self._not_stopped(robot_id, op, "switching to auto")
        op.hold_still()
        out = self._control(robot_id, op, mode, now, wall)
        if mode == "teleop":
            out.append(self._teleop_sample(robot_id, op, now, wall))
        return out

    def estop(self, robot_id: str, now: float, wall: float, reason: str = "operator") -> list[Out]:
        """Engage the e-stop of one robot (latched until :meth:`release`)."""
        op = self.operator(robot_id)
        op.estop, op.estop_reason = True, str(reason)[:200] or "operator"
        op.hold_still()
        op.last_estop = now
        out: list[Out] = [(msgs.key(robot_id, "estop"), EStop(wall, True, op.estop_reason))]
        op.control = "teleop"
        op.last_control = now
        out.append((msgs.key(robot_id, "control"), Control(wall, "teleop")))
        out.append(self._teleop_sample(robot_id, op, now, wall))
        return out

    def drop_owner(self, owner: str) -> list[str]:
        """Zero every teleop command ``owner`` sent (it went away); the robots it drove."""
        dropped = [rid for rid, op in self.operators.items() if op.owner == owner]
        for rid in dropped:
            self.operators[rid].hold_still()
        return dropped

    def adopt_estop(self, robot_id: str, engaged: bool, reason: str = "") -> bool:
        """Follow the e-stop latch read on the bus for ``robot_id``; True if it changed here.

        An engaged latch read on the bus (another dashboard's e-stop, or a service's latch
        read at start) is held here as if this dashboard had engaged it; a release read on
        the bus is followed too (an operator released it elsewhere).
        """
        try:
            op = self.operator(robot_id)
        except CommandError:
            return False
        if op.estop == engaged:
            return False
        if engaged:
            op.estop, op.estop_reason = True, (reason or "e-stop")[:200]
            op.hold_still()
            op.control = "teleop"
        else:
            op.estop, op.estop_reason = False, ""
            op.hold_still()
        return True

    def release(self, robot_id: str, now: float, wall: float) -> list[Out]:
        """Release the e-stop; the robot stays in ``teleop`` at zero until told otherwise."""
        op = self.operator(robot_id)
        self._not_replayed(robot_id, "releasing the e-stop")
        was = op.estop
        op.estop, op.estop_reason = False, ""
        op.hold_still()
        out: list[Out] = [(msgs.key(robot_id, "estop"), EStop(wall, False, "released" if was else ""))]
        out.append(self._teleop_sample(robot_id, op, now, wall))
        return out

    def reset(self, scenario: str | None, robots: int | None, now: float, wall: float) -> list[Out]:
        """Restart the world (``scenario`` and ``robots`` default to the current ones)."""
        name = self.scenario_name if scenario is None else str(scenario)
        count = len(self.configured) if robots is None else robots
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= msgs.MAX_ROBOTS:
            raise CommandError(422, f"robots = {count!r} must be an integer in [1, {msgs.MAX_ROBOTS}]")
        if name not in SHIPPED and name != self.scenario_name:
            raise CommandError(422, f"unknown scenario {name!r}; one of {', '.join(scenario_names([self.scenario_name]))}")
        self._switch(name, self._load(name), count)
        # Ids increase across dashboard restarts too (the sim ignores a repeated id).
        seen = self.fleet.reset.id if self.fleet.reset is not None else 0
        self.reset_id = max(self.reset_id, seen) + 1
        self.reset_id = max(self.reset_id, int(wall * 1e3))
        self._adopted = self.reset_id
        return [(msgs.WORLD_RESET, Reset(wall, name, count, self.reset_id))]

    def _switch(self, name: str, scenario: Scenario, count: int) -> None:
        self.scenario_name, self.scenario = name, scenario
        self.planner = self._planner(name, scenario)
        self.configured = [str(i) for i in range(count)]
        latched = {rid: op for rid, op in self.operators.items() if op.estop and rid in self.configured}
        self.operators = {rid: latched.get(rid, Operator()) for rid in self.configured}
        self.fleet.reset_robots(tuple(self.configured))

    def adopt_reset(self) -> bool:
        """Follow a world reset someone else published (the launcher, another dashboard):
        its scenario and robots become the dashboard's. True if anything changed."""
        reset = self.fleet.reset
        if reset is None or reset.id == self._adopted:
            return False
        self._adopted = reset.id
        if reset.scenario == self.scenario_name and reset.robots == len(self.configured):
            return False
        try:
            scenario = load_scenario(reset.scenario)
        except ConfigError:
            return False  # a scenario this machine does not have: keep drawing the old one
        self._switch(reset.scenario, scenario, reset.robots)
        return True

    # ---- periodic ------------------------------------------------------------------
    def tick(self, now: float, wall: float) -> list[Out]:
        """The periodic messages due now: teleop streams, repeated e-stops and controls."""
        out: list[Out] = []
        for rid, op in self.operators.items():
            if op.control == "teleop" and now - op.last_teleop >= self.teleop_period - 1e-6:
                out.append(self._teleop_sample(rid, op, now, wall))
            if op.control == "teleop" and now - op.last_control >= CONTROL_REPEAT:
                op.last_control = now
                out.append((msgs.key(rid, "control"), Control(wall, "teleop")))
            if op.estop and now - op.last_estop >= ESTOP_REPEAT:
                op.last_estop = now
                out.append((msgs.key(rid, "estop"), EStop(wall, True, op.estop_reason)))
        return out

    def operator_snapshot(self, robot_id: str, now: float) -> dict:
        op = self.operator(robot_id)
        vx, vy, wz = op.active_target(now)
        return {"control": op.control, "estop": op.estop, "estop_reason": op.estop_reason,
                "teleop": {"vx": vx, "vy": vy, "wz": wz}, "teleop_owner": op.owner if any((vx, vy, wz)) else "",
                "goal_id": op.goal_id}

    def scenarios(self) -> list[dict]:
        out = []
        for name in scenario_names([self.scenario_name]):
            try:
                sc = load_scenario(name)
            except ConfigError:
                continue
            out.append({"name": name, "description": sc.description, "bounds": list(sc.bounds),
                        "static": len(sc.static), "dynamic": len(sc.dynamic), "tasks": len(sc.tasks),
                        "current": name == self.scenario_name})
        return out
