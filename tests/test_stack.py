"""The declared dataflow (stack.yaml): a closed graph over the keys of msgs.TOPICS, in step with
the services' own declarations, with compose.yaml and with the Dockerfile."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

import pytest
import yaml

from services.common import msgs
from services.common.robot import ConfigError
from services.launcher import STACK_FILE, Stack, compose_text, launch_values, render_compose

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def stack() -> Stack:
    return Stack.load(STACK_FILE)


def test_every_topic_is_a_key_of_msgs(stack):
    unknown = stack.topics() - set(msgs.TOPICS)
    assert not unknown, f"stack.yaml names topics msgs.py does not define: {sorted(unknown)}"
    for name in stack.topics():
        assert msgs.TOPICS[name].message is not None  # a message-carrying key, not a liveliness token


def test_every_subscribed_topic_has_a_publisher(stack):
    published = {t for s in stack.services.values() for t in s.publishes}
    for s in stack.services.values():
        missing = set(s.subscribes) - published
        assert not missing, f"{s.name} subscribes {sorted(missing)} that no service publishes"


def test_every_published_topic_is_used(stack):
    subscribed = {t for s in stack.services.values() for t in s.subscribes}
    for s in stack.services.values():
        unused = set(s.publishes) - subscribed
        assert not unused, f"{s.name} publishes {sorted(unused)} that no service subscribes"


def test_msgs_key_table_agrees_with_the_graph(stack):
    """msgs.TOPICS documents who publishes and subscribes each key; the graph must not contradict it."""
    for s in stack.services.values():
        for t in s.publishes:
            publishers = {p.strip() for p in msgs.TOPICS[t].publisher.split(",")}
            assert s.name in publishers, f"msgs.TOPICS[{t!r}].publisher {publishers} lacks {s.name}"
        for t in s.subscribes:
            assert s.name in msgs.TOPICS[t].subscribers, f"msgs.TOPICS[{t!r}].subscribers lacks {s.name}"


@pytest.mark.parametrize("name, module", [("sim", "services.sim.service"), ("planner", "services.planner.service"),
                                          ("policy", "services.policy.service")])
def test_services_declare_what_the_graph_says(stack, name, module):
    mod = importlib.import_module(module)
    assert set(mod.SUBSCRIBES) == set(stack.services[name].subscribes)
    assert set(mod.PUBLISHES) == set(stack.services[name].publishes)
    assert mod.SERVICE == name


def test_fuzzy_inputs_match_the_graph(stack):
    from services.fuzzy.node import INPUTS

    assert set(INPUTS) == set(stack.services["fuzzy"].subscribes)
    assert set(stack.services["fuzzy"].publishes) == {"wheel_cmd", "mode"}


def test_dashboard_subscriptions_match_the_graph(stack):
    if importlib.util.find_spec("dashboard.state") is None:
        pytest.skip("no dashboard module")
    from dashboard.state import SUBSCRIBED

    assert set(SUBSCRIBED) | {"obstacles"} == set(stack.services["dashboard"].subscribes)


def test_every_service_module_runs_with_python_dash_m(stack):
    for s in stack.services.values():
        if s.builtin:
            continue
        if s.optional and not s.available():
            continue
        assert importlib.util.find_spec(f"{s.module}.__main__") is not None, f"no {s.module}/__main__.py"


@pytest.mark.parametrize("module", ["services.sim.service", "services.planner.service", "services.policy.service"])
def test_service_help_lists_the_bus_options(module):
    text = importlib.import_module(module).build_parser().format_help()
    for option in ("--connect", "--listen", "--mode", "--zenoh-config", "--robot", "--log-level"):
        assert option in text


def test_instances_fill_every_template(stack):
    values = launch_values(stack, robots=3, rate=2.5, method="dwa", port=7500)
    inst = stack.instances(values, 3, optional=True, installed_only=False)
    names = [i.name for i in inst]
    assert names == ["sim", "fuzzy.0", "fuzzy.1", "fuzzy.2", "planner", "policy", "dashboard"]
    for i in inst:
        assert "{" not in " ".join(i.argv) and i.argv[-2:] == ("--connect", "tcp/127.0.0.1:7500")
    fuzzy = {i.name: i.argv for i in inst}["fuzzy.2"]
    assert fuzzy[1:5] == ("--robot-id", "2", "--rate-hz", "125")  # 50 Hz x rate
    assert "launcher" not in names  # builtin


def test_compose_yaml_is_generated_from_the_graph(stack):
    on_disk = (ROOT / "compose.yaml").read_text()
    stale = "compose.yaml is stale: run `swervenav compose --out compose.yaml`"
    assert yaml.safe_load(on_disk) == render_compose(stack), stale
    assert on_disk == compose_text(stack)
    services = yaml.safe_load(on_disk)["services"]
    expected = {"router"} | {i.name.replace(".", "-") for i in
                             stack.instances(launch_values(stack), 1, optional=True, installed_only=False)}
    assert set(services) == expected
    for name, svc in services.items():
        assert svc["network_mode"] == "host" and svc["image"] == "swervenav:latest"
        assert svc["restart"] == "on-failure", name  # the router too: nothing else restarts a crashed one
    assert services["router"]["command"][-1] == stack.endpoint(launch_values(stack))


def test_dockerfile_agrees_with_the_graph(stack):
    text = (ROOT / "Dockerfile").read_text()
    exposed = {int(p) for line in re.findall(r"^EXPOSE (.+)$", text, re.M) for p in line.split()}
    values = launch_values(stack)
    ports = {int(stack.fill(p, values)) for s in stack.services.values() for p in s.ports}
    assert exposed == ports
    assert re.search(r"^COPY \. /app$", text, re.M) and "stack.yaml" in text
    assert re.search(r'^CMD \["swervenav", "up"', text, re.M)
    # pyproject: requires-python 3.11; the base is a build argument (scripts/base-image where no registry is)
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11", text, re.M) and re.search(r"^FROM \$\{BASE_IMAGE\}$", text, re.M)
    assert "torch==2.13.0" in text  # pyproject's pin


@pytest.mark.parametrize("raw, message", [
    ([], "mapping"),
    ({"version": 2, "router": {"listen": "x"}, "services": {"a": {"module": "m"}}}, "version"),
    ({"version": 1, "services": {"a": {"module": "m"}}}, "router.listen"),
    ({"version": 1, "router": {"listen": "x"}, "services": {}}, "services"),
    ({"version": 1, "router": {"listen": "x"}, "services": {"a": {}}}, "module"),
    ({"version": 1, "router": {"listen": "x"}, "services": {"a": {"module": "m", "colour": 1}}}, "colour"),
    ({"version": 1, "router": {"listen": "x"}, "services": {"a": {"module": "m", "args": "x"}}}, "args"),
])
def test_bad_stack_files_are_refused(raw, message):
    with pytest.raises(ConfigError, match=message):
        Stack.parse(raw)


def test_unknown_template_values_are_refused(stack):
    with pytest.raises(ConfigError, match="nope"):
        Stack.fill("{nope}", launch_values(stack))
