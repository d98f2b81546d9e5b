"""`swervenav train` and `swervenav ablation`."""

from __future__ import annotations

import argparse
import json
import math
import sys
from contextlib import nullcontext
from pathlib import Path

from services.common import cluster
from services.common.args import SEED, SEED_MAX
from services.common.robot import ConfigError


# The options that set a TrainConfig field: (flag, field, argparse keywords). A recipe file
# (--config, YAML: the fields by name, as a run's config.json holds them) sets any field;
# an option given as well wins over the file. The reward-shaping fields (time_penalty,
# realise_weight, yaw_weight: off by default, what they did is in the experiments log)
# have no option: a recipe sets them.
FIELD_OPTIONS = (
    ("--mode", "mode", dict(choices=("hierarchical", "pure"), help="hierarchical (SAC -> fuzzy, the method; default) or pure "
                                                "(SAC -> 8 wheel commands)")),
    ("--episodes", "episodes", dict(type=int, help="episodes to train for (default 2000)")),
    ("--seed", "seed", dict(type=SEED, help="seed of everything (default 0)")),
    ("--envs", "envs", dict(type=int, help="parallel episodes (default 8)")),
    ("--updates-per-step", "updates_per_step", dict(type=int, help="SAC updates per vectorised step")),
    ("--time-limit", "time_limit_min", dict(type=float, metavar="MIN", help=(
        "stop once the run has trained this many minutes (with --resume: in all, the earlier time too)"))),
    ("--max-updates", "max_updates", dict(type=int, metavar="N", help=(
        "stop once the agent has made N SAC updates (an exact stop point, unlike --time-limit)"))),
    ("--velocity-in-state", "velocity_in_state", dict(action="store_true", help=(
        "variant: append the measured body twist to the state (44 values, not the method's 41)"))),
    ("--steer-in-state", "steer_in_state", dict(action="store_true", help=(
        "variant: append the measured wheel steering angles to the state (4 more values)"))),
    ("--fuzzy-in-state", "fuzzy_in_state", dict(action="store_true", help=(
        "variant: append the fuzzy layer's mode, dwell left and rate-limited command to the state (8 more values; "
        "with both options above: the 56-value Markov state)"))),
    ("--reward", "reward", dict(choices=("paper", "arrival"), help=(
        "paper: the method's weights (default); arrival: the same terms weighed so that arriving is the best "
        "return (docs/training.md)"))),
    ("--routes", "route_frac", dict(type=float, metavar="FRAC", help=(
        "share of episodes that are A* routes with a 2 m carrot, the evaluation's task "
        "(default 0; with --resume: change it for the rest of the run)"))),
    ("--min-dwell", "min_dwell", dict(type=float, metavar="S", help=(
        "[s] the fuzzy controller's minimum time in a mode (default 0.5; evaluate with eval --min-dwell)"))),
    ("--structure", "structure", dict(type=float, metavar="P", help=(
        "share of training floors with an industrial structure (shelf rows with 2.2-3.4 m aisles, "
        "a wall with doors, a pillar grid; default 0: scattered obstacles only)"))),
    ("--site", "site", dict(metavar="MAP", help=(
        "site training: train on this deployment map (S1, S2, S3, a scenario YAML or a ROS map_server YAML) "
        "with random start-goal "
        "pairs, never its own tasks, instead of random floors; evaluate it on the map's tasks and label it so"))),
    ("--init-actor", "init_actor", dict(metavar="DIR", help=(
        "start SAC from this policy's actor (e.g. the DWA clone of `python -m experiments.imitation clone`); "
        "its state variant is used, warm-up and demonstrator envs come from the actor itself"))),
    ("--init-std", "init_std", dict(type=float, metavar="S", help=(
        "with --init-actor: the starting actor's sampling std before tanh (default 0.1)"))),
    ("--prior-weight", "prior_weight", dict(type=float, metavar="W", help=(
        "with --init-actor: keep the actor near the starting one, TD3+BC style (default 0: off)"))),
    ("--critic-warmup", "critic_warmup", dict(type=int, metavar="N", help=(
        "critic-only SAC updates before the actor learns (default 0)"))),
    ("--learning-starts", "learning_starts", dict(type=int, metavar="N", help=(
        "transitions collected before the first update (default 4000)"))),
    ("--init-alpha", "sac.init_alpha", dict(type=float, metavar="A", help=(
        "initial entropy temperature (default 0.2, the method's)"))),
)
FLAGS = {name: flag for flag, name, _ in FIELD_OPTIONS}
RESUMABLE = ("episodes", "route_frac", "updates_per_step", "time_limit_min", "max_updates")  # may change on --resume
FIXED_ON_RESUME = ("reward", "velocity_in_state", "steer_in_state", "fuzzy_in_state", "min_dwell", "structure", "site", "init_actor",
                   "init_std", "prior_weight", "critic_warmup", "learning_starts",
                   "sac.init_alpha")  # the run's state and reward


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the SAC policy on random layouts",
                       description="Train SAC (hierarchical: SAC -> fuzzy; pure: SAC -> 8 wheel commands) on the "
                       "procedural layout generator, from a recipe file and/or options. Ctrl-C keeps a usable "
                       "checkpoint; --resume DIR continues.")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="a recipe: TrainConfig's fields in YAML (e.g. services/policy/recipes/shipped.yaml, or a run's "
                        "config.json); the options below override its values, unknown keys are refused")
    p.add_argument("--out", default="runs/train", help="output directory")
    p.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR")
    p.add_argument("--force", action="store_true",
                   help="start a new run even if --out is not empty (the earlier run's files are replaced)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    for flag, name, kw in FIELD_OPTIONS:
        p.add_argument(flag, dest=name.replace(".", "_"), default=None, **kw)
    p.add_argument("--seeds", metavar="LIST", default=None,
                   help="comma-separated seeds: one run of the recipe per seed, in --out/seed<N> (not with --seed "
                        "or --resume)")
    cluster.add_option(p, "the runs (one task per run; the run directories land in --out)")
    p.set_defaults(func=run_train)

    a = sub.add_parser("ablation", help="hierarchical vs pure DRL, same settings and seeds",
                       description="Train both variants for every seed and write one figure and a table.")
    a.add_argument("--episodes", type=int, default=1000, help="episodes per run (default 1000, the README's)")
    a.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    a.add_argument("--out", default="runs/ablation")
    a.add_argument("--time-limit", type=float, default=0.0, help="minutes per run (0 = no limit)")
    a.add_argument("--max-updates", type=int, default=0, metavar="N",
                   help="stop each run at N SAC updates (0 = no limit): the same budget for both variants")
    a.add_argument("--config", default=None, metavar="RECIPE",
                   help="the recipe both variants train with (their mode, seed and the stops above set apart)")
    a.add_argument("--no-progress", action="store_true")
    cluster.add_option(a, "the runs (one task per variant and seed)")
    a.set_defaults(func=run_ablation)


def _positive(name: str, v: int | float | None) -> None:
    """Exit 2 (a bad option, as everywhere) unless ``v`` is None or > 0 (NaN is not)."""
    if v is not None and not v > 0:
        print(f"error: --{name} must be > 0, got {v}", file=sys.stderr)
        raise SystemExit(2)


def _seed_list(text: str) -> list[int] | None:
    """``--seeds``: distinct comma-separated seeds in [0, SEED_MAX], at least one (each names
    a run directory); None, the error printed, if not."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        seeds = None
    if not seeds or any(s < 0 or s > SEED_MAX for s in seeds) or len(set(seeds)) < len(seeds):
        print(f"error: --seeds must be distinct comma-separated integers in [0, {SEED_MAX}], got {text!r}",
              file=sys.stderr)
        return None
    return seeds


def _executor(address: str | None):
    """Ray's executor for ``--ray [ADDRESS]`` (a local runtime on this machine's cores, or
    the cluster at ADDRESS), or None: the runs one after another here, and Ray not imported."""
    return nullcontext(None) if address is None else cluster.runtime(address)


def _label(name: str) -> str:
    """A TrainConfig field as errors name it: the field, and its option where it has one."""
    return f"{name} ({FLAGS[name]})" if name in FLAGS else name


def run_train(args: argparse.Namespace) -> int:
    # torch loads only to train, not to build `swervenav`'s parser
    from services.policy.train import Trainer, TrainConfig, adopt_init_actor, clear_run, out_conflict

    given = {name: getattr(args, name.replace(".", "_")) for _, name, _ in FIELD_OPTIONS
             if getattr(args, name.replace(".", "_")) is not None}
    for name, bad in (("time_limit_min", lambda v: not v > 0), ("max_updates", lambda v: v < 1)):  # 0 = off: no option
        if name in given and bad(given[name]):
            bound = "> 0" if name == "time_limit_min" else ">= 1"
            print(f"error: {FLAGS[name]} must be {bound}, got {given[name]}", file=sys.stderr)
            return 2
    seeds = None
    if args.seeds is not None:
        if args.seed is not None or args.resume:
            print("error: --seeds is a sweep of new runs: not with --seed or --resume", file=sys.stderr)
            return 2
        if (seeds := _seed_list(args.seeds)) is None:
            return 2
    if args.resume and args.ray is not None:
        print("error: --resume continues a run here, not with --ray", file=sys.stderr)
        return 2
    try:
        if args.resume:
            fixed = [FLAGS[name] for name in FIXED_ON_RESUME if name in given]
            if fixed or args.config:  # the replay buffer holds states and rewards of the run's own definition
                print(f"error: {', '.join(fixed or ['--config'])} cannot change on --resume (the run's state and "
                      "reward are fixed)", file=sys.stderr)
                return 2
            cfg_file = Path(args.resume) / "config.json"
            if not cfg_file.is_file():
                print(f"error: {cfg_file}: no run to resume", file=sys.stderr)
                return 2
            cfg = TrainConfig.load(cfg_file).with_values({k: v for k, v in given.items() if k in RESUMABLE})
            out, resume = Path(args.resume), True
        else:
            cfg = (TrainConfig.load(args.config) if args.config else TrainConfig()).with_values(given)
            out, resume = Path(args.out), False
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    outs = [out] if seeds is None else [out / f"seed{s}" for s in seeds]
    problem = cfg.problem(_label)
    replaced = []
    if not resume and problem is None:
        for run_out in outs:
            conflict = out_conflict(run_out)
            if conflict and (not args.force or not run_out.is_dir()):  # a second run never silently replaces the first
                problem = conflict
                break
            if conflict:
                replaced.append(run_out)
        problem = problem or adopt_init_actor(cfg, _label)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    for run_out in replaced:  # --force
        clear_run(run_out)
    if seeds is not None or args.ray is not None:
        configs = [cfg] if seeds is None else [cfg.with_values({"seed": s}) for s in seeds]
        return _train_runs(configs, outs, args)
    trainer = Trainer(cfg, out, resume=resume, progress=not args.no_progress)
    summary = trainer.run()
    print(json.dumps(summary))
    print(f"policy: {out / 'policy.pt'}  curves: {out / 'curves.png'}  metrics: {out / 'metrics.csv'}")
    return 130 if summary["interrupted"] else 0


def _train_runs(configs: list, outs: list[Path], args: argparse.Namespace) -> int:
    """The runs of ``train --seeds`` (or one run under ``--ray``): a sweep, one job per run."""
    from services.policy.sweep import RunJob, sweep

    jobs = [RunJob(cfg.to_dict(), str(out)) for cfg, out in zip(configs, outs)]
    with _executor(args.ray) as executor:
        summaries = sweep(jobs, executor, progress=not args.no_progress)
    for out, summary in zip(outs, summaries):
        print(json.dumps({"out": str(out), **summary}))
    print(f"policies: {', '.join(str(out / 'policy.pt') for out in outs)}")
    return 130 if any(s["interrupted"] for s in summaries) else 0


def run_ablation(args: argparse.Namespace) -> int:
    from services.policy.ablation import run_ablation as run  # torch: only to train, not to build the parser
    from services.policy.train import TrainConfig

    if (seeds := _seed_list(args.seeds)) is None:
        return 2
    _positive("episodes", args.episodes)
    if not (math.isfinite(args.time_limit) and args.time_limit >= 0):
        print(f"error: --time-limit must be a finite number of minutes >= 0, got {args.time_limit}", file=sys.stderr)
        return 2
    if args.max_updates < 0:
        print(f"error: --max-updates must be >= 0, got {args.max_updates}", file=sys.stderr)
        return 2
    try:
        base = (TrainConfig.load(args.config) if args.config else TrainConfig()).with_values(
            {"max_updates": args.max_updates})
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for variant in ("hierarchical", "pure"):  # each variant's config must hold before hours of training start
        if problem := base.with_values({"mode": variant, "episodes": args.episodes}).problem(_label):
            print(f"error: {variant}: {problem}", file=sys.stderr)
            return 2
    with _executor(args.ray) as executor:
        table = run(args.episodes, seeds, Path(args.out), args.time_limit, progress=not args.no_progress,
                    base=base, executor=executor)
    print(table)
    return 0
