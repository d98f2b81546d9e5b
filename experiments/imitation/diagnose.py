"""Which half of a mode-head clone fails: drive it with one half swapped for its expert's.

A mode-head policy (:mod:`services.policy.networks`) makes two choices each step: a
motion mode k* = argmax_k l_k(s), and a twist for it, tanh(M_k* m_k*(s)). Its expert,
the state-only DWA (:func:`experiments.imitation.relabel.expert`), sees the same state and
scores every sample of its window, so either choice can be taken from the expert
instead (``python -m experiments.imitation eval --driver D``):

=================== ===================================================== ================
driver              mode                                                   twist
=================== ===================================================== ================
``policy``          the policy's                                           the policy's
``expert``          DWA's hard choice (its best sample)                    that sample
``soft-expert``     argmin_k J*_k, the best mode                           m*_k (soft target)
``expert-mode``     the mode of DWA's best sample                          the policy's m_k
``clone-mode-best`` the policy's k*                                        best sample in k*
``clone-mode-soft`` the policy's k*                                        m*_k* (soft target)
=================== ===================================================== ================

with J*_k and m*_k the soft labels' per-mode best cost and cost-weighted mean twist at
temperature T (:func:`experiments.imitation.relabel.mode_targets`, what ``clone --soft T``
fits). Where a driver needs a sample of a mode that has none admissible, DWA's own
choice drives that step. None of this is the method: it tells which part of the
learned policy to work on.
"""

from __future__ import annotations

import numpy as np
import torch

from experiments.imitation.relabel import expert, mode_targets, twist_heads
from experiments.imitation.variants import load_policy
from services.evaluate import PolicyPlanner, register_driver
from services.fuzzy.controller import ModeSelector
from services.planner.local import LocalContext
from services.planner.shield import shield_wanted
from services.policy.networks import PolicyError

DRIVERS = ("policy", "expert", "soft-expert", "expert-mode", "clone-mode-best", "clone-mode-soft")
TEMPERATURE = 0.03  # the soft labels' T that `make policy`'s relabelling uses


class SplitDriver(PolicyPlanner):
    """A mode-head policy with its mode or its twist taken from the state-only DWA."""

    def __init__(self, directory, driver: str, robot, margin: float | None = None,
                 temperature: float = TEMPERATURE) -> None:
        if driver not in DRIVERS:
            raise ValueError(f"unknown driver {driver!r} (known: {', '.join(DRIVERS)})")
        if not (np.isfinite(temperature) and temperature > 0):
            raise ValueError(f"the temperature must be finite and > 0, got {temperature}")
        super().__init__(load_policy(directory))  # a signed (8) head too
        if not self.policy.actor.modes:
            raise PolicyError(f"{directory}: driver {driver!r} needs a mode-head policy (clone --mode-head)")
        self.driver, self.temperature = driver, float(temperature)
        self.robot = robot
        self.expert = expert(margin)  # None: dwa.yaml's margin, the sector clone's expert
        self.selector = ModeSelector(robot)

    def reset(self) -> None:
        self.expert.reset()

    def heads(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """The policy's per-head twists tanh(M_k m_k(s)) (heads, 3) and its head k*."""
        with torch.no_grad():
            means, logits = self.policy.actor.heads(torch.as_tensor(np.asarray(obs, np.float32))[None])
        return np.tanh(means[0].numpy()), int(logits[0].argmax())

    def act(self, ctx: LocalContext) -> np.ndarray:
        if self.driver == "policy":
            return self.policy.act(ctx.obs)
        limits = self.robot.limits
        hard = np.asarray(self.expert.act(ctx), dtype=float) / limits  # fills the expert's DWA.last
        if self.driver == "expert":
            return hard
        n_heads = self.policy.actor.modes
        twists, k_policy = self.heads(ctx.obs)
        if self.driver == "expert-mode":
            return twists[int(twist_heads(self.selector, (hard * limits)[None], n_heads)[0])]
        last = self.expert.inner.last
        ok = last["admissible"]
        if not ok.any():
            return hard
        if self.driver == "clone-mode-best":
            mine = ok & (twist_heads(self.selector, last["samples"], n_heads) == k_policy)
            if not mine.any():
                return hard
            return last["samples"][int(np.argmin(np.where(mine, last["cost"], np.inf)))] / limits
        best, _, targets = mode_targets(last, self.selector, limits, self.temperature, n_heads)
        k = int(np.argmin(best)) if self.driver == "soft-expert" else k_policy
        if not np.isfinite(best[k]):
            return hard
        return targets[k].astype(float)


def _split(driver: str):
    """The evaluation's factory of ``driver`` (EvalConfig.driver): the policy in ``cfg.policy``,
    its expert keeping ``cfg.dwa_margin``."""
    def factory(cfg, robot) -> SplitDriver:
        if shield_wanted(cfg.shield):
            raise ValueError("a diagnostic driver runs without the shield")
        return SplitDriver(cfg.policy, driver, robot, cfg.dwa_margin)
    return factory


for _name in DRIVERS[1:]:  # "policy" is the evaluation's own
    register_driver(_name, _split(_name))
