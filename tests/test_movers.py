"""Moving obstacles from consecutive scans (services/planner/movers.py) and DWA's use of them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.robot import default_robot
from services.planner.clearance import footprint_clearance
from services.planner.dwa import DWAPlanner
from services.planner.local import LocalContext, integrate_twist, to_body
from services.planner.movers import MoverParams, MoverTracker, clusters
from services.planner.shield import SafetyShield

ROBOT = default_robot()
HALF = (ROBOT.footprint_length / 2, ROBOT.footprint_width / 2)
DT = 0.1


def disc(centre, r: float = 0.3, n: int = 24) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)], axis=1)


def facing(centre, pts: np.ndarray, viewer) -> np.ndarray:
    """The part of a disc's outline a LiDAR at ``viewer`` sees (outward normal towards it)."""
    normal, to_viewer = pts - np.asarray(centre), np.asarray(viewer)[:2] - pts
    return pts[np.einsum("ij,ij->i", normal, to_viewer) > 0]


def wall(a, b, step: float = 0.1) -> np.ndarray:
    n = int(math.dist(a, b) / step) + 1
    return np.linspace(a, b, n)


def test_clusters_are_the_connected_components_at_the_link_distance():
    chain = np.stack([np.arange(10) * 0.3, np.zeros(10)], axis=1)  # 0.3 m apart: one cluster
    far = np.array([[10.0, 0.0], [10.2, 0.0], [20.0, 5.0]])
    labels = clusters(np.vstack([chain, far]), 0.35)
    assert len(set(labels[:10])) == 1 and labels[10] == labels[11] != labels[0]
    assert len(set(labels)) == 3 and len(clusters(np.zeros((0, 2)), 0.35)) == 0


def test_a_walking_worker_is_tracked_and_walls_and_pillars_are_not():
    """The robot drives past a wall and a pillar at 0.5 m/s, turned 0.5 rad, while a worker
    crosses at 0.6 m/s: only the worker's points are moving, at its velocity in the body frame."""
    tracker = MoverTracker()
    th = 0.5
    for k in range(30):
        pose = np.array([0.05 * k * math.cos(th), 0.05 * k * math.sin(th), th])
        static = np.vstack([wall((-5.0, 3.0), (15.0, 3.0)), facing((3.0, -1.0), disc((3.0, -1.0), 0.35), pose)])
        at = (4.0, -3.0 + 0.06 * k)
        worker = facing(at, disc(at), pose)
        pts = to_body(pose, np.vstack([static, worker]))
        moving, vel = tracker.update(pose, pts, DT)
    n_static = len(static)
    assert not moving[:n_static].any() and moving[n_static:].all()
    truth = np.array([0.6 * math.sin(th), 0.6 * math.cos(th)])  # (0, 0.6) world -> body frame of yaw th
    assert np.allclose(vel[n_static:], truth, atol=0.05)
    tracker.reset()
    moving, _ = tracker.update(pose, pts, DT)
    assert not moving.any()  # a new track is not trusted yet


def test_the_tracker_times_its_speeds_by_the_scans_stamps():
    """A cart at 1 m/s seen by a robot at rest: a skipped scan does not double its speed,
    the same scan fed twice (a timer tick) does not halve it, without stamps each call is
    dt on, and with ``debias`` the speed is right from the first trusted step."""
    pose = np.zeros(3)

    def scan(t: float) -> np.ndarray:
        at = (3.0 + 1.0 * t, 1.0)
        return facing(at, disc(at), pose)

    def speeds(tracker, stamps, stamped=True):
        out = []
        for t in stamps:
            moving, vel = tracker.update(pose, scan(t), DT, stamp=t if stamped else None)
            out.append(float(np.hypot(*vel[moving].mean(axis=0))) if moving.any() else 0.0)
        return out

    fair = MoverTracker(MoverParams(debias=True))
    got = speeds(fair, (0.0, 0.1, 0.2, 0.5, 0.5, 0.6))  # 0.3 and 0.4 never arrive; 0.5 comes twice
    assert got[:2] == [0.0, 0.0] and got[2] == pytest.approx(1.0, abs=0.02)  # trusted at age 2, at full speed
    assert got[3] == pytest.approx(1.0, abs=0.02)  # 0.3 m in 0.3 s, not in one 0.1 s period
    assert got[4] == got[3] and got[5] == pytest.approx(1.0, abs=0.02)
    assert speeds(MoverTracker(MoverParams(debias=True)), (0.0, 0.1, 0.2), stamped=False)[2] == \
        pytest.approx(1.0, abs=0.02)  # no stamps: dt per call
    assert not fair.update(pose, scan(2.0), DT, stamp=2.0)[0].any()  # 1.4 s later: the old tracks are dropped
    young = speeds(MoverTracker(), (0.0, 0.1, 0.2, 0.3))  # the default: the plain average, slow while young
    alpha = MoverParams().alpha  # v = (1 - (1 - alpha)^age) x speed from v_0 = 0 at ages 2 and 3
    assert young[2] == pytest.approx(1.0 - (1.0 - alpha) ** 2, abs=0.02)
    assert young[3] == pytest.approx(1.0 - (1.0 - alpha) ** 3, abs=0.02)


