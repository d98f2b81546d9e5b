"""The control API (dashboard/api.py) over HTTP: a real ``python -m dashboard`` process
(uvicorn on a free port) on a real Zenoh router on a free loopback port, with a test
session that publishes valid sim-side messages and listens to what the API publishes.

Then the holes of issue 28, each on the real process: strict body types, the e-stop that
engages whatever is wrong with its request, the monitor role, the client address taken
from the socket (never X-Forwarded-For, never a Host that is not loopback), /stream's
Origin and token check and its connection cap; a second dashboard bound to 0.0.0.0 with
--allow-remote and TLS (a self-signed CA from the openssl CLI), reached from this host's
own non-loopback address as a remote client: HTTPS only, tokens needed, rate limits, and
no token in its output. Ends with schemathesis runs against the served OpenAPI spec: no
5xx for any input with the token, and without it no request changes any state.
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import httpx
import msgpack
import pytest
from hypothesis import HealthCheck, settings

from services.common import msgs
from services.common.bus import open_session
from services.common.msgs import Goal, ModeMsg, Odom, Path as PathMsg, Status, WheelState, encode

from dashboard.control import MAX_TELEOP_DURATION, CommandError
from dashboard_harness import (AUTH, MONITOR_AUTH, MONITOR_TOKEN, ROOT, TOKEN, Recorder, start_dashboard,
                               stop_process, wait_for)

# A WebSocket (and TLS) handshake bound, not a timing check: a loaded 2-core CI machine
# took over 5 s once to answer the remote handshake.
WS_OPEN_S = 20.0
MEMBERSHIPS = {"SM": 0.1, "OM": 0.8, "LM": 0.05, "RM": 0.0}


# ---- the bus-free core: dashboard/state.py and dashboard/control.py ------------------------
def core(robots=("0", "1")):
    from dashboard.control import FleetControl
    from dashboard.state import FleetState
    from services.common.robot import default_robot

    robot = default_robot()
    fleet = FleetState(msgs.Limits.from_robot(robot), robots)
    return fleet, FleetControl(robot, "S1", fleet, robots)


def test_state_validates_counts_and_derives_progress():
    fleet, _ = core()
    k = msgs.key
    fleet.ingest(k("0", "goal"), encode(Goal(1.0, 10.0, 1.8, 3)), 0.0)
    fleet.ingest(k("0", "path"), encode(PathMsg(1.0, [(2.0, 1.8), (6.0, 1.8), (10.0, 1.8)], 8.0)), 0.0)
    for i in range(20):
        fleet.ingest(k("0", "odom"), encode(Odom(1.0, 2.0 + 0.1 * i, 1.8, 0.0, 0.5, 0.0, 0.0)), 0.05 * i, 1.0)
    fleet.ingest(k("0", "mode"), encode(ModeMsg(1.0, "LM", MEMBERSHIPS)), 1.0)
    assert fleet.ingest(k("0", "odom"), b"\xc1", 1.0) is None  # garbage
    wire = WheelState(1.0, [0.0] * 4, [0.5] * 4).to_wire()
    wire["speed"] = [9.0] * 4  # beyond the wheel speed limit x tolerance
    assert fleet.ingest(k("0", "wheel_state"), msgpack.packb(wire), 1.0) is None
    assert fleet.ingest("swervenav/0/nope", b"", 1.0) is None
    snap = fleet.robot_snapshot("0", 1.0)
    assert snap["pose"]["x"] == pytest.approx(3.9) and snap["mode"]["name"] == "LM"
    assert snap["progress"]["remaining"] == pytest.approx(6.1) and snap["progress"]["fraction"] == pytest.approx(0.2375)
    assert snap["rates_hz"]["odom"] == pytest.approx(20.0, rel=0.1) and snap["latency_ms"]["odom"] == 0.0
    assert fleet.drops.snapshot() == {"garbage": 1, "range": 1, "key": 1}
    assert len(fleet.robots["0"].trail) == 20 and len(fleet.robots["0"].history) == 10  # 10 Hz history
    fleet.ingest(k("0", "cancel"), encode(msgs.Cancel(2.0, 3)), 2.0)
    assert fleet.robot_snapshot("0", 2.0)["goal"] is None
    fleet.ingest(k("0", "collision"), encode(msgs.Collision(2.0, "worker_0", struck=True)), 2.0)
    fleet.ingest(k("0", "collision"), encode(msgs.Collision(2.1, "pillar_0")), 2.1)
    snap = fleet.robot_snapshot("0", 2.1)
    assert (snap["collisions"], snap["struck"]) == (2, 1)  # who hit whom, as the sim says
    fleet.liveliness(msgs.alive_key("sim", "0"), True)
    assert fleet.health(2.0)["alive"] == [{"service": "sim", "robot": "0"}]
    fleet.liveliness(msgs.alive_key("sim", "0"), False)
    assert fleet.health(2.0)["alive"] == []


def test_control_validates_latches_the_estop_and_streams():
    fleet, control = core()
    with pytest.raises(CommandError, match="inside obstacle 'shelf_0_0'") as err:
        control.goal("0", 6.0, 3.6, 0.0, 1.0)
    assert err.value.status == 422
    with pytest.raises(CommandError, match="unknown robot '5'"):
        control.goal("5", 3.0, 1.8, 0.0, 1.0)
    with pytest.raises(CommandError, match="finite"):
        control.teleop("0", math.nan, 0.0, 0.0, 0.0, 1.0)
    fleet.ingest(msgs.key("0", "goal"), encode(Goal(1.0, 3.0, 1.8, 41)), 0.0)  # the launcher's goal 41
    out = control.goal("0", 3.0, 1.8, 0.0, 1.0)
    assert [m.TYPE for _, m in out] == ["control", "goal"] and out[-1][1].id == 42  # ids go on past 41
    out = control.teleop("0", 0.2, 0.0, 0.0, 0.0, 1.0, duration=0.5)
    assert [m.TYPE for _, m in out] == ["control", "cmd_vel"] and out[0][1].mode == "teleop"
    ticks = [control.tick(0.01 * i, 1.0) for i in range(1, 101)]  # 1 s at 100 Hz
    teleop = [m for t in ticks for k, m in t if k == msgs.key("0", "teleop")]
    assert 19 <= len(teleop) <= 21 and teleop[0].vx == 0.2 and teleop[-1].vx == 0.0  # 20 Hz, expired at 0.5 s
    out = control.estop("0", 1.0, 2.0, reason="test")
    assert [m.TYPE for _, m in out] == ["estop", "control", "cmd_vel"] and out[0][1].engaged
    for call in (lambda: control.goal("0", 3.0, 1.8, 1.0, 2.0), lambda: control.teleop("0", 0.1, 0, 0, 1.0, 2.0),
                 lambda: control.set_control("0", "auto", 1.0, 2.0)):
        with pytest.raises(CommandError, match="e-stop engaged") as err:
            call()
        assert err.value.status == 409
    ticks = [m for i in range(1, 101) for _, m in control.tick(1.0 + 0.01 * i, 2.0)]
    assert sum(m.TYPE == "estop" for m in ticks) == 2 and sum(m.TYPE == "control" for m in ticks) == 1
    assert all((m.vx, m.vy, m.wz) == (0.0, 0.0, 0.0) for m in ticks if m.TYPE == "cmd_vel")
    out = control.release("0", 2.0, 3.0)
    assert not out[0][1].engaged and control.operators["0"].control == "teleop"
    assert control.goal("0", 3.0, 1.8, 2.0, 3.0)[0][1].mode == "auto"


def test_control_reset_switches_the_world_and_follows_foreign_resets():
    fleet, control = core()
    (key_expr, reset), = control.reset("S2", 3, 0.0, 1000.0)
    assert key_expr == msgs.WORLD_RESET and (reset.scenario, reset.robots) == ("S2", 3)
    assert reset.id >= 1_000_000 and control.robot_ids() == ["0", "1", "2"]  # ids survive restarts
    assert control.validate_goal(6.0, 3.6) == (6.0, 3.6)  # free in S2
    fleet.ingest(msgs.WORLD_RESET, encode(reset), 0.0)
    assert control.adopt_reset() is False  # our own
    fleet.ingest(msgs.WORLD_RESET, encode(msgs.Reset(2.0, "S3", 1, reset.id + 5)), 0.0)
    assert control.adopt_reset() is True and control.scenario_name == "S3" and control.robot_ids() == ["0"]
    with pytest.raises(CommandError, match="unknown scenario"):
        control.reset("nowhere", 1, 0.0, 1.0)


class Stack(NamedTuple):
    api: str  # http://127.0.0.1:<port>/api/v1
    session: object  # a test session on the router
    rec: Recorder  # everything the dashboard publishes
    ui: str  # the viser dashboard's url
    log: Path  # the dashboard's stderr


@pytest.fixture(scope="module")
def stack(zenoh_router, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("api")
    # A high rate limit: the schemathesis runs below send far more than 20 calls/s from one
    # address; the limit itself is tested on the remote dashboard, at its default.
    proc, api, ui = start_dashboard(zenoh_router, tmp, extra=("--api-rate", "1000"))
    session = open_session(mode="client", connect=(zenoh_router,))
    rec = Recorder(session, "swervenav/**")
    try:
        yield Stack(api, session, rec, ui, tmp / "dashboard.log")
    finally:
        rec.close()
        session.close()
        stop_process(proc)


@pytest.fixture
def client(stack):
    with httpx.Client(base_url=stack.api, timeout=5.0) as c:
        yield c


# ---- reading ---------------------------------------------------------------------------
def test_health_openapi_and_scenarios(client, stack):
    h = client.get("/health")
    assert h.status_code == 200 and h.json()["status"] == "ok" and h.json()["robots"] == ["0", "1", "2"]
    spec = client.get("/openapi.json").json()
    assert "/api/v1/robots/{robot_id}/goal" in spec["paths"] and "HTTPBearer" in json.dumps(spec["components"])
    names = [s["name"] for s in client.get("/scenarios").json()]
    assert names[:3] == ["S1", "S2", "S3"]


def test_api_reflects_bus_messages(client, stack):
    session = stack.session
    now = time.time()
    path = [(2.0, 1.8), (6.0, 1.8), (10.0, 1.8)]
    pubs = [
        (msgs.key("1", "goal"), Goal(now, 10.0, 1.8, 40)),
        (msgs.key("1", "path"), PathMsg(now, path, 8.0)),
    ]
    for k, m in pubs:
        session.put(k, encode(m))
    for i in range(12):  # a short odom / mode / wheel stream
        t = time.time()
        session.put(msgs.key("1", "odom"), encode(Odom(t, 4.0, 1.8, 0.1, 0.5, 0.1, 0.05)))
        session.put(msgs.key("1", "mode"), encode(ModeMsg(t, "OM", MEMBERSHIPS)))
        session.put(msgs.key("1", "wheel_state"), encode(WheelState(t, [0.2] * 4, [0.5] * 4)))
        time.sleep(0.02)
    r = wait_for(lambda: (j := client.get("/robots/1").json()).get("pose") and j.get("progress") and j)
    assert r["pose"] == pytest.approx({"x": 4.0, "y": 1.8, "yaw": 0.1, "stamp": r["pose"]["stamp"]})
    assert r["twist"]["vx"] == pytest.approx(0.5) and r["twist"]["speed"] == pytest.approx(math.hypot(0.5, 0.1))
    assert r["mode"]["name"] == "OM" and r["mode"]["memberships"] == pytest.approx(MEMBERSHIPS)
    assert r["goal"] == {"x": 10.0, "y": 1.8, "id": 40}
    assert r["progress"]["distance_to_goal"] == pytest.approx(6.0)
    assert r["progress"]["remaining"] == pytest.approx(6.0) and r["progress"]["fraction"] == pytest.approx(0.25)
    assert r["wheels"]["steer"] == pytest.approx([0.2] * 4)
    assert r["rates_hz"]["odom"] > 5.0 and r["latency_ms"]["odom"] < 1000.0
    # An invalid payload is dropped and counted, never shown.
    session.put(msgs.key("1", "odom"), b"\x00garbage")
    wheels = WheelState(time.time(), [0.2] * 4, [0.5] * 4).to_wire()
    wheels["speed"] = [50.0] * 4  # beyond the robot's wheel speed limit (x tolerance)
    session.put(msgs.key("1", "wheel_state"), msgpack.packb(wheels))
    h = wait_for(lambda: (j := client.get("/health").json())["dropped"].get("range") and j)
    assert h["dropped"]["garbage"] >= 1 and h["dropped_by_topic"]["odom"] >= 1
    assert h["dropped_by_topic"]["wheel_state"] >= 1
    assert client.get("/robots/1").json()["pose"]["x"] == pytest.approx(4.0)


def test_health_shows_alive_services_and_their_status(client, stack):
    session = stack.session
    token = session.liveliness().declare_token(msgs.alive_key("fuzzy", "2"))
    status = Status(time.time(), "fuzzy", "running", {"dropped": 3, "dropped.range": 3, "ticks": 10}, "ok")
    queryable = session.declare_queryable(msgs.status_key("2", "fuzzy"),
                                          lambda q: q.reply(msgs.status_key("2", "fuzzy"), encode(status)))
    try:
        h = wait_for(lambda: (j := client.get("/health").json())["services"] and j, timeout=6.0)
        assert {"service": "fuzzy", "robot": "2"} in h["alive"]
        svc = [s for s in h["services"] if s["service"] == "fuzzy" and s["robot"] == "2"][0]
        assert svc["alive"] and svc["state"] == "running" and svc["dropped"]["dropped"] == 3
    finally:
        queryable.undeclare()
        token.undeclare()
    wait_for(lambda: {"service": "fuzzy", "robot": "2"} not in client.get("/health").json()["alive"])


# ---- commands --------------------------------------------------------------------------
def test_goal_is_published_on_the_bus(client, stack):
    rec = stack.rec
    rec.clear()
    r = client.post("/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=AUTH)
    assert r.status_code == 202, r.text
    goal = wait_for(lambda: rec.of(msgs.key("0", "goal"), Goal))[-1]
    assert (goal.x, goal.y) == (3.0, 1.8) and goal.id >= 1
    assert r.json()["published"][-1]["id"] == goal.id
    second = client.post("/robots/0/goal", json={"x": 4.0, "y": 1.8}, headers=AUTH).json()["published"][-1]
    assert second["id"] > goal.id  # ids increase
    assert client.get("/robots/0").json()["operator"]["control"] == "auto"


MUTATING = [("/robots/0/goal", {"x": 5.0, "y": 1.8}), ("/robots/0/teleop", {"vx": 0.2}), ("/robots/0/cancel", None),
            ("/robots/0/control", {"mode": "teleop"}), ("/reset", {"scenario": "S2"}), ("/robots/0/release", None)]


@pytest.mark.parametrize("headers,status,words", [
    ({}, 401, "missing bearer token"), ({"Authorization": "Bearer wrong"}, 403, "wrong bearer token"),
    ({"Authorization": TOKEN}, 401, "missing bearer token"),
    (MONITOR_AUTH, 403, "monitor role is read-only"),  # the monitor's token reads, never drives
])
def test_mutating_endpoints_need_the_operator_token(client, stack, headers, status, words):
    """Every mutating call but the e-stop (which always engages, see below)."""
    rec = stack.rec
    before = client.get("/robots/0").json()["operator"]
    rec.clear()
    for path, body in MUTATING:
        r = client.post(path, json=body, headers=headers)
        assert r.status_code == status, (path, r.text)
        assert words in r.json()["detail"]
    time.sleep(0.3)
    assert rec.of(msgs.key("0", "goal")) == [] and rec.of(msgs.key("0", "estop")) == []
    assert rec.of(msgs.WORLD_RESET) == []
    assert client.get("/robots/0").json()["operator"] == before
    assert client.get("/health").json()["scenario"] == "S1"


@pytest.mark.parametrize("path,body,status,words", [
    ("/robots/0/goal", {"x": 40.0, "y": 5.0}, 422, "outside the map"),
    ("/robots/0/goal", {"x": -0.5, "y": 5.0}, 422, "outside the map"),
    ("/robots/0/goal", {"x": 6.0, "y": 3.6}, 422, "inside obstacle 'shelf_0_0'"),
    ("/robots/7/goal", {"x": 3.0, "y": 1.8}, 404, "unknown robot '7'"),
    ("/robots/a b/goal", {"x": 3.0, "y": 1.8}, 404, "unknown robot"),
    ("/robots/0/goal", {"x": 3.0}, 422, "y: Field required"),
    ("/robots/0/goal", {"x": "three", "y": 1.8}, 422, "x: Input should be a valid number"),
    ("/robots/0/teleop", {"vx": 2.0}, 422, "vx = 2 m/s is beyond the robot limit +-0.75 m/s"),
    ("/robots/0/teleop", {"wz": -0.5}, 422, "wz = -0.5 rad/s is beyond the robot limit"),
    ("/robots/0/teleop", {"vx": 0.1, "duration_s": 0}, 422,
     f"duration = 0 s must be in (0, {MAX_TELEOP_DURATION:g}] s"),
    ("/robots/0/teleop", {"vx": 0.1, "bogus": 1}, 422, "bogus: Extra inputs are not permitted"),
    ("/robots/0/control", {"mode": "fast"}, 422, "mode: Input should be 'auto' or 'teleop'"),
    ("/reset", {"scenario": "S9"}, 422, "unknown scenario 'S9'"),
    ("/reset", {"robots": 0}, 422, "robots = 0 must be an integer in [1, 64]"),
])
def test_invalid_commands_get_a_4xx_that_says_why(client, stack, path, body, status, words):
    rec = stack.rec
    rec.clear()
    r = client.post(path, json=body, headers=AUTH)
    assert r.status_code == status and words in r.json()["detail"], r.text
    time.sleep(0.1)
    assert rec.of(msgs.key("0", "goal")) == [] and rec.of(msgs.WORLD_RESET) == []


@pytest.mark.parametrize("raw", ['{"x": NaN, "y": 1.0}', '{"x": 1.0, "y": Infinity}', '{"x": 1e999, "y": 1}'])
def test_non_finite_numbers_are_refused(client, stack, raw):
    r = client.post("/robots/0/goal", content=raw, headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["detail"], r.text


def test_teleop_streams_through_the_fuzzy_keys_and_estop_holds_zero(client, stack):
    rec = stack.rec
    teleop, control, estop = msgs.key("2", "teleop"), msgs.key("2", "control"), msgs.key("2", "estop")
    rec.clear()
    r = client.post("/robots/2/teleop", json={"vx": 0.3, "wz": 0.1, "duration_s": 0.6}, headers=AUTH)
    assert r.status_code == 202, r.text
    assert wait_for(lambda: rec.of(control))[-1].mode == "teleop"
    moving = wait_for(lambda: len(m := [m for m in rec.of(teleop) if m.vx == 0.3]) >= 5 and m, timeout=2.0)
    assert all(m.source == "teleop" and m.wz == 0.1 for m in moving)  # ~20 Hz: 12 in the 0.6 s hold
    wait_for(lambda: rec.of(teleop)[-1].vx == 0.0, timeout=2.0)  # the timed command expired: zero
    # E-stop: EStop engaged, zero teleop at ~20 Hz, and commands refused until the release.
    driving = client.post("/robots/2/teleop", json={"vx": 0.3, "duration_s": MAX_TELEOP_DURATION}, headers=AUTH)
    assert driving.status_code == 202, driving.text  # driving when the e-stop comes
    assert client.post("/robots/2/estop", json={"reason": "test"}, headers=AUTH).status_code == 202
    assert wait_for(lambda: rec.of(estop))[-1].engaged
    time.sleep(0.1)
    rec.clear()
    repeats = wait_for(lambda: len(r := rec.of(estop)) >= 2 and r, timeout=3.0)  # repeated while engaged
    zeros = rec.of(teleop)
    assert len(zeros) >= 8 and all((m.vx, m.vy, m.wz) == (0.0, 0.0, 0.0) for m in zeros)
    assert all(m.engaged for m in repeats)
    gaps = [b.stamp - a.stamp for a, b in zip(repeats, repeats[1:])]
    assert all(g >= 0.45 for g in gaps), gaps  # at 2 Hz, not a burst (a late tick only widens a gap)
    for path, body in (("/robots/2/goal", {"x": 3.0, "y": 1.8}), ("/robots/2/teleop", {"vx": 0.1}),
                       ("/robots/2/control", {"mode": "auto"})):
        r = client.post(path, json=body, headers=AUTH)
        assert r.status_code == 409 and "e-stop engaged" in r.json()["detail"]
    assert client.get("/robots/2").json()["operator"]["estop"] is True
    assert client.post("/robots/2/release", headers=AUTH).status_code == 202
    assert not wait_for(lambda: [m for m in rec.of(estop) if not m.engaged])[0].engaged
    assert client.post("/robots/2/goal", json={"x": 3.0, "y": 1.8}, headers=AUTH).status_code == 202


def test_websocket_streams_status_at_10_hz(client, stack):
    from websockets.sync.client import connect

    url = stack.api.replace("http://", "ws://") + "/stream?robot=1"
    with connect(url, open_timeout=WS_OPEN_S) as ws:
        t0 = time.monotonic()
        frames = [json.loads(ws.recv(timeout=2)) for _ in range(6)]
        elapsed = time.monotonic() - t0
    assert 0.35 < elapsed < 1.5  # 6 frames at 10 Hz
    assert all([r["id"] for r in f["robots"]] == ["1"] for f in frames)
    assert frames[-1]["robots"][0]["pose"]["x"] == pytest.approx(4.0)
    assert "alive" in frames[-1]["health"]


def test_reset_publishes_and_switches_the_scenario(client, stack):
    rec = stack.rec
    rec.clear()
    r = client.post("/reset", json={"scenario": "S2", "robots": 3}, headers=AUTH)
    assert r.status_code == 202
    reset = wait_for(lambda: rec.of(msgs.WORLD_RESET))[0]
    assert (reset.scenario, reset.robots) == ("S2", 3)
    assert [s["name"] for s in client.get("/scenarios").json() if s["current"]] == ["S2"]
    # S2's map has other obstacles: (6.0, 3.6) is in a shelf of S1 but free in S2.
    assert client.post("/robots/0/goal", json={"x": 6.0, "y": 3.6}, headers=AUTH).status_code == 202
    assert client.post("/reset", json={"scenario": "S1"}, headers=AUTH).status_code == 202


# ---- issue 28: the API's holes, on the real process -----------------------------------------
@pytest.mark.parametrize("path,body,words", [
    ("/robots/0/goal", {"x": True, "y": 1.8}, "x: Input should be a valid number"),
    ("/robots/0/goal", {"x": "3", "y": 1.8}, "x: Input should be a valid number"),
    ("/robots/0/goal", {"x": 3.0, "y": False}, "y: Input should be a valid number"),
    ("/robots/0/teleop", {"vx": "0.1"}, "vx: Input should be a valid number"),
    ("/robots/0/teleop", {"vx": 0.1, "duration_s": True}, "duration_s: Input should be a valid number"),
    ("/robots/0/control", {"mode": ["auto"]}, "mode: Input should be 'auto' or 'teleop'"),
    ("/reset", {"robots": True}, "robots: Input should be a valid integer"),
    ("/reset", {"robots": "2"}, "robots: Input should be a valid integer"),
    ("/reset", {"robots": 2.0}, "robots: Input should be a valid integer"),
    ("/reset", {"scenario": 1}, "scenario: Input should be a valid string"),
])
def test_bodies_are_strictly_typed(client, stack, path, body, words):
    """Before: ``{"x": true}`` was a goal at x = 1 and ``{"x": "3"}`` one at x = 3 (lax coercion)."""
    rec = stack.rec
    rec.clear()
    r = client.post(path, json=body, headers=AUTH)
    assert r.status_code == 422 and words in r.json()["detail"], r.text
    time.sleep(0.1)
    assert rec.of(msgs.key("0", "goal")) == [] and rec.of(msgs.WORLD_RESET) == []


def test_an_int_is_still_a_float(client, stack):
    r = client.post("/robots/0/goal", json={"x": 3, "y": 1.8}, headers=AUTH)
    assert r.status_code == 202 and r.json()["published"][-1]["x"] == 3.0, r.text
    assert client.post("/robots/0/cancel", headers=AUTH).status_code == 202


LONG = "r" * 500
ESTOPS = [  # (headers, raw body, the reason published, what the answer calls irregular)
    ({}, None, "operator", []),
    ({"Authorization": "Bearer wrong"}, b'{"reason": "wrong token"}', "wrong token", []),
    (MONITOR_AUTH, b'{"reason": "monitor saw a person"}', "monitor saw a person", []),
    (AUTH, json.dumps({"reason": LONG}).encode(), "r" * 200, ["a reason of 500 characters, truncated to 200"]),
    ({}, json.dumps({"reason": LONG}).encode(), "r" * 200, ["a reason of 500 characters, truncated to 200"]),
    (AUTH, b"{not json", "operator", ["the body is not JSON"]),
    ({}, b"\xff\xfe\x00", "operator", ["the body is not JSON"]),
    (AUTH, b"[1, 2]", "operator", ["the body is not a JSON object"]),
    (AUTH, b'{"reason": 5}', "operator", ["reason is a int, not a string"]),
    (AUTH, b'{"reason": "ok", "speed": 3}', "ok", ["unknown fields ['speed']"]),
    (AUTH, b'{"reason": "line\\nbreak\\u0007"}', "line break", []),
    ({}, b"x" * 100_000, "operator", ["a body over 4096 bytes (not read)"]),
]


@pytest.mark.parametrize("headers,raw,reason,irregular", ESTOPS)
def test_the_estop_engages_whatever_is_wrong_with_the_request(client, stack, headers, raw, reason, irregular):
    """Before: no token (401), a wrong one (403), a reason over 200 characters or a body that
    is not an object (422) refused the e-stop, and it did not engage."""
    rec = stack.rec
    estop = msgs.key("1", "estop")
    rec.clear()
    r = client.post("/robots/1/estop", content=raw, headers={**headers, "content-type": "application/json"})
    assert r.status_code == 202, r.text
    assert r.json()["irregular"] == irregular and r.json()["published"][0]["reason"] == reason
    sent = wait_for(lambda: rec.of(estop))[0]
    assert sent.engaged and sent.reason == reason
    assert client.get("/robots/1").json()["operator"]["estop"] is True
    # Only the operator releases it.
    assert client.post("/robots/1/release").status_code == 401
    assert client.post("/robots/1/release", headers=MONITOR_AUTH).status_code == 403
    time.sleep(0.1)
    assert client.get("/robots/1").json()["operator"]["estop"] is True
    assert client.post("/robots/1/release", headers=AUTH).status_code == 202
    assert not client.get("/robots/1").json()["operator"]["estop"]


def test_the_estop_of_every_robot_engages_without_a_token_and_is_logged_as_irregular(client, stack):
    rec = stack.rec
    rec.clear()
    r = client.post("/estop", content=json.dumps({"reason": LONG}), headers={"content-type": "application/json"})
    assert r.status_code == 202 and r.json()["irregular"] == ["a reason of 500 characters, truncated to 200"]
    for rid in ("0", "1", "2"):
        assert wait_for(lambda: rec.of(msgs.key(rid, "estop")))[0].engaged
        assert client.post(f"/robots/{rid}/release", headers=AUTH).status_code == 202
    log = wait_for(lambda: [line for line in stack.log.read_text().splitlines() if "every robot" in line])
    assert "127.0.0.1:" in log[-1] and "(no token)" in log[-1] and "irregular request: no valid token" in log[-1]
    assert client.post("/robots/9/estop").status_code == 404  # an unknown robot stays unknown


def test_the_client_address_is_the_sockets_never_a_header(client, stack):
    """Before: uvicorn took the client's address from X-Forwarded-For (it trusts 127.0.0.1 by
    default), so a loopback client could name itself "testclient", which _is_loopback trusted."""
    from dashboard.api import _is_loopback

    assert not _is_loopback("testclient") and not _is_loopback("localhost") and _is_loopback("127.0.0.1")
    for forwarded in ("203.0.113.9", "testclient", "127.0.0.1"):
        r = client.get("/robots", headers={"X-Forwarded-For": forwarded})
        assert r.status_code == 200, (forwarded, r.text)  # the peer is loopback; the header is not read


def test_a_page_that_rebinds_its_name_to_loopback_is_not_local(client, stack):
    """A DNS-rebinding page reaches 127.0.0.1 with its own name in Host: it needs a token."""
    evil = {"Host": "evil.example.com"}
    assert client.get("/robots", headers=evil).status_code == 401
    assert client.get("/robots", headers={**evil, **MONITOR_AUTH}).status_code == 200
    port = httpx.URL(stack.api).port
    for local in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"):
        assert client.get("/robots", headers={"Host": local}).status_code == 200


def _ws_url(api: str, query: str = "") -> str:
    return api.replace("https://", "wss://").replace("http://", "ws://") + "/stream" + query


def _refused(url: str, **kwargs) -> int:
    """The HTTP status a refused /stream handshake got."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with pytest.raises(InvalidStatus) as err:
        with connect(url, open_timeout=WS_OPEN_S, **kwargs):
            pass
    return err.value.response.status_code


