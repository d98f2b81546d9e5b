"""DWA and TEB local planners: closed-loop goal reaching and wall avoidance, limits, internals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.robot import ConfigError, default_robot
from services.planner import band as elastic
from services.planner import clearance, dwa, teb
from services.planner.local import (
    LocalContext,
    LocalPlanner,
    integrate_twist,
    load_params,
    make_local_planner,
    to_body,
    to_world,
)
from services.sim.lidar import footprint_clearance

ROBOT = default_robot()
DT = 0.1  # [s] control period
ACC = np.array([ROBOT.ax_max, ROBOT.ay_max, ROBOT.awz_max])  # [m/s^2, m/s^2, rad/s^2]


# ---- a tiny kinematic world ------------------------------------------------------------
def wall_points(segments, step: float = 0.05) -> np.ndarray:
    """World points every ``step`` [m] along wall segments ((x0, y0), (x1, y1)), ends included."""
    out = [np.zeros((0, 2))]
    for a, b in segments:
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(out)


def footprint_hits_segment(pose, a, b) -> bool:
    """Exact test: does the footprint rectangle at ``pose`` intersect the segment a-b?"""
    hx, hy = ROBOT.footprint_length / 2, ROBOT.footprint_width / 2
    p, q = to_body(pose, np.array([a, b]))
    d = q - p
    t0, t1 = 0.0, 1.0  # Liang-Barsky clipping against |x| <= hx, |y| <= hy
    for k, h in ((0, hx), (1, hy)):
        for sign in (1.0, -1.0):
            num, den = h - sign * p[k], sign * d[k]
            if abs(den) < 1e-12:
                if num < 0:
                    return False
            elif den > 0:
                t1 = min(t1, num / den)
            else:
                t0 = max(t0, num / den)
            if t0 > t1:
                return False
    return True


def closed_loop(planner: LocalPlanner, goal, segments=(), t_max: float = 40.0, tol: float = 0.2):
    """Integrate the body twist (xdot = vx cos th - vy sin th, ...) until the goal is reached."""
    planner.reset()
    pose, twist = np.zeros(3), np.zeros(3)
    wall = wall_points(segments)
    cmds, poses = [np.zeros(3)], [pose.copy()]
    for _ in range(int(t_max / DT)):
        pts = to_body(pose, wall)
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= 10.0]  # LiDAR range
        ctx = LocalContext(goal=to_body(pose, [goal])[0], twist=twist.copy(), points=pts, dt=DT)
        cmd = np.asarray(planner.act(ctx), dtype=float)
        assert cmd.shape == (3,) and np.all(np.isfinite(cmd))
        twist = cmd
        pose = integrate_twist(pose, twist, DT)
        cmds.append(cmd)
        poses.append(pose.copy())
        if math.dist(pose[:2], goal) < tol:
            break
    return np.array(poses), np.array(cmds)


def assert_limits(cmds: np.ndarray) -> None:
    assert np.all(np.abs(cmds) <= ROBOT.limits + 1e-9)
    acc = np.abs(np.diff(cmds, axis=0)) / DT
    assert np.all(acc <= ACC * 1.001 + 1e-6), acc.max(axis=0)


def assert_no_contact(poses: np.ndarray, segments) -> None:
    for pose in poses:
        for a, b in segments:
            assert not footprint_hits_segment(pose, a, b), pose


PLANNERS = ["dwa", "teb"]
# a wall across the way with a 2.6 m gap offset 1.3 m to the left of the straight line
GAP_WALL = [((4.0, -10.0), (4.0, 0.0)), ((4.0, 2.6), (4.0, 10.0))]
# a 3 m wall across the straight line, to be driven around
SHORT_WALL = [((4.0, -1.5), (4.0, 1.5))]


# ---- closed loop -----------------------------------------------------------------------
@pytest.mark.parametrize("name", PLANNERS)
def test_reaches_a_goal_in_an_open_field(name):
    planner = make_local_planner(name, ROBOT)
    goal = (6.0, 0.0)
    poses, cmds = closed_loop(planner, goal, t_max=30.0)
    assert math.dist(poses[-1, :2], goal) < 0.2
    assert_limits(cmds)
    assert cmds[:, 0].max() > 0.6  # it drives at speed, not crawling


@pytest.mark.parametrize("name", PLANNERS)
def test_passes_a_gap_in_a_wall_without_touching_it(name):
    # DWA over the full (vx, vy, wz) window: this loop tracks any twist perfectly. In the
    # stack it samples only mode-realisable twists (test below), which trades this
    # sideways squeeze for predictions that match what the wheels do.
    planner = make_local_planner(name, ROBOT, **({"realisable": False} if name == "dwa" else {}))
    goal = (8.0, 0.0)
    poses, cmds = closed_loop(planner, goal, GAP_WALL, t_max=45.0)
    assert math.dist(poses[-1, :2], goal) < 0.2
    assert_no_contact(poses, GAP_WALL)
    assert_limits(cmds)
    assert poses[:, 1].max() > 0.5  # it went through the offset gap


def test_teb_drives_around_a_wall():
    poses, cmds = closed_loop(make_local_planner("teb", ROBOT), (8.0, 0.0), SHORT_WALL, t_max=45.0)
    assert math.dist(poses[-1, :2], (8.0, 0.0)) < 0.2
    assert_no_contact(poses, SHORT_WALL)
    assert_limits(cmds)
    assert np.abs(poses[:, 1]).max() > 1.5  # around an end of the wall


def test_dwa_stays_clear_of_a_wall_it_cannot_get_around():
    """Pure DWA has no memory: facing a symmetric wall straight on it stops (a local
    minimum, which the global path's carrot resolves in use) - but never touches it."""
    poses, cmds = closed_loop(make_local_planner("dwa", ROBOT), (8.0, 0.0), SHORT_WALL, t_max=20.0)
    assert_no_contact(poses, SHORT_WALL)
    assert_limits(cmds)
    assert np.abs(cmds[-1]).max() < 0.05


# ---- the interface ---------------------------------------------------------------------
@pytest.mark.parametrize("name", PLANNERS)
def test_local_planner_interface(name):
    planner = make_local_planner(name, ROBOT)
    assert isinstance(planner, LocalPlanner)
    ctx = LocalContext(goal=np.array([3.0, 0.0]), twist=np.zeros(3), points=np.zeros((0, 2)))
    cmd = planner.act(ctx)
    assert cmd.shape == (3,) and cmd[0] > 0
    assert np.all(np.abs(cmd) <= ACC * DT + 1e-9)  # one step from rest
    planner.reset()
    at_goal = planner.act(LocalContext(goal=np.array([0.01, 0.0]), twist=np.array([0.05, 0.0, 0.0]),
                                       points=np.zeros((0, 2))))
    assert np.all(np.abs(at_goal) < 0.06)  # brakes on the goal
    with pytest.raises(ValueError, match="unknown local planner"):
        make_local_planner("nope", ROBOT)


def test_parameter_files_load_and_reject_unknown_keys(tmp_path):
    assert dwa.DWAParams.load() == dwa.DWAParams()  # the YAML holds the documented defaults
    assert elastic.TEBParams.load() == elastic.TEBParams()
    assert dwa.DWAParams.load(horizon=3.0).horizon == 3.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("horizon: 2.0\nhorizn: 3.0\n")
    with pytest.raises(ConfigError, match="horizn"):
        load_params(dwa.DWAParams, bad)
    bad.write_text("n_vx: 2.5\n")
    with pytest.raises(ConfigError, match="n_vx"):
        load_params(dwa.DWAParams, bad)


def test_frames_round_trip_and_integration():
    pose = np.array([1.0, -2.0, 0.7])
    pts = np.random.default_rng(0).normal(size=(5, 2))
    assert np.allclose(to_world(pose, to_body(pose, pts)), pts)
    # a constant twist for 10 x 0.1 s equals one exact 1 s step
    twist = np.array([0.5, 0.2, 0.3])
    p = pose.copy()
    for _ in range(10):
        p = integrate_twist(p, twist, 0.1)
    assert np.allclose(p, integrate_twist(pose, twist, 1.0))
    fine = pose.copy()
    for _ in range(10000):  # Euler on the pose equations converges to the same pose
        th = fine[2]
        fine = fine + 1e-4 * np.array([twist[0] * math.cos(th) - twist[1] * math.sin(th),
                                       twist[0] * math.sin(th) + twist[1] * math.cos(th), twist[2]])
    assert np.allclose(p, fine, atol=1e-3)


# ---- DWA internals ---------------------------------------------------------------------
def test_dwa_window_respects_limits_and_accelerations():
    p = dwa.DWAParams.load()
    twist = np.array([0.7, -0.3, 0.3])
    w = dwa.dynamic_window(ROBOT, p, twist, DT)
    assert np.all(np.abs(w - twist) <= ACC * DT + 1e-12)
    assert np.all(w[:, 0] <= ROBOT.vx_max) and np.all(np.abs(w[:, 1:]) <= ROBOT.limits[1:] + 1e-12)
    assert w[:, 0].min() >= p.vx_min


def test_dwa_footprint_clearance_matches_the_lidar_model():
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.normal(size=(7, 2)), rng.uniform(-np.pi, np.pi, 7)]).reshape(7, 1, 3)
    pts = rng.uniform(-4, 4, size=(200, 2))
    got = clearance.footprint_clearance(poses, pts, ROBOT.footprint_length / 2, ROBOT.footprint_width / 2)
    for k in range(7):
        ref = footprint_clearance(ROBOT, to_body(poses[k, 0], pts))
        if ref.min() > 0:
            assert got[k, 0] == pytest.approx(ref.min(), abs=1e-5)
        else:
            assert got[k, 0] <= 0
    traj = clearance.predict_trajectories(np.array([[0.5, 0.1, 0.2], [0.3, 0.0, 0.0]]), np.array([1.0, 2.0]))
    assert np.allclose(traj[0, 1], integrate_twist(np.zeros(3), [0.5, 0.1, 0.2], 2.0))
    assert np.allclose(traj[1, 0], [0.3, 0.0, 0.0])


