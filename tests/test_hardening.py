"""Files and processes (issue 28): `down` signals only the launcher it recorded, `train` never
replaces an earlier run unasked, files are replaced atomically, out-of-range input is refused
(exit 2, the limit named) instead of clamped, and a huge map is refused before any grid is built."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from conftest import REPO

from services.cli import main
from services.common import atomic, pidfile
from services.common.robot import ConfigError, default_robot

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def swervenav(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    return lines[0]


# ---- `swervenav down` and pid reuse ----------------------------------------------------------
@pytest.fixture
def bystander():
    """An unrelated process (what a reused pid names): it must survive `swervenav down`."""
    proc = subprocess.Popen(["sleep", "60"])
    yield proc
    proc.kill()
    proc.wait()


def write_up_json(run_dir: Path, state: dict) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "up.pid").write_text(f"{state['pid']}\n")
    (run_dir / "up.json").write_text(json.dumps({"port": 7447, "services": {}, **state}))


LAUNCHER_CMDLINE = [sys.executable, "-m", "services.cli", "up", "--no-dashboard"]


@pytest.mark.parametrize("recorded", ["another start time and command line", "another command line",
                                      "another start time", "no identity (an older up.json)"])
def test_down_does_not_kill_the_process_a_stale_up_json_names(tmp_path, bystander, recorded):
    real = pidfile.identify(bystander.pid)
    assert real is not None
    state = {
        "another start time and command line": {"start_ticks": real.start_ticks - 500, "cmdline": LAUNCHER_CMDLINE},
        "another command line": {"start_ticks": real.start_ticks, "cmdline": LAUNCHER_CMDLINE},
        "another start time": {"start_ticks": real.start_ticks - 1, "cmdline": list(real.cmdline)},
        "no identity (an older up.json)": {},
    }[recorded]
    run_dir = tmp_path / "run"
    write_up_json(run_dir, {"pid": bystander.pid, **state})
    down = swervenav("down", "--run-dir", str(run_dir), "--timeout", "2")
    time.sleep(0.2)
    assert bystander.poll() is None, f"`swervenav down` killed an unrelated process ({recorded})"
    assert down.returncode == 2, down.stdout + down.stderr
    line = one_error_line(down.stderr)
    assert f"pid {bystander.pid}" in line and "not signalling it" in line and "stale" in line
    assert not (run_dir / "up.json").exists() and not (run_dir / "up.pid").exists()  # stale files removed


def test_down_stops_the_launcher_that_wrote_up_json(tmp_path):
    """A process that wrote up.json with the launcher's own code is the one `down` stops."""
    run_dir = tmp_path / "run"
    code = ("import sys, threading, time; from services import cli; from services.launcher import Launcher, Stack; "
            f"args = cli.build_parser().parse_args(['up', '--no-dashboard', '--method', 'dwa', '--run-dir', {str(run_dir)!r}]); "
            "l = Launcher(args, Stack.load(), threading.Event()); l.run_dir.path.mkdir(parents=True); "
            "l.write_state(); print('ready', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        state = json.loads((run_dir / "up.json").read_text())
        assert state["pid"] == proc.pid
        assert state["start_ticks"] == pidfile.start_ticks(proc.pid)
        assert state["cmdline"] == [sys.executable, "-c", code]
        down = swervenav("down", "--run-dir", str(run_dir), "--timeout", "5")
        assert down.returncode == 0 and "stopped" in down.stdout, down.stderr
        assert proc.wait(5) == -signal.SIGTERM
        assert not (run_dir / "up.json").exists()
    finally:
        proc.kill()
        proc.wait()


def test_process_identity_reads_proc():
    me = pidfile.identify(os.getpid())
    assert me is not None and me.pid == os.getpid() and me.cmdline[1:3] == ("-m", "pytest")
    assert pidfile.mismatch(me) is None
    assert pidfile.ProcessIdentity.from_dict(me.to_dict()) == me
    assert "reused" in pidfile.mismatch(pidfile.ProcessIdentity(me.pid, me.start_ticks + 1, me.cmdline))
    # the command name (field 2) may hold spaces and parentheses
    stat = "42 (a) b (c) S" + " 0" * 18 + " 123456 99 7"  # fields 3, 4-21, 22, ...
    assert pidfile.parse_start_ticks(stat) == 123456
    for bad in ({"pid": 1}, {"pid": True, "start_ticks": 1, "cmdline": ["x"]}, {"pid": 1, "start_ticks": 1, "cmdline": []},
                {"pid": 1, "start_ticks": "1", "cmdline": ["x"]}, None):
        assert pidfile.ProcessIdentity.from_dict(bad) is None


# ---- `swervenav train --out` -------------------------------------------------------------------
def earlier_run(out: Path) -> None:
    (out / "tb").mkdir(parents=True)
    (out / "policy.json").write_text('{"old": true}')
    (out / "config.json").write_text('{"old": true}')
    (out / "tb" / "events.out.tfevents.1.old").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")


def test_train_refuses_a_non_empty_out(tmp_path, capsys):
    out = tmp_path / "run"
    earlier_run(out)
    assert main(["train", "--out", str(out), "--episodes", "1", "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(out) in line and "--resume" in line and "--force" in line
    assert (out / "policy.json").read_text() == '{"old": true}'
    (tmp_path / "file").write_text("x")  # not a directory: refused even with --force
    assert main(["train", "--out", str(tmp_path / "file"), "--force", "--no-progress"]) == 2
    assert "not a directory" in one_error_line(capsys.readouterr().err)


def test_train_force_passes_the_check_and_clears_only_the_runs_files(tmp_path, capsys):
    from services.policy.train import clear_run

    out = tmp_path / "run"
    earlier_run(out)
    # --force gets past the out check (to the next one); nothing is touched before every check passed
    assert main(["train", "--out", str(out), "--force", "--init-actor", str(tmp_path / "none"), "--no-progress"]) == 2
    assert "--init-actor" in one_error_line(capsys.readouterr().err)
    assert (out / "policy.json").is_file()
    clear_run(out)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == ["notes.txt", "tb"]


@pytest.mark.slow
def test_train_force_replaces_an_earlier_run(tmp_path):
    out = tmp_path / "run"
    earlier_run(out)
    p = swervenav("train", "--out", str(out), "--force", "--episodes", "1", "--envs", "2", "--max-updates", "1",
                  "--no-progress", timeout=300)
    assert p.returncode == 0, p.stderr
    assert "obs_dim" in json.loads((out / "policy.json").read_text())
    assert not (out / "tb" / "events.out.tfevents.1.old").exists() and (out / "notes.txt").read_text() == "mine"
    assert not list(out.glob(".*.tmp*"))


# ---- atomic writes -----------------------------------------------------------------------------
def test_atomic_write_replaces_and_a_failure_keeps_the_old_file(tmp_path):
    path = tmp_path / "result.json"
    atomic.write_text(path, "old")
    atomic.write_text(path, "new")
    assert path.read_text() == "new"
    with pytest.raises(RuntimeError), atomic.atomic_path(path) as tmp:
        tmp.write_text("half a fi")
        raise RuntimeError("disk gone")
    assert path.read_text() == "new"
    ckpt = tmp_path / "policy.pt"
    atomic.write_bytes(ckpt, b"old weights")
    with pytest.raises(Exception), atomic.atomic_path(ckpt) as tmp:  # torch.save dies part-way through
        torch.save({"w": torch.zeros(1000), "f": lambda: 0}, tmp)
    assert ckpt.read_bytes() == b"old weights"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt", "result.json"]  # no temp file behind


def test_atomic_write_survives_a_kill_mid_write(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("old\n")
    code = ("import sys, time; from services.common import atomic\n"
            f"with atomic.atomic_path({str(path)!r}) as tmp:\n"
            "    f = tmp.open('w'); f.write('partial'); f.flush(); print('writing', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.kill()
    proc.wait()
    assert path.read_text() == "old\n"
    assert [p.name.startswith(".metrics.csv.") for p in tmp_path.iterdir() if p != path] == [True]


def test_atomic_write_keeps_the_mode_and_the_format(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = tmp_path / "curves.png"
    atomic.write_bytes(path, b"")
    os.chmod(path, 0o640)
    fig, _ = plt.subplots()
    with atomic.atomic_path(path) as tmp:  # savefig picks the format from the temp name's suffix
        fig.savefig(tmp)
    plt.close(fig)
    assert path.read_bytes()[:8] == PNG_MAGIC and (path.stat().st_mode & 0o777) == 0o640
    umask = os.umask(0o022)
    os.umask(umask)
    atomic.write_text(tmp_path / "new.json", "{}")
    assert (tmp_path / "new.json").stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_failed_policy_save_leaves_the_old_policy_whole(tmp_path):
    from services.policy.networks import Actor, Policy

    Policy(Actor(4, 3, 8), {"obs_dim": 4, "act_dim": 3, "hidden": 8}).save(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(TypeError):
        Policy(Actor(4, 3, 8), {"obs_dim": 4, "act_dim": 3, "hidden": 8, "bad": object()}).save(tmp_path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert Policy.load(tmp_path).meta["hidden"] == 8


# ---- out-of-range input: refused, never clamped --------------------------------------------------
def test_fuzzy_refuses_a_command_beyond_the_robots_limits_as_a_subprocess():
    p = swervenav("fuzzy", "1e308", "0", "0")
    assert p.returncode == 2 and p.stdout == ""
    line = one_error_line(p.stderr)
    assert "VX" in line and "vx_max" in line and "0.75" in line


@pytest.mark.parametrize("values, needle", [
    (["0.76", "0", "0"], "+-0.75 m/s"), (["0", "0.36", "0"], "+-0.35 m/s"), (["--", "0", "0", "-0.33"], "+-0.32 rad/s"),
    (["--", "-1e308", "0", "0"], "vx_max"),
])
def test_fuzzy_refuses_each_axis_beyond_its_limit(capsys, values, needle):
    assert main(["fuzzy", *values]) == 2
    out, err = capsys.readouterr()
    assert out == "" and needle in one_error_line(err)


def test_fuzzy_accepts_the_limits_themselves_and_follows_the_robot_file(tmp_path, capsys, monkeypatch):
    import io

    r = default_robot()
    assert main(["fuzzy", "--json", "--", str(-r.vx_max), str(r.vy_max), "0"]) == 0
    capsys.readouterr()
    fast = tmp_path / "fast.yaml"
    fast.write_text(yaml.safe_dump(r.to_dict() | {"vx_max": 2.0}))
    assert main(["fuzzy", "--json", "--robot", str(fast), "1.5", "0", "0"]) == 0
    assert json.loads(capsys.readouterr().out)["twist"][0] == pytest.approx(1.5)
    monkeypatch.setattr(sys, "stdin", io.StringIO("0.5 0 0\n0.9 0 0\n0 0.3 0\n"))
    assert main(["fuzzy", "-"]) == 2
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == 2 and "line 2" in one_error_line(err) and "vx_max" in err


@pytest.mark.parametrize("argv, needle", [
    (["train", "--episodes", "0"], "--episodes"),
    (["train", "--time-limit", "nan"], "--time-limit"),
    (["train", "--init-std", "1e-5"], "0.0002"),
    (["ablation", "--time-limit", "-1"], "--time-limit"),
    (["ablation", "--seeds", "0,-1"], "--seeds"),
    (["eval", "--scenario", "S1", "--trials", "31", "--method", "dwa", "--backend", "fast"], "S1, which has 30 tasks"),
    (["eval", "--lookahead", "inf", "--method", "dwa"], "--lookahead"),
    (["eval", "--min-dwell", "inf", "--method", "dwa"], "--min-dwell"),
    (["eval", "--clearance-weight", "inf", "--method", "dwa"], "--clearance-weight"),
])
def test_cli_numbers_out_of_range_exit_2_with_a_message(tmp_path, capsys, argv, needle):
    if argv[0] in ("train", "ablation"):
        argv = [*argv, "--out", str(tmp_path / "never"), "--no-progress"]
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    assert needle in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("argv", [["train", "--seed", "-1"], ["eval", "--seed", "-1"], ["eval", "--workers", "0"],
                                  ["train", "--seed", str(2**64)]])
def test_argparse_refuses_out_of_range_integers(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert argv[1] in capsys.readouterr().err


# ---- map size ------------------------------------------------------------------------------------
def huge_scenario(tmp_path: Path, side: float = 1e5) -> Path:
    path = tmp_path / "huge.yaml"
    path.write_text(yaml.safe_dump({"name": "huge", "bounds": [0, 0, side, side],
                                    "tasks": [{"start": [1, 1, 0], "goal": [5, 5]}]}))
    return path


@pytest.mark.parametrize("argv", [["eval", "--method", "dwa", "--backend", "fast", "--workers", "1", "--no-progress"],
                                  ["scenario", "show"]])
def test_a_huge_map_is_refused_with_its_size_and_the_limit(tmp_path, argv):
    path = huge_scenario(tmp_path)
    args = [*argv, "--scenario", str(path)] if argv[0] == "eval" else [*argv, str(path)]
    p = swervenav(*args)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and "MemoryError" not in p.stderr
    line = one_error_line(p.stderr)
    assert str(path) in line and "100000 x 100000 m" in line and "500 m a side" in line


def test_the_map_cap_lies_far_above_the_shipped_floors(tmp_path):
    from services.planner.astar import MAX_GRID_CELLS, GlobalPlanner
    from services.sim.scenario import MAX_SIDE, SHIPPED, load_scenario

    assert all(max(b[2] - b[0], b[3] - b[1]) * 10 <= MAX_SIDE
               for b in (load_scenario(s).bounds for s in SHIPPED))
    load_scenario(huge_scenario(tmp_path, MAX_SIDE))  # the limit itself is accepted
    scn = load_scenario(huge_scenario(tmp_path, 400.0))
    with pytest.raises(ConfigError, match=f"{MAX_GRID_CELLS:,}"):  # a fine grid: refused before it is built
        GlobalPlanner(scn, default_robot(), resolution=0.05)
    assert math.ceil(MAX_SIDE / 0.1) ** 2 == MAX_GRID_CELLS