def _streams(url: str, **kwargs) -> dict:
    from websockets.sync.client import connect

    with connect(url, open_timeout=WS_OPEN_S, **kwargs) as ws:
        return json.loads(ws.recv(timeout=3))


def test_stream_checks_origin_and_token(stack):
    """Before: a page on http://evil.example.com was served the fleet's status, no token asked."""
    evil = "http://evil.example.com"
    url = _ws_url(stack.api, "?robot=1")
    for origin in (evil, "null", "http://127.0.0.1:1", f"http://127.0.0.2:{httpx.URL(stack.ui).port}"):
        assert _refused(url, origin=origin) == 403, origin
    assert _refused(url + f"&token={TOKEN}x", origin=evil) == 403
    assert _refused(url, origin=evil, additional_headers={"Authorization": "Bearer wrong"}) == 403
    # A foreign page that holds a token (either role) may watch.
    assert "robots" in _streams(url + f"&token={MONITOR_TOKEN}", origin=evil)
    assert "robots" in _streams(url, origin=evil, additional_headers=AUTH)
    # This machine's own pages need none, nor does a client that sends no Origin (not a browser).
    api_port, ui_port = httpx.URL(stack.api).port, httpx.URL(stack.ui).port
    for origin in (f"http://127.0.0.1:{ui_port}", f"http://localhost:{ui_port}", f"http://127.0.0.1:{api_port}",
                   f"https://localhost:{api_port}", None):
        assert "robots" in _streams(url, origin=origin), origin


