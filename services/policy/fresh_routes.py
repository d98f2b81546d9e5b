"""In-distribution success: a policy, and DWA beside it, on fresh routes drawn like training's.

A policy that fails where it trained will not generalise, so the first figure to read
is its deterministic success on routes drawn from the training distribution but never
trained on: A* paths of 3-12 m on random floors (half with aisles, doors or a pillar
grid), the 2 m carrot, each route's evaluation time limit T = 20 s + 4 s/m L*, the fast
backend. The floors are generated from ``seed + 1000``; a training run's pools use its
seed and seed + 1 (``services.policy.train``), so for seeds below 999 no floor is shared.

Each of the E vectorised envs drives a fixed quota of routes, its first q_i episodes
(sum q_i = N), so the tally is not biased towards short episodes the way "the first N
to finish" would be. Each env draws its routes from a stream of its own
(:meth:`FastVecNav.pair_draws`), so every driver gets the same N routes (floor, start,
goal; the movers react to whoever drives) and the table compares them route by route:
routes both reach, routes only one reaches. The spread of one rate p over N routes is
about sqrt(p (1 - p) / N) (4 points at p = 0.7, N = 150); a paired difference is
tighter, its routes' share of disagreements is what varies.

    swervenav eval --fresh-routes 150 [--policy DIR] [--seed 7]
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from services.common.robot import default_robot
from services.fuzzy.controller import ControllerSettings
from services.policy.demo import PlannerDemo
from services.policy.networks import Policy
from services.task.observation import TaskConfig, policy_state
from services.task.vector import FastVecNav, PoolConfig, layout_pool

FLOOR_SEED_OFFSET = 1000  # the routes' floors: seed + 1000 (training pools: seed, seed + 1)
OUTCOMES = ("success", "timeout", "collision")


@dataclass
class RouteResult:
    """One driver's tally over N fresh routes."""

    method: str  # "proposed" (a policy) or "dwa"
    routes: int
    success: int
    timeout: int
    collision: int
    success_time_s: float  # [s] mean time of the successful routes (nan: none)
    policy: str | None = None  # the policy directory (proposed)
    hits: dict[str, int] = field(default_factory=dict)  # collisions by the kind of object hit
    outcomes: list[str] = field(default_factory=list)  # each route's outcome, env by env (the same routes per seed)

    @property
    def rate(self) -> float:
        return self.success / max(self.routes, 1)

    def to_dict(self) -> dict:
        return {**asdict(self), "success_rate": self.rate}


def route_env(envs: int, seed: int, task: TaskConfig, controller: ControllerSettings) -> FastVecNav:
    """The fresh-route envs: every episode a route on floors no training run of seed < 999 saw."""
    robot = default_robot()
    routes = layout_pool(robot, PoolConfig(layouts=48, tasks_per_layout=6, dist_range=(3.0, 12.0),
                                           seed=seed + FLOOR_SEED_OFFSET, structure=0.5))
    pool = layout_pool(robot, PoolConfig(layouts=8, tasks_per_layout=2, seed=seed + 2 * FLOOR_SEED_OFFSET))
    return FastVecNav(envs, pool=pool, route_pool=routes, route_frac=1.0, route_steps=None, seed=seed,
                      task_config=task, controller=controller)


