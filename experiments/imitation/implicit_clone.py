"""Experiment, not the method and not shipped: an implicit clone of the state-only DWA.

The method's actor regresses a twist; this one ranks the twists DWA itself could take. A
scorer f(s, a) (2 x 512 over the 48-value state, then a 256-wide head per candidate twist
a) scores every twist of DWA's realisable dynamic window at s (the 7 x 5 x 5 grid around
the measured twist, projected onto what the fuzzy controller drives:
``services/planner/dwa.py``), and a second output g(s, a) predicts whether DWA would find
that twist admissible (its footprint roll-out keeps the margin). The driver takes

    a* = argmax_{a in W(s), sigmoid(g(s, a)) > 0.5} f(s, a)   (the likeliest admissible a if none passes)

Trained on recorded states (``clone --save-data``) labelled offline by the state-only
DWA (``experiments/imitation/relabel.py``): a softmax over each state's window against DWA's
cost-softmax over its admissible twists, plus the admissibility's cross-entropy,

    L = -sum_j p_j log softmax_j f(s, a_j) + w_adm * BCE(g(s, a_j), ok_j),
    p_j = ok_j exp(-(J_j - J*) / T) / Z,  J* = min over the admissible J_j.

See LOG.md, session 19, for what it reached. Usage:

    python -m experiments.imitation implicit windows --data runs/sec01/data.npz --out runs/win.npz --workers 2
    python -m experiments.imitation implicit fit --data runs/sec01/data.npz --windows runs/win.npz --seed 0 --out runs/ibc0.pt
    python -m experiments.imitation implicit eval --model runs/ibc0.pt --json runs/ibc0.json

``eval`` drives it as the evaluation's registered driver ``implicit`` (``proposed[implicit]``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from experiments.imitation.pool import ordered_map
from experiments.imitation.relabel import expert, state_context
from services import evaluate as ev
from services.common.robot import default_robot
from services.fuzzy.controller import ModeSelector, target_wheels_batch
from services.planner.dwa import DWAParams, dynamic_window
from services.task.observation import TaskConfig

WINDOW = 175  # padded window width: DWA's grid has 7 x 5 x 5 twists (+ current and stop; fewer once projected)


class Scorer(nn.Module):
    """(B, 48) states, (B, C, 3) candidate twists over the limits -> (B, C, 2): score f, admissibility logit g."""

    def __init__(self, obs_dim: int = 48, hidden: int = 512, head: int = 256):
        super().__init__()
        self.enc = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.u = nn.Linear(hidden, head)
        self.v = nn.Linear(3, head, bias=False)  # the state's features once, the twist's per candidate
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(head, head), nn.ReLU(), nn.Linear(head, 2))

    def forward(self, obs: torch.Tensor, cands: torch.Tensor) -> torch.Tensor:
        return self.head(self.u(self.enc(obs))[:, None, :] + self.v(cands))


def candidates(obs: np.ndarray, robot, params, selector, dt: float = 0.1) -> np.ndarray:
    """(C, 3) DWA's realisable window at a 48-value state, over the limits (as DWAPlanner.act builds it)."""
    s = dynamic_window(robot, params, np.asarray(obs[41:44], dtype=float) * robot.limits, dt)
    return np.unique(target_wheels_batch(selector, s)[4].round(6), axis=0) / robot.limits


def _window_chunk(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    view, task = expert(), TaskConfig()
    robot = view.robot
    n = len(obs)
    samples = np.zeros((n, WINDOW, 3), np.float16)
    cost = np.full((n, WINDOW), np.inf, np.float32)
    ok = np.zeros((n, WINDOW), bool)
    for i, o in enumerate(obs):
        view.reset()
        view.act(state_context(o, robot, task))
        last = view.inner.last
        k = len(last["samples"])
        samples[i, :k] = last["samples"] / robot.limits
        cost[i, :k], ok[i, :k] = last["cost"], last["admissible"]
    return samples, cost, ok


def windows(a: argparse.Namespace) -> None:
    """Every recorded state's scored window: samples (N, 175, 3), cost (inf: padding), admissible."""
    obs = np.load(a.data)["obs"]
    chunks = [obs[i:i + 2000] for i in range(0, len(obs), 2000)]
    parts = []
    with ordered_map(a.workers) as run_map:
        for part in tqdm(run_map(_window_chunk, chunks), total=len(chunks), desc="windows", unit="chunk"):
            parts.append(part)
    np.savez(a.out, **{k: np.concatenate([p[i] for p in parts]) for i, k in enumerate(("samples", "cost", "ok"))})


def fit(a: argparse.Namespace) -> None:
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    d, w = np.load(a.data), np.load(a.windows)
    obs, act = d["obs"], d["act"]
    samples, cost, ok = w["samples"].astype(np.float32), w["cost"], w["ok"]
    real = np.isfinite(cost)
    width = int(real.sum(1).max())
    order = np.argsort(~real, axis=1, kind="stable")[:, :width]  # the real twists first, less padding to score
    samples = np.take_along_axis(samples, order[..., None], axis=1)
    cost, ok, real = (np.take_along_axis(x, order, axis=1) for x in (cost, ok, real))
    adm = ok & real
    c = np.where(adm, cost, np.inf)
    c_min = c.min(1, keepdims=True)
    target = np.where(adm, np.exp(-(c - np.where(np.isfinite(c_min), c_min, 0.0)) / a.temperature), 0.0)
    none = ~adm.any(1)  # DWA backs out with its clearest twist: the recorded label stands in
    near = np.argmin(np.abs(samples - act[:, None, :]).sum(-1) + np.where(real, 0.0, 1e9), axis=1)
    target[none] = 0.0
    target[none, near[none]] = 1.0
    target /= target.sum(1, keepdims=True)
    rng = np.random.default_rng(a.seed)
    val = rng.random(len(obs)) < 0.05
    train = torch.as_tensor(np.flatnonzero(~val))
    O, S, M, Y, A = (torch.as_tensor(x) for x in (obs, samples, real, target.astype(np.float32), adm.astype(np.float32)))
    model = Scorer(obs.shape[1])
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps)
    gen = torch.Generator().manual_seed(a.seed)
    t0 = time.monotonic()
    for step in range(a.steps):
        i = train[torch.randint(len(train), (a.batch,), generator=gen)]
        out = model(O[i], S[i])
        ce = -(Y[i] * torch.log_softmax(out[..., 0].masked_fill(~M[i], -1e9), 1)).sum(1).mean()
        bce = nn.functional.binary_cross_entropy_with_logits(out[..., 1], A[i], reduction="none")
        loss = ce + a.w_adm * (bce * M[i]).sum() / M[i].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 2000 == 0 or step == a.steps - 1:
            vi = torch.as_tensor(np.flatnonzero(val)[:4000])
            with torch.no_grad():
                pick = pick_batch(model(O[vi], S[vi]), M[vi])
            rows = torch.arange(len(vi))
            print(f"step {step}: loss {loss.item():.3f}, held-out states: DWA's twist {(Y[vi].argmax(1) == pick).float().mean():.3f}, "
                  f"admissible {A[vi][rows, pick].mean():.3f} ({time.monotonic() - t0:.0f} s)", flush=True)
    torch.save(model.state_dict(), a.out)