def test_stream_connections_are_capped(stack):
    """Before: no limit. The 17th concurrent /stream is closed 1013 (try again later)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from dashboard.api import MAX_STREAMS

    url = _ws_url(stack.api)
    open_ = [connect(url, open_timeout=WS_OPEN_S) for _ in range(MAX_STREAMS)]
    try:
        for ws in open_:
            ws.recv(timeout=3)
        with connect(url, open_timeout=WS_OPEN_S) as extra:
            with pytest.raises(ConnectionClosed) as err:
                extra.recv(timeout=3)
            assert err.value.rcvd.code == 1013
        open_.pop().close()
        time.sleep(0.3)  # the server notices at its next send
        assert "robots" in _streams(url)
    finally:
        for ws in open_:
            ws.close()


# ---- a non-loopback bind: --allow-remote and TLS -------------------------------------------
def non_loopback_address() -> str | None:
    """This host's own address on its default route (a UDP connect sends nothing), if not loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))
        except OSError:
            return None
        addr = s.getsockname()[0]
    return None if ipaddress.ip_address(addr).is_loopback else addr


REMOTE = non_loopback_address()
needs_remote = pytest.mark.skipif(REMOTE is None, reason="this host has no non-loopback address to be a remote client")


class Remote(NamedTuple):
    api: str  # https://127.0.0.1:<port>/api/v1 (loopback, through the 0.0.0.0 bind)
    far: str  # https://<non-loopback address>:<port>/api/v1, or "" without one
    ui_port: int
    ca: ssl.SSLContext
    ready: str  # the "dashboard ready:" line
    token_file: Path
    output: Path  # the process's stdout and stderr