def fresh_routes(method: str, routes: int = 150, seed: int = 7, envs: int = 16, policy: str | None = None,
                 progress: bool = False) -> RouteResult:
    """Drive ``routes`` fresh routes with ``method``: "proposed" (the policy in directory
    ``policy``, deterministic, with its own state variant and mode dwell) or "dwa" (the
    evaluation's DWA with its default dwell)."""
    if routes < 1 or envs < 1:
        raise ValueError(f"routes and envs must be >= 1, got {routes} and {envs}")
    if method == "proposed":
        if policy is None:
            raise ValueError("method proposed needs a policy directory")
        pol = Policy.load(policy)  # PolicyError on a missing or corrupt file
        task = policy_state(pol.meta, TaskConfig())
        controller = ControllerSettings.with_dwell(pol.meta.get("min_dwell"))
    elif method == "dwa":
        pol, task, controller = None, TaskConfig(), ControllerSettings.with_dwell(None)
    else:
        raise ValueError(f"method must be proposed or dwa, got {method!r}")
    envs = min(envs, routes)
    env = route_env(envs, seed, task, controller)
    env.pair_draws(seed)  # env i's j-th route is the same for every driver
    demo = PlannerDemo("dwa", env.robot, envs) if pol is None else None
    quota = routes // envs + (np.arange(envs) < routes % envs)  # q_i: env i's first q_i routes count
    done = np.zeros(envs, dtype=int)
    tally = dict.fromkeys(OUTCOMES, 0)
    hits: Counter = Counter()
    times: list[float] = []
    per_env: list[list[str]] = [[] for _ in range(envs)]
    obs, _ = env.reset()
    idx = np.arange(envs)
    bar = tqdm(total=routes, desc=f"fresh routes ({method})", unit="route", disable=not progress, dynamic_ncols=True)
    while (done < quota).any():
        if pol is not None:
            with torch.no_grad():
                act = pol.act(obs)
        else:
            act = demo(env, obs, idx) / env.robot.limits  # its twists as actions
        steps = env.steps.copy()
        obs, _, term, trunc, info = env.step(act)
        for i in np.flatnonzero(term | trunc):
            if demo is not None:
                demo.reset(i)
            if done[i] >= quota[i]:
                continue
            done[i] += 1
            outcome = "success" if info["is_success"][i] else "collision" if info["collision"][i] else "timeout"
            tally[outcome] += 1
            per_env[i].append(outcome)
            if outcome == "collision":
                hits[object_kind(info["hit"][i])] += 1
            if outcome == "success":
                times.append((steps[i] + 1) * env.cfg.dt)
            bar.update(1)
            bar.set_postfix(success=f"{tally['success'] / done.sum():.2f}")
    bar.close()
    return RouteResult(method, routes, tally["success"], tally["timeout"], tally["collision"],
                       float(np.mean(times)) if times else float("nan"), policy, dict(hits.most_common()),
                       [o for env_outcomes in per_env for o in env_outcomes])


def object_kind(name: str) -> str:
    """An obstacle's kind from its scenario name: the name without its index (pillar_12 -> pillar)."""
    return re.sub(r"[_\d]+$", "", name) or name


def format_routes(results: list[RouteResult]) -> str:
    """Markdown: each driver's outcomes, and its success rate over the last row's (DWA's)."""
    peer = results[-1]
    rows = ["| method | routes | success | timeout | collision | mean time to goal | success / " + peer.method + " |",
            "|---|---|---|---|---|---|---|"]
    for r in results:
        pct = [f"{100 * getattr(r, k) / max(r.routes, 1):.1f} %" for k in OUTCOMES]
        ratio = r.rate / peer.rate if peer.rate > 0 else float("nan")
        name = r.method if r.policy is None else f"{r.method} ({r.policy})"
        rows.append(f"| {name} | {r.routes} | " + " | ".join(pct) + f" | {r.success_time_s:.1f} s | {ratio:.2f}x |")
    rows.append("")
    for r in results:
        rows.append(f"collisions of {r.method}, by what was hit: "
                    + (", ".join(f"{k} {v}" for k, v in r.hits.items()) or "none"))
    for r in results[:-1]:
        if (pair := paired(r, peer)) is not None:
            rows.append(f"route by route, {r.method} against {peer.method}: both reach {pair['both']}, only "
                        f"{r.method} {pair['only_first']}, only {peer.method} {pair['only_peer']}, "
                        f"neither {pair['neither']}")
    return "\n".join(rows)


def paired(a: RouteResult, b: RouteResult) -> dict[str, int] | None:
    """Route by route: how many routes both drivers reach, only ``a``, only ``b``, neither;
    None when they did not drive the same routes (another count, or no outcomes kept)."""
    if not a.outcomes or len(a.outcomes) != len(b.outcomes):
        return None
    x = np.array(a.outcomes) == "success"
    y = np.array(b.outcomes) == "success"
    return {"both": int((x & y).sum()), "only_first": int((x & ~y).sum()), "only_peer": int((~x & y).sum()),
            "neither": int((~x & ~y).sum())}
