"""The sim, planner and policy services: their bus-free cores with a fake clock, then the
real processes (sim + fuzzy + planner + policy) on a loopback Zenoh router: a goal sent on
the bus is reached in S1, garbage on every subscribed key is survived and counted."""

from __future__ import annotations

import math
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import Bus, Processes, free_loopback_port, wait_for

from services.common import msgs
from services.common.msgs import (
    Cancel,
    Goal,
    Imu,
    ModeMsg,
    Odom,
    Progress,
    Reset,
    Scan,
    ScanPoints,
    Status,
    Waypoint,
    WheelCmd,
    WheelState,
    encode,
    key,
)
from services.common.robot import default_robot
from services.launcher import Stack
from services.planner.follower import LOOKAHEAD
from services.planner.service import PlannerNode, PlannerServiceConfig
from services.policy.service import PolicyNode, PolicyServiceConfig
from services.sim.lidar import LidarConfig, normalise
from services.sim.service import SimNode, SimServiceConfig, fleet_starts
from services.task.observation import TaskConfig, goal_polar, make_obs

ROBOT = default_robot()
START = (8.492780527785992, 16.845978771654917, 0.8778688504940382)  # S1 task 0's start
GOAL = (4.5, 17.0)  # 4 m west of it along the open north corridor, a straight path
BLOCKED_GOAL = (6.0, 3.6)  # inside shelf_0_0
GARBAGE = [b"", b"\x00garbage", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 99, "type": "odom"}),
           encode(msgs.Collision(1.0, "x"))]  # a valid message of the wrong type on every key but collision's


def drops(status: Status) -> int:
    return status.counters.get("dropped", 0)


# ---- the sim core ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_node():
    node = SimNode(SimServiceConfig(robots=2, task=0), ROBOT)
    yield node
    node.close()


def wheel_cmd(speed: float, steer: float = 0.0, stamp: float = 1.0) -> bytes:
    return encode(WheelCmd(stamp, [steer] * 4, [speed] * 4, "SM", "policy"))


def test_sim_publishes_every_topic_per_robot_and_scans_every_fourth_step(sim_node):
    out = sim_node.step(0.0, 1.0)
    keys = {k for k, _ in out}
    for rid in ("0", "1"):
        assert {key(rid, t) for t in ("odom", "imu", "wheel_state", "scan", "points")} <= keys
    assert msgs.WORLD_OBSTACLES in keys
    odom = dict(out)[key("0", "odom")]
    assert (odom.x, odom.y) == pytest.approx(START[:2], abs=0.05)
    scan = dict(out)[key("0", "scan")]
    assert isinstance(scan, Scan) and len(scan.ranges) == 36 and 0 < scan.min_clearance < 10
    assert isinstance(dict(out)[key("0", "points")], ScanPoints)
    later = [{k for k, _ in sim_node.step(0.025 * i, 1.0)} for i in range(1, 5)]
    assert [key("0", "scan") in ks for ks in later] == [False, False, False, True]
    obstacles = dict(out)[msgs.WORLD_OBSTACLES]
    assert len(obstacles.circles) == 2 and len(obstacles.boxes) == 12 + 4  # shelves + boundary walls


def test_sim_watchdog_stops_stale_wheel_commands(sim_node):
    t = 10.0
    sim_node.handle(key("0", "wheel_cmd"), wheel_cmd(0.6), received=t)
    for i in range(11):  # fresh for 0.3 s (a fake monotonic clock)
        out = dict(sim_node.step(t + 0.025 * i, 1.0))
    out = dict(sim_node.step(t + 0.28, 1.0))
    assert min(out[key("0", "wheel_state")].speed) > 0.3
    assert max(map(abs, out[key("1", "wheel_state")].speed)) < 1e-3  # robot 1 has no command
    stops = sim_node.counters.get("watchdog_stops")
    for i in range(40):  # from 0.31 s on the command is stale: wheel speeds 0
        out = dict(sim_node.step(t + 0.31 + 0.025 * i, 1.0))
    assert sim_node.counters.get("watchdog_stops") == stops + 1
    assert max(map(abs, out[key("0", "wheel_state")].speed)) < 0.02
    assert sim_node.status("0", 1.0, "running", {}).state == "protective_stop"


def test_sim_drops_garbage_and_out_of_range_commands(sim_node):
    before = sim_node.drops.total()
    for payload in [*GARBAGE, wheel_cmd(50.0), encode(WheelCmd(1.0, [0.0] * 4, [math.pi] * 4, "SM"))]:
        assert sim_node.handle(key("0", "wheel_cmd"), payload, 0.0) is None
    assert sim_node.handle("swervenav/7/wheel_cmd", wheel_cmd(0.1), 0.0) is None  # no robot 7
    assert sim_node.handle(msgs.WORLD_RESET, encode(Reset(1.0, "no_such_scenario", 1, 5)), 0.0) is None
    assert sim_node.drops.total() - before == len(GARBAGE) + 4
    snap = sim_node.drops.snapshot()
    assert snap["range"] >= 2 and snap["robot"] >= 1 and snap["scenario"] >= 1


