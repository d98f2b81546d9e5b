"""Behaviour cloning of the DWA baseline into the SAC actor: an initialisation for SAC.

SAC from scratch on this 2-core machine plateaus far below the target (see the README):
its warm-up demonstrator drives straight at the goal and knows nothing about obstacles.
DWA does (80-94 % success on S1/S2 in the closed loop), so its decisions are a better
start. Data: DWA drives A*-waypoint routes on procedural layouts (never S1-S3), through
the same loop as the evaluation (:func:`services.evaluate.run_trial`, fast backend),
and every control step yields the policy's 41-value state s and DWA's twist over the
limits a in [-1, 1]^3. The actor is fitted by

    min_theta  E_(s, a) |tanh(m_theta(s)) - a|^2

(the deterministic action of the deployed policy), with the log-std left as it starts.
With a mode head (``--mode-head``, :class:`services.policy.networks.Actor`) the label's
motion mode k(a) (the fuzzy selector's, on DWA's twist) trains the logits and only that
mode's mean is regressed:

    min_theta  E_(s, a) |tanh(M[k] m_k(s)) - a|^2 + w_mode CE(l(s), k),   k = k(a),

so states where DWA turns in SM and states where it slides in OM no longer pull one
output towards their average. ``--signed-head`` splits each mode once more by the sign
of what it steers with (8 heads, :data:`experiments.imitation.variants.HEAD_SIGN`), so "left
round the pillar" and "right round it" do not average to "into it" either.
DAgger rounds (``--dagger``) then let the cloned policy drive, label the states it
visits with DWA's action for them, and refit on everything, which fixes the drift of a
pure clone into states the expert never visits. ``--expert teb`` learns from TEB instead:
the twist it sends is the one that best tracks its optimised band, a continuous optimum
rather than DWA's argmin over a sampled window.

With the state-only expert (``--expert-view sectors``, whose label is a function of the
48-value state) the last fit can also learn from states nobody drove: ``--augment K``
adds K perturbed copies of every state, labelled exactly offline, and ``--soft T``
replaces the hard labels by DWA's per-mode cost-weighted twists and soft mode targets
(:mod:`experiments.imitation.relabel`); ``--final-steps N`` sets that fit's length and
``--from-data FILE`` starts from a saved ``data.npz`` instead of driving.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from experiments.imitation.pool import ordered_map
from experiments.imitation.relabel import perturb, relabel, twist_heads
from experiments.imitation.variants import VariantActor
from services.common import atomic, recipe
from services.common.robot import ConfigError, default_robot
from services.evaluate import EvalConfig, make_method, run_trial
from services.fuzzy.controller import ModeSelector
from services.planner.astar import PlanningError
from services.planner.follower import LOOKAHEAD
from services.policy.networks import Actor, Policy
from services.sim.layouts import random_layout
from services.task.observation import OBS_DIM, TaskConfig, obs_dim

TRAIN_NOTE = "random procedural layouts only (S1, S2, S3 are held out for evaluation)"
EXPERTS = ("dwa", "teb")  # the local planners a clone can learn from


@dataclass(frozen=True)
class ImitateConfig:
    episodes: int = 120  # DWA routes to record
    dagger: int = 1  # DAgger rounds after the first fit
    dagger_episodes: int = 60  # routes the cloned policy drives per round
    dist_min: float = 3.0  # [m] straight-line start-goal distance of a route
    dist_max: float = 12.0
    lookahead: float = LOOKAHEAD  # [m] the evaluation's local goal distance along the A* path
    steps: int = 6000  # gradient steps per fit
    batch: int = 256
    lr: float = 3e-4
    hidden: int = 512
    seed: int = 0
    threads: int = 1
    workers: int = 1  # processes that drive routes (1: one random stream; any N > 1 gives the same data)
    velocity_in_state: bool = False  # the variant states of `swervenav train` (44 / 45 / 48 values)
    steer_in_state: bool = False
    shield: bool = False  # DAgger rounds: the clone drives through the SafetyShield, as `eval --shield` runs it
    min_dwell: float | None = None  # [s] the fuzzy controller's mode dwell in every rollout (None: its default)
    structure: float = 0.0  # share of route floors with an industrial structure (`swervenav train --structure`)
    expert_margin: float | None = None  # [m] the DWA expert's safety margin (None: dwa.yaml's 0.1)
    expert_view: str = "points"  # the DWA expert plans on the LiDAR points, or on the state's 36 sectors only
    expert: str = "dwa"  # the local planner that drives the first routes and labels every state: dwa or teb
    mode_head: bool = False  # the actor commits to one motion mode (networks.Actor's mode head)
    signed_head: bool = False  # ... and to one side of it: 8 heads, mode x sign (implies mode_head)
    mode_hidden: int = 0  # width of the mode logits' own 2-layer body (0: they share the means' body)
    residual: bool = False  # the actor learns the change from the measured twist (variants.VariantActor's residual mean)
    w_mode: float = 0.1  # weight of the mode head's cross-entropy against the twist MSE
    select: int = 1  # candidates after the last round: the chained actor + (select - 1) fresh fits on all the data
    val_routes: int = 40  # held-out procedural routes each candidate drives (no shield); the best is kept
    val_seed: int = 1_000_003  # their seed: other floors than the training routes', never S1-S3
    select_steps: int | None = None  # gradient steps of each fresh fit (None: ``steps``)
    select_anneal: bool = False  # fresh fits: cosine-decayed learning rate and EMA weights (``fit``)
    ema_decay: float = 0.999  # the EMA's decay per step when annealing
    augment: int = 0  # perturbed copies of every state, labelled offline by the state-only expert, for the last fit
    soft: float | None = None  # temperature of the state-only expert's soft labels for the last fit (None: hard)
    final_steps: int | None = None  # gradient steps of the last fit(s) on the relabelled data (None: ``steps``)
    data: str | None = None  # a saved data.npz to start from instead of DWA's routes (``--from-data``)

    def __post_init__(self) -> None:
        """Refuse an inconsistent config by name, from the CLI or from code (a ValueError)."""
        if self.expert not in EXPERTS:
            raise ValueError(f"--expert must be one of {', '.join(EXPERTS)}, got {self.expert!r}")
        if self.expert_view not in ("points", "sectors"):
            raise ValueError(f"--expert-view must be points or sectors, got {self.expert_view!r}")
        if self.expert != "dwa" and (self.expert_view != "points" or self.expert_margin is not None):
            raise ValueError("--expert-view and --expert-margin shape the DWA expert: they need --expert dwa")
        if self.augment < 0:
            raise ValueError(f"--augment must be >= 0, got {self.augment}")
        if self.soft is not None and not (np.isfinite(self.soft) and self.soft > 0):
            raise ValueError(f"--soft must be a finite temperature > 0, got {self.soft}")
        if self.relabels and not (self.expert_view == "sectors" and self.velocity_in_state):
            raise ValueError("--augment and --soft label states offline: they need the state-only expert "
                             "(--expert-view sectors) and the twist in the state (--velocity-in-state)")
        if self.mode_hidden < 0 or (self.mode_hidden and not self.heads):
            raise ValueError("--mode-hidden H (>= 0) gives the mode logits their own body: it needs --mode-head")
        if self.residual and not self.velocity_in_state:
            raise ValueError("--residual starts from the measured twist in the state: it needs --velocity-in-state")
        if self.soft is not None and not self.heads:
            raise ValueError("--soft gives a target per motion mode: it needs --mode-head")
        if self.final_steps is not None and (self.final_steps < 1 or not self.relabels):
            raise ValueError("--final-steps sets the length of the relabelled last fit: >= 1, with --augment or --soft")
        if self.expert_margin is not None and not (self.expert_margin >= 0 and np.isfinite(self.expert_margin)):
            raise ValueError(f"--expert-margin must be a finite value >= 0, got {self.expert_margin}")
        if self.select_steps is not None and self.select_steps < 1:
            raise ValueError(f"--select-steps must be >= 1, got {self.select_steps}")
        if (self.select_steps is not None or self.select_anneal) and self.select < 2:
            raise ValueError("--select-steps and --select-anneal shape the fresh fits of --select K: K must be >= 2")
        if self.select < 1 or self.val_routes < 1:
            raise ValueError(f"--select and --val-routes must be >= 1, got {self.select} and {self.val_routes}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.min_dwell is not None and not self.min_dwell >= 0:
            raise ValueError(f"--min-dwell must be >= 0, got {self.min_dwell}")
        if not 0.0 <= self.structure <= 1.0:
            raise ValueError(f"--structure must be a share in [0, 1], got {self.structure}")

    @property
    def heads(self) -> int:
        """The actor's mode heads: 0 (plain), 4 (per mode) or 8 (per mode and sign)."""
        return 8 if self.signed_head else 4 if self.mode_head else 0

    @property
    def relabels(self) -> bool:
        """The last fit learns from the state-only expert's offline labels (``augment`` / ``soft``)."""
        return self.augment > 0 or self.soft is not None

    def state(self) -> TaskConfig:
        return TaskConfig(velocity_in_state=self.velocity_in_state, steer_in_state=self.steer_in_state)


