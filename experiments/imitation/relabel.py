"""Labels from an expert that sees only the state: relabelling, perturbed copies, soft labels.

The state-only DWA (``clone --expert-view sectors``, :class:`services.planner.local.SectorView`
around DWA with its mover prediction off) decides from the 48-value state alone: the 36
sectors, the goal and the measured twist. So any state, recorded or made up, can be
labelled offline, as many as wanted (``clone --augment K --soft T``):

- :func:`perturb`: copies of recorded states with Gaussian noise (in the state's
  normalised units) on the sectors, the goal distance and bearing and the measured
  twist, clipped to the state's bounds; the IMU and wheel angles are kept;
- :func:`relabel` with ``temperature=None``: DWA's twist for each state, over the limits
  (the label the closed loop records; 99.95 % of 2,000 recorded states get it back);
- :func:`relabel` with a temperature T: soft labels. DWA scores every sample j of its
  window with a cost J_j; for each motion mode k (the fuzzy selector's mode of each
  admissible sample) the target is the cost-weighted mean of that mode's samples and
  the mode's probability is a soft-min over the modes' best costs (each target masked to
  what its mode drives),

      m*_k = sum_j w_j a_j / sum_j w_j,   w_j = exp(-(J_j - J*_k) / T),   J*_k = min_(j in k) J_j,
      p_k  = exp(-(J*_k - J*) / T) / sum_l exp(-(J*_l - J*) / T),        J* = min_k J*_k,

  so every mode's head gets a target in every state, not only the mode DWA picked, and
  near-ties between modes (DWA's OM, SM and RM are often close) become shared mass
  instead of a coin flip. The mode head fits them with
  sum_k p_k |tanh(M_k m_k(s)) - m*_k|^2 / 3 + w_mode CE(l(s), p)
  (:func:`experiments.imitation.imitate.soft_bc_loss`). Where no sample is admissible, the
  hard label and its mode stand in.

With ``heads`` = 8 (a signed mode head, :data:`experiments.imitation.variants.HEAD_SIGN`) each
mode's samples are split once more by the sign of what the mode steers with (SM and RM
by wz, OM and LM by vy), so "round the pillar on the left" and "on the right" each get
their own target and probability instead of one cost-weighted mean between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from experiments.imitation.pool import ordered_map
from experiments.imitation.variants import head_masks, head_of
from services.common.robot import default_robot
from services.fuzzy.controller import ModeSelector
from services.planner.local import LocalContext, SectorView, make_local_planner
from services.sim.lidar import N_SECTORS
from services.task.observation import OBS_DIM, TaskConfig

# [-] noise of perturbed copies, in the state's normalised units (session 13's choice)
SIGMA_SECTORS, SIGMA_DIST, SIGMA_BEARING, SIGMA_TWIST = 0.03, 0.01, 0.03, 0.05
CHUNK = 2000  # states per labelling job


@dataclass(frozen=True)
class Labels:
    """Labels of N states: ``hard`` (N, 3) over the limits; with a temperature also the
    soft targets ``means`` (N, 4, 3) and mode probabilities ``probs`` (N, 4)."""

    hard: np.ndarray
    probs: np.ndarray | None = None  # (N, heads): 4, or 8 for a signed head
    means: np.ndarray | None = None


def _layout(n: int) -> None:
    if n < OBS_DIM + 3:
        raise ValueError(f"state-only labels need the measured twist in the state (velocity_in_state: "
                         f"{OBS_DIM + 3} or more values), got {n}")


def perturb(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Copies of states (N, >=44) with Gaussian noise on the sectors, goal and twist, in bounds."""
    obs = np.asarray(obs, dtype=np.float32)
    _layout(obs.shape[1])
    o = obs.copy()
    n = len(o)
    o[:, :N_SECTORS] = np.clip(o[:, :N_SECTORS] + rng.normal(0, SIGMA_SECTORS, (n, N_SECTORS)), 0.0, 1.0)
    o[:, 36] = np.clip(o[:, 36] + rng.normal(0, SIGMA_DIST, n), 0.0, 1.0)
    o[:, 37] = (o[:, 37] + rng.normal(0, SIGMA_BEARING, n) + 1.0) % 2.0 - 1.0  # a bearing wraps at +-pi
    o[:, 41:44] = np.clip(o[:, 41:44] + rng.normal(0, SIGMA_TWIST, (n, 3)), -1.0, 1.0)
    return o.astype(np.float32)


def expert(margin: float | None = None):
    """The state-only DWA expert: :class:`SectorView` around DWA without the mover tracker."""
    robot = default_robot()
    kw = {} if margin is None else {"safety_margin": float(margin)}
    return SectorView(make_local_planner("dwa", robot, predict_movers=False, **kw), robot)


