"""dashboard/auth.py: the operator and monitor tokens, their file, `swervenav token`, and
how ``python -m dashboard`` takes them (exit 2 for a token it must not use; never a token
in its output). Real files, real processes for the CLI; no servers here (tests/test_api.py
runs the API with these credentials).
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from dashboard.auth import MIN_TOKEN_LENGTH, Credentials, TokenError, default_token_file

from conftest import REPO

OPERATOR = "op-" + "a" * 30
MONITOR = "mon-" + "b" * 30


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def swervenav(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=60, env={**os.environ, **(env or {})})


def dashboard_main(argv: list[str], capsys) -> tuple[int, str]:
    """``python -m dashboard`` in this process, for the refusals that return before it opens anything."""
    from dashboard.__main__ import main

    done = threading.Event()
    done.set()  # should a refusal not happen, it stops at once instead of serving
    code = main(["--connect", "tcp/127.0.0.1:9", "--api-port", "0", *argv], stop_event=done)
    out = capsys.readouterr()
    return code, out.out + out.err


# ---- the file ------------------------------------------------------------------------------
def test_a_new_file_is_created_0600_in_a_0700_directory_whatever_the_umask(tmp_path):
    path = tmp_path / "config" / "swervenav" / "api-token"
    old = os.umask(0)  # a permissive umask must not make the file readable
    try:
        creds, created = Credentials.load_or_create(path)
    finally:
        os.umask(old)
    assert created and mode(path) == 0o600 and mode(path.parent) == 0o700
    assert len(creds.operator) >= MIN_TOKEN_LENGTH and len(creds.monitor) >= MIN_TOKEN_LENGTH
    assert creds.operator != creds.monitor
    again, created = Credentials.load_or_create(path)
    assert not created and (again.operator, again.monitor) == (creds.operator, creds.monitor)
    text = path.read_text()
    assert f"operator {creds.operator}\n" in text and f"monitor {creds.monitor}\n" in text
    assert creds.operator not in repr(creds) and creds.monitor not in repr(creds)  # nothing logs a token by accident


@pytest.mark.parametrize("bits", [0o644, 0o640, 0o604, 0o620, 0o602])
def test_a_file_group_or_others_can_read_or_write_is_refused_never_fixed_silently(tmp_path, bits):
    """Before: an existing 0644 file was read and used without a word (and kept its mode)."""
    path = tmp_path / "api-token"
    Credentials(OPERATOR, MONITOR).save(path)
    path.chmod(bits)
    for load in (Credentials.load, Credentials.load_or_create):
        with pytest.raises(TokenError) as err:
            load(path)
        assert str(path) in str(err.value) and f"chmod 600 {path}" in str(err.value)
        assert OPERATOR not in str(err.value)
    assert mode(path) == bits and path.read_text().count(OPERATOR) == 1  # neither chmod'ed nor rewritten


@pytest.mark.parametrize("token", [" ", " " * 40, "a" * (MIN_TOKEN_LENGTH - 1), "a b" * 10, "a\tb" * 10,
                                   "tok\n" * 10, "é" * 30, "\x00" * 30])
def test_short_or_whitespace_tokens_are_refused(token):
    with pytest.raises(TokenError) as err:
        Credentials(token)
    assert token.strip() == "" or token not in str(err.value)
    with pytest.raises(TokenError):
        Credentials(OPERATOR, token)


def test_the_two_roles_need_two_tokens():
    with pytest.raises(TokenError, match="the same"):
        Credentials(OPERATOR, OPERATOR)


@pytest.mark.parametrize("text,words", [
    ("", "no operator token"),
    ("# only a comment\n", "no operator token"),
    (f"monitor {MONITOR}\n", "no operator token"),
    (f"admin {OPERATOR}\n", "line 1: expected `operator <token>`"),
    (f"operator {OPERATOR}\noperator {MONITOR}\n", "line 2: a second operator token"),
    (f"operator {OPERATOR} extra\n", "line 1: expected"),
    ("operator short\n", "the operator token in"),
    (f"operator {OPERATOR}\nmonitor {OPERATOR}\n", "the same"),
])
def test_malformed_files_are_refused_with_the_line(tmp_path, text, words):
    path = tmp_path / "api-token"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(TokenError, match=words):
        Credentials.load(path)


def test_a_one_token_file_from_before_the_roles_is_the_operator(tmp_path):
    path = tmp_path / "api-token"
    path.write_text(OPERATOR + "\n")
    path.chmod(0o600)
    creds = Credentials.load(path)
    assert (creds.operator, creds.monitor, creds.roles) == (OPERATOR, None, ("operator",))
    assert creds.role_of(OPERATOR) == "operator" and creds.role_of(MONITOR) is None


def test_a_fifo_a_directory_or_a_huge_file_is_not_a_token_file(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(TokenError, match="not a regular file"):
        Credentials.load(fifo)  # returns at once: opening a FIFO must not wait for a writer
    folder = tmp_path / "dir"
    folder.mkdir(mode=0o700)
    with pytest.raises(TokenError, match="not a regular file"):
        Credentials.load(folder)
    big = tmp_path / "big"
    big.write_text(f"operator {OPERATOR}\n" + "#" * 70_000)
    big.chmod(0o600)
    with pytest.raises(TokenError, match="bytes"):
        Credentials.load(big)
    with pytest.raises(FileNotFoundError):
        Credentials.load(tmp_path / "missing")


# ---- roles -----------------------------------------------------------------------------------
def test_role_of_tells_the_two_roles_and_nothing_else():
    creds = Credentials(OPERATOR, MONITOR)
    assert creds.role_of(OPERATOR) == "operator" and creds.role_of(MONITOR) == "monitor"
    for other in (None, "", OPERATOR[:-1], OPERATOR + "x", " " + OPERATOR, OPERATOR.upper(), "é" * 33,
                  "\ud800" * 33, "\0"):
        assert creds.role_of(other) is None, other
    no_monitor = Credentials(OPERATOR)
    assert no_monitor.role_of(MONITOR) is None and no_monitor.role_of("\0") is None


# ---- rotation ---------------------------------------------------------------------------------
def test_rotate_writes_new_tokens_atomically_and_private(tmp_path):
    path = tmp_path / "api-token"
    old = Credentials(OPERATOR, MONITOR)
    old.save(path)
    path.chmod(0o644)  # rotation is the fix for a file others could read: a fresh 0600 file
    new = Credentials.rotate(path)
    assert mode(path) == 0o600 and Credentials.load(path).operator == new.operator
    assert new.role_of(OPERATOR) is None and new.role_of(MONITOR) is None
    # A reader never sees a half-written file while it is rotated over and over.
    stop, seen, bad = threading.Event(), [], []

    def read() -> None:
        while not stop.is_set():
            try:
                seen.append(Credentials.load(path).operator)
            except (TokenError, FileNotFoundError) as exc:
                bad.append(exc)

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for _ in range(200):
            Credentials.rotate(path)
    finally:
        stop.set()
        reader.join()
    assert not bad and len(seen) > 10 and len(set(seen)) > 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["api-token"]  # no temporary file left


def test_swervenav_token_rotate_and_show(tmp_path):
    path = tmp_path / "cfg" / "api-token"
    missing = swervenav("token", "show", "--token-file", str(path))
    assert missing.returncode == 2 and "no token file" in missing.stderr and "token rotate" in missing.stderr
    rotated = swervenav("token", "rotate", "--token-file", str(path))
    assert rotated.returncode == 0, rotated.stderr
    creds = Credentials.load(path)
    assert str(path) in rotated.stdout and f"swervenav token show --token-file {path}" in rotated.stdout
    assert creds.operator not in rotated.stdout + rotated.stderr and creds.monitor not in rotated.stdout
    shown = swervenav("token", "show", "--token-file", str(path))
    assert shown.returncode == 0 and shown.stdout == f"operator {creds.operator}\nmonitor {creds.monitor}\n"
    bare = swervenav("token", "show", "--token-file", str(path), "--role", "monitor")
    assert bare.stdout == creds.monitor + "\n"
    path.chmod(0o640)
    refused = swervenav("token", "show", "--token-file", str(path))
    assert refused.returncode == 2 and f"chmod 600 {path}" in refused.stderr and creds.operator not in refused.stdout
    # The default file follows XDG_CONFIG_HOME, as the dashboard's does.
    default = swervenav("token", "rotate", env={"XDG_CONFIG_HOME": str(tmp_path / "xdg")})
    assert default.returncode == 0 and (tmp_path / "xdg" / "swervenav" / "api-token").is_file()
    assert "`swervenav token show`" in default.stdout  # no --token-file for the default one


# ---- python -m dashboard ----------------------------------------------------------------------
@pytest.mark.parametrize("argv,words", [
    (["--token", " "], "--token has 1 characters; a token needs at least 24"),
    (["--token", ""], "--token has 0 characters"),
    (["--token", "x" * 23], "--token has 23 characters"),
    (["--token", "a b c d e f g h i j k l m n o"], "--token contains whitespace"),
    (["--token", OPERATOR, "--monitor-token", "short"], "--monitor-token has 5 characters"),
    (["--token", OPERATOR, "--monitor-token", OPERATOR], "the operator and monitor tokens are the same"),
    (["--monitor-token", MONITOR], "--monitor-token needs --token"),
])
def test_the_dashboard_refuses_a_bad_token_with_exit_2(argv, words, capsys, tmp_path):
    """Before: ``--token " "`` was accepted (and any short token)."""
    code, out = dashboard_main([*argv, "--token-file", str(tmp_path / "api-token")], capsys)
    assert code == 2 and f"error: {words}" in out, out
    assert not (tmp_path / "api-token").exists()


def test_the_dashboard_refuses_a_token_file_others_can_read(capsys, tmp_path):
    path = tmp_path / "api-token"
    Credentials(OPERATOR, MONITOR).save(path)
    path.chmod(0o644)
    code, out = dashboard_main(["--token-file", str(path)], capsys)
    assert code == 2 and f"chmod 600 {path}" in out and OPERATOR not in out
    assert mode(path) == 0o644


def test_the_dashboard_says_where_the_tokens_are_never_what_they_are(monkeypatch, tmp_path):
    """Before: the first start printed the generated token (into the launcher's stack log)."""
    from dashboard.__main__ import DashboardConfig, resolve_credentials

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    path = default_token_file()
    creds, created = resolve_credentials(DashboardConfig())
    assert mode(path) == 0o600 and Credentials.load(path).operator == creds.operator
    assert "created in" in created and str(path) in created and "`swervenav token show` prints them" in created
    again, loaded = resolve_credentials(DashboardConfig())
    assert again.operator == creds.operator and f"from {path}" in loaded
    given, option = resolve_credentials(DashboardConfig(token=OPERATOR))
    assert given.role_of(OPERATOR) == "operator" and given.monitor is None and "monitor off" in option
    for line in (created, loaded, option):
        assert creds.operator not in line and creds.monitor not in line and OPERATOR not in line