def test_sim_records_the_loop_latency_of_the_first_answer_to_each_scan(sim_node):
    before = sim_node.slots["1"].loop.answers
    rid = "1"
    sim_node.slots[rid].scan_stamps.extend((100.0, 100.1))  # scans this sim published at these stamps
    # A repeat, a late one, and an origin no scan of this sim had (forged: 1e300 would overflow the p99).
    for origin, arrival in ((100.0, 100.004), (100.0, 100.030), (100.1, 100.302), (1e300, 100.4)):
        cmd = encode(WheelCmd(1.0, [0.0] * 4, [0.1] * 4, "SM", "policy", origin))
        sim_node.handle(key(rid, "wheel_cmd"), cmd, 0.0, received_wall=arrival)
    loop = sim_node.slots[rid].loop
    assert loop.answers - before == 2 and loop.late == 1  # 202 ms > the 100 ms scan period
    assert sorted(loop.values()[-2:]) == pytest.approx([0.004, 0.202])
    counters = sim_node.status(rid, 1.0, "running", {}).counters
    assert counters["loop.answers"] == loop.answers and counters["loop.max_us"] == pytest.approx(202_000, abs=1)


def test_sim_reset_rebuilds_and_restarts():
    node = SimNode(SimServiceConfig(robots=1, task=3), ROBOT)
    try:
        node.handle(key("0", "wheel_cmd"), wheel_cmd(0.5), 0.0)
        for i in range(10):
            node.step(0.025 * i, 1.0)
        node.handle(msgs.WORLD_RESET, encode(Reset(1.0, "S1", 3, 1)), 1.0)
        assert node.robot_ids() == ["0", "1", "2"]
        out = dict(node.step(1.0, 1.0))
        tasks = node.scenario.tasks
        chosen = [node.slots[str(i)].task for i in range(3)]
        assert chosen == fleet_starts(node.scenario, ROBOT, 3, 3) and chosen[0] == 3
        for i in range(3):
            o = out[key(str(i), "odom")]
            assert (o.x, o.y) == pytest.approx(tasks[chosen[i]].start[:2], abs=0.05)
        assert node.status("2", 1.0, "running", {}).counters["sim_time_ms"] == 25
    finally:
        node.close()


def test_a_reset_with_a_task_moves_robot_0_to_that_tasks_start():
    """The tour's reset (Reset.task): same world, robot 0 at task 7's start, robot 1 at the next free one."""
    node = SimNode(SimServiceConfig(robots=2, task=0), ROBOT)
    try:
        node.handle(msgs.WORLD_RESET, encode(Reset(1.0, "S1", 2, 1, task=7)), 0.0)
        out = dict(node.step(0.0, 1.0))
        chosen = [node.slots[str(i)].task for i in range(2)]
        assert chosen == fleet_starts(node.scenario, ROBOT, 2, 7) and chosen[0] == 7
        for i in range(2):
            o = out[key(str(i), "odom")]
            assert (o.x, o.y) == pytest.approx(node.scenario.tasks[chosen[i]].start[:2], abs=0.05)
        assert node.status("0", 1.0, "running", {}).params["task"] == 7
        before = node.drops.total()  # a task the scenario does not have: dropped, the world kept
        assert node.handle(msgs.WORLD_RESET, encode(Reset(1.0, "S1", 2, 2, task=999)), 0.0) is None
        assert node.drops.total() == before + 1 and node.slots["0"].task == 7
        assert Reset(1.0, "S1", 1, 3).task == -1  # absent on the wire (an older dashboard): as before
    finally:
        node.close()


def test_sim_lockstep_steps_on_every_robots_command_or_the_tick():
    node = SimNode(SimServiceConfig(robots=2, lockstep=True, tick_ms=200.0), ROBOT)
    try:
        node.step(0.0, 1.0)
        assert not node.due(0.05)
        node.handle(key("0", "wheel_cmd"), wheel_cmd(0.2), 0.05)
        assert not node.due(0.06)  # robot 1 has not answered yet
        node.handle(key("1", "wheel_cmd"), wheel_cmd(0.2), 0.07)
        assert node.due(0.07)
        node.step(0.07, 1.0)
        assert not node.due(0.1) and node.due(0.27)  # no command for tick_ms: step anyway
    finally:
        node.close()


def test_planner_takes_the_movers_the_sim_announces():
    sim = SimNode(SimServiceConfig(scenario="S3"), ROBOT)
    try:
        announced = sim.obstacles(1.0)
        moving = len(sim.scenario.dynamic)
    finally:
        sim.close()
    planner = PlannerNode(PlannerServiceConfig(scenario="S3"), ROBOT)
    assert moving > 0 and planner.handle(msgs.WORLD_OBSTACLES, encode(announced), 0.0) is not None
    assert len(planner.movers) == moving  # the static obstacles are not movers


# ---- the planner core ------------------------------------------------------------------
def odom(x: float, y: float, yaw: float = 0.0) -> bytes:
    return encode(Odom(1.0, x, y, yaw, 0.0, 0.0, 0.0))


