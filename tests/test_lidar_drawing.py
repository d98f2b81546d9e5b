"""The dashboard draws LiDAR hits on the surfaces they hit (issue 29's first defect).

The sim publishes, per 25 ms step, Odom stamped at the start of the step and, every
4th step, ScanPoints (body frame) stamped once the ray cast is done. The dashboard puts
the points into the world frame with :meth:`RobotState.pose_at` of the scan's stamp.
Measured on the real services (S1, turning at 0.3 rad/s on a loaded 2-core machine),
three things put drawn hits off the scenario's surfaces or at the wrong pose:

- beams that hit nothing were drawn at ~10 m in free space: the pybullet world adds
  range noise to every beam, so half the misses read just under ``max_range`` and the
  sim's ``r < max_range`` test took them for hits (8-15 per scan, up to 2 m off any
  surface);
- a scan stamped late (after the ray cast, up to 160 ms after its step's odom under
  load) was matched to the *next* step's odom, the nearest stamp (in up to 15 of 99
  scans), though it was cast at the odom of its own step: 7.5 cm at 10 m per step at
  0.3 rad/s;
- the scene drew each scan once, at the first redraw after it came: where the odom of
  its own step was taken in just after the points (1 scan in 200), it stayed drawn at the
  previous step's pose.

No bus: the end-to-end check steps a real :class:`SimNode` (pybullet) and feeds its
messages to the dashboard's :class:`FleetState` as the bridge does; the redraw check
runs the real :class:`DashboardApp` on a loopback viser server.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import viser
from conftest import free_loopback_port

from dashboard.app import DashboardApp, lidar_points
from dashboard.control import FleetControl
from dashboard.state import FleetState, RobotState
from services.common import kinematics, msgs
from services.common.msgs import Odom, ScanPoints, WheelCmd, encode, key
from services.common.robot import default_robot
from services.sim.scenario import Scenario, load_scenario
from services.sim.service import SimNode, SimServiceConfig

ROBOT = default_robot()
ON_SURFACE = 0.06  # [m] a hit is on a surface within 6 sigma of the 1 cm range noise


def surface_distance(scn: Scenario, xy: np.ndarray) -> np.ndarray:
    """Distance [m] of world points (N, 2) to the nearest static outline (boxes, walls, bounds, cylinders)."""
    segs = scn.segments()
    a, ab = segs[:, :2], segs[:, 2:] - segs[:, :2]
    t = np.clip(((xy[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    d = np.linalg.norm(xy[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)
    c = scn.circles()
    if len(c):
        d = np.minimum(d, np.abs(np.linalg.norm(xy[:, None] - c[:, :2], axis=-1) - c[:, 2]).min(axis=1))
    return d


def test_a_late_scan_is_drawn_at_the_odom_of_its_own_step_not_the_nearest_stamp():
    r = RobotState("0")
    for k in range(5):  # the sim's steps, 25 ms apart, turning: yaw 0, 0.1, ... rad
        r.poses.append(Odom(10.0 + 0.025 * k, 2.0, 3.0, 0.1 * k, 0.0, 0.0, 0.3))
    r.odom = r.poses[-1]
    # Cast at step 2's state (odom stamped 10.050) and stamped after a ray cast that a
    # loaded machine made 15 ms slow: nearer to step 3's stamp (10.075) than to its own.
    scan = ScanPoints(10.065, [(1.0, 0.0)])
    pose = r.pose_at(scan.stamp)
    assert pose.stamp == pytest.approx(10.05) and pose.yaw == pytest.approx(0.2)
    (x, y, _), = lidar_points(scan, pose)
    assert (x, y) == pytest.approx((2.0 + math.cos(0.2), 3.0 + math.sin(0.2)), abs=1e-6)
    assert r.pose_at(10.1).stamp == pytest.approx(10.1)
    assert r.pose_at(10.2).stamp == pytest.approx(10.1)  # none younger: the newest
    assert r.pose_at(9.0).stamp == 10.0  # older than the history: the oldest held (the nearest)
    assert RobotState("1").pose_at(1.0) is None  # no odometry yet: nothing to draw at


def test_hits_the_dashboard_draws_lie_on_the_scenario_while_turning_with_slow_ray_casts():
    """A real sim turning at 0.3 rad/s whose ray casts take 15 ms; every drawn hit on a surface."""
    scn = load_scenario("S1")
    node = SimNode(SimServiceConfig(scenario="S1"), ROBOT)
    fleet = FleetState(robot_ids=("0",))
    now = [100.0]
    node.clock = lambda: now[0] + 0.015  # the scan's stamp: taken after a slow ray cast
    steer, speed = kinematics.inverse(ROBOT, np.array([0.0, 0.0, 0.3]))
    dists, turned, wrong_pose, pending = [], [], 0, None
    try:
        node.step(now[0], now[0])
        for i in range(1, 121):  # 3 s
            now[0] = 100.0 + 0.025 * i
            node.handle(key("0", "wheel_cmd"), encode(WheelCmd(now[0], tuple(steer), tuple(speed), "RM")), now[0])
            out = dict(node.step(now[0], now[0]))
            for k in (key("0", "odom"), key("0", "points")):
                if k in out:
                    fleet.ingest(k, encode(out[k]), now[0])
            r = fleet.robot("0")
            if pending is not None:  # drawn a step later, as the dashboard's <= 5 Hz redraw does
                points, cast_at = pending
                pose = r.pose_at(points.stamp)
                wrong_pose += pose != cast_at
                dists.append(surface_distance(scn, lidar_points(points, pose)[:, :2].astype(float)))
                turned.append(r.odom.wz)
                pending = None
            if i > 40 and key("0", "points") in out:  # a new scan, turning by now
                pending = out[key("0", "points")], out[key("0", "odom")]  # cast at this step's odom
    finally:
        node.close()
    d = np.concatenate(dists)
    assert len(dists) >= 15 and min(turned) > 0.25  # turning at 0.3 rad/s
    assert wrong_pose == 0, f"{wrong_pose} of {len(dists)} scans drawn at another step's pose"
    assert len(d) > 100 * len(dists)
    # Drawn at the next step's pose a 10 m hit is 7.5 cm off; a miss taken for a hit, metres.
    assert d.max() < ON_SURFACE, (f"{(d >= ON_SURFACE).sum()} of {len(d)} drawn hits off every surface, "
                                  f"up to {d.max():.2f} m")


def test_the_scene_redraws_a_scan_when_the_odom_of_its_own_step_comes_after_it():
    fleet = FleetState(robot_ids=("0",))
    server = viser.ViserServer(host="127.0.0.1", port=free_loopback_port(), verbose=False)
    try:
        bridge = types.SimpleNamespace(fleet=fleet, control=FleetControl(ROBOT, "S1", fleet, ("0",)))
        app = DashboardApp(server, bridge, ROBOT, shadows=False)
        base = "swervenav/0/"
        fleet.ingest(base + "odom", encode(Odom(10.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.3)), 1.0)
        # step 1's points (cast at yaw 0.1) are taken in before step 1's odom
        fleet.ingest(base + "points", encode(ScanPoints(10.028, [(1.0, 0.0)])), 1.01)
        app._tick = 0  # a redraw tick
        app._update_robot("0", fleet.robot("0"))
        drawn = app._nodes["0"].lidar.points.astype(float)  # viser keeps float16: 2 mm steps at 2-4 m
        assert drawn[0, :2] == pytest.approx((3.0, 3.0), abs=2e-3)  # at the best pose known yet
        fleet.ingest(base + "odom", encode(Odom(10.025, 2.0, 3.0, 0.1, 0.0, 0.0, 0.3)), 1.02)
        app._tick = 10  # the next redraw tick
        app._update_robot("0", fleet.robot("0"))
        (x, y, _), = app._nodes["0"].lidar.points.astype(float)
        assert (x, y) == pytest.approx((2.0 + math.cos(0.1), 3.0 + math.sin(0.1)), abs=2e-3)  # 0.1 m off before
    finally:
        server.stop()
