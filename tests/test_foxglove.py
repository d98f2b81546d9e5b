"""The Foxglove live bridge (services/record/bridge.py): the pure core, then a real router,
a real bridge process and a real client of the Foxglove WebSocket protocol.

The SDK's server speaks subprotocol ``foxglove.sdk.v1`` (the protocol v1 under its
current name: the messages are those of ``foxglove.websocket.v1``); the client offers both.
Message data frames: opcode 0x01, uint32 subscription id, uint64 log time [ns], payload.
"""

from __future__ import annotations

import base64
import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from contextlib import contextmanager

import msgpack
import pytest
from websockets.sync.client import connect

from conftest import REPO, Processes, free_loopback_port, wait_for, wait_listening
from fuzz_corpus import SEEDS, payloads
from services.common import msgs
from services.record.bridge import FoxgloveBridge

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
ODOM, POINTS_KEY = msgs.key("0", "odom"), msgs.key("0", "points")
POSE = (1.25, -2.5, 0.5)  # x [m], y [m], yaw [rad]
POINTS = ((0.5, 0.25), (1.0, -1.0), (-2.0, 3.5), (4.0, 0.125))


def seed_key(topic: str) -> str:
    world = {"obstacles": msgs.WORLD_OBSTACLES, "reset": msgs.WORLD_RESET}
    return world.get(topic) or msgs.key("0", topic)


# ---- the core: no bus, no server ------------------------------------------------------------
def test_core_logs_every_key_as_json_and_the_views_of_each():
    bridge = FoxgloveBridge()
    for topic, msg in SEEDS.items():
        assert bridge.handle(seed_key(topic), msgs.encode(msg), 1_000)
    views = {"/tf", "/0/points", "/0/goal", "/0/mode", "/world/obstacles"}
    assert set(bridge.topics) == {seed_key(t) for t in SEEDS} | views
    assert bridge.logged.snapshot() == {t: 1 for t in bridge.topics}
    assert bridge.drops.total() == 0


def test_core_drops_bad_input_by_reason_and_never_raises():
    a, b = FoxgloveBridge(), FoxgloveBridge()  # each in a context of its own: no shared channel
    odom = msgs.encode(msgs.Odom(1.0, *POSE, 0.0, 0.0, 0.0))
    assert a.handle(ODOM, odom, 1) and b.handle(ODOM, odom, 1)

    def wire(**change) -> bytes:
        return msgpack.packb({**msgs.Odom(1.0, *POSE, 0.0, 0.0, 0.0).to_wire(), **change})

    bad = [
        ("garbage", ODOM, b"\xc1 not msgpack"),
        ("garbage", ODOM, b""),
        ("kind", ODOM, msgs.encode(msgs.ScanPoints(1.0, POINTS))),  # points on the odom key
        ("key", "swervenav/0/status/fuzzy", odom),  # a queryable's key, not a message key
        ("key", "elsewhere/0/odom", odom),
        ("nonfinite", ODOM, wire(x=math.nan)),
        ("range", ODOM, wire(yaw=10.0)),
        ("version", ODOM, wire(v=99)),
        ("type", ODOM, wire(y="north")),
    ]
    for _, key_expr, payload in bad:
        assert a.handle(key_expr, payload, 2) is False
    assert a.drops.snapshot() == Counter(reason for reason, _, _ in bad)
    assert a.logged.snapshot() == {ODOM: 1, "/tf": 1} == b.logged.snapshot()

    # valid on the bus, beyond Foxglove's uint32 seconds: shown, the view's stamp clamped (views.STAMP_MAX)
    assert a.handle(ODOM, wire(stamp=2.0**33), 2)
    assert a.view_drops.snapshot() == {} and a.logged.snapshot() == {ODOM: 2, "/tf": 2}

    n = 0
    for topic in ("odom", "points", "mode", "obstacles"):  # mutated payloads: dropped or logged, never raised
        for payload in payloads(topic, 300, seed=3):
            a.handle(seed_key(topic), payload, 3)
            n += 1
    logged_bus = sum(v for k, v in a.logged.snapshot().items() if k.startswith(msgs.PREFIX + "/"))
    assert logged_bus - 2 + a.drops.total() - len(bad) == n


