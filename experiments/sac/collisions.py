"""What happens before a policy's collisions on fresh routes: the actor's command, the fuzzy
layer's, the measured twist, the clearance and the critics' Q, step by step.

    python -m experiments.sac.collisions RUN_DIR [--routes 150]

RUN_DIR is a training run (its ``policy.pt`` and ``checkpoint.pt``, whose critics are
read). The routes are the fresh-route envs of ``swervenav eval --fresh-routes`` (seed 7,
one shared stream). Prints, for k = 15 ... 1 steps before each collision, the mean
|commanded v|, |rate-limited v|, |measured v|, the command along the measured motion,
the least footprint clearance, Q(s, pi(s)), Q(s, stop), the oblique mode's share and the
dwell's; then how often the actor asked to stop, and Q and speed near obstacles in
successful episodes.
"""

from __future__ import annotations

import argparse
from collections import Counter, deque

import numpy as np
import torch

from experiments.sac import critic_fit
from services.fuzzy.controller import ControllerSettings
from services.policy.fresh_routes import object_kind, route_env
from services.policy.networks import Critic, Policy
from services.sim.lidar import reduce_scan
from services.task.observation import TaskConfig, policy_state

HISTORY = 30  # steps kept per env


def critics(run: str) -> tuple[Critic, Critic]:
    """The run's two critics, from its checkpoint (eval mode: no dropout)."""
    sac = critic_fit.load(run)[0]
    return sac.q1.eval(), sac.q2.eval()


def drive(run: str, routes: int) -> list[dict]:
    """Each route's outcome, what it hit, and its last HISTORY steps."""
    pol = Policy.load(run)
    env = route_env(16, 7, policy_state(pol.meta, TaskConfig()), ControllerSettings.with_dwell(pol.meta.get("min_dwell")))
    q1, q2 = critics(run)
    lim = env.robot.limits
    obs, _ = env.reset()
    hist = [deque(maxlen=HISTORY) for _ in range(env.n)]
    res: list[dict] = []
    while len(res) < routes:
        act = pol.act(obs)
        with torch.no_grad():
            o, a = torch.as_tensor(obs), torch.as_tensor(act, dtype=torch.float32)
            q = torch.min(q1(o, a), q2(o, a)).numpy().ravel()
            stop = torch.zeros_like(a)
            qstop = torch.min(q1(o, stop), q2(o, stop)).numpy().ravel()
        _, clear = reduce_scan(env.robot, env.lidar, env.ranges)
        fuzzy = env.mapper.fuzzy
        for i in range(env.n):
            hist[i].append(dict(cmd=act[i] * lim, inner=fuzzy.twist[i].copy(), meas=env.world.twist[i].copy(),
                                mode=int(fuzzy.mode[i]), dwell=float(fuzzy.dwell_left[i]), q=float(q[i]),
                                qstop=float(qstop[i]), clear=float(clear[i])))
        obs, _, term, trunc, info = env.step(act)
        for i in np.flatnonzero(term | trunc):
            out = "success" if info["is_success"][i] else "collision" if info["collision"][i] else "timeout"
            res.append(dict(out=out, hit=info["hit"][i], h=list(hist[i])))
            hist[i].clear()
    return res[:routes]


def speed(v: np.ndarray) -> float:
    return float(np.hypot(v[0], v[1]))


def report(res: list[dict]) -> None:
    print(Counter(r["out"] for r in res))
    col = [r for r in res if r["out"] == "collision" and len(r["h"]) >= 15]
    print(f"{len(col)} collisions with >= 15 steps of history")
    print(f"{'k':>3} {'|cmd v|':>8} {'|inner v|':>9} {'|meas v|':>8} {'cmd.dir':>8} {'clear':>6} {'Q':>7} {'Qstop':>7} "
          f"{'OM':>4} {'dwell>0':>7}")
    for k in (15, 10, 7, 5, 3, 2, 1):
        hs = [r["h"][-k] for r in col]
        along = [np.dot(x["cmd"][:2], x["meas"][:2]) / max(speed(x["meas"]), 1e-6) for x in hs]
        print(f"{k:>3} {np.mean([speed(x['cmd']) for x in hs]):8.3f} {np.mean([speed(x['inner']) for x in hs]):9.3f} "
              f"{np.mean([speed(x['meas']) for x in hs]):8.3f} {np.mean(along):8.3f} {np.mean([x['clear'] for x in hs]):6.3f} "
              f"{np.mean([x['q'] for x in hs]):7.2f} {np.mean([x['qstop'] for x in hs]):7.2f} "
              f"{np.mean([x['mode'] == 1 for x in hs]):4.2f} {np.mean([x['dwell'] > 0 for x in hs]):7.2f}")
    brake = sum(any(speed(x["cmd"]) < 0.1 for x in r["h"][-5:]) for r in col)
    print(f"the actor asked |v| < 0.1 m/s in the last 5 steps: {brake} of {len(col)}")
    near = [x for r in res if r["out"] == "success" for x in r["h"] if x["clear"] < 0.15]
    if near:
        print(f"successful episodes' steps within 0.15 m of an obstacle: {len(near)}, mean Q "
              f"{np.mean([x['q'] for x in near]):.2f}, |measured v| {np.mean([speed(x['meas']) for x in near]):.3f} m/s")
    print("hits:", dict(Counter(object_kind(str(r["hit"])) for r in col)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a training run's directory")
    ap.add_argument("--routes", type=int, default=150)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    report(drive(args.run, args.routes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
