"""The service processes: each in its own process group with its output prefixed and
coloured (``sim      | ...``), restarted - that one only - after a back-off that doubles
from ``BACKOFF_MIN`` to ``BACKOFF_MAX`` (reset once it stayed up for ``BACKOFF_RESET``);
exit status 2 (a configuration error) is not retried. Stopping is SIGTERM to each process
group, SIGKILL after ``STOP_GRACE``; children also get SIGTERM if the launcher dies
(Linux ``PR_SET_PDEATHSIG``)."""

from __future__ import annotations

import ctypes
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, TextIO

from services.common.stack import Instance

BACKOFF_MIN = 0.5  # [s] first restart delay
BACKOFF_MAX = 10.0  # [s]
BACKOFF_RESET = 30.0  # [s] up this long: the next failure starts from BACKOFF_MIN again
STOP_GRACE = 5.0  # [s] SIGTERM -> SIGKILL
EXIT_CONFIG = 2  # a service's exit status for a configuration error (not retried)
COLOURS = ("36", "33", "35", "32", "34", "31", "96", "93", "95", "92")

try:
    _LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
except OSError:  # pragma: no cover
    _LIBC = None
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class Output:
    """Prefixed, coloured, line-atomic output of every process and of the launcher."""

    def __init__(self, stream: TextIO, colour: bool, width: int = 10):
        self.stream = stream
        self.colour = colour
        self.width = width
        self._lock = threading.Lock()
        self._colours: dict[str, str] = {}

    def line(self, name: str, text: str) -> None:
        code = self._colours.setdefault(name.split(".")[0], COLOURS[len(self._colours) % len(COLOURS)])
        prefix = f"{name:<{self.width}}|"
        if self.colour:
            prefix = f"\x1b[{code}m{prefix}\x1b[0m"
        with self._lock:
            try:
                self.stream.write(f"{prefix} {text.rstrip()}\n")
                self.stream.flush()
            except (BrokenPipeError, ValueError):
                pass

    def say(self, text: str) -> None:
        self.line("up", text)


class Child:
    """One supervised service process and its restart state."""

    def __init__(self, inst: Instance, output: Output, env: dict[str, str], cwd: Path):
        self.inst = inst
        self.output = output
        self.env = env
        self.cwd = cwd
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.backoff = BACKOFF_MIN
        self.started = -math.inf  # [s] monotonic
        self.next_start: float | None = 0.0  # [s] monotonic time of the next (re)start; None: not again
        self.last_rc: int | None = None
        self._reader: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self.inst.name

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    def start(self) -> None:
        """Start the process (main thread only: PR_SET_PDEATHSIG is tied to the forking thread)."""
        argv = [sys.executable, "-m", *self.inst.argv]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     cwd=self.cwd, env=self.env, start_new_session=True,
                                     preexec_fn=_die_with_parent, text=True, bufsize=1, errors="replace")
        self.started = time.monotonic()
        self.next_start = None
        proc = self.proc
        self._reader = threading.Thread(target=self._read, args=(proc,), name=f"log-{self.name}", daemon=True)
        self._reader.start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.line(self.name, line)

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal_group(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def wait(self, timeout: float) -> bool:
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    def join_reader(self) -> None:
        if self._reader is not None:
            self._reader.join(1.0)


def stop_all(children: list[Child], grace: float = STOP_GRACE) -> None:
    """SIGTERM every process group (last started first), SIGKILL what is left after ``grace``."""
    for c in reversed(children):
        c.signal_group(signal.SIGTERM)
    end = time.monotonic() + grace
    for c in reversed(children):
        if not c.wait(max(end - time.monotonic(), 0.0)):
            c.signal_group(signal.SIGKILL)
            c.wait(2.0)
        if c.proc is not None:  # its group may hold grandchildren: make sure they are gone too
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        c.join_reader()


def restart_exited(children: list[Child], now: float, say: Callable[[str], None]) -> tuple[int | None, bool]:
    """Restart what died (with back-off): an exit status to stop the stack with (or None),
    and whether any child changed (started, exited)."""
    changed = False
    for c in children:
        rc = c.poll()
        if c.proc is not None and rc is not None and c.next_start is None:
            c.last_rc = rc
            changed = True
            up_for = now - c.started
            if rc == EXIT_CONFIG:
                if c.inst.service.optional:
                    say(f"{c.name} exited with a configuration error (2): left down")
                    c.next_start = None
                    c.proc = None
                    continue
                say(f"{c.name} exited with a configuration error (2): stopping the stack")
                return EXIT_CONFIG, changed
            if up_for >= BACKOFF_RESET:
                c.backoff = BACKOFF_MIN
            c.next_start = now + c.backoff
            say(f"{c.name} exited ({_rc_text(rc)}) after {up_for:.1f} s; restarting in {c.backoff:g} s")
            c.backoff = min(c.backoff * 2, BACKOFF_MAX)
        if c.next_start is not None and now >= c.next_start:
            if c.proc is not None:
                c.restarts += 1
                c.join_reader()
            c.start()
            changed = True
    return None, changed


def _rc_text(rc: int) -> str:
    return f"signal {signal.Signals(-rc).name}" if rc < 0 else f"status {rc}"


def use_colour(mode: str) -> bool:
    if mode == "always":
        return True
    if mode == "never":
        return False
    return sys.stdout.isatty() and not os.environ.get("NO_COLOR")
