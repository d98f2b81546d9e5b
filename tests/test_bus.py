"""Zenoh sessions (services/common/bus.py): loopback only, scouting always off."""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from services.common import bus, msgs, router
from services.common.bus import DEFAULT_ROUTER, BusConfigError, check_loopback, zenoh_config


def get(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def assert_no_scouting(config: zenoh.Config) -> None:
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/multicast/listen") is False
    assert get(config, "scouting/gossip/enabled") is False


@pytest.mark.parametrize("mode,connect,listen", [
    ("client", [DEFAULT_ROUTER], []),
    ("peer", [], ["tcp/127.0.0.1:0"]),
    ("router", [], [DEFAULT_ROUTER]),
])
def test_defaults_are_loopback_without_scouting(mode, connect, listen):
    config = zenoh_config(mode)
    assert get(config, "mode") == mode
    assert get(config, "connect/endpoints") == connect
    assert get(config, "listen/endpoints") == listen  # never Zenoh's tcp/[::]:7447
    assert_no_scouting(config)


def test_config_file_cannot_turn_scouting_on_or_leave_the_machine(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: true }, gossip: { enabled: true } },'
                    ' listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    config = zenoh_config(config_file=path)
    assert get(config, "mode") == "peer" and get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert_no_scouting(config)
    assert get(zenoh_config("client", config_file=path), "mode") == "client"  # CLI beats the file
    path.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(BusConfigError, match="not loopback"):
        zenoh_config(config_file=path)
    with pytest.raises(BusConfigError, match="not found"):
        zenoh_config(config_file=tmp_path / "missing.json5")


@pytest.mark.parametrize("endpoint", [
    "tcp/127.0.0.1:7447", "tcp/127.0.0.2:1", "udp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447",
    "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/zenoh.sock",
])
def test_loopback_endpoints_pass(endpoint):
    assert check_loopback(endpoint) == endpoint


@pytest.mark.parametrize("endpoint", [
    "tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/224.0.0.224:7446", "tcp/10.0.0.1:7447", "tcp/example.com:7447",
    "tcp/127.0.0.1", "serial//dev/ttyUSB0", "127.0.0.1:7447", "tcp/127.0.0.1:99999",
])
def test_other_endpoints_are_refused(endpoint):
    with pytest.raises(BusConfigError):
        check_loopback(endpoint)
    with pytest.raises(BusConfigError):
        zenoh_config("peer", listen=[endpoint])


def test_inconsistent_options_are_refused():
    with pytest.raises(BusConfigError):
        zenoh_config("client", connect=[])
    with pytest.raises(BusConfigError):
        zenoh_config("client", listen=["tcp/127.0.0.1:0"])
    with pytest.raises(BusConfigError):
        zenoh_config("router", listen=[])
    with pytest.raises(BusConfigError):
        zenoh_config("satellite")


def test_bus_args():
    p = argparse.ArgumentParser()
    bus.add_bus_args(p)
    args = p.parse_args(["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"])
    assert bus.bus_from_args(args) == bus.BusConfig(None, ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), None, None)
    assert bus.bus_from_args(p.parse_args([])) == bus.BusConfig()
    with pytest.raises(BusConfigError):
        bus.bus_from_args(p.parse_args(["--connect", "tcp/192.168.1.2:7447"]))


def test_clients_talk_through_the_router(zenoh_router, zenoh_client):
    got: list[msgs.Odom] = []
    sub = zenoh_client.declare_subscriber(msgs.key("b0", "odom"),
                                          lambda s: got.append(msgs.decode(msgs.Odom, s.payload.to_bytes())))
    with bus.open_session(connect=(zenoh_router,)) as other:
        odom = msgs.Odom(1.0, 1.0, 2.0, 0.5, 0.1, 0.0, 0.0)
        end = time.monotonic() + 5.0
        while not got and time.monotonic() < end:
            other.put(msgs.key("b0", "odom"), msgs.encode(odom))
            time.sleep(0.02)
    sub.undeclare()
    assert got and got[0] == odom


def test_run_router_and_router_main_stop_on_the_event(loopback_endpoint):
    for target in ("run_router", "main"):
        endpoint = loopback_endpoint()
        stop = threading.Event()
        if target == "run_router":
            thread = threading.Thread(target=bus.run_router, args=(endpoint, stop))
        else:
            thread = threading.Thread(target=router.main, args=(["--listen", endpoint, "--log-level", "ERROR"], stop))
        thread.start()
        try:
            end = time.monotonic() + 5.0
            while True:  # the client only opens once the router listens
                try:
                    with bus.open_session(connect=(endpoint,)) as s:
                        assert s.info.routers_zid()
                    break
                except zenoh.ZError:
                    assert time.monotonic() < end, "the router never came up"
                    time.sleep(0.05)
        finally:
            stop.set()
            thread.join(5.0)
        assert not thread.is_alive()


def test_remote_endpoints_need_an_explicit_opt_in(tmp_path):
    """Loopback by default; --allow-remote lifts only that check (for tls/quic, with an ACL:
    tests/test_secure_bus.py), scouting stays off."""
    import json as _json

    from services.common.bus import BusConfigError, zenoh_config

    with pytest.raises(BusConfigError, match="not loopback"):
        zenoh_config("router", connect=[], listen=["tls/0.0.0.0:7448"])
    with pytest.raises(BusConfigError, match="needs access_control enabled"):
        zenoh_config("router", connect=[], listen=["tls/0.0.0.0:7448"], allow_remote=True)
    remote = Path(__file__).parents[1] / "configs" / "zenoh-remote.json5"
    cfg = zenoh_config("router", connect=[], listen=["tls/0.0.0.0:7448"], allow_remote=True, config_file=remote,
                       secure=tmp_path / "bus")
    assert _json.loads(cfg.get_json("listen/endpoints")) == ["tls/0.0.0.0:7448"]
    assert _json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert _json.loads(cfg.get_json("scouting/gossip/enabled")) is False


def test_the_remote_example_configs_parse():
    from pathlib import Path

    from services.common.bus import zenoh_config

    for name in ("zenoh-remote.json5", "zenoh-operator.json5"):
        path = Path(__file__).parents[1] / "configs" / name
        zenoh_config(config_file=path, allow_remote=True)  # valid for zenoh; no session is opened
