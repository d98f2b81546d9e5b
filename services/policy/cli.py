"""`swervenav train` and `swervenav ablation`."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from services.common.args import SEED, SEED_MAX


FINE_TUNE_OPTIONS = (  # flag, type, metavar, help: the knobs of starting SAC from a trained actor
    ("--init-std", float, "S", "with --init-actor: the starting actor's sampling std before tanh (default 0.1)"),
    ("--prior-weight", float, "W", "with --init-actor: keep the actor near the starting one, TD3+BC style "
                                   "(default 0: off)"),
    ("--critic-warmup", int, "N", "critic-only SAC updates before the actor learns (default 0)"),
    ("--learning-starts", int, "N", "transitions collected before the first update (default 4000)"),
    ("--init-alpha", float, "A", "initial entropy temperature (default 0.2, the method's)"),
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the SAC policy on random layouts",
                       description="Train SAC (hierarchical: SAC -> fuzzy; pure: SAC -> 8 wheel commands) on the "
                       "procedural layout generator. Ctrl-C keeps a usable checkpoint; --resume DIR continues.")
    p.add_argument("--mode", choices=("hierarchical", "pure"), default="hierarchical")
    p.add_argument("--episodes", type=int, default=None, help="episodes to train for (default 2000)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", default="runs/train", help="output directory")
    p.add_argument("--envs", type=int, default=None, help="parallel episodes (default 8)")
    p.add_argument("--updates-per-step", type=int, default=None, help="SAC updates per vectorised step")
    p.add_argument("--time-limit", type=float, default=None,
                   help="stop once the run has trained this many minutes (with --resume: in all, the earlier time too)")
    p.add_argument("--max-updates", type=int, default=None, metavar="N",
                   help="stop once the agent has made N SAC updates (an exact stop point, unlike --time-limit)")
    p.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR")
    p.add_argument("--force", action="store_true",
                   help="start a new run even if --out is not empty (the earlier run's files are replaced)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--velocity-in-state", action="store_true",
                   help="variant: append the measured body twist to the state (44 values, not the method's 41)")
    p.add_argument("--steer-in-state", action="store_true",
                   help="variant: append the measured wheel steering angles to the state (4 more values)")
    p.add_argument("--routes", type=float, default=None, metavar="FRAC",
                   help="share of episodes that are A* routes with a 2 m carrot, the evaluation's task "
                        "(default 0; with --resume: change it for the rest of the run)")
    p.add_argument("--time-penalty", type=float, default=None, metavar="W",
                   help="reward shaping: cost per step (default 0: the method's reward)")
    p.add_argument("--realise-weight", type=float, default=None, metavar="W",
                   help="reward shaping: cost of the part of a command the chosen motion mode cannot drive (default 0)")
    p.add_argument("--yaw-weight", type=float, default=None, metavar="W",
                   help="reward shaping: weight of |wz| in R_stability (default: l_st = 0.5, the method's)")
    p.add_argument("--min-dwell", type=float, default=None, metavar="S",
                   help="[s] the fuzzy controller's minimum time in a mode (default 0.5; evaluate with eval --min-dwell)")
    p.add_argument("--structure", type=float, default=None, metavar="P",
                   help="share of training floors with an industrial structure (shelf rows with 2.2-3.4 m aisles, "
                        "a wall with doors, a pillar grid; default 0: scattered obstacles only)")
    p.add_argument("--init-actor", metavar="DIR", default=None,
                   help="start SAC from this policy's actor (e.g. the DWA clone of `python -m experiments.imitation clone`); "
                        "its state variant is used, warm-up and demonstrator envs come from the actor itself")
    for flag, kind, meta, text in FINE_TUNE_OPTIONS:
        p.add_argument(flag, type=kind, default=None, metavar=meta, help=text)
    p.set_defaults(func=run_train)

    a = sub.add_parser("ablation", help="hierarchical vs pure DRL, same settings and seeds",
                       description="Train both variants for every seed and write one figure and a table.")
    a.add_argument("--episodes", type=int, default=1000, help="episodes per run (default 1000, the README's)")
    a.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    a.add_argument("--out", default="runs/ablation")
    a.add_argument("--time-limit", type=float, default=0.0, help="minutes per run (0 = no limit)")
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(func=run_ablation)


def _positive(name: str, v: int | float | None) -> None:
    """Exit 2 (a bad option, as everywhere) unless ``v`` is None or > 0 (NaN is not)."""
    if v is not None and not v > 0:
        print(f"error: --{name} must be > 0, got {v}", file=sys.stderr)
        raise SystemExit(2)


def run_train(args: argparse.Namespace) -> int:
    from services.policy.train import Trainer, TrainConfig, clear_run, out_conflict

    for name in ("episodes", "envs", "updates_per_step", "time_limit"):
        _positive(name.replace("_", "-"), getattr(args, name))
    for name in ("routes", "structure"):
        v = getattr(args, name)
        if v is not None and not 0.0 <= v <= 1.0:  # (NaN fails too)
            print(f"error: --{name} must be a share in [0, 1], got {v}", file=sys.stderr)
            return 2
    fixed = [f for f, v in (("--velocity-in-state", args.velocity_in_state), ("--steer-in-state", args.steer_in_state),
                            ("--time-penalty", args.time_penalty is not None), ("--yaw-weight", args.yaw_weight is not None),
                            ("--realise-weight", args.realise_weight is not None),
                            ("--min-dwell", args.min_dwell is not None),
                            ("--structure", args.structure is not None))
             if v]
    fixed += [f for f in ("--init-actor", *(o[0] for o in FINE_TUNE_OPTIONS))
              if getattr(args, f[2:].replace("-", "_")) is not None]
    if args.resume and fixed:  # the replay buffer holds states and rewards of the run's own definition
        print(f"error: {', '.join(fixed)} cannot change on --resume (the run's state and reward are fixed)",
              file=sys.stderr)
        return 2
    conflict = None
    if args.resume:
        cfg_file = Path(args.resume) / "config.json"
        if not cfg_file.is_file():
            print(f"error: {cfg_file}: no run to resume", file=sys.stderr)
            return 2
        cfg = TrainConfig.from_dict(json.loads(cfg_file.read_text()))
        out, resume = Path(args.resume), True
    else:
        for name in ("time_penalty", "yaw_weight", "realise_weight", "min_dwell"):
            v = getattr(args, name)
            if v is not None and not (v >= 0 and v < float("inf")):
                print(f"error: --{name.replace('_', '-')} must be a finite number >= 0, got {v}", file=sys.stderr)
                return 2
        cfg = TrainConfig(mode=args.mode, seed=args.seed, velocity_in_state=args.velocity_in_state,
                          steer_in_state=args.steer_in_state,
                          time_penalty=args.time_penalty or 0.0, yaw_weight=args.yaw_weight,
                          realise_weight=args.realise_weight or 0.0, min_dwell=args.min_dwell,
                          structure=args.structure or 0.0)
        out, resume = Path(args.out), False
        conflict = out_conflict(out)
        if conflict and (not args.force or not out.is_dir()):  # a second run never silently replaces the first
            print(f"error: {conflict}", file=sys.stderr)
            return 2
        bad = _init_options(args, cfg)
        if bad:
            print(f"error: {bad}", file=sys.stderr)
            return 2
    if args.episodes is not None:
        cfg.episodes = args.episodes
    if args.routes is not None:
        cfg.route_frac = args.routes
    if args.envs is not None and not resume:
        cfg.envs = args.envs
    if args.updates_per_step is not None:
        cfg.updates_per_step = args.updates_per_step
    if args.time_limit is not None:
        cfg.time_limit_min = args.time_limit
    if args.max_updates is not None:
        if args.max_updates < 1:
            print(f"error: --max-updates must be >= 1, got {args.max_updates}", file=sys.stderr)
            return 2
        cfg.max_updates = args.max_updates
    if conflict:  # --force
        clear_run(out)
    trainer = Trainer(cfg, out, resume=resume, progress=not args.no_progress)
    summary = trainer.run()
    print(json.dumps(summary))
    print(f"policy: {out / 'policy.pt'}  curves: {out / 'curves.png'}  metrics: {out / 'metrics.csv'}")
    return 130 if summary["interrupted"] else 0


def _init_options(args: argparse.Namespace, cfg) -> str | None:
    """Apply --init-actor and its companions to ``cfg``; an error message, or None."""
    from services.policy.networks import SIGMA_MIN

    for name in ("init_std", "prior_weight", "init_alpha"):
        v = getattr(args, name)
        if v is not None and not (0 <= v < float("inf")):
            return f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}"
    if args.init_std is not None and args.init_std < 2 * SIGMA_MIN:  # (the trainer's floor, never applied silently)
        return f"--init-std must be >= {2 * SIGMA_MIN:g} (twice the actor's least std), got {args.init_std}"
    if args.init_alpha is not None:
        if args.init_alpha <= 0:
            return f"--init-alpha must be > 0, got {args.init_alpha}"
        cfg.sac.init_alpha = args.init_alpha
    if args.learning_starts is not None:
        if args.learning_starts < 1:
            return f"--learning-starts must be >= 1, got {args.learning_starts}"
        cfg.learning_starts = args.learning_starts
    if args.critic_warmup is not None:
        if args.critic_warmup < 0:
            return f"--critic-warmup must be >= 0, got {args.critic_warmup}"
        cfg.critic_warmup = args.critic_warmup
    if args.init_actor is None:
        if args.init_std is not None or args.prior_weight is not None:
            return "--init-std and --prior-weight need --init-actor"
        return None
    from services.policy.networks import Policy, PolicyError

    try:
        meta = Policy.load(args.init_actor).meta
    except PolicyError as exc:
        return f"--init-actor: {exc}"
    if int(meta.get("hidden", 512)) != cfg.sac.hidden:
        return f"--init-actor: {args.init_actor} has {meta.get('hidden')} hidden units, SAC here {cfg.sac.hidden}"
    if meta.get("action_mode", "hierarchical") != cfg.mode:
        return f"--init-actor: {args.init_actor} is a {meta.get('action_mode')} policy, this run is {cfg.mode}"
    cfg.init_actor = str(args.init_actor)
    cfg.velocity_in_state = bool(meta.get("velocity_in_state", False))  # the actor's state variant
    cfg.steer_in_state = bool(meta.get("steer_in_state", False))
    cfg.warmup, cfg.demo_envs = "policy", 0  # the actor explores from the start, no demonstrator
    if args.init_std is not None:
        cfg.init_std = args.init_std
    if args.prior_weight is not None:
        cfg.prior_weight = args.prior_weight
    return None


def run_ablation(args: argparse.Namespace) -> int:
    from services.policy.ablation import run_ablation as run

    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        print(f"error: --seeds must be comma-separated integers, got {args.seeds!r}", file=sys.stderr)
        return 2
    _positive("episodes", args.episodes)
    if not (math.isfinite(args.time_limit) and args.time_limit >= 0):
        print(f"error: --time-limit must be a finite number of minutes >= 0, got {args.time_limit}", file=sys.stderr)
        return 2
    if any(s < 0 or s > SEED_MAX for s in seeds):
        print(f"error: --seeds must be in [0, {SEED_MAX}], got {args.seeds}", file=sys.stderr)
        return 2
    table = run(args.episodes, seeds, Path(args.out), args.time_limit, progress=not args.no_progress)
    print(table)
    return 0
