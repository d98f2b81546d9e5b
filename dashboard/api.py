"""The control API: REST under ``/api/v1`` and a status WebSocket, over the dashboard's bridge.

=======  =================================  ======  ===================================================
method   path                               auth    what
=======  =================================  ======  ===================================================
GET      /api/v1/health                     read    bus, services alive (liveliness), drops, loop time
GET      /api/v1/robots                     read    every robot's status
GET      /api/v1/robots/{id}                read    one robot: pose, twist, mode, goal, progress, ...
POST     /api/v1/robots/{id}/goal           token   ``{"x": .., "y": ..}`` [m]: a goal (switches to auto)
POST     /api/v1/robots/{id}/cancel         token   drop the goal, hold the robot still
POST     /api/v1/robots/{id}/teleop         token   ``{"vx", "vy", "wz", "duration_s"}`` through the fuzzy
POST     /api/v1/robots/{id}/control        token   ``{"mode": "auto" | "teleop"}``
POST     /api/v1/robots/{id}/estop          token   engage the robot's e-stop (latched)
POST     /api/v1/robots/{id}/release        token   release it (the robot stays still in teleop)
POST     /api/v1/estop                      token   e-stop every robot
POST     /api/v1/reset                      token   ``{"scenario": "S1", "robots": 1}``: restart the world
GET      /api/v1/scenarios                  read    the scenarios that can be loaded
WS       /api/v1/stream                     read    the fleet's status at ``stream_hz`` (10 Hz)
GET      /api/v1/openapi.json, /api/v1/docs         the OpenAPI spec and its UI
=======  =================================  ======  ===================================================

Mutating endpoints need ``Authorization: Bearer <token>``: missing gives 401, wrong 403,
and nothing changes. Read endpoints are open to loopback clients only (a client from
another address needs the token too). A refused command answers 404 (unknown robot),
409 (e-stop engaged) or 422 (a goal outside the map or in an obstacle, a NaN, a twist
beyond the robot's limits) with ``{"detail": "<what is wrong>"}``.
"""

from __future__ import annotations

import asyncio
import ipaddress
import math
import secrets
import time
from typing import Any, Literal, Optional

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field

from services.common import msgs

from dashboard.bridge import Bridge
from dashboard.control import MAX_TELEOP_DURATION, CommandError

API_PREFIX = "/api/v1"
STREAM_HZ = 10.0  # [Hz] WebSocket status rate

_bearer = HTTPBearer(auto_error=False, description="the dashboard's API token (printed at start)")


# ---- bodies and answers --------------------------------------------------------------
class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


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
    reason: str = Field("operator", max_length=200)


class ResetBody(_Body):
    scenario: Optional[str] = Field(None, max_length=200, description="a scenario name; default: the current one")
    robots: Optional[int] = Field(None, description=f"robots in [1, {msgs.MAX_ROBOTS}]; default: as now")


class Published(BaseModel):
    """What an accepted command put on the bus."""

    accepted: bool = True
    published: list[dict[str, Any]]


_ERRORS = {
    401: {"description": "no bearer token"},
    403: {"description": "wrong bearer token"},
    404: {"description": "unknown robot"},
    409: {"description": "e-stop engaged"},
    422: {"description": "invalid command (outside the map, in an obstacle, NaN, beyond the limits)"},
}


