"""Gymnasium navigation environment ``swervenav/Nav-v0`` and the action-to-wheels mapping.

- Observation: the 41-value state of :mod:`services.task.observation` (or a variant of
  ``task_config``'s, the fuzzy layer's state read from this env's controller), Box float32.
- ``action_mode="hierarchical"`` (default): a in [-1, 1]^3, twist = a * (vx_max, vy_max,
  wz_max), through the fuzzy mode controller (with its transition supervisor) to the
  8 wheel commands. ``action_mode="pure"``: a in [-1, 1]^8, steering angles
  a[:4] * 90 deg and rim speeds a[4:] * wheel_speed_max straight to the wheels.
- Reward: the method's three terms plus terminal terms (``observation.reward_terms``);
  ``info`` carries every term, ``drag``, ``mode``, ``collision`` and ``is_success``.
- Episodes: 10 Hz control, 100 steps by default (``truncated`` at the limit), success
  within 0.2 m of the goal, failure (``terminated``) on collision.
- ``scenario=`` a shipped name (S1, S2, S3), ``"random"`` (a new procedural layout
  each reset) or a YAML path; ``task=`` picks a task (default: random per reset);
  ``backend="fast"`` (numpy, :mod:`services.sim.fast`) or ``"pybullet"``.

The vectorised training twin on the fast backend is :class:`services.task.vector.FastVecNav`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from services.common.kinematics import MODE_NAMES
from services.common.robot import RobotConfig, default_robot
from services.fuzzy.controller import BatchFuzzyController, ControllerSettings, target_wheels_batch
from services.sim.fast import FastSingle
from services.sim.layouts import random_layout
from services.sim.lidar import LidarConfig, reduce_scan
from services.sim.scenario import Scenario, load_scenario
from services.task.observation import FuzzyState, TaskConfig, goal_polar, make_obs, obs_bounds, reward_terms

ACTION_DIMS = {"hierarchical": 3, "pure": 8}


class WheelMapper:
    """Policy action (N, A) in [-1, 1] -> wheel commands (steer, speed) (N, 4) each."""

    def __init__(self, robot: RobotConfig, action_mode: str, n: int,
                 controller: ControllerSettings = ControllerSettings()):
        if action_mode not in ACTION_DIMS:
            raise ValueError(f"action_mode must be one of {sorted(ACTION_DIMS)}, got {action_mode!r}")
        self.robot, self.action_mode = robot, action_mode
        self.fuzzy = BatchFuzzyController(robot, n, controller)
        self.last_mode = np.zeros(n, dtype=int)

    def reset(self, idx: np.ndarray) -> None:
        self.fuzzy.reset(idx)

    def __call__(self, action: np.ndarray, dt: float, measured_steer: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.clip(np.nan_to_num(np.asarray(action, dtype=float)), -1.0, 1.0)
        if self.action_mode == "hierarchical":
            mode, _, steer, speed = self.fuzzy.step(a * self.robot.limits, dt, measured_steer)
            self.last_mode = mode
            return steer, speed
        steer = a[:, :4] * self.robot.steer_range
        speed = a[:, 4:] * self.robot.wheel_speed_max
        # Report the mode whose shape the wheels are closest to (for the ablation's statistics).
        self.last_mode = np.full(len(a), -1)
        return steer, speed


def realise_cost(cfg: TaskConfig, wheels: "WheelMapper", action: np.ndarray) -> np.ndarray:
    """R_realise (N,): -w_realise |a - P(a)|_1, P(a) the twist the fuzzy layer's mode drives for a."""
    a = np.clip(np.nan_to_num(np.atleast_2d(np.asarray(action, dtype=float))), -1.0, 1.0)
    if cfg.w_realise == 0.0 or wheels.action_mode != "hierarchical":
        return np.zeros(len(a))
    limits = wheels.robot.limits
    driven = target_wheels_batch(wheels.fuzzy.selector, a * limits)[4] / limits
    return -cfg.w_realise * np.abs(a - driven).sum(axis=1)


