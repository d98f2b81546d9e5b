"""Policy speed: inference latency of the deployed actor, and SAC update throughput vs SB3.

- Inference: one observation through :class:`services.policy.networks.Policy` (CPU,
  torch inference mode), median and p99; the method reports 1.43 ms on its robot.
- Updates: SAC updates per second at batch 128 with 2x512 networks (ours), against
  stable-baselines3's SAC with the same sizes, batch, learning rates, tau, gamma and
  automatic entropy on the same environment (``NavEnv``, fast backend), measured as
  gradient steps per second of ``model.train`` on a filled buffer. SB3 is installed
  only for this benchmark (``pip install stable-baselines3``); without it the SB3
  figures are reported as missing.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks.common import table, time_calls
from services.policy.networks import Actor, Policy
from services.policy.sac import SAC, ReplayBuffer, SACConfig
from services.sim.observation import OBS_DIM

PAPER_MS = 1.43


def _ours_updates(n: int) -> float:
    torch.manual_seed(0)
    agent = SAC(OBS_DIM, 3, SACConfig())
    buf = ReplayBuffer(OBS_DIM, 3, 20000)
    rng = np.random.default_rng(0)
    buf.add(rng.normal(size=(10000, OBS_DIM)), rng.uniform(-1, 1, (10000, 3)), rng.normal(size=10000),
            rng.normal(size=(10000, OBS_DIM)), np.zeros(10000))
    for _ in range(5):
        agent.update(buf.sample(128))
    t0 = time.perf_counter()
    for _ in range(n):
        agent.update(buf.sample(128))
    return n / (time.perf_counter() - t0)


def _sb3_updates(n: int) -> float | None:
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    from services.sim.env import NavEnv

    env = NavEnv("random", backend="fast")
    model = SB3SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=20000, batch_size=128, tau=0.005, gamma=0.99,
                   ent_coef="auto", learning_starts=0, policy_kwargs={"net_arch": [512, 512]}, device="cpu", seed=0,
                   verbose=0)
    model.learn(total_timesteps=1100)  # fills the buffer (and trains a little)
    model.train(gradient_steps=5, batch_size=128)
    t0 = time.perf_counter()
    model.train(gradient_steps=n, batch_size=128)
    return n / (time.perf_counter() - t0)


def measure(quick: bool = False) -> dict:
    torch.set_num_threads(2)
    policy = Policy(Actor(OBS_DIM, 3), {"obs_dim": OBS_DIM, "act_dim": 3})
    obs = np.random.default_rng(0).uniform(0, 1, OBS_DIM).astype(np.float32)
    lat = time_calls(lambda: policy.act(obs), 500 if quick else 5000)
    n = 30 if quick else 200
    ours = _ours_updates(n)
    sb3 = _sb3_updates(n)
    med = float(np.median(lat) * 1e6)
    return {"median_us": med, "p99_us": float(np.percentile(lat, 99) * 1e6), "speedup_vs_paper": PAPER_MS * 1e3 / med,
            "update_per_s": ours, "sb3_update_per_s": sb3,
            "update_ratio_vs_sb3": (ours / sb3) if sb3 else None}


def render(f: dict) -> str:
    sb3 = f"{f['sb3_update_per_s']:.1f} (SB3)" if f["sb3_update_per_s"] else "n/a (pip install stable-baselines3)"
    ratio = f"{f['update_ratio_vs_sb3']:.2f}x" if f["update_ratio_vs_sb3"] else "-"
    rows = [
        ("inference, median [us]", f"{f['median_us']:.1f}", f"{PAPER_MS * 1e3:.0f} (paper)", f"{f['speedup_vs_paper']:.0f}x"),
        ("inference, p99 [us]", f"{f['p99_us']:.1f}", "", ""),
        ("SAC updates/s (2x512, batch 128)", f"{f['update_per_s']:.1f}", sb3, ratio),
    ]
    return table(rows, "swervenav bench policy")
