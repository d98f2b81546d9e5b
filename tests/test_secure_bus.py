"""The secure bus profile (services/common/secure.py): a real router process with
``--secure DIR`` on a free loopback port and real sessions with the credentials it
requires; the ACL is derived from stack.yaml and msgs.TOPICS, so the test derives what it
expects from the same two files (and checks the issue's named facts literally).

- a session with the dashboard's user cannot put wheel_cmd (a subscriber with the sim's
  user receives nothing), fuzzy's can; no credentials, a wrong password, an unknown user:
  no session;
- the whole graph: every identity puts every topic once; a sample arrives exactly where
  stack.yaml says a publisher and a subscriber meet;
- queryables and liveliness: status and latch answer whom msgs.TOPICS names; a forged
  liveliness token of another service is not seen;
- the rules of ``--allow-remote``: beyond loopback only tls/quic; a router listening there
  needs an enabled, default-deny ACL and an authentication;
- credentials: 0700 / 0600, kept across runs, refused when others may read them;
- ``swervenav up --secure``: the whole stack, the dashboard included, comes up with a user
  each (nothing restarts) and drives robot 0 to a goal sent with the launcher's user.
"""

from __future__ import annotations

import json
import os
import stat
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, free_loopback_port, wait_for

import zenoh
from services.common import msgs, secure
from services.common.bus import BusConfig, BusConfigError, zenoh_config
from services.launcher import Stack

pytestmark = pytest.mark.slow

STACK = Stack.load()
SENSORS = ("odom", "imu", "wheel_state", "scan", "points", "collision", "obstacles")


def concrete(topic: str, service: str = "sim") -> str:
    return msgs.TOPICS[topic].pattern.format(robot="0", service=service)


@pytest.fixture(scope="module")
def router(tmp_path_factory, processes_module):
    """(endpoint, credentials directory) of a router process with the secure profile."""
    bus = tmp_path_factory.mktemp("secure") / "bus"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = processes_module.start("router", [sys.executable, "-m", "services.common.router", "--secure", str(bus),
                                             "--listen", endpoint])
    wait_for(lambda: (bus / "launcher.cred").exists() and _connects(endpoint, bus / "launcher.cred"), 20.0,
             "the secure router")
    yield endpoint, bus
    assert proc.poll() is None, processes_module.log(proc)


@pytest.fixture(scope="module")
def processes_module(tmp_path_factory):
    from conftest import Processes

    procs = Processes(tmp_path_factory.mktemp("procs"))
    try:
        yield procs
    finally:
        procs.stop()


def _connects(endpoint: str, creds: Path | None) -> bool:
    try:
        session(endpoint, creds).close()
        return True
    except zenoh.ZError:
        return False


def session(endpoint: str, creds: Path | None) -> zenoh.Session:
    return zenoh.open(BusConfig(mode="client", connect=(endpoint,),
                                credentials=None if creds is None else str(creds)).to_config())


class Sessions:
    """One session per identity, closed together."""

    def __init__(self, endpoint: str, bus: Path, names):
        self.by_name = {n: session(endpoint, secure.credentials_path(bus, n)) for n in names}

    def __getitem__(self, name: str) -> zenoh.Session:
        return self.by_name[name]

    def close(self) -> None:
        for s in self.by_name.values():
            s.close()


LOCAL = [n for n in secure.identities(STACK) if n not in secure.REMOTE_ROLES]


# ---- the facts, on the real router ----------------------------------------
def test_only_the_fuzzy_user_puts_wheel_commands(router):
    endpoint, bus = router
    s = Sessions(endpoint, bus, ["sim", "fuzzy", "dashboard"])
    got: list[str] = []
    try:
        sub = s["sim"].declare_subscriber(msgs.any_robot_key("wheel_cmd"), lambda x: got.append(x.payload.to_bytes()))
        time.sleep(0.5)
        for who in ("dashboard", "fuzzy"):
            pub = s[who].declare_publisher(msgs.key("0", "wheel_cmd"))
            time.sleep(0.3)
            for _ in range(5):
                pub.put(who.encode())
                time.sleep(0.02)
        time.sleep(0.5)
        sub.undeclare()
    finally:
        s.close()
    assert got.count(b"dashboard") == 0 and got.count(b"fuzzy") == 5, got


def test_no_valid_user_no_session(router, tmp_path):
    endpoint, bus = router
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        session(endpoint, None)
    for text in ("fuzzy:not-its-password\n", "nobody:whatever\n"):
        bad = tmp_path / "bad.cred"
        bad.write_text(text)
        bad.chmod(0o600)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            session(endpoint, bad)


# ---- the whole graph -------------------------------------------------------------------
def expected_flows() -> set[tuple[str, str, str]]:
    """(sender, topic, receiver) that stack.yaml allows; the remote roles do not take part."""
    out = set()
    for t in STACK.topics():
        for sender in (s.name for s in STACK.services.values() if t in s.publishes):
            for receiver in (s.name for s in STACK.services.values() if t in s.subscribes):
                if sender != receiver:
                    out.add((sender, t, receiver))
    return out


