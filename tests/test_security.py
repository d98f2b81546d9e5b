"""Zenoh TLS, authentication and access control, exactly as documented: a router process
on configs/zenoh-remote.json5 with the secure profile (``--secure DIR``: users and the ACL
derived from stack.yaml), configs/zenoh-operator.json5 on the remote clients (loopback
ports here; across two network namespaces: tests/test_netns.py).

Certificates are made for the run with the openssl CLI (tests/tls_certs.py); the users
with services.common.secure, as the router would.

- an operator (its certificate and its user) may send goals, never wheel commands or cmd_vel;
- a monitor may observe (odometry reaches it) but send nothing;
- the rogue certificate and a client without one do not get past the TLS handshake; the
  operator's certificate without the operator's password gets no session, and with
  another role's user no rights (both factors, or nothing);
- the robot's services authenticate too: fuzzy's user sends wheel commands over loopback
  TCP (the ACL is not simply deny-all), and the same user gets no rights over TLS.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, free_loopback_port, wait_for
from tls_certs import make_certs

import zenoh
from services.common import secure
from services.common.bus import BusConfig
from services.launcher import Stack

pytestmark = pytest.mark.slow

ROUTER_CONFIG = REPO / "configs" / "zenoh-remote.json5"
CLIENT_CONFIG = REPO / "configs" / "zenoh-operator.json5"
KEYS = ("swervenav/0/goal", "swervenav/0/teleop", "swervenav/0/wheel_cmd", "swervenav/0/cmd_vel")


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """(router process, a local session with the dashboard's user, the tcp and TLS endpoints,
    the directory holding certs/ and bus/)."""
    root = tmp_path_factory.mktemp("tls")
    make_certs(root)
    secure.ensure_credentials(root / "bus", secure.identities(Stack.load()))
    tcp, tls = f"tcp/127.0.0.1:{free_loopback_port()}", f"tls/127.0.0.1:{free_loopback_port()}"
    # The documented config names certs/... relative to the router's working directory: root.
    router = subprocess.Popen([sys.executable, "-m", "services.common.router", "--zenoh-config", str(ROUTER_CONFIG),
                               "--secure", "bus", "--listen", tcp, "--listen", tls], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(REPO)},
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    robot = None
    try:
        robot = wait_for(lambda: _connects(tcp, root, "dashboard"), 20.0, "the router")
        yield router, robot, tcp, tls, root
    finally:
        if robot is not None:
            robot.close()
        router.terminate()
        router.wait(10)
        assert router.returncode == 0, router.stderr.read().decode(errors="replace")[-2000:]


def local(tcp: str, root: Path, who: str) -> zenoh.Session:
    """A robot-host session over loopback TCP with ``who``'s credentials."""
    return zenoh.open(BusConfig(mode="client", connect=(tcp,), credentials=str(root / "bus" / f"{who}.cred")).to_config())


def _connects(tcp: str, root: Path, who: str) -> zenoh.Session | None:
    try:
        return local(tcp, root, who)
    except zenoh.ZError:
        return None


def remote(tls: str, root: Path, cert: str | None, user: str | None = None) -> zenoh.Session:
    """A TLS client from the documented operator config with ``cert``'s key pair (None: no
    certificate) and ``user``'s credentials (default: the certificate's role; None: none)."""
    user = cert if user is None and cert in secure.REMOTE_ROLES else user
    creds = str(root / "bus" / f"{user}.cred") if user else None
    config = BusConfig(mode="client", connect=(tls,), config_file=str(CLIENT_CONFIG), credentials=creds).to_config()
    if cert is None:
        config.insert_json5("transport/link/tls/connect_private_key", "null")
        config.insert_json5("transport/link/tls/connect_certificate", "null")
    else:
        config.insert_json5("transport/link/tls/connect_private_key", f'"{root}/certs/{cert}.key"')
        config.insert_json5("transport/link/tls/connect_certificate", f'"{root}/certs/{cert}.pem"')
    config.insert_json5("transport/link/tls/root_ca_certificate", f'"{root}/certs/ca.pem"')
    return zenoh.open(config)


MARK = b"marker"


