# ---- Zenoh on loopback: a router on a free port, client sessions (services/common/bus.py) ----
import socket

import pytest


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback_endpoint():
    """A factory of ``tcp/127.0.0.1:<free port>`` endpoints."""
    return lambda: f"tcp/127.0.0.1:{free_loopback_port()}"


@pytest.fixture(scope="session")
def zenoh_router():
    """A router session (scouting off) on ``tcp/127.0.0.1:<free port>``; yields that endpoint."""
    from services.common.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_client(zenoh_router):
    """A client session connected to :func:`zenoh_router`, closed after the test."""
    from services.common.bus import open_session

    session = open_session(mode="client", connect=(zenoh_router,))
    try:
        yield session
    finally:
        session.close()


# ---- real service processes (tests/test_services.py, tests/test_launcher.py) ----------------
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


class Processes:
    """Subprocesses each in its own process group, all killed (group and all) by :meth:`stop`."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.started: list[tuple[subprocess.Popen, Path]] = []
        self.extra_groups: list[int] = []  # more groups to kill (e.g. a launcher's children)

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = self.log_dir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "NO_COLOR": "1"}
        with open(log, "ab") as out:
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=REPO, env=env, start_new_session=True)
        self.started.append((proc, log))
        return proc

    def service(self, name: str, module: str, endpoint: str, *args: str) -> subprocess.Popen:
        """``python -m <module> <args> --connect <endpoint>``."""
        return self.start(name, [sys.executable, "-m", module, *args, "--connect", endpoint, "--log-level", "INFO"])

    def log(self, proc: subprocess.Popen) -> str:
        for p, path in self.started:
            if p is proc:
                return path.read_text(errors="replace")
        return ""

    def stop(self, grace: float = 5.0) -> None:
        for proc, _ in self.started:
            _signal_group(proc.pid, signal.SIGTERM)
        end = time.monotonic() + grace
        for proc, _ in self.started:
            try:
                proc.wait(max(end - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                pass
        for pgid in [p.pid for p, _ in self.started] + self.extra_groups:
            _signal_group(pgid, signal.SIGKILL)
        for proc, _ in self.started:
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                pass


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


@pytest.fixture
def processes(tmp_path):
    """A :class:`Processes` for this test; every process group it started is killed after."""
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop()


def wait_listening(endpoint: str, timeout: float = 30.0) -> None:
    """Wait until something accepts TCP connections on ``tcp/<host>:<port>`` (a router process
    takes from 0.2 s to several seconds to listen on a loaded machine)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)

    def accepts() -> bool:
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
            return True
        except OSError:
            return False

    wait_for(accepts, timeout, f"a listener on {endpoint}", interval=0.1)


def wait_for(pred, timeout: float, what: str, interval: float = 0.05):
    """Poll ``pred()`` until it returns something truthy (returned), or fail after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


# ---- the test's side of the bus (tests/test_services.py, tests/test_faults.py) ----------------
import threading

from services.common import msgs


class Bus:
    """The test's client session: newest message per key, and everything of some keys."""

    def __init__(self, session):
        self.session = session
        self._lock = threading.Lock()
        self.latest: dict[str, msgs.Message] = {}
        self.history: dict[str, list[tuple[float, msgs.Message]]] = {}
        self._handles = []
        self._pubs: dict[str, object] = {}

    def watch(self, k: str, cls: type) -> None:
        def cb(sample, k=k, cls=cls):
            msg = msgs.decode(cls, sample.payload.to_bytes())
            with self._lock:
                self.latest[k] = msg
                self.history.setdefault(k, []).append((time.monotonic(), msg))
        self._handles.append(self.session.declare_subscriber(k, cb))

    def get(self, k: str):
        with self._lock:
            return self.latest.get(k)

    def since(self, k: str, t0: float) -> list:
        with self._lock:
            return [m for t, m in self.history.get(k, []) if t > t0]

    def put(self, k: str, payload: bytes | msgs.Message) -> None:
        pub = self._pubs.get(k) or self._pubs.setdefault(k, self.session.declare_publisher(k))
        pub.put(payload if isinstance(payload, bytes) else msgs.encode(payload))

    def status(self, service: str, robot: str = "0") -> msgs.Status:
        replies = [r.ok for r in self.session.get(msgs.status_key(robot, service), timeout=2.0) if r.ok]
        assert len(replies) == 1, f"{service}: {len(replies)} status replies"
        return msgs.decode(msgs.Status, replies[0].payload.to_bytes())

    def alive(self) -> set[str]:
        replies = self.session.liveliness().get(f"{msgs.PREFIX}/alive/**", timeout=1.0)
        return {"/".join(str(r.ok.key_expr).split("/")[2:]) for r in replies if r.ok is not None}
