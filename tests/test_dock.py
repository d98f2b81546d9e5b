"""The final approach (services/planner/dock.py): its law by hand, and a real trial that rests on the goal."""

import math

import numpy as np
import pytest

from services.common.robot import default_robot
from services.planner.dock import DockSettings, dock_clear, dock_twist

S = DockSettings()


def test_dock_twist_by_hand():
    # goal 0.1 m ahead: v = min(k d, v_dock, sqrt(2 a d)) = min(0.1, 0.2, 0.316)
    assert dock_twist(np.zeros(3), (0.1, 0.0)) == pytest.approx([0.1, 0.0, 0.0])
    # 1 m ahead: capped at v_dock
    assert dock_twist(np.zeros(3), (1.0, 0.0)) == pytest.approx([S.speed, 0.0, 0.0])
    # the stopping profile binds for a stronger gain: sqrt(2 * 0.5 * 0.09) = 0.3 < k d = 0.9
    fast = DockSettings(gain=10.0, speed=1.0)
    assert np.linalg.norm(dock_twist(np.zeros(3), (0.09, 0.0), fast)) == pytest.approx(0.3)
    # in the body frame: a robot facing +y with the goal 0.1 m to the world's +x has it on its right
    assert dock_twist(np.array([0.0, 0.0, math.pi / 2]), (0.1, 0.0)) == pytest.approx([0.0, -0.1, 0.0], abs=1e-12)
    # within the tolerance: stop
    assert dock_twist(np.array([1.0, 1.0, 0.3]), (1.03, 1.0)).tolist() == [0.0, 0.0, 0.0]


def test_dock_clear_checks_the_footprint_on_the_way():
    robot = default_robot()
    nose = robot.footprint_length / 2
    assert dock_clear(robot, np.zeros(3), (0.1, 0.0), np.zeros((0, 2)))  # no points
    assert dock_clear(robot, np.zeros(3), (0.1, 0.0), [(nose + 0.2, 0.0)])  # 0.1 m left at the goal
    assert not dock_clear(robot, np.zeros(3), (0.1, 0.0), [(nose + 0.12, 0.0)])  # 0.02 m < margin
    assert dock_clear(robot, np.zeros(3), (-0.1, 0.0), [(nose + 0.12, 0.0)])  # backing away from it


def test_a_trial_rests_on_the_goal_after_the_final_approach():
    """DWA arrives at 0.2 m; with the approach it rests within 0.05 m (plus the braking), without: where it stopped."""
    from services.evaluate import EvalConfig, run_trial
    from services.sim.scenario import load_scenario

    scn = load_scenario("S2")
    docked = run_trial(scn, 5, "dwa", EvalConfig(backend="fast"), seed=0)
    braked = run_trial(scn, 5, "dwa", EvalConfig(backend="fast", dock_time=0.0), seed=0)
    assert docked.success and braked.success
    assert docked.final_error <= 0.08 < braked.final_error <= 0.2
    assert docked.time == braked.time  # AS and PE are measured to the arrival, which the approach follows
    x, y, _ = docked.trajectory[-1]
    assert math.dist((x, y), scn.tasks[5].goal) == pytest.approx(docked.final_error, abs=2e-3)
