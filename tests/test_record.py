"""Recording, replay and inspection (services/record): MCAP files a kill -9 cannot spoil,
a replay that shows the past and never drives, counts that agree with the services'."""

from __future__ import annotations

import json
import re
import signal
import sys
import threading
import time

import jsonschema
import pytest

from services.common import msgs
from services.common.msgs.jsonschema import json_schema
from services.record import inspect, replay
from services.record.log import LogError, LogInfo, McapLog, bus_records, read_log
from tests.conftest import free_loopback_port, wait_for, wait_listening
from tests.fuzz_corpus import SEEDS

ROBOT_KEYS = {name: msgs.key("0", name) for name in msgs.ROBOT_TOPICS}
KEYS = {**ROBOT_KEYS, "obstacles": msgs.WORLD_OBSTACLES, "reset": msgs.WORLD_RESET}


def odom(t: float, x: float = 1.0) -> msgs.Odom:
    return msgs.Odom(t, x, 2.0, 0.5, 0.2, 0.0, 0.1)


def write(path, items) -> McapLog:
    """A recording of (key, message, receive time [s]) written through the recorder's writer."""
    with McapLog(path) as log:
        for key_expr, msg, t in items:
            assert log.write(key_expr, msgs.encode(msg), int(t * 1e9))
    return log


# ---- the schemas and the file ---------------------------------------------------------------
@pytest.mark.parametrize("topic", sorted(SEEDS))
def test_every_message_validates_against_its_json_schema(topic):
    msg = SEEDS[topic]
    wire = json.loads(json.dumps(msg.to_wire()))
    jsonschema.validate(wire, json_schema(type(msg)))
    wire["bogus"] = 1
    with pytest.raises(jsonschema.ValidationError):  # the schema says what decode accepts, not more
        jsonschema.validate(wire, json_schema(type(msg)))


def test_the_schema_carries_the_ranges():
    scan = json.loads(json.dumps(SEEDS["scan"].to_wire()))
    scan["ranges"][3] = 1.5  # normalised ranges are in [0, 1]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(scan, json_schema(msgs.Scan))
    scan["ranges"] = scan["ranges"][:35]  # 36 sectors exactly
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(scan, json_schema(msgs.Scan))


def test_a_recording_reads_back_message_for_message(tmp_path):
    items = [(KEYS[t], m, 1.0 + 0.01 * i) for i, (t, m) in enumerate(sorted(SEEDS.items()))]
    items.append((ROBOT_KEYS["path"], msgs.Path(2.0, ((0.0, 0.0), (1.0, 0.5)), 1.12), 2.0))
    log = write(tmp_path / "a.mcap", items)
    assert sum(log.written.values()) == len(items)
    info = LogInfo(tmp_path / "a.mcap")
    records = [r for r in read_log(tmp_path / "a.mcap", info) if r.is_bus]
    assert info.complete and not info.truncated and info.profile == "swervenav"
    assert [(r.topic, r.message(), r.log_time) for r in records] == [(k, m, int(t * 1e9)) for k, m, t in items]
    assert all(r.publish_time == int(m.stamp * 1e9) for r, (_, m, _) in zip(records, items))
    views = {r.topic: r.schema for r in read_log(tmp_path / "a.mcap") if not r.is_bus}
    assert views["/tf"] == "foxglove.FrameTransform" and views["/0/points"] == "foxglove.PointCloud"
    assert views["/0/mode"] == "swervenav.ModeView" and views["/0/path"] == "foxglove.PosesInFrame"


def test_bad_payloads_are_dropped_and_counted_never_written(tmp_path):
    with McapLog(tmp_path / "b.mcap") as log:
        assert not log.write(ROBOT_KEYS["odom"], b"\xc1garbage")
        assert not log.write(ROBOT_KEYS["odom"], msgs.encode(SEEDS["scan"]))  # a scan on the odom key
        assert not log.write("swervenav/0/status/sim", msgs.encode(odom(1.0)))  # not a message key
        assert log.write(ROBOT_KEYS["odom"], msgs.encode(odom(1.0)))
    assert log.drops.snapshot() == {"garbage": 1, "kind": 1, "key": 1}
    assert [r.topic for r in bus_records(tmp_path / "b.mcap")] == [ROBOT_KEYS["odom"]]


