"""PyBullet world: URDF, LiDAR geometry, IMU signs, wheel kinematics, drag, collisions."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest

from services.common import kinematics as K
from services.common.robot import WHEELS, RobotConfig, default_robot
from services.sim.lidar import LidarConfig, beams_body, reduce_scan, sector_centres
from services.sim.scenario import Box, Cylinder, Dynamic, Scenario, load_scenario
from services.sim.urdf import chassis_height, robot_urdf, urdf_file, wheel_torque
from services.sim.world import PybulletWorld, _Loop

EXACT = LidarConfig(noise_std=0.0)


@pytest.fixture(scope="module")
def robot() -> RobotConfig:
    return default_robot()


@pytest.fixture(scope="module")
def open_world(robot):
    """An empty 100 x 100 m floor (the boundary walls are out of LiDAR range)."""
    with PybulletWorld(robot, Scenario("open", (-50.0, -50.0, 50.0, 50.0)), lidar=EXACT, seed=0, imu_noise=0.0) as w:
        yield w


def drive(world: PybulletWorld, steer, speed, steps: int) -> list:
    return [world.step(np.asarray(steer, float), np.asarray(speed, float)) for _ in range(steps)]


def settle_then_drive(world, steer, speed, steps):
    """Steer at rest for 1 s (so no transient drag), then drive."""
    world.step(np.asarray(steer, float), np.zeros(4), dt=1.0)
    return drive(world, steer, speed, steps)


def front_wall_world(robot, distance: float, yaw: float, shape: str = "box") -> PybulletWorld:
    """An obstacle `distance` [m] from the robot centre along heading ``yaw``."""
    c = (distance * math.cos(yaw), distance * math.sin(yaw))
    obstacle = Box(c, (0.2, 2.0), yaw, 2.0, "target") if shape == "box" else Cylinder(c, 0.4, 2.0, "target")
    scn = Scenario("wall", (-15.0, -15.0, 15.0, 15.0), [obstacle])
    return PybulletWorld(robot, scn, lidar=EXACT, seed=0)


def sector_index(angle: float) -> int:
    return int(np.argmin(np.abs(K.wrap_angle(sector_centres() - angle))))


# ---- URDF --------------------------------------------------------------------------
def test_urdf_joints_match_config(robot):
    root = ET.fromstring(robot_urdf(robot))
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert set(joints) == {f"{kind}_{w}" for kind in ("steer", "wheel") for w in WHEELS}
    for w, (x, y) in zip(WHEELS, robot.wheel_xy):
        steer, wheel = joints[f"steer_{w}"], joints[f"wheel_{w}"]
        assert steer.get("type") == "revolute" and wheel.get("type") == "continuous"
        assert steer.find("axis").get("xyz") == "0 0 1" and wheel.find("axis").get("xyz") == "0 1 0"
        ox, oy, oz = map(float, steer.find("origin").get("xyz").split())
        assert (ox, oy) == pytest.approx((x, y)) and oz == pytest.approx(robot.wheel_radius - chassis_height(robot))
        lim = steer.find("limit")
        assert float(lim.get("lower")) == pytest.approx(-robot.steer_range)
        assert float(lim.get("upper")) == pytest.approx(robot.steer_range)
    masses = [float(m.get("value")) for m in root.iter("mass")]
    assert sum(masses) == pytest.approx(robot.mass)
    assert masses[0] == pytest.approx(0.8 * robot.mass)


def test_urdf_loads_with_wheels_at_config_positions(robot, tmp_path):
    c = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf_file(robot, tmp_path)), [0, 0, chassis_height(robot)], physicsClientId=c)
        n = p.getNumJoints(body, physicsClientId=c)
        info = [p.getJointInfo(body, j, physicsClientId=c) for j in range(n)]
        names = [i[1].decode() for i in info]
        assert n == 8 and sorted(names) == sorted(f"{k}_{w}" for k in ("steer", "wheel") for w in WHEELS)
        for w, (x, y) in zip(WHEELS, robot.wheel_xy):
            j = names.index(f"wheel_{w}")
            assert info[j][2] == p.JOINT_REVOLUTE  # continuous joints load as unlimited revolute
            pos = p.getLinkState(body, j, physicsClientId=c)[4]
            assert pos == pytest.approx((x, y, robot.wheel_radius), abs=1e-6)
            s = names.index(f"steer_{w}")
            assert (info[s][8], info[s][9]) == pytest.approx((-robot.steer_range, robot.steer_range))
        total = sum(p.getDynamicsInfo(body, link, physicsClientId=c)[0] for link in range(-1, n))
        assert total == pytest.approx(robot.mass)
    finally:
        p.disconnect(c)


def test_urdf_follows_another_robot_and_options(robot, tmp_path):
    small = RobotConfig.from_dict({**robot.to_dict(), "wheelbase": 1.2, "track": 0.8, "footprint_length": 1.5,
                                   "footprint_width": 1.0, "wheel_radius": 0.1})
    root = ET.fromstring(robot_urdf(small, "cylinder"))
    origin = next(j for j in root.iter("joint") if j.get("name") == "steer_rr").find("origin").get("xyz")
    assert tuple(map(float, origin.split()))[:2] == pytest.approx((-0.6, -0.4))
    assert root.find("link[@name='wheel_fl_link']/collision/geometry/cylinder") is not None
    assert root.find("link[@name='wheel_fl_link']/visual/geometry/cylinder") is not None
    assert ET.fromstring(robot_urdf(small)).find("link[@name='wheel_fl_link']/collision/geometry/sphere") is not None
    first = urdf_file(small, tmp_path)
    written = first.stat().st_mtime_ns
    again = urdf_file(small, tmp_path)  # the same robot: the same file, not written again
    assert again == first and again.stat().st_mtime_ns == written and again.read_text() == robot_urdf(small)
    assert urdf_file(robot, tmp_path) != first  # another robot: another file (named by its content)
    assert wheel_torque(small) == pytest.approx(2.0 * small.mass * small.ax_max * 0.1 / 4)
    with pytest.raises(ValueError):
        robot_urdf(robot, "box")


# ---- LiDAR -------------------------------------------------------------------------
def test_open_floor_reads_max_range_and_never_hits_the_robot(open_world):
    open_world.reset((0.0, 0.0, 0.7))
    r = open_world.scan_ranges()
    assert r.shape == (2 * EXACT.beams,)
    assert np.all(r == EXACT.max_range)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, math.pi, -2.0])
def test_wall_ahead_reads_its_clearance(robot, yaw):
    with front_wall_world(robot, 5.0, yaw) as w:
        w.reset((0.0, 0.0, yaw))
        clear, cmin = reduce_scan(robot, EXACT, w.scan_ranges())
    expected = 5.0 - 0.1 - robot.footprint_length / 2  # wall face to the chassis front [m]
    ahead = [sector_index(-0.05), sector_index(0.05)]
    assert clear[ahead] == pytest.approx(expected, abs=0.03)
    assert cmin == pytest.approx(expected, abs=0.03)
    far = np.abs(K.wrap_angle(sector_centres())) > math.radians(30)
    assert np.all(clear[far] == EXACT.max_range)


def test_pillar_ahead_reads_its_clearance(robot):
    with front_wall_world(robot, 4.0, 0.0, "cylinder") as w:
        w.reset((0.0, 0.0, 0.0))
        clear, _ = reduce_scan(robot, EXACT, w.scan_ranges())
    assert clear[sector_index(0.05)] == pytest.approx(4.0 - 0.4 - robot.footprint_length / 2, abs=0.03)


def test_scan_noise_is_seeded_and_clipped(robot):
    noisy = LidarConfig(noise_std=0.05)
    scn = Scenario("wall", (-15.0, -15.0, 15.0, 15.0), [Box((3.0, 0.0), (0.2, 8.0), 0.0, 2.0, "wall")])
    scans = []
    for _ in range(2):
        with PybulletWorld(robot, scn, lidar=noisy, seed=42) as w:
            w.reset((0.0, 0.0, 0.0))
            scans.append(w.scan_ranges())
    np.testing.assert_array_equal(scans[0], scans[1])
    with PybulletWorld(robot, scn, lidar=EXACT, seed=0) as w:
        w.reset((0.0, 0.0, 0.0))
        clean = w.scan_ranges()
    hit = clean < noisy.max_range - 0.3
    with PybulletWorld(robot, scn, lidar=noisy, seed=1) as w:
        w.reset((0.0, 0.0, 0.0))
        errors = np.concatenate([(w.scan_ranges() - clean)[hit] for _ in range(10)])
        far = w.scan_ranges()[~hit]
    assert np.std(errors) == pytest.approx(0.05, rel=0.15) and abs(np.mean(errors)) < 0.01
    assert np.all(far <= noisy.max_range) and np.all(far > noisy.max_range - 0.3)


# ---- IMU and motion ----------------------------------------------------------------
def test_imu_signs_forward_acceleration_and_left_turn(open_world, robot):
    open_world.reset((0.0, 0.0, 1.0))
    st = open_world.step(np.zeros(4), np.full(4, 0.5))
    assert st.ax > 0.5 and open_world.imu()[0] > 0.5 and abs(st.ay) < 0.05
    drive(open_world, np.zeros(4), np.full(4, 0.5), 5)
    assert open_world.step(np.zeros(4), np.zeros(4)).ax < -0.5  # braking
    open_world.reset((0.0, 0.0, 0.0))
    d, s, t = K.mode_wheels(robot, np.array(K.Mode.SM), np.array([0.6, 0.0, 0.2]))
    st = settle_then_drive(open_world, d, s, 15)[-1]
    ax, ay, wz = open_world.imu()
    assert wz > 0.15 and st.wz > 0.15
    assert ay == pytest.approx(st.vx * st.wz, abs=0.02)  # centripetal, pointing left
    assert st.yaw > 0.2


@pytest.mark.parametrize("mode, twist", [
    (K.Mode.SM, (0.6, 0.0, 0.2)),
    (K.Mode.SM, (0.75, 0.0, 0.0)),
    (K.Mode.OM, (0.5, 0.3, 0.0)),
    (K.Mode.LM, (0.0, -0.3, 0.0)),
    (K.Mode.RM, (0.0, 0.0, 0.3)),
])
def test_consistent_wheels_realise_their_twist_without_drag(open_world, robot, mode, twist):
    open_world.reset((1.0, -2.0, 0.4))
    d, s, t = K.mode_wheels(robot, np.array(mode), np.array(twist, float))
    states = settle_then_drive(open_world, d, s, 20)[5:]
    realised = np.mean([st.twist for st in states], axis=0)
    np.testing.assert_allclose(realised, t, atol=0.01)
    assert max(st.drag.max() for st in states) < 0.01
    np.testing.assert_allclose(states[-1].steer, d, atol=0.01)
    np.testing.assert_allclose(states[-1].speed, s, atol=0.01)


def test_misaligned_wheel_drags_and_deviates(open_world):
    open_world.reset((0.0, 0.0, 0.0))
    straight = settle_then_drive(open_world, np.zeros(4), np.full(4, 0.5), 20)[-1]
    open_world.reset((0.0, 0.0, 0.0))
    bad = settle_then_drive(open_world, [math.pi / 4, 0, 0, 0], np.full(4, 0.5), 20)[-1]
    assert straight.drag.max() < 0.005 and abs(straight.yaw) < 1e-3 and abs(straight.y) < 1e-3
    assert bad.drag[0] > 0.1  # the misaligned wheel scrubs
    assert abs(bad.yaw) > 0.005 and abs(bad.y) > 0.01  # and drags the body off its line


def test_steering_is_rate_limited(open_world, robot):
    open_world.reset((0.0, 0.0, 0.0))
    st = open_world.step(np.full(4, math.pi / 2), np.zeros(4))
    assert np.all(st.steer <= robot.steer_rate * 0.1 + math.radians(1.0))
    assert np.all(st.steer > 0.5 * robot.steer_rate * 0.1)
    st = open_world.step(np.full(4, math.pi / 2), np.zeros(4), dt=1.0)
    np.testing.assert_allclose(st.steer, math.pi / 2, atol=0.01)
    st = open_world.step(np.full(4, 3.0), np.full(4, 5.0))  # beyond range and speed limits
    assert np.all(st.steer <= robot.steer_range + 0.01) and np.all(st.speed <= robot.wheel_speed_max + 0.01)


def test_time_and_determinism(open_world, robot):
    runs = []
    for _ in range(2):
        open_world.reset((0.0, 0.0, 0.0))
        out = []
        for k in range(12):
            d, s, _ = K.mode_wheels(robot, np.array(k // 3 % 4), np.array([0.4, 0.2, 0.2]))
            st = open_world.step(d, s)
            out.append(np.r_[st.pose, st.twist, st.steer])
        runs.append(np.array(out))
    assert open_world.time == pytest.approx(1.2)
    np.testing.assert_array_equal(runs[0], runs[1])


# ---- contacts, movers, bad commands, coexistence ------------------------------------
def test_collision_names_the_box(robot):
    scn = Scenario("crate", (-10.0, -10.0, 10.0, 10.0), [Box((3.5, 0.0), (1.0, 1.0), 0.0, 1.0, "crate")])
    with PybulletWorld(robot, scn, seed=0) as w:
        assert w.reset((0.0, 0.0, 0.0)).collision is None
        hits = [st.collision for st in drive(w, np.zeros(4), np.full(4, 0.6), 50)]
    first = next(i for i, h in enumerate(hits) if h is not None)
    assert hits[first] == "crate"
    assert 0.6 * 0.1 * first > 3.5 - 0.5 - robot.footprint_length / 2 - 0.3  # not before it is reached


def test_dynamic_obstacles_move_and_are_seen(robot):
    worker = Dynamic("worker", ((4.0, -3.0), (4.0, 3.0)), 0.8, 0.3, name="walker")
    scn = Scenario("movers", (-15.0, -15.0, 15.0, 15.0), [], [worker]).with_movers("blind")  # on its loop
    with PybulletWorld(robot, scn, lidar=EXACT, seed=0) as w:
        w.reset((0.0, 0.0, 0.0))
        origins, dirs = beams_body(robot, EXACT)
        seen = []
        for _ in range(3):
            name, x, y, yaw = w.dynamic_poses()[0]
            assert name == "walker" and (x, y, yaw) == pytest.approx(worker.pose_at(w.time))
            r = w.scan_ranges()
            hit = r < EXACT.max_range
            pts = origins[hit] + r[hit, None] * dirs[hit]  # robot at the origin, yaw 0
            gap = np.min(np.hypot(pts[:, 0] - x, pts[:, 1] - y))
            assert hit.sum() >= 3 and gap == pytest.approx(worker.radius, abs=0.02)
            seen.append(y)
            drive(w, np.zeros(4), np.zeros(4), 10)
        body = next(b for b, n in w.names.items() if n == "walker")
        pos = p.getBasePositionAndOrientation(body, physicsClientId=w.client)[0]
        assert pos[:2] == pytest.approx(worker.pose_at(w.time)[:2], abs=1e-6)
    assert seen[2] - seen[0] == pytest.approx(0.8 * 2.0, abs=1e-6)


def test_fast_loop_matches_pose_at():
    for d in load_scenario("S3").dynamic + [Dynamic("cart", ((0, 0), (3, 0), (3, 2)), 0.7, size=(1.0, 0.7))]:
        loop = _Loop(d)
        for t in np.linspace(0.0, 3 * d.loop_length() / d.speed, 97):
            assert loop.pose(float(t)) == pytest.approx(d.pose_at(float(t)), abs=1e-9)


def test_non_finite_commands_are_rejected_and_counted(open_world):
    open_world.reset((0.0, 0.0, 0.0))
    before = open_world.rejected_commands
    steer = np.full(4, 0.5)
    open_world.step(steer, np.zeros(4), dt=1.0)
    st = open_world.step(np.full(4, np.nan), np.full(4, np.nan))
    assert open_world.rejected_commands == before + 1
    assert np.all(np.isfinite(st.pose)) and np.all(np.isfinite(st.twist))
    np.testing.assert_allclose(st.steer, 0.5, atol=0.01)  # the angle is kept
    st = open_world.step(np.array([0.5, np.inf, 0.5, 0.5]), np.array([0.3, 0.3, -np.inf, 0.3]))
    assert open_world.rejected_commands == before + 2
    assert np.all(np.isfinite(st.speed)) and np.all(np.isfinite(st.steer))
    assert np.all(np.isfinite(open_world.scan_ranges())) and np.all(np.isfinite(open_world.imu()))
    with pytest.raises(ValueError):
        open_world.step(np.zeros(3), np.zeros(4))


def test_two_worlds_coexist(robot):
    a = PybulletWorld(robot, Scenario("a", (-20.0, -20.0, 20.0, 20.0)), seed=0)
    b = PybulletWorld(robot, load_scenario("S3"), seed=1)
    try:
        assert a.client != b.client
        a.reset((0.0, 0.0, 0.0))
        b.reset(load_scenario("S3").tasks[0].start)
        start_b = b.state.pose
        for _ in range(10):
            sa = a.step(np.zeros(4), np.full(4, 0.5))
            sb = b.step(np.zeros(4), np.zeros(4))
        assert sa.x > 0.3 and np.allclose(sb.pose, start_b, atol=1e-3)
        a.close()
        assert a.client == -1
        b.step(np.zeros(4), np.full(4, 0.2))
        assert b.scan_ranges().shape == (2 * b.lidar.beams,)
    finally:
        a.close()
        b.close()


# ---- several robots in one world ---------------------------------------------------------
def test_fleet_starts_skip_overlapping_starts_and_refuse_too_many(robot):
    from services.common.robot import ConfigError
    from services.sim.scenario import Task
    from services.sim.service import fleet_starts

    tasks = [Task((0.0, 0.0, 0.0), (5.0, 0.0)), Task((1.0, 0.0, 0.0), (5.0, 1.0)),  # 1 m apart: overlap
             Task((0.0, 6.0, 0.0), (5.0, 6.0))]
    scn = Scenario("three", (-10.0, -10.0, 10.0, 10.0), tasks=tasks)
    assert fleet_starts(scn, robot, 2, 0) == [0, 2]  # task 1 overlaps task 0: skipped
    assert fleet_starts(scn, robot, 2, 1) == [1, 2]
    with pytest.raises(ConfigError, match="hold only 2 robots"):
        fleet_starts(scn, robot, 3, 0)


def test_robots_in_one_world_see_and_touch_each_other(robot):
    scn = Scenario("open", (-50.0, -50.0, 50.0, 50.0))
    with PybulletWorld(robot, scn, lidar=EXACT, seed=0, imu_noise=0.0, robots=2) as w:
        with pytest.raises(ValueError, match="step_all"):
            w.step(np.zeros(4), np.zeros(4))
        w.reset_all([(0.0, 0.0, 0.0), (4.0, 0.0, 0.0)])  # robot 1 ahead of robot 0, nose 1.6 m from its tail
        clear0, _ = reduce_scan(robot, EXACT, w.scan_ranges(0))
        clear1, _ = reduce_scan(robot, EXACT, w.scan_ranges(1))
        gap = 4.0 - robot.footprint_length
        assert clear0[18] == pytest.approx(gap, abs=0.05)  # sector 18: straight ahead
        assert clear1[0] == pytest.approx(gap, abs=0.05) and clear1[18] > 9.0  # behind robot 1; nothing ahead
        alone = PybulletWorld(robot, scn, lidar=EXACT, seed=0)
        try:
            alone.reset((0.0, 0.0, 0.0))
            assert reduce_scan(robot, EXACT, alone.scan_ranges())[0][18] > 9.0
        finally:
            alone.close()
        hit = None
        for _ in range(60):  # robot 0 drives into robot 1 at 0.6 m/s
            s0, s1 = w.step_all(np.zeros((2, 4)), np.array([[0.6] * 4, [0.0] * 4]), 0.1)
            hit = hit or s0.collision
        # A real contact: named, no interpenetration (robot 1's braked wheels get pushed along).
        assert hit == "robot_1" and s1.x - s0.x >= robot.footprint_length - 0.05