def test_every_identity_sends_exactly_what_stack_yaml_says_it_publishes(router):
    endpoint, bus = router
    s = Sessions(endpoint, bus, LOCAL)
    got: set[tuple[str, str, str]] = set()
    handles = []
    try:
        for spec in STACK.services.values():
            for t in spec.subscribes:
                key = msgs.WORLD_RESET if t == "reset" else msgs.WORLD_OBSTACLES if t == "obstacles" \
                    else msgs.any_robot_key(t)
                def on(x, t=t, me=spec.name):  # a session's own puts reach it locally, not via the router
                    if (sender := x.payload.to_bytes().decode()) != me:
                        got.add((sender, t, me))
                handles.append(s[spec.name].declare_subscriber(key, on))
        time.sleep(1.0)
        for sender in LOCAL:
            for t in sorted(STACK.topics()):
                s[sender].put(concrete(t), sender.encode())
        wait_for(lambda: got >= expected_flows(), 5.0, "every allowed flow")
        time.sleep(0.5)  # anything not allowed would have arrived by now as well
    finally:
        s.close()
    assert got == expected_flows(), sorted(got ^ expected_flows())
    # the named facts, literally
    senders = {t: {who for who, topic, _ in got if topic == t} for t in STACK.topics()}
    assert senders["wheel_cmd"] == {"fuzzy"} and senders["cmd_vel"] == {"policy"}
    assert all(senders[t] == {"sim"} for t in SENSORS)
    assert all(senders[t] == {"dashboard"} for t in ("teleop", "control", "estop", "cancel", "reset"))
    assert senders["goal"] == {"dashboard", "launcher"}


def test_status_and_latch_answer_whom_msgs_names_and_tokens_cannot_be_forged(router):
    endpoint, bus = router
    s = Sessions(endpoint, bus, LOCAL)
    try:
        handles = [s[who].declare_queryable(concrete(t, who).replace("/0/", "/*/"),
                                            lambda q, who=who, t=t: q.reply(concrete(t, who), who.encode()))
                   for who in ("sim", "fuzzy") for t in ("status", "latch")]
        handles += [s["sim"].liveliness().declare_token(msgs.alive_key("sim", "0")),
                    s["planner"].liveliness().declare_token(msgs.alive_key("fuzzy", "0"))]  # forged
        time.sleep(0.5)

        def answers(who: str, key: str) -> set[str]:
            return {r.ok.payload.to_bytes().decode() for r in s[who].get(key, timeout=1.0) if r.ok is not None}

        for who in LOCAL:
            status = answers(who, msgs.any_status_key().replace("*/status", "0/status"))
            latch = answers(who, "swervenav/0/latch/*")
            expect_status = {"sim", "fuzzy"} if who in msgs.TOPICS["status"].subscribers else set()
            expect_latch = {"sim", "fuzzy"} - {who} if who in msgs.TOPICS["latch"].subscribers else set()
            # a session's own queryable answers it locally, not via the router
            assert (who, status - {who}, latch - {who}) == (who, expect_status - {who}, expect_latch)
        seen = {str(r.ok.key_expr) for r in s["dashboard"].liveliness().get(msgs.alive_key("*"), timeout=1.0)
                if r.ok is not None}
        assert seen == {msgs.alive_key("sim", "0")}, seen
    finally:
        s.close()


# ---- --allow-remote ----------------------------------------------------------------------
REMOTE_FILE = REPO / "configs" / "zenoh-remote.json5"


@pytest.mark.parametrize("endpoint", ["tcp/10.231.9.1:7447", "udp/10.231.9.1:7447", "ws/10.231.9.1:7447"])
def test_beyond_loopback_only_tls_or_quic(endpoint):
    with pytest.raises(BusConfigError, match="only tls/ or quic/"):
        zenoh_config("client", connect=[endpoint], allow_remote=True)
    with pytest.raises(BusConfigError, match="is not loopback"):
        zenoh_config("client", connect=[endpoint.replace(endpoint.split("/")[0], "tls")])  # no --allow-remote
    zenoh_config("client", connect=["tls/10.231.9.1:7448"], allow_remote=True)  # built, never opened
    zenoh_config("client", connect=["quic/10.231.9.1:7448"], allow_remote=True)


def _file(tmp_path: Path, text: str) -> str:
    path = tmp_path / "router.json5"
    path.write_text(text)
    return str(path)


