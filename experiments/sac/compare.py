"""Training curves of several runs side by side: success against env steps, by recipe.

    python -m experiments.sac.compare arrival=runs/arrival_s0,runs/arrival_s1 modes=runs/modes_s0,... \
        [--bin 50000] [--plot experiments/sac/compare.png]

Prints, per recipe and per bin of ``--bin`` env steps, the share of the policy's own
episodes (not the demonstrator's) that reached the goal, each seed's and their mean, and
draws the same as a figure. A seed that has not reached a bin shows "-".
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from services.policy.train import read_metrics


def binned_success(run: Path, width: int) -> dict[int, float]:
    """{bin end (env steps): success share of the policy's episodes ending in that bin}."""
    m = read_metrics(run / "metrics.csv")
    keep = m["demo"] == 0
    steps, ok = m["env_steps"][keep], m["success"][keep]
    out = {}
    for b in np.unique(np.ceil(steps / width).astype(int)):
        sel = np.ceil(steps / width).astype(int) == b
        if sel.sum() >= 5:
            out[int(b * width)] = float(ok[sel].mean())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("groups", nargs="+", help="NAME=RUN_DIR[,RUN_DIR...]")
    ap.add_argument("--bin", type=int, default=50_000, help="env steps per bin")
    ap.add_argument("--plot", default=None, help="PNG to draw the curves into")
    args = ap.parse_args(argv)
    groups = {}
    for g in args.groups:
        name, _, dirs = g.partition("=")
        groups[name] = {Path(d).name: binned_success(Path(d), args.bin) for d in dirs.split(",")}
    ends = sorted({b for runs in groups.values() for r in runs.values() for b in r})
    print("| recipe | run | " + " | ".join(f"{e // 1000}k" for e in ends) + " |")
    print("|---|---|" + "---|" * len(ends))
    for name, runs in groups.items():
        for run, r in runs.items():
            print(f"| {name} | {run} | " + " | ".join(f"{r[e]:.2f}" if e in r else "-" for e in ends) + " |")
        means = [np.mean([r[e] for r in runs.values() if e in r]) if any(e in r for r in runs.values()) else None
                 for e in ends]
        print(f"| {name} | mean | " + " | ".join("-" if v is None else f"{v:.2f}" for v in means) + " |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for (name, runs), colour in zip(groups.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
            for i, r in enumerate(runs.values()):
                ax.plot(list(r), list(r.values()), color=colour, alpha=0.8, lw=1.2, label=name if i == 0 else None)
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"training success (per {args.bin // 1000}k steps)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
        print(f"figure: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
