"""`python -m dashboard`: the viser dashboard and the control API, one process, one session.

    python -m dashboard --connect tcp/127.0.0.1:7447 --scenario S1 --robots 1

serves the dashboard on http://127.0.0.1:8080 and the API on http://127.0.0.1:8000/api/v1
(OpenAPI at /api/v1/openapi.json). Mutating API calls need ``Authorization: Bearer
<token>``: ``--token``, else the content of ``--token-file``, else a token generated at
the first start, saved to ``--token-file`` (mode 0600) and printed. Stop with SIGINT /
SIGTERM (or the ``stop_event`` of :func:`main`).
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import uvicorn
import viser
import zenoh

from services.common.args import integer, robots
from services.common.bus import BusConfig, BusConfigError, add_bus_args, bus_from_args, open_session
from services.common.msgs import Limits
from services.common.robot import ConfigError, RobotConfig

from dashboard.api import create_app
from dashboard.app import DashboardApp
from dashboard.bridge import Bridge
from dashboard.control import CommandError, FleetControl
from dashboard.state import FleetState

log = logging.getLogger("dashboard")


@dataclass(frozen=True)
class DashboardConfig:
    """Options of ``python -m dashboard`` (``--help`` lists them)."""

    scenario: str = "S1"  # shipped name (S1, S2, S3) or a scenario YAML
    robots: int = 1  # robot ids 0 .. robots-1 (more appear when the bus shows them)
    host: str = "127.0.0.1"  # address of both servers
    port: int = 8080  # dashboard (viser) port
    api_port: int = 8000  # API (uvicorn) port; 0: no API
    token: str | None = None  # API bearer token
    token_file: str | None = None  # where the token is kept (default: ~/.config/swervenav/api-token)
    robot: str | None = None  # robot config file; None: the shipped robot
    rate_hz: float = 10.0  # [Hz] dashboard redraw rate
    shadows: bool = True  # shadows in the 3-D scene (costly in software WebGL)
    bus: BusConfig = field(default_factory=BusConfig)






def build_parser() -> argparse.ArgumentParser:
    d = DashboardConfig()
    p = argparse.ArgumentParser(prog="python -m dashboard",
                                description="swervenav dashboard (viser) and control API (FastAPI) on the Zenoh bus")
    p.add_argument("--scenario", default=d.scenario, help=f"scenario name or YAML (default: {d.scenario})")
    p.add_argument("--robots", type=robots, default=d.robots, help=f"robots in the world (default: {d.robots})")
    p.add_argument("--host", default=d.host, help=f"address both servers bind to (default: {d.host})")
    p.add_argument("--port", type=integer(0, 65535), default=d.port, help=f"dashboard port (default: {d.port})")
    p.add_argument("--api-port", type=integer(0, 65535), default=d.api_port, help=f"API port, 0 for none (default: {d.api_port})")
    p.add_argument("--token", default=None, help="API bearer token (default: from --token-file, else generated)")
    p.add_argument("--token-file", default=None, metavar="FILE",
                   help="file holding the API token (default: $XDG_CONFIG_HOME/swervenav/api-token)")
    p.add_argument("--robot", default=None, metavar="FILE", help="robot config file (default: the shipped robot)")
    p.add_argument("--rate-hz", type=float, default=d.rate_hz, help=f"[Hz] redraw rate (default: {d.rate_hz:g})")
    p.add_argument("--no-shadows", action="store_true", help="no shadows (for software WebGL, headless browsers)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)
    return p


def default_token_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "swervenav" / "api-token"


def resolve_token(token: str | None, token_file: str | None) -> tuple[str, str]:
    """(token, where it came from): the option, the file, or a new one saved to the file."""
    if token:
        return token, "--token"
    path = Path(token_file) if token_file else default_token_file()
    if path.is_file():
        text = path.read_text().strip()
        if text:
            return text, str(path)
    new = secrets.token_urlsafe(24)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(new + "\n")
    return new, f"generated, saved to {path}"


def run(config: DashboardConfig, token: str, stop_event: threading.Event) -> None:
    """Open the session, serve the dashboard and the API until ``stop_event`` is set."""
    robot = RobotConfig.load(config.robot)
    ids = tuple(str(i) for i in range(config.robots))
    fleet = FleetState(Limits.from_robot(robot), ids)
    control = FleetControl(robot, config.scenario, fleet, ids)
    with open_session(config.bus) as session:
        bridge = Bridge(session, fleet, control).start()
        server = viser.ViserServer(host=config.host, port=config.port, label="swervenav", verbose=False)
        uv: uvicorn.Server | None = None
        uv_thread: threading.Thread | None = None
        try:
            app = DashboardApp(server, bridge, robot, rate_hz=config.rate_hz, shadows=config.shadows)
            api_url = "off"
            if config.api_port:
                uv = uvicorn.Server(uvicorn.Config(create_app(bridge, token), host=config.host,
                                                   port=config.api_port, log_level="warning", lifespan="off",
                                                   ws="websockets-sansio"))
                uv_thread = threading.Thread(target=uv.run, name="dashboard-api", daemon=True)
                uv_thread.start()
                deadline = time.monotonic() + 15.0
                while not uv.started and uv_thread.is_alive() and time.monotonic() < deadline:
                    time.sleep(0.02)
                if not uv.started:
                    raise RuntimeError(f"the API did not start on {config.host}:{config.api_port}")
                api_url = f"http://{config.host}:{config.api_port}/api/v1"
            print(f"dashboard ready: ui=http://{config.host}:{server.get_port()} api={api_url} "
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
    config = DashboardConfig(args.scenario, args.robots, args.host, args.port, args.api_port, args.token,
                             args.token_file, args.robot, args.rate_hz, not args.no_shadows, bus)
    token, source = resolve_token(config.token, config.token_file)
    if source.startswith("generated"):
        print(f"API token ({source}): {token}", flush=True)
    else:
        print(f"API token from {source}", flush=True)
    stop_event = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop_event.set())
    try:
        run(config, token, stop_event)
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