def test_a_router_beyond_loopback_needs_a_default_deny_acl_and_an_authentication(tmp_path):
    listen = ["tcp/127.0.0.1:7447", "tls/10.231.9.1:7448"]
    tls = '"transport": {"link": {"tls": {"enable_mtls": true}}}'
    with pytest.raises(BusConfigError, match="needs access_control enabled"):
        zenoh_config("router", listen=listen, allow_remote=True)
    with pytest.raises(BusConfigError, match="needs access_control enabled"):
        zenoh_config("router", listen=listen, allow_remote=True, config_file=_file(tmp_path, f"{{{tls}}}"))
    allow = '"access_control": {"enabled": true, "default_permission": "allow"}'
    with pytest.raises(BusConfigError, match="must default to deny"):
        zenoh_config("router", listen=listen, allow_remote=True, config_file=_file(tmp_path, f"{{{tls}, {allow}}}"))
    deny = '"access_control": {"enabled": true, "default_permission": "deny"}'
    with pytest.raises(BusConfigError, match="needs an authentication"):
        zenoh_config("router", listen=listen, allow_remote=True, config_file=_file(tmp_path, f"{{{deny}}}"))
    # the documented file: mutual TLS and an ACL, plus the secure profile's users and rules
    config = zenoh_config("router", listen=listen, allow_remote=True, config_file=str(REMOTE_FILE),
                          secure=tmp_path / "bus")
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny" and len(acl["policies"]) == len(secure.identities(STACK))
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == str(tmp_path / "bus" / "users.txt")
    zenoh_config("router", listen=["tcp/127.0.0.1:7447"])  # loopback only: no ACL required


# ---- credentials ---------------------------------------------------------------------------
def test_credentials_are_private_kept_and_refused_when_others_may_read_them(tmp_path):
    bus = tmp_path / "bus"
    names = secure.identities(STACK)
    users = secure.ensure_credentials(bus, names)
    assert stat.S_IMODE(bus.stat().st_mode) == 0o700
    files = [users, *(secure.credentials_path(bus, n) for n in names)]
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    lines = users.read_text().splitlines()
    assert [line.split(":")[0] for line in lines] == names and len({line.split(":")[1] for line in lines}) == len(names)
    assert all(secure.read_credentials(secure.credentials_path(bus, n))[0] == n for n in names)
    before = users.read_text()
    secure.ensure_credentials(bus, names)
    assert users.read_text() == before  # kept: remove the directory to rotate
    cred = secure.credentials_path(bus, "fuzzy")
    cred.chmod(0o644)
    with pytest.raises(BusConfigError, match="others may read it"):
        BusConfig(credentials=str(cred)).to_config()
    users.chmod(0o640)
    with pytest.raises(secure.CredentialError, match="others may read it"):
        secure.ensure_credentials(bus, names)


# ---- swervenav up --secure ---------------------------------------------------------------
def test_up_secure_brings_the_stack_up_with_a_user_each_and_drives(processes, tmp_path):
    port, run_dir = free_loopback_port(), tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{port}"
    up = processes.start("up", [sys.executable, "-m", "services.cli", "up", "--secure", "--method", "dwa",
                                "--rate", "4", "--port", str(port), "--dashboard-port", str(free_loopback_port()),
                                "--api-port", str(free_loopback_port()), "--run-dir", str(run_dir),
                                "--color", "never"])
    creds = run_dir / "bus" / "launcher.cred"
    wait_for(lambda: creds.exists() and _connects(endpoint, creds), 30.0, "the secure router of `up`")
    with pytest.raises(zenoh.ZError):
        session(endpoint, None)  # the launcher's router too wants a user
    launcher = session(endpoint, creds)
    try:
        everyone = {f"{s}/0" for s in ("sim", "fuzzy", "planner", "policy")}  # the dashboard holds no token

        def alive() -> set[str]:
            return {"/".join(str(r.ok.key_expr).split("/")[2:])
                    for r in launcher.liveliness().get(msgs.alive_key("*"), timeout=1.0) if r.ok is not None}

        wait_for(lambda: everyone <= alive(), 90.0, "every service's token (each with its own user)")
        progress: list[msgs.Progress] = []
        sub = launcher.declare_subscriber(msgs.key("0", "progress"),  # noqa: F841
                                          lambda x: progress.append(msgs.decode(msgs.Progress, x.payload.to_bytes())))
        goal = msgs.Goal(time.time(), 4.5, 17.0, 7)
        pub = launcher.declare_publisher(msgs.key("0", "goal"))
        wait_for(lambda: pub.put(msgs.encode(goal)) or any(p.goal_id == 7 for p in progress), 10.0, "the goal taken",
                 interval=0.5)
        wait_for(lambda: any(p.goal_id == 7 and p.state == "reached" for p in progress), 60.0, "robot 0 at the goal")
    finally:
        launcher.close()
    assert up.poll() is None, processes.log(up)
    log = processes.log(up)
    assert "secure bus: every session authenticates" in log and "restarting" not in log, log[-3000:]
    wait_for(lambda: "dashboard ready" in processes.log(up), 30.0, "the dashboard on the secure bus")
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in (run_dir / "bus").iterdir())
    cmdlines = [Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0") for c in _children(up.pid)]
    assert cmdlines and all(b"--zenoh-credentials" in c for c in cmdlines if b"-m" in c)


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
