"""Parity of the fast numpy backend with pybullet on the same scenario.

For consistent wheel commands (from the mode equations, ramped like the fuzzy
controller does) both worlds must agree on the trajectory and on the LiDAR: stated
tolerances are 0.08 m / 0.03 rad of pose (measured: at most 0.043 m / 0.02 rad) over 8 s of driving in every mode, and a
median sector clearance difference below 5 cm (sectors near the clearance knee).
"""

import numpy as np
import pytest

from services.common import kinematics as kin
from services.common.robot import default_robot
from services.fuzzy.controller import FuzzyController
from services.sim.fast import FastSingle
from services.sim.lidar import LidarConfig, reduce_scan
from services.sim.scenario import Scenario, load_scenario
from services.sim.world import PybulletWorld

ROBOT = default_robot()
LIDAR = LidarConfig(noise_std=0.0)


def _drive(world, commands, start):
    ctrl = FuzzyController(ROBOT)
    state = world.reset(start)
    poses = []
    for cmd in commands:
        w = ctrl.step(*cmd, dt=0.1, measured_steer=state.steer)
        state = world.step(np.array(w.steer), np.array(w.speed), 0.1)
        poses.append(state.pose.copy())
    return np.array(poses)


@pytest.mark.parametrize("cmd", [(0.5, 0.0, 0.0), (0.5, 0.0, 0.2), (0.4, 0.25, 0.0), (0.0, 0.3, 0.0), (0.0, 0.0, 0.3)],
                         ids=["SM straight", "SM turn", "OM", "LM", "RM"])
def test_trajectories_agree(cmd):
    scn = Scenario("open", (0.0, 0.0, 40.0, 40.0))  # nothing to bump into: compare motion only
    start = (20.0, 20.0, 0.3)
    commands = [cmd] * 80
    with PybulletWorld(ROBOT, scn, LIDAR, seed=0, imu_noise=0.0) as pb, FastSingle(ROBOT, scn, LIDAR, seed=0, imu_noise=0.0) as fa:
        p = _drive(pb, commands, start)
        f = _drive(fa, commands, start)
    moved = np.linalg.norm(p[-1, :2] - np.asarray(start[:2]))
    turned = abs(kin.wrap_angle(p[-1, 2] - start[2]))
    assert moved > 0.5 or cmd[0] == cmd[1] == 0.0  # it drove (RM turns on the spot)
    assert turned > 0.5 or cmd[2] == 0.0  # it turned, where it was told to
    assert np.max(np.hypot(*(p[:, :2] - f[:, :2]).T)) < 0.08
    assert np.max(np.abs(kin.wrap_angle(p[:, 2] - f[:, 2]))) < 0.03


@pytest.mark.parametrize("scenario,task", [("S1", 0), ("S2", 3), ("S3", 5)])
def test_scans_agree(scenario, task):
    scn = load_scenario(scenario)
    start = scn.tasks[task].start
    with PybulletWorld(ROBOT, scn, LIDAR, seed=0) as pb, FastSingle(ROBOT, scn, LIDAR, seed=0) as fa:
        pb.reset(start)
        fa.reset(start)
        rp, rf = pb.scan_ranges(), fa.scan_ranges()
    sp, _ = reduce_scan(ROBOT, LIDAR, rp)
    sf, _ = reduce_scan(ROBOT, LIDAR, rf)
    assert np.median(np.abs(sp - sf)) < 0.05
    assert np.mean(np.abs(rp - rf) < 0.05) > 0.9  # 90 % of the beams within 5 cm


def _dense_ray_segments(o, d, seg, rmax):
    """Every ray against every segment, no culling: what fast._ray_segments must equal."""
    oo, dd, sg = o.astype(np.float32), d.astype(np.float32), seg.astype(np.float32)
    ax, ay = sg[:, None, :, 0], sg[:, None, :, 1]
    ex, ey = sg[:, None, :, 2] - ax, sg[:, None, :, 3] - ay
    wx, wy = ax - oo[..., 0:1], ay - oo[..., 1:2]
    dx, dy = dd[..., 0:1], dd[..., 1:2]
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t, u = (wx * ey - wy * ex) / den, (wx * dy - wy * dx) / den
    return np.where((t > 0) & (u >= 0) & (u <= 1), t, np.float32(rmax)).min(axis=2).astype(float)


def test_back_face_culling_casts_the_same_ranges():
    """The fast backend's culled ray cast against the dense one, robots anywhere (some
    inside a box, as after a collision): the same ranges, bit for bit."""
    from services.sim.fast import FastWorld, _ray_segments
    from services.sim.layouts import random_layout

    rng = np.random.default_rng(3)
    scns = [random_layout(rng, ROBOT, n_tasks=2, structure=float(k % 2)) for k in range(6)]
    world = FastWorld(ROBOT, scns, seed=0)
    for _ in range(5):
        x0, y0, x1, y1 = scns[0].bounds
        world.reset(np.arange(6), np.column_stack([rng.uniform(x0, x1, 6), rng.uniform(y0, y1, 6),
                                                    rng.uniform(-np.pi, np.pi, 6)]))
        o, d = world._world_beams()
        assert np.array_equal(_ray_segments(o, d, world._seg, 10.0), _dense_ray_segments(o, d, world._seg, 10.0))


def _dense_ray_circles(o, d, circ, rmax):
    """Every ray against every (padded) circle: what fast._ray_circles must equal."""
    cx, cy, r = circ[:, None, :, 0], circ[:, None, :, 1], circ[:, None, :, 2]
    wx, wy = cx - o[..., 0][:, :, None], cy - o[..., 1][:, :, None]
    dx, dy = d[..., 0][:, :, None], d[..., 1][:, :, None]
    p = wx * dx + wy * dy
    disc = r * r - (wx * wx + wy * wy - p * p)
    with np.errstate(invalid="ignore"):
        t = p - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 0) & (r > 0), t, rmax).min(axis=2)


def test_sparse_circle_cast_casts_the_same_ranges():
    """Only real (robot, circle) pairs are cast: the same ranges as every ray against every
    padded circle, bit for bit, with floors holding none, a few or many circles."""
    from services.sim.fast import _ray_circles

    rng = np.random.default_rng(4)
    n, rays, c = 7, 90, 9
    o = rng.uniform(-5, 5, (n, rays, 2))
    ang = rng.uniform(-np.pi, np.pi, (n, rays))
    d = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    circ = np.column_stack([rng.uniform(-6, 6, (n * c, 2)), rng.uniform(0.1, 1.5, n * c)]).reshape(n, c, 3)
    counts = [0, 1, 3, 9, 0, 2, 5]  # padded rows: r = 0
    for i, m in enumerate(counts):
        circ[i, m:] = 0.0
    circ[3, 4, :2] = o[3, 0]  # a LiDAR inside a circle
    assert np.array_equal(_ray_circles(o, d, circ, 10.0), _dense_ray_circles(o, d, circ, 10.0))
    assert np.array_equal(_ray_circles(o, d, np.zeros((n, 0, 3)), 10.0), np.full((n, rays), 10.0))