def _api_certificate(root: Path) -> tuple[Path, Path, Path]:
    """(ca, cert, key): test_security's CA, and a certificate for this host's addresses."""
    from tls_certs import _openssl, make_certs

    certs = make_certs(root)
    sans = "DNS:localhost,IP:127.0.0.1" + (f",IP:{REMOTE}" if REMOTE else "")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl("req", *ec, "-keyout", "api.key", "-out", "api.csr", "-subj", "/CN=swervenav api", cwd=certs)
    (certs / "api.ext").write_text(f"subjectAltName={sans}\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "api.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "api.pem", "-days", "2", "-extfile", "api.ext", cwd=certs)
    return certs / "ca.pem", certs / "api.pem", certs / "api.key"


@pytest.fixture(scope="module")
def remote(zenoh_router, tmp_path_factory):
    """``python -m dashboard --host 0.0.0.0 --allow-remote --tls-cert .. --tls-key ..``, at the
    default rate limit, with no token file yet (it creates one)."""
    from conftest import free_loopback_port

    tmp = tmp_path_factory.mktemp("remote")
    ca, cert, key = _api_certificate(tmp)
    port, api_port = free_loopback_port(), free_loopback_port()
    token_file = tmp / "config" / "swervenav" / "api-token"
    output = tmp / "dashboard.out"
    with open(output, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "dashboard", "--connect", zenoh_router, "--robots", "2", "--host", "0.0.0.0",
             "--allow-remote", "--tls-cert", str(cert), "--tls-key", str(key), "--port", str(port),
             "--api-port", str(api_port), "--token-file", str(token_file), "--log-level", "INFO"],
            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 40.0
        ready = None
        while ready is None and proc.poll() is None and time.monotonic() < deadline:
            ready = next((x for x in output.read_text().splitlines() if x.startswith("dashboard ready:")), None)
            time.sleep(0.1)
        assert ready is not None, f"the remote dashboard did not start: {output.read_text()[-2000:]}"
        far = f"https://{REMOTE}:{api_port}/api/v1" if REMOTE else ""
        yield Remote(f"https://127.0.0.1:{api_port}/api/v1", far, port,
                     ssl.create_default_context(cafile=str(ca)), ready, token_file, output)
    finally:
        stop_process(proc)