def pick_batch(out: torch.Tensor, real: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """(B,) the candidate a* each state takes (module docstring)."""
    p = torch.sigmoid(out[..., 1]).masked_fill(~real, -1.0)
    passes = p > threshold
    best = out[..., 0].masked_fill(~passes, -1e9).argmax(1)
    return torch.where(passes.any(1), best, p.argmax(1))


class ImplicitDriver:
    """The scorer behind the local planner interface (``ctx.obs``: the 48-value state)."""

    def __init__(self, model_path: str, threshold: float = 0.5):
        torch.set_num_threads(1)
        self.state = TaskConfig(velocity_in_state=True, steer_in_state=True)
        self.robot, self.params = default_robot(), DWAParams.load()
        self.selector = ModeSelector(self.robot)
        self.model = Scorer()
        self.model.load_state_dict(torch.load(model_path))
        self.model.eval()
        self.threshold = threshold

    def reset(self) -> None:
        pass

    def act(self, ctx) -> np.ndarray:
        c = candidates(ctx.obs, self.robot, self.params, self.selector, ctx.dt)
        with torch.no_grad():
            out = self.model(torch.as_tensor(ctx.obs, dtype=torch.float32)[None], torch.as_tensor(c, dtype=torch.float32)[None])
        k = int(pick_batch(out, torch.ones(1, len(c), dtype=torch.bool), self.threshold)[0])
        return c[k] * self.robot.limits  # [m/s, m/s, rad/s], as DWA returns it


def evaluate(a: argparse.Namespace) -> None:
    # the proposed method's slot drives the scorer (registered here: forked workers inherit it)
    ev.register_driver("implicit", lambda cfg, robot: ImplicitDriver(a.model, a.threshold))
    scenarios = ["S1", "S2", "S3"] if a.scenario == "all" else [a.scenario]
    cfg = ev.EvalConfig(backend=a.backend, min_dwell=a.min_dwell, driver="implicit")
    res, _ = ev.evaluate("proposed", scenarios, a.trials, a.seed, cfg, a.workers, progress=True)
    print(ev.format_table(res))
    print("successes:", {k: v["successes"] for k, v in res.items()}, sum(v["successes"] for v in res.values()))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m experiments.imitation implicit", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("windows", help="score every recorded state's DWA window (state-only DWA)")
    w.add_argument("--data", required=True)
    w.add_argument("--out", required=True)
    w.add_argument("--workers", type=int, default=2)
    f = sub.add_parser("fit", help="fit the scorer")
    f.add_argument("--data", required=True)
    f.add_argument("--windows", required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--steps", type=int, default=8000)
    f.add_argument("--batch", type=int, default=256)
    f.add_argument("--lr", type=float, default=3e-4)
    f.add_argument("--temperature", type=float, default=0.03)
    f.add_argument("--w-adm", type=float, default=1.0)
    f.add_argument("--threads", type=int, default=2)
    e = sub.add_parser("eval", help="drive S1-S3 with it (seed + k for task k, as `swervenav eval`)")
    e.add_argument("--model", required=True)
    e.add_argument("--scenario", default="all")
    e.add_argument("--trials", type=int, default=None)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--backend", default="fast", choices=("fast", "pybullet"))
    e.add_argument("--min-dwell", type=float, default=None)
    e.add_argument("--threshold", type=float, default=0.5)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--json", default=None)
    a = p.parse_args(argv)
    {"windows": windows, "fit": fit, "eval": evaluate}[a.cmd](a)


if __name__ == "__main__":
    main()