def _is_loopback(host: str | None) -> bool:
    if host is None:
        return False
    if host in ("localhost", "testclient"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _sent(outs) -> Published:
    return Published(published=[{"key": k, "type": m.TYPE, **_plain(m.to_wire())} for k, m in outs])


def _plain(wire: dict[str, Any]) -> dict[str, Any]:
    out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in wire.items() if k not in ("v", "type")}
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def create_app(bridge: Bridge, token: str, stream_hz: float = STREAM_HZ) -> FastAPI:
    """The FastAPI application over ``bridge``; mutating calls need ``token``."""
    if not token:
        raise ValueError("the API needs a non-empty token")
    started = time.monotonic()
    app = FastAPI(
        title="swervenav control API",
        version="1.0.0",
        description=__doc__.split("\n\n")[0],
        openapi_url=f"{API_PREFIX}/openapi.json",
        docs_url=f"{API_PREFIX}/docs",
        redoc_url=None,
    )

    def require_token(creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        if creds is None or creds.scheme.lower() != "bearer":
            raise HTTPException(401, "missing bearer token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(creds.credentials.encode(), token.encode()):
            raise HTTPException(403, "wrong bearer token")

    def read_access(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        if not _is_loopback(request.client.host if request.client else None):
            require_token(creds)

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

    mutating = {"dependencies": [Depends(require_token)], "status_code": 202, "response_model": Published}

    @r.post("/robots/{robot_id}/goal", summary="set a goal (switches the robot to auto)",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422)}, **mutating)
    def goal(robot_id: str, body: GoalBody) -> Published:
        return run("goal", robot_id, body.x, body.y)

    @r.post("/robots/{robot_id}/cancel", summary="drop the goal and hold the robot still",
            responses={k: _ERRORS[k] for k in (401, 403, 404)}, **mutating)
    def cancel(robot_id: str) -> Published:
        return run("cancel", robot_id)

    @r.post("/robots/{robot_id}/teleop", summary="drive with a body twist through the fuzzy controller",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422)}, **mutating)
    def teleop(robot_id: str, body: TeleopBody) -> Published:
        return run("teleop", robot_id, body.vx, body.vy, body.wz, duration=body.duration_s)

    @r.post("/robots/{robot_id}/control", summary="who drives: auto (policy) or teleop (operator)",
            responses={k: _ERRORS[k] for k in (401, 403, 404, 409, 422)}, **mutating)
    def control(robot_id: str, body: ControlBody) -> Published:
        return run("set_control", robot_id, body.mode)

    @r.post("/robots/{robot_id}/estop", summary="engage the robot's e-stop (latched)",
            responses={k: _ERRORS[k] for k in (401, 403, 404)}, **mutating)
    def estop(robot_id: str, body: Optional[EStopBody] = None) -> Published:
        return run("estop", robot_id, reason=(body or EStopBody()).reason)

    @r.post("/robots/{robot_id}/release", summary="release the e-stop",
            responses={k: _ERRORS[k] for k in (401, 403, 404)}, **mutating)
    def release(robot_id: str) -> Published:
        return run("release", robot_id)

    @r.post("/estop", summary="e-stop every robot", responses={k: _ERRORS[k] for k in (401, 403)}, **mutating)
    def estop_all(body: Optional[EStopBody] = None) -> Published:
        return _sent(bridge.estop_all((body or EStopBody()).reason))

    @r.post("/reset", summary="restart the world (scenario, robots)",
            responses={k: _ERRORS[k] for k in (401, 403, 422)}, **mutating)
    def reset(body: Optional[ResetBody] = None) -> Published:
        body = body or ResetBody()
        return run("reset", body.scenario, body.robots)

    @r.get("/scenarios", dependencies=[Depends(read_access)], summary="the scenarios that can be loaded")
    def scenarios() -> list[dict[str, Any]]:
        return bridge.control.scenarios()

    @r.websocket("/stream")
    async def stream(ws: WebSocket, robot: Optional[str] = None) -> None:
        """The fleet's status (or one robot's, ``?robot=<id>``) as JSON at ``stream_hz``."""
        if not _is_loopback(ws.client.host if ws.client else None):
            auth = ws.headers.get("authorization", "")
            if not secrets.compare_digest(auth.encode(), f"Bearer {token}".encode()):
                await ws.close(code=1008)
                return
        await ws.accept()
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
        except (WebSocketDisconnect, RuntimeError):
            return

    app.include_router(r)
    return app
