"""The dashboard's one Zenoh participant: bus -> :class:`FleetState`, commands -> bus.

:class:`Bridge` owns the subscriptions and publishers of one session, shared by the
viser dashboard and the REST API of the same process:

==============  ========================================  ================================
subscribes      swervenav/*/<topic>                       every robot topic in ``SUBSCRIBED``
                swervenav/world/obstacles, reset          Obstacles, Reset
liveliness      swervenav/alive/*/*                       (with history: tokens already up)
queries         swervenav/*/status/*, swervenav/*/latch/* every ``status_period`` seconds (and
                                                          the latches once at the start)
queryable       swervenav/<robot>/latch/dashboard         EStop: this dashboard's latch
publishes       swervenav/<robot>/goal, teleop, control,  what :class:`FleetControl`
                estop, cancel; swervenav/world/reset      returns, and its ``tick``
==============  ========================================  ================================

Zenoh callbacks only copy the sample into a bounded inbox (full: counted as a
``queue_full`` drop); one loop thread drains it into the state, ticks the control
(teleop streams, e-stop repeats) at ``rate_hz`` and polls the status queryables. The
command methods are thread-safe: they validate, publish at once, and return what they
sent.

The e-stop latch is read, not guessed: at the start the bridge asks the other holders
(sim, fuzzy, policy, other dashboards) and adopts every engaged latch before it
answers its own latch queryable; later, an ``EStop`` read on the bus (engaged or
released) and an engaged latch in the periodic replies are adopted too. A latch reply
never releases a robot here: only an ``EStop(engaged=False)`` does.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

import zenoh

from services.common import msgs
from services.common.msgs import EStop, Message, encode
from services.common.process import read_latches

from dashboard.control import CommandError, FleetControl, Out
from dashboard.state import SUBSCRIBED, FleetState

log = logging.getLogger(__name__)

INBOX_SIZE = 4096  # samples queued between two loop iterations


class Bridge:
    """Subscriptions, publishers and the loop of the dashboard's session (see the module docstring)."""

    def __init__(self, session: zenoh.Session, fleet: FleetState, control: FleetControl,
                 rate_hz: float = 50.0, status_period: float = 2.0):
        self.session = session
        self.fleet = fleet
        self.control = control
        self.period = 1.0 / rate_hz  # [s]
        self.status_period = status_period  # [s]
        self.inbox: queue.Queue[tuple[str, str, bytes | None, float, float]] = queue.Queue(INBOX_SIZE)
        self.lock = threading.RLock()  # serialises commands and ticks (control is not thread-safe)
        self.published = msgs.Counters()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[object] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._status_thread: threading.Thread | None = None
        self.listeners: list[Callable[[str, Message], None]] = []  # called after each publish
        self._latch_changed: dict[str, float] = {}  # robot -> monotonic time its latch last changed here

    # ---- Zenoh callbacks (Zenoh's threads: copy and return) -----------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._put(("sample", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "dead"
        self._put((kind, str(sample.key_expr), None))

    def _put(self, item: tuple[str, str, bytes | None]) -> None:
        try:
            self.inbox.put_nowait((*item, time.monotonic(), time.time()))
        except queue.Full:
            self.fleet.drops.drop("queue_full")

    # ---- lifecycle -----------------------------------------------------------------
    def start(self) -> "Bridge":
        world = {"reset": msgs.WORLD_RESET}
        self._handles.append(self.session.declare_queryable(msgs.latch_key("*", "dashboard"), self._on_latch_query))
        for topic in SUBSCRIBED:
            key_expr = world[topic] if topic in world else msgs.any_robot_key(topic)
            self._handles.append(self.session.declare_subscriber(key_expr, self._on_sample))
        self._handles.append(self.session.declare_subscriber(msgs.WORLD_OBSTACLES, self._on_sample))
        self._handles.append(self.session.liveliness().declare_subscriber(
            msgs.alive_key("*"), self._on_alive, history=True))
        self.adopt_latches(read_latches(self.session, "dashboard"))
        self._adopted = True
        self._thread = threading.Thread(target=self._loop, name="dashboard-bridge", daemon=True)
        self._thread.start()
        self._status_thread = threading.Thread(target=self._status_loop, name="dashboard-status", daemon=True)
        self._status_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in (self._thread, self._status_thread):
            if t is not None:
                t.join(timeout=3.0)
        for h in self._handles:
            undeclare = getattr(h, "undeclare", None)
            if undeclare is not None:
                try:
                    undeclare()
                except zenoh.ZError:
                    pass
        self._handles.clear()
        for p in self._publishers.values():
            try:
                p.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()

    # ---- the e-stop latch -------------------------------------------------------------
    _adopted = False  # True once the start-up latch query was answered and adopted

    def _on_latch_query(self, query) -> None:
        if not self._adopted:
            return  # see services/common/latch.py: a holder that has not read the latch is silent
        stamp = time.time()
        with self.lock:
            ops = list(self.control.operators.items())
        for rid, op in ops:
            k = msgs.latch_key(rid, "dashboard")
            if zenoh.KeyExpr(k).intersects(query.key_expr):
                query.reply(k, encode(EStop(stamp, op.estop, op.estop_reason)))

    def adopt_latches(self, replies: list[tuple[str, EStop]], asked: float = -float("inf")) -> list[str]:
        """Hold every engaged latch of ``replies`` (to a query sent at monotonic ``asked``);
        the robots that changed. A robot whose latch changed here since ``asked`` keeps
        it: a reply that crossed a release on the way must not re-engage the robot."""
        changed = []
        with self.lock:
            for rid, latch in replies:
                if self._latch_changed.get(rid, -float("inf")) > asked:
                    continue
                if latch.engaged and self.control.adopt_estop(rid, True, latch.reason):
                    changed.append(rid)
        if changed:
            log.warning("adopted the e-stop latch of robot(s) %s from the bus", ", ".join(changed))
        return changed

    # ---- the loop ------------------------------------------------------------------
    def drain(self, budget: int = INBOX_SIZE) -> int:
        n = 0
        for n in range(1, budget + 1):
            try:
                kind, key_expr, payload, mono, wall = self.inbox.get_nowait()
            except queue.Empty:
                return n - 1
            if kind == "sample":
                msg = self.fleet.ingest(key_expr, payload, mono, wall)
                if isinstance(msg, EStop):  # another dashboard's e-stop or release: follow it
                    with self.lock:
                        self._latch_changed[key_expr.split("/")[1]] = time.monotonic()
                        self.control.adopt_estop(key_expr.split("/")[1], msg.engaged, msg.reason)
            else:
                self.fleet.liveliness(key_expr, kind == "alive")
        return n

    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self.drain()
            with self.lock:
                self.control.adopt_reset()
                due = self.control.tick(time.monotonic(), time.time())
            self.publish(due)
            next_tick += self.period
            now = time.monotonic()
            if next_tick < now:
                next_tick = now
            self._stop.wait(next_tick - now)

    def _status_loop(self) -> None:
        while not self._stop.wait(self.status_period):
            try:
                replies = self.session.get(msgs.any_status_key(), timeout=1.0)
                for reply in replies:
                    if self._stop.is_set():
                        break
                    ok = getattr(reply, "ok", None)
                    if ok is not None:
                        self.fleet.ingest_status(str(ok.key_expr), ok.payload.to_bytes(), time.monotonic())
                latches, asked = [], time.monotonic()
                for reply in self.session.get(msgs.latch_key("*", "*"), timeout=1.0):
                    ok = getattr(reply, "ok", None)
                    if ok is not None:
                        latch = self.fleet.ingest_latch(str(ok.key_expr), ok.payload.to_bytes(), time.monotonic())
                        if latch is not None:
                            latches.append((str(ok.key_expr).split("/")[1], latch))
                self.adopt_latches(latches, asked)
            except zenoh.ZError as exc:  # the session closed under us
                log.debug("status query failed: %s", exc)

    # ---- publishing ----------------------------------------------------------------
    def publish(self, outs: list[Out]) -> list[Out]:
        for key_expr, msg in outs:
            pub = self._publishers.get(key_expr)
            if pub is None:
                pub = self._publishers[key_expr] = self.session.declare_publisher(key_expr)
            pub.put(encode(msg))
            self.published.add(msg.TYPE)
            for listener in self.listeners:
                listener(key_expr, msg)
        return outs

    def command(self, name: str, *args, **kwargs) -> list[Out]:
        """Run ``FleetControl.<name>(*args, now, wall, **kwargs)`` and publish what it returns.

        Raises :class:`CommandError` (nothing published) when the command is refused.
        """
        method = getattr(self.control, name)
        with self.lock:
            outs = method(*args, time.monotonic(), time.time(), **kwargs)
            if name in ("estop", "release"):
                self._latch_changed[args[0]] = time.monotonic()
            return self.publish(outs)

    def estop_all(self, reason: str = "operator") -> list[Out]:
        out: list[Out] = []
        with self.lock:
            for rid in self.control.robot_ids():
                out += self.command("estop", rid, reason=reason)
        return out


__all__ = ["Bridge", "CommandError"]
