"""Fleet load: N robots in one world at 10 Hz for minutes, the whole stack as `swervenav up` runs it.

`swervenav up --robots N --method proposed --no-dashboard` on a free port: one sim
(N robots in one pybullet world, real time), one planner and one policy process for
all N (the policy batches the robots whose scans arrive together), N fuzzy processes,
the router in the launcher. Every robot drives its task back and forth (a new goal
each time one is reached, fails or collides) for the whole run. Measured, from the
services' own status queryables and /proc:

- loop latency per robot (the sim's ``loop.*``: scan published -> the wheel command
  that answers it), p99 over all robots, and the answers later than one scan period
  (100 ms, the deadline) as missed deadlines; sim overruns (steps later than a period);
- message loss on the reliable keys: published by one side minus received by the other
  (scan sim -> policy, cmd_vel policy -> fuzzy, wheel_cmd fuzzy -> sim), plus inbox
  drops (``dropped.queue_full``);
- memory: the resident set of every process after the warm-up and at the end.

``max_robots``: the largest N of the sweep that still meets the deadlines (no missed
deadline, no sim overrun, p99 under the period). Peer: the method's 10 Hz budget.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_loop import ROOT, _free_port
from benchmarks.common import table

SCENARIO = "S2"  # its task starts hold 18 robots apart (S1: 6, S3: 12)
PERIOD_MS = 100.0  # [ms] the 10 Hz control period: the deadline of each scan's answer
FULL = {"robots": 10, "seconds": 180.0, "sweep": (14, 18), "sweep_seconds": 45.0}
QUICK = {"robots": 2, "seconds": 20.0, "sweep": (), "sweep_seconds": 0.0}  # smoke run: no sweep


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class _Fleet:
    """One `swervenav up --robots N` and the bench's session on its router."""

    def __init__(self, robots: int, method: str = "proposed"):
        self.robots = robots
        self.port = _free_port()
        self.run_dir = Path(tempfile.mkdtemp(prefix="swervenav-load-"))
        argv = [sys.executable, "-m", "services.cli", "up", "--no-dashboard", "--robots", str(robots), "--scenario",
                SCENARIO, "--method", method, "--port", str(self.port), "--run-dir", str(self.run_dir),
                "--color", "never"]
        self.log = open(self.run_dir / "up.log", "wb")
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONPATH": str(ROOT)})
        self.session = None
        self.goal_id = 100

    def __enter__(self) -> _Fleet:
        from services.common.bus import open_session
        from services.launcher import read_run_state

        end = time.monotonic() + 60.0
        while read_run_state(self.run_dir) is None:
            self._check()
            if time.monotonic() > end:
                raise RuntimeError("the launcher did not come up")
            time.sleep(0.2)
        self.session = open_session(mode="client", connect=(f"tcp/127.0.0.1:{self.port}",))
        expected = 3 * self.robots + self.robots  # sim, planner, policy per robot + one fuzzy each
        while len(self.alive()) < expected:
            self._check()
            if time.monotonic() > end + 60.0:
                raise RuntimeError(f"only {sorted(self.alive())} up")
            time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
        subprocess.run([sys.executable, "-m", "services.cli", "down", "--run-dir", str(self.run_dir)], cwd=ROOT,
                       capture_output=True, timeout=60)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()

    def _check(self) -> None:
        if self.proc.poll() is not None:
            tail = (self.run_dir / "up.log").read_text(errors="replace")[-3000:]
            raise RuntimeError(f"swervenav up exited {self.proc.returncode}:\n{tail}")

    def alive(self) -> set[str]:
        from services.common import msgs

        replies = self.session.liveliness().get(f"{msgs.PREFIX}/alive/**", timeout=1.0)
        return {str(r.ok.key_expr) for r in replies if r.ok is not None}

    def status(self, service: str, robot: str):
        from services.common import msgs

        for r in self.session.get(msgs.status_key(robot, service), timeout=3.0):
            if r.ok is not None:
                return msgs.decode(msgs.Status, r.ok.payload.to_bytes())
        return None

    def pids(self) -> dict[str, int]:
        from services.launcher import read_run_state

        state = read_run_state(self.run_dir) or {}
        out = {n: s["pid"] for n, s in state.get("services", {}).items() if s.get("pid")}
        out["launcher+router"] = self.proc.pid
        return out

    def rss(self) -> dict[str, int]:
        return {n: _rss_kb(pid) for n, pid in self.pids().items()}

    def cpu(self) -> dict[str, float]:
        return {n: _cpu_s(pid) for n, pid in self.pids().items()}


