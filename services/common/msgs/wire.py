"""The validation engine: messages on the wire, fields and their ranges.

A message is a frozen dataclass; on the wire it is a msgpack map of its fields plus
``v`` (the schema version, :data:`SCHEMA_VERSION`) and ``type`` (its :attr:`TYPE`).
:func:`encode` packs a message, :func:`decode` unpacks *and validates* one: anything
that is not exactly a message of the expected schema raises :class:`BadMessage`,
whose ``reason`` is one short word (``garbage``, ``too_large``, ``version``, ``kind``,
``fields``, ``type``, ``nonfinite``, ``range``, ``length``) that services count drops by
(:class:`DropCounter`). Construction validates the same way, so a producer cannot put
an invalid message on the bus.

Robot-dependent ranges (body twist and wheel limits) are checked when ``decode`` is
given :class:`Limits` (a robot's limits times a tolerance); the rest (finite floats,
normalised scan values, 4 wheels, 36 beams, wrapped angles, membership degrees in
[0, 1]) always.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Union

import msgpack

SCHEMA_VERSION = 2  # 2: cmd_vel and wheel_cmd carry ``origin`` (loop latency)
MAX_PAYLOAD = 1 << 20  # [bytes] larger payloads are rejected before unpacking
MAX_STR = 4096  # [chars]
MAX_MAP = 256  # entries in a counters / params map
DEFAULT_TOLERANCE = 1.5  # limits x this before a command counts as out of range


class BadMessage(ValueError):
    """A payload that is not a valid message; ``reason`` is one short word to count by."""

    REASONS = ("garbage", "too_large", "version", "kind", "fields", "type", "nonfinite", "range", "length")

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Robot-dependent ranges a decoded message must respect (the robot's limits x tolerance)."""

    vx_max: float  # [m/s]
    vy_max: float  # [m/s]
    wz_max: float  # [rad/s]
    wheel_speed_max: float  # [m/s]
    steer_range: float  # [rad] mechanical steering range, symmetric
    tolerance: float = DEFAULT_TOLERANCE  # factor on the speed limits

    @classmethod
    def from_robot(cls, robot: Any, tolerance: float = DEFAULT_TOLERANCE) -> "Limits":
        """Limits of a :class:`services.common.robot.RobotConfig`."""
        return cls(robot.vx_max, robot.vy_max, robot.wz_max, robot.wheel_speed_max,
                   robot.steer_range, tolerance)


# ---- field validation ----------------------------------------------------------------
def spec(lo: float | None = None, hi: float | None = None, *, length: int | None = None,
         max_len: int | None = None, keys: tuple[str, ...] | None = None,
         default: Any = dataclasses.MISSING, optional: bool = False) -> Any:
    """A message field with a range: ``lo``/``hi`` bound the value, or every element and
    map value; ``length`` is an exact list length, ``max_len`` a maximum; ``keys`` the
    exact key set of a map. A ``default`` only helps producers: on the wire every field
    is required, except an ``optional`` one (with a default): a field added to a message
    later, which a payload of an older producer leaves out and decodes as the default."""
    if optional and default is dataclasses.MISSING:
        raise TypeError("an optional message field needs a default")  # a schema bug
    return field(default=default, metadata={"lo": lo, "hi": hi, "length": length, "max_len": max_len,
                                            "keys": keys, "optional": optional})


def _bad_type(where: str, expected: str, value: Any) -> BadMessage:
    return BadMessage("type", f"{where}: expected {expected}, got {type(value).__name__}")


