"""`python -m services.fuzzy`: the fuzzy mode controller as a bus service.

A thin process around :class:`services.fuzzy.node.FuzzyNode` (and so
:class:`services.fuzzy.controller.FuzzyController`), for robot ``<robot>``:

==============  ===================================  ==========================================
subscribes      swervenav/<robot>/cmd_vel            CmdVel (source policy)
                swervenav/<robot>/teleop             CmdVel (source teleop)
                swervenav/<robot>/control            Control: auto | teleop
                swervenav/<robot>/wheel_state        WheelState (measured angles, optional)
                swervenav/<robot>/estop              EStop: the latch (protective stops only)
publishes       swervenav/<robot>/wheel_cmd          WheelCmd, every tick (``--rate-hz``)
                swervenav/<robot>/mode               ModeMsg, every tick
queryable       swervenav/<robot>/status/fuzzy       Status: counters and parameters
                swervenav/<robot>/latch/fuzzy        EStop: this service's latch
liveliness      swervenav/alive/fuzzy/<robot>        while the service runs
==============  ===================================  ==========================================

Zenoh callbacks only copy the payload and its receive time into a bounded
:class:`~services.common.inbox.Inbox` (full: the busiest key's oldest sample is evicted,
never the newest command, counted as ``dropped.queue_full``); the loop drains it, validates, and ticks: every
``--rate-hz`` period, and at once when a command, control or e-stop message arrives
(so a new cmd_vel reaches the wheels without waiting for the next tick; the ramps use
the real time between ticks). With no
fresh command for ``--deadline-ms`` the watchdog publishes zero wheel speeds with the
wheel angles kept; on exit the service publishes one last protective stop. It starts
stopped: before its first tick it reads the e-stop latch from the other holders on the
bus (``services/common/latch.py``), so a restarted fuzzy service keeps an e-stop.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from functools import partial

import zenoh

from services.common import msgs
from services.common.args import non_negative, positive
from services.common.inbox import Inbox
from services.common.latch import LatchTable
from services.common.bus import BusConfig, add_bus_args, bus_from_args, open_session
from services.common.msgs import ServiceState, alive_key, encode, key, status_key
from services.common.process import FixedRate, adopt_latches, service_main
from services.common.robot import RobotConfig
from services.fuzzy.controller import ControllerSettings
from services.fuzzy.node import INPUTS, FuzzyNode, TickOutput

log = logging.getLogger(__name__)

SERVICE = "fuzzy"
INBOX_SIZE = 256  # queued input samples between two ticks
WAKE_TOPICS = frozenset({"cmd_vel", "teleop", "control", "estop"})  # tick at once on these
MIN_GAP = 2e-3  # [s] event ticks at most this often (500 Hz): a cmd_vel storm is coalesced


@dataclass(frozen=True)
class FuzzyServiceConfig:
    """Options of the fuzzy service (``--help`` lists them with units)."""

    robot_id: str = "0"  # which robot's keys to serve
    deadline_ms: float = 300.0  # [ms] a command older than this triggers the protective stop
    rate_hz: float = 50.0  # [Hz] control loop and publishing rate
    robot: str | None = None  # robot config file (YAML/TOML); None: the shipped robot
    bus: BusConfig = field(default_factory=BusConfig)
    time_scale: float = 1.0  # sim seconds per wall second (the sim's --rate), for the ramps
    min_dwell: float | None = None  # [s] minimum time in a mode (None: ControllerSettings' default)




def _robot_id(text: str) -> str:
    try:
        return msgs.check_robot_id(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    d = FuzzyServiceConfig()
    p = argparse.ArgumentParser(
        prog="python -m services.fuzzy",
        description="Fuzzy mode controller service: cmd_vel/teleop -> wheel_cmd + mode, "
        "with a watchdog protective stop.",
    )
    p.add_argument("--robot-id", type=_robot_id, default=d.robot_id,
                   help=f"robot id in the key expressions (default: {d.robot_id})")
    p.add_argument("--deadline-ms", type=positive, default=d.deadline_ms,
                   help=f"[ms] command freshness deadline before the protective stop (default: {d.deadline_ms:g})")
    p.add_argument("--time-scale", type=positive, default=d.time_scale,
                   help="sim seconds per wall second, i.e. the sim's --rate (default: 1)")
    p.add_argument("--rate-hz", type=positive, default=d.rate_hz,
                   help=f"[Hz] control loop rate (default: {d.rate_hz:g})")
    p.add_argument("--min-dwell", type=non_negative, default=None, metavar="S",
                   help=f"[s] minimum time in a motion mode (default: {ControllerSettings().min_dwell:g}; "
                        "`swervenav up` passes the one the policy was trained with)")
    p.add_argument("--robot", default=None, metavar="FILE",
                   help="robot config file, YAML or TOML (default: the shipped robot)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_bus_args(p)
    return p


def config_from_args(args: argparse.Namespace) -> FuzzyServiceConfig:
    return FuzzyServiceConfig(args.robot_id, args.deadline_ms, args.rate_hz, args.robot, bus_from_args(args),
                              args.time_scale, args.min_dwell)


class FuzzyService:
    """The node, its inbox and the bus handles of one running service."""

    def __init__(self, config: FuzzyServiceConfig, robot: RobotConfig):
        self.config = config
        self.robot = robot
        self.node = FuzzyNode(robot, config.deadline_ms / 1e3, config.rate_hz,
                              ControllerSettings.with_dwell(config.min_dwell), time_scale=config.time_scale,
                              robot_id=config.robot_id, latches=LatchTable())  # stopped until read
        self.inbox: Inbox[tuple[str, bytes, float]] = Inbox(INBOX_SIZE)
        self.wake = threading.Event()  # a command arrived: tick now
        self.state: ServiceState = "starting"
        self.params: dict[str, bool | int | float | str] = {
            "robot_id": config.robot_id,
            "deadline_ms": float(config.deadline_ms),
            "rate_hz": float(config.rate_hz),
            "robot": robot.name,
            "inbox_size": INBOX_SIZE,
            "min_dwell": float(self.node.controller.settings.min_dwell),
        }

    # ---- Zenoh callbacks (Zenoh's threads: copy and return) -----------------------
    def on_sample(self, topic: str, sample: zenoh.Sample) -> None:
        # Full: the busiest key's oldest sample is evicted, never the newest command.
        if self.inbox.put(topic, (topic, sample.payload.to_bytes(), time.monotonic(), time.time())):
            self.node.drops.drop("queue_full")
        if topic in WAKE_TOPICS:
            self.wake.set()

    def on_query(self, query: zenoh.Query) -> None:
        status = self.node.status(time.time(), self.state, self.params)
        query.reply(status_key(self.config.robot_id, SERVICE), encode(status))

    # ---- loop --------------------------------------------------------------------
    def drain(self) -> None:
        for topic, payload, received, wall in self.inbox.drain():
            self.node.handle(topic, payload, received, wall)

    def serve(self, session: zenoh.Session, stop_event: threading.Event) -> None:
        robot_id = self.config.robot_id
        publishers = {t: session.declare_publisher(key(robot_id, t)) for t in ("wheel_cmd", "mode")}
        # Held until the session closes (a dropped handle may undeclare its entity).
        handles: list[object] = [
            session.declare_subscriber(key(robot_id, topic), partial(self.on_sample, topic))
            for topic in INPUTS
        ]
        handles.append(session.declare_queryable(status_key(robot_id, SERVICE), self.on_query))
        publishers["wheel_cmd"].put(encode(self.node.stop_output(time.time()).wheel))  # stopped while it reads
        handles.append(adopt_latches(session, self.node.latches, SERVICE, self.node.robot_ids))
        handles.append(session.liveliness().declare_token(alive_key(SERVICE, robot_id)))
        log.info("fuzzy service for robot %s: %s", robot_id, self.params)

        def publish(out: TickOutput) -> None:
            publishers["wheel_cmd"].put(encode(out.wheel))
            publishers["mode"].put(encode(out.mode))
            self.node.counters.add("published.wheel_cmd")
            self.node.counters.add("published.mode")

        pace = FixedRate(self.node.period)
        try:
            while not stop_event.is_set():
                self.drain()
                out = self.node.tick(time.monotonic(), time.time())
                self.state = self.node.state
                publish(out)
                last = time.monotonic()
                if not pace.wait(self.wake):  # woken by a command: tick now, but not faster than MIN_GAP
                    gap = time.monotonic() - last
                    if gap < MIN_GAP:
                        stop_event.wait(MIN_GAP - gap)
        finally:
            self.state = "stopping"
            publish(self.node.stop_output(time.time()))  # a last protective stop
            log.info("fuzzy service for robot %s stopped: %s", robot_id, self.node.counters.snapshot())


def run(config: FuzzyServiceConfig, stop_event: threading.Event) -> None:
    """Open the session and serve until ``stop_event`` is set (raises ConfigError, ZError)."""
    robot = RobotConfig.load(config.robot)
    service = FuzzyService(config, robot)
    with open_session(config.bus) as session:
        service.serve(session, stop_event)


def _validate(config: FuzzyServiceConfig) -> str | None:
    if config.deadline_ms < 1e3 / config.rate_hz:
        return (f"--deadline-ms {config.deadline_ms:g} is shorter than one tick "
                f"({1e3 / config.rate_hz:g} ms at --rate-hz {config.rate_hz:g})")
    return None


def main(argv: list[str] | None = None, stop_event: threading.Event | None = None) -> int:
    """Run the service; set ``stop_event`` (or SIGINT/SIGTERM) to stop it."""
    return service_main(argv, stop_event, build_parser, config_from_args, run, _validate)


if __name__ == "__main__":
    sys.exit(main())
