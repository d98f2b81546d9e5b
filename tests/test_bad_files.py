"""Bad files and options given to the real service processes: a clear message naming the
file (and field), a non-zero exit, before anything moves (no router needed: they fail first)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO, free_loopback_port

from services.common.robot import DEFAULT_ROBOT_FILE


def run(*argv: str) -> subprocess.CompletedProcess:
    bus = ("--connect", f"tcp/127.0.0.1:{free_loopback_port()}")
    return subprocess.run([sys.executable, "-m", *argv, *bus], capture_output=True, text=True, timeout=60, cwd=REPO)


@pytest.fixture
def bad(tmp_path):
    robot = tmp_path / "robot.yaml"
    robot.write_text(DEFAULT_ROBOT_FILE.read_text().replace("mass: 300.0", "mass: -3"))
    scenario = tmp_path / "floor.yaml"
    scenario.write_text("bounds: [0, 0, 10, 10]\ntasks:\n  - {start: [11, 5, 0], goal: [5, 5]}\n")
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "policy.json").write_text('{"obs_dim": 41, "act_dim": 3, "hidden": 512, "action_mode": "hierarchical"}')
    (policy / "policy.pt").write_bytes(b"\x80\x02not a checkpoint at all")
    return {"robot": robot, "scenario": scenario, "policy": policy, "missing": tmp_path / "nowhere"}


@pytest.mark.parametrize("argv, file, words", [
    (("services.sim", "--robot", "{robot}"), "robot", "mass"),
    (("services.fuzzy", "--robot", "{robot}"), "robot", "mass"),
    (("services.sim", "--scenario", "{scenario}"), "scenario", "tasks[0].start"),
    (("services.planner", "--scenario", "{scenario}"), "scenario", "tasks[0].start"),
    (("services.policy", "--policy", "{policy}"), "policy", "corrupt"),
    (("services.policy", "--policy", "{missing}"), "missing", "no trained policy"),
])
def test_a_bad_file_is_named_and_the_service_exits_2(bad, argv, file, words):
    out = run(*(a.format(**bad) for a in argv))
    assert out.returncode == 2, out.stderr[-2000:]
    assert str(bad[file]) in out.stderr and words in out.stderr, out.stderr[-2000:]


@pytest.mark.parametrize("argv, words", [
    (("services.sim", "--robots", "0"), "--robots"),
    (("services.sim", "--rate", "nan"), "--rate"),
    (("services.fuzzy", "--deadline-ms", "-5"), "--deadline-ms"),
    (("services.policy", "--method", "magic"), "--method"),
    (("services.policy", "--trigger", "often"), "--trigger"),
    (("services.planner", "--robots", "x"), "--robots"),
])
def test_invalid_options_exit_2_naming_the_option(argv, words):
    out = run(*argv)
    assert out.returncode == 2 and words in out.stderr, out.stderr[-2000:]