def _drive(fleet: _Fleet, seconds: float) -> dict[str, object]:
    """Keep every robot driving between its task's start and goal for ``seconds``; the figures."""
    from services.common import msgs
    from services.sim.scenario import load_scenario

    scn = load_scenario(SCENARIO)
    ids = [str(i) for i in range(fleet.robots)]
    tasks = {rid: scn.tasks[int(fleet.status("sim", rid).params["task"])] for rid in ids}
    pubs = {rid: fleet.session.declare_publisher(msgs.key(rid, "goal")) for rid in ids}
    progress: dict[str, msgs.Progress] = {}

    def on_progress(sample) -> None:
        try:
            p = msgs.decode(msgs.Progress, sample.payload.to_bytes())
        except msgs.BadMessage:
            return
        progress[msgs.parse_key(str(sample.key_expr))[0]] = p

    sub = fleet.session.declare_subscriber(msgs.any_robot_key("progress"), on_progress)  # noqa: F841
    target = {rid: 1 for rid in ids}  # 1: the task's goal, 0: its start
    sent: dict[str, int] = {}
    goals = 0

    def send(rid: str) -> None:
        nonlocal goals
        fleet.goal_id += 1
        t = tasks[rid]
        x, y = t.goal if target[rid] else t.start[:2]
        pubs[rid].put(msgs.encode(msgs.Goal(time.time(), float(x), float(y), fleet.goal_id)))
        sent[rid] = fleet.goal_id
        goals += 1

    for rid in ids:
        send(rid)
    time.sleep(10.0)  # warm-up: plans made, every robot moving
    rss0, cpu0 = fleet.rss(), fleet.cpu()
    before = _counters(fleet, ids)
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        fleet._check()
        for rid in ids:
            p = progress.get(rid)
            if p is not None and p.goal_id == sent[rid] and p.state in ("reached", "failed"):
                target[rid] ^= 1
                send(rid)
        time.sleep(0.25)
    wall = time.monotonic() - t0
    after = _counters(fleet, ids)
    rss1, cpu1 = fleet.rss(), fleet.cpu()
    out = _figures(fleet.robots, wall, before, after, rss0, rss1, goals)
    # CPU share per kind of process (fuzzy.* summed): where the two cores go.
    share: dict[str, float] = {}
    for name, t1 in cpu1.items():
        kind = name.split(".")[0]
        share[kind] = share.get(kind, 0.0) + (t1 - cpu0.get(name, t1)) / wall
    out["cpu_cores"] = {k: round(v, 3) for k, v in sorted(share.items())}
    return out


def _counters(fleet: _Fleet, ids: list[str]) -> dict[str, object]:
    sims = {rid: fleet.status("sim", rid).counters for rid in ids}
    fuzzy = {rid: fleet.status("fuzzy", rid).counters for rid in ids}
    return {"sim": sims, "fuzzy": fuzzy, "policy": fleet.status("policy", "0").counters,
            "planner": fleet.status("planner", "0").counters}


def _delta(after: dict[str, int], before: dict[str, int], name: str) -> int:
    return after.get(name, 0) - before.get(name, 0)


def _figures(n: int, wall: float, b: dict, a: dict, rss0: dict[str, int], rss1: dict[str, int],
             goals: int) -> dict[str, object]:
    ids = list(a["sim"])
    sim0, sim1 = b["sim"][ids[0]], a["sim"][ids[0]]  # the sim's totals are in every robot's status
    answers = sum(_delta(a["sim"][r], b["sim"][r], "loop.answers") for r in ids)
    late = sum(_delta(a["sim"][r], b["sim"][r], "loop.late") for r in ids)
    scans = sum(_delta(a["sim"][r], b["sim"][r], "scans") for r in ids)
    p99s = [a["sim"][r].get("loop.p99_us", 0) / 1e3 for r in ids]
    p50s = [a["sim"][r].get("loop.p50_us", 0) / 1e3 for r in ids]
    fz = lambda name: sum(_delta(a["fuzzy"][r], b["fuzzy"][r], name) for r in ids)  # noqa: E731
    pol = lambda name: _delta(a["policy"], b["policy"], name)  # noqa: E731
    loss = {
        "scan": _delta(sim1, sim0, "published.scan") - pol("received.scan"),
        "cmd_vel": pol("published.cmd_vel") - fz("received.cmd_vel"),
        "wheel_cmd": fz("published.wheel_cmd") - _delta(sim1, sim0, "received.wheel_cmd"),
    }
    sent = {"scan": _delta(sim1, sim0, "published.scan"), "cmd_vel": pol("published.cmd_vel"),
            "wheel_cmd": fz("published.wheel_cmd")}
    queue_full = (_delta(sim1, sim0, "dropped.queue_full") + pol("dropped.queue_full") + fz("dropped.queue_full"))
    overruns = _delta(sim1, sim0, "overruns")
    steps = _delta(sim1, sim0, "steps")
    p99 = float(max(p99s)) if p99s else float("nan")
    meets = late == 0 and overruns == 0 and p99 < PERIOD_MS and answers > 0
    return {
        "robots": n, "seconds": round(wall, 1), "goals_sent": goals, "scans": scans, "answers": answers,
        "answered_share": answers / scans if scans else 0.0, "missed_deadlines": late,
        "p50_ms": float(np.median(p50s)) if p50s else float("nan"), "p99_ms": p99,
        "sim_steps_per_s": steps / wall, "sim_overruns": overruns, "loss": loss, "sent": sent,
        "queue_full_drops": queue_full, "rss_start_mb": sum(rss0.values()) / 1024,
        "rss_end_mb": sum(rss1.values()) / 1024,
        "rss_growth_mb": {k: (rss1.get(k, 0) - v) / 1024 for k, v in rss0.items()},
        "collisions": _delta(sim1, sim0, "collisions"), "meets_deadlines": meets,
    }


