"""The control API (dashboard/api.py) over HTTP: a real ``python -m dashboard`` process
(uvicorn on a free port) on a real Zenoh router on a free loopback port, with a test
session that publishes valid sim-side messages and listens to what the API publishes.

Ends with schemathesis runs against the served OpenAPI spec: no 5xx for any input with
the token, and without it no request changes any state.
"""

from __future__ import annotations

import json
import math
import time

import httpx
import msgpack
import pytest
from hypothesis import HealthCheck, settings

from services.common import msgs
from services.common.bus import open_session
from services.common.msgs import Goal, ModeMsg, Odom, Path as PathMsg, Status, WheelState, encode

from dashboard.control import CommandError
from dashboard_harness import AUTH, TOKEN, Recorder, start_dashboard, stop_process, wait_for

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


@pytest.fixture(scope="module")
def stack(zenoh_router, tmp_path_factory):
    """(api url, test session, recorder of everything the dashboard publishes)."""
    tmp = tmp_path_factory.mktemp("api")
    proc, api, _ = start_dashboard(zenoh_router, tmp)
    session = open_session(mode="client", connect=(zenoh_router,))
    rec = Recorder(session, "swervenav/**")
    try:
        yield api, session, rec
    finally:
        rec.close()
        session.close()
        stop_process(proc)


@pytest.fixture
def client(stack):
    with httpx.Client(base_url=stack[0], timeout=5.0) as c:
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
    _, session, _ = stack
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
    _, session, _ = stack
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
    _, _, rec = stack
    rec.clear()
    r = client.post("/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=AUTH)
    assert r.status_code == 202, r.text
    goal = wait_for(lambda: rec.of(msgs.key("0", "goal"), Goal))[-1]
    assert (goal.x, goal.y) == (3.0, 1.8) and goal.id >= 1
    assert r.json()["published"][-1]["id"] == goal.id
    second = client.post("/robots/0/goal", json={"x": 4.0, "y": 1.8}, headers=AUTH).json()["published"][-1]
    assert second["id"] > goal.id  # ids increase
    assert client.get("/robots/0").json()["operator"]["control"] == "auto"


@pytest.mark.parametrize("headers,status", [({}, 401), ({"Authorization": "Bearer wrong"}, 403),
                                            ({"Authorization": TOKEN}, 401)])
def test_mutating_endpoints_need_the_token(client, stack, headers, status):
    _, _, rec = stack
    before = client.get("/robots/0").json()["operator"]
    rec.clear()
    calls = [("/robots/0/goal", {"x": 5.0, "y": 1.8}), ("/robots/0/teleop", {"vx": 0.2}), ("/robots/0/estop", None),
             ("/robots/0/cancel", None), ("/robots/0/control", {"mode": "teleop"}), ("/estop", None),
             ("/reset", {"scenario": "S2"}), ("/robots/0/release", None)]
    for path, body in calls:
        r = client.post(path, json=body, headers=headers)
        assert r.status_code == status, (path, r.text)
        assert "token" in r.json()["detail"]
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
    ("/robots/0/teleop", {"vx": 0.1, "duration_s": 0}, 422, "duration = 0 s must be in (0, 10] s"),
    ("/robots/0/teleop", {"vx": 0.1, "bogus": 1}, 422, "bogus: Extra inputs are not permitted"),
    ("/robots/0/control", {"mode": "fast"}, 422, "mode: Input should be 'auto' or 'teleop'"),
    ("/reset", {"scenario": "S9"}, 422, "unknown scenario 'S9'"),
    ("/reset", {"robots": 0}, 422, "robots = 0 must be an integer in [1, 64]"),
])
def test_invalid_commands_get_a_4xx_that_says_why(client, stack, path, body, status, words):
    _, _, rec = stack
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
    _, _, rec = stack
    teleop, control, estop = msgs.key("2", "teleop"), msgs.key("2", "control"), msgs.key("2", "estop")
    rec.clear()
    r = client.post("/robots/2/teleop", json={"vx": 0.3, "wz": 0.1, "duration_s": 0.6}, headers=AUTH)
    assert r.status_code == 202, r.text
    assert wait_for(lambda: rec.of(control))[-1].mode == "teleop"
    time.sleep(0.4)
    moving = [m for m in rec.of(teleop) if m.vx == 0.3]
    assert len(moving) >= 5 and all(m.source == "teleop" and m.wz == 0.1 for m in moving)  # ~20 Hz
    wait_for(lambda: rec.of(teleop)[-1].vx == 0.0, timeout=2.0)  # the timed command expired: zero
    # E-stop: EStop engaged, zero teleop at ~20 Hz, and commands refused until the release.
    client.post("/robots/2/teleop", json={"vx": 0.3, "duration_s": 5}, headers=AUTH)
    assert client.post("/robots/2/estop", json={"reason": "test"}, headers=AUTH).status_code == 202
    assert wait_for(lambda: rec.of(estop))[-1].engaged
    time.sleep(0.1)
    rec.clear()
    time.sleep(0.6)
    zeros = rec.of(teleop)
    assert len(zeros) >= 8 and all((m.vx, m.vy, m.wz) == (0.0, 0.0, 0.0) for m in zeros)
    assert [m.engaged for m in rec.of(estop)] == [True]  # repeated (2 Hz) while engaged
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

    url = stack[0].replace("http://", "ws://") + "/stream?robot=1"
    with connect(url, open_timeout=5) as ws:
        t0 = time.monotonic()
        frames = [json.loads(ws.recv(timeout=2)) for _ in range(6)]
        elapsed = time.monotonic() - t0
    assert 0.35 < elapsed < 1.5  # 6 frames at 10 Hz
    assert all([r["id"] for r in f["robots"]] == ["1"] for f in frames)
    assert frames[-1]["robots"][0]["pose"]["x"] == pytest.approx(4.0)
    assert "alive" in frames[-1]["health"]