def test_valid_messages_beyond_foxglove_ranges_are_still_recorded(tmp_path):
    """Foxglove holds uint32 seconds and float32 points; a valid message beyond them is clamped in its view."""
    with McapLog(tmp_path / "x.mcap") as log:
        assert log.write(ROBOT_KEYS["odom"], msgs.encode(odom(2.0**33)))
        assert log.write(ROBOT_KEYS["points"], msgs.encode(msgs.ScanPoints(1.0, ((1e39, -1e39),))))
    assert [r.message().stamp for r in bus_records(tmp_path / "x.mcap")] == [2.0**33, 1.0]


def test_a_file_cut_anywhere_yields_its_whole_chunks(tmp_path):
    path = tmp_path / "c.mcap"
    log = McapLog(path, flush_s=1e9)
    for i in range(300):
        log.write(ROBOT_KEYS["odom"], msgs.encode(odom(0.01 * i)), i)
        if i % 100 == 99:
            log.maybe_flush(now=float("inf"))  # a chunk every 100 messages
    log.close()
    data = path.read_bytes()
    for cut in (len(data) - 10, len(data) * 2 // 3, len(data) // 2, 200):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        info = LogInfo(part)
        got = [r.message().stamp for r in read_log(part, info) if r.is_bus]
        assert not info.complete and info.truncated
        assert got == [pytest.approx(0.01 * i) for i in range(len(got))]  # a prefix, in order
        assert len(got) % 100 == 0  # whole chunks only
    assert len([r for r in read_log(tmp_path / f"cut{len(data) // 2}.mcap") if r.is_bus]) >= 100


@pytest.mark.parametrize("content, message", [(b"", "not an MCAP file"), (b"PK\x03\x04zip", "not an MCAP file"),
                                              (b"\x89MCAP0\r\n" + b"\xff" * 64, None)])
def test_a_foreign_or_damaged_file_gets_a_clear_error(tmp_path, capsys, content, message):
    path = tmp_path / "f.mcap"
    path.write_bytes(content)
    from services.cli import main

    if message:
        with pytest.raises(LogError, match=message):
            list(read_log(path))
        assert main(["inspect", str(path)]) == 2
        assert main(["replay", str(path)]) == 2
        assert message in capsys.readouterr().err
    else:  # MCAP magic, then garbage: nothing readable, said so
        info = LogInfo(path)
        assert list(read_log(path, info)) == [] and info.truncated
        assert main(["replay", str(path)]) == 2
        assert "nothing to replay" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_inspect_summarises_keys_gaps_modes_and_collisions(tmp_path, capsys):
    mem = {"SM": 1.0, "OM": 0.0, "LM": 0.0, "RM": 0.0}
    items = [(ROBOT_KEYS["odom"], odom(0.1 * i, x=0.1 * i), 0.1 * i) for i in range(20)]
    items += [(ROBOT_KEYS["mode"], msgs.ModeMsg(0.1 * i, m, mem), 0.1 * i + 0.01)
              for i, m in enumerate(["SM", "SM", "OM", "OM", "RM", "SM"])]
    items += [(ROBOT_KEYS["collision"], msgs.Collision(1.5, "cart_0", struck=True), 1.5)]
    items += [(ROBOT_KEYS["odom"], odom(5.0, x=1.9), 5.0)]  # a 3.1 s gap
    write(tmp_path / "i.mcap", sorted(items, key=lambda it: it[2]))
    summary, _ = inspect.summarise(tmp_path / "i.mcap")
    s = summary.keys[ROBOT_KEYS["odom"]]
    assert s.count == 21 and s.max_gap_s == pytest.approx(3.1) and summary.duration_s == pytest.approx(5.0)
    r = summary.robots["0"]
    assert r.mode_switches == 3 and r.modes == {"SM": 3, "OM": 2, "RM": 1}
    assert r.collisions == [{"t": 1.5, "other": "cart_0", "struck": True}] and r.distance_m == pytest.approx(1.9)
    from services.cli import main

    assert main(["inspect", str(tmp_path / "i.mcap"), "--plot", str(tmp_path / "t.png")]) == 0
    out = capsys.readouterr().out
    assert "3 mode switches" in out and "cart_0 (struck)" in out and (tmp_path / "t.png").stat().st_size > 10_000
    assert main(["inspect", str(tmp_path / "i.mcap"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["robots"]["0"]["mode_switches"] == 3


# ---- replay --------------------------------------------------------------------------------------
def test_replay_plans_in_time_order_and_never_sends_a_command(tmp_path):
    items = [(ROBOT_KEYS["odom"], odom(0.1 * i), 10.0 + 0.1 * i) for i in range(10)]
    items += [(ROBOT_KEYS[t], SEEDS[t], 10.55) for t in sorted(replay.NEVER_REPLAYED - {"reset"})]
    items += [(msgs.WORLD_RESET, SEEDS["reset"], 10.55)]
    write(tmp_path / "r.mcap", items)
    p = replay.plan(bus_records(tmp_path / "r.mcap"), rate=2.0, start=0.3)
    assert [k for _, k, _ in p.items] == [ROBOT_KEYS["odom"]] * 7  # from 0.3 s on, reports only
    assert [d for d, _, _ in p.items] == pytest.approx([0.05 * i for i in range(7)])
    assert p.skipped == {"command": len(replay.NEVER_REPLAYED)} and p.robots == ["0"]


@pytest.fixture
def router(processes):
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    processes.start("router", [sys.executable, "-m", "services.common.router", "--listen", endpoint])
    wait_listening(endpoint)
    return endpoint


def test_replay_reproduces_order_and_spacing_on_a_real_bus(tmp_path, router, processes):
    from services.common.bus import open_session

    n, dt = 30, 0.05
    write(tmp_path / "s.mcap", [(ROBOT_KEYS["odom"], odom(100.0 + dt * i, x=0.1 * i), 50.0 + dt * i)
                                for i in range(n)])
    got: list[tuple[float, float]] = []
    with open_session(connect=(router,)) as session:
        sub = session.declare_subscriber(ROBOT_KEYS["odom"], lambda s: got.append(
            (time.monotonic(), msgs.decode(msgs.Odom, s.payload.to_bytes()).x)))
        token_seen = threading.Event()
        tok_sub = session.liveliness().declare_subscriber(msgs.alive_key("replay", "0"),
                                                          lambda s: token_seen.set())
        proc = processes.start("replay", [sys.executable, "-m", "services.cli", "replay", str(tmp_path / "s.mcap"),
                                          "--rate", "0.5", "--connect", router])
        assert proc.wait(30) == 0, processes.log(proc)
        time.sleep(0.3)
        sub.undeclare()
        tok_sub.undeclare()
    assert token_seen.is_set()  # the dashboard's REPLAY mark
    assert [x for _, x in got] == pytest.approx([0.1 * i for i in range(n)])  # every message, in order
    gaps = [b - a for (a, _), (b, _) in zip(got, got[1:])]
    span = got[-1][0] - got[0][0]
    assert span == pytest.approx((n - 1) * dt / 0.5, rel=0.1)  # at half speed
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(dt / 0.5, abs=0.03)


def test_replay_is_refused_where_the_robot_is_live_unless_forced(tmp_path, router, capsys):
    from services.cli import main
    from services.common.bus import open_session

    write(tmp_path / "l.mcap", [(ROBOT_KEYS["odom"], odom(0.1 * i), 0.1 * i) for i in range(3)])
    with open_session(connect=(router,)) as session:
        token = session.liveliness().declare_token(msgs.alive_key("sim", "0"))  # a live sim of robot 0
        time.sleep(0.3)
        assert main(["replay", str(tmp_path / "l.mcap"), "--connect", router]) == 2
        assert "robot 0: sim" in capsys.readouterr().err
        assert main(["replay", str(tmp_path / "l.mcap"), "--connect", router, "--force", "--rate", "10"]) == 0
        token.undeclare()


def test_the_dashboard_refuses_commands_to_a_replayed_robot():
    from tests.test_api import core
    from dashboard.control import CommandError

    fleet, control = core()
    fleet.liveliness(msgs.alive_key("replay", "0"), True)
    assert fleet.robot_snapshot("0", 0.0)["replay"] and not fleet.robot_snapshot("1", 0.0)["replay"]
    for command in (lambda: control.goal("0", 3.0, 1.8, 0.0, 1.0), lambda: control.cancel("0", 0.0, 1.0),
                    lambda: control.teleop("0", 0.1, 0.0, 0.0, 0.0, 1.0), lambda: control.release("0", 0.0, 1.0),
                    lambda: control.set_control("0", "teleop", 0.0, 1.0)):
        with pytest.raises(CommandError, match="is a replay") as err:
            command()
        assert err.value.status == 409
    assert control.estop("0", 0.0, 1.0)  # stopping is never refused
    assert control.goal("1", 3.0, 1.8, 0.0, 1.0)  # the live robot beside it
    fleet.liveliness(msgs.alive_key("replay", "0"), False)  # the replay ended
    assert control.release("0", 0.0, 1.0)


# ---- the recorder process ------------------------------------------------------------------------
def test_a_kill_9_leaves_a_readable_file_that_lost_at_most_the_open_chunk(tmp_path, router, processes):
    from services.common.bus import open_session

    out = tmp_path / "k.mcap"
    rec = processes.start("record", [sys.executable, "-m", "services.record", "--out", str(out), "--flush", "0.5",
                                     "--connect", router])
    with open_session(connect=(router,)) as session:
        wait_for(lambda: any(True for _ in session.liveliness().get(msgs.alive_key("recorder", "all"),
                                                                   timeout=0.5)), 30.0, "the recorder")
        pub = session.declare_publisher(ROBOT_KEYS["odom"])
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 3.0:  # 100 Hz for 3 s
            pub.put(msgs.encode(odom(0.01 * sent)))
            sent += 1
            time.sleep(0.01)
        rec.send_signal(signal.SIGKILL)
        rec.wait(5)
    info = LogInfo(out)
    got = [r.message().stamp for r in read_log(out, info) if r.is_bus]
    assert not info.complete  # no summary: killed
    assert got == [pytest.approx(0.01 * i) for i in range(len(got))]  # a prefix, in order
    rate = sent / 3.0
    assert len(got) >= sent - rate * 1.5, f"{len(got)} of {sent} read back"  # flush 0.5 s, with slack for load


@pytest.mark.slow
def test_up_record_keeps_what_every_service_published(tmp_path, processes):
    """`swervenav up --record DIR` for a DWA run: the file holds, key by key, what the
    services counted as published (their final counters, printed when they stop)."""
    from tests.test_launcher import up_argv

    port = free_loopback_port()
    up = processes.start("up", up_argv(port, tmp_path / "run", "--rate", "2", "--task", "0", "--timeout", "12",
                                       "--record", str(tmp_path / "rec")))
    up.wait(120)
    text = processes.log(up)
    files = list((tmp_path / "rec").glob("swervenav-*.mcap"))
    assert len(files) == 1, text[-3000:]
    summary, _ = inspect.summarise(files[0])
    assert summary.complete and not summary.truncated
    published: dict[str, int] = {}
    for counters in re.findall(r"stopped: (\{.*\})", text):
        for name, n in json.loads(counters.replace("'", '"')).items():
            if name.startswith("published."):
                published[name.split(".", 1)[1]] = published.get(name.split(".", 1)[1], 0) + n
    assert {"odom", "scan", "mode", "wheel_cmd", "cmd_vel", "waypoint"} <= set(published), text[-3000:]
    for topic, n in published.items():
        key = msgs.WORLD_OBSTACLES if topic == "obstacles" else ROBOT_KEYS[topic]
        got = summary.keys[key].count
        extra = 1 if topic == "wheel_cmd" else 0  # the fuzzy service's last protective stop, sent after counting
        assert n <= got <= n + extra, f"{topic}: the services published {n}, the file holds {got}"
