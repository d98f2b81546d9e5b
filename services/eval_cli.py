"""`swervenav eval`: the method's table (PP, AS, PE, SR) for a method on scenarios."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from contextlib import nullcontext
from pathlib import Path

from services.common import atomic, cluster
from services.common.args import SEED, integer
from services.common.robot import ConfigError
from services.evaluate import (METHODS, EvalConfig, compare_table, driver_names, evaluate, format_table, plot_trials,
                               save_json)
from services.planner.astar import PlanningError
from services.sim.scenario import base_name, load_scenario


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a method on S1/S2/S3 (the method's table)",
                       description="Run every task (or --trials N) of each scenario with A* waypoints + the local "
                       "method + the fuzzy controller, and print PP, AS, PE, SR, drag, jerk and mode shares.")
    p.add_argument("--method", choices=METHODS, default="proposed")
    p.add_argument("--scenario", default="all", help="S1, S2, S3, all, or a scenario YAML path")
    p.add_argument("--trials", type=int, default=None, help="tasks per scenario (default: all)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--backend", choices=("pybullet", "fast"), default=None,
                   help="the simulator (default pybullet; --fresh-routes: fast only)")
    p.add_argument("--policy", default=None, help="policy directory for 'proposed' (default: the shipped one)")
    p.add_argument("--json", metavar="OUT", default=None, help="write the results as JSON")
    p.add_argument("--plots", metavar="DIR", default=None, help="trajectory and comparison plots")
    p.add_argument("--workers", type=integer(1), default=2,
                   help="parallel processes (with --ray and no ADDRESS: the local Ray runtime's CPUs)")
    cluster.add_option(p, "the trials (one task per scenario x task x method)")
    p.add_argument("--lookahead", type=float, default=None, help="[m] local goal distance along the A* path")
    p.add_argument("--shield", nargs="?", const="on", default=None, choices=("on", "dwa"),
                   help="proposed: the safety shield between the policy and the fuzzy controller; "
                   "'dwa': DWA drives for a while wherever the policy's command fails the shield's check "
                   "(services/planner/shield.yaml; not part of the method)")
    p.add_argument("--min-dwell", type=float, default=None, metavar="S",
                   help="[s] the fuzzy controller's minimum time in a mode (default: ControllerSettings', 0.5)")
    p.add_argument("--clearance-weight", type=float, default=None, metavar="W",
                   help="A*'s extra cost near obstacles (default: GlobalPlanner's, 4; 0: the shortest path)")
    p.add_argument("--dwa-margin", type=float, default=None, metavar="M",
                   help="[m] dwa: least footprint clearance of an admissible trajectory (default: dwa.yaml's, 0.1)")
    p.add_argument("--dwa-view", choices=("points", "sectors"), default="points",
                   help="dwa: plan on the LiDAR points, or only on the policy's 36 sector clearances (what the "
                        "policy sees; the imitation experiments' state-only expert)")
    p.add_argument("--dock", type=float, default=None, metavar="S",
                   help="[s] after arriving, the final approach onto the goal for up to S s (to 0.05 m), then brake; "
                        "PP is measured at rest (default: EvalConfig's, 3; 0: brake on arrival)")
    if len(driver_names()) > 1:  # drivers registered by an experiment (python -m experiments.imitation eval)
        p.add_argument("--driver", choices=driver_names(), default="policy",
                       help="proposed: drive a registered driver in the policy's place (a diagnostic, not the method)")
    p.add_argument("--compare", action="store_true",
                   help="all four methods on all scenarios (S3 also with blind movers), Markdown table")
    p.add_argument("--movers", choices=("reactive", "blind", "both"), default=None,
                   help="workers and carts: reactive (the scenario's default), blind (they follow their loops "
                        "whatever stands there), or both as separate rows (default with --compare)")
    p.add_argument("--fresh-routes", type=integer(1), default=None, metavar="N",
                   help="in-distribution success instead: the policy and DWA on N fresh routes drawn like the "
                        "training ones (fast backend; --policy, --seed, --json apply)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def with_movers(scenarios: list[str], movers: str | None) -> list[str]:
    """The scenario references to run: ``S3:blind`` for blind movers; ``both`` adds a blind
    run after each scenario that has movers."""
    if movers is None:
        return scenarios
    out = []
    for ref in scenarios:
        has = bool(load_scenario(ref).dynamic)
        if movers == "blind" and has:
            out.append(f"{base_name(ref)}:blind")
        elif movers == "both" and has:
            out += [base_name(ref), f"{base_name(ref)}:blind"]
        else:
            out.append(ref)
    return out


def runtime(address: str | None, workers: int):
    """Ray's executor for ``--ray [ADDRESS]`` (a local runtime of ``workers`` CPUs, or the
    cluster at ADDRESS), or None (no ``--ray``: the local pool, and Ray is not imported)."""
    return nullcontext(None) if address is None else cluster.runtime(address, workers)


def run_fresh_routes(args: argparse.Namespace) -> int:
    """``--fresh-routes N``: the policy's and DWA's tally on N fresh training-like routes."""
    from services.evaluate import DEFAULT_POLICY
    from services.policy.fresh_routes import fresh_routes, format_routes
    from services.policy.networks import PolicyError

    t0 = time.perf_counter()
    policy = str(args.policy or DEFAULT_POLICY)
    try:
        results = [fresh_routes(m, args.fresh_routes, args.seed, policy=policy if m == "proposed" else None,
                                progress=not args.no_progress) for m in ("proposed", "dwa")]
    except PolicyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_routes(results))
    if args.json:
        atomic.write_text(Path(args.json), json.dumps([r.to_dict() for r in results], indent=2) + "\n")
    print(f"drove {2 * args.fresh_routes} fresh routes (seed {args.seed}) in {time.perf_counter() - t0:.0f} s")
    return 0


def run(args: argparse.Namespace) -> int:
    from services.policy.networks import PolicyError  # torch: not loaded to build the CLI's parser

    if args.fresh_routes is not None:
        if args.backend not in (None, "fast"):
            print(f"error: --fresh-routes drives the fast backend (the training env), not --backend {args.backend}",
                  file=sys.stderr)
            return 2
        return run_fresh_routes(args)

    if args.trials is not None and args.trials <= 0:
        print(f"error: --trials must be > 0, got {args.trials}", file=sys.stderr)
        return 2
    scenarios = ["S1", "S2", "S3"] if args.scenario == "all" or args.compare else [args.scenario]
    try:
        scenarios = with_movers(scenarios, args.movers or ("both" if args.compare else None))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = EvalConfig(backend=args.backend or "pybullet")
    if args.policy:
        cfg.policy = args.policy
    if args.dock is not None:
        if not (math.isfinite(args.dock) and args.dock >= 0):
            print(f"error: --dock must be >= 0, got {args.dock}", file=sys.stderr)
            return 2
        cfg.dock_time = args.dock
    if args.lookahead is not None:
        if not (math.isfinite(args.lookahead) and args.lookahead > 0):
            print(f"error: --lookahead must be > 0 and finite, got {args.lookahead}", file=sys.stderr)
            return 2
        cfg.lookahead = args.lookahead
    if args.shield and not (args.compare or args.method == "proposed"):
        print(f"error: --shield applies to --method proposed, not {args.method}", file=sys.stderr)
        return 2
    cfg.shield = args.shield or False
    driver = getattr(args, "driver", "policy")
    if driver != "policy" and (args.compare or args.method != "proposed" or args.shield):
        print("error: --driver applies to --method proposed without --shield or --compare", file=sys.stderr)
        return 2
    if driver != "policy" and args.ray is not None:  # a registered driver lives in this process only
        print("error: --driver runs in this process, not with --ray", file=sys.stderr)
        return 2
    cfg.driver = driver
    if args.min_dwell is not None:
        if not (math.isfinite(args.min_dwell) and args.min_dwell >= 0):
            print(f"error: --min-dwell must be >= 0 and finite, got {args.min_dwell}", file=sys.stderr)
            return 2
        cfg.min_dwell = args.min_dwell
    if args.clearance_weight is not None:
        if not (math.isfinite(args.clearance_weight) and args.clearance_weight >= 0):
            print(f"error: --clearance-weight must be >= 0 and finite, got {args.clearance_weight}",
                  file=sys.stderr)
            return 2
        cfg.clearance_weight = args.clearance_weight
    if args.dwa_margin is not None:
        if not (args.dwa_margin >= 0 and math.isfinite(args.dwa_margin)):
            print(f"error: --dwa-margin must be a finite value >= 0, got {args.dwa_margin}", file=sys.stderr)
            return 2
        cfg.dwa_margin = args.dwa_margin
    cfg.dwa_view = args.dwa_view
    methods = list(METHODS) if args.compare else [args.method]
    t0 = time.perf_counter()
    all_results, all_trials = {}, []
    try:
        with runtime(args.ray, args.workers) as executor:
            for method in methods:
                res, trials = evaluate(method, scenarios, args.trials, args.seed, cfg, args.workers,
                                       not args.no_progress, executor)
                all_results[method] = res
                all_trials += trials
                print(format_table(res))
    except (PolicyError, PlanningError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.compare:
        table = compare_table(all_results)
        print("\n" + table)
        out = Path(args.plots or ".") / "compare.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_text(out, table + "\n")
    if args.json:
        save_json(all_results if args.compare else all_results[args.method], args.json)
    if args.plots:
        plot_trials(all_trials, Path(args.plots), all_results)
    where = "" if args.ray is None else ", on Ray"
    print(f"evaluated {len(all_trials)} trials in {time.perf_counter() - t0:.0f} s ({cfg.backend} backend{where})")
    return 0
