"""The MCAP log of a bus: the writer :class:`McapLog` and the reader :func:`read_log`.

A recording holds one channel per key (``swervenav/0/odom``, ...), each message the JSON
of its wire map under the message's JSON Schema (:mod:`services.common.msgs.jsonschema`),
and, beside them, the same data in Foxglove's well-known schemas (:mod:`.views`: the pose
as a frame transform, the LiDAR points, the path and goal, the mode), so Foxglove and the
``mcap`` CLI open it as it is. Each MCAP message carries two times:

    log_time     = the time the recorder received it [ns, wall clock]  (replay orders by it)
    publish_time = the message's own ``stamp`` [ns]                    (sim or wall time)

Crash safety: the writer closes a chunk every ``flush_s`` seconds (or ``chunk_bytes``) and
hands it to the OS, so a ``kill -9`` loses at most the chunk being filled. Such a file
has no summary and maybe half a record at its end; :func:`read_log` reads every whole
chunk and says where the file stopped being readable (:attr:`LogInfo.truncated`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.common import msgs
from services.common.msgs import BadMessage
from services.common.msgs.jsonschema import json_schema, schema_name
from services.common.msgs.wire import from_wire
from services.record import views

PROFILE = "swervenav"
MAGIC = b"\x89MCAP0\r\n"
RECORD_LIMIT = 64 << 20  # [bytes] a record longer than this is a foreign or damaged file, not an allocation


class LogError(ValueError):
    """A file that is not a readable swervenav recording (the message says why)."""


@dataclass(frozen=True)
class Record:
    """One message of a recording."""

    topic: str  # the bus key (``swervenav/0/odom``) or a Foxglove view's topic (``/tf``)
    schema: str  # the schema's name (``swervenav.Odom``, ``foxglove.FrameTransform``)
    encoding: str  # ``json`` or ``protobuf``
    log_time: int  # [ns] received (wall clock)
    publish_time: int  # [ns] the message's stamp
    data: bytes

    @property
    def is_bus(self) -> bool:
        """A bus key's message (replayable), not a Foxglove view."""
        return self.topic.startswith(msgs.PREFIX + "/")

    def message(self) -> msgs.Message:
        """The bus message this record holds (validated); raise :class:`BadMessage`."""
        try:
            obj = json.loads(self.data)
        except (ValueError, UnicodeDecodeError):
            raise BadMessage("garbage", f"{self.topic}: not JSON") from None
        if not isinstance(obj, dict):
            raise BadMessage("garbage", f"{self.topic}: not a JSON object")
        if obj.get("v") != msgs.SCHEMA_VERSION:
            raise BadMessage("version", f"schema version {obj.get('v')!r}, expected {msgs.SCHEMA_VERSION}")
        return from_wire(message_class(self.topic), obj, None)


def message_class(key_expr: str) -> type[msgs.Message]:
    """The message class a concrete bus key carries; raise :class:`BadMessage` ``key``."""
    try:
        _, topic = msgs.parse_key(key_expr)
    except ValueError:
        raise BadMessage("key", f"{key_expr!r} is not a swervenav message key") from None
    return msgs.message_of(topic)


def _json(msg: msgs.Message) -> bytes:
    return json.dumps(msg.to_wire(), separators=(",", ":"), allow_nan=False).encode()


