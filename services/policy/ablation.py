"""Ablation: hierarchical (SAC -> fuzzy -> wheels) vs pure DRL (SAC -> 8 wheel commands).

Both variants train with identical settings, seeds and layouts. Outputs in ``out``:
one run directory per (variant, seed), ``ablation.png`` (return, success rate and Q
estimate per episode: mean over seeds, shaded min-max spread) and ``ablation.md`` /
``ablation.json`` with, per variant: episodes to reach 80 % success (50-episode
moving average; "never" if not reached), final success rate (last 100 episodes),
mean drag per step [m/s] (wheel slippage), mean |jerk| of the body [m/s^3].
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.common import atomic
from services.common.fanout import Executor
from services.policy.sweep import RunJob, sweep
from services.policy.train import TrainConfig, read_metrics, smooth

VARIANTS = ("hierarchical", "pure")


def episodes_to(success: np.ndarray, level: float = 0.8, window: int = 50) -> float:
    """First episode at which the moving success rate reaches ``level`` (nan if never)."""
    s = smooth(success, window)
    hit = np.flatnonzero((s >= level) & (np.arange(len(s)) >= window - 1))
    return float(hit[0] + 1) if len(hit) else float("nan")


def summarise(runs: dict[str, list[dict[str, np.ndarray]]]) -> dict[str, dict[str, float]]:
    out = {}
    for variant, ms in runs.items():
        out[variant] = {
            "episodes_to_80": float(np.nanmean([episodes_to(m["success"]) for m in ms])) if any(
                np.isfinite(episodes_to(m["success"])) for m in ms) else float("nan"),
            "reached_80": int(sum(np.isfinite(episodes_to(m["success"])) for m in ms)),
            "final_success": float(np.mean([m["success"][-100:].mean() for m in ms])),
            "drag": float(np.mean([m["drag"].mean() for m in ms])),
            "jerk": float(np.mean([m["jerk"].mean() for m in ms])),
            "seeds": len(ms),
        }
    return out


def table(summary: dict[str, dict[str, float]]) -> str:
    rows = ["| variant | episodes to 80 % SR | final SR (last 100) | mean drag [m/s] | mean jerk [m/s^3] |",
            "|---|---|---|---|---|"]
    for v, s in summary.items():
        e80 = "never" if not np.isfinite(s["episodes_to_80"]) else f"{s['episodes_to_80']:.0f} ({s['reached_80']}/{s['seeds']} seeds)"
        rows.append(f"| {v} | {e80} | {100 * s['final_success']:.1f} % | {s['drag']:.4f} | {s['jerk']:.3f} |")
    h, p = summary.get("hierarchical"), summary.get("pure")
    if h and p:
        rows.append("")
        rows.append(f"pure / hierarchical: drag x{p['drag'] / max(h['drag'], 1e-12):.1f}, "
                    f"jerk x{p['jerk'] / max(h['jerk'], 1e-12):.2f}, final SR {100 * p['final_success']:.1f} % vs "
                    f"{100 * h['final_success']:.1f} %")
    return "\n".join(rows)


def plot(runs: dict[str, list[dict[str, np.ndarray]]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for variant, ms in runs.items():
        n = min(len(m["episode"]) for m in ms)
        if n == 0:
            continue
        for ax, key in zip(axes, ("return", "success", "q")):
            ys = np.stack([smooth(m[key][:n], 50) if key != "q" else m[key][:n] for m in ms])
            seen = ~np.isnan(ys).all(axis=0)  # Q is NaN before the first update: no point there
            ep, ys = np.arange(1, n + 1)[seen], ys[:, seen]
            ax.plot(ep, np.nanmean(ys, 0), label=variant, lw=2)
            ax.fill_between(ep, np.nanmin(ys, 0), np.nanmax(ys, 0), alpha=0.2)
    for ax, title in zip(axes, ("episode return (50-ep avg)", "success rate (50-ep avg)", "Q estimate")):
        ax.set_title(title)
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("Ablation: hierarchical (SAC + fuzzy) vs pure DRL (mean, min-max over seeds)")
    fig.tight_layout()
    with atomic.atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run_ablation(episodes: int, seeds: list[int], out: Path, time_limit_min: float = 0.0,
                 progress: bool = True, base: TrainConfig | None = None, executor: Executor | None = None) -> str:
    """Train both variants for every seed (one run each, on ``executor``: default one after
    another here; ``ablation --ray``: Ray tasks), then the figure and table (:func:`report`)."""
    out.mkdir(parents=True, exist_ok=True)
    base_cfg = (base or TrainConfig()).to_dict()
    jobs = [RunJob({**base_cfg, "mode": variant, "seed": seed, "episodes": episodes, "time_limit_min": time_limit_min},
                   str(out / f"{variant}_seed{seed}")) for seed in seeds for variant in VARIANTS]
    sweep(jobs, executor, progress)
    return report(out, seeds)


def policy_episodes(m: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows the policy drove (the demonstrator's warm-up episodes left out)."""
    keep = m["demo"] == 0
    return {k: v[keep] for k, v in m.items()}


def report(out: Path, seeds: list[int]) -> str:
    """Figure and table from the run directories in ``out``."""
    runs = {v: [policy_episodes(read_metrics(out / f"{v}_seed{s}" / "metrics.csv")) for s in seeds] for v in VARIANTS}
    summary = summarise(runs)
    plot(runs, out / "ablation.png")
    text = table(summary)
    atomic.write_text(out / "ablation.md", text + "\n")
    atomic.write_text(out / "ablation.json", json.dumps(summary, indent=2))
    return text