# ---- TEB internals ---------------------------------------------------------------------
@pytest.mark.parametrize("movers", [0, 8])
def test_teb_jacobian_matches_finite_differences(movers):
    """With movers, the nearest point of a circle moves with its pose's time, so the rows
    have derivatives in every earlier dt too."""
    p = elastic.TEBParams.load()
    rng = np.random.default_rng(2)
    band = elastic.init_band(ROBOT, p, np.array([4.0, 1.0]))
    band.poses[1:] += rng.normal(0, 0.1, band.poses[1:].shape)
    band.dts *= rng.uniform(0.3, 1.5, band.dts.shape)
    pts = rng.uniform([-1, -2], [6, 2], (60, 2))
    moving = rng.uniform([1, -3], [4, -1], (movers, 2))  # south of the band, walking north into it
    vel = np.tile([0.1, 0.8], (movers, 1))
    prob = elastic.Problem(ROBOT, p, band.n, pts, np.array([0.3, 0.1, -0.1]), moving, vel)
    if movers:
        with_movers = prob.residuals(prob.pack(band), want_jac=False)[0]
        static = elastic.Problem(ROBOT, p, band.n, pts, np.array([0.3, 0.1, -0.1])).residuals(prob.pack(band),
                                                                                          want_jac=False)[0]
        assert with_movers @ with_movers > static @ static + 1.0  # the movers come near the band
    z = prob.pack(band)
    r, blocks = prob.residuals(z)
    free = prob.free
    colmap = np.full(prob.n_full, -1)
    colmap[free] = np.arange(len(free))
    _, g = elastic._normal_equations(blocks, r, colmap, np.ones(len(free)), len(free))

    def cost(v):
        rr = prob.residuals(v, want_jac=False)[0]
        return 0.5 * rr @ rr

    num = np.zeros(len(free))
    for k, col in enumerate(free):
        e = np.zeros_like(z)
        e[col] = 1e-6
        num[k] = (cost(z + e) - cost(z - e)) / 2e-6
    assert np.max(np.abs(g - num)) <= 1e-6 * np.max(np.abs(num))


