"""``swervenav foxglove``: the live bus in Foxglove, over the Foxglove SDK's WebSocket server.

    swervenav foxglove [--host 127.0.0.1] [--port 8765] [--keys swervenav/**]

prints ``ws://127.0.0.1:8765``: in Foxglove, *Open connection -> Foxglove WebSocket*
and that URL. The bridge subscribes to ``--keys``, validates every message like any
subscriber (a bad one is dropped and counted by reason, never shown) and logs each to
the channels below, ``log_time`` = the time the bridge received it [ns, wall clock].
Channels are created (advertised) when their first message arrives.

==========================  =====================================  ===================================
Foxglove topic              schema (message encoding)              from bus key
==========================  =====================================  ===================================
swervenav/<r>/<topic>, ...  swervenav.<Class> JSON Schema (json)   the key itself: every bus message,
                                                                   its wire map as JSON (plottable)
/tf                         foxglove.FrameTransform (protobuf)     swervenav/<r>/odom: world -> robot_<r>
/<r>/points                 foxglove.PointCloud (protobuf)         swervenav/<r>/points, in robot_<r>
/<r>/path                   foxglove.PosesInFrame (protobuf)       swervenav/<r>/path, in world
/<r>/goal                   foxglove.PoseInFrame (protobuf)        swervenav/<r>/goal, in world
/<r>/mode                   swervenav.ModeView JSON Schema (json)  swervenav/<r>/mode: mode, index
                                                                   (SM=0 .. RM=3), memberships
/world/obstacles            foxglove.SceneUpdate (protobuf)        swervenav/world/obstacles
==========================  =====================================  ===================================

The views are :func:`services.record.views.views_of`, the same the recorder writes
into an MCAP file beside the raw keys, so a live view and a recording show the same
topics (and one Foxglove layout serves both).

View only: the bridge never puts anything on the bus. It declares no publisher, no
queryable and no liveliness token, and its server advertises no capability (no
``clientPublish``, no services, no parameters): Foxglove can watch, never command.

Loopback by default. A non-loopback ``--host`` needs ``--allow-remote`` (the bus option
that lets the services reach other hosts) and ``--tls-cert FILE --tls-key FILE`` (the
server then serves ``wss://`` only): the bus is not shown in clear text beyond this
machine. The SDK's server speaks subprotocol ``foxglove.sdk.v1`` (the Foxglove WebSocket
protocol v1 under its current name; current Foxglove offers it).

Zenoh's callbacks only queue the sample (a bounded :class:`~services.common.inbox.Inbox`:
full, the busiest key's oldest sample goes, counted ``queue_full``); one loop validates
and logs. Stop with SIGINT / SIGTERM. Exit codes: 0 after a clean stop, 2 for a bad
option (or a refused bind), 1 when the port is taken or Zenoh fails.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING

from services.common import msgs
from services.common.args import integer
from services.common.bus import BusConfig, BusConfigError, add_bus_args, bus_from_args, is_loopback
from services.common.process import stop_on_signals

if TYPE_CHECKING:  # heavy: imported where used, so `swervenav --help` stays fast
    import foxglove
    import zenoh

    from services.record.views import ViewSchema

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_KEYS = f"{msgs.PREFIX}/**"
INBOX_SIZE = 4096  # samples queued between two loop passes (10 robots: ~2,500 messages/s)
REPORT_S = 10.0  # [s] at most this often a line about new drops


class FoxgloveBridge:
    """Bus messages -> Foxglove channels in a :class:`foxglove.Context` of its own.

    No bus, no server: :meth:`handle` takes what a subscriber received; whatever sinks
    the context has (a WebSocket server, an MCAP file) get the messages. Several bridges
    live in one process without sharing a channel. Called from one thread (the loop).
    """

    def __init__(self, context: foxglove.Context | None = None):
        import foxglove

        from services.record import log as record_log
        from services.record.views import views_of

        self._fg = foxglove
        self._views_of = views_of
        self._message_class = record_log.message_class
        self._json = record_log._json  # the JSON a recording stores: one form for both
        self.context = context if context is not None else foxglove.Context()
        self.drops = msgs.DropCounter()  # by BadMessage reason (and queue_full)
        self.view_drops = msgs.DropCounter()  # views not shown (the message's JSON still is)
        self.logged = msgs.Counters()  # messages logged, by Foxglove topic
        self._channels: dict[str, foxglove.Channel] = {}

    def handle(self, key_expr: str, payload: bytes, recv_ns: int | None = None) -> bool:
        """Validate and log one bus sample; False (dropped, counted) if it is not a valid
        message of its key. Never raises for bad input."""
        recv_ns = time.time_ns() if recv_ns is None else int(recv_ns)
        try:
            msg = msgs.decode(self._message_class(key_expr), payload)
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return False
        self.log_message(key_expr, msg, recv_ns)
        return True

    def log_message(self, key_expr: str, msg: msgs.Message, recv_ns: int) -> None:
        """Log a valid message ``msg`` of ``key_expr``: its raw JSON channel and its views."""
        self._log(key_expr, bus_schema(type(msg)), self._json(msg), recv_ns)
        try:
            views = self._views_of(key_expr, msg)
        except (OverflowError, ValueError) as exc:  # valid on the bus, beyond a Foxglove field (uint32 seconds)
            self.view_drops.drop("view_range")
            log.debug("no view of %s: %s", key_expr, exc)
            return
        for view in views:
            self._log(view.topic, view.schema, view.data, recv_ns)

    @property
    def topics(self) -> list[str]:
        """The topics advertised so far."""
        return sorted(self._channels)

    def _log(self, topic: str, schema: ViewSchema, data: bytes, recv_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:  # the topic's first message: advertise it
            fg_schema = self._fg.Schema(name=schema.name, encoding=schema.encoding_name, data=schema.data)
            ch = self._channels[topic] = self._fg.Channel(topic, schema=fg_schema, message_encoding=schema.encoding,
                                                          context=self.context)
        ch.log(data, log_time=recv_ns)
        self.logged.add(topic)


@lru_cache(maxsize=None)
def bus_schema(cls: type[msgs.Message]) -> ViewSchema:
    """The channel schema of a bus key carrying ``cls``: its JSON Schema, messages as JSON."""
    from services.common.msgs.jsonschema import json_schema, schema_name
    from services.record.views import ViewSchema

    return ViewSchema(schema_name(cls), "json", "jsonschema", json.dumps(json_schema(cls)).encode())


# ---- the process ---------------------------------------------------------------------------
class BridgeError(RuntimeError):
    """The server could not start (a port in use, a certificate it refuses): exit 1."""


@dataclass(frozen=True)
class BridgeConfig:
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    keys: str = DEFAULT_KEYS
    tls_cert: str | None = None  # PEM certificate (chain): serve wss://
    tls_key: str | None = None  # its PKCS#8 private key
    bus: BusConfig = field(default_factory=BusConfig)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'wss' if self.tls_cert else 'ws'}://{host}:{self.port}"


def bind_error(host: str, allow_remote: bool, tls_cert: str | None, tls_key: str | None) -> str | None:
    """Why the server must not bind ``host`` (beyond loopback without the opt-in and TLS), or None."""
    if (tls_cert is None) != (tls_key is None):
        return "--tls-cert and --tls-key go together"
    # an endpoint of the bus's own check: 127.0.0.0/8, [::1], localhost; a name may resolve anywhere
    if is_loopback(f"tcp/{'[' + host + ']' if ':' in host else host}:{DEFAULT_PORT}"):
        return None
    if not allow_remote:
        return (f"--host {host} is not a loopback address: other hosts could watch the bus; "
                "add --allow-remote with --tls-cert FILE --tls-key FILE if that is meant")
    if tls_cert is None:
        return (f"--host {host} needs --tls-cert FILE and --tls-key FILE (with --allow-remote): "
                "the bus must not cross the network in clear text")
    return None


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    """The :class:`BridgeConfig` of parsed options; raise ValueError with the option's message."""
    import zenoh

    if args.keys.split("/")[0] != msgs.PREFIX:
        raise ValueError(f"--keys must be under {msgs.PREFIX}/, got {args.keys!r}")
    try:
        zenoh.KeyExpr(args.keys)
    except zenoh.ZError:
        raise ValueError(f"--keys {args.keys!r} is not a Zenoh key expression") from None
    try:
        bus = bus_from_args(args)
    except BusConfigError as exc:
        raise ValueError(str(exc)) from None
    problem = bind_error(args.host, bus.allow_remote, args.tls_cert, args.tls_key)
    if problem:
        raise ValueError(problem)
    return BridgeConfig(args.host, args.port, args.keys, args.tls_cert, args.tls_key, bus)


