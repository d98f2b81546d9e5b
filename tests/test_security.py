"""Zenoh TLS and access control, exactly as documented: configs/zenoh-remote.json5 on a
router process, configs/zenoh-operator.json5 on the remote clients (loopback ports here).

Certificates are made for the run with the openssl CLI: a CA, the robot host, an
operator, a monitor, and a rogue certificate with the operator's name from another CA.
The robot's own services connect over plain TCP on loopback (the ACL's "robot stack").

- an operator may send goals, never wheel commands or cmd_vel;
- a monitor may observe (odometry reaches it) but send nothing;
- the rogue certificate and a client without one do not get past the TLS handshake;
- the robot stack itself publishes wheel commands (the ACL is not simply deny-all).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, free_loopback_port, wait_for

import zenoh
from services.common.bus import BusConfig

pytestmark = pytest.mark.slow

ROUTER_CONFIG = REPO / "configs" / "zenoh-remote.json5"
CLIENT_CONFIG = REPO / "configs" / "zenoh-operator.json5"
KEYS = ("swervenav/0/goal", "swervenav/0/teleop", "swervenav/0/wheel_cmd", "swervenav/0/cmd_vel")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certs(root: Path) -> Path:
    """``root/certs``: ca, rogue-ca and the robot-host, operator, monitor and rogue leaf certificates."""
    certs = root / "certs"
    certs.mkdir()
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    for name, cn in (("ca", "swervenav test CA"), ("rogue-ca", "rogue CA")):
        _openssl("req", "-x509", *ec, "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
                 "-subj", f"/CN={cn}", cwd=certs)
    for name, cn, ca in (("robot-host", "robot-host", "ca"), ("operator", "operator.swervenav.local", "ca"),
                         ("monitor", "monitor.swervenav.local", "ca"), ("rogue", "operator.swervenav.local", "rogue-ca")):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=certs)
        (certs / f"{name}.ext").write_text(f"subjectAltName=DNS:localhost,IP:127.0.0.1,DNS:{cn}\n"
                                           "basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=certs)
    return certs


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """(router process, a robot-stack session, the TLS endpoint, the directory holding certs/)."""
    root = tmp_path_factory.mktemp("tls")
    make_certs(root)
    tcp, tls = f"tcp/127.0.0.1:{free_loopback_port()}", f"tls/127.0.0.1:{free_loopback_port()}"
    # The documented config names certs/... relative to the router's working directory: root.
    router = subprocess.Popen([sys.executable, "-m", "services.common.router", "--zenoh-config", str(ROUTER_CONFIG),
                               "--listen", tcp, "--listen", tls], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(REPO)},
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    robot = None
    try:
        wait_for(lambda: _connects(tcp), 20.0, "the router")
        robot = zenoh.open(BusConfig(mode="client", connect=(tcp,)).to_config())
        yield router, robot, tcp, tls, root
    finally:
        if robot is not None:
            robot.close()
        router.terminate()
        router.wait(10)
        assert router.returncode == 0, router.stderr.read().decode(errors="replace")[-2000:]


def _connects(endpoint: str) -> bool:
    try:
        zenoh.open(BusConfig(mode="client", connect=(endpoint,)).to_config()).close()
        return True
    except zenoh.ZError:
        return False


def remote(tls: str, root: Path, cert: str | None) -> zenoh.Session:
    """A TLS client from the documented operator config, with ``cert``'s key pair (None: no certificate)."""
    config = BusConfig(mode="client", connect=(tls,), config_file=str(CLIENT_CONFIG)).to_config()
    if cert is None:
        config.insert_json5("transport/link/tls/connect_private_key", "null")
        config.insert_json5("transport/link/tls/connect_certificate", "null")
    else:
        config.insert_json5("transport/link/tls/connect_private_key", f'"{root}/certs/{cert}.key"')
        config.insert_json5("transport/link/tls/connect_certificate", f'"{root}/certs/{cert}.pem"')
    config.insert_json5("transport/link/tls/root_ca_certificate", f'"{root}/certs/ca.pem"')
    return zenoh.open(config)


def reaching_the_robot(robot: zenoh.Session, sender: zenoh.Session) -> dict[str, int]:
    """How many of 5 puts on each key of KEYS from ``sender`` reach the robot stack's subscribers."""
    got: dict[str, int] = {k: 0 for k in KEYS}
    subs = [robot.declare_subscriber(k, lambda s, k=k: got.__setitem__(k, got[k] + 1)) for k in KEYS]
    time.sleep(0.5)
    for _ in range(5):
        for k in KEYS:
            sender.put(k, b"payload")
        time.sleep(0.02)
    time.sleep(0.5)
    for s in subs:
        s.undeclare()
    return got


def test_the_operator_sends_goals_and_teleop_but_never_wheel_commands(secured):
    router, robot, tcp, tls, root = secured
    operator = remote(tls, root, "operator")
    try:
        got = reaching_the_robot(robot, operator)
    finally:
        operator.close()
    assert got == {"swervenav/0/goal": 5, "swervenav/0/teleop": 5, "swervenav/0/wheel_cmd": 0,
                   "swervenav/0/cmd_vel": 0}, got


def test_the_monitor_observes_but_sends_nothing(secured):
    router, robot, tcp, tls, root = secured
    monitor = remote(tls, root, "monitor")
    seen = []
    try:
        sub = monitor.declare_subscriber("swervenav/0/odom", lambda s: seen.append(s))  # noqa: F841
        got = reaching_the_robot(robot, monitor)
        for _ in range(20):
            robot.put("swervenav/0/odom", b"pose")
            time.sleep(0.02)
        wait_for(lambda: len(seen) >= 5, 5.0, "odometry at the monitor")
    finally:
        monitor.close()
    assert sum(got.values()) == 0, got


@pytest.mark.parametrize("cert", ["rogue", None])
def test_no_certificate_of_the_ca_no_session(secured, cert):
    router, robot, tcp, tls, root = secured
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        remote(tls, root, cert).close()
    assert router.poll() is None


def test_the_robot_stack_publishes_wheel_commands(secured):
    router, robot, tcp, tls, root = secured
    fuzzy = zenoh.open(BusConfig(mode="client", connect=(tcp,)).to_config())  # another robot-stack process
    try:
        got = reaching_the_robot(robot, fuzzy)
    finally:
        fuzzy.close()
    assert got == {k: 5 for k in KEYS}, got