def test_teb_band_respects_limits_after_optimisation():
    """TEB is an anytime optimiser: after three warm-started control steps (24 LM steps)
    the band keeps the limits within the hinges' slack."""
    planner = teb.TEBPlanner(ROBOT)
    poses, _ = closed_loop(planner, (3.0, 1.0), t_max=3 * DT)
    band = planner.last["band"]
    goal = to_body(poses[-2], [(3.0, 1.0)])[0]  # the frame of the last act()
    d = np.diff(band.poses, axis=0)
    c, s = np.cos(band.poses[:-1, 2]), np.sin(band.poses[:-1, 2])
    vx = (c * d[:, 0] + s * d[:, 1]) / band.dts
    vy = (-s * d[:, 0] + c * d[:, 1]) / band.dts
    wz = d[:, 2] / band.dts
    assert np.abs(vx).max() <= ROBOT.vx_max * 1.05  # soft (hinge) constraints
    assert np.abs(vy).max() <= ROBOT.vy_max * 1.05
    assert np.abs(wz).max() <= ROBOT.wz_max * 1.05
    assert np.allclose(band.poses[0], 0.0) and np.allclose(band.poses[-1, :2], goal)
    assert band.dts.sum() < math.hypot(*goal) / ROBOT.vx_max * 1.6  # near time-optimal


