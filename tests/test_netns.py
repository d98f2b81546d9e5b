"""The bus across hosts: two network namespaces joined by a veth pair, made by this test
and deleted after it (even on failure); skipped where it lacks the privilege.

    robot host (ns sn-robot-*)                          operator host (ns sn-op-*)
    router: configs/zenoh-remote.json5 --secure         operator: configs/zenoh-operator.json5,
      tcp/127.0.0.1:7447  <- sim, fuzzy, observer         operator certificate + user
      tls/10.231.0.1:7448 <------------ veth ----------  monitor (direct)
    relay 10.231.0.1:7450 -> :7448  <--- poor link ----  operator (through the relay)

Addresses 10.231.0.1/30 and .2/30 exist only inside the two namespaces; nothing leaves them.
The observer is a robot-host session with the dashboard's user: what it receives is what
the router let through, and its receive times are the robot side's (one monotonic clock
for every namespace).

- The ACL holds across hosts: the operator's goals and teleop reach the robot, its wheel
  commands and cmd_vel do not; the monitor observes (wheel states reach it) and sends
  nothing; a robot service's password is no use from the operator host; no user, no session.
- Over a poor link (tests/netns_relay.py: 50 ms each way, 5 % of chunks "lost", i.e.
  retransmitted 200 ms late; TCP and TLS cannot lose bytes), while the robot is teleop-
  driven at 0.3 m/s: the e-stop latency (the operator's put of EStop(engaged) to the first
  wheel state with every |speed| < 0.02 m/s) and the teleop dead-man (the operator stops
  streaming, or the link stalls: the fuzzy service's 300 ms command deadline stops the
  wheels). Figures are printed (pytest -s).
"""

from __future__ import annotations

import json
import os
import select
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, Processes, wait_for
from tls_certs import make_certs

from services.common import secure
from services.launcher import Stack

pytestmark = pytest.mark.slow

TAG = f"{os.getpid() % 100000}"
ROBOT_NS, OPERATOR_NS = f"sn-robot-{TAG}", f"sn-op-{TAG}"
ROBOT_VETH, OPERATOR_VETH = f"snr{TAG}", f"sno{TAG}"
ROBOT_IP, OPERATOR_IP = "10.231.0.1", "10.231.0.2"
LOCAL = "tcp/127.0.0.1:7447"  # inside the robot namespace
DIRECT, RELAYED = f"tls/{ROBOT_IP}:7448", f"tls/{ROBOT_IP}:7450"
DELAY, LOSS, RETRANSMIT = 0.05, 0.05, 0.2  # [s], share, [s]
STOPPED, MOVING, VX = 0.02, 0.1, 0.3  # [m/s]
ESTOP_LIMIT, DEADMAN_LIMIT = 1.0, 1.5  # [s]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def _in(ns: str, root: Path, *argv: str) -> list[str]:
    """argv run inside namespace ``ns``, from ``root`` (the configs name certs/... relative to it)."""
    cmd = f"cd {shlex.quote(str(root))} && PYTHONPATH={shlex.quote(str(REPO))} exec {shlex.join(argv)}"
    return ["ip", "netns", "exec", ns, "sh", "-c", cmd]


