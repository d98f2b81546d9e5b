"""One ``swervenav up``: the Zenoh router in-process, every service of the stack started
and supervised, liveliness reported, world resets followed, ``up.json`` kept current,
and the goal of ``--goal`` / ``--task`` driven (the steps: :mod:`services.launcher`)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import zenoh

from services.common import msgs, pidfile
from services.common.bus import BusConfigError, open_router
from services.common.robot import ConfigError
from services.common.secure import credentials_path
from services.launcher.goal import GoalRun, GoalSender, TourSender, draw_tour
from services.launcher.rundir import RunDir, default_run_dir
from services.common.stack import ROOT, Instance, ServiceSpec, Stack
from services.launcher.stack import launch_values
from services.launcher.supervisor import Child, Output, restart_exited, stop_all, use_colour


def with_credentials(stack: Stack, bus_dir: Path) -> Stack:
    """``up --secure``: every service's argv also names its own credentials file."""
    def creds(name: str) -> tuple[str, ...]:  # braces doubled: args are format templates
        return "--zenoh-credentials", str(credentials_path(bus_dir, name)).replace("{", "{{").replace("}", "}}")

    return replace(stack, services={n: s if s.builtin else replace(s, args=(*s.args, *creds(n)))
                                    for n, s in stack.services.items()})


def _trained_dwell(policy: str) -> float | None:
    """``min_dwell`` of a policy's policy.json (``swervenav train --min-dwell``), None if unsaid or unreadable."""
    try:
        meta = json.loads((Path(policy) / "policy.json").read_text())
        v = meta.get("min_dwell")
        return float(v) if v is not None and math.isfinite(float(v)) and float(v) >= 0 else None
    except (OSError, ValueError, TypeError, AttributeError):
        return None  # preflight reports a missing policy; a bad file fails in the policy service


class Launcher:
    """One ``swervenav up``: router, children, supervision, optional goal run."""

    def __init__(self, args: argparse.Namespace, stack: Stack, stop_event: threading.Event,
                 output: Output | None = None):
        self.args = args
        self.stack = stack
        self.stop_event = stop_event
        self.output = output or Output(sys.stdout, use_colour(args.color))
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
        self.values = launch_values(stack, port=args.port, scenario=scenario, robots=args.robots, task=args.task,
                                      rate=args.rate, method=args.method, policy=policy,
                                      shield=getattr(args, "shield", None),
                                      min_dwell=None if min_dwell is None else f"{min_dwell:g}",
                                      dashboard_port=args.dashboard_port, api_port=args.api_port)
        from services.planner.shield import SHIELD_MODES  # here: every `swervenav` command imports this module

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
            if getattr(args, "record", None) is not None:
                raise ConfigError("--record does not run on the --secure bus yet (the recorder has no identity "
                                  "in its ACL): record with `swervenav record --zenoh-credentials FILE` instead")
        self.children: list[Child] = []
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._dirty = threading.Event()
        self.expected: set[str] = set()
        self._reset: msgs.Reset | None = None  # the newest world reset, applied by the main loop
        self._reset_id = -1
        self.tour: TourSender | None = None  # --tour: set by preflight

    def say(self, text: str) -> None:
        self.output.say(text)

    # ---- checks before starting anything ---------------------------------------------
    def preflight(self) -> tuple[float, float] | None:
        """Validate the options against the scenario and the method; the goal, if any."""
        from services.sim.scenario import load_scenario  # here: every `swervenav` command imports this module

        scenario = load_scenario(self.values["scenario"])
        goal = None
        task = int(self.values.get("task", "0"))
        if self.args.task is not None and task >= len(scenario.tasks):
            raise ConfigError(f"--task {task}: {scenario.name} has tasks 0..{len(scenario.tasks) - 1}")
        if getattr(self.args, "tour", None) is not None:
            if self.args.goal is not None or self.args.task is not None:
                raise ConfigError("--tour drives its own tasks: not with --goal or --task")
            tasks = draw_tour(len(scenario.tasks), self.args.tour, self.args.tour_seed)
            self.tour = TourSender(tasks, [tuple(scenario.tasks[t].start[:2]) for t in tasks],
                                   [tuple(float(v) for v in scenario.tasks[t].goal) for t in tasks],
                                   self.args.startup_timeout, self.args.timeout, self.say)
            return None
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
        rc, changed = restart_exited(self.children, now, self.say)
        if rc is not None:
            return rc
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

    def _recorder(self, env: dict[str, str]) -> Child | None:
        """The recorder of ``--record DIR`` (a tap on the bus, not a node of stack.yaml's graph)."""
        out = getattr(self.args, "record", None)
        if out is None:
            return None
        spec = ServiceSpec("recorder", "services.record", optional=True)
        argv = ("services.record", "--out-dir", str(Path(out).resolve()), "--quiet", "--connect", self.endpoint)
        return Child(Instance("recorder", spec, None, argv), self.output, env, ROOT)

    def _wait_token(self, who: str, timeout: float) -> bool:
        """Wait until liveliness token ``<service>/<robot>`` is up (False after ``timeout`` s)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.stop_event.is_set():
            if who in self.alive():
                return True
            self.stop_event.wait(0.05)
        return False

    def _run(self, session, goal: tuple[float, float] | None) -> int:
        t0 = time.monotonic()
        self.say(f"zenoh router on {self.endpoint} (scouting off); stack {self.stack.source}")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        instances = self.stack.instances(self.values, self.robots, optional=not self.args.no_dashboard)
        skipped = [s.name for s in self.stack.services.values()
                   if s.optional and (self.args.no_dashboard or not s.available())]
        self.children = [Child(i, self.output, env, ROOT) for i in instances]
        recorder = self._recorder(env)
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
        if recorder is not None:  # first, so the file holds the services' first messages too
            recorder.start()
            self._wait_token("recorder/all", 15.0)
            self.children.insert(0, recorder)
        for c in self.children:
            if c is not recorder:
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
        sender = None if run is None else GoalSender(run, self.args.startup_timeout, self.args.timeout, self.say)
        if self.tour is not None:
            r = "0"
            handles += [session.declare_subscriber(msgs.key(r, "progress"), self.tour.on_progress),
                        session.declare_subscriber(msgs.key(r, "collision"), self.tour.on_collision),
                        session.declare_subscriber(msgs.key(r, "odom"), self.tour.on_odom),
                        session.declare_subscriber(msgs.key(r, "mode"), self.tour.on_mode)]
            sender = self.tour
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                self.apply_reset(env)
                rc = self.supervise(now)
                if rc is not None:
                    break
                self.report_alive(t0, reported)
                if sender is not None:
                    rc = sender.step(session, now, t0, self.expected - self.alive(), self.values,
                                     sum(c.restarts for c in self.children))
                    if rc is not None:
                        break
                self.stop_event.wait(0.05)
            else:
                self.say("stopping (signal or `swervenav down`)")
                rc = 0 if sender is None else 130
        finally:
            stop_all([c for c in self.children if c is not recorder])
            if recorder is not None:  # last: it keeps the services' final messages (a last protective stop)
                stop_all([recorder])
            self.say(f"stopped {len(self.children)} services")
            handles.clear()
        if sender is not None and sender.summary:
            print(sender.summary, flush=True)
        return rc
