"""Wire messages and keys (services/common/msgs/): round trips, rejection, fuzzing."""

from __future__ import annotations

import dataclasses
import math
import threading
import typing

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.common import msgs
from services.common.kinematics import MODE_NAMES
from services.common.msgs import BadMessage, Limits, decode, decode_any, encode
from services.common.robot import default_robot

LIMITS = Limits.from_robot(default_robot())
MEMBERSHIPS = {"SM": 0.1, "OM": 0.0, "LM": 0.25, "RM": 1.0}

SAMPLES: list[msgs.Message] = [
    msgs.Scan(1.0, [0.5] * 36, 8.0, 0.42),
    msgs.Odom(2.5, 1.0, -2.0, math.pi, 0.3, 0.0, -0.1),
    msgs.Imu(0.0, 0.1, -0.2, 0.05),
    msgs.Goal(3.0, 4.0, 5.0, 7),
    msgs.Path(3.0, [(0.0, 0.0), (1.0, 0.5), (2.0, 1.0)], 2.236),
    msgs.Path(3.0, [], 0.0),
    msgs.Waypoint(3.1, 1.0, 0.5, 1),
    msgs.CmdVel(4.0, 0.5, 0.0, 0.1),
    msgs.CmdVel(4.0, 0.0, 0.2, 0.0, "teleop"),
    msgs.Control(4.0, "teleop"),
    msgs.WheelCmd(5.0, [0.1, -0.1, 0.2, -0.2], [0.5, 0.5, 0.4, 0.4], "SM", "policy"),
    msgs.WheelCmd(5.0, [0.0] * 4, [0.0] * 4, "RM", "watchdog"),
    msgs.WheelState(5.0, [math.pi / 2] * 4, [0.3] * 4),
    msgs.ModeMsg(6.0, "LM", MEMBERSHIPS),
    msgs.Collision(7.0, "wall"),
    msgs.Status(8.0, "fuzzy", "running", {"received.cmd_vel": 3, "dropped": 0}, "ok",
                {"deadline_ms": 300.0, "robot_id": "0", "inbox_size": 256, "debug": False}),
    msgs.Obstacles(9.0, [(1.0, 2.0, 0.5)], [(0.0, 3.0, 1.0, 0.5, 0.3)]),
    msgs.EStop(10.0, True, "operator"),
    msgs.Cancel(10.5, 7),
    msgs.Reset(11.0, "S2", 2, 1),
    msgs.ScanPoints(12.0, [(1.5, -0.25), (0.0, 2.0)]),
    msgs.Progress(12.5, 3, "active", 4.2, 3.9, 1, "replanned: stuck"),
]
MODE_STATE = msgs.ModeMsg(6.0, "OM", MEMBERSHIPS, 0.25, 0.5, (0.4, -0.2, 0.1))  # with the fuzzy layer's state
SAMPLES.append(MODE_STATE)


def wire(msg: msgs.Message, **changes) -> dict:
    out = msgpack.unpackb(encode(msg))
    out.update(changes)
    return out


def reason(payload: bytes, cls: type = msgs.CmdVel, limits: Limits | None = None) -> str:
    with pytest.raises(BadMessage) as info:
        decode(cls, payload, limits=limits)
    return info.value.reason


# ---- round trips ---------------------------------------------------------------------
def test_every_message_has_a_sample():
    assert {type(m) for m in SAMPLES} == set(msgs.MESSAGES.values())


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.TYPE)
def test_round_trip(msg):
    payload = encode(msg)
    assert decode(type(msg), payload) == msg
    assert decode(type(msg), payload, limits=LIMITS) == msg
    assert decode_any(payload) == msg
    assert decode(type(msg), bytearray(payload)) == msg
    on_wire = msgpack.unpackb(payload)
    assert on_wire["v"] == msgs.SCHEMA_VERSION and on_wire["type"] == msg.TYPE
    assert set(on_wire) == {"v", "type"} | {f.name for f in dataclasses.fields(msg)}


@pytest.mark.parametrize("cls", list(msgs.MESSAGES.values()), ids=lambda c: c.TYPE)
def test_annotations_resolve_and_messages_are_frozen(cls):
    hints = typing.get_type_hints(cls)
    assert all(f.name in hints for f in dataclasses.fields(cls))
    sample = next(m for m in SAMPLES if type(m) is cls)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sample.stamp = 0.0  # type: ignore[misc]


