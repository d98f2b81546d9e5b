"""Zenoh sessions for every swervenav service: one config builder, one set of CLI options.

Every session this project opens goes through :func:`zenoh_config`, which

- turns multicast and gossip scouting off (Zenoh's defaults send discovery traffic
  off the machine: multicast hellos on 224.0.0.224:7446, gossip of peer locators),
- listens and connects only on the endpoints given (or loopback defaults), never on
  Zenoh's default ``tcp/[::]:7447`` of all interfaces, and
- rejects any endpoint that is not loopback (``tcp``/``udp``/``tls``/``quic``/``ws`` on
  127.0.0.0/8, ``localhost`` or ``[::1]``; ``unixsock-stream`` paths), and
- with ``allow_remote`` (other hosts), still rejects a non-loopback endpoint that is not
  ``tls/`` or ``quic/``, and a router or peer listening beyond loopback without an
  enabled, default-deny ``access_control`` and an authentication (mutual TLS or a
  user-password dictionary).

Authentication (the secure profile, :mod:`services.common.secure`): a session given
``credentials`` (``--zenoh-credentials FILE``: one ``user:password`` line, mode 0600)
authenticates to the router as that user; a router given ``secure`` (a credentials
directory) requires every session to authenticate and enforces the ACL derived from
stack.yaml.

Topology: one router (:func:`run_router`, ``python -m services.common.router``; there
is no ``zenohd`` on PyPI, a Python session in router mode does the same job) on
``tcp/127.0.0.1:7447``, every service a client connected to it. Precedence of the
settings: Zenoh defaults -> ``--zenoh-config`` file -> ``--mode/--connect/--listen``;
the scouting, loopback and remote rules apply last and always.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import zenoh

from services.common import secure as sec
from services.common.robot import ConfigError

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
MODES = ("client", "peer", "router")
_IP_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}
_LOCAL_PROTOCOLS = {"unixsock-stream"}
_REMOTE_PROTOCOLS = {"tls", "quic"}  # the only ones allowed beyond loopback (encrypted)


class BusConfigError(ValueError):
    """Session options that are invalid or would leave the machine."""


@dataclass(frozen=True)
class BusConfig:
    """Session options shared by every service (``None``: from the config file or default)."""

    mode: str | None = None  # client | peer | router
    connect: tuple[str, ...] | None = None  # endpoints to connect to
    listen: tuple[str, ...] | None = None  # endpoints to listen on
    config_file: str | None = None  # a Zenoh JSON5 config file
    allow_remote: bool = False  # permit non-loopback tls/quic endpoints (remote hosts)
    credentials: str | None = None  # a user:password file (the secure profile)

    def to_config(self) -> zenoh.Config:
        return zenoh_config(self.mode, self.connect, self.listen, self.config_file, self.allow_remote,
                            self.credentials)


def is_loopback(endpoint: str) -> bool:
    """Whether a valid ``endpoint`` stays on this machine (raise :class:`BusConfigError` if invalid)."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise BusConfigError(f"endpoint {endpoint!r} is not <protocol>/<address>")
    proto, address = endpoint.split("/", 1)
    address = address.split("#", 1)[0].split("?", 1)[0]
    if proto in _LOCAL_PROTOCOLS:
        return True
    if proto not in _IP_PROTOCOLS:
        raise BusConfigError(f"endpoint {endpoint!r}: protocol {proto!r} is not allowed")
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise BusConfigError(f"endpoint {endpoint!r} has no valid port")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: may resolve anywhere


def check_remote(endpoint: str) -> str:
    """Return ``endpoint`` if it is loopback, or ``tls/`` / ``quic/`` to another host."""
    if not is_loopback(endpoint) and endpoint.split("/", 1)[0] not in _REMOTE_PROTOCOLS:
        raise BusConfigError(f"endpoint {endpoint!r}: beyond loopback only tls/ or quic/ are allowed "
                             "(encrypted, authenticated: see configs/zenoh-remote.json5)")
    return endpoint


