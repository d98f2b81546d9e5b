"""`python -m experiments.imitation COMMAND ...`: the imitation line's commands.

These are not the product's (`swervenav` offers none of them):

  clone     behaviour cloning of DWA (or TEB) + DAgger into the SAC actor (imitate.py); the
            shipped policy's first stage: clone --config services/policy/recipes/clone.yaml
  eval      `swervenav eval` with this line's drivers in the proposed method's slot
            (--driver: diagnose.py's split drivers, or variant: a variant actor's policy)
  implicit  the implicit clone of the state-only DWA: windows | fit | eval (implicit_clone.py)
"""

from __future__ import annotations

import argparse
import sys

from experiments.imitation import imitate, implicit_clone
from services import eval_cli
from services.common.robot import ConfigError

COMMANDS = ("clone", "eval", "implicit")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        print(__doc__, file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    command, rest = argv[0], argv[1:]
    if command == "clone":
        return imitate.main(rest)
    if command == "implicit":
        implicit_clone.main(rest)
        return 0
    parser = argparse.ArgumentParser(prog="python -m experiments.imitation")
    eval_cli.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([command, *rest])
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
