"""Which process a recorded pid names now: pids are reused, so a pid file alone is not enough.

A process is identified by its pid, its start time (``/proc/<pid>/stat`` field 22, clock
ticks after boot; pid and start time together are unique until the next boot) and its
command line (``/proc/<pid>/cmdline``). A stale pid file whose pid now belongs to another
process fails :func:`mismatch`, so nobody signals that other process.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from typing import Any

_STARTTIME_FIELD = 22  # man 5 proc: (22) starttime, 1-based


@dataclass(frozen=True)
class ProcessIdentity:
    """A process as ``/proc`` shows it: pid, start time [clock ticks after boot], command line."""

    pid: int
    start_ticks: int
    cmdline: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """The fields a state file records (``pid`` included)."""
        return {"pid": self.pid, "start_ticks": self.start_ticks, "cmdline": list(self.cmdline)}

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> "ProcessIdentity | None":
        """The identity a state file recorded, or None where it lacks one (an older or foreign file)."""
        try:
            pid, ticks, cmd = raw["pid"], raw["start_ticks"], raw["cmdline"]
        except (KeyError, TypeError):
            return None
        if (isinstance(pid, bool) or not isinstance(pid, int) or isinstance(ticks, bool) or not isinstance(ticks, int)
                or not isinstance(cmd, list) or not cmd or not all(isinstance(a, str) for a in cmd)):
            return None
        return cls(pid, ticks, tuple(cmd))


def parse_start_ticks(stat: str) -> int:
    """Field 22 of a ``/proc/<pid>/stat`` line; the command name (field 2) may hold spaces and ')'."""
    rest = stat.rsplit(")", 1)[1].split()  # rest[0] is field 3
    return int(rest[_STARTTIME_FIELD - 3])


def start_ticks(pid: int) -> int | None:
    """When ``pid`` started [clock ticks after boot], or None if there is no such process."""
    try:
        with open(f"/proc/{int(pid)}/stat") as f:
            return parse_start_ticks(f.read())
    except (OSError, ValueError, IndexError):
        return None


def cmdline(pid: int) -> tuple[str, ...] | None:
    """The command line of ``pid``, or None if there is no such process (or it is a zombie)."""
    try:
        with open(f"/proc/{int(pid)}/cmdline", "rb") as f:
            raw = f.read()
    except (OSError, ValueError):
        return None
    if not raw:  # a zombie or a kernel thread
        return None
    return tuple(a.decode("utf-8", "surrogateescape") for a in raw.rstrip(b"\0").split(b"\0"))


def identify(pid: int) -> ProcessIdentity | None:
    """The identity of the running process ``pid``, or None."""
    ticks, cmd = start_ticks(pid), cmdline(pid)
    if ticks is None or cmd is None:
        return None
    return ProcessIdentity(int(pid), ticks, cmd)


def record(pid: int) -> dict[str, Any]:
    """What a state file records of ``pid``: its identity, or just the pid where /proc cannot tell."""
    found = identify(pid)
    return found.to_dict() if found is not None else {"pid": int(pid)}


def mismatch(recorded: ProcessIdentity) -> str | None:
    """Why ``recorded.pid`` is no longer the recorded process, or None while it still is."""
    now = identify(recorded.pid)
    if now is None:
        return f"no process {recorded.pid} is running"
    if now.start_ticks != recorded.start_ticks:
        return (f"pid {recorded.pid} started at tick {now.start_ticks}, the recorded process at "
                f"{recorded.start_ticks}: the pid was reused")
    if now.cmdline != recorded.cmdline:
        return f"pid {recorded.pid} runs {' '.join(now.cmdline)!r}, not {' '.join(recorded.cmdline)!r}"
    return None


def send_signal(recorded: ProcessIdentity, sig: int) -> str | None:
    """Signal the recorded process; None if sent, else why not (it is gone, or the pid names another one).

    A pidfd opened before the check pins the process: should the pid be reused between the
    check and the signal, the signal goes nowhere instead of to the newcomer.
    """
    try:
        fd: int | None = os.pidfd_open(recorded.pid)
    except ProcessLookupError:
        return f"no process {recorded.pid} is running"
    except OSError:  # no pidfd here (an old kernel, a sandbox): check, then kill
        fd = None
    try:
        why = mismatch(recorded)
        if why is None:
            if fd is not None:
                signal.pidfd_send_signal(fd, sig)
            else:
                os.kill(recorded.pid, sig)
        return why
    except ProcessLookupError:
        return f"process {recorded.pid} exited"
    finally:
        if fd is not None:
            os.close(fd)