def test_a_non_loopback_bind_needs_allow_remote_and_tls(capsys, tmp_path):
    """Before: ``--host 0.0.0.0`` alone was accepted, serving plain HTTP to every network."""
    from dashboard.__main__ import build_parser
    from test_auth import dashboard_main

    ca, cert, key = _api_certificate(tmp_path)
    for argv, words in (
        (["--host", "0.0.0.0"], "--host 0.0.0.0 is not a loopback address: other hosts could reach the API; "
                                "add --allow-remote"),
        (["--host", "192.0.2.77", "--allow-remote"], "--host 192.0.2.77 needs --tls-cert and --tls-key"),
        (["--host", "::", "--allow-remote", "--tls-cert", str(cert)], "--tls-cert and --tls-key go together"),
        (["--host", "0.0.0.0", "--allow-remote", "--tls-cert", str(cert), "--tls-key", str(tmp_path / "none.key")],
         f"--tls-key {tmp_path / 'none.key'}"),
        (["--host", "0.0.0.0", "--allow-remote", "--tls-cert", str(cert), "--tls-key", str(ca.with_suffix(".key"))],
         "KEY_VALUES_MISMATCH"),  # the CA's key is not the certificate's
        (["--host", "example.com", "--allow-remote"], "needs --tls-cert"),
    ):
        code, out = dashboard_main([*argv, "--token-file", str(tmp_path / "api-token")], capsys)
        assert code == 2 and words in out, (argv, out)
    assert not (tmp_path / "api-token").exists()  # refused before any token was made
    assert "viser cannot serve TLS" in " ".join(build_parser().format_help().split())


