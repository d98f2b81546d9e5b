"""Demonstrators that drive some of the trainer's envs: their transitions are prior data.

RLPD (Ball et al. 2023, "Efficient Online RL with Offline Data") feeds an off-policy
learner data that already reaches the goal, with no cloning loss: every batch of B
transitions holds a fixed share rho from the demonstrations and the rest from the
agent's own replay,

    batch = sample(D_demo, rho B)  u  sample(D_online, (1 - rho) B)

and the critic learns the value of both by the same TD target, so the actor follows Q
wherever Q is higher than the demonstrator's choice (not bounded by it, as a clone is).
Here the demonstrator is the evaluation's own DWA planner, driving ``demo_envs`` of the
vectorised envs on the same tasks, states and reward: its data are labelled exactly as
the agent's are, and the rest of the trainer need not know who drove.
"""

from __future__ import annotations

import numpy as np

from services.planner.local import LocalPlanner, make_local_planner
from services.task.vector import FastVecNav

DEMONSTRATORS = ("heuristic", "dwa")  # train.TrainConfig.demonstrator


class PlannerDemo:
    """A local planner (``dwa`` or ``teb``, the evaluation's parameters) for each env it drives.

    Call with the env, its current states and the envs to drive; it returns the twists
    it commands there, (len(idx), 3) [m/s, m/s, rad/s] within the robot's limits (the
    trainer makes them actions: :func:`services.policy.train.twist_action`). A planner
    keeps state (DWA's mover tracker), so :meth:`reset` must be called for an env whose
    episode ended; the trainer does so for every finished episode.
    """

    def __init__(self, name: str, robot, n: int):
        self.name, self.robot = name, robot
        self.planners: list[LocalPlanner] = [make_local_planner(name, robot) for _ in range(n)]

    def reset(self, i: int) -> None:
        self.planners[i].reset()

    def __call__(self, env: FastVecNav, obs: np.ndarray, idx: np.ndarray) -> np.ndarray:
        twists = [self.planners[i].act(env.local_context(int(i), obs[i])) for i in idx]
        return np.asarray(twists, dtype=float).reshape(len(idx), 3)