def measure(quick: bool = False) -> dict[str, object]:
    plan = QUICK if quick else FULL
    with _Fleet(plan["robots"]) as fleet:
        main = _drive(fleet, plan["seconds"])
    # Then the largest fleet that meets the deadlines: bigger fleets after a passing run until
    # one fails, smaller ones after a failing run until one passes.
    up = bool(main["meets_deadlines"])
    sizes = plan["sweep"] if up else tuple(n for n in (8, 6, 4, 2) if n < plan["robots"])
    best = plan["robots"] if up else 0
    sweep: list[dict[str, object]] = []
    for n in sizes:
        try:
            with _Fleet(n) as fleet:
                row = _drive(fleet, plan["sweep_seconds"] or plan["seconds"])
        except RuntimeError as exc:  # e.g. the scenario's starts hold fewer robots
            sweep.append({"robots": n, "error": str(exc).splitlines()[-1][:200]})
            break
        sweep.append(row)
        if up and not row["meets_deadlines"]:
            break
        if row["meets_deadlines"]:
            best = n
            if not up:
                break
    return {**main, "max_robots": best, "sweep": sweep, "period_ms": PERIOD_MS}


def render(f: dict[str, object]) -> str:
    loss = f["loss"]
    lost = sum(max(v, 0) for v in loss.values())  # type: ignore[union-attr]
    sent = sum(f["sent"].values())  # type: ignore[union-attr]
    rows = [
        ("robots x seconds", f"{f['robots']} x {f['seconds']:.0f} s", "", ""),
        ("loop p99 over robots [ms]", f"{f['p99_ms']:.1f}", f"paper budget {PERIOD_MS:.0f}",
         f"{f['p99_ms'] / PERIOD_MS:.2f}x"),
        ("loop median [ms]", f"{f['p50_ms']:.1f}", "", ""),
        ("missed deadlines (answer > 100 ms)", f"{f['missed_deadlines']} of {f['answers']}", "0", ""),
        ("scans answered", f"{100 * f['answered_share']:.1f} %", "", ""),
        ("sim steps/s, overruns", f"{f['sim_steps_per_s']:.1f}, {f['sim_overruns']}", "40, 0", ""),
        ("lost on reliable keys", f"{lost} of {sent}", "0", ""),
        ("inbox drops (queue full)", str(f["queue_full_drops"]), "0", ""),
        ("RSS all processes start -> end [MB]", f"{f['rss_start_mb']:.0f} -> {f['rss_end_mb']:.0f}", "", ""),
        ("largest fleet meeting the deadlines", str(f["max_robots"]), "", ""),
    ]
    out = [table(rows, f"load: {f['robots']} robots in one world at 10 Hz ({SCENARIO}, shipped policy)")]
    out.append("CPU cores used (of 2): " + ", ".join(f"{k} {v:.2f}" for k, v in f["cpu_cores"].items()))
    for r in f["sweep"]:  # type: ignore[union-attr]
        if "error" in r:
            out.append(f"  sweep {r['robots']} robots: {r['error']}")
        else:
            out.append(f"  sweep {r['robots']} robots: p99 {r['p99_ms']:.1f} ms, missed {r['missed_deadlines']}, "
                       f"overruns {r['sim_overruns']}, {r['sim_steps_per_s']:.1f} steps/s -> "
                       f"{'meets' if r['meets_deadlines'] else 'misses'} the deadlines")
    return "\n".join(out)


if __name__ == "__main__":
    print(json.dumps(measure(quick="--quick" in sys.argv), indent=2))