def state_context(o: np.ndarray, robot, task):
    """The :class:`LocalContext` a state holds: goal from distance and bearing, the twist."""
    d, b = float(o[36]) * task.goal_scale, float(o[37]) * math.pi
    return LocalContext(np.array([d * math.cos(b), d * math.sin(b)]), o[41:44].astype(float) * robot.limits,
                        np.zeros((0, 2)), o, task.dt)


def twist_heads(selector, twists: np.ndarray, heads: int = 4) -> np.ndarray:
    """(N,) head of each twist (N, 3) [m/s, rad/s]: the fuzzy selector's mode, split by side
    for a signed (8) head (:func:`experiments.imitation.variants.head_of`)."""
    twists = np.asarray(twists, dtype=float)
    return head_of(twists, selector.select_batch(twists)[0], heads)


def label_chunk(job: tuple) -> Labels:
    """Labels of one chunk: ``job`` = (states (N, >=44), margin, temperature or None, heads)."""
    obs, margin, temperature, heads = job
    _layout(obs.shape[1])
    view = expert(margin)
    robot = view.robot
    selector, task = ModeSelector(robot), TaskConfig()
    n = len(obs)
    hard = np.empty((n, 3), np.float32)
    probs = np.zeros((n, heads), np.float32) if temperature is not None else None
    means = np.zeros((n, heads, 3), np.float32) if temperature is not None else None
    for i, o in enumerate(obs):
        view.reset()
        hard[i] = np.asarray(view.act(state_context(o, robot, task))) / robot.limits
        if temperature is None:
            continue
        last = view.inner.last
        if not last["admissible"].any():  # nothing admissible: DWA backs out with its hard label
            k = int(twist_heads(selector, (hard[i] * robot.limits)[None], heads)[0])
            probs[i, k], means[i, k] = 1.0, hard[i] * head_masks(heads)[k]
            continue
        probs[i], means[i] = mode_targets(last, selector, robot.limits, temperature, heads)[1:]
    return Labels(hard, probs, means)


def mode_targets(last: dict, selector, limits: np.ndarray, temperature: float, heads: int = 4
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per head (motion mode, or mode and sign for ``heads`` = 8), from one DWA step's scored
    window (``DWA.last``): the best cost J*_k (inf where head k has no admissible sample), the
    probabilities p_k and the targets m*_k over the limits (module docstring), masked to what
    head k's mode drives. Needs an admissible sample.
    """
    samples, cost, ok = last["samples"], last["cost"], last["admissible"]
    groups, masks = twist_heads(selector, samples, heads), head_masks(heads)
    best, means = np.full(heads, np.inf), np.zeros((heads, 3), np.float32)
    for k in range(heads):
        mine = ok & (groups == k)
        if mine.any():
            c = cost[mine]
            best[k] = c.min()
            w = np.exp(-(c - best[k]) / temperature)
            # masked to what mode k drives (the head's output there is 0): the selector's mode
            # of a driven twist is not always its own mode, (0.1, 0, -0.17) selects RM
            means[k] = (w[:, None] * samples[mine]).sum(axis=0) / w.sum() / limits * masks[k]
    e = np.where(np.isfinite(best), np.exp(-(best - best.min()) / temperature), 0.0)
    return best, (e / e.sum()).astype(np.float32), means


def relabel(obs: np.ndarray, margin: float | None = None, temperature: float | None = None, workers: int = 1,
            progress: bool = False, heads: int = 4) -> Labels:
    """Labels of every state (N, >=44) from the state-only expert, in ``workers`` processes;
    soft ones for a ``heads``-head actor (4: per mode, 8: per mode and sign)."""
    if temperature is not None and not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"the soft labels' temperature must be finite and > 0, got {temperature}")
    obs = np.asarray(obs, dtype=np.float32)
    _layout(obs.shape[1])
    jobs = [(obs[i:i + CHUNK], margin, temperature, heads) for i in range(0, len(obs), CHUNK)]
    parts: list[Labels] = []
    bar = tqdm(total=len(obs), desc="labelling", unit="state", disable=not progress, dynamic_ncols=True, leave=False)
    with ordered_map(workers) as run_map:
        for part in run_map(label_chunk, jobs):
            parts.append(part)
            bar.update(len(part.hard))
    bar.close()
    if not parts:
        return Labels(np.zeros((0, 3), np.float32), *((np.zeros((0, heads), np.float32),
                                                       np.zeros((0, heads, 3), np.float32))
                                                     if temperature is not None else (None, None)))
    hard = np.concatenate([p.hard for p in parts])
    if temperature is None:
        return Labels(hard)
    return Labels(hard, np.concatenate([p.probs for p in parts]), np.concatenate([p.means for p in parts]))
