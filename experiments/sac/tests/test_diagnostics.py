"""The SAC line's diagnostics on a real, tiny training run: the critics' fit by outcome
(critic_fit) and the history before collisions (collisions)."""

from __future__ import annotations

import numpy as np
import torch

from experiments.sac import collisions, critic_fit
from services.policy.sac import SACConfig
from services.policy.train import TrainConfig, Trainer


def tiny_run(tmp_path):
    cfg = TrainConfig(episodes=1000, envs=3, warmup="random", learning_starts=40, max_updates=10, max_steps=30,
                      layouts=2, tasks_per_layout=2, velocity_in_state=True, steer_in_state=True, fuzzy_in_state=True,
                      reward="arrival", sac=SACConfig(hidden=16, critic_hidden=16, batch_size=8, n_step=2,
                                                      critic_layernorm=True))
    Trainer(cfg, tmp_path, progress=False).run()
    return str(tmp_path)


def test_episode_endings_are_told_apart_by_their_target():
    buf = {"done": torch.tensor([1.0, 1.0, 0.0, 1.0]), "rew": torch.tensor([-9.9, 9.8, -9.9, 0.3])}
    assert critic_fit.ending(buf, "collision").tolist() == [0]
    assert critic_fit.ending(buf, "arrival").tolist() == [1]


def test_the_diagnostics_read_a_real_run(tmp_path, capsys):
    run = tiny_run(tmp_path)
    critic_fit.fit(run, recent=10_000)
    out = capsys.readouterr().out
    assert "ending in collision" in out or "collision: none" in out
    res = collisions.drive(run, routes=2)
    assert len(res) == 2 and {r["out"] for r in res} <= {"success", "timeout", "collision"}
    step = res[0]["h"][-1]
    assert np.isfinite(step["q"]) and np.isfinite(step["qstop"]) and step["clear"] >= 0.0
    assert all(1 <= len(r["h"]) <= collisions.HISTORY for r in res)


def test_the_report_counts_braking_before_collisions(capsys):
    def step(v: float, clear: float) -> dict:
        z = np.array([v, 0.0, 0.0])
        return dict(cmd=z, inner=z, meas=z, mode=1, dwell=0.0, q=-1.0, qstop=-2.0, clear=clear)

    braked = [step(0.5, 0.3)] * 15 + [step(0.05, 0.05)]
    drove = [step(0.5, 0.3)] * 16
    collisions.report([dict(out="collision", hit="pillar_3", h=braked), dict(out="collision", hit="grid_1_2", h=drove),
                       dict(out="success", hit="", h=[step(0.3, 0.1)] * 16)])
    out = capsys.readouterr().out
    assert "the actor asked |v| < 0.1 m/s in the last 5 steps: 1 of 2" in out
    assert "{'pillar': 1, 'grid': 1}" in out
    assert "within 0.15 m of an obstacle: 16" in out
