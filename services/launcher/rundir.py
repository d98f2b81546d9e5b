"""The run directory (``--run-dir``, default ``$XDG_CACHE_HOME/swervenav`` or
``~/.cache/swervenav``): ``up.pid`` (the launcher's pid) and ``up.json`` (port, and the
pid, restarts and state of every service, rewritten on every change), which is what
``swervenav down`` and the tests read. One stack per run directory."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from services.common.robot import ConfigError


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
