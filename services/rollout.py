"""The closed loop of one task: carrot -> local layer -> fuzzy controller -> world, at 10 Hz.

:class:`Rollout` drives one robot through one task in a world it is handed (pybullet or
the fast backend), one control step at a time, and keeps what the evaluation measures
as named attributes. Each :meth:`Rollout.step` is driven by one of:

- ``local``: the local layer (the policy, DWA, TEB, ...) towards the carrot the
  :class:`~services.planner.follower.WaypointFollower` gives along the A* path;
- ``dock``: the final approach onto the goal (services/planner/dock.py), while clear;
- ``brake``: a zero command, so the fuzzy controller's ramps bring the robot to rest.

Each step builds the policy state from the scan, the carrot, the IMU and (for the state
variants) the measured twist and wheel angles and the fuzzy controller's state, asks the
driver for an action, maps it to wheel commands (:class:`~services.task.env.WheelMapper`:
the fuzzy controller, or the wheels directly for ``pure``) and steps the world by one period.

An optional ``recorder(obs, action, ctx)`` sees every ``local`` step before arrival:
the state, the action over the limits and the planner's context (data collection, e.g.
the imitation experiments' DAgger, which asks its expert what it would have done).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from services.common.kinematics import MODE_NAMES
from services.common.robot import RobotConfig
from services.fuzzy.controller import ControllerSettings
from services.planner.dock import DockSettings, dock_clear, dock_twist
from services.planner.follower import WaypointFollower
from services.planner.local import LocalContext, LocalPlanner, to_body
from services.sim.lidar import LidarConfig, beams_body, reduce_scan
from services.sim.scenario import Scenario, Task
from services.task.env import ACTION_DIMS, WheelMapper
from services.task.observation import FuzzyState, TaskConfig, goal_polar, make_obs

Recorder = Callable[[np.ndarray, np.ndarray, LocalContext], None]  # (state, action over the limits, context)


class Rollout:
    """One task driven in closed loop; its state and running sums are attributes.

    ``local`` answers :meth:`LocalPlanner.act` with a twist in m/s and rad/s, or with an
    action over the limits when ``over_limits`` (a learned policy: its actions are in
    [-1, 1], or wheel commands over the wheel ranges for ``action_mode`` "pure").
    ``task_cfg`` is the policy state that is built (the one the local layer needs).
    """

    def __init__(self, world, robot: RobotConfig, lidar: LidarConfig, scenario: Scenario, task: Task,
                 follower: WaypointFollower, local: LocalPlanner, action_mode: str, task_cfg: TaskConfig,
                 controller: ControllerSettings, *, over_limits: bool = False, dock: DockSettings = DockSettings(),
                 recorder: Recorder | None = None):
        self.world, self.robot, self.lidar, self.scenario = world, robot, lidar, scenario
        self.follower, self.local, self.action_mode, self.task_cfg = follower, local, action_mode, task_cfg
        self.over_limits, self.dock_settings, self.recorder = over_limits, dock, recorder
        self.goal = np.asarray(task.goal, dtype=float)
        self.mapper = WheelMapper(robot, action_mode, 1, controller)
        self.mapper.reset(np.array([0]))
        self.origins, self.dirs = beams_body(robot, lidar)
        self.state = world.reset(task.start)  # the world's newest robot state
        self.steps = 0  # control steps driven
        self.travelled = 0.0  # [m] path length driven
        self.drag_sum = 0.0  # [m/s] sum of the per-step wheel drag
        self.jerk_sum = 0.0  # [m/s^3] sum of |d a / dt|
        self.commanded = 0.0  # sum of the local layer's |twist|_1 [m/s + rad/s] (hierarchical)
        self.executed = 0.0  # ... and of the measured |twist|_1 in those steps
        self.prev_acc = np.zeros(2)
        self.mode_counts = np.zeros(len(MODE_NAMES))  # steps per motion mode
        self.trajectory: list[list[float]] = [[self.state.x, self.state.y, 0]]  # [x, y, mode index]
        self.collision: str | None = None  # what the robot hit, once it has
        self.struck = False  # ... and whether it was the other body's doing (services.sim.movers.struck)
        self.arrived = False  # set by navigate()

    @property
    def dt(self) -> float:
        return self.task_cfg.dt

    @property
    def time(self) -> float:
        """[s] simulated time driven."""
        return self.steps * self.task_cfg.dt

    def error(self) -> float:
        """[m] distance from the robot to the goal."""
        return math.hypot(self.state.x - self.goal[0], self.state.y - self.goal[1])

    def step(self, driver: str) -> bool:
        """One 10 Hz step driven by ``local``, ``dock`` or ``brake``; False (and no step)
        where the dock is not clear."""
        robot, lidar, task_cfg, state = self.robot, self.lidar, self.task_cfg, self.state
        ranges = self.world.scan_ranges()
        sectors, _ = reduce_scan(robot, lidar, ranges)
        local_goal = self.follower.local_goal(state.x, state.y)
        d, b = goal_polar(state.pose, local_goal)
        twist = np.asarray(state.twist)[None] if task_cfg.velocity_in_state else None
        steer = np.asarray(state.steer)[None] if task_cfg.steer_in_state else None
        fuzzy = FuzzyState.of(self.mapper.fuzzy) if task_cfg.fuzzy_in_state else None
        obs = make_obs(robot, lidar, task_cfg, sectors, d, b, self.world.imu(), twist, steer, fuzzy)[0]
        hit = ranges < lidar.max_range - 1e-6
        points = (self.origins + ranges[:, None] * self.dirs)[hit]
        if driver == "dock":
            if not dock_clear(robot, state.pose, self.goal, points, self.dock_settings):
                return False
            action = dock_twist(state.pose, self.goal, self.dock_settings) / robot.limits
        elif driver == "local":
            ctx = LocalContext(to_body(state.pose, local_goal[None])[0], state.twist, points, obs, task_cfg.dt,
                               np.asarray(state.pose, dtype=float), stamp=self.steps * task_cfg.dt)
            out = np.asarray(self.local.act(ctx), dtype=float)
            action = out if self.over_limits else out / robot.limits
            if self.recorder is not None and not self.arrived:  # the navigation only (routes end at arrival)
                self.recorder(obs, action, ctx)
        else:
            action = np.zeros(ACTION_DIMS[self.action_mode])
        self._advance(action, driver)
        return True

    def _advance(self, action: np.ndarray, driver: str) -> None:
        """Map ``action`` to the wheels, step the world one period and update the sums."""
        robot, dt = self.robot, self.task_cfg.dt
        steer, speed = self.mapper(action[None], dt, self.state.steer[None])
        prev_xy = np.array([self.state.x, self.state.y])
        self.state = state = self.world.step(steer[0], speed[0], dt)
        self.steps += 1
        self.travelled += float(np.hypot(state.x - prev_xy[0], state.y - prev_xy[1]))
        self.drag_sum += float(np.sqrt(np.sum(state.drag**2)))
        acc = np.array([state.ax, state.ay])
        self.jerk_sum += float(np.linalg.norm(acc - self.prev_acc)) / dt
        if self.action_mode == "hierarchical" and driver == "local":  # what the method asked for
            self.commanded += float(np.abs(np.clip(action, -1.0, 1.0) * robot.limits).sum())
            self.executed += float(np.abs(state.twist).sum())
        self.prev_acc = acc
        m = int(self.mapper.last_mode[0])
        if m >= 0:
            self.mode_counts[m] += 1
        self.trajectory.append([round(state.x, 3), round(state.y, 3), m])
        if state.collision is not None:
            self.collision = state.collision
            self.struck = state.struck

    # ---- the phases of a task ----------------------------------------------------------
    def navigate(self, limit: float, goal_tol: float) -> bool:
        """``local`` steps until within ``goal_tol`` [m] of the goal (arrived, returned), a
        collision, or ``limit`` [s] of simulated time."""
        while self.time < limit and self.collision is None:
            self.step("local")
            self.arrived = self.collision is None and self.error() <= goal_tol
            if self.arrived:
                break
        return self.arrived

    def dock(self, duration: float) -> None:
        """The final approach for up to ``duration`` [s], until within the dock's tolerance
        or no longer clear (none for ``pure``: its actions are wheels)."""
        end = self.steps + round(duration / self.dt) if self.action_mode == "hierarchical" else self.steps
        while self.collision is None and self.steps < end and self.error() > self.dock_settings.tol \
                and self.step("dock"):
            pass

    def brake(self, duration: float, rest_speed: float) -> None:
        """Zero commands for up to ``duration`` [s], until every body axis is below ``rest_speed``."""
        end = self.steps + round(duration / self.dt)
        while self.collision is None and self.steps < end and float(np.abs(self.state.twist).max()) > rest_speed:
            self.step("brake")

    def mode_shares(self) -> dict[str, float]:
        """Share of the steps driven in each motion mode."""
        return {n: float(c / max(self.steps, 1)) for n, c in zip(MODE_NAMES, self.mode_counts)}
