"""Simulator throughput: env steps per second, fast numpy backend vs pybullet.

Each figure is full 10 Hz control steps of the navigation env (fuzzy controller,
physics or kinematics, both LiDARs reduced to 36 sectors, IMU, reward): one env on
each backend, a batch of 64 envs on the fast backend (``FastVecNav``), and 32 route envs
(the trainer's task: A* paths, the 2 m carrot, each route's evaluation time limit), whose
aim is 3,000 steps/s (``route_batch_steps_per_s``). The movers' cost: one fast env on S3 with reactive workers and carts (services/sim/movers.py)
against the same with blind ones, which only look their loop pose up.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.common import table
from services.common.robot import default_robot
from services.task.env import NavEnv
from services.task.vector import FastVecNav, PoolConfig, layout_pool


def _env_rate(backend: str, steps: int, scenario: str = "S2") -> float:
    env = NavEnv(scenario, task=0, backend=backend, max_steps=10**6)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps, 3)) * 0.3
    for a in acts[:20]:
        env.step(a)
    t0 = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def _batch_rate(n: int, steps: int) -> float:
    pool = layout_pool(default_robot(), PoolConfig(layouts=16, tasks_per_layout=4))
    return _vec_rate(FastVecNav(n, pool=pool, seed=0), steps)


def _vec_rate(env: FastVecNav, steps: int) -> float:
    """Env steps per second of a vector env under uniform random actions, after 5 untimed steps."""
    env.reset()
    rng = np.random.default_rng(0)
    n = env.num_envs
    for _ in range(5):
        env.step(rng.uniform(-1, 1, (n, 3)))
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (n, 3)))
    return n * steps / (time.perf_counter() - t0)


def _route_rate(n: int, steps: int) -> float:
    """Route episodes (A* path, 2 m carrot, the evaluation's time limits) on 32 envs: the
    trainer's own task, follower and movers included."""
    robot = default_robot()
    pool = layout_pool(robot, PoolConfig(layouts=4, tasks_per_layout=2))
    routes = layout_pool(robot, PoolConfig(layouts=16, tasks_per_layout=6, dist_range=(3.0, 12.0), seed=1,
                                           structure=0.5))
    return _vec_rate(FastVecNav(n, pool=pool, route_pool=routes, route_frac=1.0, route_steps=None, seed=0), steps)


def measure(quick: bool = False) -> dict:
    k = 4 if quick else 1
    fast = _env_rate("fast", 2000 // k)
    pyb = _env_rate("pybullet", 1000 // k)
    batch = _batch_rate(64, 100 // k)
    routes = _route_rate(32, 400 // k)  # 12,800 env steps: shorter runs spread 2.9-5.0k steps/s
    reactive = _env_rate("fast", 1000 // k, "S3")
    blind = _env_rate("fast", 1000 // k, "S3:blind")
    return {"fast_steps_per_s": fast, "fast_batch_steps_per_s": batch, "pybullet_steps_per_s": pyb,
            "fast_vs_pybullet": fast / pyb, "batch_vs_pybullet": batch / pyb,
            "route_batch_steps_per_s": routes, "route_vs_pybullet": routes / pyb,
            "s3_reactive_steps_per_s": reactive, "s3_blind_steps_per_s": blind, "reactive_vs_blind": reactive / blind}


def render(f: dict) -> str:
    rows = [
        ("1 env [steps/s]", f"{f['fast_steps_per_s']:.0f} (fast)", f"{f['pybullet_steps_per_s']:.0f} (pybullet)",
         f"{f['fast_vs_pybullet']:.1f}x"),
        ("64 envs [steps/s]", f"{f['fast_batch_steps_per_s']:.0f} (fast)", f"{f['pybullet_steps_per_s']:.0f} (pybullet, 1 env)",
         f"{f['batch_vs_pybullet']:.1f}x"),
        ("32 route envs [steps/s]", f"{f['route_batch_steps_per_s']:.0f} (fast)",
         f"{f['pybullet_steps_per_s']:.0f} (pybullet, 1 env)", f"{f['route_vs_pybullet']:.1f}x"),
        ("S3, 1 env [steps/s]", f"{f['s3_reactive_steps_per_s']:.0f} (reactive movers)",
         f"{f['s3_blind_steps_per_s']:.0f} (blind)", f"{f['reactive_vs_blind']:.2f}x"),
    ]
    return table(rows, "swervenav bench sim (10 Hz control steps, LiDAR + IMU + fuzzy + reward)")