@pytest.fixture
def planner():
    return PlannerNode(PlannerServiceConfig(robots=2), ROBOT)


def outputs(node, now: float) -> dict[str, msgs.Message]:
    return dict(node.tick(now, 1.0))


def test_planner_plans_publishes_waypoints_and_reaches(planner):
    planner.handle(key("0", "odom"), odom(*START), 0.0)
    planner.handle(key("0", "goal"), encode(Goal(1.0, *GOAL, 1)), 0.0)
    out = outputs(planner, 0.1)
    path, wp, prog = out[key("0", "path")], out[key("0", "waypoint")], out[key("0", "progress")]
    assert path.points[0] == pytest.approx(START[:2]) and path.points[-1] == pytest.approx(GOAL)
    assert prog.state == "active" and prog.goal_id == 1 and prog.remaining == pytest.approx(path.length, abs=0.01)
    assert math.dist((wp.x, wp.y), START[:2]) == pytest.approx(LOOKAHEAD, abs=0.05)  # the carrot the policies train on
    assert out[key("1", "progress")].state == "idle" and key("1", "waypoint") not in out
    planner.handle(key("0", "odom"), odom(4.6, 17.05), 0.2)  # arrived (0.11 m): the final approach
    out = outputs(planner, 0.3)
    wp, prog = out[key("0", "waypoint")], out[key("0", "progress")]
    assert prog.state == "active" and "final approach" in prog.detail
    assert wp.dock and (wp.x, wp.y) == pytest.approx(GOAL)  # onto the goal itself
    planner.handle(key("0", "odom"), odom(GOAL[0] + 0.03, GOAL[1]), 0.35)  # within the docking tolerance
    out = outputs(planner, 0.4)
    assert out[key("0", "progress")].state == "reached" and key("0", "waypoint") not in out
    planner.handle(key("0", "goal"), encode(Goal(1.0, *GOAL, 1)), 0.4)  # the same goal again: ignored
    assert outputs(planner, 0.5)[key("0", "progress")].state == "reached"


def test_the_final_approach_ends_after_dock_time_where_the_robot_stands(planner):
    planner.handle(key("0", "odom"), odom(*START), 0.0)
    planner.handle(key("0", "goal"), encode(Goal(1.0, *GOAL, 1)), 0.0)
    outputs(planner, 0.1)
    t, states, docks = 0.1, [], 0
    while t < 4.0:  # the robot stands 0.11 m off the goal: 3 s of approach (30 ticks), then reached
        t += 0.1
        planner.handle(key("0", "odom"), odom(4.6, 17.05), t)
        out = outputs(planner, t)
        states.append(out[key("0", "progress")].state)
        docks += key("0", "waypoint") in out and out[key("0", "waypoint")].dock
    assert states.index("reached") == 30 and set(states[30:]) == {"reached"} and docks == 30
    assert PlannerNode(PlannerServiceConfig(dock_time=0.0), ROBOT).dock_ticks == 0  # reached on arrival


def test_planner_reports_planning_errors_without_crashing(planner):
    planner.handle(key("0", "odom"), odom(*START), 0.0)
    planner.handle(key("0", "goal"), encode(Goal(1.0, *BLOCKED_GOAL, 4)), 0.0)
    prog = outputs(planner, 0.1)[key("0", "progress")]
    assert prog.state == "failed" and "shelf_0_0" in prog.detail and prog.goal_id == 4
    assert "failed" in planner.status("0", 1.0, "running", {}).detail
    planner.handle(key("0", "goal"), encode(Goal(1.0, 50.0, 50.0, 5)), 0.1)  # off the map
    prog = outputs(planner, 0.2)[key("0", "progress")]
    assert prog.state == "failed" and "outside" in prog.detail
    assert planner.counters.get("planning_errors") == 2


def test_planner_cancel_stale_odometry_and_replanning(planner):
    planner.handle(key("0", "odom"), odom(*START), 0.0)
    planner.handle(key("0", "goal"), encode(Goal(1.0, 23.0, 16.5, 2)), 0.0)
    assert key("0", "waypoint") in outputs(planner, 0.1)
    assert key("0", "waypoint") not in outputs(planner, 1.0)  # odometry 1 s old: no waypoint
    for i in range(planner.stuck_ticks + 2):  # standing still for --stuck-s: re-plan
        planner.handle(key("0", "odom"), odom(*START), 1.0 + 0.1 * i)
        outputs(planner, 1.0 + 0.1 * i)
    assert planner.robots["0"].replans == 1 and planner.counters.get("replans") == 1
    planner.handle(key("0", "collision"), encode(msgs.Collision(1.0, "pillar_0")), 3.0)
    planner.handle(key("0", "odom"), odom(*START), 3.0)
    outputs(planner, 3.0)
    assert planner.robots["0"].replans == 2 and "collision" in planner.robots["0"].detail
    planner.handle(key("0", "cancel"), encode(Cancel(1.0, 2)), 3.1)
    prog = outputs(planner, 3.1)[key("0", "progress")]
    assert prog.state == "idle" and prog.detail == "cancelled"