def make_namespaces() -> None:
    """The two namespaces and the veth pair, created inside them (never in this one)."""
    if os.geteuid() != 0:
        pytest.skip("needs root: the test creates network namespaces and a veth pair")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2's `ip` for network namespaces")
    try:
        _ip("netns", "add", ROBOT_NS)
        _ip("netns", "add", OPERATOR_NS)
        _ip("link", "add", ROBOT_VETH, "netns", ROBOT_NS, "type", "veth", "peer", "name", OPERATOR_VETH,
            "netns", OPERATOR_NS)
        for ns, dev, ip in ((ROBOT_NS, ROBOT_VETH, ROBOT_IP), (OPERATOR_NS, OPERATOR_VETH, OPERATOR_IP)):
            _ip("-n", ns, "addr", "add", f"{ip}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
        delete_namespaces()
        why = getattr(exc, "stderr", None) or exc
        pytest.skip(f"`ip netns` / veth failed here: {str(why).strip()}")


def delete_namespaces() -> None:
    for ns in (ROBOT_NS, OPERATOR_NS):  # the veth pair goes with them
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


class Agent:
    """A tests/netns_agent.py session in a namespace, one JSON command per call."""

    def __init__(self, name: str, ns: str, root: Path, *bus_args: str):
        self.name = name
        self.log = root / f"{name}.log"
        with open(self.log, "ab") as err:
            self.proc = subprocess.Popen(_in(ns, root, sys.executable, str(REPO / "tests" / "netns_agent.py"),
                                             *bus_args),
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
                                         start_new_session=True)
        self.ready = self._read(20.0)

    def _read(self, timeout: float) -> dict:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            raise AssertionError(f"agent {self.name}: no answer within {timeout:g} s; "
                                 f"{self.log.read_text(errors='replace')[-2000:]}")
        return json.loads(line)

    def __call__(self, cmd: str, **args) -> dict:
        self.proc.stdin.write(json.dumps({"cmd": cmd, **args}) + "\n")
        self.proc.stdin.flush()
        answer = self._read(args.get("timeout", 0.0) + 20.0)
        assert answer["ok"], f"agent {self.name}: {cmd}: {answer['error']}"
        return answer

    def close(self) -> None:
        try:
            self.proc.stdin.write('{"cmd": "quit"}\n')
            self.proc.stdin.flush()
            self.proc.wait(5.0)
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.proc.wait(5.0)


class Site:
    """The two hosts: the processes, the agents, the relay."""

    def __init__(self, root: Path):
        self.root = root
        self.procs = Processes(root)
        self.agents: list[Agent] = []
        self.relay: subprocess.Popen | None = None

    def agent(self, name: str, ns: str, *bus_args: str) -> Agent:
        a = Agent(name, ns, self.root, *bus_args)
        self.agents.append(a)
        return a

    def remote(self, name: str, endpoint: str, user: str | None, config: str = "operator") -> Agent:
        """An agent on the operator host: ``config`` (operator | monitor) certificate, ``user``'s password."""
        creds = ("--zenoh-credentials", f"bus/{user}.cred") if user else ()
        return self.agent(name, OPERATOR_NS, "--allow-remote", "--zenoh-config", f"{config}.json5", *creds,
                          "--connect", endpoint)

    def close(self) -> None:
        for a in self.agents:
            a.close()
        self.procs.stop()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("netns")
    make_namespaces()
    s = Site(root)
    try:
        make_certs(root, robot_ips=("127.0.0.1", ROBOT_IP))
        secure.ensure_credentials(root / "bus", secure.identities(Stack.load()))
        operator_file = (REPO / "configs" / "zenoh-operator.json5").read_text()
        (root / "operator.json5").write_text(operator_file)
        (root / "monitor.json5").write_text(operator_file.replace("certs/operator.", "certs/monitor."))
        py = sys.executable
        s.procs.start("router", _in(ROBOT_NS, root, py, "-m", "services.common.router", "--zenoh-config",
                                    str(REPO / "configs" / "zenoh-remote.json5"), "--secure", "bus",
                                    "--listen", LOCAL, "--listen", DIRECT, "--allow-remote"))
        s.relay = s.procs.start("relay", _in(ROBOT_NS, root, py, str(REPO / "tests" / "netns_relay.py"),
                                             "--listen", f"{ROBOT_IP}:7450", "--to", f"{ROBOT_IP}:7448",
                                             "--delay", str(DELAY), "--loss", str(LOSS),
                                             "--retransmit", str(RETRANSMIT)))
        time.sleep(1.0)
        s.procs.start("sim", _in(ROBOT_NS, root, py, "-m", "services.sim", "--scenario", "S1", "--rate", "1",
                                 "--connect", LOCAL, "--zenoh-credentials", "bus/sim.cred"))
        s.procs.start("fuzzy", _in(ROBOT_NS, root, py, "-m", "services.fuzzy", "--connect", LOCAL,
                                   "--zenoh-credentials", "bus/fuzzy.cred"))
        s.observer = s.agent("observer", ROBOT_NS, "--zenoh-credentials", "bus/dashboard.cred", "--connect", LOCAL)
        assert s.observer.ready["ok"], s.observer.ready
        wait_for(lambda: {"swervenav/alive/sim/0", "swervenav/alive/fuzzy/0"} <= set(s.observer("alive")["alive"]),
                 60.0, "sim and fuzzy tokens on the robot host")
        yield s
    finally:
        s.close()
        delete_namespaces()
        for p, log in s.procs.started:
            if p.returncode not in (0, -signal.SIGTERM, -signal.SIGKILL, None):
                print(f"{log.name}: exit {p.returncode}\n{log.read_text(errors='replace')[-1500:]}")


MARKED = ("goal", "teleop", "control", "estop", "wheel_cmd", "cmd_vel")


def _reaching(site: Site, sender: Agent, marker: str) -> dict[str, int]:
    """How many of 5 puts (payload ``marker``) on each of MARKED reach the robot host's observer."""
    for t in MARKED:
        sender("put", key=f"swervenav/0/{t}", raw=marker, n=5, period=0.02)
    time.sleep(1.0)
    return {t: site.observer("count", key=f"swervenav/0/{t}", raw=marker)["n"] for t in MARKED}


def test_the_acl_holds_across_hosts(site):
    for t in MARKED:
        site.observer("watch", key=f"swervenav/0/{t}")
    time.sleep(0.5)
    operator = site.remote("operator-direct", DIRECT, "operator")
    monitor = site.remote("monitor", DIRECT, "monitor", config="monitor")
    stolen = site.remote("stolen", DIRECT, "fuzzy")  # the operator's certificate, the fuzzy service's password
    assert operator.ready["ok"] and monitor.ready["ok"] and stolen.ready["ok"]
    time.sleep(1.0)
    from_operator = _reaching(site, operator, "operator")
    from_monitor = _reaching(site, monitor, "monitor")
    from_stolen = _reaching(site, stolen, "stolen")
    print(f"\nacross hosts, of 5 puts each: operator {from_operator}; monitor {from_monitor}; "
          f"fuzzy's password from the operator host {from_stolen}")
    assert from_operator == {"goal": 5, "teleop": 5, "control": 5, "estop": 5, "wheel_cmd": 0, "cmd_vel": 0}
    assert sum(from_monitor.values()) == 0 and sum(from_stolen.values()) == 0
    monitor("wheels", since=0.0, above=-1.0, timeout=5.0)  # the monitor observes the robot's wheel states
    for args in ((DIRECT, None), (DIRECT, "nobody")):  # no user; a user the router does not know
        if args[1] == "nobody":
            (site.root / "bus" / "nobody.cred").write_text("nobody:password")
            (site.root / "bus" / "nobody.cred").chmod(0o600)
        refused = Agent("refused", OPERATOR_NS, site.root, "--allow-remote", "--zenoh-config", "operator.json5",
                        *(("--zenoh-credentials", f"bus/{args[1]}.cred") if args[1] else ()), "--connect", args[0])
        refused.close()
        assert not refused.ready["ok"] and "Unable to connect" in refused.ready["error"], refused.ready


def _drive(op: Agent, observer: Agent, vx: float) -> None:
    """Teleop at ``vx`` until the wheels turn on the robot, then a moment at speed."""
    t = time.monotonic()
    op("stream", vx=vx, hz=20.0)
    observer("wheels", since=t, above=MOVING, timeout=10.0)
    time.sleep(0.5)


def test_estop_latency_and_teleop_deadman_over_a_poor_link(site):
    op, robot = site.remote("operator", RELAYED, "operator"), site.observer
    assert op.ready["ok"], op.ready
    vx = VX
    estop, deadman, seen_by_operator = [], [], []
    for _ in range(3):  # e-stop while teleop keeps streaming: it must hold
        _drive(op, robot, vx)
        t0 = op("put", key="swervenav/0/estop", msg="estop", fields={"engaged": True, "reason": "netns test"})["t"]
        t1 = robot("wheels", since=t0, below=STOPPED, timeout=5.0)["t"]
        seen_by_operator.append(op("wheels", since=t0, below=STOPPED, timeout=5.0)["t"] - t0)
        estop.append(t1 - t0)
        time.sleep(1.0)
        _assert_still(robot, t1)
        op("unstream")
        op("put", key="swervenav/0/estop", msg="estop", fields={"engaged": False, "reason": "released"})
        time.sleep(0.5)
        vx = -vx  # back and forth: the robot stays in its corridor
    for _ in range(2):  # the operator lets go: the stream stops
        _drive(op, robot, vx)
        t0 = op("unstream")["t"]
        deadman.append(robot("wheels", since=t0, below=STOPPED, timeout=5.0)["t"] - t0)
        time.sleep(0.5)
        vx = -vx
    _drive(op, robot, vx)  # the link stalls while the operator streams
    t0 = time.monotonic()
    os.kill(site.relay.pid, signal.SIGUSR1)
    stall = robot("wheels", since=t0, below=STOPPED, timeout=5.0)["t"] - t0
    time.sleep(1.0)
    op("unstream")  # the operator lets go during the stall; what it sent is still queued in the relay
    time.sleep(0.5)  # so even the newest queued command is older than the 300 ms deadline at the resume
    t_resume = time.monotonic()
    os.kill(site.relay.pid, signal.SIGUSR2)
    time.sleep(1.5)
    replay = _speeds(robot, t_resume)
    site.relay.send_signal(signal.SIGTERM)  # it prints what it forwarded
    site.relay.wait(10.0)
    counts = json.loads(next(line for line in reversed(site.procs.log(site.relay).splitlines())
                             if line.startswith('{"connections"')))
    print(f"\nover the relay ({DELAY * 1e3:.0f} ms each way, {LOSS:.0%} of chunks +{RETRANSMIT * 1e3:.0f} ms; "
          f"{counts['retransmitted']} of {counts['chunks']} chunks were):"
          f"\n  e-stop put -> wheels < {STOPPED} m/s on the robot: "
          f"{', '.join(f'{x * 1e3:.0f}' for x in estop)} ms (median {statistics.median(estop) * 1e3:.0f}); "
          f"as the operator sees it: {', '.join(f'{x * 1e3:.0f}' for x in seen_by_operator)} ms"
          f"\n  dead-man, the stream stops: {', '.join(f'{x * 1e3:.0f}' for x in deadman)} ms after the last teleop put"
          f"\n  dead-man, the link stalls: {stall * 1e3:.0f} ms after the stall"
          f"\n  a 1.5 s stall, the operator letting go 0.5 s before it ends: the queued teleop arrives "
          f"late and is dropped: wheels up to "
          f"{replay['max']:.3f} m/s for {replay['moving_s'] * 1e3:.0f} ms after the link resumed")
    assert max(estop) < ESTOP_LIMIT, estop
    assert max(deadman) < DEADMAN_LIMIT and stall < DEADMAN_LIMIT, (deadman, stall)
    assert replay["max"] < STOPPED, f"teleop queued in the stalled link drove the robot: {replay}"
    robot("wheels", since=time.monotonic(), below=STOPPED, timeout=DEADMAN_LIMIT)  # and it stops again


def _speeds(robot: Agent, since: float) -> dict[str, float]:
    """Largest |speed| and the time the wheels were moving (> STOPPED) since ``since``."""
    t_first = t_last = None
    top = 0.0
    t = since
    while True:
        try:
            hit = robot("wheels", since=t, above=STOPPED, timeout=0.05)
        except AssertionError:
            break
        t_first = hit["t"] if t_first is None else t_first
        t_last = t = hit["t"]
        top = max(top, hit["speed"])
        if t > since + 5.0:
            break
    return {"max": top, "moving_s": 0.0 if t_first is None else t_last - t_first}


def _assert_still(robot: Agent, since: float) -> None:
    """The e-stop holds: no wheel state since ``since`` above STOPPED although teleop streams."""
    try:
        hit = robot("wheels", since=since, above=STOPPED, timeout=0.05)
    except AssertionError:
        return
    raise AssertionError(f"the wheels turned at {hit['speed']:.3f} m/s while e-stopped and teleop streaming")
