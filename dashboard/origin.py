"""The dashboard's WebSocket accepts only its own pages: an Origin check for viser.

A browser lets any web page open a WebSocket to ``ws://127.0.0.1:8080`` and sends the
page's address in the ``Origin`` header; without a check, a page on the internet that
the operator happens to open could drive the robot through the dashboard (cross-site
WebSocket hijacking). viser has no hook for this, so :func:`viser_server` starts
:class:`viser.ViserServer` with its ``websockets`` server's ``process_request``
wrapped: an upgrade request whose Origin is not one of the dashboard's own addresses
gets ``403 Forbidden`` before the WebSocket opens (counted in :attr:`OriginGuard.rejected`).
A request without an Origin (not a browser: a local tool, a test client) passes here;
it still needs the operator token for any control (``dashboard/app.py``).
"""

from __future__ import annotations

import http
import logging
import threading
from collections.abc import Callable
from typing import Any

import viser
import websockets.asyncio.server

log = logging.getLogger(__name__)

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
_patch_lock = threading.Lock()  # the patch is process-wide while a server starts


def own_origins(host: str, port: int) -> frozenset[str]:
    """The Origins of the dashboard's own pages: http(s)://<loopback name or host>:<port>."""
    names = set(LOOPBACK_NAMES)
    if host not in ("0.0.0.0", "::", ""):
        names.add(f"[{host}]" if ":" in host and not host.startswith("[") else host)
    return frozenset(f"{scheme}://{name}:{port}" for scheme in ("http", "https") for name in names)


class OriginGuard:
    """Decides on each WebSocket upgrade by its Origin header (thread-safe counters)."""

    def __init__(self, allowed: Callable[[], frozenset[str]]):
        self.allowed = allowed
        self.rejected = 0
        self.last_rejected: str | None = None

    def check(self, origin: str | None) -> bool:
        if origin is None or origin in self.allowed():
            return True
        self.rejected += 1
        self.last_rejected = origin[:200]
        log.warning("refused a dashboard WebSocket from Origin %r (not this dashboard's page)", origin[:200])
        return False

    def wrap(self, inner: Callable[..., Any] | None) -> Callable[..., Any]:
        def process_request(connection: Any, request: Any) -> Any:
            if request.headers.get("Upgrade", "").lower() == "websocket" and not self.check(
                    request.headers.get("Origin")):
                return connection.respond(http.HTTPStatus.FORBIDDEN, "Origin not allowed\n")
            return inner(connection, request) if inner is not None else None

        return process_request


def viser_server(host: str, port: int, **kwargs: Any) -> tuple[viser.ViserServer, OriginGuard]:
    """A started :class:`viser.ViserServer` whose WebSocket refuses foreign Origins.

    The allowed Origins follow the port viser actually bound (it moves on when the port
    is taken).
    """
    holder: dict[str, viser.ViserServer] = {}
    guard = OriginGuard(lambda: own_origins(host, holder["server"].get_port() if holder else port))
    real = websockets.asyncio.server.serve

    def serve(*args: Any, **kw: Any) -> Any:
        kw["process_request"] = guard.wrap(kw.get("process_request"))
        return real(*args, **kw)

    with _patch_lock:
        websockets.asyncio.server.serve = serve  # viser looks it up when its thread starts
        try:
            server = viser.ViserServer(host=host, port=port, **kwargs)
        finally:
            websockets.asyncio.server.serve = real
    holder["server"] = server
    return server, guard
