"""Final approach: bring the robot to rest on a point goal once it has arrived near it.

The local methods drive to a goal 0.2 m wide and arrive moving (the policies were
trained on episodes that end on arrival and never learned to stop). The docking
controller takes over inside that circle and translates the robot onto the goal along
a stopping profile, the way a station approach works on a swerve base:

    e = R(-theta) (g - p)                      (goal in the body frame)
    v = e / |e| * min(k |e|, v_dock, sqrt(2 a |e|)),   wz = 0

``k |e|`` is the P law at the end, ``sqrt(2 a |e|)`` the speed from which the robot can
still stop in the distance left at deceleration ``a``. The fuzzy controller picks the
translation mode (OM within its steering limit of the body axis, LM across it) and its
ramps do the rest. A goal the footprint cannot reach without coming within
``margin`` of a LiDAR point is not approached: the robot brakes where it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.robot import RobotConfig
from services.planner.clearance import footprint_clearance


@dataclass(frozen=True)
class DockSettings:
    tol: float = 0.05  # [m] done within this distance of the goal
    gain: float = 1.0  # [1/s] k of the P law
    speed: float = 0.2  # [m/s] v_dock, the fastest approach
    decel: float = 0.5  # [m/s^2] a of the stopping profile (half the robot's limit: the ramps lag)
    margin: float = 0.05  # [m] least footprint clearance on the way to the goal
    reach: float = 0.5  # [m] farthest goal it approaches (it arrives from 0.2 m; anything farther is a bad waypoint)


def _body_error(pose: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
    """e = R(-theta) (g - p): the goal in the body frame [m]."""
    x, y, th = (float(v) for v in pose)
    dx, dy = float(goal[0]) - x, float(goal[1]) - y
    return math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy


def dock_twist(pose: np.ndarray, goal: np.ndarray, s: DockSettings = DockSettings()) -> np.ndarray:
    """Body twist (vx, vy, 0) [m/s, m/s, rad/s] onto the point ``goal`` from ``pose`` (x, y, theta)."""
    ex, ey = _body_error(pose, goal)
    d = math.hypot(ex, ey)
    if d <= s.tol:
        return np.zeros(3)
    v = min(s.gain * d, s.speed, math.sqrt(2.0 * s.decel * d))
    return np.array([ex / d * v, ey / d * v, 0.0])


def dock_clear(robot: RobotConfig, pose: np.ndarray, goal: np.ndarray, points_body: np.ndarray,
               s: DockSettings = DockSettings()) -> bool:
    """Whether the footprint, translated at its heading from ``pose`` to ``goal``, keeps ``s.margin``
    from every point (body frame of ``pose``, (N, 2)); checked at 5 poses along the way."""
    ex, ey = _body_error(pose, goal)
    f = np.linspace(0.0, 1.0, 5)
    poses = np.stack([f * ex, f * ey, np.zeros_like(f)], axis=-1)
    clear = footprint_clearance(poses, np.asarray(points_body, dtype=float).reshape(-1, 2),
                                robot.footprint_length / 2, robot.footprint_width / 2)
    return bool(np.min(clear) >= s.margin)