def check_remote_router(config: zenoh.Config, listen: list[str]) -> None:
    """A router (or peer) listening beyond loopback must enforce a default-deny ACL and
    authenticate its sessions (mutual TLS or a user-password dictionary)."""
    remote = [ep for ep in listen if not is_loopback(ep)]
    if not remote:
        return
    acl = json.loads(config.get_json("access_control"))
    if not acl.get("enabled"):
        raise BusConfigError(f"listening on {', '.join(remote)} (beyond loopback) needs access_control "
                             "enabled in the config (configs/zenoh-remote.json5 with --secure DIR)")
    if acl.get("default_permission", "deny") != "deny":
        raise BusConfigError(f"listening on {', '.join(remote)}: access_control must default to deny")
    mtls = json.loads(config.get_json("transport/link/tls/enable_mtls"))
    users = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    if not mtls and not users:
        raise BusConfigError(f"listening on {', '.join(remote)} needs an authentication: "
                             "transport/link/tls/enable_mtls or a user-password dictionary (--secure DIR)")


def check_loopback(endpoint: str) -> str:
    """Return ``endpoint`` if it stays on this machine, else raise :class:`BusConfigError`."""
    if not is_loopback(endpoint):
        raise BusConfigError(f"endpoint {endpoint!r} is not loopback (127.0.0.1, [::1], localhost)")
    return endpoint


def _endpoints(config: zenoh.Config, section: str) -> list[str] | None:
    """A config's ``<section>/endpoints`` as a list, or None when unset or per-mode."""
    value = json.loads(config.get_json(f"{section}/endpoints"))
    return value if isinstance(value, list) and value else None


