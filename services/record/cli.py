"""The `record`, `replay` and `inspect` subcommands (`foxglove`: :mod:`services.record.bridge`)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from services.record import inspect, recorder, replay

    p = sub.add_parser("record", help="record the bus into an MCAP file (Foxglove opens it)",
                       description=recorder.__doc__.split("\n\n")[0])
    recorder.add_record_args(p)
    p.set_defaults(func=recorder.run)
    replay.add_parser(sub)
    inspect.add_parser(sub)
