"""The control API: REST under ``/api/v1`` and a status WebSocket, over the dashboard's bridge.

=======  =================================  ========  =================================================
method   path                               needs     what
=======  =================================  ========  =================================================
GET      /api/v1/health                     read      bus, services alive (liveliness), drops, loop time
GET      /api/v1/robots                     read      every robot's status
GET      /api/v1/robots/{id}                read      one robot: pose, twist, mode, goal, progress, ...
POST     /api/v1/robots/{id}/goal           operator  ``{"x": .., "y": ..}`` [m]: a goal (switches to auto)
POST     /api/v1/robots/{id}/cancel         operator  drop the goal, hold the robot still
POST     /api/v1/robots/{id}/teleop         operator  ``{"vx", "vy", "wz", "duration_s"}`` through the fuzzy
POST     /api/v1/robots/{id}/control        operator  ``{"mode": "auto" | "teleop"}``
POST     /api/v1/robots/{id}/estop          nothing   engage the robot's e-stop (latched), always
POST     /api/v1/robots/{id}/release        operator  release it (the robot stays still in teleop)
POST     /api/v1/estop                      nothing   e-stop every robot, always
POST     /api/v1/reset                      operator  ``{"scenario": "S1", "robots": 1}``: restart the world
GET      /api/v1/scenarios                  read      the scenarios that can be loaded
WS       /api/v1/stream                     read      the fleet's status at ``stream_hz`` (10 Hz)
GET      /api/v1/openapi.json, /api/v1/docs           the OpenAPI spec and its UI
=======  =================================  ========  =================================================

Credentials (dashboard/auth.py): ``Authorization: Bearer <token>``, the operator's or the
monitor's token. ``operator`` calls need the operator token: none gives 401, a wrong one
403, the monitor's 403 ("monitor role is read-only"), and nothing changes. ``read`` is
open to a local client - its socket's peer is a loopback address (never a name, never
``X-Forwarded-For``: uvicorn runs with ``proxy_headers`` off) and its ``Host`` header names
a loopback address or ``localhost`` (so a DNS-rebinding page is not local) - and needs
either token from anyone else.

The e-stop always engages: no token, a wrong one, a body that is not JSON, of the wrong
types or with a reason over 200 characters (truncated) still publish the e-stop (202,
with what was published); the request is logged as irregular, with its peer. Only the
release needs the operator. Every other body is validated strictly (``{"x": true}`` or
``{"x": "3"}`` is a 422; an int is a float, a bool is not a number).

``/stream`` checks ``Origin``: none (a non-browser client) or this machine's own
dashboard or API page (http(s)://127.0.0.1|localhost|[::1]:<port>) is let in from a
local client; a token (``Authorization`` header or ``?token=``, either role) is needed
from anyone else and with any other Origin, else it is closed (1008) before the
handshake completes. Limits: per client address, ``rate`` mutating calls per second
(token bucket, ``burst`` deep; beyond: 429 with ``Retry-After``; the e-stop is never
limited), and at most ``max_streams`` concurrent ``/stream`` sockets (beyond: 1013).

A refused command answers 404 (unknown robot), 409 (e-stop engaged, or a replayed robot) or 422 (a goal
outside the map or in an obstacle, a NaN, a twist beyond the robot's limits, a wrong
type) with ``{"detail": "<what is wrong>"}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from typing import Any, Iterable, Literal, Optional
from urllib.parse import urlsplit

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from services.common import msgs

from dashboard.auth import Credentials, Role, is_loopback
from dashboard.bridge import Bridge
from dashboard.control import MAX_TELEOP_DURATION, CommandError

log = logging.getLogger("dashboard.api")

API_PREFIX = "/api/v1"
STREAM_HZ = 10.0  # [Hz] WebSocket status rate
RATE = 20.0  # [1/s] mutating calls per client address (token bucket refill)
BURST = 40  # calls a client may make at once
MAX_STREAMS = 16  # concurrent /stream sockets
MAX_REASON = 200  # characters of an e-stop reason (a longer one is truncated, never refused)
ESTOP_BODY_BYTES = 4096  # the e-stop reads at most this much of its body ...
ESTOP_BODY_WAIT = 0.5  # [s] ... and waits at most this long for it: the stop never waits on a client
DEFAULT_REASON = "operator"

_bearer = HTTPBearer(auto_error=False, description="an API token: the operator's or the monitor's "
                     "(`swervenav token show`)")


# ---- bodies and answers --------------------------------------------------------------
class _Body(BaseModel):
    # strict: no "3" -> 3.0, no true -> 1.0 (an int is still a valid float)
    model_config = ConfigDict(extra="forbid", strict=True)


class GoalBody(_Body):
    x: float = Field(allow_inf_nan=False, description="[m] world frame")
    y: float = Field(allow_inf_nan=False, description="[m] world frame")


class TeleopBody(_Body):
    vx: float = Field(0.0, allow_inf_nan=False, description="[m/s] body x (forward), within the robot's vx_max")
    vy: float = Field(0.0, allow_inf_nan=False, description="[m/s] body y (left), within the robot's vy_max")
    wz: float = Field(0.0, allow_inf_nan=False, description="[rad/s] yaw rate, within the robot's wz_max")
    duration_s: float = Field(0.5, allow_inf_nan=False,
                              description=f"[s] how long the command holds, in (0, {MAX_TELEOP_DURATION:g}]")


class ControlBody(_Body):
    mode: Literal["auto", "teleop"]


class EStopBody(_Body):
    """Documented shape only: the e-stop parses its body leniently (:func:`_estop_reason`)."""

    reason: str = Field(DEFAULT_REASON, description=f"shown with the e-stop; longer than {MAX_REASON} "
                        "characters: truncated")


class ResetBody(_Body):
    scenario: Optional[str] = Field(None, max_length=200, description="a scenario name; default: the current one")
    robots: Optional[int] = Field(None, description=f"robots in [1, {msgs.MAX_ROBOTS}]; default: as now")


class Published(BaseModel):
    """What an accepted command put on the bus."""

    accepted: bool = True
    published: list[dict[str, Any]]


class EStopPublished(Published):
    irregular: list[str] = Field(default_factory=list, description="what was wrong with the request's body "
                                 "(the e-stop engaged all the same)")


_ERRORS = {
    401: {"description": "no bearer token"},
    403: {"description": "wrong bearer token, or the monitor's (read-only)"},
    404: {"description": "unknown robot"},
    409: {"description": "e-stop engaged, or the robot is a replay"},
    422: {"description": "invalid command (outside the map, in an obstacle, NaN, beyond the limits, wrong type)"},
    429: {"description": "too many mutating calls from this address; retry after Retry-After seconds"},
}
_ESTOP_BODY = {"requestBody": {"required": False, "content": {"application/json": {
    "schema": EStopBody.model_json_schema()}}}}


def _is_loopback(host: str | None) -> bool:
    """A loopback peer address (the socket's, never a header's)."""
    return is_loopback(host)


def _host_is_local(host_header: str | None) -> bool:
    """Whether a ``Host`` header names this machine's loopback (absent: a non-browser client)."""
    if host_header is None:
        return True
    try:
        name = urlsplit(f"//{host_header}").hostname
    except ValueError:
        return False
    return name == "localhost" or is_loopback(name)