def test_construction_normalises_numpy_and_ints():
    cmd = msgs.WheelCmd(np.float64(1.0), np.zeros(4), np.array([1, 2, 3, 4]), "OM")
    assert cmd.steer == (0.0,) * 4 and cmd.speed == (1.0, 2.0, 3.0, 4.0)
    assert all(type(v) is float for v in cmd.speed) and type(cmd.stamp) is float
    assert decode(msgs.WheelCmd, encode(cmd)) == cmd
    assert msgs.Goal(1, 2, 3, np.int64(4)).id == 4
    status = msgs.Status(0.0, "x", "running", {"n": np.int64(2)}, "", {"a": np.float32(0.5), "b": np.int32(3)})
    assert status.params == {"a": 0.5, "b": 3} and type(status.params["b"]) is int


def test_mode_names_match_kinematics():
    assert msgs.MODE_NAMES == MODE_NAMES


# ---- rejection -----------------------------------------------------------------------
CMD = msgs.CmdVel(1.0, 0.1, 0.0, 0.1)


@pytest.mark.parametrize("version", [None, 0, 1, 3, "2", 2.0, True])
def test_rejects_wrong_or_missing_version(version):
    w = wire(CMD)
    if version is None:
        del w["v"]
    else:
        w["v"] = version
    assert reason(msgpack.packb(w)) == "version"


def test_rejects_another_message_type():
    assert reason(encode(msgs.Odom(0, 0, 0, 0, 0, 0, 0))) == "kind"
    with pytest.raises(BadMessage, match="unknown message type"):
        decode_any(msgpack.packb(wire(CMD, type="nope")))


def test_rejects_missing_and_extra_fields():
    w = wire(CMD)
    del w["wz"]
    assert reason(msgpack.packb(w)) == "fields"
    assert reason(msgpack.packb(wire(CMD, extra=1))) == "fields"
    assert reason(msgpack.packb({**wire(CMD), b"vx": 1.0})) == "fields"


@pytest.mark.parametrize("field,value", [
    ("vx", "fast"), ("vx", True), ("vx", None), ("vx", [1.0]), ("vx", b"\x00"), ("stamp", {}),
    ("source", 1),
])
def test_rejects_wrong_types(field, value):
    assert reason(msgpack.packb(wire(CMD, **{field: value}))) in ("type", "range")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_rejects_nonfinite_floats(value):
    assert reason(msgpack.packb(wire(CMD, vy=value))) == "nonfinite"
    scan = wire(SAMPLES[0])
    scan["ranges"][7] = value
    assert reason(msgpack.packb(scan), msgs.Scan) == "nonfinite"
    with pytest.raises(BadMessage):
        msgs.CmdVel(0.0, value, 0.0, 0.0)  # construction validates too


