"""The one ``main()`` every service process shares: parse, configure, serve, exit code.

Exit codes: 0 after a clean stop, 2 for a bad option or configuration (argparse's own
code; the launcher treats it as fatal and does not restart), 1 when Zenoh fails.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import zenoh

from services.common.bus import BusConfigError
from services.common.inbox import Inbox
from services.common.latch import LatchTable
from services.common.msgs import BadMessage, EStop, ServiceState, alive_key, decode, encode, latch_key, \
    parse_latch_key, status_key
from services.common.robot import ConfigError

log = logging.getLogger(__name__)


def stop_on_signals(stop_event: threading.Event | None = None) -> threading.Event:
    """``stop_event`` (or a new one), set by SIGINT / SIGTERM when called from the main thread."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop_event.set())
    return stop_event


def service_main(argv: list[str] | None, stop_event: threading.Event | None,
                 build_parser: Callable[[], argparse.ArgumentParser],
                 config_from_args: Callable[[argparse.Namespace], Any],
                 run: Callable[[Any, threading.Event], None],
                 validate: Callable[[Any], str | None] | None = None) -> int:
    """Run one service until ``stop_event`` (or SIGINT/SIGTERM in the main thread) is set.

    ``validate(config)`` may return a message for an option combination argparse
    cannot check on its own; it is reported like any other bad option.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        config = config_from_args(args)
    except BusConfigError as exc:
        parser.error(str(exc))
    problem = validate(config) if validate is not None else None
    if problem:
        parser.error(problem)
    stop_event = stop_on_signals(stop_event)
    log.debug("config: %s", asdict(config))
    try:
        run(config, stop_event)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1
    return 0


class FixedRate:
    """Paces a loop at a fixed period; an overrun skips the missed ticks, never bursts."""

    def __init__(self, period: float):
        self.period = period  # [s wall]
        self._next = time.monotonic()

    def sleep(self, stop_event: threading.Event) -> bool:
        """Wait for the next tick (or the stop); True if this tick ran more than a period late."""
        self._next += self.period
        now = time.monotonic()
        late = now - self._next > self.period
        if self._next < now:
            self._next = now
        stop_event.wait(self._next - now)
        return late

    def wait(self, wake: threading.Event) -> bool:
        """Wait for the next tick or for ``wake`` (cleared here), whichever comes first.

        True: the periodic tick is due (the schedule advances, skipping missed ticks);
        False: woken early by an event (the schedule stays), so event-driven work runs
        at once without shifting the fixed-rate ticks.
        """
        due = self._next + self.period
        now = time.monotonic()
        if due > now and wake.wait(due - now):
            wake.clear()
            return False
        now = time.monotonic()
        self._next = due if now - due <= self.period else now
        return True


def sync_tokens(session: zenoh.Session, tokens: dict[str, Any], service: str, robot_ids: list[str]) -> None:
    """Hold one liveliness token ``swervenav/alive/<service>/<robot>`` per robot served.

    Undeclares the tokens of robots no longer served (after a reset) and declares the
    new ones; ``tokens`` (robot id -> token) is updated in place.
    """
    ids = set(robot_ids)
    for rid in list(tokens):
        if rid not in ids:
            tokens.pop(rid).undeclare()
    for rid in sorted(ids - set(tokens)):
        tokens[rid] = session.liveliness().declare_token(alive_key(service, rid))


LATCH_QUERY_TIMEOUT = 1.0  # [s] how long a starting service waits for the other latch holders


def read_latches(session: zenoh.Session, service: str, robot: str = "*",
                 timeout: float = LATCH_QUERY_TIMEOUT) -> list[tuple[str, EStop]]:
    """The e-stop latches the *other* holders report for ``robot`` (``*``: every robot).

    A reply that is not a valid EStop on a latch key is skipped: only a holder's own
    word counts, and :meth:`LatchTable.adopt` lets any engaged reply win.
    """
    out: list[tuple[str, EStop]] = []
    for reply in session.get(latch_key(robot, "*"), timeout=timeout):
        ok = getattr(reply, "ok", None)
        if ok is None:
            continue
        try:
            rid, holder = parse_latch_key(str(ok.key_expr))
            msg = decode(EStop, ok.payload.to_bytes())
        except (ValueError, BadMessage) as exc:
            log.warning("ignored a latch reply on %s: %s", ok.key_expr, exc)
            continue
        if holder != service:
            out.append((rid, msg))
    return out


def adopt_latches(session: zenoh.Session, latches: LatchTable, service: str,
                  robot_ids: Callable[[], list[str]]) -> Any:
    """Answer ``swervenav/<robot>/latch/<service>`` and adopt the others' latches.

    Declared first, then the query: a holder answers only once adopted, so two services
    starting together each find the other silent and start released. Returns the
    queryable (hold it while serving).
    """
    def on_query(query: zenoh.Query) -> None:
        stamp = time.time()
        for rid in robot_ids():
            k = latch_key(rid, service)
            msg = latches.reply(rid, stamp)
            if msg is not None and zenoh.KeyExpr(k).intersects(query.key_expr):
                query.reply(k, encode(msg))

    queryable = session.declare_queryable(latch_key("*", service), on_query)
    engaged = latches.adopt(read_latches(session, service))
    if engaged:
        log.warning("%s: adopted the e-stop latch of robot(s) %s from the bus", service, ", ".join(engaged))
    return queryable


class FleetService:
    """The bus shell around a node that serves every robot of a scenario (sim, planner, policy).

    The node is the pure core (``handle``, ``status``, ``robot_ids``, ``reset_id``,
    ``counters``); this holds its inbox, answers status queries with one reply per robot,
    and keeps one liveliness token per robot, re-synced when a reset changes the robots.
    A subclass declares its subscribers and runs its loop in ``serve``.
    """

    service: str  # the name in key expressions: sim, planner, policy

    def __init__(self, node: Any, inbox_size: int, params: dict[str, bool | int | float | str]):
        self.node = node
        self.inbox: Inbox[tuple] = Inbox(inbox_size)
        self.state: ServiceState = "starting"
        self.params = params
        self._tokens: dict[str, Any] = {}

    def live_params(self) -> dict[str, bool | int | float | str]:
        """The parameters a status reply reports now (the robots served can change on a reset)."""
        return {**self.params, "robots": len(self.node.robot_ids())}

    def on_query(self, query: zenoh.Query) -> None:
        stamp, params = time.time(), self.live_params()
        for rid in self.node.robot_ids():
            k = status_key(rid, self.service)
            if zenoh.KeyExpr(k).intersects(query.key_expr):
                query.reply(k, encode(self.node.status(rid, stamp, self.state, params)))

    def drain(self) -> None:
        for item in self.inbox.drain():
            self.node.handle(*item)

    def sync_tokens(self, session: zenoh.Session) -> None:
        """One liveliness token per robot served."""
        sync_tokens(session, self._tokens, self.service, self.node.robot_ids())

    def drain_and_sync(self, session: zenoh.Session) -> None:
        """Hand the inbox to the node; a reset among its messages re-syncs the tokens."""
        reset_before = self.node.reset_id
        self.drain()
        if self.node.reset_id != reset_before:
            self.sync_tokens(session)

    def start(self, session: zenoh.Session) -> None:
        """Adopt the e-stop latch (if the node holds one), then announce the robots."""
        latches = getattr(self.node, "latches", None)
        if latches is not None:
            self._latch_queryable = adopt_latches(session, latches, self.service, self.node.robot_ids)
        self.sync_tokens(session)
        self.state = "running"

    def stop(self) -> None:
        """Undeclare the tokens (the launcher sees the robots go) and log the counters."""
        self.state = "stopping"
        for token in self._tokens.values():
            token.undeclare()
        self._tokens.clear()
        log.info("%s stopped: %s", self.service, self.node.counters.snapshot())