def test_a_service_shell_keeps_one_token_per_robot_through_resets():
    """FleetService on a real loopback bus: the planner's tokens follow a reset to 3 robots
    and back to 1, each robot's status answers on its own key, and a stop takes them all."""
    import threading

    from services.common.bus import open_router, open_session
    from services.planner.service import PlannerService

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    stop = threading.Event()
    try:
        client = open_session(mode="client", connect=(endpoint,))
        served = open_session(mode="client", connect=(endpoint,))
        service = PlannerService(PlannerServiceConfig(), PlannerNode(PlannerServiceConfig(), ROBOT))
        thread = threading.Thread(target=service.serve, args=(served, stop), daemon=True)
        thread.start()
        bus = Bus(client)
        planners = lambda: {a for a in bus.alive() if a.startswith("planner/")}  # noqa: E731
        wait_for(lambda: planners() == {"planner/0"}, 10.0, "the planner's one token")
        bus.put(msgs.WORLD_RESET, Reset(1.0, "S2", 3, 1))
        wait_for(lambda: planners() == {"planner/0", "planner/1", "planner/2"}, 10.0, "a token per robot")
        status = bus.status("planner", "2")
        assert status.params["robots"] == 3 and status.params["scenario"] == "S2" and status.state == "running"
        bus.put(msgs.WORLD_RESET, Reset(2.0, "S1", 1, 2))
        wait_for(lambda: planners() == {"planner/0"}, 10.0, "robots 1 and 2's tokens undeclared")
        stop.set()
        thread.join(5.0)
        assert not thread.is_alive() and service.state == "stopping"
        wait_for(lambda: planners() == set(), 10.0, "no planner token after the stop")
        client.close()
        served.close()
    finally:
        stop.set()
        router.close()


def test_planner_drops_garbage(planner):
    for topic in ("goal", "cancel", "odom", "collision"):
        for payload in GARBAGE:
            planner.handle(key("0", topic), payload, 0.0)
    for payload in GARBAGE:
        planner.handle(msgs.WORLD_OBSTACLES, payload, 0.0)
        planner.handle(msgs.WORLD_RESET, payload, 0.0)
    # The Collision sample is valid on the collision key: 6 topics x 6 payloads - 1.
    assert planner.drops.total() == 6 * len(GARBAGE) - 1
    assert outputs(planner, 0.0)[key("0", "progress")].state == "idle"


# ---- the policy core -------------------------------------------------------------------
def policy_inputs(node: PolicyNode, rid: str, t: float, wp=(10.5, 18.5), skip: tuple[str, ...] = ()) -> None:
    sectors = np.full(36, 5.0)
    sectors[18] = 1.2  # an obstacle 1.2 m ahead
    lidar = LidarConfig()
    payloads = {
        "scan": encode(Scan(1.0, normalise(sectors, lidar), lidar.max_range, 1.2)),
        "points": encode(ScanPoints(1.0, [(2.4, 0.0), (2.4, 0.3)])),
        "imu": encode(Imu(1.0, 0.1, -0.1, 0.02)),
        "odom": odom(*START),
        "waypoint": encode(Waypoint(1.0, wp[0], wp[1], 1)),
    }
    for topic, payload in payloads.items():
        if topic not in skip:
            assert node.handle(key(rid, topic), payload, t) is not None


def test_policy_dwa_commands_only_on_fresh_inputs():
    node = PolicyNode(PolicyServiceConfig(method="dwa", robots=2), ROBOT)
    assert node.tick(0.0, 1.0) == [] and node.counters.get("idle") == 2  # no waypoint yet
    policy_inputs(node, "0", 0.0)
    out = node.tick(0.05, 1.0)
    assert [k for k, _ in out] == [key("0", "cmd_vel")]
    cmd = out[0][1]
    assert cmd.source == "policy"
    assert all(abs(v) <= lim + 1e-9 for v, lim in zip((cmd.vx, cmd.vy, cmd.wz), ROBOT.limits))
    assert node.tick(0.35, 1.0) == [] and node.counters.get("stale.scan") == 1  # 350 ms old: stale
    policy_inputs(node, "0", 1.0, skip=("odom",))
    assert node.tick(1.05, 1.0) == [] and node.counters.get("stale.odom") == 1
    policy_inputs(node, "0", 2.0)
    node.handle(key("0", "cancel"), encode(Cancel(1.0, 0)), 2.0)
    assert node.tick(2.05, 1.0) == []  # cancelled: no waypoint
    assert node.status("0", 1.0, "running", {}).state == "protective_stop"