@dataclass
class McapLog:
    """Write bus messages into an MCAP file, chunked for crash safety.

    ``write(key, payload, recv_ns)`` validates the msgpack payload like any subscriber
    does; a bad one is dropped and counted by reason (``drops``), never written.
    """

    path: Path
    flush_s: float = 1.0  # [s] close the open chunk at least this often
    chunk_bytes: int = 512 * 1024
    foxglove: bool = True  # also write the Foxglove views (:mod:`.views`)
    drops: msgs.DropCounter = field(default_factory=msgs.DropCounter)
    written: dict[str, int] = field(default_factory=dict)  # bus messages written, by key

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="swervenav record")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    def _channel(self, topic: str, schema: str, encoding: str, schema_encoding: str,
                 schema_data: Callable[[], bytes]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._schemas[schema] = self._writer.register_schema(schema, schema_encoding, schema_data())
            cid = self._channels[topic] = self._writer.register_channel(topic, encoding, sid)
        return cid

    def write(self, key_expr: str, payload: bytes, recv_ns: int | None = None) -> bool:
        """Record one bus message; False (and counted) if it is not a valid message of its key."""
        recv_ns = time.time_ns() if recv_ns is None else int(recv_ns)
        try:
            cls = message_class(key_expr)
            msg = msgs.decode(cls, payload)
        except BadMessage as exc:
            self.drops.drop(exc)
            return False
        self.write_message(key_expr, msg, recv_ns)
        return True

    def write_message(self, key_expr: str, msg: msgs.Message, recv_ns: int) -> None:
        """Record a valid message ``msg`` received on ``key_expr`` at ``recv_ns`` [ns]."""
        cls = type(msg)
        cid = self._channels.get(key_expr)
        if cid is None:
            cid = self._channel(key_expr, schema_name(cls), "json", "jsonschema",
                                lambda: json.dumps(json_schema(cls)).encode())
        pub_ns = int(msg.stamp * 1e9)
        self._writer.add_message(cid, log_time=recv_ns, data=_json(msg), publish_time=pub_ns)
        self.written[key_expr] = self.written.get(key_expr, 0) + 1
        if self.foxglove:
            for view in views.views_of(key_expr, msg):
                vid = self._channels.get(view.topic)
                if vid is None:
                    vid = self._channel(view.topic, view.schema.name, view.schema.encoding,
                                        view.schema.encoding_name, lambda: view.schema.data)
                self._writer.add_message(vid, log_time=recv_ns, data=view.data, publish_time=pub_ns)
        self.maybe_flush()

    def maybe_flush(self, now: float | None = None) -> None:
        """Close the open chunk if it is older than ``flush_s`` (the crash-safety bound)."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.flush_s:
            self._writer.flush()
            self._last_flush = now

    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file."""
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class LogInfo:
    """What reading a file found besides its messages."""

    path: Path
    complete: bool = False  # the footer was read: the recorder closed it
    truncated: str = ""  # why reading stopped early ("" if it did not)
    profile: str = ""


def read_log(path: str | Path, info: LogInfo | None = None) -> Iterator[Record]:
    """Every message of a recording, in file order (chunk by chunk: the recorder's
    receive order). A file cut short (a killed recorder) yields what is whole and sets
    ``info.truncated``; a file that is not MCAP raises :class:`LogError`."""
    path = Path(path)
    info = info if info is not None else LogInfo(path)
    try:
        f = path.open("rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot open ({exc.strerror})") from None
    with f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogError(f"{path}: not an MCAP file (it starts {head[:8]!r}, an MCAP file {MAGIC!r})")
        f.seek(0)
        reader = StreamReader(f, validate_crcs=True, record_size_limit=RECORD_LIMIT)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as exc:  # a cut or damaged record (McapError, struct.error, zstd, CRC): the rest is lost
                info.truncated = f"unreadable after byte {f.tell()}: {type(exc).__name__}"
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                sc = schemas.get(ch.schema_id)
                yield Record(ch.topic, sc.name if sc else "", ch.message_encoding, rec.log_time, rec.publish_time,
                             rec.data)
            elif isinstance(rec, Footer):
                info.complete = True
            elif isinstance(rec, Header):
                info.profile = rec.profile


def bus_records(path: str | Path, info: LogInfo | None = None) -> list[Record]:
    """The bus keys' records of a recording, sorted by receive time (what replay sends)."""
    return sorted((r for r in read_log(path, info) if r.is_bus), key=lambda r: r.log_time)