def test_reset_publishes_and_switches_the_scenario(client, stack):
    _, _, rec = stack
    rec.clear()
    r = client.post("/reset", json={"scenario": "S2", "robots": 3}, headers=AUTH)
    assert r.status_code == 202
    reset = wait_for(lambda: rec.of(msgs.WORLD_RESET))[0]
    assert (reset.scenario, reset.robots) == ("S2", 3)
    assert [s["name"] for s in client.get("/scenarios").json() if s["current"]] == ["S2"]
    # S2's map has other obstacles: (6.0, 3.6) is in a shelf of S1 but free in S2.
    assert client.post("/robots/0/goal", json={"x": 6.0, "y": 3.6}, headers=AUTH).status_code == 202
    assert client.post("/reset", json={"scenario": "S1"}, headers=AUTH).status_code == 202


# ---- schemathesis ------------------------------------------------------------------------
def _schemathesis_calls(api: str, headers: dict[str, str], examples: int = 8) -> list[tuple[str, int]]:
    """Every operation of the served spec with valid and invalid inputs; (method, status) of each call."""
    import schemathesis
    from hypothesis import given
    from schemathesis.checks import not_a_server_error
    from schemathesis.generation import GenerationMode

    schema = schemathesis.openapi.from_url(api + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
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
    calls = _schemathesis_calls(stack[0], AUTH)
    print("schemathesis:", len(calls), "calls, statuses", sorted({c for _, c in calls}))
    assert calls and max(c for _, c in calls) < 500


def test_openapi_fuzz_without_the_token_changes_nothing(client, stack):
    """The same run with no token: every mutating call is refused (401, or 4xx for a malformed
    request) and no state changes."""
    pytest.importorskip("schemathesis", reason="schemathesis is not installed (pip install '.[test]')")
    _, _, rec = stack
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
    calls = _schemathesis_calls(stack[0], {}, examples=5)
    mutating = [c for m, c in calls if m in ("POST", "PUT", "PATCH", "DELETE")]
    assert mutating and all(400 <= c < 500 for c in mutating), sorted(set(mutating))  # refused, never 2xx
    assert mutating.count(401) > len(mutating) // 2
    time.sleep(0.3)
    assert published() <= baseline, published() - baseline  # no new command reached the bus
    assert state() == before


def test_token_is_generated_once_saved_private_and_reused(tmp_path):
    from dashboard.__main__ import resolve_token

    path = tmp_path / "swervenav" / "api-token"
    token, source = resolve_token(None, str(path))
    assert source.startswith("generated") and len(token) >= 24 and path.read_text().strip() == token
    assert path.stat().st_mode & 0o077 == 0  # owner only
    assert resolve_token(None, str(path)) == (token, str(path))
    assert resolve_token("given", str(path)) == ("given", "--token")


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