# ---- the live bridge: router, bridge process, the test's session and a Foxglove client -----------
class Live:
    """A router, a bridge process on a free port, and the test's session watching ``swervenav/**``."""

    def __init__(self, procs: Processes):
        from services.common.bus import open_session

        self.procs = procs
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        procs.start("router", [sys.executable, "-m", "services.common.router", "--listen", self.endpoint])
        wait_listening(self.endpoint)
        self.port = free_loopback_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self.bridge = procs.service("bridge", "services.record.bridge", self.endpoint, "--port", str(self.port))
        wait_for(lambda: self.url in procs.log(self.bridge) or self.bridge.poll() is not None, 30.0, "the bridge's URL")
        assert self.bridge.poll() is None, procs.log(self.bridge)
        self.session = open_session(mode="client", connect=(self.endpoint,))
        self.lock = threading.Lock()
        self.seen: list[tuple[str, bytes]] = []  # everything on the bus, whoever put it
        self.published: set[tuple[str, bytes]] = set()  # what this test put
        self.sub = self.session.declare_subscriber(f"{msgs.PREFIX}/**", self._on_sample)
        self.pubs = {k: self.session.declare_publisher(k) for k in (ODOM, POINTS_KEY)}

    def _on_sample(self, sample) -> None:
        with self.lock:
            self.seen.append((str(sample.key_expr), sample.payload.to_bytes()))

    def publish(self) -> None:
        now = time.time()
        for k, msg in ((ODOM, msgs.Odom(now, *POSE, 0.0, 0.0, 0.0)), (POINTS_KEY, msgs.ScanPoints(now, POINTS))):
            payload = msgs.encode(msg)
            with self.lock:
                self.published.add((k, payload))
            self.pubs[k].put(payload)

    @contextmanager
    def publishing(self, period: float = 0.05):
        """Publish the pose and the points every ``period`` s (the bridge only forwards live data)."""
        stop = threading.Event()

        def loop() -> None:
            while not stop.is_set():
                self.publish()
                stop.wait(period)

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(2.0)

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    procs = Processes(tmp_path_factory.mktemp("foxglove"))
    live = None
    try:
        live = Live(procs)
        yield live
    finally:
        if live is not None:
            live.close()
        procs.stop()


class FoxgloveClient:
    """A client of the Foxglove WebSocket protocol: channels by topic, data frames by topic."""

    def __init__(self, url: str):
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10.0)
        self.server_info = json.loads(self.ws.recv(timeout=10.0))
        assert self.server_info["op"] == "serverInfo"
        self.channels: dict[str, dict] = {}
        self.status: list[dict] = []
        self.subs: dict[int, str] = {}
        self.frames: dict[str, tuple[int, bytes]] = {}  # topic -> (log time [ns], payload), the newest

    def pump(self, timeout: float = 0.2) -> None:
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})
            elif op["op"] == "status":
                self.status.append(op)
            return
        assert frame[0] == 0x01, f"binary opcode {frame[0]}"
        sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
        self.frames[self.subs[sub_id]] = (log_time, frame[13:])

    def wait(self, pred, timeout: float, what: str):
        end = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < end, f"timed out after {timeout:g} s waiting for {what}"
            self.pump()
        return pred()

    def subscribe(self, topics: list[str]) -> None:
        subs = [{"id": i, "channelId": self.channels[t]["id"]} for i, t in enumerate(topics, len(self.subs) + 1)]
        self.subs.update({s["id"]: t for s, t in zip(subs, topics)})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self.ws.close()