def zenoh_config(
    mode: str | None = None,
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    config_file: str | Path | None = None,
    allow_remote: bool = False,
    credentials: str | Path | None = None,
    secure: str | Path | None = None,
    stack: Any = None,
) -> zenoh.Config:
    """A Zenoh config: loopback endpoints only, multicast and gossip scouting off.

    ``allow_remote`` lets endpoints reach other hosts over ``tls``/``quic`` (never lifts
    the scouting rule); a router then needs access control (configs/zenoh-remote.json5).
    ``credentials``: a ``user:password`` file to authenticate with; ``secure`` (routers):
    the credentials directory of the secure profile (:func:`services.common.secure.apply`),
    its ACL derived from ``stack`` (a :class:`services.launcher.Stack` or its file; default stack.yaml).

    ``mode`` defaults to the file's, else ``client``; a client connects to
    :data:`DEFAULT_ROUTER` unless told otherwise; a router listens on
    :data:`DEFAULT_ROUTER`, a peer on ``tcp/127.0.0.1:0`` (a free port).
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise BusConfigError(f"{path}: zenoh config file not found")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise BusConfigError(f"{path}: invalid zenoh config: {exc}") from exc
    else:
        config = zenoh.Config()
    file_mode = json.loads(config.get_json("mode"))
    mode = mode or file_mode or "client"
    if mode not in MODES:
        raise BusConfigError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
    connect_list = list(connect) if connect is not None else _endpoints(config, "connect")
    listen_list = list(listen) if listen is not None else _endpoints(config, "listen")
    if mode == "client" and listen is None:
        listen_list = []  # a file's listen endpoints do not apply to a client
    if connect_list is None:
        connect_list = [DEFAULT_ROUTER] if mode == "client" else []
    if listen_list is None:
        listen_list = {"router": [DEFAULT_ROUTER], "peer": ["tcp/127.0.0.1:0"]}.get(mode, [])
    for ep in connect_list + listen_list:
        check_remote(ep) if allow_remote else check_loopback(ep)
    if mode == "client" and not connect_list:
        raise BusConfigError("a client needs at least one --connect endpoint (scouting is off)")
    if mode == "client" and listen_list:
        raise BusConfigError("a client does not listen; use --mode peer or router to --listen")
    if mode == "router" and not listen_list:
        raise BusConfigError("a router needs at least one --listen endpoint")
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(connect_list))
    config.insert_json5("listen/endpoints", json.dumps(listen_list))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/multicast/listen", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    try:
        if credentials is not None:
            user, password = sec.read_credentials(credentials)
            config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
        if secure is not None:
            if mode != "router":
                raise BusConfigError("the secure profile's ACL applies to a router (--mode router)")
            sec.apply(config, secure, stack)
    except (sec.CredentialError, ConfigError) as exc:
        raise BusConfigError(str(exc)) from exc
    if mode != "client":
        check_remote_router(config, listen_list)
    return config


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    """Add the session options every service shares (read back with :func:`bus_from_args`)."""
    g = parser.add_argument_group("bus", "Zenoh session (loopback only, scouting off)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="session mode (default: the config file's, else client)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (client default: {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (router default: {DEFAULT_ROUTER})")
    g.add_argument("--zenoh-config", default=None, metavar="JSON5",
                   help="Zenoh config file, applied before the options above")
    g.add_argument("--allow-remote", action="store_true",
                   help="permit tls/ and quic/ endpoints on other hosts (see configs/zenoh-remote.json5)")
    g.add_argument("--zenoh-credentials", default=None, metavar="FILE",
                   help="authenticate as the user of FILE (user:password, mode 0600; the secure profile)")


def bus_from_args(args: argparse.Namespace) -> BusConfig:
    """The :class:`BusConfig` of parsed :func:`add_bus_args` options (validated)."""
    bus = BusConfig(
        mode=args.mode,
        connect=tuple(args.connect) if args.connect else None,
        listen=tuple(args.listen) if args.listen else None,
        config_file=args.zenoh_config,
        allow_remote=bool(getattr(args, "allow_remote", False)),
        credentials=getattr(args, "zenoh_credentials", None),
    )
    bus.to_config()  # fail early, with the option's message
    return bus


def open_session(bus: BusConfig | None = None, **options: Any) -> zenoh.Session:
    """Open a session (``bus`` or the :class:`BusConfig` fields as keywords); close it after."""
    bus = bus if bus is not None else BusConfig(**options)
    return zenoh.open(bus.to_config())


def open_router(listen: str | Iterable[str] = DEFAULT_ROUTER, config_file: str | None = None,
                allow_remote: bool = False, secure: str | Path | None = None, stack: Any = None) -> zenoh.Session:
    """Open a router session listening on ``listen`` (loopback); it routes until closed.
    ``secure``: require the users of that credentials directory and enforce ``stack``'s ACL."""
    endpoints = [listen] if isinstance(listen, str) else list(listen)
    return zenoh.open(zenoh_config("router", connect=[], listen=endpoints, config_file=config_file,
                                   allow_remote=allow_remote, secure=secure, stack=stack))


def run_router(listen: str | Iterable[str] = DEFAULT_ROUTER, stop_event: threading.Event | None = None,
               config_file: str | None = None, allow_remote: bool = False,
               secure: str | Path | None = None, stack: Any = None) -> None:
    """Route until ``stop_event`` is set (or forever); usable from a thread."""
    stop_event = stop_event if stop_event is not None else threading.Event()
    with open_router(listen, config_file, allow_remote, secure, stack) as session:
        log.info("zenoh router %s listening on %s", session.zid(), listen)
        stop_event.wait()
    log.info("zenoh router stopped")


class Publishers:
    """One Zenoh publisher per key expression, declared on first use."""

    def __init__(self, session: zenoh.Session):
        self._session = session
        self._by_key: dict[str, zenoh.Publisher] = {}

    def put(self, key_expr: str, payload: bytes) -> None:
        pub = self._by_key.get(key_expr)
        if pub is None:
            pub = self._by_key[key_expr] = self._session.declare_publisher(key_expr)
        pub.put(payload)
