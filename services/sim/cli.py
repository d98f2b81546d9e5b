"""`swervenav scenario`: list the shipped scenarios, draw one, or print it as JSON.

- ``swervenav scenario list``: S1, S2, S3 with task counts and descriptions;
- ``swervenav scenario show NAME_OR_PATH --out FILE.png``: a top-down picture
  (bounds, static obstacles filled, dynamic obstacles at t = 0 with their loops
  dashed, task starts as arrows along the start heading, goals as numbered crosses);
- ``swervenav scenario show NAME_OR_PATH --json``: ``Scenario.to_dict()`` as JSON.

A bad name or file raises :class:`ConfigError`, which ``swervenav`` prints on one
line and turns into exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from services.common.robot import ConfigError
from services.sim.scenario import SHIPPED, Box, Scenario, load_scenario

ARROW_LENGTH = 0.8  # [m] drawn length of a start-heading arrow


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="list, draw or dump navigation scenarios",
                       description="Inspect the shipped scenarios (S1, S2, S3) or any scenario YAML file.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    lst = actions.add_parser("list", help="the shipped scenarios with task counts")
    lst.set_defaults(func=run_list)
    show = actions.add_parser("show", help="draw a scenario (--out) or print it as JSON (--json)")
    show.add_argument("scenario", metavar="NAME_OR_PATH", help="S1, S2, S3 or a scenario YAML file")
    show.add_argument("--out", metavar="PNG", default=None, help="write a top-down picture to this file")
    show.add_argument("--json", action="store_true", help="print the scenario as JSON")
    show.set_defaults(func=run_show)


def run_list(args: argparse.Namespace) -> int:
    print(f"{'name':<6}{'tasks':>6}{'static':>8}{'dynamic':>9}  description")
    for name in SHIPPED:
        s = load_scenario(name)
        print(f"{s.name:<6}{len(s.tasks):>6}{len(s.static):>8}{len(s.dynamic):>9}  {s.description}")
    return 0


def _load(name_or_path: str) -> Scenario:
    """load_scenario with its error folded onto one line (YAML parser messages span several)."""
    try:
        return load_scenario(name_or_path)
    except ConfigError as exc:
        raise ConfigError(" ".join(str(exc).split())) from exc


def run_show(args: argparse.Namespace) -> int:
    scn = _load(args.scenario)
    if args.out:
        out = Path(args.out)
        if not out.parent.is_dir():
            raise ConfigError(f"{out}: output folder does not exist")
        draw_scenario(scn, out)
        print(f"saved {scn.name} to {out}")
    if args.json:
        print(json.dumps(scn.to_dict(), default=_json_scalar))
    if not args.out and not args.json:
        x0, y0, x1, y1 = scn.bounds
        print(f"{scn.name}: {scn.description} - {x1 - x0:g} x {y1 - y0:g} m, {len(scn.static)} static, "
              f"{len(scn.dynamic)} dynamic, {len(scn.tasks)} tasks (use --out PNG or --json)")
    return 0


def _json_scalar(x: object) -> object:
    """numpy scalars (from generated layouts) as plain numbers."""
    if hasattr(x, "item"):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def draw_scenario(scn: Scenario, path: str | Path) -> None:
    """Top-down picture of ``scn`` as PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon, Rectangle

    x0, y0, x1, y1 = scn.bounds
    fig, ax = plt.subplots(figsize=(2 + 0.35 * (x1 - x0), 1.5 + 0.35 * (y1 - y0)))
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5, ec="black"))
    for b in scn.boxes():
        ax.add_patch(Polygon(b.corners(), closed=True, fc="0.55", ec="0.25", lw=0.6))
    for c in scn.cylinders():
        ax.add_patch(Circle(c.center, c.radius, fc="0.4", ec="0.2", lw=0.6))
    for d in scn.dynamic:
        loop = [*d.waypoints, d.waypoints[0]]
        ax.plot([p[0] for p in loop], [p[1] for p in loop], ls="--", lw=1.0, color="tab:orange")
        x, y, yaw = d.pose_at(0.0)
        if d.type == "worker":
            ax.add_patch(Circle((x, y), d.radius, fc="tab:orange", ec="black", lw=0.6))
        else:
            ax.add_patch(Polygon(Box((x, y), d.size, yaw).corners(), closed=True, fc="tab:orange", ec="black", lw=0.6))
    for i, t in enumerate(scn.tasks, 1):
        sx, sy, yaw = t.start
        ax.annotate("", xy=(sx + ARROW_LENGTH * math.cos(yaw), sy + ARROW_LENGTH * math.sin(yaw)), xytext=(sx, sy),
                    arrowprops={"arrowstyle": "->", "color": "tab:blue", "lw": 1.2})
        ax.plot(*t.goal, marker="x", color="tab:red", ms=6, mew=1.5)
        ax.text(t.goal[0] + 0.15, t.goal[1] + 0.15, str(i), fontsize=6, color="tab:red")
        ax.text(sx - 0.15, sy - 0.45, str(i), fontsize=6, color="tab:blue", ha="right")
    ax.set_xlim(x0 - 1, x1 + 1)
    ax.set_ylim(y0 - 1, y1 + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scn.name}: {scn.description} ({len(scn.tasks)} tasks: arrows start, crosses goal)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