def test_the_points_are_moved_from_the_scan_pose_into_the_newest_frame():
    """Odom comes at the sim's 40 Hz, scans at 10 Hz: the points belong to the odom of their
    stamp, not to the newest one. The planner gets them in the newest body frame (the same
    world points: the tracker would otherwise read the robot's motion as the world's, and
    an obstacle ahead would look further off than it is), with the scan's stamp."""
    from services.planner.local import to_body

    node = PolicyNode(PolicyServiceConfig(method="dwa"), ROBOT)
    policy_inputs(node, "0", 0.0)  # scan and points stamped 1.0, odom at START stamped 1.0
    x, y, th = START
    for k in range(1, 4):  # three younger odoms, the robot 0.1 m further along x each
        node.handle(key("0", "odom"), encode(Odom(1.0 + 0.025 * k, x + 0.1 * k, y, th, 0.0, 0.0, 0.0)), 0.01 * k)
    r = node.robots["0"]
    assert r.odom_at(1.06).x == pytest.approx(x + 0.2) and r.odom_at(0.5) is None  # nothing that old is held
    seen = []
    planner_act = r.planner.act
    r.planner.act = lambda c: seen.append(c) or planner_act(c)
    assert node.tick(0.05, 2.0)
    ctx = seen[0]
    assert ctx.pose == pytest.approx([x + 0.3, y, th]) and ctx.stamp == 1.0  # the newest pose, the scan's time
    assert ctx.goal == pytest.approx(to_body((x + 0.3, y, th), [(10.5, 18.5)])[0])
    scan_world = [(x + c * px - s * py, y + s * px + c * py) for c, s in [(np.cos(th), np.sin(th))]
                  for px, py in [(2.4, 0.0), (2.4, 0.3)]]  # policy_inputs' points from the scan's pose
    np.testing.assert_allclose(ctx.points, to_body(ctx.pose, scan_world), atol=1e-9)
    assert np.abs(ctx.points - [(2.4, 0.0), (2.4, 0.3)]).max() > 0.1  # the robot went on 0.3 m since the scan


def test_policy_scan_trigger_answers_each_scan_once_with_its_stamp_as_origin():
    node = PolicyNode(PolicyServiceConfig(method="dwa", robots=2), ROBOT)
    policy_inputs(node, "0", 0.0)
    policy_inputs(node, "1", 0.0)
    assert node.pending() == ["0", "1"]  # both scans (stamp 1.0) unanswered
    out = node.tick(0.05, 2.0, only=node.pending())
    assert {k for k, _ in out} == {key("0", "cmd_vel"), key("1", "cmd_vel")}
    assert all(c.origin == 1.0 and c.stamp == 2.0 for _, c in out)
    assert node.pending() == []  # answered: no second command for the same scan
    lidar = LidarConfig()
    node.handle(key("1", "scan"), encode(Scan(1.1, normalise(np.full(36, 5.0), lidar), lidar.max_range, 5.0)), 0.1)
    assert node.pending() == ["1"] and node.counters.get("overtaken.scan") == 0
    node.handle(key("0", "scan"), encode(Scan(1.1, normalise(np.full(36, 5.0), lidar), lidar.max_range, 5.0)), 0.1)
    node.handle(key("0", "scan"), encode(Scan(1.2, normalise(np.full(36, 5.0), lidar), lidar.max_range, 5.0)), 0.1)
    assert node.counters.get("overtaken.scan") == 1  # 1.1 never answered: only 1.2 will be
    node.robots["0"].answered = 1.2
    out = node.tick(0.12, 2.1, only=node.pending())
    assert [(k, c.origin) for k, c in out] == [(key("1", "cmd_vel"), 1.1)]


def test_policy_state_holds_the_imu_averaged_over_the_control_period(random_policy):
    """The sim's IMU comes every 25 ms; the policy trained on Delta v over its 0.1 s step."""
    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(random_policy)), ROBOT)
    policy_inputs(node, "0", 0.0)
    for k, ax in enumerate([9.0, 9.0, 0.4, 0.8, 1.2, 1.6]):  # the last four are within 0.1 s of the newest
        node.handle(key("0", "imu"), encode(Imu(2.0 + 0.025 * k, ax, -ax, 0.01 * k)), 0.01)
    assert node.imu_mean(node.robots["0"]) == pytest.approx([1.0, -1.0, 0.035])
    seen = []
    act = node.policy.act
    node.policy.act = lambda obs: seen.append(obs.copy()) or act(obs)
    assert node.tick(0.05, 3.0)
    lidar = LidarConfig()
    sectors = np.full(36, 5.0)
    sectors[18] = 1.2
    d, b = goal_polar(np.array(START), np.array([10.5, 18.5]))
    expected = make_obs(ROBOT, lidar, TaskConfig(), sectors[None], np.atleast_1d(d), np.atleast_1d(b),
                        np.array([[1.0, -1.0, 0.035]]))
    assert seen[0] == pytest.approx(expected, abs=1e-5)


def test_policy_trigger_option():
    from services.common.robot import ConfigError

    with pytest.raises(ConfigError, match="trigger"):
        PolicyNode(PolicyServiceConfig(method="dwa", trigger="sometimes"), ROBOT)