def sector_clearances(robot: RobotConfig, lidar: LidarConfig, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return reduce_scan(robot, lidar, ranges)


class NavEnv(gym.Env):
    """Single-robot navigation env on either backend (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, scenario: str | Scenario = "random", task: int | None = None, backend: str = "fast",
                 action_mode: str = "hierarchical", max_steps: int | None = None,
                 robot: RobotConfig | None = None, lidar: LidarConfig = LidarConfig(),
                 task_config: TaskConfig = TaskConfig(), controller: ControllerSettings = ControllerSettings()):
        super().__init__()
        self.robot = robot or default_robot()
        self.lidar = lidar
        self.cfg = task_config if max_steps is None else TaskConfig(**{**task_config.__dict__, "max_steps": max_steps})
        if backend not in ("fast", "pybullet"):
            raise ValueError(f"backend must be 'fast' or 'pybullet', got {backend!r}")
        self.backend = backend
        self.action_mode = action_mode
        self._random = isinstance(scenario, str) and scenario == "random"
        self.scenario = None if self._random else (scenario if isinstance(scenario, Scenario) else load_scenario(scenario))
        if self.scenario is not None and task is not None and not 0 <= task < len(self.scenario.tasks):
            raise ValueError(f"task {task} out of range: {self.scenario.name} has {len(self.scenario.tasks)} tasks")
        self.task_index = task
        low, high = obs_bounds(self.cfg)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIMS[action_mode],), dtype=np.float32)
        self.mapper = WheelMapper(self.robot, action_mode, 1, controller)
        self.world = None
        self._world_scenario: Scenario | None = None

    # ---- backend -------------------------------------------------------------------
    def _make_world(self, scenario: Scenario):
        if self.world is not None and self._world_scenario is scenario:
            return
        if self.world is not None:
            self.world.close()
        seed = int(self.np_random.integers(2**31))
        if self.backend == "fast":
            self.world = FastSingle(self.robot, scenario, self.lidar, seed=seed)
        else:
            from services.sim.world import PybulletWorld  # pybullet loads only for this backend

            self.world = PybulletWorld(self.robot, scenario, self.lidar, seed=seed)
        self._world_scenario = scenario

    def _observe(self, state) -> tuple[np.ndarray, float, float]:
        sectors, r_obs = sector_clearances(self.robot, self.lidar, self.world.scan_ranges())
        d, b = goal_polar(state.pose, self.goal)
        twist = np.asarray(self._state.twist)[None] if self.cfg.velocity_in_state else None
        steer = np.asarray(self._state.steer)[None] if self.cfg.steer_in_state else None
        fuzzy = FuzzyState.of(self.mapper.fuzzy) if self.cfg.fuzzy_in_state else None
        obs = make_obs(self.robot, self.lidar, self.cfg, sectors, d, b, self.world.imu(), twist, steer, fuzzy)[0]
        return obs, float(d), float(np.min(r_obs))

    # ---- gym API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        scenario = self.scenario
        if self._random:
            scenario = random_layout(self.np_random, self.robot)
        idx = options.get("task", self.task_index)
        if idx is None:
            idx = int(self.np_random.integers(len(scenario.tasks)))
        task = scenario.tasks[idx]
        self._make_world(scenario)
        # Sensor noise from the episode's seed, so reset(seed=s) always gives the same episode.
        rng = np.random.default_rng(int(self.np_random.integers(2**31)))
        if self.backend == "fast":
            self.world.world.rng = rng
        else:
            self.world.rng = rng
        self.goal = np.asarray(options.get("goal", task.goal), dtype=float)
        start = np.asarray(options.get("start", task.start), dtype=float)
        state = self._state = self.world.reset(tuple(start))
        self.mapper.reset(np.array([0]))
        self.steps = 0
        obs, self._d, _ = self._observe(state)
        self.start_distance = self._d
        return obs, {"task": idx, "scenario": scenario.name, "distance": self._d}

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(1, -1)
        steer, speed = self.mapper(a, self.cfg.dt, self._state.steer.reshape(1, 4))
        state = self._state = self.world.step(steer[0], speed[0], self.cfg.dt)
        self.steps += 1
        obs, d, r_obs = self._observe(state)
        success = d <= self.cfg.goal_tol
        collision = state.collision is not None
        terms = reward_terms(self.cfg, np.array(self._d), np.array(d), np.array(r_obs),
                             np.array([state.ax, state.ay]), np.array(state.wz),
                             np.array(success), np.array(collision))
        terms["realise"] = realise_cost(self.cfg, self.mapper, a)[0]
        self._d = d
        reward = float(sum(float(v) for v in terms.values()))
        terminated = bool(success or collision)
        truncated = bool(not terminated and self.steps >= self.cfg.max_steps)
        mode = int(self.mapper.last_mode[0])
        info = {**{k: float(v) for k, v in terms.items()}, "drag": float(np.sqrt(np.sum(state.drag**2))),
                "mode": MODE_NAMES[mode] if mode >= 0 else "none", "collision": state.collision,
                "is_success": bool(success), "distance": d, "pose": state.pose, "twist": state.twist}
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
