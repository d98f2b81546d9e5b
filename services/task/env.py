"""Gymnasium navigation environment ``swervenav/Nav-v0`` and a vectorised training twin.

- Observation: the 41-value state of :mod:`services.sim.observation`, Box float32.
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

:class:`FastVecNav` runs N such episodes at once on the fast backend with automatic
resets from a pool of random layouts; the trainer uses it. With a ``route_pool`` a share
of its episodes are *routes*, the evaluation's task on training layouts: A* plans the
start-goal path, the policy's goal is the carrot ``route_lookahead`` ahead along it
(:class:`services.planner.follower.WaypointFollower`), and the goal distance of
R_progress is the distance left along the path,

    d_route = |p - carrot| + (L - s_carrot)        (= |p - goal| once the carrot is the goal)

so the reward pays progress along the route; success is the final goal within 0.2 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from services.common import kinematics as kin
from services.common.kinematics import MODE_NAMES
from services.common.robot import RobotConfig, default_robot
from services.fuzzy.controller import BatchFuzzyController, ControllerSettings
from services.planner.follower import LOOKAHEAD
from services.sim.fast import FastSingle, FastWorld
from services.sim.layouts import random_layout
from services.sim.occupancy import distance_field
from services.sim.lidar import LidarConfig, reduce_scan
from services.sim.observation import TaskConfig, goal_polar, make_obs, obs_bounds, obs_dim, reward_terms
from services.sim.scenario import Scenario, load_scenario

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
    from services.fuzzy.controller import target_wheels_batch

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
            from services.sim.world import PybulletWorld

            self.world = PybulletWorld(self.robot, scenario, self.lidar, seed=seed)
        self._world_scenario = scenario

    def _observe(self, state) -> tuple[np.ndarray, float, float]:
        sectors, r_obs = sector_clearances(self.robot, self.lidar, self.world.scan_ranges())
        d, b = goal_polar(state.pose, self.goal)
        twist = np.asarray(self._state.twist)[None] if self.cfg.velocity_in_state else None
        steer = np.asarray(self._state.steer)[None] if self.cfg.steer_in_state else None
        obs = make_obs(self.robot, self.lidar, self.cfg, sectors, d, b, self.world.imu(), twist, steer)[0]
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


@dataclass
class PoolConfig:
    """Random-layout pool for vectorised training (S1-S3 are never used here)."""

    layouts: int = 256  # random layouts generated up front
    tasks_per_layout: int = 8
    dist_range: tuple[float, float] = (1.5, 6.0)  # [m] start-goal distance
    seed: int = 0
    difficulty: float = 1.0
    structure: float = 0.0  # share of floors with an industrial structure (rows, doors, pillar grid)
    extra: dict = field(default_factory=dict)


def layout_pool(robot: RobotConfig, cfg: PoolConfig, progress: bool = False) -> list[Scenario]:
    rng = np.random.default_rng(cfg.seed)
    it = range(cfg.layouts)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="random layouts", leave=False)
    return [random_layout(rng, robot, n_tasks=cfg.tasks_per_layout, dist_range=cfg.dist_range,
                          difficulty=cfg.difficulty, structure=cfg.structure) for _ in it]


class FastVecNav:
    """N navigation episodes at once on the fast backend, auto-resetting (training)."""

    def __init__(self, n: int, action_mode: str = "hierarchical", pool: list[Scenario] | None = None,
                 pool_config: PoolConfig = PoolConfig(), robot: RobotConfig | None = None,
                 lidar: LidarConfig = LidarConfig(), task_config: TaskConfig = TaskConfig(),
                 controller: ControllerSettings = ControllerSettings(), seed: int = 0,
                 route_pool: list[Scenario] | None = None, route_frac: float = 0.0, route_steps: int = 300,
                 route_lookahead: float = LOOKAHEAD):
        self.robot = robot or default_robot()
        self.lidar, self.cfg, self.n = lidar, task_config, n
        if route_frac > 0 and not route_pool:
            raise ValueError("route_frac > 0 needs a route_pool of layouts")
        self.route_pool, self.route_frac = route_pool or [], float(route_frac)
        self.route_steps, self.route_lookahead = int(route_steps), float(route_lookahead)
        self.follower: list = [None] * n  # WaypointFollower of a route episode, None for a point goal
        self.final_goal = np.zeros((n, 2))  # [m] the route's end (= goal for point goals)
        self._planners: dict[int, object] = {}
        self.rng = np.random.default_rng(seed)
        self.pool = pool if pool is not None else layout_pool(self.robot, pool_config)
        self.obs_dim, self.act_dim = obs_dim(task_config), ACTION_DIMS[action_mode]
        self.mapper = WheelMapper(self.robot, action_mode, n, controller)
        picks = self.rng.integers(len(self.pool), size=n)
        self.world = FastWorld(self.robot, [self.pool[i] for i in picks], lidar=lidar, seed=seed)
        self.goal = np.zeros((n, 2))
        self.steps = np.zeros(n, dtype=int)
        self.d = np.zeros(n)
        self.goal_range: tuple[float, float] | None = None  # curriculum: near goals around the start
        self._reset_idx(np.arange(n), rebuild=bool(self.route_pool))  # a route installs its own layout

    @property
    def is_route(self) -> np.ndarray:
        return np.array([f is not None for f in self.follower])

    def _route(self, i: int) -> tuple[Scenario, np.ndarray] | None:
        """A route episode for env i (a planned pool task), or None if this reset is a point goal."""
        from services.planner.astar import GlobalPlanner, PlanningError
        from services.planner.follower import WaypointFollower

        self.follower[i] = None
        if not self.route_pool or self.rng.random() >= self.route_frac:
            return None
        k = int(self.rng.integers(len(self.route_pool)))
        scn = self.route_pool[k]
        task = scn.tasks[int(self.rng.integers(len(scn.tasks)))]
        gp = self._planners.get(k) or self._planners.setdefault(k, GlobalPlanner(scn, self.robot))
        try:
            path = gp.plan(task.start[:2], task.goal)
        except PlanningError:
            return None  # (the generator checks reachability; a snap failure falls back to a point goal)
        self.follower[i] = WaypointFollower(path, lookahead=self.route_lookahead)
        return scn, np.asarray(task.start, dtype=float)

    def _reset_idx(self, idx: np.ndarray, rebuild: bool = True) -> None:
        starts = np.zeros((len(idx), 3))
        for k, i in enumerate(idx):
            route = self._route(int(i))
            if route is not None:
                scn, starts[k] = route
                self.goal[i] = self.final_goal[i] = self.follower[i].points[-1]
            else:
                scn = self.pool[int(self.rng.integers(len(self.pool)))]
                task = scn.tasks[int(self.rng.integers(len(scn.tasks)))]
                starts[k], self.goal[i] = task.start, task.goal
                if self.goal_range is not None:
                    self.goal[i] = self._near_goal(scn, np.asarray(task.start[:2]), np.asarray(task.goal))
                self.final_goal[i] = self.goal[i]
            if rebuild:
                self.world.scenarios[i] = scn
        if rebuild:
            self.world.set_scenarios(self.world.scenarios)
        self.world.reset(idx, starts)
        self.mapper.reset(idx)
        self.steps[idx] = 0
        self.d[idx] = self._targets()[1][idx]

    def _near_goal(self, scn: Scenario, start: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """A free goal at a distance in ``goal_range`` from ``start`` with a clear straight line."""
        lo, hi = self.goal_range
        clear = self.robot.footprint_width / 2 + 0.1
        for _ in range(12):
            r, phi = self.rng.uniform(lo, hi), self.rng.uniform(-np.pi, np.pi)
            g = start + r * np.array([np.cos(phi), np.sin(phi)])
            line = start + np.linspace(0.0, 1.0, 8)[:, None] * (g - start)
            if np.all(distance_field(scn, line) > clear):
                return g
        return fallback

    def _targets(self) -> tuple[np.ndarray, np.ndarray]:
        """(goal the policy sees (N, 2), goal distance of the reward (N,)): d_route on routes."""
        target, extra = self.goal.copy(), np.zeros(self.n)
        for i, f in enumerate(self.follower):
            if f is not None:
                x, y = self.world.pose[i, :2]
                target[i] = f.local_goal(x, y)
                extra[i] = f.length - min(f.s + f.lookahead, f.length)
        return target, np.hypot(*(target - self.world.pose[:, :2]).T) + extra

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (state (N, obs_dim), goal distance of the reward (N,), min clearance (N,))."""
        sectors, r_obs = reduce_scan(self.robot, self.lidar, self.world.scan_ranges())
        target, d_reward = self._targets()
        d, b = goal_polar(self.world.pose, target)  # the state holds the carrot's polar, as in the evaluation
        twist = self.world.twist if self.cfg.velocity_in_state else None
        steer = self.world.steer if self.cfg.steer_in_state else None
        obs = make_obs(self.robot, self.lidar, self.cfg, sectors, d, b, self.world.imu(), twist, steer)
        return obs, d_reward, r_obs

    def reset(self) -> np.ndarray:
        self._reset_idx(np.arange(self.n))
        return self.observe()[0]

    def step(self, action: np.ndarray):
        """-> obs (N, 41), reward (N,), terminated (N,), truncated (N,), info (dict of arrays).

        Finished episodes are reset at once; ``info["final_obs"]`` holds their last state.
        """
        steer, speed = self.mapper(action, self.cfg.dt, self.world.steer)
        self.world.step(steer, speed, self.cfg.dt)
        self.steps += 1
        obs, d, r_obs = self.observe()
        success = np.hypot(*(self.final_goal - self.world.pose[:, :2]).T) <= self.cfg.goal_tol
        collision = self.world.collided.copy()
        route = self.is_route
        terms = reward_terms(self.cfg, self.d, d, r_obs, self.world.accel, self.world.twist[:, 2], success, collision)
        terms["realise"] = realise_cost(self.cfg, self.mapper, action)
        reward = sum(terms.values())
        self.d = d
        terminated = success | collision
        truncated = ~terminated & (self.steps >= np.where(route, self.route_steps, self.cfg.max_steps))
        info = {**terms, "is_success": success, "collision": collision,
                "drag": np.sqrt(np.sum(self.world.drag**2, axis=1)), "mode": self.mapper.last_mode.copy(),
                "twist": self.world.twist.copy(), "accel": self.world.accel.copy(), "final_obs": obs.copy(),
                "route": route}
        done = terminated | truncated
        if done.any():
            self._reset_idx(np.flatnonzero(done))
            obs_new = self.observe()[0]
            obs = np.where(done[:, None], obs_new, obs)
        return obs, reward, terminated, truncated, info
