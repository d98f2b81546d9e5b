"""`swervenav up` / `down`: options checked before anything starts; the real stack on a free
loopback port drives robot 0 to a goal and exits 0, restarts a killed policy (the robot
stops within the deadline meanwhile, then resumes); `down` stops everything, no orphans."""

from __future__ import annotations

import io
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import REPO, free_loopback_port, wait_for

from services import cli
from services.common import msgs
from services.common.robot import ConfigError
from services.launcher import GoalRun, Launcher, Output, Stack, _alive, read_run_state

GOAL = "4.5,17.0"  # 4 m along the open north corridor from S1 task 0's start (see test_services.py)
DEADLINE = 0.3  # [s] the fuzzy watchdog's default
RATE = 4.0


def up_argv(port: int, run_dir: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", "up", "--no-dashboard", "--method", "dwa", "--port", str(port),
            "--run-dir", str(run_dir), "--color", "never", *extra]


def launcher(*argv: str) -> Launcher:
    args = cli.build_parser().parse_args(["up", *argv])
    return Launcher(args, Stack.load(), threading.Event(), Output(io.StringIO(), colour=False))


# ---- before anything starts --------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--task", "999"], "has tasks 0..29"),
    (["--goal", "100,1", "--method", "dwa"], "outside"),
    (["--method", "proposed", "--policy", "/nonexistent/policy"], "no trained policy"),
    (["--scenario", "S9", "--method", "dwa"], "scenario not found"),
    (["--method", "dwa", "--shield"], "--shield applies to --method proposed"),
    (["--method", "teb", "--shield", "dwa"], "--shield applies to --method proposed"),
])
def test_bad_options_are_refused_before_anything_starts(argv, message):
    with pytest.raises(ConfigError, match=message):
        launcher(*argv).preflight()


def test_an_unknown_shield_value_in_stack_yaml_is_refused_before_anything_starts(tmp_path):
    from services.launcher import STACK_FILE

    bad = tmp_path / "stack.yaml"
    bad.write_text(Path(STACK_FILE).read_text().replace('shield: "off"', 'shield: "maybe"'))
    args = cli.build_parser().parse_args(["up"])
    with pytest.raises(ConfigError, match="shield must be one of off, on, dwa, got 'maybe'"):
        Launcher(args, Stack.load(bad), threading.Event(), Output(io.StringIO(), colour=False))


@pytest.mark.parametrize("written, value", [("off", "off"), ("on", "on"), ("dwa", "dwa")])
def test_an_unquoted_shield_switch_in_stack_yaml_means_the_word(tmp_path, written, value):
    """YAML reads unquoted on / off as booleans: the launcher takes them as the words."""
    from services.launcher import STACK_FILE

    edited = tmp_path / "stack.yaml"
    edited.write_text(Path(STACK_FILE).read_text().replace('shield: "off"', f"shield: {written}"))
    args = cli.build_parser().parse_args(["up"])
    one = Launcher(args, Stack.load(edited), threading.Event(), Output(io.StringIO(), colour=False))
    assert one.values["shield"] == value


def test_task_gives_the_start_and_the_goal_and_goal_overrides_it():
    task3_goal = (23.457024183923945, 16.798444599691603)
    assert launcher("--task", "3", "--method", "dwa").preflight() == pytest.approx(task3_goal)
    assert launcher("--task", "3", "--goal", "5,6", "--method", "dwa").preflight() == (5.0, 6.0)
    one = launcher("--task", "3", "--method", "dwa", "--rate", "2", "--robots", "2")
    assert one.values["task"] == "3" and one.values["fuzzy_hz"] == "100" and one.robots == 2
    assert launcher("--method", "dwa").preflight() is None  # plain `up`: keeps running