def reaching_the_robot(robot: zenoh.Session, sender: zenoh.Session, marker: str | None = None) -> dict[str, int]:
    """How many of 5 puts on each key of KEYS from ``sender`` reach the robot's subscribers.

    ``marker``: a key the sender may put on. A marker put there first (repeated until one
    arrives) shows the subscriptions reached the sender; one put after the 5 rounds, once
    it arrives, shows every earlier put had its chance (one session's puts arrive in
    order). A sender allowed nothing has no marker: then the absence is judged after a
    second's wait, which can only make the check pass late, never fail early.
    """
    got: dict[str, int] = {k: 0 for k in KEYS}
    marks: list[int] = []

    def on(sample, k: str) -> None:
        if sample.payload.to_bytes() == MARK:
            marks.append(1)
        else:
            got[k] += 1

    subs = [robot.declare_subscriber(k, lambda s, k=k: on(s, k)) for k in KEYS]
    if marker is not None:
        wait_for(lambda: sender.put(marker, MARK) or marks, 10.0, "the robot's subscriptions at the sender")
    else:
        time.sleep(0.5)
    for _ in range(5):
        for k in KEYS:
            sender.put(k, b"payload")
    if marker is not None:
        n = len(marks)
        sender.put(marker, MARK)
        wait_for(lambda: len(marks) > n, 10.0, "the closing marker")
    else:
        time.sleep(1.0)
    for s in subs:
        s.undeclare()
    return got


def test_the_operator_sends_goals_and_teleop_but_never_wheel_commands(secured):
    router, robot, tcp, tls, root = secured
    operator = remote(tls, root, "operator")
    try:
        got = reaching_the_robot(robot, operator, marker="swervenav/0/goal")
    finally:
        operator.close()
    assert got == {"swervenav/0/goal": 5, "swervenav/0/teleop": 5, "swervenav/0/wheel_cmd": 0,
                   "swervenav/0/cmd_vel": 0}, got


def test_the_monitor_observes_but_sends_nothing(secured):
    router, robot, tcp, tls, root = secured
    monitor, sim = remote(tls, root, "monitor"), local(tcp, root, "sim")
    seen = []
    try:
        sub = monitor.declare_subscriber("swervenav/0/odom", lambda s: seen.append(s))  # noqa: F841
        got = reaching_the_robot(robot, monitor)
        for _ in range(20):
            sim.put("swervenav/0/odom", b"pose")
            time.sleep(0.02)
        wait_for(lambda: len(seen) >= 5, 5.0, "odometry at the monitor")
    finally:
        monitor.close()
        sim.close()
    assert sum(got.values()) == 0, got


@pytest.mark.parametrize("cert", ["rogue", None])
def test_no_certificate_of_the_ca_no_session(secured, cert):
    router, robot, tcp, tls, root = secured
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        remote(tls, root, cert, user="operator").close()
    assert router.poll() is None


def test_the_operator_certificate_without_the_operator_password_gets_no_session(secured, tmp_path):
    router, robot, tcp, tls, root = secured
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        remote(tls, root, "operator", user="").close()  # no user-password at all
    wrong = tmp_path / "operator.cred"
    wrong.write_text("operator:not-the-password\n")
    wrong.chmod(0o600)
    config = BusConfig(mode="client", connect=(tls,), config_file=str(CLIENT_CONFIG), credentials=str(wrong)).to_config()
    for k, v in (("connect_private_key", "operator.key"), ("connect_certificate", "operator.pem"),
                 ("root_ca_certificate", "ca.pem")):
        config.insert_json5(f"transport/link/tls/{k}", f'"{root}/certs/{v}"')
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(config).close()
    assert router.poll() is None


def test_the_operator_certificate_with_the_monitor_user_has_no_rights(secured):
    router, robot, tcp, tls, root = secured
    mixed = remote(tls, root, "operator", user="monitor")
    try:
        got = reaching_the_robot(robot, mixed)
    finally:
        mixed.close()
    assert sum(got.values()) == 0, got


def test_the_robot_services_authenticate_and_count_only_on_loopback_tcp(secured):
    router, robot, tcp, tls, root = secured
    fuzzy, policy = local(tcp, root, "fuzzy"), local(tcp, root, "policy")
    fuzzy_over_tls = remote(tls, root, "operator", user="fuzzy")  # a valid certificate, fuzzy's password
    try:
        from_fuzzy = reaching_the_robot(robot, fuzzy, marker="swervenav/0/wheel_cmd")
        from_policy = reaching_the_robot(robot, policy, marker="swervenav/0/cmd_vel")
        from_tls = reaching_the_robot(robot, fuzzy_over_tls)
    finally:
        for s in (fuzzy, policy, fuzzy_over_tls):
            s.close()
    assert from_fuzzy == {"swervenav/0/goal": 0, "swervenav/0/teleop": 0, "swervenav/0/wheel_cmd": 5,
                          "swervenav/0/cmd_vel": 0}, from_fuzzy
    assert from_policy == {"swervenav/0/goal": 0, "swervenav/0/teleop": 0, "swervenav/0/wheel_cmd": 0,
                           "swervenav/0/cmd_vel": 5}, from_policy
    assert sum(from_tls.values()) == 0, from_tls