def test_remote_api_is_https_only_and_the_dashboard_stays_on_loopback(remote):
    fields = dict(f.split("=", 1) for f in remote.ready.split()[2:])
    api_port = httpx.URL(remote.api).port
    assert fields["api"] == f"https://0.0.0.0:{api_port}/api/v1" and fields["ui"] == f"http://127.0.0.1:{remote.ui_port}"
    assert "viser cannot serve TLS" in remote.output.read_text()
    r = httpx.get(remote.api + "/health", verify=remote.ca, timeout=5.0)
    assert r.status_code == 200 and r.json()["status"] == "ok"  # loopback: read without a token
    with pytest.raises(httpx.TransportError):
        httpx.get(f"http://127.0.0.1:{api_port}/api/v1/health", timeout=5.0)  # no clear text
    with pytest.raises(httpx.ConnectError):
        httpx.get(remote.api + "/health", timeout=5.0)  # a client that does not trust the CA
    if REMOTE:
        with pytest.raises(OSError):  # ConnectionRefusedError: viser did not bind the network
            socket.create_connection((REMOTE, remote.ui_port), timeout=2).close()
    socket.create_connection(("127.0.0.1", remote.ui_port), timeout=2).close()


def test_the_dashboard_prints_where_the_tokens_are_never_a_token(remote):
    """Before: a first start printed the generated token; the launcher keeps it in the stack log."""
    from dashboard.auth import Credentials

    creds = Credentials.load(remote.token_file)  # refuses a file others can read
    assert remote.token_file.stat().st_mode & 0o777 == 0o600 and remote.token_file.parent.stat().st_mode & 0o777 == 0o700
    text = remote.output.read_text()
    assert f"created in {remote.token_file} (mode 0600)" in text
    assert f"`swervenav token show --token-file {remote.token_file}` prints them" in text
    assert creds.operator not in text and creds.monitor not in text