def test_a_tour_draws_distinct_tasks_by_its_seed_and_excludes_goal_and_task():
    from services.launcher.goal import draw_tour

    assert draw_tour(33, 5, 0) == draw_tour(33, 5, 0) != draw_tour(33, 5, 1)
    assert len(set(draw_tour(33, 5, 0))) == 5 and all(0 <= t < 33 for t in draw_tour(33, 5, 0))
    assert sorted(draw_tour(3, 10, 0)) == [0, 1, 2]  # at most every task once
    one = launcher("--scenario", "S2", "--tour", "4", "--method", "dwa")
    assert one.preflight() is None and one.tour.tasks == draw_tour(33, 4, 0)
    from services.sim.scenario import load_scenario

    task = load_scenario("S2").tasks[one.tour.tasks[0]]
    assert one.tour.starts[0] == pytest.approx(task.start[:2]) and one.tour.goals[0] == pytest.approx(task.goal)
    for extra in (["--task", "3"], ["--goal", "5,6"]):
        with pytest.raises(ConfigError, match="--tour drives its own tasks"):
            launcher("--tour", "2", "--method", "dwa", *extra).preflight()


@pytest.mark.slow
def test_up_tour_drives_each_task_from_its_start_and_sums_up(processes, tmp_path):
    up = processes.start("up", up_argv(free_loopback_port(), tmp_path / "run", "--rate", "4", "--tour", "2",
                                       "--tour-seed", "3"))
    rc = up.wait(240)
    text = processes.log(up)
    from services.launcher.goal import draw_tour

    tasks = draw_tour(30, 2, 3)  # S1 has 30 tasks
    for t in tasks:
        assert f"S1 task {t}" in text and re.search(rf"task +{t}: (REACHED|FAILED)", text), text[-2000:]
    (line,) = [ln for ln in text.splitlines() if ln.startswith("TOUR ")]
    reached = len(re.findall(r"^task +\d+: REACHED", text, re.M))
    assert f"reached {reached} of 2 S1 tasks" in line
    assert rc == (0 if reached == 2 else 1) and ("PASSED" in line) == (rc == 0)


def test_shield_reaches_the_policy_service_command_line():
    def policy_argv(*argv: str) -> tuple[str, ...]:
        one = launcher(*argv)
        (inst,) = [i for i in one.stack.instances(one.values, one.robots, optional=False) if i.name == "policy"]
        return inst.argv

    on, dwa, off = policy_argv("--shield"), policy_argv("--shield", "dwa"), policy_argv()
    assert on[on.index("--shield") + 1] == "on" and off[off.index("--shield") + 1] == "off"
    assert dwa[dwa.index("--shield") + 1] == "dwa"


def test_the_fuzzy_service_gets_the_dwell_the_policy_was_trained_with(tmp_path):
    from services.fuzzy.controller import ControllerSettings
    from services.policy.networks import Actor, Policy

    Policy(Actor(41, 3, 8), {"obs_dim": 41, "act_dim": 3, "hidden": 8, "min_dwell": 2.0}).save(tmp_path / "d2")
    Policy(Actor(41, 3, 8), {"obs_dim": 41, "act_dim": 3, "hidden": 8}).save(tmp_path / "silent")

    def dwell(*argv: str) -> str:
        one = launcher(*argv)
        (inst,) = [i for i in one.stack.instances(one.values, one.robots, optional=False) if i.name.startswith("fuzzy")]
        return inst.argv[inst.argv.index("--min-dwell") + 1]

    from services.evaluate import DEFAULT_POLICY

    shipped = Policy.load(DEFAULT_POLICY).meta.get("min_dwell", ControllerSettings().min_dwell)
    assert dwell() == f"{shipped:g}"  # the shipped policy's own
    assert dwell("--policy", str(tmp_path / "silent")) == f"{ControllerSettings().min_dwell:g}"  # says nothing: the default
    assert dwell("--policy", str(tmp_path / "d2")) == "2"
    assert dwell("--policy", str(tmp_path / "d2"), "--min-dwell", "1") == "1"  # the option wins
    assert dwell("--policy", str(tmp_path / "d2"), "--method", "dwa") == f"{ControllerSettings().min_dwell:g}"
    with pytest.raises(SystemExit):
        launcher("--min-dwell", "-1")


