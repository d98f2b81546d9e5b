"""Policy speed: inference latency of the deployed actor, and SAC update throughput vs SB3.

- Inference: one observation through :class:`services.policy.networks.Policy` (CPU,
  torch inference mode), median and p99; the method reports 1.43 ms on its robot. Beside
  it, an actor with mode actions of the same size (its mode head and the decoding of the
  twist inside the chosen mode's feasible set), against the shipped one.
- Updates: SAC updates per second at batch 128 with 2x512 networks (ours), against
  stable-baselines3's SAC with the same sizes, batch, learning rates, tau, gamma and
  automatic entropy on the same environment (``NavEnv``, fast backend), measured as
  gradient steps per second of ``model.train`` on a filled buffer. SB3 is installed
  only for this benchmark (``pip install stable-baselines3``); without it the SB3
  figures are reported as missing.
- Shield: one :meth:`services.planner.shield.SafetyShield.filter` call on a real S2
  scan with a wall 1 m ahead of the bumper, for a command it passes (one roll-out) and
  one it replaces (the fall-back set), and one it hands to DWA (``--shield dwa``: the
  check, then a DWA step), beside one DWA step on the same context (the planner whose
  footprint check it borrows); and a DWA step with its mover tracker running (the
  context given an odometry pose), beside the same step without it; the same for a TEB
  step (warm-started from its previous band, as in the closed loop).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from benchmarks.common import table, time_calls
from services.policy import DEFAULT_POLICY
from services.common.robot import default_robot
from services.policy.networks import MODES, Actor, Policy, mode_cones
from services.policy.sac import SAC, ReplayBuffer, SACConfig
from services.task.observation import OBS_DIM

PAPER_MS = 1.43


def _ours_updater():
    """One SAC update at batch 128 on a filled buffer, as a callable (warmed up)."""
    torch.manual_seed(0)
    agent = SAC(OBS_DIM, 3, SACConfig())
    buf = ReplayBuffer(OBS_DIM, 3, 20000)
    rng = np.random.default_rng(0)
    buf.add(rng.normal(size=(10000, OBS_DIM)), rng.uniform(-1, 1, (10000, 3)), rng.normal(size=10000),
            rng.normal(size=(10000, OBS_DIM)), np.zeros(10000))
    for _ in range(5):
        agent.update(buf.sample(128))
    return lambda k: [agent.update(buf.sample(128)) for _ in range(k)]


def _sb3_updater():
    """stable-baselines3's SAC, configured the same, as ``k -> k gradient steps`` (None if absent)."""
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    from services.task.env import NavEnv

    env = NavEnv("random", backend="fast")
    model = SB3SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=20000, batch_size=128, tau=0.005, gamma=0.99,
                   ent_coef="auto", learning_starts=0, policy_kwargs={"net_arch": [512, 512]}, device="cpu", seed=0,
                   verbose=0)
    model.learn(total_timesteps=1100)  # fills the buffer (and trains a little)
    model.train(gradient_steps=5, batch_size=128)
    return lambda k: model.train(gradient_steps=k, batch_size=128)