def _coerce(tp: Any, value: Any, where: str, meta: dict[str, Any]) -> Any:
    """Check ``value`` against annotation ``tp`` (and range ``meta``); return its canonical form."""
    origin = typing.get_origin(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _bad_type(where, "a number", value)
        value = float(value)
        if not math.isfinite(value):
            raise BadMessage("nonfinite", f"{where} = {value}")
        _check_range(value, where, meta)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _bad_type(where, "an integer", value)
        value = int(value)
        if not -(1 << 63) <= value < (1 << 63):
            raise BadMessage("range", f"{where} = {value} beyond 64-bit")
        _check_range(value, where, meta)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _bad_type(where, "a bool", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _bad_type(where, "a string", value)
        if len(value) > MAX_STR:
            raise BadMessage("length", f"{where}: string of {len(value)} chars > {MAX_STR}")
        return value
    if origin is Literal:
        allowed = typing.get_args(tp)
        if not isinstance(value, str) or value not in allowed:
            raise BadMessage("range", f"{where} = {value!r}, expected one of {allowed}")
        return value
    if origin is Union:
        # Scalar unions only (ParamValue): the value's kind picks the member, bool first.
        args = typing.get_args(tp)
        if isinstance(value, bool):
            member = bool
        elif isinstance(value, numbers.Integral):
            member = int
        elif isinstance(value, numbers.Real):
            member = float
        else:
            member = type(value)
        if member not in args:
            raise _bad_type(where, " | ".join(a.__name__ for a in args), value)
        return _coerce(member, value, where, {})
    if origin is tuple:
        if hasattr(value, "tolist") and not isinstance(value, (list, tuple)):
            value = value.tolist()  # numpy arrays from producers
        if not isinstance(value, (list, tuple)):
            raise _bad_type(where, "a list", value)
        args = typing.get_args(tp)
        n = len(value)
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = (args[0],) * n
            length, max_len = meta.get("length"), meta.get("max_len")
            if length is not None and n != length:
                raise BadMessage("length", f"{where}: {n} values, expected {length}")
            if max_len is not None and n > max_len:
                raise BadMessage("length", f"{where}: {n} values > {max_len}")
        else:
            elem_types = args
            if n != len(args):
                raise BadMessage("length", f"{where}: {n} values, expected {len(args)}")
        elem_meta = {"lo": meta.get("lo"), "hi": meta.get("hi")}
        fast = _fast_floats(args, value, elem_meta)
        if fast is None:
            fast = _fast_float_rows(args, value, elem_meta)
        if fast is not None:
            return fast
        return tuple(_coerce(t, v, f"{where}[{i}]", elem_meta) for i, (t, v) in enumerate(zip(elem_types, value)))
    if origin is dict:
        key_t, val_t = typing.get_args(tp)
        if not isinstance(value, dict):
            raise _bad_type(where, "a map", value)
        if len(value) > MAX_MAP:
            raise BadMessage("length", f"{where}: {len(value)} entries > {MAX_MAP}")
        keys = meta.get("keys")
        if keys is not None and set(value) != set(keys):
            raise BadMessage("fields", f"{where}: keys {sorted(map(str, value))}, expected {list(keys)}")
        elem_meta = {"lo": meta.get("lo"), "hi": meta.get("hi")}
        out = {}
        for k, v in value.items():
            k = _coerce(key_t, k, f"{where} key", {})
            out[k] = _coerce(val_t, v, f"{where}[{k!r}]", elem_meta)
        return out
    raise TypeError(f"unsupported message field type {tp!r} at {where}")  # a schema bug


def _fast_floats(args: tuple[Any, ...], value: list | tuple, meta: dict[str, Any]) -> tuple[float, ...] | None:
    """The success case of a float tuple without a call per element: every element a
    finite Python ``float`` within the range. None: take the element-wise path, which
    gives the same result or the precise error (scans and paths are mostly floats)."""
    if not all(t is float for t in args if t is not Ellipsis):
        return None
    if not all(type(v) is float for v in value) or not all(map(math.isfinite, value)):
        return None
    lo, hi = meta.get("lo"), meta.get("hi")
    if value and ((lo is not None and min(value) < lo) or (hi is not None and max(value) > hi)):
        return None
    return tuple(value)


def _fast_float_rows(args: tuple[Any, ...], value: list | tuple, meta: dict[str, Any]) -> tuple | None:
    """:func:`_fast_floats` for a variadic tuple of fixed-length float tuples (points)."""
    if len(args) != 2 or args[1] is not Ellipsis or typing.get_origin(args[0]) is not tuple:
        return None
    inner = typing.get_args(args[0])
    if Ellipsis in inner or not all(t is float for t in inner):
        return None
    k, rows = len(inner), []
    for v in value:
        if type(v) not in (list, tuple) or len(v) != k:
            return None
        row = _fast_floats(inner, v, meta)
        if row is None:
            return None
        rows.append(row)
    return tuple(rows)


def _check_range(value: float, where: str, meta: dict[str, Any]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise BadMessage("range", f"{where} = {value} outside [{lo}, {hi}]")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


@dataclass(frozen=True)
class Message:
    """Base of every wire message: fields are validated and normalised on construction."""

    TYPE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            value = _coerce(hints[f.name], getattr(self, f.name), f"{self.TYPE}.{f.name}", dict(f.metadata))
            object.__setattr__(self, f.name, value)
        self._validate()

    def _validate(self) -> None:
        """Cross-field and element checks beyond the field specs (robot independent)."""

    def check_limits(self, limits: Limits) -> None:
        """Robot-dependent range checks; raise :class:`BadMessage` ``range``."""

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE}
        for f in dataclasses.fields(self):
            out[f.name] = getattr(self, f.name)
        return out


_M = typing.TypeVar("_M", bound=Message)


# ---- wire ----------------------------------------------------------------------------
def encode(msg: Message) -> bytes:
    """Pack a message (already valid: construction validates) as msgpack bytes."""
    if not isinstance(msg, Message):
        raise TypeError(f"encode() takes a Message, got {type(msg).__name__}")
    return msgpack.packb(msg.to_wire(), use_bin_type=True)


def unpack(payload: Any) -> dict[str, Any]:
    """The msgpack map of a payload of the current schema version (not yet checked as a message)."""
    if isinstance(payload, memoryview):
        payload = payload.tobytes()
    if not isinstance(payload, (bytes, bytearray)):
        raise BadMessage("garbage", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise BadMessage("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, OverflowError, msgpack.UnpackException) as exc:
        raise BadMessage("garbage", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise BadMessage("garbage", f"top level is {type(obj).__name__}, not a map")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise BadMessage("version", f"schema version {version!r}, expected {SCHEMA_VERSION}")
    return obj


def from_wire(cls: type[_M], obj: dict[str, Any], limits: Limits | None) -> _M:
    """The ``cls`` message of an unpacked map: its type tag, exactly its fields (the
    ``optional`` ones may be left out), valid values."""
    kind = obj.get("type")
    if kind != cls.TYPE:
        raise BadMessage("kind", f"message type {kind!r}, expected {cls.TYPE!r}")
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    body = {k: v for k, v in obj.items() if k not in ("v", "type")}
    missing = [f.name for f in fields if f.name not in body and not f.metadata.get("optional")]
    extra = sorted(str(k) for k in body if k not in names)
    if missing or extra:
        raise BadMessage("fields", f"{cls.TYPE}: missing {missing}, extra {extra}")
    msg = cls(**body)
    if limits is not None:
        msg.check_limits(limits)
    return msg


def decode(cls: type[_M], payload: bytes, *, limits: Limits | None = None) -> _M:
    """Unpack and validate a ``cls`` message; any defect raises :class:`BadMessage`."""
    return from_wire(cls, unpack(payload), limits)

