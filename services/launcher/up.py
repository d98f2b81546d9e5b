"""`swervenav up` / `swervenav down` / `swervenav compose`: the whole stack from stack.yaml.

``swervenav up`` reads the declared dataflow (``stack.yaml``, :class:`Stack`), then

1. runs the Zenoh router in-process (router mode on ``tcp/127.0.0.1:<port>``,
   multicast and gossip scouting off, :func:`services.common.bus.open_router`);
2. starts every service as ``python -m <module> <args> --connect tcp/127.0.0.1:<port>``
   (per-robot services once per robot; optional ones - the dashboard and its API - only
   if their module is installed and ``--no-dashboard`` is not given), each in its own
   process group, its output prefixed and coloured (``sim      | ...``);
3. prints which services are up (their liveliness tokens, ``swervenav/alive/**``) and
   the dashboard and API addresses;
4. supervises: a service that exits is restarted - that one only - after a back-off
   that doubles from ``BACKOFF_MIN`` to ``BACKOFF_MAX`` (reset once it stayed up for
   ``BACKOFF_RESET``); exit status 2 (a configuration error) is not retried: the stack
   stops (an optional service is just left down);
5. stops everything on Ctrl-C / SIGTERM or ``swervenav down``: SIGTERM to each process
   group, SIGKILL after ``STOP_GRACE``. Children also get SIGTERM if the launcher dies
   (Linux ``PR_SET_PDEATHSIG``).

Run directory (``--run-dir``, default ``$XDG_CACHE_HOME/swervenav`` or
``~/.cache/swervenav``): ``up.pid`` (the launcher's pid) and ``up.json`` (port, and the
pid, restarts and state of every service, rewritten on every change), which is what
``swervenav down`` and the tests read. One stack per run directory.

With ``--goal X,Y`` or ``--task N`` (the task's start pose for robot 0 and, unless
``--goal`` is given, its goal) the launcher drives robot ``0`` there: it waits until the
required services are up, publishes the goal (again every second until the planner
takes it), and ends on the planner's ``reached`` (exit 0) or ``failed``, a collision,
or ``--timeout`` (exit 1), printing one line: time, path length travelled, modes used.
Plain ``swervenav up`` keeps running until stopped.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.util
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml
import zenoh

from services.common import msgs, pidfile
from services.common.args import integer, non_negative, positive, robots
from services.common.robot import ConfigError

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
STACK_FILE = ROOT / "stack.yaml"
BACKOFF_MIN = 0.5  # [s] first restart delay
BACKOFF_MAX = 10.0  # [s]
BACKOFF_RESET = 30.0  # [s] up this long: the next failure starts from BACKOFF_MIN again
STOP_GRACE = 5.0  # [s] SIGTERM -> SIGKILL
STARTUP_TIMEOUT = 90.0  # [s] --goal/--task: required services must be up within this
GOAL_REPEAT = 1.0  # [s] the goal is re-published until the planner takes it
FUZZY_HZ = 50.0  # [Hz sim] the fuzzy service's control rate
EXIT_CONFIG = 2  # a service's exit status for a configuration error (not retried)
COLOURS = ("36", "33", "35", "32", "34", "31", "96", "93", "95", "92")


# ---- the declared graph ----------------------------------------------------------------
@dataclass(frozen=True)
class ServiceSpec:
    """One service of stack.yaml."""

    name: str
    module: str | None  # None: builtin (the launcher itself)
    args: tuple[str, ...] = ()
    per_robot: bool = False
    optional: bool = False
    builtin: bool = False
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    ports: tuple[str, ...] = ()
    urls: dict[str, str] = field(default_factory=dict)

    def available(self) -> bool:
        """The module is importable (optional services are skipped otherwise)."""
        if self.module is None:
            return False
        try:
            return importlib.util.find_spec(self.module) is not None
        except (ImportError, ValueError):
            return False


@dataclass(frozen=True)
class Instance:
    """One process to run: a service, for one robot if it is per robot."""

    name: str  # e.g. "sim", "fuzzy.0"
    service: ServiceSpec
    robot: str | None
    argv: tuple[str, ...]  # after ``python -m``


@dataclass(frozen=True)
class Stack:
    """stack.yaml: the router endpoint, the default values and the services in start order."""

    version: int
    router_listen: str
    defaults: dict[str, str]
    services: dict[str, ServiceSpec]
    source: str = "<memory>"

    @classmethod
    def load(cls, path: str | Path = STACK_FILE) -> "Stack":
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: stack file not found")
        try:
            raw = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: cannot parse YAML: {' '.join(str(exc).split())}") from exc
        return cls.parse(raw, str(path))

    @classmethod
    def parse(cls, raw: Any, source: str = "<dict>") -> "Stack":
        def fail(msg: str) -> ConfigError:
            return ConfigError(f"{source}: {msg}")

        if not isinstance(raw, dict):
            raise fail("expected a mapping at the top level")
        if raw.get("version") != 1:
            raise fail(f"version must be 1, got {raw.get('version')!r}")
        router = raw.get("router")
        if not isinstance(router, dict) or not isinstance(router.get("listen"), str):
            raise fail("router.listen must be an endpoint string")
        defaults = raw.get("defaults") or {}
        if not isinstance(defaults, dict):
            raise fail("defaults must be a mapping")
        services_raw = raw.get("services")
        if not isinstance(services_raw, dict) or not services_raw:
            raise fail("services must be a non-empty mapping")
        known = {"module", "args", "per_robot", "optional", "builtin", "publishes", "subscribes", "ports", "urls"}
        services: dict[str, ServiceSpec] = {}
        for name, s in services_raw.items():
            where = f"services.{name}"
            if not isinstance(s, dict):
                raise fail(f"{where} must be a mapping")
            unknown = sorted(set(s) - known)
            if unknown:
                raise fail(f"{where}: unknown field(s) {', '.join(unknown)}")
            builtin = bool(s.get("builtin", False))
            module = s.get("module")
            if not builtin and not isinstance(module, str):
                raise fail(f"{where}.module must be a module name (or builtin: true)")

            def strings(fld: str) -> tuple[str, ...]:
                v = s.get(fld, [])
                if not isinstance(v, list) or not all(isinstance(x, (str, int, float)) for x in v):
                    raise fail(f"{where}.{fld} must be a list of strings")
                return tuple(str(x) for x in v)

            urls = s.get("urls", {})
            if not isinstance(urls, dict):
                raise fail(f"{where}.urls must be a mapping")
            services[str(name)] = ServiceSpec(
                str(name), None if builtin else module, strings("args"), bool(s.get("per_robot", False)),
                bool(s.get("optional", False)), builtin, strings("publishes"), strings("subscribes"),
                strings("ports"), {str(k): str(v) for k, v in urls.items()})
        return cls(1, router["listen"], {str(k): _default_text(v) for k, v in defaults.items()}, services, source)

    # ---- rendering ---------------------------------------------------------------------
    def variables(self, **overrides: Any) -> dict[str, str]:
        """Template values: the defaults, then ``overrides`` (None: keep), then derived ones."""
        values = dict(self.defaults)
        values.update({k: str(v) for k, v in overrides.items() if v is not None})
        rate = float(values.get("rate", "1"))
        values["fuzzy_hz"] = f"{FUZZY_HZ * rate:g}"
        if "min_dwell" not in values:  # the fuzzy controller's own default (its one home)
            from services.fuzzy.controller import ControllerSettings

            values["min_dwell"] = f"{ControllerSettings().min_dwell:g}"
        return values

    @staticmethod
    def fill(template: str, values: dict[str, str]) -> str:
        try:
            return template.format(**values)
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError(f"stack.yaml: cannot fill {template!r}: unknown value {exc}") from None

    def endpoint(self, values: dict[str, str]) -> str:
        return self.fill(self.router_listen, values)

    def instances(self, values: dict[str, str], robots: int, optional: bool = True,
                  installed_only: bool = True) -> list[Instance]:
        """The processes to start, in order; optional ones only if ``optional`` (and, with
        ``installed_only``, only if their module is installed here)."""
        out: list[Instance] = []
        connect = self.endpoint(values)
        for spec in self.services.values():
            if spec.builtin or (spec.optional and not optional):
                continue
            if spec.optional and installed_only and not spec.available():
                continue
            for rid in ([str(i) for i in range(robots)] if spec.per_robot else [None]):
                vals = {**values, "robot": rid or "0"}
                args = tuple(self.fill(a, vals) for a in spec.args)
                name = f"{spec.name}.{rid}" if rid is not None else spec.name
                out.append(Instance(name, spec, rid, (spec.module, *args, "--connect", connect)))
        return out

    def topics(self) -> set[str]:
        return {t for s in self.services.values() for t in (*s.publishes, *s.subscribes)}


def render_compose(stack: Stack, robots: int = 1) -> dict[str, Any]:
    """compose.yaml for the graph: one container per process, host network (loopback bus)."""
    values = stack.variables(robots=robots)
    endpoint = stack.endpoint(values)
    base = {"image": "swervenav:latest", "network_mode": "host", "init": True, "working_dir": "/app"}
    services: dict[str, Any] = {
        "router": {**base, "build": ".",
                   "command": ["python", "-m", "services.common.router", "--listen", endpoint]},
    }
    for inst in stack.instances(values, robots, optional=True, installed_only=False):
        services[inst.name.replace(".", "-")] = {
            **base, "command": ["python", "-m", *inst.argv], "depends_on": ["router"], "restart": "on-failure"}
    return {"name": "swervenav", "services": services}


COMPOSE_HEADER = ("# Generated from stack.yaml by `swervenav compose --out compose.yaml`; do not edit\n"
                  "# (tests/test_stack.py checks that the two agree). Build once: `docker build -t\n"
                  "# swervenav:latest .` (or `docker compose build`), then `docker compose up`.\n"
                  "# The bus stays on loopback: every container shares the host network.\n")


def with_credentials(stack: Stack, bus_dir: Path) -> Stack:
    """``up --secure``: every service's argv also names its own credentials file."""
    from dataclasses import replace

    from services.common.secure import credentials_path

    def creds(name: str) -> tuple[str, ...]:  # braces doubled: args are format templates
        return "--zenoh-credentials", str(credentials_path(bus_dir, name)).replace("{", "{{").replace("}", "}}")

    return replace(stack, services={n: s if s.builtin else replace(s, args=(*s.args, *creds(n)))
                                    for n, s in stack.services.items()})


