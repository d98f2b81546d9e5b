"""Train the SAC navigation policy on procedural layouts (fast vectorised backend).

Reads top to bottom: settings, environment, agent, the loop, the artefacts.

Budget (documented trade): one SAC update at 2x512 / batch 128 costs ~20 ms on the
2-core reference machine, so the paper's one update per env step over 200k steps is
over an hour. We run ``envs`` episodes in parallel on the numpy backend (~0.3 ms per
env step) and do ``updates_per_step`` gradient updates per vectorised step, i.e. an
update-to-data ratio of updates_per_step / envs (default 1/4): the replay buffer fills
4x faster than with one env while every update still sees fresh data, which
converges in far less wall time than UTD 1 (see the README's training section).

S1, S2 and S3 are evaluation-only: training draws every episode from a pool of
:func:`services.sim.layouts.random_layout` floors (``train_scenarios`` in the saved
config says so).

Artefacts in ``--out``: ``config.json``, ``metrics.csv`` (one row per episode),
``tb/`` (TensorBoard), ``checkpoint.pt`` (everything, for ``--resume``),
``policy.pt`` + ``policy.json`` (the deployable actor) and ``curves.png``.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import signal
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from services.common import atomic, recipe
from services.common import kinematics as kin
from services.common.args import SEED_MAX
from services.common.robot import ConfigError, default_robot
from services.fuzzy.controller import ControllerSettings, target_wheels_batch
from services.planner.follower import LOOKAHEAD
from services.policy.demo import DEMONSTRATORS, PlannerDemo
from services.policy.networks import MODES as N_MODES
from services.policy.networks import SIGMA_MIN, Policy, PolicyError, mode_clip_np, mode_cones
from services.policy.sac import SAC, FailureTrace, NStep, ReplayBuffer, SACConfig, soft_update
from services.sim.rosmap import load_site
from services.task.vector import FastVecNav, PoolConfig, layout_pool, site_pool
from services.task.observation import REWARDS, TaskConfig

METRIC_FIELDS = ("episode", "env_steps", "updates", "wall_s", "level", "demo", "route", "return", "success", "collision",
                 "length",
                 "drag", "jerk", "q", "alpha", "entropy", "mode_SM", "mode_OM", "mode_LM", "mode_RM",
                 "beta", "mode_entropy", "mode_agree")


@dataclass
class TrainConfig:
    mode: str = "hierarchical"  # hierarchical (SAC -> fuzzy) or pure (SAC -> 8 wheel commands)
    episodes: int = 2000  # episodes to train for
    seed: int = 0  # seed of everything
    envs: int = 8  # parallel episodes on the fast backend
    updates_per_step: int = 1  # gradient updates per vectorised env step (UTD = 1 / envs)
    learning_starts: int = 4000  # warm-up transitions (demonstrator) before learning
    max_steps: int = 100  # steps per episode (10 Hz)
    threads: int = 1  # torch threads (1: no oversubscription when the env shares the 2 cores)
    layouts: int = 128  # random layouts in the training pool
    tasks_per_layout: int = 8  # tasks per layout
    min_dist: float = 1.5  # [m] shortest start-goal distance
    max_dist: float = 5.0  # [m] longest start-goal distance
    difficulty: float = 1.0  # obstacle density of the random layouts in [0, 1]
    structure: float = 0.0  # share of layouts with an industrial structure: shelf rows, doors, a pillar grid
    site: str = ""  # site training: a deployment map (scenario name or file) instead of random layouts
    paper_exact_fuzzy: bool = False  # train through the paper-exact fuzzy controller (no supervisor)
    warmup: str = "demo"  # warm-up actions: "demo" (goal-seeking heuristic + noise), "random" or "policy" (the actor's)
    warmup_noise: float = 0.3  # std of the Gaussian noise on the demonstrator's actions
    warmup_hold: int = 10  # random warm-up actions are held this many steps (temporally correlated)
    velocity_in_state: bool = False  # variant: the state also holds the measured body twist (44 values)
    steer_in_state: bool = False  # variant: the state also holds the measured wheel steering angles (+4)
    fuzzy_in_state: bool = False  # variant: ... and the fuzzy layer's mode, dwell left, internal command (+8)
    route_frac: float = 0.0  # share of episodes that are A* routes with a carrot (the evaluation's task); 0 = off
    route_min: float = 3.0  # [m] straight-line start-goal distance of a route
    route_max: float = 12.0
    route_steps: int = 300  # steps per route episode (0: each route's evaluation limit, T = 20 s + 4 s/m L*)
    route_lookahead: float = LOOKAHEAD  # [m] carrot distance along the path (the evaluation's)
    reward: str = "paper"  # paper (the method's weights) or arrival (services.task.observation.REWARDS)
    time_penalty: float = 0.0  # reward shaping: cost per step (0 = the method's reward)
    realise_weight: float = 0.0  # reward shaping: cost of the command's part the motion mode drops (0 = off)
    yaw_weight: float | None = None  # reward shaping: weight of |wz| (None = l_st = 0.5, the method's)
    min_dwell: float | None = None  # [s] the fuzzy controller's minimum time in a mode (None: its default)
    init_actor: str | None = None  # policy directory whose actor SAC starts from (fine-tuning a clone); None = fresh
    init_std: float = 0.1  # with init_actor: the starting actor's sampling std (pre-tanh); a clone never fitted one
    prior_weight: float = 0.0  # with init_actor: w of the TD3+BC-style pull towards the starting actor (0 = off)
    bc_steps: int = 0  # behaviour-cloning steps of the actor on the warm-up demonstrations (0 = off)
    critic_warmup: int = 0  # updates of the critics alone right after warm-up (actor frozen)
    demo_envs: int = 2  # envs that keep running the demonstrator after warm-up (0 = none)
    demo_until: float = 0.4  # ... until this fraction of the episodes; their episodes are logged apart
    demonstrator: str = "heuristic"  # heuristic (straight at the goal, plus warmup_noise) or dwa (the evaluation's DWA)
    demo_share: float = 0.0  # RLPD: share of every batch drawn from the demonstrator's own replay (0: one replay)
    fail_share: float = 0.0  # share of every batch drawn from the steps before the agent's collisions (0: off)
    fail_window: int = 20  # ... the last this many transitions of each episode that ends in a collision
    curriculum: bool = True  # start with near goals, move them out as the success rate rises
    curriculum_start: float = 0.8  # [m] farthest goal at level 0
    curriculum_success: float = 0.7  # success rate (last 50 episodes) that raises the level
    curriculum_step: float = 0.1  # level increment; at level 1 the pool's own tasks are used
    checkpoint_every: int = 200  # episodes between checkpoints
    time_limit_min: float = 0.0  # stop after this many minutes (0 = no limit)
    max_updates: int = 0  # stop once the agent has made this many SAC updates (0 = no limit): an exact stop point
    sac: SACConfig = field(default_factory=SACConfig)
    train_scenarios: str = "random procedural layouts only (S1, S2, S3 are held out for evaluation)"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<config>") -> "TrainConfig":
        """A config from its mapping (a run's config.json); unknown keys are refused (ConfigError)."""
        d = dict(d)
        sac = {k: v for k, v in d.pop("sac", {}).items() if not (k in RETIRED_SAC and v == RETIRED_SAC[k])}
        return recipe.from_mapping(cls, {**d, "sac": sac}, source)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        """A recipe file (YAML, or a run's config.json): fields not in it keep their defaults."""
        return cls.from_dict(recipe.read_mapping(path), str(path))

    def with_values(self, values: dict) -> "TrainConfig":
        """A copy with ``values`` ({field: value}, ``sac.<field>`` for SAC's) set."""
        sac = {k[4:]: v for k, v in values.items() if k.startswith("sac.")}
        return replace(self, **{k: v for k, v in values.items() if not k.startswith("sac.")},
                       sac=replace(self.sac, **sac))

    def problem(self, label=lambda name: name) -> str | None:
        """What is wrong with this config's values, or None; ``label(field)`` names a field."""
        values = {**asdict(self), **{f"sac.{k}": v for k, v in asdict(self.sac).items()}}
        for name, value in values.items():
            if isinstance(value, float) and not math.isfinite(value):
                return f"{label(name)} must be a finite number, got {value}"
        checks = [(name, getattr(self, name) >= 1, ">= 1") for name in (
            "episodes", "envs", "updates_per_step", "learning_starts", "max_steps", "layouts", "tasks_per_layout",
            "checkpoint_every", "threads", "fail_window")]
        checks += [(name, getattr(self, name) >= 0, ">= 0") for name in (
            "route_steps", "critic_warmup", "bc_steps", "demo_envs", "warmup_hold", "max_updates", "time_limit_min", "time_penalty",
            "realise_weight", "prior_weight", "warmup_noise")]
        checks += [(name, 0.0 <= getattr(self, name) <= 1.0, "a share in [0, 1]") for name in (
            "route_frac", "structure", "difficulty", "demo_until")]
        checks += [(name, 0.0 <= getattr(self, name) < 1.0, "a share in [0, 1)") for name in ("demo_share", "fail_share")]
        checks += [(name, getattr(self, name) is None or getattr(self, name) >= 0, ">= 0 (or null)")
                   for name in ("yaw_weight", "min_dwell")]
        shaped = self.time_penalty or self.yaw_weight is not None  # realise_weight prices the modes, in either reward
        checks += [("reward", self.reward in REWARDS, f"one of {', '.join(REWARDS)}"),
                   ("time_penalty", self.reward == "paper" or not shaped,
                    "0 with reward arrival (time_penalty and yaw_weight shape the paper reward)"),
                   ("mode", self.mode in MODES, f"one of {', '.join(MODES)}"),
                   ("warmup", self.warmup in WARMUPS, f"one of {', '.join(WARMUPS)}"),
                   ("demonstrator", self.demonstrator in DEMONSTRATORS, f"one of {', '.join(DEMONSTRATORS)}"),
                   ("seed", 0 <= self.seed <= SEED_MAX, f"in [0, {SEED_MAX}]"),
                   ("init_std", self.init_std >= 2 * SIGMA_MIN, f">= {2 * SIGMA_MIN:g} (twice the actor's least std)"),
                   ("sac.init_alpha", self.sac.init_alpha > 0, "> 0"),
                   ("sac.n_step", self.sac.n_step >= 1, ">= 1"),
                   ("sac.critic_layers", self.sac.critic_layers >= 1, ">= 1"),
                   ("sac.critic_hidden", self.sac.critic_hidden is None or self.sac.critic_hidden >= 1, ">= 1 (or null)"),
                   ("sac.critic_dropout", 0.0 <= self.sac.critic_dropout < 1.0, "a probability in [0, 1)"),
                   ("sac.modes", not self.sac.mode_actions or self.sac.modes == N_MODES,
                    f"{N_MODES} with sac.mode_actions"),
                   ("mode", not self.sac.mode_actions or self.mode == "hierarchical",
                    "hierarchical with sac.mode_actions (the modes are the fuzzy layer's)"),
                   ("sac.mode_entropy", 0.0 <= self.sac.mode_entropy <= math.log(N_MODES),
                    f"in [0, log {N_MODES}]")]
        for name, ok, bound in checks:  # (NaN fails every bound)
            if not ok:
                value = values[name]
                return f"{label(name)} must be {bound}, got {value}"
        if self.sac.mode_actions and (self.init_actor or self.bc_steps):
            return f"{label('sac.mode_actions')} learn from scratch: no {label('init_actor')} or {label('bc_steps')}"
        if self.demo_share > 0 and not 0 < self.demo_envs < self.envs:
            return (f"{label('demo_share')} needs demonstrator envs: {label('demo_envs')} in [1, "
                    f"{label('envs')} - 1], got {self.demo_envs} of {self.envs}")
        if self.demo_share + self.fail_share >= 1.0:
            return (f"{label('demo_share')} + {label('fail_share')} must leave the agent's replay a share of "
                    f"every batch, got {self.demo_share:g} + {self.fail_share:g}")
        if self.demo_share > 0 and self.warmup == "demo":
            return (f"{label('demo_share')} keeps the demonstrator's data apart, so the warm-up must be the "
                    f"agent's own: {label('warmup')} random or policy, not demo")
        if self.init_actor is None and (self.prior_weight or self.init_std != TrainConfig.init_std):
            return f"{label('init_std')} and {label('prior_weight')} need {label('init_actor')}"
        if self.site:
            try:
                load_site(self.site)
            except ConfigError as exc:
                return f"{label('site')}: {exc}"
        return None


MODES = ("hierarchical", "pure")
WARMUPS = ("demo", "random", "policy")
RETIRED_SAC = {"residual": None, "mode_hidden": 0}  # SACConfig fields gone with the experiments' actors: inert values


def adopt_init_actor(cfg: TrainConfig, label=lambda name: name) -> str | None:
    """With ``cfg.init_actor``: check that actor fits the run, and take its state variant and
    let it drive the warm-up (no demonstrator); what is wrong, or None. ``cfg`` is changed."""
    if cfg.init_actor is None:
        return None
    try:
        meta = Policy.load(cfg.init_actor).meta
    except PolicyError as exc:
        return f"{label('init_actor')}: {exc}"
    if int(meta.get("hidden", 512)) != cfg.sac.hidden:
        return f"{label('init_actor')}: {cfg.init_actor} has {meta.get('hidden')} hidden units, SAC here {cfg.sac.hidden}"
    if meta.get("action_mode", "hierarchical") != cfg.mode:
        return f"{label('init_actor')}: {cfg.init_actor} is a {meta.get('action_mode')} policy, this run is {cfg.mode}"
    cfg.velocity_in_state = bool(meta.get("velocity_in_state", False))  # the actor's state variant
    cfg.steer_in_state = bool(meta.get("steer_in_state", False))
    cfg.fuzzy_in_state = bool(meta.get("fuzzy_in_state", False))
    cfg.warmup, cfg.demo_envs = "policy", 0  # the actor explores from the start, no demonstrator
    return None


RUN_FILES = ("config.json", "metrics.csv", "checkpoint.pt", "policy.pt", "policy.json", "curves.png", "summary.json")


def out_conflict(out: Path) -> str | None:
    """Why a new run may not start in ``out`` (it holds something, likely an earlier run), or None."""
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a directory"
    if out.is_dir() and any(out.iterdir()):
        return (f"--out {out} is not empty (an earlier run?): pass --resume {out} to continue that run, "
                f"or --force to replace it")
    return None


def clear_run(out: Path) -> None:
    """Remove an earlier run's artefacts from ``out`` (``--force``), so no file mixes two runs;
    anything else in the directory is left alone."""
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    for events in (out / "tb").glob("events.out.tfevents.*"):
        events.unlink()


def controller_settings(cfg: TrainConfig) -> ControllerSettings:
    """The fuzzy controller a run trains through (its config's ``paper_exact_fuzzy``, ``min_dwell``)."""
    return ControllerSettings.with_dwell(cfg.min_dwell, paper_exact=cfg.paper_exact_fuzzy)


class Trainer:
    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True):
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        task = TaskConfig(max_steps=cfg.max_steps, velocity_in_state=cfg.velocity_in_state,
                          steer_in_state=cfg.steer_in_state, fuzzy_in_state=cfg.fuzzy_in_state)
        if cfg.reward == "paper":  # the method's weights, and the shaping this config adds to them
            task = replace(task, w_time=cfg.time_penalty, w_yaw=cfg.yaw_weight, w_realise=cfg.realise_weight)
        if cfg.reward != "paper":
            task = replace(task.with_reward(cfg.reward), w_realise=cfg.realise_weight)
        self.task_cfg = task
        # Site training: the deployment map with random start-goal pairs (never its own tasks); else random floors
        make = layout_pool if not cfg.site else partial(site_pool, load_site(cfg.site))
        pool = make(default_robot(), PoolConfig(cfg.layouts, cfg.tasks_per_layout, (cfg.min_dist, cfg.max_dist),
                                                cfg.seed, cfg.difficulty, structure=cfg.structure), progress=progress)
        routes = None
        if cfg.route_frac > 0:  # other layouts than the point-goal pool, with longer tasks
            routes = make(default_robot(), PoolConfig(cfg.layouts, cfg.tasks_per_layout, (cfg.route_min, cfg.route_max),
                                                      cfg.seed + 1, cfg.difficulty, structure=cfg.structure),
                          progress=progress)
        self.env = FastVecNav(cfg.envs, cfg.mode, pool=pool, task_config=self.task_cfg, seed=cfg.seed,
                              controller=controller_settings(cfg),
                              route_pool=routes, route_frac=cfg.route_frac, route_steps=cfg.route_steps or None,
                              route_lookahead=cfg.route_lookahead)
        if cfg.init_actor and not resume:  # the clone's actor shape, its mode head included, is the run's
            self.cfg = cfg = replace(cfg, sac=replace(cfg.sac, modes=int(Policy.load(cfg.init_actor).actor.modes)))
        self.cones = mode_cones(self.env.robot) if cfg.sac.mode_actions else None
        self.agent = SAC(self.env.obs_dim, self.env.act_dim, cfg.sac, self.cones)
        if cfg.init_actor and not resume:
            self._init_actor(cfg.init_actor)
        # the replay's action: the twist, and with mode actions the chosen mode (a, onehot k)
        self.act_width = self.env.act_dim + (N_MODES if cfg.sac.mode_actions else 0)
        self.buffer = ReplayBuffer(self.env.obs_dim, self.act_width, cfg.sac.buffer_size, cfg.sac.gamma)
        # RLPD: the demonstrator's transitions in a replay of their own, a fixed share of every batch
        self.demo_buffer = ReplayBuffer(self.env.obs_dim, self.act_width, cfg.sac.buffer_size, cfg.sac.gamma) \
            if cfg.demo_share > 0 else None
        # the agent's transitions before each of its collisions, a fixed share of every batch (FailureTrace)
        self.fail_buffer = ReplayBuffer(self.env.obs_dim, self.act_width, cfg.sac.buffer_size, cfg.sac.gamma) \
            if cfg.fail_share > 0 else None
        self.planner_demo = PlannerDemo(cfg.demonstrator, self.env.robot, cfg.envs) \
            if cfg.demonstrator != "heuristic" else None
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.episode = 0
        self.episodes_seen: deque = deque(maxlen=1000)  # outcome, return and terms of the newest episodes
        self.env_steps = 0
        self.wall0 = 0.0
        self._t0 = time.perf_counter()  # run() restarts it; set here so save() works before run()
        self.last_stats: dict[str, float] = {"q": math.nan, "alpha": cfg.sac.init_alpha, "entropy": math.nan,
                                             "beta": math.nan, "mode_entropy": math.nan}
        self.level = 0.0 if cfg.curriculum else 1.0
        self._pretrained = resume
        self._level_hist: deque = deque(maxlen=50)
        if resume:
            self._load()
        atomic.write_text(self.out / "config.json", json.dumps(cfg.to_dict(), indent=2))

    # ---- artefacts -------------------------------------------------------------------
    def policy(self) -> Policy:
        meta = {"obs_dim": self.env.obs_dim, "act_dim": self.env.act_dim, "hidden": self.cfg.sac.hidden,
                "action_mode": self.cfg.mode, "episodes": self.episode, "env_steps": self.env_steps,
                "updates": self.agent.updates, "seed": self.cfg.seed,
                "velocity_in_state": self.cfg.velocity_in_state, "steer_in_state": self.cfg.steer_in_state,
                "fuzzy_in_state": self.cfg.fuzzy_in_state,
                "min_dwell": self.cfg.min_dwell, "init_actor": self.cfg.init_actor, "site": self.cfg.site, **self.agent.actor.shape_meta()}
        return Policy(self.agent.actor, meta)

    def _init_actor(self, directory: str) -> None:
        """Start from a trained actor (e.g. the DWA clone of ``python -m experiments.imitation clone``); its sampling std set to ``init_std``.

        The std head gets zero weights and the bias softplus^-1(init_std), so exploration
        starts as a small, state-independent noise around the actor's deterministic action
        (a clone's std head was never fitted). With ``prior_weight`` a frozen copy of the
        starting actor becomes the regulariser's prior (:mod:`services.policy.sac`).
        """
        pol = Policy.load(directory)  # PolicyError on a missing or corrupt file
        shape = (int(pol.meta.get("obs_dim", -1)), int(pol.meta.get("act_dim", -1)), int(pol.meta.get("hidden", -1)))
        want = (self.env.obs_dim, self.env.act_dim, self.cfg.sac.hidden)
        if shape != want:
            raise ValueError(f"{directory}: actor has (obs, act, hidden) = {shape}, this run needs {want} "
                             f"(state variant and action mode must match)")
        actor = self.agent.actor
        actor.load_state_dict(pol.actor.state_dict())
        std = max(float(self.cfg.init_std), 2 * SIGMA_MIN)
        with torch.no_grad():
            actor.std.weight.zero_()
            actor.std.bias.fill_(math.log(math.expm1(std - SIGMA_MIN)))
        if self.cfg.prior_weight > 0:
            self.agent.prior = copy.deepcopy(actor).requires_grad_(False)
            self.agent.prior_weight = float(self.cfg.prior_weight)

    def save(self) -> None:
        prior = self.agent.prior.state_dict() if self.agent.prior is not None else None
        with atomic.atomic_path(self.out / "checkpoint.pt") as tmp:  # a Ctrl-C never leaves half a file
            demo = self.demo_buffer.state_dict() if self.demo_buffer is not None else None
            fail = self.fail_buffer.state_dict() if self.fail_buffer is not None else None
            torch.save({"agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(), "demo_buffer": demo,
                        "fail_buffer": fail,
                        "episode": self.episode,
                        "env_steps": self.env_steps, "wall": self._wall(), "level": self.level, "prior": prior}, tmp)
        self.policy().save(self.out)

    def _load(self) -> None:
        ck = self.out / "checkpoint.pt"
        if not ck.is_file():
            raise FileNotFoundError(f"{ck}: no checkpoint to resume from")
        d = torch.load(ck, map_location="cpu", weights_only=False)
        self.agent.load_state_dict(d["agent"])
        self.buffer.load_state_dict(d["buffer"])
        if self.demo_buffer is not None and d.get("demo_buffer") is not None:
            self.demo_buffer.load_state_dict(d["demo_buffer"])
        if self.fail_buffer is not None and d.get("fail_buffer") is not None:  # (an older checkpoint: empty)
            self.fail_buffer.load_state_dict(d["fail_buffer"])
        self.episode, self.env_steps, self.wall0 = int(d["episode"]), int(d["env_steps"]), float(d["wall"])
        self.level = float(d.get("level", 1.0))
        if d.get("prior") is not None:
            self.agent.prior = copy.deepcopy(self.agent.actor).requires_grad_(False)
            self.agent.prior.load_state_dict(d["prior"])
            self.agent.prior_weight = float(self.cfg.prior_weight)

    def _wall(self) -> float:
        return self.wall0 + time.perf_counter() - self._t0

    # ---- the loop ----------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        self._t0 = time.perf_counter()
        n = cfg.envs
        csv_path = self.out / "metrics.csv"
        new_file = not csv_path.exists() or self.episode == 0
        if not new_file:
            _upgrade_csv(csv_path, self.episode)
        fcsv = csv_path.open("w" if new_file else "a", newline="")
        writer = csv.DictWriter(fcsv, fieldnames=METRIC_FIELDS)
        if new_file:
            writer.writeheader()
        tb = _tensorboard(self.out / "tb")
        ep_ret, ep_len = np.zeros(n), np.zeros(n, dtype=int)
        ep_drag, ep_jerk = np.zeros(n), np.zeros(n)
        ep_modes = np.zeros((n, 4))
        ep_agree = np.zeros(n)  # steps where the fuzzy layer drove the mode the actor chose (mode actions)
        ep_terms: dict[str, np.ndarray] = {}  # each reward term's sum over the episode so far
        prev_acc = np.zeros((n, 2))
        recent = deque(maxlen=100)
        bar = _progress(cfg.episodes, self.episode, self.progress)
        self._apply_level()
        obs, _ = self.env.reset()
        nstep = NStep(n, self.env.obs_dim, self.act_width, cfg.sac.n_step, cfg.sac.gamma)  # this run's open windows
        trace = FailureTrace(n, cfg.fail_window) if self.fail_buffer is not None else None
        steps0 = self.env_steps
        interrupted = False

        def demo_on() -> bool:
            return cfg.demo_envs > 0 and self.episode < cfg.demo_until * cfg.episodes

        def is_demo(i: int) -> bool:
            warm = len(self.buffer) < cfg.learning_starts and cfg.warmup == "demo"
            return warm or (demo_on() and i < cfg.demo_envs)

        ep_demo = np.array([is_demo(i) for i in range(n)])
        old_handler, old_term = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, _stop_on_term)  # kill, a container's stop: like Ctrl-C, a usable checkpoint
        try:
            while self.episode < cfg.episodes:
                if cfg.time_limit_min and self._wall() > cfg.time_limit_min * 60:
                    break
                if cfg.max_updates and self.agent.updates >= cfg.max_updates:
                    break
                warming = len(self.buffer) < cfg.learning_starts
                if warming and cfg.warmup == "random":
                    # Warm-up: uniform actions held for a few steps, so the robot really moves.
                    if self.env_steps // n % max(cfg.warmup_hold, 1) == 0:
                        warm = self.rng.uniform(-1, 1, (n, self.env.act_dim)).astype(np.float32)
                    act = warm.copy()
                elif warming and cfg.warmup == "demo":
                    act = np.zeros((n, self.env.act_dim), np.float32)  # every episode is the demonstrator's
                else:
                    act = self.agent.explore(torch.from_numpy(obs)).numpy()
                # the envs the demonstrator drives: all in its warm-up, else the first demo_envs while on
                # (an episode under way when it stops is finished by the actor, still logged as the demo's)
                drive = np.arange(n) if warming and cfg.warmup == "demo" else \
                    np.arange(cfg.demo_envs) if demo_on() else np.arange(0)
                if len(drive):
                    act[drive, :self.env.act_dim] = self._demo(obs, drive)
                if self.cones is not None and act.shape[1] == self.env.act_dim:  # a warm-up twist: its mode and a feasible twist
                    act = self._mode_action(act)
                elif self.cones is not None and len(drive):
                    act[drive] = self._mode_action(act[drive, :self.env.act_dim])
                next_obs, rew, term, trunc, info = self.env.step(act[:, :self.env.act_dim])
                done = term | trunc
                real_next = np.where(done[:, None], info["final_obs"], next_obs)
                env_of, rows = nstep.step_by_env(obs, act, rew, real_next, term, trunc)
                by_demo = ep_demo[env_of] if self.demo_buffer is not None else np.zeros(len(env_of), dtype=bool)
                if by_demo.any():  # who drove each transition's episode decides its replay
                    self.demo_buffer.add(*(r[by_demo] for r in rows))
                self.buffer.add(*(r[~by_demo] for r in rows))
                if trace is not None:  # the agent's own collisions only (ep_demo: who drove the ended episode)
                    trace.add(env_of[~by_demo], tuple(r[~by_demo] for r in rows))
                    failed = trace.end(done, info["collision"] & ~ep_demo)
                    if failed is not None:
                        self.fail_buffer.add(*failed)
                obs = next_obs
                self.env_steps += n
                ep_ret += rew
                ep_len += 1
                for k in REWARD_TERMS:
                    if k in info:
                        ep_terms[k] = ep_terms.get(k, np.zeros(n)) + info[k]
                ep_drag += info["drag"]
                ep_jerk += np.linalg.norm(info["accel"] - prev_acc, axis=1) / self.task_cfg.dt
                prev_acc = np.where(done[:, None], 0.0, info["accel"])
                modes = info["mode"]
                ok = modes >= 0
                ep_modes[ok, modes[ok]] += 1
                if self.cones is not None:
                    ep_agree += act[np.arange(n), self.env.act_dim + modes.clip(min=0)] * ok
                if self._learning():
                    if not self._pretrained:
                        self._pretrain()
                    for _ in range(cfg.updates_per_step):
                        self.last_stats = self.agent.update(self._sample())
                for i in np.flatnonzero(done):
                    self.episode += 1
                    row = self._row(i, ep_ret, ep_len, ep_drag, ep_jerk, ep_modes, info)
                    row["mode_agree"] = float(ep_agree[i] / max(int(ep_len[i]), 1)) if self.cones is not None else math.nan
                    row["demo"] = int(ep_demo[i])
                    writer.writerow(row)
                    fcsv.flush()
                    ep_demo[i] = is_demo(i)  # what drives env i's next episode
                    if self.planner_demo is not None:
                        self.planner_demo.reset(i)  # (DWA's mover tracker: a new floor)
                    if not row["demo"]:  # the demonstrator's episodes neither count nor raise the level
                        recent.append(row["success"])
                        self.episodes_seen.append({"outcome": outcome(row), "return": row["return"],
                                                   "length": row["length"],
                                                   **{k: float(v[i]) for k, v in ep_terms.items()}})
                        if not row["route"]:  # the curriculum moves the point goals only
                            self._curriculum(row["success"])
                        for k in ("return", "success", "drag", "jerk", "q", "alpha"):
                            tb.add_scalar(f"episode/{k}", row[k], self.episode)
                    ep_ret[i], ep_len[i], ep_drag[i], ep_jerk[i], ep_modes[i], ep_agree[i] = 0, 0, 0, 0, 0, 0
                    for v in ep_terms.values():
                        v[i] = 0.0
                    bar.update(1)
                    elapsed = max(time.perf_counter() - self._t0, 1e-9)
                    bar.set_postfix(ret=f"{row['return']:.1f}", sr100=f"{np.mean(recent) if recent else 0:.2f}",
                                    level=f"{self.level:.1f}", sps=f"{(self.env_steps - steps0) / elapsed:.0f}")
                    if self.episode % cfg.checkpoint_every == 0:
                        self.save()
                        atomic.write_text(self.out / "returns.md", return_table(self.episodes_seen) + "\n")
                    if self.episode >= cfg.episodes:
                        break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the save short
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            self.save()
            signal.signal(signal.SIGINT, old_handler)
            signal.signal(signal.SIGTERM, old_term)
            bar.close()
            fcsv.close()
            tb.close()
        plot_curves(csv_path, self.out / "curves.png", title=f"SAC {cfg.mode} (seed {cfg.seed})")
        table = return_table(self.episodes_seen)
        atomic.write_text(self.out / "returns.md", table + "\n")
        if self.progress:
            tqdm.write(f"episode returns by outcome, the last {len(self.episodes_seen)} episodes "
                       f"(reward {cfg.reward}):\n{table}")
        summary = {"episodes": self.episode, "env_steps": self.env_steps, "updates": self.agent.updates,
                   "wall_s": self._wall(), "success_last100": float(np.mean(recent)) if recent else 0.0,
                   "interrupted": interrupted}
        atomic.write_text(self.out / "summary.json", json.dumps(summary, indent=2))
        return summary

    def _learning(self) -> bool:
        """Updates run once the agent's replay holds ``learning_starts`` transitions (and the
        demonstrator's, with ``demo_share``, a batch's share)."""
        if len(self.buffer) < self.cfg.learning_starts:
            return False
        return self.demo_buffer is None or len(self.demo_buffer) >= self.cfg.sac.batch_size

    def _sample(self) -> tuple[torch.Tensor, ...]:
        """A batch: uniform over the replay, or with ``demo_share`` rho, round(rho B) of its
        B transitions from the demonstrator's replay (RLPD), with ``fail_share`` phi round(phi B)
        from the failure replay (once it holds B transitions), and the rest from the agent's."""
        b = self.cfg.sac.batch_size
        if self.demo_buffer is None and self.fail_buffer is None:
            return self.buffer.sample(b, self.gen)
        parts, own = [], b
        for buf, share in ((self.demo_buffer, self.cfg.demo_share), (self.fail_buffer, self.cfg.fail_share)):
            if buf is not None and len(buf) >= b:  # (the demo replay holds B before the first update)
                k = int(round(share * b))
                parts.append(buf.sample(k, self.gen))
                own -= k
        parts.append(self.buffer.sample(own, self.gen))
        return tuple(torch.cat(cols) for cols in zip(*parts))

    def _demo(self, obs: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The demonstrator's actions (len(idx), act_dim) in envs ``idx``: the heuristic's, with
        ``warmup_noise``, or the planner's (noise-free: it is the data RLPD learns values from)."""
        if self.planner_demo is None:
            return demo_action(self.env, obs, self.rng, self.cfg.warmup_noise)[idx]
        act = twist_action(self.env, self.planner_demo(self.env, obs, idx), idx)
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def _pretrain(self) -> None:
        """Optional: clone the demonstrator into the actor, then fit the critics to it.

        BC minimises |tanh(m(s)) - a_demo|^2 over the warm-up buffer (all demonstrator
        actions); the critic warm-up then runs full SAC critic updates with the actor
        frozen, so the first actor updates follow a Q that already knows the demos.
        """
        self._pretrained = True
        cfg = self.cfg
        if cfg.bc_steps > 0:
            opt = torch.optim.Adam(self.agent.actor.parameters(), lr=cfg.sac.lr_actor)
            for _ in range(cfg.bc_steps):
                obs, act, *_ = self.buffer.sample(cfg.sac.batch_size, self.gen)
                loss = ((torch.tanh(self.agent.actor(obs)[0]) - act) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        if cfg.critic_warmup > 0:
            a = self.agent
            for _ in range(cfg.critic_warmup):
                lq, _ = a.critic_loss(self.buffer.sample(cfg.sac.batch_size, self.gen))
                a.opt_critic.zero_grad(set_to_none=True)
                lq.backward()
                a.opt_critic.step()
                soft_update(a.q1_t, a.q1, cfg.sac.tau)
                soft_update(a.q2_t, a.q2, cfg.sac.tau)

    def _mode_action(self, act: np.ndarray) -> np.ndarray:
        """Warm-up twists (N, 3) as mode actions (N, 3 + 4): the mode the fuzzy layer would pick
        for each, and the twist clipped into that mode's feasible set (what the actor could send)."""
        k, _ = self.env.mapper.fuzzy.selector.select_batch(np.clip(act, -1.0, 1.0) * self.env.robot.limits)
        return np.concatenate([mode_clip_np(act, k, self.cones), np.eye(N_MODES)[k]], axis=1).astype(np.float32)

    # ---- curriculum -----------------------------------------------------------------
    def _apply_level(self) -> None:
        """Level l in [0, 1): goals within [0.3, d0 + l (max_dist - d0)] m; l = 1: the pool's tasks."""
        cfg = self.cfg
        if self.level >= 1.0:
            self.env.goal_range = None
        else:
            hi = cfg.curriculum_start + self.level * (cfg.max_dist - cfg.curriculum_start)
            self.env.goal_range = (min(0.3 + self.level * (cfg.min_dist - 0.3), hi), hi)

    def _curriculum(self, success: int) -> None:
        self._level_hist.append(success)
        if (self.level < 1.0 and len(self._level_hist) == self._level_hist.maxlen
                and np.mean(self._level_hist) >= self.cfg.curriculum_success):
            self.level = min(1.0, round(self.level + self.cfg.curriculum_step, 6))
            self._level_hist.clear()
            self._apply_level()

    def _row(self, i, ep_ret, ep_len, ep_drag, ep_jerk, ep_modes, info) -> dict:
        length = max(int(ep_len[i]), 1)
        shares = ep_modes[i] / length
        return {"episode": self.episode, "env_steps": self.env_steps, "updates": self.agent.updates,
                "wall_s": round(self._wall(), 2), "level": self.level, "return": float(ep_ret[i]), "success": int(info["is_success"][i]),
                "collision": int(info["collision"][i]), "route": int(info["route"][i]), "length": length, "drag": float(ep_drag[i] / length),
                "jerk": float(ep_jerk[i] / length), "q": self.last_stats["q"], "alpha": self.last_stats["alpha"],
                "entropy": self.last_stats["entropy"], "beta": self.last_stats.get("beta", math.nan),
                "mode_entropy": self.last_stats.get("mode_entropy", math.nan),
                **{f"mode_{m}": float(s) for m, s in zip(("SM", "OM", "LM", "RM"), shares)}}


def _stop_on_term(signum, frame) -> None:
    """SIGTERM stops a run as Ctrl-C does (also where a background job ignores SIGINT)."""
    raise KeyboardInterrupt


REWARD_TERMS = ("progress", "safety", "stability", "terminal", "time", "realise")  # the env's info names them
OUTCOMES = ("success", "timeout", "collision")


def outcome(row: dict) -> str:
    """An episode's outcome from its metrics row: success, collision, or timeout (neither)."""
    return "success" if row["success"] else "collision" if row["collision"] else "timeout"


def return_table(episodes) -> str:
    """Markdown table of measured episode returns by outcome: episodes, mean length, mean
    return (and its spread) and the mean of each reward term. Under a well-posed reward
    the successful episodes' return is far above the timed-out and collided ones'."""
    episodes = list(episodes)
    terms = [k for k in REWARD_TERMS if any(k in e for e in episodes)]
    rows = ["| outcome | episodes | steps | return (sd) | " + " | ".join(terms) + " |",
            "|---|---|---|---|" + "---|" * len(terms)]
    for name in OUTCOMES:
        group = [e for e in episodes if e["outcome"] == name]
        if not group:
            rows.append(f"| {name} | 0 | - | - | " + " | ".join("-" for _ in terms) + " |")
            continue
        ret = np.array([e["return"] for e in group])
        rows.append(f"| {name} | {len(group)} | {np.mean([e['length'] for e in group]):.0f} | "
                    f"{ret.mean():.2f} ({ret.std():.2f}) | "
                    + " | ".join(f"{np.mean([e.get(k, 0.0) for e in group]):.2f}" for k in terms) + " |")
    return "\n".join(rows)


def demo_action(env: FastVecNav, obs: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Warm-up demonstrator: drive straight at the goal (no obstacle avoidance), plus noise.

    Body velocity towards the goal bearing b at a speed that falls off near the goal,
    v = s (cos b, sin b) with s = v_max min(1, max(d, 0.15)), scaled down so that vy
    stays within its limit (keeping the direction), as an action of the env
    (:func:`twist_action`), so both action modes start from the same demonstrations.
    """
    robot = env.robot  # (the twist in the straight-at-the-goal direction, then its action)
    b = obs[:, 37] * np.pi
    d = obs[:, 36] * env.cfg.goal_scale
    s = robot.vx_max * np.clip(d, 0.15, 1.0)
    vx, vy = np.cos(b) * s, np.sin(b) * s
    k = np.maximum(1.0, np.abs(vy) / robot.vy_max)
    act = twist_action(env, np.stack([vx / k, vy / k, np.zeros_like(vx)], axis=1), np.arange(env.n))
    act = act + rng.normal(0.0, noise, act.shape)
    return np.clip(act, -1.0, 1.0).astype(np.float32)


def twist_action(env: FastVecNav, twist: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Body twists (len(idx), 3) [m/s, m/s, rad/s] for envs ``idx`` as their actions: the twist
    over the limits (hierarchical), or the wheel commands the fuzzy layer's mode selector
    gives it, steered the short way from the measured angles, over the wheel ranges (pure)."""
    robot = env.robot
    if env.act_dim == 3:
        return twist / robot.limits
    _, _, steer, speed, _ = target_wheels_batch(env.mapper.fuzzy.selector, twist)
    steer, speed = kin.optimise_steering(steer, speed, env.world.steer[idx], robot.steer_range)
    return np.concatenate([steer / robot.steer_range, speed / robot.wheel_speed_max], axis=1)


class _NullWriter:
    def add_scalar(self, *a, **k) -> None:
        pass

    def close(self) -> None:
        pass


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter  # optional: tensorboard may be missing
    except ImportError:  # tensorboard not installed: keep training, skip the logs
        return _NullWriter()
    return SummaryWriter(str(path))


def _progress(total: int, initial: int, enabled: bool):
    return tqdm(total=total, initial=initial, desc="episodes", disable=not enabled, dynamic_ncols=True)


def _upgrade_csv(csv_path: Path, episodes: int | None = None) -> None:
    """Rewrite a metrics CSV for a resume: columns added since read 0, and with ``episodes``
    (the checkpoint's count) the rows of episodes past it are dropped (a run killed between
    checkpoints logged episodes its saved state does not hold; they are run again)."""
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        same = tuple(reader.fieldnames or ()) == METRIC_FIELDS
        rows = list(reader)
    kept = [r for r in rows if episodes is None or int(float(r.get("episode") or 0)) <= episodes]
    if same and len(kept) == len(rows):
        return
    rows = kept
    with atomic.atomic_path(csv_path) as tmp, tmp.open("w", newline="") as f:  # the run's history stays whole
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows({k: r.get(k) or 0 for k in METRIC_FIELDS} for r in rows)


def read_metrics(csv_path: str | Path) -> dict[str, np.ndarray]:
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    # (a column a run from before it was added lacks reads as zeros)
    return {k: np.array([float(r.get(k) or 0.0) for r in rows]) for k in METRIC_FIELDS}


def smooth(x: np.ndarray, window: int = 50) -> np.ndarray:
    """Trailing moving average (same length)."""
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(np.asarray(x, dtype=float), 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_curves(csv_path: str | Path, out: str | Path, title: str = "training") -> None:
    """PNG of return, success rate, Q estimate and entropy temperature per episode."""
    import matplotlib  # only to draw the curves, at the end of a run

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(csv_path)
    keep = m["demo"] == 0  # the policy's own episodes (not the demonstrator's)
    m = {k: v[keep] for k, v in m.items()}
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    ep = m["episode"]
    for ax, key, label in zip(axes.ravel(), ("return", "success", "q", "alpha"),
                              ("episode return", "success rate (50-ep avg)", "Q estimate", "entropy temperature alpha")):
        y = m[key]
        if key in ("return", "success"):
            if key == "return":
                ax.plot(ep, y, alpha=0.25, lw=0.8)
            ax.plot(ep, smooth(y), lw=2)
        else:
            ax.plot(ep, y, lw=1.5)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    lv = axes[0, 1].twinx()
    lv.plot(ep, m["level"], color="tab:grey", ls="--", lw=1)
    lv.set_ylabel("curriculum level (dashed)", fontsize=8)
    lv.set_ylim(0, 1)
    fig.suptitle(title + " - policy episodes only")
    fig.tight_layout()
    with atomic.atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