def test_teb_warm_start_keeps_the_band_in_the_world():
    band = elastic.Band(np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.1], [0.6, 0.1, 0.2], [0.9, 0.2, 0.3]]),
                    np.array([0.3, 0.3, 0.3]))
    motion = np.array([0.05, 0.0, 0.02])
    moved = elastic.shift_band(band, motion, elapsed=0.1)
    world_before = to_world(np.zeros(3), band.poses[1:, :2])
    world_after = to_world(motion, moved.poses[1:, :2])
    assert np.allclose(world_before, world_after)
    assert np.allclose(moved.poses[0], 0.0)
    assert moved.dts[0] == pytest.approx(0.2) and np.allclose(moved.dts[1:], 0.3)
    passed = elastic.shift_band(band, np.array([0.35, 0.0, 0.1]), elapsed=0.35)  # beyond pose 1
    assert passed.n == 3 and passed.dts[0] == pytest.approx(0.25)


def test_dwa_realisable_samples_survive_the_fuzzy_projection():
    """Every twist DWA scores is one the fuzzy controller executes unchanged."""
    from services.fuzzy.controller import target_wheels_batch

    planner = make_local_planner("dwa", ROBOT)
    poses, cmds = closed_loop(planner, (6.0, 1.0), [], t_max=5.0)
    samples = planner.last["samples"]
    realised = target_wheels_batch(planner.selector, samples)[4]
    np.testing.assert_allclose(realised, samples, atol=1e-5)


