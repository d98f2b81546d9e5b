"""`swervenav fuzzy`: run the fuzzy mode controller on commands from the shell."""

from __future__ import annotations

import argparse
import json
import math
import sys

from services.common.args import beyond_limit
from services.common.robot import RobotConfig
from services.fuzzy.controller import ModeSelector, WheelCommand, target_wheels
from services.fuzzy.membership import plot_memberships


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fuzzy",
        help="mode, memberships and wheel commands of a body command",
        description="Print the fuzzy controller's steady-state output for VX VY WZ "
        "([m/s] [m/s] [rad/s], each within the robot's vx_max, vy_max, wz_max: beyond is refused); '-' reads one 'VX VY WZ' line at a time from stdin "
        "and prints one JSON object per line.",
    )
    p.add_argument("values", nargs="*", metavar="VX VY WZ", help="body command, or '-' for stdin")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--robot", default=None, help="robot config file (YAML/TOML)")
    p.add_argument("--plot", metavar="PNG", default=None, help="save every membership function to PNG")
    p.set_defaults(func=run)


def _parse_triple(tokens: list[str], robot: RobotConfig) -> tuple[float, float, float]:
    """VX VY WZ, each finite and within the robot's limit (the controller would scale it down)."""
    if len(tokens) != 3:
        raise ValueError(f"expected 3 numbers VX VY WZ, got {len(tokens)}")
    out = []
    limits = (("vx_max", robot.vx_max, "m/s"), ("vy_max", robot.vy_max, "m/s"), ("wz_max", robot.wz_max, "rad/s"))
    for name, tok, (field, limit, unit) in zip(("VX", "VY", "WZ"), tokens, limits):
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"{name} is not a number: {tok!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {tok!r}")
        why = beyond_limit(name, v, limit, unit, f"robot {robot.name}'s {field}")
        if why:
            raise ValueError(why)
        out.append(v)
    return out[0], out[1], out[2]


def _table(cmd: WheelCommand) -> str:
    lines = [f"mode: {cmd.mode.name}", "memberships: " + "  ".join(f"{k}={v:.3f}" for k, v in cmd.memberships.items())]
    lines.append(f"{'wheel':<6}{'steer [deg]':>12}{'speed [m/s]':>13}")
    for name, d, s in zip(("fl", "fr", "rl", "rr"), cmd.steer, cmd.speed):
        lines.append(f"{name:<6}{math.degrees(d):>12.2f}{s:>13.4f}")
    vx, vy, wz = cmd.twist
    lines.append(f"realised twist: vx={vx:.4f} m/s  vy={vy:.4f} m/s  wz={wz:.4f} rad/s")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    robot = RobotConfig.load(args.robot)
    if args.plot:
        plot_memberships(robot, args.plot)
        print(f"saved membership functions to {args.plot}")
        if not args.values:
            return 0
    selector = ModeSelector(robot)
    if args.values == ["-"]:
        code = 0
        for n, line in enumerate(sys.stdin, 1):
            if not line.strip():
                continue
            try:
                cmd = target_wheels(selector, *_parse_triple(line.split(), robot))
            except ValueError as exc:
                print(f"error: line {n}: {exc}", file=sys.stderr)
                code = 2
                continue
            print(json.dumps(cmd.to_dict()), flush=True)
        return code
    try:
        cmd = target_wheels(selector, *_parse_triple(args.values, robot))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(cmd.to_dict()) if args.json else _table(cmd))
    return 0