def _is_local(client: Any, headers: Any) -> bool:
    return _is_loopback(client.host if client else None) and _host_is_local(headers.get("host"))


def _sent(outs, cls: type[Published] = Published, **extra: Any) -> Published:
    return cls(published=[{"key": k, "type": m.TYPE, **_plain(m.to_wire())} for k, m in outs], **extra)


def _plain(wire: dict[str, Any]) -> dict[str, Any]:
    out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in wire.items() if k not in ("v", "type")}
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


class RateLimit:
    """A token bucket per client address: ``rate`` per second, ``burst`` deep."""

    def __init__(self, rate: float = RATE, burst: int = BURST, max_clients: int = 4096):
        if rate <= 0 or burst < 1:
            raise ValueError("rate must be > 0 and burst >= 1")
        self.rate, self.burst, self.max_clients = rate, float(burst), max_clients
        self._buckets: dict[str, tuple[float, float]] = {}  # address -> (tokens, time)
        self._lock = threading.Lock()  # sync endpoints run in the thread pool

    def take(self, client: str, now: float) -> float:
        """0 if the call may go on (one token taken), else the seconds until it may."""
        with self._lock:
            tokens, then = self._buckets.get(client, (self.burst, now))
            tokens = min(self.burst, tokens + (now - then) * self.rate)
            if tokens < 1.0:
                self._buckets[client] = (tokens, now)
                return (1.0 - tokens) / self.rate
            if client not in self._buckets and len(self._buckets) >= self.max_clients:
                self._prune(now)
            self._buckets[client] = (tokens - 1.0, now)
            return 0.0

    def _prune(self, now: float) -> None:
        # Forget the buckets that have refilled (they hold nothing a new one would not);
        # if every one is still draining, forget the oldest: memory stays bounded.
        full = [c for c, (t, then) in self._buckets.items() if t + (now - then) * self.rate >= self.burst]
        for c in full or [min(self._buckets, key=lambda c: self._buckets[c][1])]:
            del self._buckets[c]


