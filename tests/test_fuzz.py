"""Fuzz every key every service subscribes to with 10,000 mutated payloads (tests/fuzz_corpus.py).

On the services' pure cores (the same ``handle`` the processes call for every sample):

- nothing raises;
- the counters account for every payload: received (a duplicate too) or dropped (by
  reason), so none vanishes silently;
- every payload that does not decode as a valid message of the key's schema (the
  oracle: :func:`services.common.msgs.decode` with the robot's limits) is dropped;
- invalid payloads alone never produce motion: the fuzzy node stays in its protective
  stop, the sim applies no wheel command, the policy commands nothing, the planner
  takes no goal.

The bus-level variant (mutated payloads through a real router to the running processes)
is in tests/test_faults.py.
"""

from __future__ import annotations

import pytest
from fuzz_corpus import SEEDS, payloads

from services.common import msgs
from services.common.msgs import BadMessage, Limits, key
from services.common.robot import default_robot
from services.fuzzy.node import INPUTS, FuzzyNode
from services.launcher import Stack
from services.planner.service import PlannerNode, PlannerServiceConfig
from services.policy.service import PolicyNode, PolicyServiceConfig
from services.sim.service import SimNode, SimServiceConfig

ROBOT = default_robot()
LIMITS = Limits.from_robot(ROBOT)
N = 10_000  # payloads per key
GRAPH = Stack.load()
PAIRS = [(s, t) for s in ("sim", "fuzzy", "planner", "policy") for t in GRAPH.services[s].subscribes]


def key_of(topic: str) -> str:
    return {"obstacles": msgs.WORLD_OBSTACLES, "reset": msgs.WORLD_RESET}.get(topic) or key("0", topic)


def valid(service: str, topic: str, payload: bytes) -> bool:
    """The schema oracle: does ``payload`` decode as the key's message (with the robot's limits)?"""
    try:
        msg = msgs.decode(msgs.message_of(topic), payload, limits=None if service == "planner" else LIMITS)
    except BadMessage:
        return False
    if service == "fuzzy" and INPUTS[topic][1] is not None:
        return msg.source == INPUTS[topic][1]
    return True


class Node:
    """One service core behind a uniform ``feed`` and its counters."""

    def __init__(self, service: str):
        self.service = service
        if service == "sim":
            self.core = SimNode(SimServiceConfig(scenario="S1"), ROBOT)
        elif service == "fuzzy":
            self.core = FuzzyNode(ROBOT, 0.3, 50.0)
        elif service == "planner":
            self.core = PlannerNode(PlannerServiceConfig(scenario="S1"), ROBOT)
        else:
            self.core = PolicyNode(PolicyServiceConfig(method="dwa"), ROBOT)

    def feed(self, topic: str, payload: bytes) -> None:
        if self.service == "fuzzy":
            self.core.handle(topic, payload, 0.0)
        elif self.service == "sim":
            self.core.handle(key_of(topic), payload, 0.0, 0.0)
        else:
            self.core.handle(key_of(topic), payload, 0.0)

    def accounted(self) -> int:
        c = self.core.counters.snapshot()
        return sum(v for k, v in c.items() if k.startswith("received.")) + self.core.drops.total()

    def close(self) -> None:
        if self.service == "sim":
            self.core.close()


@pytest.fixture(scope="module")
def nodes():
    made = {s: Node(s) for s in ("sim", "fuzzy", "planner", "policy")}
    yield made
    for n in made.values():
        n.close()


def test_the_corpus_breaks_most_payloads_but_not_all():
    """The mutator is worth its name: mostly invalid, yet some mutations stay valid."""
    for topic in SEEDS:
        got = [valid("policy", topic, p) for p in payloads(topic, 500)]
        assert 0.5 < 1 - sum(got) / len(got) < 1.0, topic


@pytest.mark.slow
@pytest.mark.parametrize("service, topic", PAIRS)
def test_every_fuzzed_payload_is_counted_and_every_invalid_one_dropped(nodes, service, topic):
    node = nodes[service]
    before, drops_before = node.accounted(), node.core.drops.total()
    invalid = 0
    for payload in payloads(topic, N, seed=1):
        invalid += not valid(service, topic, payload)
        node.feed(topic, payload)
    assert node.accounted() - before == N  # each one received (duplicates too) or dropped
    dropped = node.core.drops.total() - drops_before
    assert dropped >= invalid > N // 2
    if topic != "reset" or service == "policy":  # a valid reset may name a scenario that does not exist
        assert dropped == invalid


@pytest.mark.slow
def test_invalid_payloads_alone_never_move_anything():
    """2,000 invalid payloads per key (the fuzzed ones the oracle rejects) on fresh cores."""
    invalid = {t: [p for p in payloads(t, N // 5, seed=2) if not valid("fuzzy" if t in INPUTS else "policy", t, p)]
               for t in SEEDS}
    fuzzy = FuzzyNode(ROBOT, 0.3, 50.0)
    for topic in INPUTS:
        for p in invalid[topic]:
            fuzzy.handle(topic, p, 0.0)
        out = fuzzy.tick(0.01, 1.0)
        assert out.stopped and max(map(abs, out.wheel.speed)) == 0.0, topic
    sim = SimNode(SimServiceConfig(scenario="S1"), ROBOT)
    try:
        for p in invalid["wheel_cmd"]:
            sim.handle(key("0", "wheel_cmd"), p, 0.0, 0.0)
        assert sim.slots["0"].cmd is None
    finally:
        sim.close()
    policy = PolicyNode(PolicyServiceConfig(method="dwa"), ROBOT)
    for topic in GRAPH.services["policy"].subscribes:
        for p in invalid[topic]:
            policy.handle(key_of(topic), p, 0.0)
    assert policy.tick(0.01, 1.0) == []
    planner = PlannerNode(PlannerServiceConfig(scenario="S1"), ROBOT)
    for p in invalid["goal"]:
        planner.handle(key("0", "goal"), p, 0.0)
    assert planner.robots["0"].goal is None
