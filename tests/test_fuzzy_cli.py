"""`swervenav fuzzy` (and the help of `swervenav bench`): in-process and as a subprocess."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.cli import main
from services.common.robot import default_robot

EXE = Path(sys.executable).with_name("swervenav")
MODES = {"SM", "OM", "LM", "RM"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXE), *args], input=stdin, capture_output=True, text=True, timeout=60)


def _check_json(obj: dict) -> None:
    assert set(obj) == {"mode", "memberships", "steer", "speed", "twist"}
    assert obj["mode"] in MODES
    assert set(obj["memberships"]) == MODES
    assert all(isinstance(v, float) and 0.0 <= v <= 1.0 for v in obj["memberships"].values())
    assert obj["memberships"][obj["mode"]] == max(obj["memberships"].values())
    for key, n in (("steer", 4), ("speed", 4), ("twist", 3)):
        assert len(obj[key]) == n and all(isinstance(v, float) and math.isfinite(v) for v in obj[key])


def _one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error:")
    return lines[0]


# ---- subprocess ---------------------------------------------------------------------------
@pytest.mark.skipif(not EXE.exists(), reason="swervenav entry point not installed")
def test_subprocess_table_json_and_stdin():
    p = _run("fuzzy", "0.5", "0", "0.1")
    assert p.returncode == 0, p.stderr
    assert "mode: SM" in p.stdout
    for wheel in ("fl", "fr", "rl", "rr"):
        assert any(line.split()[0] == wheel for line in p.stdout.splitlines() if line.strip())
    assert "realised twist" in p.stdout

    p = _run("fuzzy", "--json", "0", "0", "0.2")
    assert p.returncode == 0, p.stderr
    obj = json.loads(p.stdout)
    _check_json(obj)
    assert obj["mode"] == "RM"

    p = _run("fuzzy", "-", stdin="0.5 0 0.1\n0 0.3 0\n\n  0 0 -0.2  \n-0.2 0.1 0.05\n")
    assert p.returncode == 0, p.stderr
    objs = [json.loads(line) for line in p.stdout.splitlines()]
    assert [o["mode"] for o in objs] == ["SM", "LM", "RM", "OM"]
    for o in objs:
        _check_json(o)


@pytest.mark.skipif(not EXE.exists(), reason="swervenav entry point not installed")
def test_subprocess_errors_and_help():
    p = _run("fuzzy", "abc", "0", "0")
    assert p.returncode == 2 and p.stdout == ""
    assert "abc" in _one_line_error(p.stderr)
    p = _run("fuzzy", "-", stdin="0.5 0 0\nnan 0 0\n0 0.3 0\n")
    assert p.returncode == 2
    assert [json.loads(line)["mode"] for line in p.stdout.splitlines()] == ["SM", "LM"]
    assert "line 2" in _one_line_error(p.stderr)
    for part in ("fuzzy", "bench"):
        p = _run(part, "--help")
        assert p.returncode == 0, p.stderr
        assert p.stdout.startswith(f"usage: swervenav {part}")


# ---- in-process -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "values, mode",
    [
        (["0.5", "0", "0.1"], "SM"),
        (["-0.2", "0", "0.1"], "SM"),
        (["0.5", "-0.2", "0"], "OM"),
        (["0", "-0.3", "-0.1"], "LM"),
        (["0", "0", "-0.25"], "RM"),
        (["0", "0", "0"], "SM"),
        (["--", "-1e-3", "0", "0"], "SM"),
    ],
)
def test_json(capsys, values, mode):
    assert main(["fuzzy", "--json", *values]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    obj = json.loads(out)
    _check_json(obj)
    assert obj["mode"] == mode


def test_negative_numbers_are_positionals(capsys):
    assert main(["fuzzy", "--json", "-0.4", "-0", "-0.1"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["mode"] == "SM"
    assert obj["twist"] == pytest.approx([-0.4, 0.0, -0.1])
    # option after the values works too
    assert main(["fuzzy", "-0.2", "0", "0.1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["twist"][0] == pytest.approx(-0.2)


def test_table(capsys):
    assert main(["fuzzy", "0.5", "0.2", "0"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "mode: OM"
    assert "OM=1.000" in lines[1]
    steer = {line.split()[0]: float(line.split()[1]) for line in lines[3:7]}
    assert set(steer) == {"fl", "fr", "rl", "rr"}
    assert all(v == pytest.approx(math.degrees(math.atan2(0.2, 0.5)), abs=0.01) for v in steer.values())


def test_stdin(capsys, monkeypatch):
    monkeypatch.setattr(sys, "stdin", io.StringIO("0.5 0 0.1\n\n0 0.3 0\n1 2\n0 0 0.2\n"))
    assert main(["fuzzy", "-"]) == 2  # one bad line
    out, err = capsys.readouterr()
    objs = [json.loads(line) for line in out.splitlines()]
    assert [o["mode"] for o in objs] == ["SM", "LM", "RM"]
    for o in objs:
        _check_json(o)
    assert "line 4" in _one_line_error(err)


@pytest.mark.parametrize(
    "values, needle",
    [
        (["abc", "0", "0"], "abc"),
        (["0", "x", "0"], "VY"),
        (["nan", "0", "0"], "VX"),
        (["0", "0", "inf"], "WZ"),
        (["--", "-inf", "0", "0"], "VX"),
        (["0", "1e999", "0"], "VY"),
        (["1", "2"], "got 2"),
        (["1", "2", "3", "4"], "got 4"),
        ([], "got 0"),
    ],
)
def test_bad_values(capsys, values, needle):
    assert main(["fuzzy", *values]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert needle in _one_line_error(err)


def test_plot(tmp_path, capsys):
    png = tmp_path / "mf.png"
    assert main(["fuzzy", "--plot", str(png)]) == 0
    assert str(png) in capsys.readouterr().out
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert png.stat().st_size > 10_000


def test_plot_and_values(tmp_path, capsys, monkeypatch):
    """--plot with values: the plot, then the table (plotting itself stubbed: it is slow)."""
    import services.fuzzy.cli as fuzzy_cli

    calls = []
    monkeypatch.setattr(fuzzy_cli, "plot_memberships", lambda robot, out: calls.append(out))
    png = tmp_path / "mf.png"
    assert main(["fuzzy", "--plot", str(png), "0.5", "0", "0.1"]) == 0
    assert calls == [str(png)]
    out = capsys.readouterr().out
    assert "mode: SM" in out and str(png) in out


def test_robot_option(tmp_path, capsys):
    values = default_robot().to_dict() | {"steer_limit_deg": 20.0}
    path = tmp_path / "narrow.yaml"
    path.write_text(yaml.safe_dump(values))
    # (0.5, 0.25, 0): crab at 26.6 deg, within 45 deg, beyond 20 deg (projected)
    assert main(["fuzzy", "--json", "0.5", "0.25", "0"]) == 0
    wide = json.loads(capsys.readouterr().out)
    assert main(["fuzzy", "--json", "--robot", str(path), "0.5", "0.25", "0"]) == 0
    narrow = json.loads(capsys.readouterr().out)
    assert wide["mode"] == "OM" and narrow["mode"] == "OM"
    assert wide["steer"][0] == pytest.approx(math.atan2(0.25, 0.5))
    assert narrow["steer"][0] == pytest.approx(math.radians(20.0))


def test_bad_robot_file(tmp_path, capsys):
    path = tmp_path / "missing.toml"
    assert main(["fuzzy", "--robot", str(path), "0.5", "0", "0"]) == 2
    assert str(path) in _one_line_error(capsys.readouterr().err)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(default_robot().to_dict() | {"mass": -1}))
    assert main(["fuzzy", "--robot", str(bad), "0.5", "0", "0"]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert str(bad) in line and "mass" in line


@pytest.mark.parametrize("argv", [["fuzzy", "--help"], ["bench", "--help"], ["--help"]])
def test_help_exits_zero(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("usage: swervenav")


def test_unknown_option_exits_two(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fuzzy", "--nope", "0", "0", "0"])
    assert exc.value.code == 2