def _update_rates(n: int, rounds: int = 5) -> tuple[float, float | None]:
    """Updates/s of ours and SB3's, timed in alternating chunks of n / rounds updates.

    On a shared machine the speed drifts within seconds; timing one after the other put
    that drift into the ratio (0.85x-1.45x over four runs here), alternating chunks
    and taking each side's median chunk rate keeps it out.
    """
    ours, sb3 = _ours_updater(), _sb3_updater()
    k = max(1, n // rounds)
    rates: dict[str, list[float]] = {"ours": [], "sb3": []}
    for _ in range(rounds):
        for name, run in (("ours", ours), ("sb3", sb3)):
            if run is None:
                continue
            t0 = time.perf_counter()
            run(k)
            rates[name].append(k / (time.perf_counter() - t0))
    return float(np.median(rates["ours"])), (float(np.median(rates["sb3"])) if rates["sb3"] else None)


def _shield_context():
    from services.common.robot import default_robot
    from services.planner.local import LocalContext
    from services.sim.fast import FastSingle
    from services.sim.lidar import LidarConfig, beams_body
    from services.sim.scenario import load_scenario

    robot, lidar, scn = default_robot(), LidarConfig(), load_scenario("S2")
    with FastSingle(robot, scn, lidar, seed=0) as world:
        world.reset(scn.tasks[0].start)
        ranges = world.scan_ranges()
    origins, dirs = beams_body(robot, lidar)
    points = (origins + ranges[:, None] * dirs)[ranges < lidar.max_range - 1e-6]
    x = robot.footprint_length / 2 + 1.0
    wall = np.stack([np.full(61, x), np.linspace(-3.0, 3.0, 61)], axis=1)
    return robot, LocalContext(np.array([6.0, 0.0]), np.array([0.5, 0.0, 0.0]), np.vstack([points, wall]), None, 0.1)


def _shield_latency(n: int) -> dict:
    from services.planner.dwa import DWAPlanner
    from services.planner.shield import SafetyShield
    from services.planner.teb import TEBPlanner

    robot, ctx = _shield_context()
    shield, fallback = SafetyShield(robot), SafetyShield(robot, fallback="dwa")
    dwa, tracked = DWAPlanner(robot, predict_movers=False), DWAPlanner(robot, predict_movers=True)
    into = np.array([0.75, 0.0, 0.0])  # fails the check: 1 m to the wall
    passed = time_calls(lambda: shield.filter(ctx, np.zeros(3)), n, warmup=5)
    replaced = time_calls(lambda: shield.filter(ctx, into), n, warmup=5)
    handed = time_calls(lambda: fallback.filter(ctx, into), n, warmup=5)
    dwa_step = time_calls(lambda: dwa.act(ctx), n, warmup=5)
    posed = replace(ctx, pose=np.zeros(3))  # the tracker needs the odometry pose
    dwa_movers = time_calls(lambda: tracked.act(posed), n, warmup=5)
    teb, teb_tracked = TEBPlanner(robot, predict_movers=False), TEBPlanner(robot, predict_movers=True)
    m = max(n // 4, 5)  # a TEB step costs ~5 DWA steps
    teb_step = time_calls(lambda: teb.act(ctx), m, warmup=3)
    teb_movers = time_calls(lambda: teb_tracked.act(posed), m, warmup=3)
    return {"teb_step_us": float(np.median(teb_step) * 1e6), "teb_movers_step_us": float(np.median(teb_movers) * 1e6),
            "shield_pass_us": float(np.median(passed) * 1e6), "shield_replace_us": float(np.median(replaced) * 1e6),
            "shield_dwa_us": float(np.median(handed) * 1e6), "dwa_step_us": float(np.median(dwa_step) * 1e6),
            "dwa_movers_step_us": float(np.median(dwa_movers) * 1e6), "points": len(ctx.points)}


def measure(quick: bool = False) -> dict:
    torch.set_num_threads(2)
    policy = Policy.load(DEFAULT_POLICY)  # the shipped one, its state variant and head included
    obs = np.random.default_rng(0).uniform(0, 1, policy.obs_dim).astype(np.float32)
    lat = time_calls(lambda: policy.act(obs), 500 if quick else 5000)
    torch.manual_seed(0)
    modal = Policy(Actor(policy.obs_dim, 3, int(policy.meta.get("hidden", 512)), MODES, mode_cones(default_robot())),
                   {"obs_dim": policy.obs_dim, "act_dim": 3})
    lat_modes = time_calls(lambda: modal.act(obs), 500 if quick else 5000)
    n = 30 if quick else 200
    ours, sb3 = _update_rates(n)
    med = float(np.median(lat) * 1e6)
    shield = _shield_latency(20 if quick else 200)
    modes_med = float(np.median(lat_modes) * 1e6)
    return {**shield, "median_us": med, "p99_us": float(np.percentile(lat, 99) * 1e6), "speedup_vs_paper": PAPER_MS * 1e3 / med,
            "mode_actions_median_us": modes_med, "mode_actions_vs_shipped": modes_med / med,
            "update_per_s": ours, "sb3_update_per_s": sb3,
            "update_ratio_vs_sb3": (ours / sb3) if sb3 else None}


def render(f: dict) -> str:
    sb3 = f"{f['sb3_update_per_s']:.1f} (SB3)" if f["sb3_update_per_s"] else "n/a (pip install stable-baselines3)"
    ratio = f"{f['update_ratio_vs_sb3']:.2f}x" if f["update_ratio_vs_sb3"] else "-"
    rows = [
        ("inference, median [us]", f"{f['median_us']:.1f}", f"{PAPER_MS * 1e3:.0f} (paper)", f"{f['speedup_vs_paper']:.0f}x"),
        ("inference, p99 [us]", f"{f['p99_us']:.1f}", "", ""),
        ("inference, mode-action actor, median [us]", f"{f['mode_actions_median_us']:.1f}",
         f"{f['median_us']:.1f} (shipped)", f"{f['mode_actions_vs_shipped']:.2f}x"),
        ("SAC updates/s (2x512, batch 128)", f"{f['update_per_s']:.1f}", sb3, ratio),
        (f"shield, command passed [us] ({f['points']} points)", f"{f['shield_pass_us']:.0f}",
         f"{f['dwa_step_us']:.0f} (DWA step)", f"{f['dwa_step_us'] / f['shield_pass_us']:.1f}x"),
        ("shield, command replaced [us]", f"{f['shield_replace_us']:.0f}", f"{f['dwa_step_us']:.0f} (DWA step)",
         f"{f['dwa_step_us'] / f['shield_replace_us']:.1f}x"),
        ("shield dwa, command handed to DWA [us]", f"{f['shield_dwa_us']:.0f}", f"{f['dwa_step_us']:.0f} (DWA step)",
         f"{f['dwa_step_us'] / f['shield_dwa_us']:.1f}x"),
        ("DWA step with the mover tracker [us]", f"{f['dwa_movers_step_us']:.0f}", f"{f['dwa_step_us']:.0f} (without)",
         f"{f['dwa_step_us'] / f['dwa_movers_step_us']:.1f}x"),
        ("TEB step with the mover tracker [us]", f"{f['teb_movers_step_us']:.0f}", f"{f['teb_step_us']:.0f} (without)",
         f"{f['teb_step_us'] / f['teb_movers_step_us']:.1f}x"),
    ]
    return table(rows, "swervenav bench policy")
