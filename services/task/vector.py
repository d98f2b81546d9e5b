""":class:`FastVecNav`: N navigation episodes at once on the fast backend (the SAC trainer's env).

:class:`FastVecNav` is a ``gymnasium.vector.VectorEnv`` of N episodes of
:class:`services.task.env.NavEnv`'s task on the fast backend, each new episode drawn from a
pool of random layouts; the trainer uses it. It resets a finished episode within the
step that ends it (``AutoresetMode.SAME_STEP``, declared in its metadata): that step
returns the new episode's first observation, ``info["final_obs"]`` the finished one's last
(``info["_final_obs"]`` marks those rows), and every other ``info`` entry, like the
reward and the flags, is the finished step's (the reset adds no info of its own, so there
is no ``final_info``). A transition for a replay buffer is (obs, action, reward,
``final_obs`` where done else the next obs, terminated). With a ``route_pool`` a share
of its episodes are *routes*, the evaluation's task on training layouts: A* plans the
start-goal path, the policy's goal is the carrot ``route_lookahead`` ahead along it
(:class:`services.planner.follower.WaypointFollower`), and the goal distance of
R_progress is the distance left along the path,

    d_route = |p - carrot| + (L - s_carrot)        (= |p - goal| once the carrot is the goal)

so the reward pays progress along the route; success is the final goal within 0.2 m.

``info["struck"]`` marks collisions that were a mover's doing, ``info["hit"]`` names what
each collided robot touches; ``info["movers"]`` (N, 4, 5)
holds the nearest movers' relative positions and velocities in the body frame (privileged:
:meth:`services.sim.fast.FastWorld.movers_state`), and :meth:`FastVecNav.movers` the same
for the observation returned (a critic may train with it; no actor may act on it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from services.common.robot import RobotConfig, default_robot
from services.fuzzy.controller import ControllerSettings
from services.planner.astar import GlobalPlanner, PlanningError
from services.planner.follower import LOOKAHEAD, BatchFollower, WaypointFollower
from services.sim.fast import FastWorld
from services.sim.layouts import random_layout
from services.planner.local import LocalContext, to_body
from services.sim.lidar import LidarConfig, beams_body, reduce_scan
from services.sim.occupancy import distance_field
from services.sim.scenario import Scenario
from services.task.env import ACTION_DIMS, WheelMapper, realise_cost
from services.task.observation import (FuzzyState, TaskConfig, goal_polar, make_obs, obs_bounds, obs_dim,
                                       reward_terms, route_time_limit)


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
    movers: str = "reactive"  # the layouts' workers and carts: reactive or blind (services.sim.movers)


def layout_pool(robot: RobotConfig, cfg: PoolConfig, progress: bool = False) -> list[Scenario]:
    rng = np.random.default_rng(cfg.seed)
    it = range(cfg.layouts)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="random layouts", leave=False)
    return [random_layout(rng, robot, n_tasks=cfg.tasks_per_layout, dist_range=cfg.dist_range,
                          difficulty=cfg.difficulty, structure=cfg.structure).with_movers(cfg.movers) for _ in it]


SITE_EXCLUSION = 1.0  # [m] a site task this close to an evaluation task at both ends is not drawn


def site_pool(site: Scenario, robot: RobotConfig, cfg: PoolConfig, progress: bool = False) -> list[Scenario]:
    """``cfg.layouts`` copies of a deployment map ``site``, each with ``cfg.tasks_per_layout``
    random start-goal pairs (free, reachable, ``cfg.dist_range`` apart) and its movers.

    Never the site's own tasks (its evaluation pairs): a pair whose start and goal both lie
    within :data:`SITE_EXCLUSION` of one task's start and goal (either way round) is redrawn.
    """
    from dataclasses import replace as dc_replace

    from services.sim.layouts import sample_tasks

    rng = np.random.default_rng(cfg.seed)
    held = [(np.asarray(t.start[:2]), np.asarray(t.goal)) for t in site.tasks]

    def held_out(t) -> bool:
        s, g = np.asarray(t.start[:2]), np.asarray(t.goal)
        return any((np.linalg.norm(s - hs) < SITE_EXCLUSION and np.linalg.norm(g - hg) < SITE_EXCLUSION)
                   or (np.linalg.norm(s - hg) < SITE_EXCLUSION and np.linalg.norm(g - hs) < SITE_EXCLUSION)
                   for hs, hg in held)

    it = range(cfg.layouts)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"site {site.name}: tasks", leave=False)
    out = []
    for _ in it:
        tasks = [t for t in sample_tasks(site, 2 * cfg.tasks_per_layout, rng, robot, cfg.dist_range)
                 if not held_out(t)][: cfg.tasks_per_layout]
        if not tasks:
            raise RuntimeError(f"{site.name}: no start-goal pair {cfg.dist_range} m apart away from its own tasks")
        out.append(dc_replace(site, tasks=tasks).with_movers(cfg.movers))
    return out


class FastVecNav(VectorEnv):
    """N navigation episodes at once on the fast backend, auto-resetting in the same step (training).

    ``seed`` seeds the episode draws (``np_random``) and the sensor noise; ``reset(seed=s)``
    seeds both again, ``reset()`` draws new episodes from where they are.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, n: int, action_mode: str = "hierarchical", pool: list[Scenario] | None = None,
                 pool_config: PoolConfig = PoolConfig(), robot: RobotConfig | None = None,
                 lidar: LidarConfig = LidarConfig(), task_config: TaskConfig = TaskConfig(),
                 controller: ControllerSettings = ControllerSettings(), seed: int = 0,
                 route_pool: list[Scenario] | None = None, route_frac: float = 0.0, route_steps: int | None = 300,
                 route_lookahead: float = LOOKAHEAD):
        self.robot = robot or default_robot()
        self.lidar, self.cfg = lidar, task_config
        self.n = self.num_envs = n
        if route_frac > 0 and not route_pool:
            raise ValueError("route_frac > 0 needs a route_pool of layouts")
        self.route_pool, self.route_frac = route_pool or [], float(route_frac)
        # None: each route's own limit, the evaluation's T = 20 s + 4 s/m L* (route_time_limit)
        self.route_steps = None if route_steps is None else int(route_steps)
        self.route_lookahead = float(route_lookahead)
        self.limit = np.full(n, task_config.max_steps)  # [steps] this episode's length
        self.follower: list = [None] * n  # WaypointFollower of a route episode, None for a point goal
        self.routes = BatchFollower(n, lookahead=route_lookahead)  # their carrots, computed together
        self.final_goal = np.zeros((n, 2))  # [m] the route's end (= goal for point goals)
        self._planners: dict[int, object] = {}
        self._paths: dict[tuple[int, int], object] = {}  # (route pool floor, task) -> its A* path (None: unplannable)
        self._np_random, self._np_random_seed = seeding.np_random(seed)  # episode draws: tasks, routes, near goals
        self.pool = pool if pool is not None else layout_pool(self.robot, pool_config)
        self.obs_dim, self.act_dim = obs_dim(task_config), ACTION_DIMS[action_mode]
        self.single_observation_space = gym.spaces.Box(*obs_bounds(task_config), dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.act_dim,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.mapper = WheelMapper(self.robot, action_mode, n, controller)
        picks = self.np_random.integers(len(self.pool), size=n)
        self.world = FastWorld(self.robot, [self.pool[i] for i in picks], lidar=lidar, seed=seed)
        self.goal = np.zeros((n, 2))
        self.steps = np.zeros(n, dtype=int)
        self.d = np.zeros(n)
        self._beams: tuple[np.ndarray, np.ndarray] | None = None  # the LiDAR's beams in the body frame (local_context)
        self.goal_range: tuple[float, float] | None = None  # curriculum: near goals around the start
        self.env_random: list[np.random.Generator] | None = None  # paired draws: env i's episodes (pair_draws)
        self._reset_idx(np.arange(n), rebuild=bool(self.route_pool))  # a route installs its own layout

    @property
    def is_route(self) -> np.ndarray:
        return np.array([f is not None for f in self.follower])

    def pair_draws(self, seed: int) -> None:
        """From the next reset on, env i draws its episodes from a stream of its own,
        ``default_rng([seed, i])``: its j-th episode is then the same whoever drives (the
        driver changes only when each episode ends), so two drivers can be compared route by
        route. The default, one shared stream, serves training."""
        self.env_random = [np.random.default_rng([seed, i]) for i in range(self.n)]

    def _rng(self, i: int) -> np.random.Generator:
        """The stream env i's episode draws come from."""
        return self.np_random if self.env_random is None else self.env_random[i]

    def _route(self, i: int) -> tuple[Scenario, np.ndarray] | None:
        """A route episode for env i (a planned pool task), or None if this reset is a point goal."""
        self.follower[i] = None
        self.routes.clear(i)
        rng = self._rng(i)
        if not self.route_pool or rng.random() >= self.route_frac:
            return None
        k = int(rng.integers(len(self.route_pool)))
        scn = self.route_pool[k]
        t = int(rng.integers(len(scn.tasks)))
        task = scn.tasks[t]
        if (k, t) not in self._paths:  # A* on a static floor between fixed ends: plan each pool task once
            gp = self._planners.get(k) or self._planners.setdefault(k, GlobalPlanner(scn, self.robot))
            try:
                self._paths[k, t] = gp.plan(task.start[:2], task.goal)
            except PlanningError:
                self._paths[k, t] = None  # (the generator checks reachability; a snap failure: a point goal)
        path = self._paths[k, t]
        if path is None:
            return None
        self.follower[i] = WaypointFollower(path, lookahead=self.route_lookahead)
        self.routes.set(i, self.follower[i].points)
        self.limit[i] = self.route_steps if self.route_steps is not None else \
            math.ceil(route_time_limit(path.reference_length) / self.cfg.dt)
        return scn, np.asarray(task.start, dtype=float)

    def _reset_idx(self, idx: np.ndarray, rebuild: bool = True) -> None:
        starts = np.zeros((len(idx), 3))
        for k, i in enumerate(idx):
            route = self._route(int(i))
            if route is not None:
                scn, starts[k] = route
                self.goal[i] = self.final_goal[i] = self.follower[i].points[-1]
            else:
                rng = self._rng(int(i))
                scn = self.pool[int(rng.integers(len(self.pool)))]
                task = scn.tasks[int(rng.integers(len(scn.tasks)))]
                starts[k], self.goal[i] = task.start, task.goal
                if self.goal_range is not None:
                    self.goal[i] = self._near_goal(scn, np.asarray(task.start[:2]), np.asarray(task.goal), rng)
                self.final_goal[i] = self.goal[i]
                self.limit[i] = self.cfg.max_steps
            if rebuild:
                self.world.scenarios[i] = scn
        if rebuild:
            self.world.set_scenarios(self.world.scenarios)
        self.world.reset(idx, starts)
        self.mapper.reset(idx)
        self.steps[idx] = 0
        self.d[idx] = self._targets()[1][idx]

    def _near_goal(self, scn: Scenario, start: np.ndarray, fallback: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
        """A free goal at a distance in ``goal_range`` from ``start`` with a clear straight line."""
        lo, hi = self.goal_range
        clear = self.robot.footprint_width / 2 + 0.1
        for _ in range(12):
            r, phi = rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)
            g = start + r * np.array([np.cos(phi), np.sin(phi)])
            line = start + np.linspace(0.0, 1.0, 8)[:, None] * (g - start)
            if np.all(distance_field(scn, line) > clear):
                return g
        return fallback

    def _targets(self) -> tuple[np.ndarray, np.ndarray]:
        """(goal the policy sees (N, 2), goal distance of the reward (N,)): d_route on routes."""
        target, extra = self.goal.copy(), np.zeros(self.n)
        on = self.routes.active
        if on.any():
            carrot, extra = self.routes.local_goals(self.world.pose[:, :2])
            target[on] = carrot[on]
            for i in np.flatnonzero(on):  # the followers' own progress, for whoever reads them
                self.follower[i].s = float(self.routes.s[i])
        return target, np.hypot(*(target - self.world.pose[:, :2]).T) + extra

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (state (N, obs_dim), goal distance of the reward (N,), min clearance (N,))."""
        self.ranges = self.world.scan_ranges()  # (N, beams) [m]: what a local planner sees (local_context)
        sectors, r_obs = reduce_scan(self.robot, self.lidar, self.ranges)
        target, d_reward = self._targets()
        self.target = target
        d, b = goal_polar(self.world.pose, target)  # the state holds the carrot's polar, as in the evaluation
        twist = self.world.twist if self.cfg.velocity_in_state else None
        steer = self.world.steer if self.cfg.steer_in_state else None
        fuzzy = FuzzyState.of(self.mapper.fuzzy) if self.cfg.fuzzy_in_state else None
        obs = make_obs(self.robot, self.lidar, self.cfg, sectors, d, b, self.world.imu(), twist, steer, fuzzy)
        return obs, d_reward, r_obs

    def local_context(self, i: int, obs: np.ndarray) -> LocalContext:
        """What a local planner (DWA, TEB) sees in env i now, as in an evaluation trial
        (:meth:`services.rollout.Trial.step`): the goal the policy sees (the carrot on
        routes) in the body frame, the measured twist, the LiDAR hit points in the body
        frame, the pose and the episode's clock. ``obs`` is env i's current state."""
        if self._beams is None:
            self._beams = beams_body(self.robot, self.lidar)
        origins, dirs = self._beams
        ranges = self.ranges[i]
        hit = ranges < self.lidar.max_range - 1e-6
        pose = self.world.pose[i].astype(float)
        return LocalContext(to_body(pose, self.target[i][None])[0], self.world.twist[i].astype(float),
                            (origins + ranges[:, None] * dirs)[hit], obs, self.cfg.dt, pose,
                            stamp=float(self.steps[i]) * self.cfg.dt)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """New episodes in every env -> (obs (N, obs_dim), {}); ``seed`` re-seeds as the constructor does."""
        if options:
            raise ValueError(f"FastVecNav.reset takes no options, got {sorted(options)}")
        super().reset(seed=seed)  # a seed: a new np_random, the stream of default_rng(seed)
        if seed is not None:
            self.world.rng = np.random.default_rng(seed)
        self._reset_idx(np.arange(self.n))
        return self.observe()[0], {}

    def movers(self) -> np.ndarray:
        """(N, 4, 5) the nearest movers relative to each robot now (privileged, see the module)."""
        return self.world.movers_state()

    def _hits(self, collision: np.ndarray) -> np.ndarray:
        """(N,) the name of what each collided robot touches ("" where none collided; read before the reset)."""
        hit = np.full(self.n, "", dtype=object)
        for i in np.flatnonzero(collision):
            hit[i] = self.world.collision_name(int(i)) or "?"
        return hit

    def step(self, action: np.ndarray):
        """-> obs (N, obs_dim), reward (N,), terminated (N,), truncated (N,), info (dict of (N, ...) arrays).

        Finished episodes are reset at once (SAME_STEP): ``obs`` holds their new first state,
        ``info["final_obs"]`` their last (rows marked by ``info["_final_obs"]``).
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
        truncated = ~terminated & (self.steps >= self.limit)
        info = {**terms, "is_success": success, "collision": collision,
                "drag": np.sqrt(np.sum(self.world.drag**2, axis=1)), "mode": self.mapper.last_mode.copy(),
                "twist": self.world.twist.copy(), "accel": self.world.accel.copy(), "final_obs": obs.copy(),
                "route": route, "struck": self.world.struck.copy(), "movers": self.world.movers_state(),
                "hit": self._hits(collision)}
        done = terminated | truncated
        info["_final_obs"] = done
        if done.any():
            self._reset_idx(np.flatnonzero(done))
            obs_new = self.observe()[0]
            obs = np.where(done[:, None], obs_new, obs)
        return obs, reward, terminated, truncated, info
