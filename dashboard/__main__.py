"""`python -m dashboard`: the viser dashboard and the control API, one process, one session.

    python -m dashboard --connect tcp/127.0.0.1:7447 --scenario S1 --robots 1

serves the dashboard on http://127.0.0.1:8080 and the API on http://127.0.0.1:8000/api/v1
(OpenAPI at /api/v1/openapi.json). API calls carry ``Authorization: Bearer <token>``
(dashboard/auth.py): the operator's token drives, the monitor's only reads. The tokens
come from ``--token`` (and ``--monitor-token``), else from ``--token-file`` (default
``~/.config/swervenav/api-token``), created there (0600) at the first start. The
dashboard prints where they are, never a token: ``swervenav token show`` prints them.

Both servers bind loopback. A non-loopback ``--host`` needs ``--allow-remote`` and
``--tls-cert`` / ``--tls-key``: the API then serves HTTPS on that address, while the
viser dashboard stays on 127.0.0.1 (viser's server cannot serve TLS; reach it through an
SSH tunnel). Stop with SIGINT / SIGTERM (or the ``stop_event`` of :func:`main`).
"""

from __future__ import annotations

import argparse
import logging
import signal
import ssl
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import uvicorn
import zenoh

from services.common.args import integer, robots
from services.common.bus import BusConfig, BusConfigError, add_bus_args, bus_from_args, open_session
from services.common.msgs import Limits
from services.common.robot import ConfigError, RobotConfig

from dashboard.api import RATE, create_app
from dashboard.app import DashboardApp
from dashboard.auth import Credentials, TokenError, check_token, default_token_file, is_loopback, show_hint
from dashboard.bridge import Bridge
from dashboard.origin import own_origins, viser_server
from dashboard.control import CommandError, FleetControl
from dashboard.state import FleetState

log = logging.getLogger("dashboard")


@dataclass(frozen=True)
class DashboardConfig:
    """Options of ``python -m dashboard`` (``--help`` lists them)."""

    scenario: str = "S1"  # shipped name (S1, S2, S3) or a scenario YAML
    robots: int = 1  # robot ids 0 .. robots-1 (more appear when the bus shows them)
    host: str = "127.0.0.1"  # address of the API (and of the dashboard, when loopback)
    port: int = 8080  # dashboard (viser) port
    api_port: int = 8000  # API (uvicorn) port; 0: no API
    token: str | None = None  # the operator's API token (else from token_file)
    token_file: str | None = None  # where the tokens are kept (default: ~/.config/swervenav/api-token)
    robot: str | None = None  # robot config file; None: the shipped robot
    rate_hz: float = 10.0  # [Hz] dashboard redraw rate
    shadows: bool = True  # shadows in the 3-D scene (costly in software WebGL)
    bus: BusConfig = field(default_factory=BusConfig)
    monitor_token: str | None = None  # the monitor's token, with `token` (None: no monitor role)
    tls_cert: str | None = None  # PEM certificate (chain) of the API's HTTPS
    tls_key: str | None = None  # its private key
    api_rate: float = RATE  # [1/s] mutating API calls per client address (burst: twice that)

    @property
    def dashboard_host(self) -> str:
        """viser's address: ``host`` when loopback, else 127.0.0.1 (viser cannot serve TLS)."""
        return self.host if _loopback_host(self.host) else "127.0.0.1"