def _read(path: str, option: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as exc:
        raise ValueError(f"{option} {path}: {exc.strerror}") from None


def start_server(cfg: BridgeConfig, context: foxglove.Context) -> foxglove.WebSocketServer:
    """The SDK's WebSocket server on ``cfg.host:cfg.port`` for ``context``: no capability
    (no client publishing, services or parameters). Raise :class:`BridgeError`, ValueError."""
    import foxglove

    tls = (_read(cfg.tls_cert, "--tls-cert"), _read(cfg.tls_key, "--tls-key")) if cfg.tls_cert else (None, None)
    try:
        return foxglove.start_server(name="swervenav", host=cfg.host, port=cfg.port, capabilities=[],
                                     context=context, tls_cert=tls[0], tls_key=tls[1])
    except (RuntimeError, ValueError) as exc:
        why = str(exc).removeprefix("FoxgloveError: ")
        hint = ": is another bridge running? choose another --port" if "in use" in why else ""
        raise BridgeError(f"cannot serve on {cfg.url}: {why}{hint}") from None


def serve(cfg: BridgeConfig, stop_event: threading.Event, on_ready: Callable[[str], None] = print) -> FoxgloveBridge:
    """Bridge the bus to Foxglove until ``stop_event`` is set; the bridge (its counters) after."""
    from services.common.bus import open_session
    from services.common.inbox import Inbox

    bridge = FoxgloveBridge()
    inbox: Inbox[tuple[str, bytes, int]] = Inbox(INBOX_SIZE)
    wake = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread: queue only
        k = str(sample.key_expr)
        if inbox.put(k, (k, sample.payload.to_bytes(), time.time_ns())):
            bridge.drops.drop("queue_full")
        wake.set()

    server = start_server(cfg, bridge.context)  # first: a taken port fails before the bus is touched
    try:
        with open_session(cfg.bus) as session:
            sub = session.declare_subscriber(cfg.keys, on_sample)  # the only thing declared on the bus
            url = replace(cfg, port=server.port).url  # --port 0: the port it got
            on_ready(f"foxglove bridge: {cfg.keys} on {url}\n"
                     f"  open it in Foxglove: Open connection -> Foxglove WebSocket -> {url}")
            reported: dict[str, int] = {}
            last_report = time.monotonic()
            while not stop_event.is_set():
                wake.wait(0.2)
                wake.clear()  # before the drain: a sample queued after it wakes the next pass
                for item in inbox.drain():
                    bridge.handle(*item)
                if time.monotonic() - last_report >= REPORT_S and bridge.drops.snapshot() != reported:
                    reported, last_report = bridge.drops.snapshot(), time.monotonic()
                    log.warning("dropped so far, by reason: %s", reported)
            sub.undeclare()
    finally:
        server.stop()
    return bridge


# ---- the command line ----------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to serve on (default: {DEFAULT_HOST}); a non-loopback one needs "
                        "--allow-remote, --tls-cert and --tls-key")
    p.add_argument("--port", type=integer(0, 65535), default=DEFAULT_PORT,
                   help=f"WebSocket port, 0 for a free one (default: {DEFAULT_PORT})")
    p.add_argument("--keys", default=DEFAULT_KEYS, metavar="EXPR",
                   help=f"a Zenoh key expression to show (default: {DEFAULT_KEYS})")
    p.add_argument("--tls-cert", default=None, metavar="FILE", help="PEM certificate (chain): serve wss://")
    p.add_argument("--tls-key", default=None, metavar="FILE", help="the PKCS#8 PEM private key of --tls-cert")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)  # its --allow-remote also permits a non-loopback --host


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("foxglove", help="serve the live bus to Foxglove (WebSocket, view only)",
                       description="Serve the bus live to Foxglove over a WebSocket (Open connection -> "
                                   "Foxglove WebSocket): the robot poses as /tf, the LiDAR points, paths, goals, "
                                   "modes, obstacles, and every key as JSON. View only: nothing is published.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    """``swervenav foxglove``: serve until SIGINT / SIGTERM (or ``stop_event``); the exit code."""
    import zenoh

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
        stop = stop_on_signals(stop_event)
        bridge = serve(cfg, stop, on_ready=lambda text: print(text, flush=True))
    except ValueError as exc:  # a bad option, a refused bind, an unreadable certificate
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (BridgeError, zenoh.ZError) as exc:  # a taken port; the bus
        print(f"error: {'zenoh: ' if isinstance(exc, zenoh.ZError) else ''}{exc}", file=sys.stderr)
        return 1
    logged = bridge.logged.snapshot()
    print(f"foxglove bridge stopped: {sum(logged.values())} messages on {len(logged)} topics, "
          f"dropped {bridge.drops.snapshot() or 0}, views not shown {bridge.view_drops.snapshot() or 0}", flush=True)
    return 0


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.record.bridge",
                                description="Serve the bus live to Foxglove (see `swervenav foxglove --help`).")
    add_arguments(p)
    return run(p.parse_args(argv), stop_event)


if __name__ == "__main__":
    sys.exit(main())
