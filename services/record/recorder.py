"""``swervenav record``: the bus into an MCAP file (see :mod:`services.record.log`).

    swervenav record [--out FILE.mcap | --out-dir DIR] [--keys EXPR] [--duration S]

Subscribes to ``--keys`` (default ``swervenav/**``: every message key; the status and
latch queryables and the liveliness tokens are not messages and are not recorded) and
writes each valid message as it arrives. Zenoh's callbacks only queue the sample; one
writer thread (the main one) validates, encodes and writes, so a slow disk never
stalls the session. Bad payloads are dropped and counted by reason, never written.

Stop with SIGINT / SIGTERM (or ``--duration``): the file gets its summary. A ``kill
-9`` leaves every chunk closed more than ``--flush`` seconds ago readable.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.common.args import positive
from services.common.process import stop_on_signals
from services.common.bus import BusConfig, BusConfigError, add_bus_args, bus_from_args, open_session
from services.common import msgs

log = logging.getLogger(__name__)

DEFAULT_KEYS = f"{msgs.PREFIX}/**"
REPORT_S = 5.0  # [s] between progress lines
INBOX_MAX = 100_000  # samples waiting for the writer; beyond it they are dropped and counted (queue_full)


@dataclass
class RecordConfig:
    out: Path
    keys: str = DEFAULT_KEYS
    duration: float | None = None  # [s] stop after this long (None: until a signal)
    flush_s: float = 1.0
    foxglove: bool = True
    bus: BusConfig = field(default_factory=BusConfig)
    quiet: bool = False


def default_name(now: float | None = None) -> str:
    """``swervenav-YYYYmmdd-HHMMSS.mcap`` (local time): a restarted recorder never overwrites."""
    return time.strftime("swervenav-%Y%m%d-%H%M%S.mcap", time.localtime(now))


def record(cfg: RecordConfig, stop_event: threading.Event) -> dict[str, int]:
    """Record until ``stop_event`` (or ``cfg.duration``); the messages written by key."""
    import zenoh

    from services.record.log import McapLog

    inbox: queue.Queue = queue.Queue(maxsize=INBOX_MAX)
    overflow = [0]

    def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread: queue only
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:  # the disk or the writer cannot keep up: memory stays bounded
            overflow[0] += 1

    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with McapLog(cfg.out, flush_s=cfg.flush_s, foxglove=cfg.foxglove) as mlog, open_session(cfg.bus) as session:
        sub = session.declare_subscriber(cfg.keys, on_sample)
        token = session.liveliness().declare_token(msgs.alive_key("recorder", "all"))
        say = (lambda text: None) if cfg.quiet else (lambda text: print(text, flush=True))
        say(f"recording {cfg.keys} into {cfg.out}")
        last_report = t0
        while not stop_event.is_set():
            now = time.monotonic()
            if cfg.duration is not None and now - t0 >= cfg.duration:
                break
            try:
                item = inbox.get(timeout=0.2)
            except queue.Empty:
                mlog.maybe_flush()
                continue
            mlog.write(*item)
            if now - last_report >= REPORT_S:
                last_report = now
                n = sum(mlog.written.values())
                size = cfg.out.stat().st_size / 1e6
                say(f"  {now - t0:6.0f} s  {n:8d} messages  {n / max(now - t0, 1e-9):7.0f} /s  {size:7.1f} MB  "
                    f"dropped {mlog.drops.total()}")
        sub.undeclare()
        token.undeclare()
        while True:  # what already arrived is kept
            try:
                mlog.write(*inbox.get_nowait())
            except queue.Empty:
                break
    if overflow[0]:
        mlog.drops.drop("queue_full", overflow[0])
    n = sum(mlog.written.values())
    say(f"recorded {n} messages on {len(mlog.written)} keys in {time.monotonic() - t0:.1f} s into {cfg.out} "
        f"({cfg.out.stat().st_size / 1e6:.1f} MB; dropped {mlog.drops.snapshot() or 0})")
    return dict(mlog.written)


def add_record_args(p: argparse.ArgumentParser) -> None:
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", default=None, metavar="FILE.mcap", help="the file to write (default: in --out-dir)")
    out.add_argument("--out-dir", default=".", metavar="DIR",
                     help="write swervenav-<date>-<time>.mcap here (default: the working directory)")
    p.add_argument("--keys", default=DEFAULT_KEYS, metavar="EXPR",
                   help=f"a Zenoh key expression to record (default: {DEFAULT_KEYS})")
    p.add_argument("--duration", type=positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--flush", type=positive, default=1.0, metavar="S",
                   help="close a chunk at least every S seconds: what a kill -9 may lose (default: 1)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="record the bus keys only, not their Foxglove views (/tf, points, path, ...)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_bus_args(p)


def config_from_args(args: argparse.Namespace) -> RecordConfig:
    """The :class:`RecordConfig` of parsed options; raise ValueError with the option's message."""
    out = Path(args.out) if args.out else Path(args.out_dir) / default_name()
    if out.suffix != ".mcap":
        raise ValueError(f"--out must end in .mcap, got {out}")
    if out.exists() and not args.force:
        raise ValueError(f"{out} exists; choose another --out or pass --force")
    if not args.keys.startswith(msgs.PREFIX):
        raise ValueError(f"--keys must be under {msgs.PREFIX}/, got {args.keys!r}")
    try:
        bus = bus_from_args(args)
    except BusConfigError as exc:
        raise ValueError(str(exc)) from None
    return RecordConfig(out, args.keys, args.duration, args.flush, not args.no_foxglove, bus, args.quiet)


def run(args: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop_event = stop_on_signals(stop_event)
    import zenoh

    try:
        record(cfg, stop_event)
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swervenav record", description="Record the bus into an MCAP file.")
    add_record_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING)
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
