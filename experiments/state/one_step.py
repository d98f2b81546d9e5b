"""How well does a one-step model predict the next state from (state, action)? The 41, 48 and 56-value states.

A state is Markov when (s, a) fixes the distribution of the next state. The method's 41
values hide the low level: the measured twist and wheel angles (the 48-value variant adds
them) and the fuzzy layer's own state, its mode, the dwell that holds it there and its
rate-limited command (``fuzzy_in_state``; all together ``TaskConfig.markov()``, 56
values). This script measures what each state leaves unpredictable:

1. it collects transitions on :class:`services.task.vector.FastVecNav` (random-layout
   pool, the warm-up demonstrator :func:`services.policy.train.demo_action`: towards the
   goal plus Gaussian noise, and held random actions in a share of 10-step segments,
   through a fuzzy controller with a long dwell), always in the 56-value state, whose
   first 41 and 48 values are the smaller states;
2. it fits one-step models f(s, a) -> the next measured body twist (vx, vy, wz) and the
   next state's twist part (clip(v / v_max, -1, 1)) on the transitions of 3/4 of the
   envs: ridge regression on [s, a] (linear), on [s, a, s (x) a] (bilinear: a mode
   one-hot times the action is how a mode gates the command), and a small MLP;
3. it reports, on the other envs' transitions (held out whole, so no episode is on both
   sides), R^2 = 1 - SSE / SST per component and the RMSE in m/s and rad/s, and the R^2
   of the change, 1 - SSE / sum (dv - mean dv)^2 with dv = v' - v: the same errors
   against the variance of what the step changed, not of the twist itself; and the
   RMSE on the steps where the fuzzy layer's preferred mode differed from the one it
   drove (held by the dwell or the hysteresis) against the rest.

A diagnostic row adds the wheels' rim speeds, which the fast sim ramps at its wheel
acceleration (``FastWorld.wheel_accel``) and no state holds: with them the next twist is
a function of (s, a) (up to the state's float32 rounding), so what error remains there is
the models', not the state's.

    python -m experiments.state.one_step [--steps 20000] [--envs 16] [--dwell 2.0]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from services.common.robot import default_robot
from services.fuzzy.controller import ControllerSettings
from services.policy.train import demo_action
from services.task.observation import TaskConfig
from services.task.vector import FastVecNav, PoolConfig, layout_pool

STATES = {"41 (method)": 41, "48 (+twist, steer)": 48, "56 (markov)": 56}
PRIVILEGED = "56 + rim speeds (privileged)"  # a diagnostic: the sim's one state beyond the 56 values
TWIST = slice(41, 44)  # the measured twist's values in the 48 and 56-value states
COMMAND = slice(53, 56)  # the fuzzy layer's rate-limited command in the 56-value state
AXES = ("vx", "vy", "wz")


@dataclass
class Transitions:
    """T transitions (s, a, s') collected in the 56-value state."""

    obs: np.ndarray  # (T, 56) the state the action was taken in
    act: np.ndarray  # (T, 3) the action over the limits
    twist0: np.ndarray  # (T, 3) [m/s, m/s, rad/s] the measured body twist before the step
    speed0: np.ndarray  # (T, 4) [m/s] the wheels' rim speeds before the step (the sim's, not in any state)
    twist: np.ndarray  # (T, 3) [m/s, m/s, rad/s] ... and after it
    next_obs: np.ndarray  # (T, 56) the state after the step (a finished episode's last one)
    env: np.ndarray  # (T,) the env it came from
    held: np.ndarray  # (T,) the fuzzy layer drove another mode than the one it preferred


def collect(steps: int, envs: int, layouts: int, dwell: float, noise: float, seed: int,
            random_share: float = 0.3, hold: int = 10) -> Transitions:
    """``steps`` transitions (rounded up to whole vector steps) of the noisy demonstrator.

    In ``hold``-step segments, each env drives a uniform random action held for the
    segment with probability ``random_share``, else the demonstrator: the demonstrator
    alone never asks for a turn (its wz is noise), so SM and OM would be nearly all.
    """
    robot = default_robot()
    pool = layout_pool(robot, PoolConfig(layouts=layouts, tasks_per_layout=4, seed=seed))
    env = FastVecNav(envs, pool=pool, task_config=TaskConfig.markov(), seed=seed,
                     controller=ControllerSettings.with_dwell(dwell))
    rng, fuzzy = np.random.default_rng(seed), env.mapper.fuzzy
    accel = np.array([robot.ax_max, robot.ay_max, robot.awz_max]) * env.cfg.dt  # the ramp's step [m/s, m/s, rad/s]
    obs, _ = env.reset(seed=seed)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in Transitions.__dataclass_fields__}
    held_action = np.zeros((envs, 3), dtype=np.float32)
    use_held = np.zeros(envs, dtype=bool)
    for k in range(math.ceil(steps / envs)):
        if k % hold == 0:
            use_held = rng.random(envs) < random_share
            held_action = rng.uniform(-1.0, 1.0, (envs, 3)).astype(np.float32)
        act = np.where(use_held[:, None], held_action, demo_action(env, obs, rng, noise))
        twist0, speed0 = env.world.twist.copy(), env.world.speed / robot.wheel_speed_max
        # The command the fuzzy layer selects on in this step: its ramp one step on from the state's.
        u = obs[:, COMMAND] * robot.limits
        u = u + np.clip(act * robot.limits - u, -accel, accel)
        preferred = fuzzy.selector.select_batch(u)[0]
        nxt, _, _, _, info = env.step(act)
        for k, v in (("obs", obs), ("act", act), ("twist0", twist0), ("speed0", speed0), ("twist", info["twist"]),
                     ("next_obs", info["final_obs"]), ("env", np.arange(envs)), ("held", preferred != info["mode"])):
            rec[k].append(np.asarray(v))
        obs = nxt
    return Transitions(**{k: np.concatenate(v) for k, v in rec.items()})