@needs_remote
def test_a_remote_client_needs_a_token_whatever_its_headers_say(remote, zenoh_router):
    from dashboard.auth import Credentials

    creds = Credentials.load(remote.token_file)
    op, mon = ({"Authorization": f"Bearer {t}"} for t in (creds.operator, creds.monitor))
    with httpx.Client(base_url=remote.far, verify=remote.ca, timeout=5.0) as c:
        for headers in ({}, {"X-Forwarded-For": "127.0.0.1"}, {"X-Forwarded-For": "testclient"},
                        {"Host": "127.0.0.1"}, {"Authorization": f"Bearer {TOKEN}"}):
            assert c.get("/robots", headers=headers).status_code in (401, 403), headers
        assert c.get("/robots", headers=mon).status_code == 200 and c.get("/health", headers=op).status_code == 200
        r = c.post("/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=mon)
        assert r.status_code == 403 and r.json()["detail"] == "monitor role is read-only"
        assert c.post("/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=op).status_code == 202
        assert c.post("/robots/0/cancel", headers=op).status_code == 202
    url = _ws_url(remote.far)
    assert _refused(url, ssl=remote.ca) == 403  # no Origin, but not local: a token is needed
    assert "robots" in _streams(url + f"?token={creds.monitor}", ssl=remote.ca)


@needs_remote
def test_a_remote_estop_engages_without_a_token_and_only_the_operator_releases(remote, zenoh_router):
    from dashboard.auth import Credentials

    creds = Credentials.load(remote.token_file)
    session = open_session(mode="client", connect=(zenoh_router,))
    rec = Recorder(session, msgs.key("0", "estop"))
    try:
        with httpx.Client(base_url=remote.far, verify=remote.ca, timeout=5.0) as c:
            assert c.post("/robots/0/estop", content=b"{").status_code == 202
            assert wait_for(lambda: rec.of(msgs.key("0", "estop")))[0].engaged
            assert c.post("/robots/0/release").status_code == 401
            assert c.post("/robots/0/release", headers={"Authorization": f"Bearer {creds.monitor}"}).status_code == 403
            assert c.post("/robots/0/release", headers={"Authorization": f"Bearer {creds.operator}"}).status_code == 202
    finally:
        rec.close()
        session.close()
    line = [x for x in remote.output.read_text().splitlines() if "e-stop of robot 0" in x][0]
    assert f"engaged by {REMOTE}:" in line and "irregular request: no valid token; the body is not JSON" in line


@needs_remote
def test_mutating_calls_are_rate_limited_per_address_but_never_the_estop(remote):
    """Before: no limit. At the default 20/s (burst 40) a client's 41st call in a burst is a 429."""
    from dashboard.api import BURST, RATE
    from dashboard.auth import Credentials

    op = {"Authorization": f"Bearer {Credentials.load(remote.token_file).operator}"}
    with httpx.Client(base_url=remote.far, verify=remote.ca, timeout=5.0) as far, \
            httpx.Client(base_url=remote.api, verify=remote.ca, timeout=5.0) as near:
        t0 = time.monotonic()
        # Cancels and goals in turn: one bucket per address, whatever the path (checked within
        # the burst: a call after it may find the bucket refilled on a slow machine).
        calls = [("cancel", far.post("/robots/1/cancel", headers=op)) if i % 2 else
                 ("goal", far.post("/robots/1/goal", json={"x": 3.0, "y": 1.8}, headers=op))
                 for i in range(BURST + 30)]
        elapsed = time.monotonic() - t0
        statuses = [r for _, r in calls]
        limited = [r for r in statuses if r.status_code == 429]
        assert limited and int(limited[0].headers["Retry-After"]) >= 1 and "too many calls" in limited[0].text
        assert {r.status_code for r in statuses} == {202, 429}
        assert sum(r.status_code == 202 for r in statuses) <= BURST + RATE * elapsed + 1
        assert {path for path, r in calls if r.status_code == 429} == {"cancel", "goal"}
        assert far.post("/robots/1/estop").status_code == 202  # never limited
        assert near.post("/robots/1/cancel", headers=op).status_code == 202  # another address has its own bucket
        time.sleep(1.5)
        assert far.post("/robots/1/release", headers=op).status_code == 202  # the bucket refills


# ---- schemathesis ------------------------------------------------------------------------
def _schemathesis_calls(api: str, headers: dict[str, str], examples: int = 8,
                        skip: tuple[str, ...] = ()) -> list[tuple[str, int]]:
    """Every operation of the served spec (but those whose path ends with one of ``skip``) with
    valid and invalid inputs; (method, status) of each call."""
    import schemathesis
    from hypothesis import given
    from schemathesis.checks import not_a_server_error
    from schemathesis.generation import GenerationMode

    schema = schemathesis.openapi.from_url(api + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
    operations = [op for op in operations if not op.path.endswith(skip)]
    calls: list[tuple[str, int]] = []
    for operation in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            @given(case=operation.as_strategy(generation_mode=mode))
            @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
            def check(case):
                case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
                response = case.call_and_validate(headers=headers, checks=[not_a_server_error], timeout=5)
                calls.append((case.method.upper(), response.status_code))

            check()
    return calls


def test_openapi_fuzz_never_gets_a_server_error(stack):
    """Every operation of the served spec, valid and invalid inputs, with the token: never a 5xx."""
    pytest.importorskip("schemathesis", reason="schemathesis is not installed (pip install '.[test]')")
    calls = _schemathesis_calls(stack.api, AUTH)
    print("schemathesis:", len(calls), "calls, statuses", sorted({c for _, c in calls}))
    assert calls and max(c for _, c in calls) < 500


def test_openapi_fuzz_without_the_token_changes_nothing(client, stack):
    """The same run with no token: every mutating call is refused (401, or 4xx for a malformed
    request) and no state changes. The e-stops are left out: they engage without a token
    (test_the_estop_engages_whatever_is_wrong_with_the_request)."""
    pytest.importorskip("schemathesis", reason="schemathesis is not installed (pip install '.[test]')")
    rec = stack.rec
    commands = ("goal", "teleop", "control", "estop", "cancel", "reset")

    def published() -> set[str]:
        """What the dashboard put on the command keys, stamps aside (it repeats a held e-stop or teleop)."""
        with rec.lock:
            out = set()
            for k, m in rec.items:
                if k.rsplit("/", 1)[-1] in commands:
                    wire = {f: v for f, v in m.to_wire().items() if f != "stamp"}
                    out.add(f"{k} {sorted(wire.items())!r}")
            return out

    def state() -> tuple:
        # (status, operator) per robot: the fuzz run with the token may have reset the world to
        # one robot, so robot 1 can be a 404 - before and after alike
        robots = [client.get(f"/robots/{r}") for r in ("0", "1")]
        return ([(r.status_code, r.json().get("operator")) for r in robots],
                client.get("/health").json()["scenario"])

    from dashboard.control import CONTROL_REPEAT, ESTOP_REPEAT

    before = state()
    rec.clear()
    time.sleep(2.5 * max(CONTROL_REPEAT, ESTOP_REPEAT))  # a window of one repeat period can miss a late repeat
    baseline = published()  # the repeats of whatever is held now
    rec.clear()
    calls = _schemathesis_calls(stack.api, {}, examples=5, skip=("/estop",))
    mutating = [c for m, c in calls if m in ("POST", "PUT", "PATCH", "DELETE")]
    assert mutating and all(400 <= c < 500 for c in mutating), sorted(set(mutating))  # refused, never 2xx
    assert mutating.count(401) > len(mutating) // 2
    time.sleep(0.3)
    assert published() <= baseline, published() - baseline  # no new command reached the bus
    assert state() == before


def test_lidar_hits_are_drawn_at_the_pose_their_scan_was_taken():
    """The scene's LiDAR cloud is in the world frame, placed with the odometry nearest the scan's stamp."""
    from dashboard.app import LIDAR_Z, lidar_points
    from dashboard.state import RobotState

    r = RobotState("0")
    for k in range(5):  # the robot turns on the spot: yaw 0, 0.1, ... rad, 25 ms apart
        r.poses.append(Odom(10.0 + 0.025 * k, 2.0, 3.0, 0.1 * k, 0.0, 0.0, 0.3))
    r.odom = r.poses[-1]
    scan = msgs.ScanPoints(10.051, [(1.0, 0.0)])  # taken at the third pose (yaw 0.2)
    pose = r.pose_at(scan.stamp)
    assert pose.yaw == pytest.approx(0.2)
    (x, y, z), = lidar_points(scan, pose)
    assert (x, y, z) == pytest.approx((2.0 + math.cos(0.2), 3.0 + math.sin(0.2), LIDAR_Z), abs=1e-6)
    assert RobotState("1").pose_at(1.0) is None  # no odometry yet: nothing to draw at