@pytest.fixture(scope="module")
def random_policy(tmp_path_factory) -> Path:
    """A random-weights hierarchical policy directory (until a trained one ships)."""
    from services.policy.networks import Actor, Policy

    import torch

    torch.manual_seed(0)
    meta = {"obs_dim": 41, "act_dim": 3, "hidden": 64, "action_mode": "hierarchical"}
    path = tmp_path_factory.mktemp("policy")
    Policy(Actor(41, 3, 64), meta).save(path)
    return path


def test_policy_proposed_batches_robots_and_builds_the_state(random_policy):
    from services.policy.networks import Policy

    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(random_policy), robots=2), ROBOT)
    policy_inputs(node, "0", 0.0)
    policy_inputs(node, "1", 0.0, wp=(8.5, 14.0))
    calls = []
    act = node.policy.act
    node.policy.act = lambda obs: calls.append(obs.shape) or act(obs)
    out = dict(node.tick(0.05, 1.0))
    assert calls == [(2, 41)] and set(out) == {key("0", "cmd_vel"), key("1", "cmd_vel")}
    # The state is make_obs's on the sim's sectors (normalise -> wire -> denormalise -> normalise).
    inputs = {t: m for t, (m, _) in node.robots["0"].latest.items()}
    sectors = np.full(36, 5.0)
    sectors[18] = 1.2
    d, b = goal_polar(np.array(START), np.array([10.5, 18.5]))
    expected = make_obs(ROBOT, LidarConfig(), TaskConfig(), sectors[None], np.atleast_1d(d), np.atleast_1d(b),
                        np.array([[0.1, -0.1, 0.02]]))
    assert node.observation(inputs) == pytest.approx(expected, abs=1e-5)
    a = Policy.load(random_policy).act(expected)[0]
    c = out[key("0", "cmd_vel")]
    assert (c.vx, c.vy, c.wz) == pytest.approx(a * ROBOT.limits, abs=1e-4)


# ---- the real processes on a loopback router --------------------------------------------
RATE = 4.0  # sim speed: 4 x real time


SERVICES = ("sim", "fuzzy", "planner", "policy")


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """Router (in the test process) + sim, fuzzy, planner (DWA) and policy processes."""
    from services.common.bus import open_router, open_session

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    procs = Processes(tmp_path_factory.mktemp("stack"))
    session = None
    try:
        r = str(RATE)
        procs.service("sim", "services.sim", endpoint, "--scenario", "S1", "--task", "0", "--rate", r)
        procs.service("fuzzy", "services.fuzzy", endpoint, "--robot-id", "0", "--rate-hz", str(50 * RATE))
        procs.service("planner", "services.planner", endpoint, "--scenario", "S1", "--rate", r)
        procs.service("policy", "services.policy", endpoint, "--method", "dwa", "--rate", r)
        session = open_session(mode="client", connect=(endpoint,))
        bus = Bus(session)
        for t, cls in (("progress", Progress), ("odom", Odom), ("wheel_state", WheelState)):
            bus.watch(key("0", t), cls)
        wait_for(lambda: {f"{s}/0" for s in SERVICES} <= bus.alive(), 40.0, "every service's liveliness token")
        yield bus, procs
    finally:
        if session is not None:
            session.close()
        procs.stop()
        router.close()


def _garbage_for(topic: str) -> list[bytes]:
    # A valid Collision is garbage everywhere but on the collision key.
    return GARBAGE[:-1] if topic == "collision" else GARBAGE


@pytest.mark.slow
def test_garbage_on_every_subscribed_key_is_survived_and_counted(stack):
    bus, procs = stack
    graph = Stack.load()
    before = {s: drops(bus.status(s)) for s in SERVICES}
    topics = {t for s in SERVICES for t in graph.services[s].subscribes}
    for topic in sorted(topics):
        k = {"obstacles": msgs.WORLD_OBSTACLES, "reset": msgs.WORLD_RESET}.get(topic) or key("0", topic)
        for payload in _garbage_for(topic):
            bus.put(k, payload)
    # Every service drops every payload on every key it subscribes.
    expected = {s: sum(len(_garbage_for(t)) for t in graph.services[s].subscribes) for s in SERVICES}
    for s in SERVICES:
        wait_for(lambda s=s: drops(bus.status(s)) - before[s] >= expected[s], 10.0,
                 f"{s} to count {expected[s]} dropped payloads")
    assert all(p.poll() is None for p, _ in procs.started), "a service died"
    assert {f"{s}/0" for s in SERVICES} <= bus.alive()
    sim = bus.status("sim")
    assert sim.state in ("running", "protective_stop") and sim.counters["dropped.garbage"] >= 4