def test_output_prefixes_every_line():
    out = io.StringIO()
    o = Output(out, colour=False)
    o.line("sim", "hello\n")
    o.line("fuzzy.0", "world")
    o.say("ready")
    assert out.getvalue().splitlines() == ["sim       | hello", "fuzzy.0   | world", "up        | ready"]
    coloured = io.StringIO()
    Output(coloured, colour=True).line("sim", "x")
    assert coloured.getvalue().startswith("\x1b[36m")


def test_goal_run_outcome_and_summary_parts():
    class Sample:
        def __init__(self, msg):
            self.payload = type("P", (), {"to_bytes": lambda _self, m=msg: msgs.encode(m)})()

    run = GoalRun(4.5, 17.0)
    run.on_odom(Sample(msgs.Odom(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    run.on_progress(Sample(msgs.Progress(1.0, 7, "active", 9.0, 9.0, 0, "")))  # another goal: ignored
    assert not run.taken
    run.on_progress(Sample(msgs.Progress(1.0, 1, "active", 4.0, 4.0, 0, "")))
    run.on_odom(Sample(msgs.Odom(1.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0)))
    for mode in ("OM", "OM", "OM", "SM"):
        run.on_mode(Sample(msgs.ModeMsg(1.0, mode, {"SM": 0.0, "OM": 1.0, "LM": 0.0, "RM": 0.0})))
    assert run.outcome() is None and run.travelled == pytest.approx(5.0) and run.planned == 4.0
    assert run.modes_text() == "OM 75% SM 25%"
    run.on_progress(Sample(msgs.Progress(1.0, 0, "idle", 0.0, 0.0, 0, "")))  # a restarted planner: no goal
    assert not run.taken and run.resent == 1  # so the launcher sends it again
    run.on_progress(Sample(msgs.Progress(1.0, 1, "active", 3.0, 3.0, 0, "")))
    assert run.taken and run.planned == 4.0  # the first plan stays the reference
    run.on_progress(Sample(msgs.Progress(1.0, 1, "reached", 0.0, 0.1, 0, "within 0.10 m")))
    assert run.outcome() == ("reached", "within 0.10 m")
    run.on_collision(Sample(msgs.Collision(1.0, "pillar_0")))
    assert run.outcome() == ("collision", "collision with pillar_0")


# ---- the real stack ----------------------------------------------------------------------
def children(run_dir: Path) -> dict[str, int]:
    state = read_run_state(run_dir)
    return {n: s["pid"] for n, s in (state or {}).get("services", {}).items() if s.get("pid")}


@pytest.mark.slow
def test_up_then_down_stops_every_process(processes, tmp_path):
    port = free_loopback_port()
    run_dir = tmp_path / "run"
    up = processes.start("up", up_argv(port, run_dir, "--rate", "2"))
    state = wait_for(lambda: (s := read_run_state(run_dir)) and len(s["alive"]) == 4 and s, 40.0,
                     "the stack to come up")
    pids = children(run_dir)
    processes.extra_groups += list(pids.values())
    assert set(pids) == {"sim", "fuzzy.0", "planner", "policy"} and state["port"] == port
    assert state["alive"] == ["fuzzy/0", "planner/0", "policy/0", "sim/0"]
    again = subprocess.run(up_argv(free_loopback_port(), run_dir), capture_output=True, text=True, timeout=60,
                           cwd=REPO)
    assert again.returncode == 2 and "already running" in again.stderr
    down = subprocess.run([sys.executable, "-m", "services.cli", "down", "--run-dir", str(run_dir)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert down.returncode == 0 and "stopped" in down.stdout
    assert up.wait(20) == 0
    assert not any(_alive(pid) for pid in pids.values()), "a service outlived `swervenav down`"
    assert not (run_dir / "up.json").exists() and not (run_dir / "up.pid").exists()
    log = processes.log(up)
    assert "all 4 services up" in log and "stopped 4 services" in log


# Kill -9 -> zero wheel speed in the sim: the chain of deadlines the kill trips, then the
# wheels brake (at rate 4 that takes < 0.15 s) + bus latency.
WAYPOINT_TIMEOUT = 0.5  # [s] the policy's default
STOP_WITHIN = {
    "policy": DEADLINE + 0.45,  # no cmd_vel: the fuzzy watchdog
    "fuzzy.0": DEADLINE + 0.45,  # no wheel_cmd: the sim's watchdog
    "planner": WAYPOINT_TIMEOUT + DEADLINE + 0.45,  # no waypoint: the policy idles, then the fuzzy watchdog
    "sim": 5.0,  # the world dies with it; the restarted sim reports the robot at rest at its task start
}


@pytest.mark.slow
@pytest.mark.parametrize("victim", sorted(STOP_WITHIN))
def test_up_task_survives_a_killed_service_and_exits_0_on_arrival(processes, tmp_path, victim):
    from services.common.bus import open_session

    port = free_loopback_port()
    run_dir = tmp_path / "run"
    up = processes.start("up", up_argv(port, run_dir, "--task", "0", "--goal", GOAL, "--rate", str(RATE)))
    wait_for(lambda: read_run_state(run_dir), 30.0, "the launcher's router")  # up.json: the router is up
    session = open_session(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    lock = threading.Lock()
    wheels: list[tuple[float, float]] = []  # (monotonic receive time, max |rim speed|)
    odom: list[msgs.Odom] = []

    def on_wheels(sample):
        w = msgs.decode(msgs.WheelState, sample.payload.to_bytes())
        with lock:
            wheels.append((time.monotonic(), max(map(abs, w.speed))))

    def on_odom(sample):
        with lock:
            odom.append(msgs.decode(msgs.Odom, sample.payload.to_bytes()))

    try:
        handles = [session.declare_subscriber(msgs.key("0", "wheel_state"), on_wheels),
                   session.declare_subscriber(msgs.key("0", "odom"), on_odom)]

        def speed_since(t0: float, pred) -> float | None:
            with lock:
                return next((t for t, s in wheels if t > t0 and pred(s)), None)

        def moved() -> float:
            with lock:
                return math.dist((odom[0].x, odom[0].y), (odom[-1].x, odom[-1].y)) if odom else 0.0

        wait_for(lambda: moved() > 0.5 and speed_since(time.monotonic() - 0.2, lambda s: s > 0.1), 60.0,
                 "robot 0 to drive off")
        pids = children(run_dir)
        processes.extra_groups += list(pids.values())
        t_kill = time.monotonic()
        os.kill(pids[victim], signal.SIGKILL)
        t_stop = wait_for(lambda: speed_since(t_kill, lambda s: s < 0.02), 5.0, "the wheels to stop")
        stopped_after = t_stop - t_kill
        assert stopped_after < STOP_WITHIN[victim], f"the wheels stopped {stopped_after:.2f} s after the kill"
        new = wait_for(lambda: (p := children(run_dir).get(victim)) not in (None, pids[victim]) and p,
                       10.0, f"the launcher to restart {victim}")
        processes.extra_groups.append(new)
        t_resume = wait_for(lambda: speed_since(t_stop, lambda s: s > 0.1), 20.0, "robot 0 to resume")
        others = {n: pid for n, pid in children(run_dir).items() if n != victim}
        assert others == {n: pid for n, pid in pids.items() if n != victim}, "a service that was not killed restarted"
        rc = up.wait(60)
        out = processes.log(up)
        assert rc == 0, out[-3000:]
        summary = [line for line in out.splitlines() if line.startswith("REACHED")]
        assert summary and "restarts 1" in summary[0] and "travelled" in summary[0] and "modes" in summary[0]
        assert f"{victim} exited (signal SIGKILL)" in out
        assert out.count("exited (signal") == 1, out[-3000:]
        print(f"{victim}: wheels stopped {stopped_after:.2f} s after the kill, resumed {t_resume - t_stop:.2f} s later; "
              f"{summary[0]}")
        assert not any(_alive(pid) for pid in [*pids.values(), new])
        handles.clear()
    finally:
        session.close()
