"""`swervenav`: one command, one subcommand per job. Heavy imports stay inside each."""

from __future__ import annotations

import argparse
import importlib
import sys

from services.common.robot import ConfigError

# (subcommand module, its add_parser) - each module owns its arguments and its run().
SUBCOMMANDS = (
    "services.fuzzy.cli",
    "benchmarks.cli",
    "services.sim.cli",
    "services.policy.cli",
    "services.eval_cli",
    "services.launcher.cli",
    "services.record.cli",  # `swervenav record | replay | inspect`
    "services.record.bridge",  # `swervenav foxglove`: the live view
    "dashboard.auth",  # `swervenav token show|rotate`: the dashboard API's tokens
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swervenav", description="Hierarchical SAC + fuzzy navigation for 4WISD robots."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