def compose_text(stack: Stack, robots: int = 1) -> str:
    body = yaml.safe_dump(render_compose(stack, robots), sort_keys=False, default_flow_style=None, width=200)
    return COMPOSE_HEADER + body


# ---- processes -------------------------------------------------------------------------
try:
    _LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
except OSError:  # pragma: no cover
    _LIBC = None
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class Output:
    """Prefixed, coloured, line-atomic output of every process and of the launcher."""

    def __init__(self, stream: TextIO, colour: bool, width: int = 10):
        self.stream = stream
        self.colour = colour
        self.width = width
        self._lock = threading.Lock()
        self._colours: dict[str, str] = {}

    def line(self, name: str, text: str) -> None:
        code = self._colours.setdefault(name.split(".")[0], COLOURS[len(self._colours) % len(COLOURS)])
        prefix = f"{name:<{self.width}}|"
        if self.colour:
            prefix = f"\x1b[{code}m{prefix}\x1b[0m"
        with self._lock:
            try:
                self.stream.write(f"{prefix} {text.rstrip()}\n")
                self.stream.flush()
            except (BrokenPipeError, ValueError):
                pass

    def say(self, text: str) -> None:
        self.line("up", text)


class Child:
    """One supervised service process and its restart state."""

    def __init__(self, inst: Instance, output: Output, env: dict[str, str], cwd: Path):
        self.inst = inst
        self.output = output
        self.env = env
        self.cwd = cwd
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.backoff = BACKOFF_MIN
        self.started = -math.inf  # [s] monotonic
        self.next_start: float | None = 0.0  # [s] monotonic time of the next (re)start; None: not again
        self.last_rc: int | None = None
        self._reader: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self.inst.name

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    def start(self) -> None:
        """Start the process (main thread only: PR_SET_PDEATHSIG is tied to the forking thread)."""
        argv = [sys.executable, "-m", *self.inst.argv]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     cwd=self.cwd, env=self.env, start_new_session=True,
                                     preexec_fn=_die_with_parent, text=True, bufsize=1, errors="replace")
        self.started = time.monotonic()
        self.next_start = None
        proc = self.proc
        self._reader = threading.Thread(target=self._read, args=(proc,), name=f"log-{self.name}", daemon=True)
        self._reader.start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.line(self.name, line)

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal_group(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def wait(self, timeout: float) -> bool:
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    def join_reader(self) -> None:
        if self._reader is not None:
            self._reader.join(1.0)


def stop_all(children: list[Child], grace: float = STOP_GRACE) -> None:
    """SIGTERM every process group (last started first), SIGKILL what is left after ``grace``."""
    for c in reversed(children):
        c.signal_group(signal.SIGTERM)
    end = time.monotonic() + grace
    for c in reversed(children):
        if not c.wait(max(end - time.monotonic(), 0.0)):
            c.signal_group(signal.SIGKILL)
            c.wait(2.0)
        if c.proc is not None:  # its group may hold grandchildren: make sure they are gone too
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        c.join_reader()


# ---- the run directory -----------------------------------------------------------------
def default_run_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "swervenav"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (exited, not yet reaped) is not running
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return True


def read_run_state(run_dir: Path) -> dict[str, Any] | None:
    """The ``up.json`` of a launcher that is still running in ``run_dir``, else None."""
    try:
        state = json.loads((run_dir / "up.json").read_text())
        pid = int(state["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return state if _alive(pid) else None


class RunDir:
    """``up.pid`` and ``up.json`` of the running launcher."""

    def __init__(self, path: Path):
        self.path = path

    def claim(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        other = read_run_state(self.path)
        if other is not None and int(other["pid"]) != os.getpid():
            raise ConfigError(f"a stack is already running from {self.path} (pid {other['pid']}, port "
                              f"{other.get('port')}): `swervenav down` first, or use another --run-dir")
        (self.path / "up.pid").write_text(f"{os.getpid()}\n")

    def write(self, state: dict[str, Any]) -> None:
        tmp = self.path / "up.json.tmp"
        tmp.write_text(json.dumps(state, indent=2))
        os.replace(tmp, self.path / "up.json")

    def release(self) -> None:
        for name in ("up.json", "up.pid", "up.json.tmp"):
            try:
                (self.path / name).unlink()
            except FileNotFoundError:
                pass


# ---- the goal run ----------------------------------------------------------------------
class GoalRun:
    """Robot 0's goal: progress, collisions, distance travelled and modes (bus callbacks)."""

    def __init__(self, x: float, y: float, goal_id: int = 1, robot: str = "0"):
        self.x, self.y = x, y
        self.goal_id = goal_id
        self.robot = robot
        self._lock = threading.Lock()
        self.progress: msgs.Progress | None = None
        self.taken = False  # the planner reports this goal
        self.resent = 0  # times the goal went out again (the planner restarted)
        self.collision: str | None = None
        self.travelled = 0.0  # [m] while the goal is taken
        self.planned: float | None = None  # [m] the first path's length
        self.modes: dict[str, int] = {}
        self._last_xy: tuple[float, float] | None = None
        self.drops = msgs.DropCounter()

    def on_progress(self, sample) -> None:
        try:
            p = msgs.decode(msgs.Progress, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if p.goal_id == 0 and self.taken:  # a restarted planner holds no goal: send ours again
                self.taken = False
                self.resent += 1
            if p.goal_id == self.goal_id and p.state != "idle":
                self.taken = True
                if self.planned is None and p.state == "active" and p.remaining > 0:
                    self.planned = p.remaining
                self.progress = p

    def on_collision(self, sample) -> None:
        try:
            c = msgs.decode(msgs.Collision, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken and self.collision is None:
                self.collision = c.other

    def on_odom(self, sample) -> None:
        try:
            o = msgs.decode(msgs.Odom, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken and self._last_xy is not None:
                self.travelled += math.hypot(o.x - self._last_xy[0], o.y - self._last_xy[1])
            self._last_xy = (o.x, o.y)

    def on_mode(self, sample) -> None:
        try:
            m = msgs.decode(msgs.ModeMsg, sample.payload.to_bytes())
        except msgs.BadMessage as exc:
            self.drops.drop(exc)
            return
        with self._lock:
            if self.taken:
                self.modes[m.mode] = self.modes.get(m.mode, 0) + 1

    def outcome(self) -> tuple[str, str] | None:
        """("reached" | "failed" | "collision", detail) once the run is over, else None."""
        with self._lock:
            if self.collision is not None:
                return "collision", f"collision with {self.collision}"
            p = self.progress
            if p is not None and p.state == "reached":
                return "reached", p.detail
            if p is not None and p.state == "failed":
                return "failed", p.detail
        return None

    def modes_text(self) -> str:
        with self._lock:
            total = sum(self.modes.values())
            if not total:
                return "none"
            parts = sorted(self.modes.items(), key=lambda kv: -kv[1])
            return " ".join(f"{m} {100 * n / total:.0f}%" for m, n in parts)


# ---- up --------------------------------------------------------------------------------
def _trained_dwell(policy: str) -> float | None:
    """``min_dwell`` of a policy's policy.json (``swervenav train --min-dwell``), None if unsaid or unreadable."""
    try:
        meta = json.loads((Path(policy) / "policy.json").read_text())
        v = meta.get("min_dwell")
        return float(v) if v is not None and math.isfinite(float(v)) and float(v) >= 0 else None
    except (OSError, ValueError, TypeError, AttributeError):
        return None  # preflight reports a missing policy; a bad file fails in the policy service


def _default_text(value: Any) -> str:
    """A stack.yaml default as text; YAML 1.1 reads unquoted on / off / yes / no as booleans,
    which mean the switch words here (``shield: off``), not "True" / "False"."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def _parse_goal(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--goal takes X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"--goal must be finite, got {text!r}")
    return x, y


class Launcher:
    """One ``swervenav up``: router, children, supervision, optional goal run."""

    def __init__(self, args: argparse.Namespace, stack: Stack, stop_event: threading.Event,
                 output: Output | None = None):
        self.args = args
        self.stack = stack
        self.stop_event = stop_event
        self.output = output or Output(sys.stdout, _colour(args.color))
        self.run_dir = RunDir(Path(args.run_dir) if args.run_dir else default_run_dir())
        # A relative --policy is the user's (from the working directory); stack.yaml's is the repository's.
        if args.policy is not None:
            policy = str(Path(args.policy).resolve())
        else:
            policy = str(ROOT / stack.defaults.get("policy", "services/policy/trained"))
        scenario = args.scenario
        if scenario is not None and Path(scenario).is_file():  # the services run from the repository root
            scenario = str(Path(scenario).resolve())
        min_dwell = getattr(args, "min_dwell", None)
        if min_dwell is None and (args.method or stack.defaults.get("method")) == "proposed":
            min_dwell = _trained_dwell(policy)  # the dwell the policy was trained through, if it says
        self.values = stack.variables(port=args.port, scenario=scenario, robots=args.robots, task=args.task,
                                      rate=args.rate, method=args.method, policy=policy,
                                      shield=getattr(args, "shield", None),
                                      min_dwell=None if min_dwell is None else f"{min_dwell:g}",
                                      dashboard_port=args.dashboard_port, api_port=args.api_port)
        from services.planner.shield import SHIELD_MODES

        if self.values.get("shield", "off") not in SHIELD_MODES:
            raise ConfigError(f"stack.yaml: shield must be one of {', '.join(SHIELD_MODES)}, "
                              f"got {self.values['shield']!r}")
        if self.values.get("shield", "off") != "off" and self.values.get("method") != "proposed":
            raise ConfigError(f"--shield applies to --method proposed, not {self.values.get('method')}")
        self.robots = int(self.values["robots"])
        self.endpoint = stack.endpoint(self.values)
        # --secure: the router requires a user per service and enforces the stack's ACL
        self.bus_dir = self.run_dir.path / "bus" if getattr(args, "secure", False) else None
        if self.bus_dir is not None:
            self.stack = with_credentials(stack, self.bus_dir)
        self.children: list[Child] = []
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._dirty = threading.Event()
        self.expected: set[str] = set()
        self._reset: msgs.Reset | None = None  # the newest world reset, applied by the main loop
        self._reset_id = -1

    def say(self, text: str) -> None:
        self.output.say(text)

    # ---- checks before starting anything ---------------------------------------------
    def preflight(self) -> tuple[float, float] | None:
        """Validate the options against the scenario and the method; the goal, if any."""
        from services.sim.scenario import load_scenario

        scenario = load_scenario(self.values["scenario"])
        goal = None
        task = int(self.values.get("task", "0"))
        if self.args.task is not None and task >= len(scenario.tasks):
            raise ConfigError(f"--task {task}: {scenario.name} has tasks 0..{len(scenario.tasks) - 1}")
        if self.args.goal is not None:
            goal = self.args.goal
        elif self.args.task is not None:
            goal = tuple(float(v) for v in scenario.tasks[task].goal)
        if goal is not None:
            x0, y0, x1, y1 = scenario.bounds
            if not (x0 <= goal[0] <= x1 and y0 <= goal[1] <= y1):
                raise ConfigError(f"goal ({goal[0]:g}, {goal[1]:g}) is outside {scenario.name}'s map "
                                  f"x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}]")
        if self.values.get("method") == "proposed":
            policy = Path(self.values.get("policy", ""))
            if not (policy / "policy.pt").is_file() and not policy.is_file():
                raise ConfigError(f"--method proposed: no trained policy at {policy} (pass --policy DIR, "
                                  f"train one with `swervenav train`, or use --method dwa|teb)")
        return goal

    # ---- liveliness ------------------------------------------------------------------
    def on_alive(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            return
        who = f"{parts[2]}/{parts[3]}"
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(who)
            else:
                self._alive.discard(who)
        self._dirty.set()

    def alive(self) -> set[str]:
        with self._alive_lock:
            return set(self._alive)

    def _expected_tokens(self) -> set[str]:
        out = set()
        for c in self.children:
            spec = c.inst.service
            if spec.optional:
                continue
            if spec.per_robot:
                out.add(f"{spec.name}/{c.inst.robot}")
            else:
                out.update(f"{spec.name}/{i}" for i in range(self.robots))
        return out

    # ---- world resets ------------------------------------------------------------------
    def on_reset(self, sample) -> None:
        try:
            reset = msgs.decode(msgs.Reset, sample.payload.to_bytes())
        except msgs.BadMessage:
            return  # the sim counts it; nothing to do here
        with self._alive_lock:
            self._reset = reset

    def apply_reset(self, env: dict[str, str]) -> None:
        """A world reset to another robot count: start / stop the per-robot services to match
        (the sim, planner and policy follow the reset themselves)."""
        with self._alive_lock:
            reset, self._reset = self._reset, None
        if reset is None or reset.id == self._reset_id:
            return
        self._reset_id = reset.id
        if reset.robots == self.robots:
            return
        old, self.robots = self.robots, reset.robots
        self.values = {**self.values, "robots": str(reset.robots), "scenario": reset.scenario}
        keep = [c for c in self.children if not (c.inst.service.per_robot and int(c.inst.robot) >= reset.robots)]
        gone = [c for c in self.children if c not in keep]
        stop_all(gone)
        have = {(c.inst.service.name, c.inst.robot) for c in keep}
        new = [Child(i, self.output, env, ROOT) for i in self.stack.instances(self.values, reset.robots,
                                                                              optional=not self.args.no_dashboard)
               if i.service.per_robot and (i.service.name, i.robot) not in have]
        for c in new:
            c.start()
        self.children = keep + new
        self.expected = self._expected_tokens()
        self._dirty.set()
        self.say(f"world reset {reset.id}: {old} -> {reset.robots} robots"
                 + (f"; started {', '.join(c.name for c in new)}" if new else "")
                 + (f"; stopped {', '.join(c.name for c in gone)}" if gone else ""))
        self.write_state()

    # ---- state file --------------------------------------------------------------------
    def write_state(self) -> None:
        self.run_dir.write({
            **pidfile.record(os.getpid()), "port": int(self.values["port"]), "endpoint": self.endpoint,
            "started": time.time(), "argv": sys.argv,
            "services": {c.name: {"pid": c.pid, "start_ticks": pidfile.start_ticks(c.pid) if c.pid else None,
                                  "restarts": c.restarts, "last_rc": c.last_rc,
                                  "module": c.inst.service.module} for c in self.children},
            "alive": sorted(self.alive()),
        })

    # ---- supervision -------------------------------------------------------------------
    def supervise(self, now: float) -> int | None:
        """Restart what died (with back-off); an exit status to stop with, or None."""
        changed = False
        for c in self.children:
            rc = c.poll()
            if c.proc is not None and rc is not None and c.next_start is None:
                c.last_rc = rc
                changed = True
                up_for = now - c.started
                if rc == EXIT_CONFIG:
                    if c.inst.service.optional:
                        self.say(f"{c.name} exited with a configuration error (2): left down")
                        c.next_start = None
                        c.proc = None
                        continue
                    self.say(f"{c.name} exited with a configuration error (2): stopping the stack")
                    return EXIT_CONFIG
                if up_for >= BACKOFF_RESET:
                    c.backoff = BACKOFF_MIN
                c.next_start = now + c.backoff
                self.say(f"{c.name} exited ({_rc_text(rc)}) after {up_for:.1f} s; restarting in {c.backoff:g} s")
                c.backoff = min(c.backoff * 2, BACKOFF_MAX)
            if c.next_start is not None and now >= c.next_start:
                if c.proc is not None:
                    c.restarts += 1
                    c.join_reader()
                c.start()
                changed = True
        if changed:
            self.write_state()
        return None

    def report_alive(self, t0: float, reported: dict[str, bool]) -> None:
        if not self._dirty.is_set():
            return
        self._dirty.clear()
        alive = self.alive()
        expected = self.expected
        up = sorted(alive & expected)
        missing = sorted(expected - alive)
        if not missing and not reported.get("all"):
            reported["all"] = True
            self.say(f"all {len(expected)} services up after {time.monotonic() - t0:.1f} s: {' '.join(up)}")
        elif missing and reported.get("all"):
            reported["all"] = False
            self.say(f"down: {' '.join(missing)} (up: {' '.join(up) or 'none'})")
        self.write_state()

    # ---- the whole run ---------------------------------------------------------------
    def run(self) -> int:
        from services.common.bus import BusConfigError, open_router

        goal = self.preflight()
        self.run_dir.claim()
        try:
            try:
                router = open_router(self.endpoint, secure=self.bus_dir, stack=self.stack)
            except (zenoh.ZError, BusConfigError) as exc:
                self.say(f"cannot start the Zenoh router on {self.endpoint}: {exc}")
                return 1
            if self.bus_dir is not None:
                self.say(f"secure bus: every session authenticates (credentials in {self.bus_dir}), ACL default deny")
            with router:
                return self._run(router, goal)
        finally:
            self.run_dir.release()

    def _run(self, session, goal: tuple[float, float] | None) -> int:
        t0 = time.monotonic()
        self.say(f"zenoh router on {self.endpoint} (scouting off); stack {self.stack.source}")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        instances = self.stack.instances(self.values, self.robots, optional=not self.args.no_dashboard)
        skipped = [s.name for s in self.stack.services.values()
                   if s.optional and (self.args.no_dashboard or not s.available())]
        self.children = [Child(i, self.output, env, ROOT) for i in instances]
        self.expected = self._expected_tokens()
        handles = [session.liveliness().declare_subscriber(f"{msgs.PREFIX}/alive/**", self.on_alive, history=True),
                   session.declare_subscriber(msgs.WORLD_RESET, self.on_reset)]
        run: GoalRun | None = None
        if goal is not None:
            run = GoalRun(goal[0], goal[1])
            r = run.robot
            handles += [session.declare_subscriber(msgs.key(r, "progress"), run.on_progress),
                        session.declare_subscriber(msgs.key(r, "collision"), run.on_collision),
                        session.declare_subscriber(msgs.key(r, "odom"), run.on_odom),
                        session.declare_subscriber(msgs.key(r, "mode"), run.on_mode)]
        for c in self.children:
            c.start()
        self.write_state()
        self.say(f"started {', '.join(f'{c.name} (pid {c.pid})' for c in self.children)}")
        if skipped:
            why = "--no-dashboard" if self.args.no_dashboard else "module not installed"
            self.say(f"not started: {', '.join(skipped)} ({why})")
        for spec in self.stack.services.values():
            if spec.urls and any(c.inst.service is spec for c in self.children):
                self.say("  ".join(f"{k}: {self.stack.fill(v, self.values)}" for k, v in spec.urls.items()))
        reported: dict[str, bool] = {}
        rc: int | None = None
        goal_state = _GoalState() if run is not None else None
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                self.apply_reset(env)
                rc = self.supervise(now)
                if rc is not None:
                    break
                self.report_alive(t0, reported)
                if run is not None:
                    rc = self._goal_step(session, run, goal_state, now, t0)
                    if rc is not None:
                        break
                self.stop_event.wait(0.05)
            else:
                self.say("stopping (signal or `swervenav down`)")
                rc = 0 if run is None else 130
        finally:
            stop_all(self.children)
            self.say(f"stopped {len(self.children)} services")
            handles.clear()
        if run is not None and goal_state is not None and goal_state.summary:
            print(goal_state.summary, flush=True)
        return rc

    # ---- the goal, step by step --------------------------------------------------------
    def _goal_step(self, session, run: GoalRun, st: "_GoalState", now: float, t0: float) -> int | None:
        if st.sent_at is None:
            missing = self.expected - self.alive()
            if missing:
                if now - t0 > self.args.startup_timeout:
                    st.summary = (f"FAILED: services not up after {self.args.startup_timeout:g} s: "
                                  f"{' '.join(sorted(missing))}")
                    return 1
                return None
            st.publisher = session.declare_publisher(msgs.key(run.robot, "goal"))
            st.sent_at = now
            st.sim_t0 = _sim_time(session, run.robot)
            self.say(f"goal {run.goal_id}: robot {run.robot} to ({run.x:g}, {run.y:g})")
        if not run.taken and (st.last_put is None or now - st.last_put >= GOAL_REPEAT):
            st.publisher.put(msgs.encode(msgs.Goal(time.time(), run.x, run.y, run.goal_id)))
            st.last_put = now
        if st.deadline is None and run.planned is not None:
            limit = self.args.timeout
            if limit is None:  # evaluate.py's limit T = 20 s + 4 s/m x L*, in wall seconds
                limit = (20.0 + 4.0 * run.planned) / float(self.values["rate"]) + 10.0
            st.deadline = now + limit
            st.limit = limit
        if st.deadline is None and self.args.timeout is not None and now - st.sent_at > self.args.timeout:
            st.deadline = now  # never planned within the timeout
        outcome = run.outcome()
        wall = now - st.sent_at
        if outcome is None and st.deadline is not None and now > st.deadline:
            outcome = ("timeout", f"not reached within {st.limit or self.args.timeout:g} s")
        if outcome is None:
            if now - st.last_report >= 5.0 and run.progress is not None:
                p = run.progress
                self.say(f"goal {run.goal_id}: {p.state}, {p.remaining:.2f} m to go ({p.distance:.2f} m straight)")
                st.last_report = now
            return None
        kind, detail = outcome
        sim_t1 = _sim_time(session, run.robot)
        sim = (sim_t1 - st.sim_t0) if sim_t1 is not None and st.sim_t0 is not None else None
        restarts = sum(c.restarts for c in self.children)
        sim_text = f"{sim:.1f} s sim, " if sim is not None else ""
        planned = f" (planned {run.planned:.2f} m)" if run.planned is not None else ""
        head = "REACHED" if kind == "reached" else "FAILED"
        st.summary = (f"{head} ({run.x:g}, {run.y:g}) {self.values['scenario']} {self.values['method']}: "
                      f"{sim_text}{wall:.1f} s wall, travelled {run.travelled:.2f} m{planned}, "
                      f"modes {run.modes_text()}, restarts {restarts}; {detail}")
        return 0 if kind == "reached" else 1


@dataclass
class _GoalState:
    publisher: Any = None
    sent_at: float | None = None  # [s] monotonic
    last_put: float | None = None
    last_report: float = 0.0
    deadline: float | None = None
    limit: float | None = None
    sim_t0: float | None = None  # [s] robot 0's sim time when the goal was sent
    summary: str = ""


def _sim_time(session, robot: str) -> float | None:
    """Robot ``robot``'s sim time [s] from the sim's status queryable, or None."""
    try:
        for reply in session.get(msgs.status_key(robot, "sim"), timeout=1.0):
            if reply.ok is not None:
                st = msgs.decode(msgs.Status, reply.ok.payload.to_bytes())
                if "sim_time_ms" in st.counters:
                    return st.counters["sim_time_ms"] / 1e3
    except msgs.BadMessage:
        return None
    return None


def _rc_text(rc: int) -> str:
    return f"signal {signal.Signals(-rc).name}" if rc < 0 else f"status {rc}"


def _colour(mode: str) -> bool:
    if mode == "always":
        return True
    if mode == "never":
        return False
    return sys.stdout.isatty() and not os.environ.get("NO_COLOR")


# ---- the subcommands -------------------------------------------------------------------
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