def crossing(planner, y0: float = -4.0) -> float:
    """Least clearance [m] between the footprint and a worker that crosses the robot's
    straight way to (8, 0) along x = 4 at 0.6 m/s, starting at y0."""
    planner.reset()
    pose, twist, least = np.zeros(3), np.zeros(3), np.inf
    for k in range(300):
        t = k * DT
        ctx = LocalContext(to_body(pose, [(8.0, 0.0)])[0], twist.copy(), to_body(pose, disc((4.0, y0 + 0.6 * t))),
                           None, DT, pose.copy())
        twist = np.asarray(planner.act(ctx), dtype=float)
        pose = integrate_twist(pose, twist, DT)
        worker = to_body(pose, disc((4.0, y0 + 0.6 * (t + DT))))
        least = min(least, float(footprint_clearance(np.zeros(3), worker, *HALF)))
        if math.dist(pose[:2], (8.0, 0.0)) < 0.2:
            break
    assert math.dist(pose[:2], (8.0, 0.0)) < 0.2  # it got there either way
    return least


def test_dwa_that_predicts_the_worker_lets_it_pass_and_the_static_check_runs_into_it():
    assert crossing(DWAPlanner(ROBOT, predict_movers=False)) < 0.0  # the scan taken as static: contact
    assert crossing(DWAPlanner(ROBOT, predict_movers=True)) > 0.05


@pytest.mark.parametrize("y0", [-3.0, -4.0, -5.0])
def test_the_shield_that_predicts_the_worker_keeps_a_reckless_planner_off_it(y0):
    """The reckless planner drives straight at full speed; the shield with DWA as its
    fallback keeps it off the worker only when it sees where the worker is going."""
    from test_shield import Shielded, Straight

    blind = SafetyShield(ROBOT, fallback="dwa", predict_movers=False)
    assert crossing(Shielded(Straight(), blind), y0) < 0.0
    assert crossing(Shielded(Straight(), SafetyShield(ROBOT, fallback="dwa", predict_movers=True)), y0) > 0.0


@pytest.mark.parametrize("y0", [-3.0, -5.0])
def test_teb_that_predicts_the_worker_lets_it_pass_and_the_static_band_runs_into_it(y0):
    """TEB with the prediction keeps off the crossing worker (the twist it sends keeps the
    band's hard clearance from the predicted worker); the band that takes the scan as
    static runs into it. From y0 = -4 it is still caught with the tracker's default (a
    young track read slow); with ``MoverParams(debias=True)`` it keeps off from all three."""
    from services.planner.teb import TEBPlanner

    assert crossing(TEBPlanner(ROBOT, predict_movers=False), y0) < 0.0
    assert crossing(TEBPlanner(ROBOT, predict_movers=True), y0) > 0.05


def test_teb_with_the_debiased_tracker_keeps_off_the_worker_that_meets_it_at_the_crossing():
    from services.planner.teb import TEBPlanner

    teb = TEBPlanner(ROBOT, predict_movers=True)
    assert crossing(teb, -4.0) < 0.0  # the default tracker: caught
    teb.tracker = MoverTracker(MoverParams(debias=True))
    assert crossing(teb, -4.0) > 0.05
