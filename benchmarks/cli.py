"""`swervenav bench <part>`: print a table of measured figures, `--json` for scripts."""

from __future__ import annotations

import argparse
import importlib
import json

PARTS = {
    "fuzzy": "benchmarks.bench_fuzzy",
    "sim": "benchmarks.bench_sim",
    "policy": "benchmarks.bench_policy",
    "loop": "benchmarks.bench_loop",
    "load": "benchmarks.bench_load",
    "estop": "benchmarks.bench_estop",
    "record": "benchmarks.bench_record",
    "ray": "benchmarks.bench_ray",  # needs the cluster extra
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures",
                       description="Run one benchmark; each prints ours beside its peer as a ratio.")
    p.add_argument("part", choices=sorted(PARTS), help="what to measure")
    p.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        module = importlib.import_module(PARTS[args.part])
    except ModuleNotFoundError as exc:
        print(f"error: benchmark '{args.part}' is not available: {exc}")
        return 2
    figures = module.measure(quick=args.quick)
    print(json.dumps(figures, indent=2) if args.json else module.render(figures))
    return 0
