"""The e-stop latch of every robot, as each service that enforces it holds it.

An emergency stop is *latched* (ISO 13850, ISO 3691-4): once engaged it holds until an
explicit release, whatever else happens. Here it is held in every place that can move
a robot, not only in the one that was told:

- the sim, standing in for the drive controller: it refuses every wheel command of a
  stopped robot (wheel speeds 0, steering kept);
- the fuzzy service: it publishes only protective stops while stopped;
- the policy: it publishes no ``cmd_vel`` while stopped;
- the dashboard: it refuses goals, teleop and ``auto`` while stopped.

Each answers the queryable ``swervenav/<robot>/latch/<service>`` with an
:class:`~services.common.msgs.EStop` of its latch. A service that (re)starts comes up
*stopped* (:attr:`LatchTable.adopted` False: every robot reads as engaged), asks the
other holders, and adopts what they say: a robot is engaged if any holder says so.
A holder answers only once it has adopted (so two services starting together do not
each adopt the other's start-up stop).
With no other holder on the bus (a fresh stack) every robot starts released. So a
restarted fuzzy service, or a restarted dashboard, keeps the stop an operator set
before, as long as one holder lived through the restart.

Only a decoded ``EStop(engaged=False)`` releases a robot; the bus's ACL (the secure
profile, configs/) lets only the operator's dashboard publish one.
"""

from __future__ import annotations

from collections.abc import Iterable

from services.common.msgs import EStop

STARTING = "starting: the latch is not read from the bus yet"
MAX_REASON = 200  # [chars] a reason is cut to this, never refused for its length


class LatchTable:
    """The e-stop latch of every robot one service serves (pure: no bus here)."""

    def __init__(self) -> None:
        self.adopted = False  # False until the latch was read from the other holders
        self._reasons: dict[str, str] = {}  # robot id -> reason, for the engaged robots

    @classmethod
    def released(cls) -> "LatchTable":
        """A table already adopted with nothing engaged: a bare node in a test or a tool.

        The services start with ``LatchTable()`` (stopped) and adopt from the bus.
        """
        table = cls()
        table.adopt(())
        return table

    def engaged(self, robot_id: str) -> bool:
        """True while robot ``robot_id`` must not move (always, before adoption)."""
        return not self.adopted or robot_id in self._reasons

    def reason(self, robot_id: str) -> str:
        if not self.adopted:
            return STARTING
        return self._reasons.get(robot_id, "")

    def engaged_ids(self) -> list[str]:
        return sorted(self._reasons)

    def apply(self, robot_id: str, msg: EStop) -> bool:
        """Take one EStop for ``robot_id``; True if the robot's latch changed."""
        was = robot_id in self._reasons
        if msg.engaged:
            self._reasons[robot_id] = (msg.reason or "e-stop")[:MAX_REASON]
        else:
            self._reasons.pop(robot_id, None)
        return was != msg.engaged

    def engage(self, robot_id: str, reason: str = "e-stop") -> bool:
        return self.apply(robot_id, EStop(0.0, True, reason[:MAX_REASON]))

    def adopt(self, replies: Iterable[tuple[str, EStop]]) -> list[str]:
        """Adopt the other holders' latches (``(robot id, EStop)`` replies); the engaged ids.

        Any holder that says engaged wins: a stop is never lost to a holder that missed it.
        """
        for robot_id, msg in replies:
            if msg.engaged:
                self._reasons.setdefault(robot_id, (msg.reason or "e-stop")[:MAX_REASON])
        self.adopted = True
        return self.engaged_ids()

    def reply(self, robot_id: str, stamp: float) -> EStop | None:
        """This holder's latch of ``robot_id`` for a latch query; None before adoption.

        A holder that has not read the latch yet does not answer: two services starting
        together would otherwise each adopt the other's "starting" stop and never drive.
        """
        if not self.adopted:
            return None
        return EStop(stamp, robot_id in self._reasons, self._reasons.get(robot_id, ""))