def _estop_reason(raw: bytes | None) -> tuple[str, list[str]]:
    """(the reason to publish, what was irregular about the body): never refuses."""
    irregular: list[str] = []
    if raw is None:
        return DEFAULT_REASON, [f"the body did not arrive within {ESTOP_BODY_WAIT:g} s"]
    if len(raw) > ESTOP_BODY_BYTES:
        return DEFAULT_REASON, [f"a body over {ESTOP_BODY_BYTES} bytes (not read)"]
    if not raw.strip():
        return DEFAULT_REASON, irregular
    try:
        body = json.loads(raw)
    except (ValueError, RecursionError):
        return DEFAULT_REASON, ["the body is not JSON"]
    if not isinstance(body, dict):
        return DEFAULT_REASON, ["the body is not a JSON object"]
    if set(body) - {"reason"}:
        irregular.append(f"unknown fields {sorted(map(str, set(body) - {'reason'}))[:5]}")
    reason = body.get("reason", DEFAULT_REASON)
    if not isinstance(reason, str):
        irregular.append(f"reason is a {type(reason).__name__}, not a string")
        reason = DEFAULT_REASON
    if len(reason) > MAX_REASON:
        irregular.append(f"a reason of {len(reason)} characters, truncated to {MAX_REASON}")
        reason = reason[:MAX_REASON]
    # control characters would reach the dashboard's labels and the logs
    reason = "".join(c if c.isprintable() else " " for c in reason).strip()
    return reason or DEFAULT_REASON, irregular


async def _read_capped(request: Request) -> bytes | None:
    """At most ESTOP_BODY_BYTES + 1 bytes of the body, or None if it takes over ESTOP_BODY_WAIT."""
    async def read() -> bytes:
        data = bytearray()
        async for chunk in request.stream():
            data += chunk
            if len(data) > ESTOP_BODY_BYTES:
                break
        return bytes(data)

    try:
        return await asyncio.wait_for(read(), ESTOP_BODY_WAIT)
    except Exception:  # too slow (TimeoutError) or gone mid-body: engage all the same
        return None