# ---- models ----------------------------------------------------------------------------
def features(s: np.ndarray, a: np.ndarray, bilinear: bool) -> np.ndarray:
    """[s, a] or [s, a, s (x) a] (T, n + 3 [+ 3 n])."""
    if not bilinear:
        return np.concatenate([s, a], axis=1)
    return np.concatenate([s, a, (s[:, :, None] * a[:, None, :]).reshape(len(s), -1)], axis=1)


class Ridge:
    """Ridge regression on standardised features with an unpenalised bias:
    W = argmin |X W - Y|^2 + lam |W|^2, lam chosen on a validation split."""

    LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)

    def fit(self, x: np.ndarray, y: np.ndarray, val: np.ndarray) -> "Ridge":
        self.mean, self.std = x.mean(axis=0), x.std(axis=0) + 1e-8
        best = min(self.LAMBDAS, key=lambda lam: sse(self._solve(x[~val], y[~val], lam).predict(x[val]), y[val]))
        self.lam = best
        return self._solve(x, y, best)

    def _solve(self, x: np.ndarray, y: np.ndarray, lam: float) -> "Ridge":
        z = np.hstack([(x - self.mean) / self.std, np.ones((len(x), 1))])
        reg = lam * np.eye(z.shape[1])
        reg[-1, -1] = 0.0
        self.w = np.linalg.solve(z.T @ z + reg, z.T @ y)
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.hstack([(x - self.mean) / self.std, np.ones((len(x), 1))]) @ self.w