@pytest.mark.slow
def test_a_goal_on_the_bus_is_reached_then_the_robot_stops(stack):
    bus, _ = stack
    t0 = time.monotonic()
    bus.put(key("0", "goal"), Goal(time.time(), *GOAL, 1))
    p = wait_for(lambda: (p := bus.get(key("0", "progress"))) is not None and p.goal_id == 1
                 and p.state in ("reached", "failed") and p, 20.0 + 40.0 / RATE, "the goal to be reached")
    took = time.monotonic() - t0
    assert p.state == "reached", p.detail
    o = bus.get(key("0", "odom"))
    assert math.dist((o.x, o.y), GOAL) < 0.3
    print(f"goal {GOAL} reached in {took:.1f} s wall at rate {RATE:g} ({bus.status('sim').detail})")
    # No more waypoints: the policy goes quiet, the fuzzy watchdog stops the wheels.
    t1 = time.monotonic()
    wait_for(lambda: any(max(map(abs, w.speed)) < 0.01 for w in bus.since(key("0", "wheel_state"), t1)),
             3.0, "the wheels to stop after arrival")
    # A goal inside a shelf fails with a reason; the planner lives on.
    bus.put(key("0", "goal"), Goal(time.time(), *BLOCKED_GOAL, 2))
    p = wait_for(lambda: (p := bus.get(key("0", "progress"))) is not None and p.goal_id == 2 and p, 5.0,
                 "the blocked goal's progress")
    assert p.state == "failed" and "shelf_0_0" in p.detail
    assert "failed" in bus.status("planner").detail


def test_policy_service_feeds_a_velocity_variant_policy_the_odometry_twist(tmp_path):
    from services.policy.networks import Actor, Policy
    from services.policy.service import load_policy

    import torch

    torch.manual_seed(0)
    Policy(Actor(44, 3, 32), {"obs_dim": 44, "act_dim": 3, "hidden": 32, "action_mode": "hierarchical",
                              "velocity_in_state": True}).save(tmp_path)
    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(tmp_path)), ROBOT)
    policy_inputs(node, "0", 0.0)
    node.handle(key("0", "odom"), encode(Odom(1.0, *START, 0.3, -0.1, 0.05)), 0.0)
    inputs = {t: m for t, (m, _) in node.robots["0"].latest.items()}
    obs = node.observation(inputs)
    assert obs.shape == (1, 44)
    assert obs[0, 41:] == pytest.approx(np.array([0.3, -0.1, 0.05]) / ROBOT.limits, abs=1e-6)
    assert node.tick(0.05, 1.0)  # it commands
    Policy(Actor(44, 3, 32), {"obs_dim": 44, "act_dim": 3, "hidden": 32}).save(tmp_path)  # 44 but not the variant
    with pytest.raises(Exception, match="needs the hierarchical 41 -> 3"):
        load_policy(tmp_path)


def test_policy_service_feeds_a_steer_variant_policy_the_wheel_angles(tmp_path):
    """A policy whose state holds the wheel angles waits for wheel_state and sees it, over the range."""
    from services.policy.networks import Actor, Policy
    from services.policy.service import load_policy

    import torch

    torch.manual_seed(0)
    Policy(Actor(48, 3, 32), {"obs_dim": 48, "act_dim": 3, "hidden": 32, "action_mode": "hierarchical",
                              "velocity_in_state": True, "steer_in_state": True}).save(tmp_path)
    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(tmp_path)), ROBOT)
    policy_inputs(node, "0", 0.0)
    assert node.tick(0.05, 1.0) == [] and node.counters.get("stale.wheel_state") == 1  # no wheel angles: no command
    steer = (0.3, 0.3, -0.2, -0.2)
    node.handle(key("0", "wheel_state"), encode(WheelState(1.0, steer, (0.1,) * 4)), 0.0)
    inputs = {t: m for t, (m, _) in node.robots["0"].latest.items()}
    obs = node.observation(inputs)
    assert obs.shape == (1, 48)
    assert obs[0, 44:] == pytest.approx(np.array(steer) / ROBOT.steer_range, abs=1e-6)
    assert node.tick(0.06, 1.1)  # now it commands
    assert load_policy(tmp_path).obs_dim == 48
    Policy(Actor(48, 3, 32), {"obs_dim": 48, "act_dim": 3, "hidden": 32, "action_mode": "hierarchical",
                              "velocity_in_state": True}).save(tmp_path)  # 48 values but only the twist variant
    with pytest.raises(Exception, match="needs the hierarchical 44 -> 3"):
        load_policy(tmp_path)


