"""The subcommands ``swervenav up``, ``down`` and ``compose``: their options and runs."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

from services.common import pidfile
from services.common.args import integer, non_negative, positive, robots
from services.launcher.compose import compose_text
from services.launcher.goal import STARTUP_TIMEOUT
from services.launcher.rundir import RunDir, _alive, default_run_dir, read_run_state
from services.common.stack import STACK_FILE, Stack
from services.launcher.supervisor import EXIT_CONFIG
from services.launcher.up import Launcher


def add_parser(sub: argparse._SubParsersAction) -> None:
    up = sub.add_parser("up", help="start the whole stack (router, services, dashboard) from stack.yaml",
                        description="Start the Zenoh router and every service of stack.yaml; with --goal or "
                        "--task drive robot 0 there and exit 0 on arrival.")
    up.add_argument("--scenario", default=None, help="S1, S2, S3 or a scenario YAML (default: stack.yaml's, S1)")
    up.add_argument("--robots", type=robots, default=None, help="robots in the world (default: 1)")
    up.add_argument("--method", choices=("proposed", "dwa", "teb"), default=None,
                    help="local planner: the SAC policy (proposed), DWA or TEB (default: proposed)")
    up.add_argument("--policy", default=None, metavar="DIR", help="policy directory (default: services/policy/trained)")
    up.add_argument("--shield", nargs="?", const="on", default=None, choices=("on", "dwa"),
                    help="proposed: the policy service's safety shield on; 'dwa': DWA drives for a while wherever "
                         "the policy's command fails its check (services/planner/shield.yaml)")
    up.add_argument("--min-dwell", type=non_negative, default=None, metavar="S",
                    help="[s] the fuzzy controller's minimum time in a mode (default: the one the policy was "
                         "trained with if its policy.json says, else 0.5)")
    up.add_argument("--goal", type=_parse_goal, default=None, metavar="X,Y",
                    help="drive robot 0 to (X, Y) [m] and exit")
    up.add_argument("--task", type=integer(0), default=None, metavar="N",
                    help="robot 0 starts at task N's start; drive it to the task's goal (or --goal) and exit")
    up.add_argument("--tour", type=integer(1), default=None, metavar="N",
                    help="drive robot 0 through N tasks of the scenario drawn by --tour-seed, each from its own "
                         "start (a world reset); one line per task and a total; exit 0 if most were reached")
    up.add_argument("--tour-seed", type=integer(0), default=0, metavar="S", help="the draw of --tour (default: 0)")
    up.add_argument("--port", type=integer(1, 65535), default=None, help="router port on 127.0.0.1 (default: 7447)")
    up.add_argument("--rate", type=positive, default=None, help="sim speed, 1 = real time (default: 1)")
    up.add_argument("--no-dashboard", action="store_true", help="do not start the dashboard and its API")
    up.add_argument("--dashboard-port", type=integer(1, 65535), default=None, help="dashboard port (default: 8080)")
    up.add_argument("--api-port", type=integer(1, 65535), default=None, help="API port (default: 8000)")
    up.add_argument("--timeout", type=positive, default=None, metavar="S",
                    help="--goal/--task: give up after S wall seconds from sending the goal "
                    "(default: (20 s + 4 s/m x path length) / rate + 10 s)")
    up.add_argument("--startup-timeout", type=positive, default=STARTUP_TIMEOUT, metavar="S",
                    help=f"--goal/--task: services must be up within S seconds (default: {STARTUP_TIMEOUT:g})")
    up.add_argument("--run-dir", default=None, help="where up.pid / up.json live (default: ~/.cache/swervenav)")
    up.add_argument("--stack", default=str(STACK_FILE), help="the dataflow file (default: stack.yaml)")
    up.add_argument("--color", choices=("auto", "always", "never"), default="auto", help="coloured log prefixes")
    up.add_argument("--secure", action="store_true",
                    help="the secure bus profile: every service authenticates to the router as itself (credentials "
                         "made in <run-dir>/bus, mode 0600) and may send only what stack.yaml says it publishes")
    up.add_argument("--record", default=None, metavar="DIR",
                    help="record the session's bus into DIR/swervenav-<date>-<time>.mcap (see `swervenav inspect`)")
    up.set_defaults(func=run_up)

    down = sub.add_parser("down", help="stop the stack started by `swervenav up`",
                          description="Stop the running `swervenav up` (SIGTERM, then SIGKILL) and its services.")
    down.add_argument("--run-dir", default=None, help="the run directory of that `up` (default: ~/.cache/swervenav)")
    down.add_argument("--timeout", type=positive, default=15.0, help="seconds to wait before SIGKILL (default: 15)")
    down.set_defaults(func=run_down)

    comp = sub.add_parser("compose", help="write compose.yaml from stack.yaml",
                          description="Render the docker compose file of the declared dataflow.")
    comp.add_argument("--stack", default=str(STACK_FILE), help="the dataflow file (default: stack.yaml)")
    comp.add_argument("--out", default=None, help="write here (default: print)")
    comp.set_defaults(func=run_compose)


def run_up(args: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    stack = Stack.load(args.stack)
    stop_event = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop_event.set())
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return Launcher(args, stack, stop_event).run()


def run_down(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir()
    state = read_run_state(run_dir)
    if state is None:
        print(f"no stack running from {run_dir}")
        return 0
    pid = int(state["pid"])
    recorded = pidfile.ProcessIdentity.from_dict(state)
    why = ("up.json records no start time and command line" if recorded is None
           else pidfile.send_signal(recorded, signal.SIGTERM))
    if why is not None:  # a stale up.json whose pid now names another process: never signal that one
        RunDir(run_dir).release()
        print(f"error: {run_dir / 'up.json'} names pid {pid}, which is not the `swervenav up` that wrote it "
              f"({why}): not signalling it; removed the stale up.json and up.pid", file=sys.stderr)
        return EXIT_CONFIG
    print(f"stopping the stack of pid {pid} (port {state.get('port')})")
    end = time.monotonic() + args.timeout
    while _alive(pid) and time.monotonic() < end:
        time.sleep(0.1)
    if _alive(pid):
        print(f"pid {pid} did not stop within {args.timeout:g} s: killing it and its services")
        pidfile.send_signal(recorded, signal.SIGKILL)
    for name, svc in (state.get("services") or {}).items():
        child = svc.get("pid")
        if child and _alive(int(child)) and pidfile.start_ticks(int(child)) == svc.get("start_ticks"):
            try:
                os.killpg(int(child), signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    RunDir(run_dir).release()
    print("stopped")
    return 0


def run_compose(args: argparse.Namespace) -> int:
    text = compose_text(Stack.load(args.stack))
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


def _parse_goal(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--goal takes X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"--goal must be finite, got {text!r}")
    return x, y