def test_rejects_out_of_range_and_wrong_lengths():
    scan = SAMPLES[0]
    assert reason(msgpack.packb(wire(scan, ranges=[0.5] * 35)), msgs.Scan) == "length"
    assert reason(msgpack.packb(wire(scan, ranges=[1.5] + [0.5] * 35)), msgs.Scan) == "range"
    assert reason(msgpack.packb(wire(scan, min_clearance=-0.1)), msgs.Scan) == "range"
    wheel = SAMPLES[10]
    assert reason(msgpack.packb(wire(wheel, speed=[0.0] * 3)), msgs.WheelCmd) == "length"
    assert reason(msgpack.packb(wire(wheel, steer=[0.0, 0.0, 0.0, 4.0])), msgs.WheelCmd) == "range"
    assert reason(msgpack.packb(wire(wheel, mode="XM")), msgs.WheelCmd) == "range"
    assert reason(msgpack.packb(wire(CMD, stamp=-1.0))) == "range"
    assert reason(msgpack.packb(wire(CMD, source="joystick"))) == "range"
    assert reason(msgpack.packb(wire(SAMPLES[1], yaw=4.0)), msgs.Odom) == "range"
    assert reason(msgpack.packb(wire(SAMPLES[3], id=-1)), msgs.Goal) == "range"
    assert reason(msgpack.packb(wire(SAMPLES[3], id=2**64 - 1)), msgs.Goal) == "range"
    assert reason(msgpack.packb(wire(SAMPLES[3], id=1.0)), msgs.Goal) == "type"
    mode = SAMPLES[13]
    assert reason(msgpack.packb(wire(mode, memberships={"SM": 1.0})), msgs.ModeMsg) == "fields"
    assert reason(msgpack.packb(wire(mode, memberships={**MEMBERSHIPS, "SM": 1.5})), msgs.ModeMsg) == "range"
    status = SAMPLES[15]
    assert reason(msgpack.packb(wire(status, counters={"x": -1})), msgs.Status) == "range"
    assert reason(msgpack.packb(wire(status, params={"x": [1]})), msgs.Status) == "type"
    assert reason(msgpack.packb(wire(status, service="a/b")), msgs.Status) == "range"
    assert reason(msgpack.packb(wire(SAMPLES[14], other="")), msgs.Collision) == "range"
    obstacles = SAMPLES[16]
    assert reason(msgpack.packb(wire(obstacles, circles=[[0.0, 0.0, 0.0]])), msgs.Obstacles) == "range"
    assert reason(msgpack.packb(wire(obstacles, boxes=[[0.0, 0.0, 1.0]])), msgs.Obstacles) == "length"
    # far-off coordinates overflow the planner's grid maths (found by the fuzzer: 1e308)
    assert reason(msgpack.packb(wire(obstacles, circles=[[1e308, 0.0, 0.5]])), msgs.Obstacles) == "range"
    assert reason(msgpack.packb(wire(obstacles, boxes=[[0.0, -2e4, 1.0, 1.0, 0.0]])), msgs.Obstacles) == "range"


def test_a_mode_message_without_its_optional_fields_decodes_with_their_defaults():
    """dwell_left, min_dwell and command came later: an older fuzzy service leaves them out."""
    new = MODE_STATE
    old = wire(new)
    for name in ("dwell_left", "min_dwell", "command"):
        del old[name]
    got = decode(msgs.ModeMsg, msgpack.packb(old), limits=LIMITS)
    assert got == msgs.ModeMsg(6.0, "OM", MEMBERSHIPS)
    assert (got.dwell_left, got.min_dwell, got.command) == (0.0, 0.0, (0.0, 0.0, 0.0))
    del old["memberships"]  # a required field stays required
    assert reason(msgpack.packb(old), msgs.ModeMsg) == "fields"
    assert reason(msgpack.packb(wire(new, command=[0.1, 0.0])), msgs.ModeMsg) == "length"
    assert reason(msgpack.packb(wire(new, dwell_left=-0.1)), msgs.ModeMsg) == "range"
    assert reason(msgpack.packb(wire(new, min_dwell=math.inf)), msgs.ModeMsg) == "nonfinite"
    fast = wire(new, command=[0.0, 0.0, -LIMITS.wz_max * 2])
    assert decode(msgs.ModeMsg, msgpack.packb(fast)).command[2] == -LIMITS.wz_max * 2  # robot independent
    assert reason(msgpack.packb(fast), msgs.ModeMsg, LIMITS) == "range"
    with pytest.raises(TypeError, match="needs a default"):
        msgs.spec(optional=True)


def test_robot_limits_apply_with_a_tolerance():
    r = default_robot()
    inside = msgs.CmdVel(0.0, r.vx_max * 1.4, 0.0, 0.0)
    beyond = msgs.CmdVel(0.0, 0.0, r.vy_max * 1.6, 0.0)
    assert decode(msgs.CmdVel, encode(inside), limits=LIMITS) == inside
    assert decode(msgs.CmdVel, encode(beyond)) == beyond  # no limits: robot independent only
    assert reason(encode(beyond), limits=LIMITS) == "range"
    wz = msgs.CmdVel(0.0, 0.0, 0.0, -r.wz_max * 2)
    assert reason(encode(wz), limits=LIMITS) == "range"
    fast = msgs.WheelCmd(0.0, [0.0] * 4, [r.wheel_speed_max * 2] * 4, "SM")
    assert reason(encode(fast), msgs.WheelCmd, LIMITS) == "range"
    steer = msgs.WheelState(0.0, [0.0, 0.0, 0.0, 2.0], [0.0] * 4)  # beyond the 90 deg joint
    assert reason(encode(steer), msgs.WheelState, LIMITS) == "range"