def _loopback_host(host: str) -> bool:
    return host == "localhost" or is_loopback(host)


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def build_parser() -> argparse.ArgumentParser:
    d = DashboardConfig()
    p = argparse.ArgumentParser(prog="python -m dashboard",
                                description="swervenav dashboard (viser) and control API (FastAPI) on the Zenoh bus",
                                epilog="--allow-remote (bus options) also permits a non-loopback --host, which "
                                       "needs --tls-cert and --tls-key too; only the API binds it.")
    p.add_argument("--scenario", default=d.scenario, help=f"scenario name or YAML (default: {d.scenario})")
    p.add_argument("--robots", type=robots, default=d.robots, help=f"robots in the world (default: {d.robots})")
    p.add_argument("--host", default=d.host,
                   help=f"address to bind (default: {d.host}); a non-loopback one needs --allow-remote, --tls-cert "
                        "and --tls-key, and binds only the API (HTTPS): the dashboard stays on 127.0.0.1, "
                        "as viser cannot serve TLS")
    p.add_argument("--port", type=integer(0, 65535), default=d.port, help=f"dashboard port (default: {d.port})")
    p.add_argument("--api-port", type=integer(0, 65535), default=d.api_port, help=f"API port, 0 for none (default: {d.api_port})")
    p.add_argument("--token", default=None, metavar="TOKEN",
                   help="the operator's API token, >= 24 characters (default: from --token-file); other users "
                        "can see it in ps: prefer the file")
    p.add_argument("--monitor-token", default=None, metavar="TOKEN",
                   help="the monitor's (read-only) token, with --token (default: no monitor role)")
    p.add_argument("--token-file", default=None, metavar="FILE",
                   help="file holding the operator and monitor tokens, created 0600 if missing "
                        "(default: $XDG_CONFIG_HOME/swervenav/api-token); `swervenav token show|rotate`")
    p.add_argument("--tls-cert", default=None, metavar="PEM", help="the API's HTTPS certificate (chain)")
    p.add_argument("--tls-key", default=None, metavar="PEM", help="the private key of --tls-cert")
    p.add_argument("--api-rate", type=float, default=d.api_rate, metavar="PER_S",
                   help=f"mutating API calls per second per client address, burst twice that (default: {d.api_rate:g})")
    p.add_argument("--robot", default=None, metavar="FILE", help="robot config file (default: the shipped robot)")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help=f"[Hz] redraw rate (default: {d.rate_hz:g})")
    p.add_argument("--no-shadows", action="store_true", help="no shadows (for software WebGL, headless browsers)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)  # its --allow-remote also permits a non-loopback --host
    return p


def resolve_credentials(config: DashboardConfig) -> tuple[Credentials, str]:
    """(the credentials, a line saying where they are): the options, else the token file
    (created if missing). :class:`TokenError` for a token or file that must not be used.
    The line never holds a token: whatever prints it (the launcher keeps a log) is safe."""
    if config.token is not None:
        monitor = None if config.monitor_token is None else check_token(config.monitor_token, "--monitor-token")
        creds = Credentials(check_token(config.token, "--token"), monitor, "--token")
        return creds, f"API tokens: operator from --token, monitor {'from --monitor-token' if monitor else 'off'}"
    if config.monitor_token is not None:
        raise TokenError("--monitor-token needs --token (else both come from the token file)")
    path = Path(config.token_file) if config.token_file else default_token_file()
    creds, created = Credentials.load_or_create(path)
    roles = " and ".join(creds.roles)
    if created:
        return creds, f"API tokens ({roles}) created in {path} (mode 0600); {show_hint(path)} prints them"
    return creds, f"API tokens ({roles}) from {path}; {show_hint(path)} prints them"


def bind_error(config: DashboardConfig, allow_remote: bool) -> str | None:
    """Why ``config`` must not start (a non-loopback bind without the opt-in and TLS), or None."""
    if (config.tls_cert is None) != (config.tls_key is None):
        return "--tls-cert and --tls-key go together"
    if not _loopback_host(config.host):
        if not allow_remote:
            return (f"--host {config.host} is not a loopback address: other hosts could reach the API; "
                    "add --allow-remote (and --tls-cert / --tls-key) if that is meant")
        if config.tls_cert is None:
            return (f"--host {config.host} needs --tls-cert and --tls-key: the API's tokens must not cross "
                    "the network in clear text (the dashboard itself stays on 127.0.0.1: viser cannot serve TLS)")
    if config.tls_cert is not None:
        try:
            ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(config.tls_cert, config.tls_key)
        except (OSError, ssl.SSLError) as exc:
            return f"--tls-cert {config.tls_cert} / --tls-key {config.tls_key}: {exc}"
    return None


def run(config: DashboardConfig, credentials: Credentials, stop_event: threading.Event) -> None:
    """Open the session, serve the dashboard and the API until ``stop_event`` is set."""
    robot = RobotConfig.load(config.robot)
    ids = tuple(str(i) for i in range(config.robots))
    fleet = FleetState(Limits.from_robot(robot), ids)
    control = FleetControl(robot, config.scenario, fleet, ids)
    with open_session(config.bus) as session:
        bridge = Bridge(session, fleet, control).start()
        # Origin-checked; on loopback even when the API is remote (viser cannot serve TLS)
        server, _ = viser_server(config.dashboard_host, config.port, label="swervenav", verbose=False)
        uv: uvicorn.Server | None = None
        uv_thread: threading.Thread | None = None
        try:
            app = DashboardApp(server, bridge, robot, rate_hz=config.rate_hz, shadows=config.shadows,
                               credentials=credentials)
            api_url = "off"
            if config.api_port:
                # /stream lets in the dashboard's pages and the API's own (its /docs) without a token
                origins = own_origins(config.host, server.get_port()) | own_origins(config.host, config.api_port)
                api = create_app(bridge, credentials, origins=origins, rate=config.api_rate,
                                 burst=max(1, round(2 * config.api_rate)))
                uv = uvicorn.Server(uvicorn.Config(
                    api, host=config.host, port=config.api_port, log_level="warning", lifespan="off",
                    ws="websockets-sansio",
                    proxy_headers=False,  # never take the client's address from X-Forwarded-For
                    access_log=False,  # request lines could carry a ?token=
                    ssl_certfile=config.tls_cert, ssl_keyfile=config.tls_key))
                uv_thread = threading.Thread(target=uv.run, name="dashboard-api", daemon=True)
                uv_thread.start()
                deadline = time.monotonic() + 15.0
                while not uv.started and uv_thread.is_alive() and time.monotonic() < deadline:
                    time.sleep(0.02)
                if not uv.started:
                    raise RuntimeError(f"the API did not start on {config.host}:{config.api_port}")
                scheme = "https" if config.tls_cert else "http"
                api_url = f"{scheme}://{_url_host(config.host)}:{config.api_port}/api/v1"
            print(f"dashboard ready: ui=http://{_url_host(config.dashboard_host)}:{server.get_port()} api={api_url} "
                  f"zenoh={session.zid()}", flush=True)
            app.run(stop_event)
        finally:
            if uv is not None:
                uv.should_exit = True
            if uv_thread is not None:
                uv_thread.join(timeout=5.0)
            server.stop()
            bridge.stop()
    log.info("dashboard stopped")


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        bus = bus_from_args(args)
    except BusConfigError as exc:
        parser.error(str(exc))
    if not 0.5 <= args.rate_hz <= 60.0:
        parser.error(f"--rate-hz must be in [0.5, 60], got {args.rate_hz:g}")
    if not 0.1 <= args.api_rate <= 10_000:
        parser.error(f"--api-rate must be in [0.1, 10000] calls/s, got {args.api_rate:g}")
    config = DashboardConfig(args.scenario, args.robots, args.host, args.port, args.api_port, args.token,
                             args.token_file, args.robot, args.rate_hz, not args.no_shadows, bus,
                             args.monitor_token, args.tls_cert, args.tls_key, args.api_rate)
    problem = bind_error(config, bool(getattr(args, "allow_remote", False)))
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        credentials, where = resolve_credentials(config)
    except TokenError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: the token file: {exc}", file=sys.stderr)
        return 2
    print(where, flush=True)
    if not _loopback_host(config.host):
        print(f"remote: the API serves HTTPS on {config.host}:{config.api_port}; the dashboard stays on "
              f"http://127.0.0.1:{config.port} (viser cannot serve TLS: use an SSH tunnel)", flush=True)
    stop_event = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop_event.set())
    try:
        run(config, credentials, stop_event)
    except (ConfigError, CommandError) as exc:
        print(f"error: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1
    except (OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