def proto_class(channel: dict):
    """The message class of a protobuf channel, from the FileDescriptorSet it advertised."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(f)  # dependencies first, as the SDK lists them
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_client_receives_the_pose_the_points_and_the_raw_json(live):
    topics = ["/tf", "/0/points", ODOM]
    client = FoxgloveClient(live.url)
    try:
        assert client.server_info["capabilities"] == []  # view only: no clientPublish, services, parameters
        with live.publishing():
            client.wait(lambda: set(topics) <= set(client.channels), 20.0, f"the bridge to advertise {topics}")
            client.subscribe(topics)
            client.wait(lambda: set(topics) <= set(client.frames), 20.0, f"a message on each of {topics}")
    finally:
        client.close()

    log_time, data = client.frames["/tf"]
    assert abs(log_time - time.time_ns()) < 60e9  # the receive time, wall clock
    tf = proto_class(client.channels["/tf"]).FromString(data)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "robot_0")
    assert (tf.translation.x, tf.translation.y) == POSE[:2]
    assert (tf.rotation.z, tf.rotation.w) == pytest.approx((math.sin(POSE[2] / 2), math.cos(POSE[2] / 2)))

    cloud = proto_class(client.channels["/0/points"]).FromString(client.frames["/0/points"][1])
    assert cloud.frame_id == "robot_0" and cloud.point_stride == 12
    assert len(cloud.data) == 12 * len(POINTS)
    xyz = [struct.unpack_from("<fff", cloud.data, 12 * i) for i in range(len(POINTS))]
    assert xyz == [pytest.approx((x, y, 0.0)) for x, y in POINTS]

    raw = client.channels[ODOM]
    assert (raw["encoding"], raw["schemaName"], raw["schemaEncoding"]) == ("json", "swervenav.Odom", "jsonschema")
    assert json.loads(raw["schema"])["title"] == "swervenav.Odom"
    body = json.loads(client.frames[ODOM][1])
    assert (body["type"], body["x"], body["y"], body["yaw"]) == ("odom", *POSE)


def test_the_bridge_never_publishes_on_the_bus(live):
    client = FoxgloveClient(live.url)
    try:
        with live.publishing():
            client.wait(lambda: ODOM in client.channels, 20.0, "the odom channel")
            # A client that tries to command a robot through the bridge: refused, nothing reaches the bus.
            estop = msgs.EStop(time.time(), True, "foxglove").to_wire()
            client.ws.send(json.dumps({"op": "advertise", "channels": [
                {"id": 1, "topic": msgs.key("0", "estop"), "encoding": "json", "schemaName": "swervenav.EStop"}]}))
            client.ws.send(b"\x01" + struct.pack("<I", 1) + json.dumps(estop).encode())
            client.wait(lambda: any("clientPublish" in s["message"] for s in client.status), 10.0,
                        "the server to refuse the client's channel")
        time.sleep(0.5)  # anything the bridge might have put would be here by now
    finally:
        client.close()
    with live.lock:
        seen, published = list(live.seen), set(live.published)
    assert seen and {k for k, _ in seen} == {ODOM, POINTS_KEY}
    assert [s for s in seen if s not in published] == []
    assert live.bridge.poll() is None, live.procs.log(live.bridge)


def test_sigterm_stops_the_bridge_cleanly(live):  # the last live test: it stops the bridge
    live.bridge.send_signal(signal.SIGTERM)
    assert live.bridge.wait(15.0) == 0, live.procs.log(live.bridge)
    text = live.procs.log(live.bridge)
    assert "foxglove bridge stopped:" in text and "Traceback" not in text


def test_tls_serves_wss(tmp_path):
    """--tls-cert / --tls-key (what a non-loopback --host needs): the server speaks wss://."""
    import ssl

    from services.record.bridge import BridgeConfig, start_server

    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                    "-keyout", "key.pem", "-out", "cert.pem", "-days", "1", "-subj", "/CN=swervenav test",
                    "-addext", "subjectAltName=IP:127.0.0.1"], cwd=tmp_path, check=True, capture_output=True)
    cfg = BridgeConfig(port=0, tls_cert=str(tmp_path / "cert.pem"), tls_key=str(tmp_path / "key.pem"))
    bridge = FoxgloveBridge()
    server = start_server(cfg, bridge.context)
    try:
        trust = ssl.create_default_context(cafile=cfg.tls_cert)
        url = f"wss://127.0.0.1:{server.port}"
        with connect(url, subprotocols=SUBPROTOCOLS, ssl=trust, open_timeout=10.0) as ws:
            assert json.loads(ws.recv(timeout=10.0))["op"] == "serverInfo"
    finally:
        server.stop()


# ---- the command line: refusals before anything is served --------------------------------------
def bridge_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.record.bridge", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=60)


def test_a_non_loopback_host_needs_allow_remote_and_tls():
    out = bridge_cli("--host", "0.0.0.0", "--port", str(free_loopback_port()))
    assert out.returncode == 2, out
    assert "--host 0.0.0.0 is not a loopback address" in out.stderr and "--allow-remote" in out.stderr
    assert "Traceback" not in out.stderr

    from services.record.bridge import bind_error

    assert "--tls-cert FILE and --tls-key FILE" in bind_error("0.0.0.0", True, None, None)
    assert bind_error("192.168.1.5", False, "c.pem", "k.pem").startswith("--host 192.168.1.5 is not a loopback")
    assert bind_error("robot.example", True, None, None)  # a name may resolve anywhere
    assert bind_error("127.0.0.1", False, "c.pem", None) == "--tls-cert and --tls-key go together"
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert bind_error(host, False, None, None) is None
    assert bind_error("0.0.0.0", True, "c.pem", "k.pem") is None  # the whole opt-in


def test_a_port_in_use_is_a_clear_error():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        # no router: the server starts first, so a taken port fails before the bus is touched
        out = bridge_cli("--port", str(port), "--connect", f"tcp/127.0.0.1:{free_loopback_port()}")
    assert out.returncode == 1, out
    assert f"cannot serve on ws://127.0.0.1:{port}" in out.stderr and "in use" in out.stderr
    assert "Traceback" not in out.stderr
