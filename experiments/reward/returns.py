"""Measured episode returns by outcome under the method's reward and the ``arrival`` reward.

Drives the shipped policy (deterministic, its own state and dwell) on routes drawn like
the training routes (A* on random layouts, the 2 m carrot, each route's evaluation time
limit T = 20 s + 4 s/m L*) and records per step what every reward term is made of: route
progress d_prev - d [m], the clearance deficit max(r_safe - r_obs, 0) [m], the body
acceleration a / A and the yaw rate |wz|, arrival and collision. Each reward of
``services.task.observation.REWARDS`` is then the same episodes' weighted sum, so the
two are compared on identical driving:

    R = sum_t [ w_p dd_t - w_s deficit_t - w_st |a_t / A|^2 - w_yaw |wz_t| - w_time ]
        + r_goal [arrived] + r_collision [collided]

A quarter of the envs drive the policy's actions at a quarter of their size, so that
some routes time out. It prints, per reward and outcome, the episodes, the mean return (and its spread), the
mean of each term, and the return discounted at gamma from the first step.

    python -m experiments.reward.returns --episodes 160
    python -m experiments.reward.returns --policy runs/arrival_s0 --slow 0   # in-distribution success
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from services.fuzzy.controller import ControllerSettings
from services.policy.networks import Policy
from services.evaluate import DEFAULT_POLICY
from services.task.observation import REWARDS, TaskConfig, policy_state
from services.policy.fresh_routes import route_env

TERMS = ("progress", "safety", "stability", "yaw", "time", "terminal")


def collect(episodes: int, envs: int, seed: int, slow: float = 0.25, policy_dir: str = str(DEFAULT_POLICY)) -> list[dict]:
    """Episodes of the shipped policy on fresh training-like routes: raw per-step sums.
    A share ``slow`` of the envs drive its actions at a quarter of their size, a dawdler
    whose routes time out."""
    policy = Policy.load(policy_dir)
    task = policy_state(policy.meta, TaskConfig()).with_reward("paper")
    env = route_env(envs, seed, task, ControllerSettings.with_dwell(policy.meta.get("min_dwell")))
    obs, _ = env.reset()
    raw = {k: np.zeros(envs) for k in ("dd", "deficit", "acc2", "wz", "steps")}
    out: list[dict] = []
    while len(out) < episodes:
        with torch.no_grad():
            act = policy.act(obs)
        act[: int(round(slow * envs))] *= 0.25
        obs, _, term, trunc, info = env.step(act)
        raw["dd"] += info["progress"] / task.w_progress
        raw["deficit"] += -info["safety"] / task.w_safety
        a = info["accel"] / task.accel_scale
        raw["acc2"] += a[:, 0] ** 2 + a[:, 1] ** 2
        raw["wz"] += np.abs(info["twist"][:, 2])
        raw["steps"] += 1
        for i in np.flatnonzero(term | trunc):
            outcome = "success" if info["is_success"][i] else "collision" if info["collision"][i] else "timeout"
            out.append({"outcome": outcome, **{k: float(v[i]) for k, v in raw.items()}})
            for v in raw.values():
                v[i] = 0.0
    return out[:episodes]


def returns(ep: dict, weights: dict, gamma: float) -> dict:
    """One episode's terms and return under ``weights`` (a REWARDS entry), and the return
    discounted to the first step, approximating each term as spread evenly over the steps."""
    w = {**REWARDS["paper"], **weights}
    w_yaw = w["w_stability"] if w["w_yaw"] is None else w["w_yaw"]
    terms = {"progress": w["w_progress"] * ep["dd"], "safety": -w["w_safety"] * ep["deficit"],
             "stability": -w["w_stability"] * ep["acc2"], "yaw": -w_yaw * ep["wz"], "time": -w["w_time"] * ep["steps"],
             "terminal": w["r_goal"] if ep["outcome"] == "success" else w["r_collision"] if ep["outcome"] == "collision"
             else 0.0}
    n = ep["steps"]
    spread = (1 - gamma ** n) / (1 - gamma) / n  # mean discount of a step of the episode
    dense = sum(v for k, v in terms.items() if k != "terminal")
    return {**terms, "return": sum(terms.values()), "discounted": dense * spread + terms["terminal"] * gamma ** (n - 1)}


def table(eps: list[dict], name: str, gamma: float) -> str:
    rows = [f"reward `{name}`", "",
            "| outcome | episodes | steps | return (sd) | discounted | " + " | ".join(TERMS) + " |",
            "|---|---|---|---|---|" + "---|" * len(TERMS)]
    for outcome in ("success", "timeout", "collision"):
        group = [e for e in eps if e["outcome"] == outcome]
        if not group:
            continue
        r = [returns(e, REWARDS[name], gamma) for e in group]
        mean = lambda k: float(np.mean([x[k] for x in r]))  # noqa: E731
        rows.append(f"| {outcome} | {len(group)} | {np.mean([e['steps'] for e in group]):.0f} | "
                    f"{mean('return'):.2f} ({np.std([x['return'] for x in r]):.2f}) | {mean('discounted'):.2f} | "
                    + " | ".join(f"{mean(k):.2f}" for k in TERMS) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=150)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy directory (default: the shipped one)")
    p.add_argument("--slow", type=float, default=0.25, help="share of envs driving at a quarter size (0: none)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    eps = collect(a.episodes, a.envs, a.seed, a.slow, a.policy)
    counts = {k: sum(e["outcome"] == k for e in eps) for k in ("success", "timeout", "collision")}
    print(f"{a.policy}: {len(eps)} routes, " + ", ".join(f"{k} {v} ({100 * v / len(eps):.1f} %)"
                                                        for k, v in counts.items()) + "\n")
    for name in REWARDS:
        print(table(eps, name, a.gamma) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