def test_teb_sends_a_twist_the_low_level_drives_as_scored():
    """A band that turns on the spot is sent as a rotation (RM), and whatever is sent
    is driven by the fuzzy projection as a twist whose rollout keeps clear."""
    from services.fuzzy.controller import Mode, target_wheels_batch

    planner = teb.TEBPlanner(ROBOT)
    th = np.linspace(0.0, 1.2, 6)
    spin = elastic.Band(np.column_stack([np.zeros(6), np.zeros(6), th]), np.full(5, 0.3))
    for twist in (np.zeros(3), np.array([0.0, 0.0, 0.2]), np.array([0.1, 0.05, 0.1])):
        cmd = planner._track(spin, np.zeros((0, 2)), twist, DT)
        mode, _, _, _, driven = (a[0] for a in target_wheels_batch(planner.selector, cmd[None]))
        assert mode == Mode.RM and driven[2] > 0.0
        assert np.all(np.abs(cmd - twist) <= ACC * DT + 1e-9)  # inside the dynamic window
    # a wall 0.3 m ahead of the front bumper: no sent twist drives into it
    wall = wall_points([((ROBOT.footprint_length / 2 + 0.3, -3.0), (ROBOT.footprint_length / 2 + 0.3, 3.0))])
    ahead = elastic.init_band(ROBOT, planner.params, np.array([4.0, 0.0]))
    cmd = planner._track(ahead, wall, np.array([0.3, 0.0, 0.0]), DT)
    driven = target_wheels_batch(planner.selector, cmd[None])[4][0]
    assert driven[0] * 1.0 < 0.3  # one second of it stays short of the wall


@pytest.mark.parametrize("task", [1, 3])
def test_teb_reaches_factory_tasks_it_used_to_time_out_on(task):
    """S2 tasks 1 and 3 on the fast backend (wheels steer at their rate, modes switch):
    TEB sending the band's raw first twist timed out on both, re-steering its wheels
    between lateral and oblique every step."""
    from services.evaluate import EvalConfig, run_trial
    from services.sim.scenario import load_scenario

    t = run_trial(load_scenario("S2"), task, "teb", EvalConfig(backend="fast"), seed=task)
    assert t.success, (t.collision, t.timeout, t.final_error)
    assert t.time < 45.0


# ---- a planner that sees only the policy's state ----------------------------------------
def _sectors_of(points: np.ndarray) -> np.ndarray:
    """The 36 sector clearances of body-frame points (the reduction of services.sim.lidar.reduce_scan)."""
    from services.sim.lidar import N_SECTORS, LidarConfig

    ang = np.arctan2(points[:, 1], points[:, 0])
    k = np.clip(((ang + math.pi) / (2 * math.pi) * N_SECTORS).astype(int), 0, N_SECTORS - 1)
    out = np.full(N_SECTORS, LidarConfig().max_range)
    np.minimum.at(out, k, footprint_clearance(ROBOT, points))
    return out


@pytest.mark.parametrize("per_sector", [1, 3])
def test_sector_points_reproduce_the_sector_clearances(per_sector):
    from services.sim.lidar import LidarConfig, sector_points

    rng = np.random.default_rng(0)
    lidar = LidarConfig()
    clear = rng.uniform(0.0, 6.0, 36)
    clear[[3, 17]] = lidar.max_range  # no hit: no point
    pts = sector_points(ROBOT, lidar, clear, per_sector)
    assert pts.shape == (34 * per_sector, 2)
    np.testing.assert_allclose(footprint_clearance(ROBOT, pts), np.repeat(np.delete(clear, [3, 17]), per_sector),
                               atol=1e-6)
    np.testing.assert_allclose(_sectors_of(pts), clear, atol=1e-6)  # each point in its own sector
    clear[8] = 0.0  # touching: the point sits on the outline in its own sector, not at the body centre
    pts = sector_points(ROBOT, lidar, clear, per_sector)
    np.testing.assert_allclose(_sectors_of(pts), clear, atol=1e-6)
    assert np.hypot(*pts.T).min() >= ROBOT.footprint_width / 2 - 1e-6
    clear[5] = np.nan  # unknown is not free: refused, not rebuilt as an empty sector
    with pytest.raises(ValueError, match="must be finite"):
        sector_points(ROBOT, lidar, clear, per_sector)
    with pytest.raises(ValueError, match="per_sector"):  # no points per sector would be free space too
        sector_points(ROBOT, lidar, np.full(36, 1.0), 0)