def collect(cfg: ImitateConfig, episodes: int, rng: np.random.Generator, policy=None,
            progress: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """States and DWA actions of ``episodes`` routes; ``policy`` drives if given (DAgger), DWA labels.

    In one process (``cfg.workers`` 1) the routes are drawn from ``rng`` itself, one after
    the other (the shipped policy's clone was made so). In several, each route is drawn
    from its own seed, taken from ``rng`` in order, and the routes come back in order, so
    the data do not depend on how many processes there are (but differ from one
    process's). A floor whose start and goal A* cannot join is skipped for the next.
    """
    obs, act, ok, done = [], [], 0, 0
    policy = None if policy is None else str(policy)
    bar = tqdm(total=episodes, desc="clone drives" if policy else f"{cfg.expert.upper()} drives", unit="route",
               disable=not progress, dynamic_ncols=True, leave=False)
    with ordered_map(cfg.workers) as run_map:
        while done < episodes:
            if cfg.workers <= 1:
                routes = [_route((cfg, rng, policy))]  # one stream, route after route
            else:
                seeds = [int(rng.integers(2**62)) for _ in range(episodes - done)]
                routes = run_map(_route, [(cfg, seed, policy) for seed in seeds])
            for route in routes:
                if route is None:  # the flood fill let a door pass that A*'s inflated grid does not
                    continue
                o, a, success = route
                done += 1
                ok += success
                obs += o
                act += a
                bar.update(1)
                bar.set_postfix(success=f"{ok / done:.2f}")
    bar.close()
    return np.asarray(obs, np.float32).reshape(-1, _state_len(cfg)), np.asarray(act, np.float32).reshape(-1, 3), \
        ok / max(episodes, 1)


def _route(job: tuple) -> tuple[list, list, bool] | None:
    """One route: (states, DWA actions, reached), or None when A* cannot plan it."""
    cfg, seed, policy = job  # seed: an int, or the Generator to draw from
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    robot = default_robot()
    ecfg = EvalConfig(backend="fast", lookahead=cfg.lookahead, shield=cfg.shield, min_dwell=cfg.min_dwell,
                      dwa_margin=cfg.expert_margin, dwa_view=cfg.expert_view, dock_time=0.0, stop_time=0.0,  # a route ends on arrival
                      movers=False)  # the shipped clone's labels predate DWA's mover tracker (`make policy`)
    scn = random_layout(rng, robot, n_tasks=1, dist_range=(cfg.dist_min, cfg.dist_max), structure=cfg.structure)
    pairs = Pairs(None if policy is None else make_method(cfg.expert, robot, ecfg)[0], robot.limits)
    try:
        if policy is None:
            trial = run_trial(scn, 0, cfg.expert, ecfg, seed=int(rng.integers(2**31)), robot=robot, recorder=pairs,
                              state=cfg.state())
        else:  # the clone drives; the expert says what it would have done in each visited state
            trial = run_trial(scn, 0, "proposed", _with_policy(ecfg, policy), seed=int(rng.integers(2**31)),
                              robot=robot, recorder=pairs, state=cfg.state())
    except PlanningError:
        return None
    return [np.asarray(o, np.float32) for o, _ in pairs.pairs], [np.clip(a, -1.0, 1.0) for _, a in pairs.pairs], \
        bool(trial.success)


class Pairs:
    """A rollout's recorder: (state, label) of every navigation step, the label being the
    driver's own action, or with an ``expert`` (a local planner that sees the same context
    but does not drive: DAgger's) what the expert would have done, over the ``limits``."""

    def __init__(self, expert=None, limits: np.ndarray | None = None):
        self.expert, self.limits = expert, limits
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []
        if expert is not None:
            expert.reset()

    def __call__(self, obs: np.ndarray, action: np.ndarray, ctx) -> None:
        if self.expert is None:
            self.pairs.append((obs, action))
        else:
            self.pairs.append((obs, np.asarray(self.expert.act(ctx), dtype=float) / self.limits))


def _state_len(cfg: ImitateConfig) -> int:
    return obs_dim(cfg.state())


def _with_policy(ecfg: EvalConfig, policy) -> EvalConfig:
    """``ecfg`` with ``policy`` driving as the registered ``variant`` driver (any actor shape)."""
    return replace(ecfg, policy=str(policy), driver="variant")


def make_actor(n_obs: int, cfg: ImitateConfig) -> Actor:
    """The untrained actor ``cfg`` asks for: the product's (plain, mode head) or a variant."""
    if cfg.signed_head or cfg.residual or cfg.mode_hidden:
        return VariantActor(n_obs, 3, cfg.hidden, modes=cfg.heads, residual=OBS_DIM if cfg.residual else None,
                            mode_hidden=cfg.mode_hidden)
    return Actor(n_obs, 3, cfg.hidden, modes=cfg.heads)


def label_modes(act: np.ndarray, heads: int = 4) -> np.ndarray:
    """(N,) head of each action (over the limits): the motion mode the fuzzy selector picks
    for it, or for a signed (8) head that mode and the sign of its steering component."""
    robot = default_robot()
    return twist_heads(ModeSelector(robot), np.asarray(act, dtype=float) * robot.limits, heads)


def bc_loss(actor, o, a, k=None, w_mode: float = 0.1):
    """The BC loss of one minibatch; with a mode head, the label mode ``k`` picks the mean."""
    if not actor.modes:
        return ((torch.tanh(actor(o)[0]) - a) ** 2).mean()
    means, logits = actor.heads(o)
    mean = means.gather(1, k[:, None, None].expand(-1, 1, means.shape[-1])).squeeze(1)
    return ((torch.tanh(mean) - a) ** 2).mean() + w_mode * F.cross_entropy(logits, k)


def soft_bc_loss(actor, o, p, m, w_mode: float = 0.1):
    """The soft-label loss of one minibatch (mode head): every mode's mean against its target,
    weighted by the mode's probability, and the logits against those probabilities,

        sum_k p_k |tanh(M_k m_k(s)) - m*_k|^2 / 3 + w_mode CE(l(s), p).
    """
    means, logits = actor.heads(o)  # masked already: M_k m_k(s)
    mse = (p * ((torch.tanh(means) - m) ** 2).sum(-1)).sum(-1).mean() / 3
    return mse - w_mode * (p * F.log_softmax(logits, -1)).sum(-1).mean()


def fit(actor, obs: np.ndarray, act: np.ndarray, cfg: ImitateConfig, gen, steps: int | None = None,
        anneal: bool = False, soft: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """``steps`` (default ``cfg.steps``) Adam steps of the BC loss on minibatches; the final loss.

    ``soft`` = (head probabilities (N, H), per-head targets (N, H, 3)) fits a mode head
    with :func:`soft_bc_loss` instead of the hard labels ``act``.

    ``anneal``: the learning rate decays on a cosine from ``cfg.lr`` to 0,

        lr_i = lr / 2 (1 + cos(pi i / N)),

    and the actor ends with the exponential moving average of its weights,
    theta_ema <- d theta_ema + (1 - d) theta (d = ``cfg.ema_decay``), instead of the last
    step's: a constant-rate fit stops wherever its last minibatches left it, and such
    fits of one recipe spread from 27 to 43 of the 90 S1-S3 tasks (see the README).
    """
    steps = cfg.steps if steps is None else steps
    o, a = torch.as_tensor(obs), torch.as_tensor(act)
    if soft is not None and not actor.modes:
        raise ValueError("soft labels are per motion mode: they need a mode head (--mode-head)")
    p_soft, m_soft = (torch.as_tensor(x) for x in soft) if soft is not None else (None, None)
    if p_soft is not None and p_soft.shape[-1] != actor.modes:
        raise ValueError(f"soft labels for {p_soft.shape[-1]} heads do not fit a {actor.modes}-head actor")
    k = torch.as_tensor(label_modes(act, actor.modes)) if actor.modes and soft is None else None

    def loss_of(idx):
        if p_soft is not None:
            return soft_bc_loss(actor, o[idx], p_soft[idx], m_soft[idx], cfg.w_mode)
        return bc_loss(actor, o[idx], a[idx], None if k is None else k[idx], cfg.w_mode)

    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    ema = copy.deepcopy(actor) if anneal else None
    loss = torch.tensor(0.0)
    for i in range(steps):
        if anneal:
            for group in opt.param_groups:
                group["lr"] = cfg.lr * 0.5 * (1.0 + math.cos(math.pi * i / steps))
        idx = torch.randint(0, len(o), (cfg.batch,), generator=gen)
        loss = loss_of(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if ema is not None:
            with torch.no_grad():
                for pe, p in zip(ema.parameters(), actor.parameters()):
                    pe.lerp_(p, 1.0 - cfg.ema_decay)
    if ema is not None:
        actor.load_state_dict(ema.state_dict())
        with torch.no_grad():  # the loss the saved (averaged) weights have on the last minibatch
            loss = loss_of(idx)
    return float(loss.detach())


def run(cfg: ImitateConfig, out: Path, progress: bool = True, save_data: bool = False) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log = []
    n_obs = obs_dim(cfg.state())
    if cfg.data is not None:
        obs, act = load_data(cfg.data, n_obs)
        log.append({"round": 0, "driver": "data", "data": str(cfg.data), "samples": len(obs)})
        _say(progress, f"data: {len(obs)} samples from {cfg.data}")
    else:
        obs, act, sr = collect(cfg, cfg.episodes, rng, progress=progress)
        log.append({"round": 0, "driver": cfg.expert, "episodes": cfg.episodes, "samples": len(obs), "success": sr})
        _say(progress, f"{cfg.expert.upper()}: {cfg.episodes} routes, {len(obs)} samples, success {100 * sr:.0f} %")
    actor = make_actor(n_obs, cfg)
    meta = {"obs_dim": n_obs, "act_dim": 3, "hidden": cfg.hidden, **actor.shape_meta(), "action_mode": "hierarchical",
            "velocity_in_state": cfg.velocity_in_state, "steer_in_state": cfg.steer_in_state,
            "shield": cfg.shield, "min_dwell": cfg.min_dwell, "expert_margin": cfg.expert_margin,
            "expert_view": cfg.expert_view, "expert": cfg.expert,
            "trained_by": f"behaviour cloning of {cfg.expert.upper()} + DAgger (experiments/imitation/imitate.py)"}
    loss = math.nan
    if cfg.dagger or not cfg.relabels:  # with neither DAgger nor the plain data to fit, the last fit is all
        loss = fit(actor, obs, act, cfg, gen)
        _say(progress, f"fit 0: loss {loss:.4f}")
    for k in range(1, cfg.dagger + 1):
        Policy(actor, meta).save(out)
        o2, a2, sr = collect(cfg, cfg.dagger_episodes, rng, policy=out, progress=progress)
        obs, act = np.concatenate([obs, o2]), np.concatenate([act, a2])
        log.append({"round": k, "driver": "clone", "episodes": cfg.dagger_episodes, "samples": len(o2),
                    "success": sr})
        _say(progress, f"DAgger {k}: the clone reached {100 * sr:.0f} % of {cfg.dagger_episodes} routes; "
                       f"{len(obs)} samples")
        loss = fit(actor, obs, act, cfg, gen)
        _say(progress, f"fit {k}: loss {loss:.4f}")
    meta = {**meta, "samples": int(len(obs))}
    if save_data:
        np.savez_compressed(out / "data.npz", obs=obs, act=act)
    fit_obs, fit_act, soft = obs, act, None
    if cfg.relabels:
        t1 = time.monotonic()
        fit_obs, fit_act, soft = expand(cfg, obs, act, rng, progress)
        log.append({"round": "relabel", "copies": cfg.augment, "soft": cfg.soft, "samples": len(fit_obs),
                    "wall_s": time.monotonic() - t1})
        _say(progress, f"relabelled: {len(fit_obs)} states ({cfg.augment} copies each, "
                       f"{'soft labels, T = %g' % cfg.soft if soft is not None else 'hard labels'})")
        torch.manual_seed(cfg.seed)
        actor = make_actor(n_obs, cfg)
        loss = fit(actor, fit_obs, fit_act, cfg, gen, cfg.final_steps, soft=soft)
        _say(progress, f"last fit: loss {loss:.4f}")
        meta = {**meta, "samples": int(len(fit_obs)), "augment": cfg.augment, "soft": cfg.soft}
    selection = None
    if cfg.select > 1:
        actor, selection = select_fit(cfg, fit_obs, fit_act, actor, loss, meta, out, progress, soft)
        loss = selection["loss"]
    Policy(actor, meta).save(out)
    summary = {"config": asdict(cfg), "rounds": log, "final_loss": loss, "wall_s": time.monotonic() - t0,
               "train_scenarios": TRAIN_NOTE, **({"selection": selection} if selection else {})}
    atomic.write_text(out / "imitate.json", json.dumps(summary, indent=2))
    return summary


def load_data(path: str | Path, n_obs: int) -> tuple[np.ndarray, np.ndarray]:
    """(states, labels) of a ``--save-data`` file, checked against the state length ``n_obs``."""
    try:
        with np.load(path) as d:
            obs, act = np.asarray(d["obs"], np.float32), np.asarray(d["act"], np.float32)
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a data.npz of states and labels ({type(exc).__name__}: {exc})") from exc
    if obs.ndim != 2 or obs.shape[1] != n_obs or act.shape != (len(obs), 3):
        raise ValueError(f"{path}: states {obs.shape} and labels {act.shape} do not fit a {n_obs}-value state "
                         "(pass the --velocity-in-state / --steer-in-state it was recorded with)")
    if not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise ValueError(f"{path}: states or labels are not finite")
    return obs, act


def expand(cfg: ImitateConfig, obs: np.ndarray, act: np.ndarray, rng: np.random.Generator,
           progress: bool = False) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """The last fit's data: the states and ``cfg.augment`` perturbed copies of each, labelled
    by the state-only expert (the recorded labels for the recorded states when hard), and the
    soft targets (probabilities, per-mode means) when ``cfg.soft`` is set."""
    copies = [perturb(obs, rng) for _ in range(cfg.augment)]
    if cfg.soft is None:  # only the copies need labels: the recorded ones are the expert's already
        labels = relabel(np.concatenate(copies), cfg.expert_margin, None, cfg.workers, progress)
        return np.concatenate([obs, *copies]), np.concatenate([act, labels.hard]), None
    every = np.concatenate([obs, *copies])
    labels = relabel(every, cfg.expert_margin, cfg.soft, cfg.workers, progress, cfg.heads)  # soft: a mode head
    return every, labels.hard, (labels.probs, labels.means)


def select_fit(cfg: ImitateConfig, obs: np.ndarray, act: np.ndarray, chained, chained_loss: float, meta: dict,
               out: Path, progress: bool = False, soft: tuple[np.ndarray, np.ndarray] | None = None):
    """The chained actor or one of ``cfg.select - 1`` fresh fits, whichever reaches most validation routes.

    Fits of one recipe on the same data spread widely in closed loop (mode head, three
    seeds: 43 / 43 / 27 of the 90 S1-S3 tasks), and success on held-out procedural routes
    ranks them about as S1-S3 do, so the choice never looks at the evaluation. Returns
    (actor, {"candidates": [...], "chosen": name, "loss": its final fit loss}).
    """
    candidates = [("last fit, seed %d" % cfg.seed if cfg.relabels else "chained", chained, chained_loss)]
    steps = cfg.select_steps or (cfg.final_steps if cfg.relabels else None)
    for j in range(1, cfg.select):
        torch.manual_seed(cfg.seed + j)
        fresh = make_actor(chained.body[0].in_features, cfg)
        loss = fit(fresh, obs, act, cfg, torch.Generator().manual_seed(cfg.seed + j), steps,
                   cfg.select_anneal, soft)
        candidates.append((f"fresh fit, seed {cfg.seed + j}", fresh, loss))
        _say(progress, f"fresh fit {j}: loss {loss:.4f}")
    where, vcfg = out / "candidate", replace(cfg, shield=False)
    rows, best = [], None
    for name, actor, loss in candidates:
        Policy(actor, meta).save(where)
        sr = collect(vcfg, cfg.val_routes, np.random.default_rng(cfg.val_seed), policy=where, progress=progress)[2]
        rows.append({"candidate": name, "validation_success": sr, "fit_loss": loss})
        _say(progress, f"{name}: reached {100 * sr:.0f} % of {cfg.val_routes} validation routes")
        if best is None or sr > best[0]:
            best = (sr, actor, name, loss)
    shutil.rmtree(where)
    return best[1], {"candidates": rows, "chosen": best[2], "loss": best[3]}


def _say(enabled: bool, text: str) -> None:
    if enabled:
        print(text, flush=True)


def main(argv: list[str] | None = None) -> int:
    d = ImitateConfig()
    # every option's default is "not given": a given option overrides the recipe file's value
    p = argparse.ArgumentParser(prog="python -m experiments.imitation clone", description=__doc__.splitlines()[0],
                                argument_default=argparse.SUPPRESS)
    p.add_argument("--config", metavar="FILE",
                   help="a recipe: ImitateConfig's fields in YAML (e.g. services/policy/recipes/clone.yaml, the "
                        "shipped clone's); the options below override its values, unknown keys are refused")
    p.add_argument("--out", required=True, help="policy directory to write")
    p.add_argument("--episodes", type=int, help=f"expert routes to record (default {d.episodes})")
    p.add_argument("--dagger", type=int, help=f"DAgger rounds (default {d.dagger})")
    p.add_argument("--dagger-episodes", type=int, help=f"routes the clone drives per round (default {d.dagger_episodes})")
    p.add_argument("--steps", type=int, help=f"gradient steps per fit (default {d.steps})")
    p.add_argument("--seed", type=int, help=f"seed of everything (default {d.seed})")
    p.add_argument("--velocity-in-state", action="store_true", help="variant state: + the measured body twist")
    p.add_argument("--steer-in-state", action="store_true", help="variant state: + the measured wheel angles")
    p.add_argument("--shield", action="store_true",
                   help="DAgger rounds: the clone drives through the safety shield (as `eval --shield`)")
    p.add_argument("--min-dwell", type=float, metavar="S",
                   help="[s] the fuzzy controller's mode dwell in every rollout (as `eval --min-dwell`)")
    p.add_argument("--structure", type=float, metavar="P",
                   help="share of floors with an industrial structure (as `swervenav train --structure`)")
    p.add_argument("--workers", type=int, help="processes that drive routes (1: routes from one random stream; any N > 1: the same data as each other)")
    p.add_argument("--expert-margin", type=float, metavar="M",
                   help="[m] the DWA expert's least footprint clearance (default: dwa.yaml's, 0.1)")
    p.add_argument("--expert", choices=EXPERTS,
                   help="the local planner that drives the first routes and labels every state (default dwa; "
                        "teb: its band's tracked twist, a continuous optimum instead of DWA's argmin over samples)")
    p.add_argument("--expert-view", choices=("points", "sectors"),
                   help="the DWA expert plans on the LiDAR points (default) or only on the state's 36 sector "
                        "clearances, so that its labels are a function of the state (services.planner.local.SectorView)")
    p.add_argument("--mode-hidden", type=int, metavar="H",
                   help="the mode logits get their own 2 x H ReLU body instead of sharing the means' "
                        "(needs --mode-head; 0: shared)")
    p.add_argument("--residual", action="store_true",
                   help="the actor learns the change from the measured body twist, tanh(f(s) + atanh(v)) "
                        "(needs --velocity-in-state; variants.VariantActor)")
    p.add_argument("--mode-head", action="store_true",
                   help="the actor commits to one motion mode: a mean per mode and mode logits (networks.Actor)")
    p.add_argument("--signed-head", action="store_true",
                   help="a mode head whose heads are split by side as well: 8, mode x sign of its steering "
                        "component (implies --mode-head; variants.VariantActor)")
    p.add_argument("--select", type=int, metavar="K",
                   help="after the last round keep the best of the chained actor and K-1 fresh fits on "
                        f"--val-routes held-out procedural routes (default {d.select}: the chained actor)")
    p.add_argument("--val-routes", type=int, help=f"held-out routes each candidate drives (default {d.val_routes})")
    p.add_argument("--select-steps", type=int, metavar="N",
                   help="gradient steps of each fresh fit of --select (default: --steps)")
    p.add_argument("--select-anneal", action="store_true",
                   help="fresh fits of --select: cosine-decayed learning rate and EMA weights")
    p.add_argument("--save-data", action="store_true", help="also write the states and labels to DIR/data.npz")
    p.add_argument("--from-data", metavar="FILE",
                   help="start from a --save-data file's states and labels instead of driving DWA's routes")
    p.add_argument("--augment", type=int, metavar="K",
                   help="last fit: K perturbed copies of every state, labelled offline by the state-only expert "
                        "(needs --expert-view sectors --velocity-in-state)")
    p.add_argument("--soft", type=float, metavar="T",
                   help="last fit: the state-only expert's soft labels at temperature T (per-mode cost-weighted "
                        "twists, soft mode targets; needs --mode-head too; experiments/imitation/relabel.py)")
    p.add_argument("--final-steps", type=int, metavar="N",
                   help="gradient steps of the last fit on the relabelled data (default: --steps)")
    given = vars(p.parse_args(argv))
    out, save_data, config = Path(given.pop("out")), given.pop("save_data", False), given.pop("config", None)
    if "from_data" in given:
        given["data"] = given.pop("from_data")
        if not Path(given["data"]).is_file():
            p.error(f"--from-data: no such file {given['data']}")
    if given.get("signed_head"):
        given["mode_head"] = True  # a signed head is a mode head
    try:  # the config checks every option together; its messages name the flags
        cfg = recipe.from_mapping(ImitateConfig, {**(recipe.read_mapping(config) if config else {}), **given},
                                  config or "the options")
    except (ConfigError, ValueError) as exc:
        p.error(str(exc))
    try:
        run(cfg, out, save_data=save_data)
    except ValueError as exc:  # a bad --from-data file
        print(f"imitate: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