@pytest.mark.parametrize("payload", [
    b"", b"\x00", b"\xc1", b"\x91", b"\x81\xa1v", b"not msgpack at all", msgpack.packb([1, 2, 3]),
    msgpack.packb(None), msgpack.packb({1: 2}), encode(CMD) + b"\x00", encode(CMD)[:-3],
    msgpack.packb(msgpack.ExtType(5, b"x")), b"\xdd\xff\xff\xff\xff",
])
def test_rejects_garbage_bytes(payload):
    assert reason(payload) in ("garbage", "version")


def test_rejects_non_bytes_and_huge_payloads():
    assert reason("a string") == "garbage"  # type: ignore[arg-type]
    assert reason(b"\x00" * (msgs.MAX_PAYLOAD + 1)) == "too_large"
    assert decode(msgs.CmdVel, memoryview(encode(CMD))) == CMD


# ---- fuzzing: decode raises BadMessage and nothing else --------------------------------
_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=8))
_objects = st.recursive(
    _scalars,
    lambda kids: st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=8), kids, max_size=6),
    max_leaves=20,
)
_FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _decode_or_bad(cls, payload) -> None:
    try:
        msg = decode(cls, payload, limits=LIMITS)
    except BadMessage as exc:
        assert exc.reason in BadMessage.REASONS
        return
    assert decode(cls, encode(msg)) == msg  # whatever is accepted is a valid message


@_FUZZ
@given(payload=st.binary(max_size=64), cls=st.sampled_from(list(msgs.MESSAGES.values())))
def test_fuzz_random_bytes(payload, cls):
    _decode_or_bad(cls, payload)


@_FUZZ
@given(obj=_objects, cls=st.sampled_from(list(msgs.MESSAGES.values())))
def test_fuzz_random_msgpack_objects(obj, cls):
    _decode_or_bad(cls, msgpack.packb(obj))


@_FUZZ
@given(sample=st.sampled_from(SAMPLES), data=st.data())
def test_fuzz_one_field_of_a_valid_message(sample, data):
    w = wire(sample)
    name = data.draw(st.sampled_from(sorted(w)))
    w[name] = data.draw(_objects)
    _decode_or_bad(type(sample), msgpack.packb(w))


# ---- keys ----------------------------------------------------------------------------
def test_keys():
    assert msgs.key("0", "cmd_vel") == "swervenav/0/cmd_vel"
    assert msgs.key("robot_2", "wheel_cmd") == "swervenav/robot_2/wheel_cmd"
    assert msgs.status_key("0", "fuzzy") == "swervenav/0/status/fuzzy"
    assert msgs.alive_key("fuzzy") == "swervenav/alive/fuzzy/*"
    assert msgs.alive_key("fuzzy", "3") == "swervenav/alive/fuzzy/3"
    assert msgs.WORLD_OBSTACLES == "swervenav/world/obstacles"
    for topic in ("scan", "odom", "imu", "goal", "path", "waypoint", "cmd_vel", "teleop", "control",
                  "wheel_cmd", "wheel_state", "mode", "collision"):
        assert msgs.key("0", topic) == f"swervenav/0/{topic}"
        assert msgs.message_of(topic) in msgs.MESSAGES.values()


@pytest.mark.parametrize("robot", ["", "a/b", "*", "**", "a b", "world", "alive", "$x", "x" * 65])
def test_bad_robot_ids_are_refused(robot):
    with pytest.raises(ValueError):
        msgs.key(robot, "odom")


def test_unknown_topics_are_refused():
    with pytest.raises(ValueError):
        msgs.key("0", "status")
    with pytest.raises(ValueError):
        msgs.key("0", "nope")
    with pytest.raises(ValueError):
        msgs.message_of("alive")


def test_docstring_table_lists_every_topic():
    doc = msgs.__doc__
    for t in msgs.TOPICS.values():
        pattern = t.pattern.format(robot="<robot>", service="<service>")
        assert pattern in doc, pattern
        if t.message is not None:
            assert t.message.__name__ in doc


def test_drop_counter_is_thread_safe():
    drops = msgs.DropCounter()

    def work():
        for _ in range(5000):
            drops.drop("garbage")
            drops.drop(BadMessage("range", "x"))

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert drops.snapshot() == {"garbage": 20000, "range": 20000}
    assert drops.total() == 40000 and drops.get("version") == 0