def test_sector_view_plans_on_the_state_alone():
    """The view's command is DWA's on the points rebuilt from the state's sectors, whatever
    the scan: fed the state of a wall 0.05 m ahead (inside DWA's 0.1 m margin) and no points,
    it holds back where DWA on those (no) points drives on."""
    from services.planner.local import SectorView
    from services.sim.lidar import LidarConfig, denormalise, normalise, sector_points

    lidar = LidarConfig()
    obs = np.zeros(41, np.float32)
    obs[:36] = normalise(_sectors_of(wall_points([((1.25, -3.0), (1.25, 3.0))])), lidar)
    goal, twist = np.array([4.0, 0.0]), np.array([0.1, 0.0, 0.0])
    view, raw = SectorView(make_local_planner("dwa", ROBOT), ROBOT), make_local_planner("dwa", ROBOT)
    for pts in (np.zeros((0, 2)), wall_points([((-3.0, 2.0), (3.0, 2.0))])):  # no points, or another wall
        view.reset()
        cmd = np.asarray(view.act(LocalContext(goal=goal, twist=twist, points=pts, obs=obs.copy(), dt=DT)))
        assert cmd[0] <= 0.0
        raw.reset()
        rebuilt = sector_points(ROBOT, lidar, denormalise(obs[:36].astype(float), lidar))
        np.testing.assert_array_equal(cmd, raw.act(LocalContext(goal=goal, twist=twist, points=rebuilt, dt=DT)))
    raw.reset()
    assert raw.act(LocalContext(goal=goal, twist=twist, points=np.zeros((0, 2)), dt=DT))[0] > 0.0
    with pytest.raises(ValueError, match="needs the policy state"):
        view.act(LocalContext(goal=goal, twist=twist, points=np.zeros((0, 2)), dt=DT))


def test_teb_brakes_beside_a_wall_unless_a_mover_would_reach_the_braking_robot():
    """A wall 7 cm off the robot's left side makes TEB brake. A mover far behind and going
    away is no reason to dodge (before, any mover in view let the wall trigger the dodge);
    a cart closing in from behind is: the robot moves off, and never towards the wall."""
    planner = teb.TEBPlanner(ROBOT)
    left = ROBOT.footprint_width / 2 + 0.07
    points = wall_points([((-3.0, left), (3.0, left))])
    twist = np.array([0.3, 0.0, 0.05])
    stop = planner._brake(points, twist, DT)
    assert stop == pytest.approx([0.2, 0.0, 0.0])  # the window's hardest brake
    cart = np.array([[-1.6, 0.0], [-1.6, 0.3], [-1.6, -0.3]])
    planner.movers = (cart - [3.3, 0.0], np.tile([-1.0, 0.0], (3, 1)))  # 4.9 m behind, going away
    assert planner._brake(points, twist, DT) == pytest.approx(stop)
    planner.movers = (cart, np.tile([1.5, 0.0], (3, 1)))  # 0.4 m behind, closing at 1.5 m/s
    dodge = planner._brake(points, twist, DT)
    assert not np.allclose(dodge, stop) and dodge[1] <= 0.0  # away from the cart, not into the wall
    with pytest.raises(ValueError, match="mover_vel must match"):
        elastic.band_clearance(elastic.init_band(ROBOT, planner.params, np.array([3.0, 0.0])), points,
                           planner.half, movers=cart)


def test_sector_view_gives_an_inner_mover_tracker_nothing_to_track():
    """One state holds no motion: the view withholds the pose, so a DWA inside it with the
    mover prediction on never runs its tracker on the rebuilt points."""
    from services.planner.local import SectorView
    from services.sim.lidar import LidarConfig, normalise

    obs = np.zeros(41, np.float32)
    obs[:36] = normalise(_sectors_of(wall_points([((2.0, -3.0), (2.0, 3.0))])), LidarConfig())
    view = SectorView(make_local_planner("dwa", ROBOT, predict_movers=True), ROBOT)
    ctx = LocalContext(goal=np.array([4.0, 0.0]), twist=np.zeros(3), points=np.zeros((0, 2)), obs=obs, dt=DT,
                       pose=np.zeros(3))
    for _ in range(3):
        view.act(ctx)
    assert view.inner.tracker.time == 0.0 and view.inner.tracker.tracks == []