def test_policy_service_feeds_a_markov_policy_the_fuzzy_layers_state(tmp_path):
    """A 56-value policy (twist, wheel angles and the fuzzy layer) waits for the fuzzy
    service's mode and reads its mode, dwell left and rate-limited command; a mode message
    of an older fuzzy service (without them) reads as free to switch and at rest."""
    from services.policy.networks import Actor, Policy
    from services.policy.service import load_policy

    import torch

    torch.manual_seed(0)
    meta = {"obs_dim": 56, "act_dim": 3, "hidden": 32, "action_mode": "hierarchical",
            "velocity_in_state": True, "steer_in_state": True, "fuzzy_in_state": True}
    Policy(Actor(56, 3, 32), meta).save(tmp_path)
    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(tmp_path)), ROBOT)
    assert node.task == TaskConfig.markov() and "mode" in node.needs
    policy_inputs(node, "0", 0.0)
    node.handle(key("0", "wheel_state"), encode(WheelState(1.0, (0.0,) * 4, (0.0,) * 4)), 0.0)
    assert node.tick(0.05, 1.0) == [] and node.counters.get("stale.mode") == 1  # no mode yet: no command
    memberships = {"SM": 0.2, "OM": 0.9, "LM": 0.0, "RM": 0.1}
    command = (0.2, -0.1, 0.05)
    node.handle(key("0", "mode"), encode(ModeMsg(1.0, "OM", memberships, 0.3, 0.5, command)), 0.0)
    inputs = {t: m for t, (m, _) in node.robots["0"].latest.items()}
    obs = node.observation(inputs)
    assert obs.shape == (1, 56)
    assert obs[0, 48:] == pytest.approx([0, 1, 0, 0, 0.6, *(np.array(command) / ROBOT.limits)], abs=1e-6)
    assert node.tick(0.06, 1.1)  # now it commands
    old = msgpack.unpackb(encode(ModeMsg(1.2, "LM", memberships)))
    for name in ("dwell_left", "min_dwell", "command"):
        del old[name]
    assert node.handle(key("0", "mode"), msgpack.packb(old), 0.07) is not None
    inputs = {t: m for t, (m, _) in node.robots["0"].latest.items()}
    assert node.observation(inputs)[0, 48:] == pytest.approx([0, 0, 1, 0, 0, 0, 0, 0])
    assert load_policy(tmp_path).obs_dim == 56
    Policy(Actor(56, 3, 32), {**meta, "fuzzy_in_state": False}).save(tmp_path)  # 56 values but not the fuzzy variant
    with pytest.raises(Exception, match="needs the hierarchical 48 -> 3"):
        load_policy(tmp_path)


def test_policy_shield_replaces_an_unsafe_command_and_needs_fresh_points(random_policy):
    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(random_policy), shield=True), ROBOT)
    wanted = []
    node.policy.act = lambda obs: np.array([wanted[-1]] * len(obs))  # a fixed driver: the shield is under test
    wanted.append([1.0, 0.0, 0.0])  # full speed at the points 1.2 m ahead of the bumper
    policy_inputs(node, "0", 0.0)
    (_, cmd), = node.tick(0.05, 1.0)
    assert cmd.vx < ROBOT.vx_max and node.counters.get("shield.interventions") == 1
    wanted.append([0.0, 1.0, 0.0])  # sideways, along the obstacle: safe, so unchanged
    policy_inputs(node, "0", 1.0)
    (_, cmd), = node.tick(1.05, 2.0)
    assert (cmd.vx, cmd.vy, cmd.wz) == pytest.approx((0.0, ROBOT.vy_max, 0.0))
    assert node.counters.get("shield.interventions") == 1
    policy_inputs(node, "0", 2.0, skip=("points",))
    assert node.tick(2.05, 3.0) == [] and node.counters.get("stale.points") == 1  # points from t = 1 s


def test_policy_service_drives_the_final_approach_on_a_dock_waypoint(random_policy):
    """A dock waypoint is driven by the docking controller, not the policy: onto the goal, slowly,
    or not at all where the way is blocked or no points are fresh."""
    from services.planner.dock import DockSettings

    node = PolicyNode(PolicyServiceConfig(method="proposed", policy=str(random_policy)), ROBOT)
    x, y, yaw = START
    goal = (x + 0.15 * math.cos(yaw), y + 0.15 * math.sin(yaw))  # 0.15 m straight ahead
    policy_inputs(node, "0", 0.0, skip=("waypoint",))
    node.handle(key("0", "waypoint"), encode(Waypoint(1.0, *goal, 1, dock=True)), 0.0)
    cmd = node.tick(0.05, 1.0)[0][1]
    assert cmd.vx == pytest.approx(min(0.15, DockSettings.speed, math.sqrt(2 * DockSettings.decel * 0.15)), abs=1e-6)
    assert abs(cmd.vy) < 1e-6 and cmd.wz == 0.0 and node.counters.get("dock") == 1
    node.handle(key("0", "points"), encode(ScanPoints(1.0, [(1.3, 0.0)])), 0.1)  # 0.1 m off the bumper
    assert node.tick(0.15, 1.0)[0][1].vx == 0.0 and node.counters.get("dock.blocked") == 1
    node.handle(key("0", "waypoint"), encode(Waypoint(1.0, *goal, 1, dock=True)), 0.5)
    policy_inputs(node, "0", 0.5, skip=("waypoint", "points"))
    assert node.tick(0.55, 1.0)[0][1].vx == 0.0 and node.counters.get("dock.no_points") == 1  # points 450 ms old
    far = (x + 3.0 * math.cos(yaw), y + 3.0 * math.sin(yaw))  # a dock waypoint 3 m away: refused, counted
    policy_inputs(node, "0", 1.0, skip=("waypoint",))
    node.handle(key("0", "waypoint"), encode(Waypoint(1.0, *far, 1, dock=True)), 1.0)
    assert node.tick(1.05, 1.0)[0][1].vx == 0.0 and node.counters.get("dock.too_far") == 1