class MLP:
    """(s, a) -> y: 2 x ``hidden`` ReLU layers, Adam, MSE on standardised targets, ``epochs`` passes."""

    def __init__(self, hidden: int = 128, epochs: int = 40, seed: int = 0):
        self.hidden, self.epochs, self.seed = hidden, epochs, seed

    def fit(self, x: np.ndarray, y: np.ndarray, val: np.ndarray) -> "MLP":
        del val  # a fixed budget, no selection
        torch.manual_seed(self.seed)
        self.xm, self.xs = x.mean(axis=0), x.std(axis=0) + 1e-8
        self.ym, self.ys = y.mean(axis=0), y.std(axis=0) + 1e-8
        xt = torch.as_tensor((x - self.xm) / self.xs, dtype=torch.float32)
        yt = torch.as_tensor((y - self.ym) / self.ys, dtype=torch.float32)
        h = self.hidden
        self.net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], h), torch.nn.ReLU(), torch.nn.Linear(h, h),
                                       torch.nn.ReLU(), torch.nn.Linear(h, y.shape[1]))
        opt = torch.optim.Adam(self.net.parameters(), lr=1e-3, weight_decay=1e-5)
        gen = torch.Generator().manual_seed(self.seed)
        for _ in range(self.epochs):
            for idx in torch.randperm(len(xt), generator=gen).split(256):
                loss = torch.nn.functional.mse_loss(self.net(xt[idx]), yt[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = self.net(torch.as_tensor((x - self.xm) / self.xs, dtype=torch.float32)).numpy()
        return out * self.ys + self.ym


def sse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum((pred - y) ** 2))


def r2(pred: np.ndarray, y: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
    """Per column 1 - SSE / SST, SST the variance of ``ref`` (default ``y``) about its mean."""
    ref = y if ref is None else ref
    return 1.0 - np.sum((pred - y) ** 2, axis=0) / np.sum((ref - ref.mean(axis=0)) ** 2, axis=0)


def rmse(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((pred - y) ** 2, axis=0))


# ---- the measurement ----------------------------------------------------------------------
def evaluate(data: Transitions, train_share: float = 0.75, mlp_epochs: int = 40) -> list[dict]:
    """One row per (state, model): held-out R^2, R^2 of the change, RMSE (all, held, free)."""
    envs = int(data.env.max()) + 1
    train = data.env < max(1, round(train_share * envs))
    val = data.env[train] >= max(1, round(0.8 * train_share * envs))  # ridge's lambda: the train envs' last fifth
    targets = np.hstack([data.twist, data.next_obs[:, TWIST]])  # the next twist [m/s, rad/s] and its state values
    rows = []
    models = {"ridge linear": Ridge, "ridge bilinear": Ridge, "MLP 2x128": lambda: MLP(epochs=mlp_epochs)}
    inputs = {state: data.obs[:, :n] for state, n in STATES.items()}
    inputs[PRIVILEGED] = np.hstack([data.obs, data.speed0])
    for state, s in inputs.items():
        for name, make in models.items():
            x = features(s, data.act, bilinear=name == "ridge bilinear")
            t0 = time.perf_counter()
            model = make().fit(x[train], targets[train], val)
            test = ~train
            p, y = model.predict(x[test]), targets[test]
            twist, twist0, held = y[:, :3], data.twist0[test], data.held[test]
            rows.append({
                "state": state, "model": name, "fit_s": round(time.perf_counter() - t0, 2),
                "r2": dict(zip(AXES, r2(p[:, :3], twist).round(4).tolist())),
                "r2_change": dict(zip(AXES, r2(p[:, :3], twist, twist - twist0).round(4).tolist())),
                "r2_state_twist": dict(zip(AXES, r2(p[:, 3:], y[:, 3:]).round(4).tolist())),
                "rmse": dict(zip(AXES, rmse(p[:, :3], twist).round(4).tolist())),
                "rmse_held": dict(zip(AXES, rmse(p[held, :3], twist[held]).round(4).tolist())),
                "rmse_free": dict(zip(AXES, rmse(p[~held, :3], twist[~held]).round(4).tolist())),
                **({"lambda": model.lam} if isinstance(model, Ridge) else {}),
            })
    return rows


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    def fmt(d: dict) -> str:
        return " / ".join(f"{d[a]:.3f}" for a in AXES)

    out = ["| state | model | R^2 next twist (vx / vy / wz) | R^2 of the change | R^2 next state's twist | "
           "RMSE [m/s, m/s, rad/s] | RMSE held | RMSE free |", "|---|---|---|---|---|---|---|---|"]
    out += [f"| {r['state']} | {r['model']} | {fmt(r['r2'])} | {fmt(r['r2_change'])} | {fmt(r['r2_state_twist'])} | "
            f"{fmt(r['rmse'])} | {fmt(r['rmse_held'])} | {fmt(r['rmse_free'])} |" for r in rows]
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.state.one_step", description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20_000, help="transitions to collect (default 20000)")
    p.add_argument("--envs", type=int, default=16, help="parallel episodes; 3/4 of them train, the rest test")
    p.add_argument("--layouts", type=int, default=32, help="random layouts in the pool (default 32)")
    p.add_argument("--dwell", type=float, default=2.0, help="[s] the fuzzy controller's minimum dwell (default 2)")
    p.add_argument("--noise", type=float, default=0.3, help="std of the demonstrator's action noise (default 0.3)")
    p.add_argument("--random-share", type=float, default=0.3,
                   help="share of 10-step segments that hold a uniform random action instead (default 0.3)")
    p.add_argument("--mlp-epochs", type=int, default=40, help="passes of the MLP over the training data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, metavar="JSON", help="also write the rows here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    data = collect(args.steps, args.envs, args.layouts, args.dwell, args.noise, args.seed, args.random_share)
    t1 = time.perf_counter()
    print(f"{len(data.act)} transitions in {t1 - t0:.0f} s; preferred mode != driven mode in "
          f"{data.held.mean():.1%} of the steps; dwell {args.dwell:g} s, noise {args.noise:g}, "
          f"random share {args.random_share:g}")
    rows = evaluate(data, mlp_epochs=args.mlp_epochs)
    print(f"fits in {time.perf_counter() - t1:.0f} s\n")
    print(table(rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "transitions": len(data.act), "held": float(data.held.mean()),
                       "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
