"""Random and mutated msgpack payloads for the bus fuzz tests (seeded, reproducible).

A mutation starts from a valid message of the key's type and breaks it at one of two
levels, picked at random:

- bytes: flip, insert, delete or truncate bytes of the packed payload, or random bytes;
- structure: replace a field's value with a hostile one (NaN, inf, huge ints, wrong
  types, oversized lists and strings, nested containers), drop a field, add one,
  or change the schema version or the type tag.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import msgpack
import numpy as np

from services.common import msgs
from services.common.msgs import (
    Cancel,
    CmdVel,
    Collision,
    Control,
    EStop,
    Goal,
    Imu,
    ModeMsg,
    Obstacles,
    Odom,
    Reset,
    Scan,
    ScanPoints,
    Waypoint,
    WheelCmd,
    WheelState,
)

SEEDS: dict[str, msgs.Message] = {
    "wheel_cmd": WheelCmd(1.0, [0.0] * 4, [0.1] * 4, "SM", "policy", 1.0),
    "reset": Reset(1.0, "S1", 1, 7),
    "cmd_vel": CmdVel(1.0, 0.1, 0.0, 0.0, "policy", 1.0),
    "teleop": CmdVel(1.0, 0.1, 0.0, 0.0, "teleop"),
    "control": Control(1.0, "auto"),
    "wheel_state": WheelState(1.0, [0.0] * 4, [0.0] * 4),
    "estop": EStop(1.0, False, "fuzz"),
    "goal": Goal(1.0, 4.5, 17.0, 3),
    "cancel": Cancel(1.0, 0),
    "odom": Odom(1.0, 8.5, 16.8, 0.0, 0.0, 0.0, 0.0),
    "collision": Collision(1.0, "pillar_0"),
    "obstacles": Obstacles(1.0, [(10.5, 17.0, 0.3)], [(6.0, 3.6, 7.0, 1.0, 0.0)]),
    "scan": Scan(1.0, [0.5] * 36, 10.0, 2.0),
    "points": ScanPoints(1.0, [(2.0, 0.0), (2.0, 0.5)]),
    "imu": Imu(1.0, 0.0, 0.0, 0.0),
    "waypoint": Waypoint(1.0, 5.0, 17.0, 1),
    "mode": ModeMsg(1.0, "OM", {"SM": 0.2, "OM": 0.7, "LM": 0.1, "RM": 0.0}, 0.3, 0.5, (0.2, 0.1, 0.0)),
}

HOSTILE: list[object] = [
    math.nan, math.inf, -math.inf, 1e308, -1e308, -1.0, 0, -1, 2**63 - 1, -(2**63), 2**64 - 1, True, False, None,
    "", "x" * 5000, "\x00\udcff".encode("utf-8", "surrogatepass").decode("utf-8", "replace"), b"\x00\x01", [],
    {}, [math.nan] * 4, [1e9] * 4, [0.0] * 3, [0.0] * 37, [[0.0, 0.0]] * 5000, {"a": 1}, [[[[]]]], "SM", "teleop",
    "policy", "watchdog", 7.5, -7.5, 3.2, "S2", 65, 0.5,
]


def _mutate_bytes(raw: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(raw)
    op = int(rng.integers(5))
    if op == 0 and b:  # flip some bits
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[int(i)] ^= 1 << int(rng.integers(8))
    elif op == 1:  # insert bytes
        at = int(rng.integers(0, len(b) + 1))
        b[at:at] = rng.integers(0, 256, size=int(rng.integers(1, 8)), dtype=np.uint8).tobytes()
    elif op == 2 and b:  # delete a run
        at = int(rng.integers(0, len(b)))
        del b[at: at + int(rng.integers(1, 8))]
    elif op == 3:  # truncate
        b = b[: int(rng.integers(0, max(len(b), 1)))]
    else:  # random bytes
        b = bytearray(rng.integers(0, 256, size=int(rng.integers(0, 64)), dtype=np.uint8).tobytes())
    return bytes(b)


def _mutate_fields(wire: dict, rng: np.random.Generator) -> bytes:
    w = dict(wire)
    names = [k for k in w if k not in ("v", "type")]
    op = int(rng.integers(6))
    if op <= 2:  # a hostile value in a field (most of the time)
        w[names[int(rng.integers(len(names)))]] = HOSTILE[int(rng.integers(len(HOSTILE)))]
    elif op == 3:
        del w[names[int(rng.integers(len(names)))]]
    elif op == 4:
        w["extra"] = HOSTILE[int(rng.integers(len(HOSTILE)))]
    else:
        key = "v" if rng.random() < 0.5 else "type"
        w[key] = HOSTILE[int(rng.integers(len(HOSTILE)))]
    try:
        return msgpack.packb(w, use_bin_type=True)
    except (ValueError, OverflowError, TypeError):
        return msgpack.packb({"v": msgs.SCHEMA_VERSION, "type": wire["type"]})


def payloads(topic: str, n: int, seed: int = 0) -> Iterator[bytes]:
    """``n`` fuzzed payloads for ``topic``: half byte-level, half structure-level mutations."""
    rng = np.random.default_rng([seed, sum(map(ord, topic))])
    seed_msg = SEEDS[topic]
    raw = msgs.encode(seed_msg)
    wire = seed_msg.to_wire()
    wire = {k: list(v) if isinstance(v, tuple) else v for k, v in wire.items()}
    for _ in range(n):
        yield _mutate_bytes(raw, rng) if rng.random() < 0.5 else _mutate_fields(wire, rng)
