"""Bus-free core of the fuzzy service: validate inputs, pick who drives, watchdog, one tick.

:class:`FuzzyNode` is everything ``services/fuzzy/service.py`` does except Zenoh:

- :meth:`FuzzyNode.handle` decodes one payload of an input topic (``cmd_vel``,
  ``teleop``, ``control``, ``wheel_state``) with the robot's :class:`Limits`; a bad
  payload is counted by reason and dropped, never acted on.
- :class:`CommandArbiter` picks the command that drives: while ``control`` is ``auto``
  the newest policy ``cmd_vel``, while ``teleop`` the newest operator ``teleop``;
  either only while *fresh* (received within ``deadline`` seconds, local monotonic
  receive time, so no clock agreement between processes is needed). In ``teleop`` a
  stale operator stops the robot; it is not silently handed back to the policy - that
  takes a ``Control(mode="auto")``. A command that was already old when it arrived (held
  up in a stalled link and delivered in a burst when it recovers) is dropped too:
  :class:`TransitLag` compares its transit time with the least one seen recently.
- :meth:`FuzzyNode.tick` runs :class:`FuzzyController` on that command, or, with no
  fresh command, the WATCHDOG's protective stop: every wheel speed 0, the wheel angles
  kept where they are (``FuzzyController.stop``). Fresh measured wheel angles
  (``wheel_state``) feed the transition supervisor. Every tick's ``mode`` message also
  carries the controller's dwell left and rate-limited command (a Markov policy's state).
- the e-stop latch (:class:`services.common.latch.LatchTable`): while it is engaged (or,
  in the service, not read from the bus yet) every tick is a protective stop.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

from services.common.msgs import (
    BadMessage,
    CmdVel,
    Control,
    EStop,
    Counters,
    DropCounter,
    Limits,
    Message,
    ModeMsg,
    ServiceState,
    Status,
    WheelCmd,
    WheelState,
    decode,
)
from services.common.latch import LatchTable
from services.common.robot import RobotConfig
from services.fuzzy.controller import ControllerSettings, FuzzyController, WheelCommand

log = logging.getLogger(__name__)

# Input topic -> (message class, the CmdVel source it must carry).
INPUTS: dict[str, tuple[type[Message], str | None]] = {
    "cmd_vel": (CmdVel, "policy"),
    "teleop": (CmdVel, "teleop"),
    "control": (Control, None),
    "wheel_state": (WheelState, None),
    "estop": (EStop, None),
}


class TransitLag:
    """Is a command late on arrival? Without trusting the sender's clock to agree with ours.

    Each command carries its sender's wall-clock ``stamp``; its apparent transit time is
    lag = t_received - stamp (transit plus the clocks' offset). The least lag of the
    commands taken in the last ``window`` seconds is the offset plus the fastest transit,
    so a command whose lag exceeds it by more than ``deadline`` waited that long in
    transit - a queue behind a stall, delivered in a burst - and is late. One whose lag
    is below it by more than ``future`` claims a stamp from the sender's future (forged,
    or its clock stepped) and is refused too, so it cannot drag the floor down. Either
    way the robot stops (the safe side) until the window has forgotten the old floor.
    """

    def __init__(self, deadline: float, window: float = 5.0, future: float = 1.0):
        self.deadline, self.window, self.future = deadline, window, future
        # (received_wall, lag) of taken commands with increasing lags: the front is the
        # window's least lag (a sliding-window minimum, O(1) per command in a storm too).
        self._floor: deque[tuple[float, float]] = deque()

    def late(self, stamp: float, received_wall: float) -> bool:
        """True if the command is late (or from the future); else it is taken into the floor."""
        while self._floor and received_wall - self._floor[0][0] > self.window:
            self._floor.popleft()
        lag = received_wall - stamp
        if self._floor:
            floor = self._floor[0][1]
            if lag - floor > self.deadline or floor - lag > self.future:
                return True
        while self._floor and self._floor[-1][1] >= lag:
            self._floor.pop()
        self._floor.append((received_wall, lag))
        return False


class CommandArbiter:
    """The newest command of each source and the control mode; picks the fresh one that drives."""

    def __init__(self, deadline: float):
        self.deadline = deadline  # [s]
        self.control = "auto"
        self._latest: dict[str, tuple[CmdVel, float]] = {}

    def offer(self, cmd: CmdVel, received: float) -> None:
        self._latest[cmd.source] = (cmd, received)

    def set_control(self, mode: str) -> None:
        self.control = mode

    def select(self, now: float) -> CmdVel | None:
        """The command to drive with now, or None (watchdog: nothing fresh from the active source)."""
        hit = self._latest.get("teleop" if self.control == "teleop" else "policy")
        if hit is None or now - hit[1] > self.deadline:
            return None
        return hit[0]


@dataclass(frozen=True)
class TickOutput:
    """What one tick publishes."""

    wheel: WheelCmd
    mode: ModeMsg
    stopped: bool  # protective stop (no fresh command)


class FuzzyNode:
    """Fuzzy controller + arbiter + watchdog + counters, driven by ``handle`` and ``tick``."""

    def __init__(self, robot: RobotConfig, deadline: float, rate_hz: float,
                 settings: ControllerSettings = ControllerSettings(), time_scale: float = 1.0,
                 robot_id: str = "0", latches: LatchTable | None = None):
        self.robot = robot
        self.time_scale = time_scale  # sim seconds per wall second (the sim's --rate)
        self.deadline = deadline  # [s]
        self.period = 1.0 / rate_hz  # [s]
        self.limits = Limits.from_robot(robot)
        self.controller = FuzzyController(robot, settings)
        self.arbiter = CommandArbiter(deadline)
        self.counters = Counters()
        self.drops = DropCounter()
        self.stopped = True  # no command yet: start in protective stop
        self.robot_id = robot_id
        # An engaged latch holds the stop whatever the commands; a bare node starts released.
        self.latches = latches if latches is not None else LatchTable.released()
        self.active_source = "none"
        self.transit = {src: TransitLag(deadline) for src in ("policy", "teleop")}
        self._wheel_state: tuple[WheelState, float] | None = None
        self._last_tick: float | None = None
        self._last_cmd: CmdVel | None = None  # the command the acceleration limit last advanced on
        self._last_advance: float | None = None  # [s] when

    # ---- inputs ------------------------------------------------------------------
    def handle(self, topic: str, payload: bytes, received: float, received_wall: float | None = None) -> Message | None:
        """Validate and take one input payload (received at monotonic ``received``, wall
        ``received_wall``: given, late commands are dropped); the message, or None if dropped."""
        cls, source = INPUTS[topic]
        try:
            msg = decode(cls, payload, limits=self.limits)
            if source is not None and msg.source != source:
                raise BadMessage("source", f"{topic} carries source {msg.source!r}, expected {source!r}")
        except BadMessage as exc:
            self._drop(topic, exc)
            return None
        self.counters.add(f"received.{topic}")
        if isinstance(msg, CmdVel):
            if received_wall is not None and self.transit[msg.source].late(msg.stamp, received_wall):
                self.counters.add(f"late.{topic}")  # queued behind a stall: not an operator's intent now
                return None
            self.arbiter.offer(msg, received)
        elif isinstance(msg, EStop):
            if self.latches.apply(self.robot_id, msg):  # latched until an explicit release
                self.counters.add("estop.engaged" if msg.engaged else "estop.released")
                (log.warning if msg.engaged else log.info)("e-stop %s: %s", "ENGAGED" if msg.engaged else "released",
                                                          msg.reason)
        elif isinstance(msg, Control):
            if msg.mode != self.arbiter.control:
                log.info("control: %s -> %s", self.arbiter.control, msg.mode)
            self.arbiter.set_control(msg.mode)
        else:
            self._wheel_state = (msg, received)
        return msg

    def _drop(self, topic: str, exc: BadMessage) -> None:
        first = self.drops.get(exc.reason) == 0
        self.drops.drop(exc)
        (log.warning if first else log.debug)("dropped a %s message: %s", topic, exc)

    @property
    def estopped(self) -> bool:
        return self.latches.engaged(self.robot_id)

    def robot_ids(self) -> list[str]:
        return [self.robot_id]

    # ---- control step ------------------------------------------------------------
    def tick(self, now: float, stamp: float) -> TickOutput:
        """One control step at monotonic time ``now`` [s]; ``stamp`` [s] goes on the outputs."""
        cap = 5 * self.period  # [s] the longest step a late tick or command may take
        dt = self.period if self._last_tick is None else min(max(now - self._last_tick, 0.0), cap)
        self._last_tick = now
        cmd = None if self.estopped else self.arbiter.select(now)
        if cmd is None:
            if not self.stopped and not self.estopped:
                self.counters.add("watchdog_stops")
                log.warning("watchdog: no fresh %s command for %.0f ms, protective stop",
                            self.arbiter.control, self.deadline * 1e3)
            self.stopped, self.active_source = True, "none"
            self.counters.add("ticks")
            return self.stop_output(stamp)
        measured = None
        if self._wheel_state is not None and now - self._wheel_state[1] <= self.deadline:
            measured = list(self._wheel_state[0].steer)
        # The acceleration limit advances once per new command, by the time since the last
        # one (at most 5 periods): as in training and evaluation, where it steps at the
        # policy's 10 Hz. Advanced per 50 Hz tick, a command that woke the service 2 ms after
        # a tick was clipped to (2 mm/s, 0, 2 mrad/s) from rest, a 1 m turning radius the
        # selector reads as RM: the demo robot locked in RM at its start (2 of 6 live runs).
        if cmd is not self._last_cmd:
            accel_dt = cap if self._last_advance is None else min(max(now - self._last_advance, 0.0), cap)
            self._last_cmd, self._last_advance = cmd, now
        else:
            accel_dt = 0.0  # the same command: hold its limited twist
        switches = self.controller.switches
        out = self.controller.step(cmd.vx, cmd.vy, cmd.wz, dt * self.time_scale, measured,
                                   accel_dt * self.time_scale)
        self.counters.add("mode_switches", self.controller.switches - switches)
        self.counters.add("ticks")
        self.stopped, self.active_source = False, cmd.source
        return TickOutput(WheelCmd(stamp, out.steer, out.speed, out.mode.name, cmd.source, cmd.origin),
                          self.mode_msg(stamp, out), False)

    def stop_output(self, stamp: float) -> TickOutput:
        """Protective stop: every wheel speed 0, the wheel angles kept (no state change)."""
        out = self.controller.stop()
        return TickOutput(WheelCmd(stamp, out.steer, out.speed, out.mode.name, "watchdog"),
                          self.mode_msg(stamp, out), True)

    def mode_msg(self, stamp: float, out: WheelCommand) -> ModeMsg:
        """The mode and memberships of ``out``, and what the controller carries to the next
        command: the dwell left [s] of its min_dwell and its rate-limited twist."""
        c = self.controller
        return ModeMsg(stamp, out.mode.name, out.memberships, c.dwell_left, c.settings.min_dwell, c.twist)

    # ---- health ------------------------------------------------------------------
    @property
    def state(self) -> ServiceState:
        return "protective_stop" if self.stopped else "running"

    def status(self, stamp: float, state: ServiceState | None = None,
               params: dict[str, bool | int | float | str] | None = None) -> Status:
        """The service's :class:`Status`: counters (received.*, dropped.*, published.*, ...)."""
        counters = self.counters.snapshot()
        drops = self.drops.snapshot()
        counters.update({f"dropped.{k}": v for k, v in drops.items()})
        counters["dropped"] = sum(drops.values())
        detail = (f"control={self.arbiter.control} driving={self.active_source} estop={self.estopped} "
                  f"mode={self.controller.mode.name}")
        return Status(stamp, "fuzzy", state or self.state, counters, detail, dict(params or {}))
