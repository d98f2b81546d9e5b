"""`python -m services.common.router`: the bus's Zenoh router (loopback, no scouting).

``--secure DIR``: every session must authenticate with a user of DIR (made there if
missing, services/common/secure.py) and the ACL derived from ``--stack`` holds (default
deny). ``--allow-remote`` lets it listen on ``tls/`` / ``quic/`` beyond loopback, only
with such an ACL: ``--zenoh-config configs/zenoh-remote.json5 --secure DIR``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import zenoh

from services.common.bus import DEFAULT_ROUTER, BusConfigError, run_router


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.common.router",
        description="Zenoh router for the swervenav services (a Python session in router mode).",
    )
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"loopback endpoint to listen on, repeatable (default: {DEFAULT_ROUTER})")
    p.add_argument("--zenoh-config", default=None, metavar="JSON5", help="Zenoh config file")
    p.add_argument("--allow-remote", action="store_true",
                   help="permit tls/ and quic/ listen endpoints beyond loopback (needs an ACL: "
                        "configs/zenoh-remote.json5 with --secure)")
    p.add_argument("--secure", default=None, metavar="DIR",
                   help="require the users of DIR (made if missing) and enforce the stack's ACL")
    p.add_argument("--stack", default=None, metavar="YAML", help="the dataflow the ACL derives from (default: stack.yaml)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop_event = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop_event.set())
    try:
        run_router(args.listen or [DEFAULT_ROUTER], stop_event, args.zenoh_config, args.allow_remote,
                   args.secure, args.stack)
    except BusConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:  # e.g. the port is taken
        print(f"error: cannot start the router: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