def create_app(bridge: Bridge, credentials: Credentials, stream_hz: float = STREAM_HZ, *,
               origins: Iterable[str] = (), rate: float = RATE, burst: int = BURST,
               max_streams: int = MAX_STREAMS) -> FastAPI:
    """The FastAPI application over ``bridge``.

    ``credentials``: the operator's and monitor's tokens; ``origins``: the browser origins
    ``/stream`` lets in without a token (:func:`dashboard.origin.own_origins` of the
    dashboard's and the API's ports); ``rate`` / ``burst``: the mutating-call bucket per
    client address; ``max_streams``: concurrent ``/stream`` sockets.
    """
    if not isinstance(credentials, Credentials):
        raise TypeError("the API needs dashboard.auth.Credentials")
    started = time.monotonic()
    allowed_origins = frozenset(origins)
    limit = RateLimit(rate, burst)
    streams = {"open": 0}  # /stream sockets now (touched only on the event loop)
    app = FastAPI(
        title="swervenav control API",
        version="1.1.0",
        description=__doc__.split("\n\n")[0],
        openapi_url=f"{API_PREFIX}/openapi.json",
        docs_url=f"{API_PREFIX}/docs",
        redoc_url=None,
    )

    def role_of(creds: HTTPAuthorizationCredentials | None) -> Role | None:
        return credentials.role_of(creds.credentials) if creds is not None else None

    def require_role(creds: HTTPAuthorizationCredentials | None) -> Role:
        if creds is None or creds.scheme.lower() != "bearer":
            raise HTTPException(401, "missing bearer token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        role = role_of(creds)
        if role is None:
            raise HTTPException(403, "wrong bearer token")
        return role

    def operator_access(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        # The bucket first: refused calls count too, so a client cannot flood the token check.
        wait = limit.take(request.client.host if request.client else "?", time.monotonic())
        if wait > 0.0:
            raise HTTPException(429, f"too many calls from this address (at most {rate:g}/s, burst {burst})",
                                headers={"Retry-After": str(max(1, math.ceil(wait)))})
        if require_role(creds) != "operator":
            raise HTTPException(403, "monitor role is read-only")

    def read_access(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        if not _is_local(request.client, request.headers):
            require_role(creds)

    @app.exception_handler(CommandError)
    async def _refused(_: Request, exc: CommandError) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's default echoes the input, which may be a NaN that JSON cannot carry.
        errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in exc.errors()]
        detail = "; ".join(f"{'.'.join(e['loc'][1:] or e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
        return JSONResponse({"detail": detail, "errors": errors}, status_code=422)

    def robot_status(robot_id: str) -> dict[str, Any]:
        now = time.monotonic()
        op = bridge.control.operator_snapshot(robot_id, now)  # 404 for an unknown robot
        fleet = bridge.fleet
        with fleet.lock:
            if robot_id in fleet.robots:
                status = fleet.robot_snapshot(robot_id, now)
            else:
                status = {"id": robot_id}
        status["operator"] = op
        return status

    def run(name: str, *args, **kwargs) -> Published:
        return _sent(bridge.command(name, *args, **kwargs))

    r = APIRouter(prefix=API_PREFIX)

    @r.get("/health", dependencies=[Depends(read_access)], summary="bus and services health")
    def health() -> dict[str, Any]:
        h = bridge.fleet.health(time.monotonic())
        h.update(status="ok", uptime_s=round(time.monotonic() - started, 3),
                 scenario=bridge.control.scenario_name, published=bridge.published.snapshot(),
                 zenoh_id=str(bridge.session.zid()))
        return h

    @r.get("/robots", dependencies=[Depends(read_access)], summary="every robot's status")
    def robots() -> list[dict[str, Any]]:
        return [robot_status(rid) for rid in bridge.control.robot_ids()]

    @r.get("/robots/{robot_id}", dependencies=[Depends(read_access)], summary="one robot's status",
           responses={404: _ERRORS[404]})
    def robot(robot_id: str) -> dict[str, Any]:
        return robot_status(robot_id)

    mutating = {"dependencies": [Depends(operator_access)], "status_code": 202, "response_model": Published}

    @r.post("/robots/{robot_id}/goal", summary="set a goal (switches the robot to auto)",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422, 429)}, **mutating)
    def goal(robot_id: str, body: GoalBody) -> Published:
        return run("goal", robot_id, body.x, body.y)

    @r.post("/robots/{robot_id}/cancel", summary="drop the goal and hold the robot still",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 429)}, **mutating)
    def cancel(robot_id: str) -> Published:
        return run("cancel", robot_id)

    @r.post("/robots/{robot_id}/teleop", summary="drive with a body twist through the fuzzy controller",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422, 429)}, **mutating)
    def teleop(robot_id: str, body: TeleopBody) -> Published:
        return run("teleop", robot_id, body.vx, body.vy, body.wz, duration=body.duration_s)

    @r.post("/robots/{robot_id}/control", summary="who drives: auto (policy) or teleop (operator)",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422, 429)}, **mutating)
    def control(robot_id: str, body: ControlBody) -> Published:
        return run("set_control", robot_id, body.mode)

    async def engage(request: Request, creds: HTTPAuthorizationCredentials | None, target: str | None
                     ) -> EStopPublished:
        """The e-stop of ``target`` (None: every robot), whatever else is wrong with the request."""
        reason, irregular = _estop_reason(await _read_capped(request))
        if target is None:
            outs = await run_in_threadpool(bridge.estop_all, reason)
        else:
            outs = await run_in_threadpool(bridge.command, "estop", target, reason=reason)
        role = role_of(creds)
        who = (f"{request.client.host}:{request.client.port}" if request.client else "an unknown peer") + \
            f" ({role or ('a wrong token' if creds is not None else 'no token')})"
        what = f"robot {target}" if target is not None else "every robot"
        if role is None or irregular:
            log.warning("e-stop of %s engaged by %s, reason %r; irregular request: %s", what, who, reason,
                        "; ".join(([] if role else ["no valid token"]) + irregular))
        else:
            log.info("e-stop of %s engaged by %s, reason %r", what, who, reason)
        # the answer says what was wrong with the body, never whether the token was valid
        return _sent(outs, EStopPublished, irregular=irregular)

    estop_doc = {"status_code": 202, "response_model": EStopPublished, "openapi_extra": _ESTOP_BODY}

    @r.post("/robots/{robot_id}/estop", summary="engage the robot's e-stop (latched; needs no token, never refused)",
            responses={404: _ERRORS[404]}, **estop_doc)
    async def estop(robot_id: str, request: Request,
                    creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> EStopPublished:
        return await engage(request, creds, robot_id)

    @r.post("/robots/{robot_id}/release", summary="release the e-stop",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 429)}, **mutating)
    def release(robot_id: str) -> Published:
        return run("release", robot_id)

    @r.post("/estop", summary="e-stop every robot (needs no token, never refused)", **estop_doc)
    async def estop_all(request: Request,
                        creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> EStopPublished:
        return await engage(request, creds, None)

    @r.post("/reset", summary="restart the world (scenario, robots)",
            responses={k: _ERRORS[k] for k in (401, 403, 422, 429)}, **mutating)
    def reset(body: Optional[ResetBody] = None) -> Published:
        body = body or ResetBody()
        return run("reset", body.scenario, body.robots)

    @r.get("/scenarios", dependencies=[Depends(read_access)], summary="the scenarios that can be loaded")
    def scenarios() -> list[dict[str, Any]]:
        return bridge.control.scenarios()

    @r.websocket("/stream")
    async def stream(ws: WebSocket, robot: Optional[str] = None, token: Optional[str] = None) -> None:
        """The fleet's status (or one robot's, ``?robot=<id>``) as JSON at ``stream_hz``."""
        origin = ws.headers.get("origin")
        if not _is_local(ws.client, ws.headers) or (origin is not None and origin not in allowed_origins):
            auth = ws.headers.get("authorization", "")
            given = auth[7:] if auth[:7].lower() == "bearer " else token
            if credentials.role_of(given) is None:
                await ws.close(code=1008)  # before accept: the handshake is refused
                return
        if streams["open"] >= max_streams:
            await ws.accept()
            await ws.close(code=1013, reason=f"at most {max_streams} streams")
            return
        streams["open"] += 1
        try:
            await ws.accept()
            sender = asyncio.ensure_future(send_status(ws, robot))
            # Read too: a client's close is noticed at once (the slot frees), and what a
            # client sends is discarded instead of piling up.
            reader = asyncio.ensure_future(until_closed(ws))
            _, pending = await asyncio.wait((sender, reader), return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        finally:
            streams["open"] -= 1

    async def send_status(ws: WebSocket, robot: Optional[str]) -> None:
        period = 1.0 / stream_hz
        try:
            while True:
                now = time.monotonic()
                snap = bridge.fleet.snapshot(now)
                if robot is not None:
                    snap["robots"] = [s for s in snap["robots"] if s["id"] == robot]
                snap["t"] = time.time()
                await ws.send_json(snap)
                await asyncio.sleep(max(0.0, period - (time.monotonic() - now)))
        except (WebSocketDisconnect, RuntimeError, OSError):  # uvicorn's ClientDisconnected is an OSError
            return

    async def until_closed(ws: WebSocket) -> None:
        try:
            while (await ws.receive())["type"] != "websocket.disconnect":
                pass
        except (WebSocketDisconnect, RuntimeError, OSError):
            return

    app.include_router(r)
    return app
