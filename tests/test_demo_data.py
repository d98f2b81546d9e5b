"""The DWA demonstrator and RLPD's symmetric sampling (services.policy.demo, the trainer).

A demonstrator drives ``demo_envs`` of the vectorised envs; with ``demo_share`` its
transitions go to a replay of their own and every batch draws that share from it. The
tests check what DWA sees there (the evaluation's context), that it really reaches
goals there, that no transition lands in the wrong replay, the batch's composition,
the checkpoint and the config's refusals.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from services.common.robot import default_robot
from services.planner.local import to_world
from services.policy.demo import PlannerDemo
from services.policy.sac import NStep, SACConfig
from services.policy.train import TrainConfig, Trainer, read_metrics
from services.sim.lidar import beams_body
from services.task.observation import TaskConfig
from services.task.vector import FastVecNav, PoolConfig, layout_pool

ROBOT = default_robot()
STATE = TaskConfig(velocity_in_state=True, steer_in_state=True, fuzzy_in_state=True).with_reward("arrival")


def route_env(n: int, seed: int = 0) -> FastVecNav:
    pool = layout_pool(ROBOT, PoolConfig(4, 2, (1.5, 4.0), seed, 0.5))
    routes = layout_pool(ROBOT, PoolConfig(6, 2, (3.0, 6.0), seed + 1, 0.5))
    return FastVecNav(n, pool=pool, task_config=STATE, seed=seed, route_pool=routes, route_frac=1.0)


def test_the_local_context_is_the_evaluations():
    """Goal: the carrot in the body frame; points: one per hit beam, at its range; twist and pose measured."""
    env = route_env(3)
    obs, _ = env.reset()
    for _ in range(5):
        obs, *_ = env.step(np.tile([0.5, 0.0, 0.2], (3, 1)))
    origins, dirs = beams_body(ROBOT, env.lidar)
    for i in range(3):
        ctx = env.local_context(i, obs[i])
        np.testing.assert_allclose(to_world(env.world.pose[i], ctx.goal[None])[0], env.target[i], atol=1e-9)
        hit = env.ranges[i] < env.lidar.max_range - 1e-6
        assert len(ctx.points) == hit.sum() > 0
        np.testing.assert_allclose(np.linalg.norm(ctx.points - origins[hit], axis=1), env.ranges[i][hit], atol=1e-9)
        np.testing.assert_array_equal(ctx.twist, env.world.twist[i])
        np.testing.assert_array_equal(ctx.pose, env.world.pose[i])
        assert ctx.stamp == pytest.approx(5 * env.cfg.dt)
        np.testing.assert_array_equal(ctx.obs, obs[i])


def test_dwa_reaches_training_routes_from_the_env_alone():
    """The evaluation's DWA, fed only local_context, reaches most of a few easy routes."""
    env = route_env(4, seed=3)
    demo = PlannerDemo("dwa", ROBOT, 4)
    obs, _ = env.reset()
    ended, reached = 0, 0
    for _ in range(2000):
        twist = demo(env, obs, np.arange(4))
        assert twist.shape == (4, 3) and np.all(np.abs(twist) <= ROBOT.limits + 1e-9)
        obs, _, term, trunc, info = env.step(twist / ROBOT.limits)
        for i in np.flatnonzero(term | trunc):
            ended, reached = ended + 1, reached + int(info["is_success"][i])
            demo.reset(i)
        if ended >= 6:
            break
    assert ended >= 6 and reached >= 4, (reached, ended)


def test_step_by_env_names_each_transitions_env():
    acc, ref = NStep(3, 1, 1, n=2, gamma=0.9), NStep(3, 1, 1, n=2, gamma=0.9)
    rng = np.random.default_rng(0)
    seen = 0
    for t in range(30):
        obs = (np.arange(3)[:, None] * 100.0 + t).astype(np.float32)  # env i's states are i * 100 + t
        end = rng.uniform(size=3)
        args = (obs, obs, rng.normal(size=3), obs + 1, end < 0.15, (end > 0.15) & (end < 0.3))
        env, rows = acc.step_by_env(*args)
        for a, b in zip(rows, ref.step(*args)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(rows[0][:, 0] // 100, env)
        seen += len(env)
    assert seen > 40


def test_a_batch_holds_the_demo_share_from_the_demonstrators_replay(tmp_path):
    cfg = TrainConfig(envs=4, demo_envs=1, demo_share=0.25, warmup="random", layouts=2, tasks_per_layout=2,
                      sac=SACConfig(hidden=16, batch_size=16))
    tr = Trainer(cfg, tmp_path, progress=False)
    for buf, value in ((tr.demo_buffer, 1.0), (tr.buffer, -1.0)):
        for _ in range(50):
            buf.add(*(x[None] for x in (np.full(tr.env.obs_dim, value, np.float32), np.zeros(3, np.float32),
                                        np.float32(value), np.zeros(tr.env.obs_dim, np.float32), np.float32(0.0))))
    obs, *_ = tr._sample()
    assert obs.shape == (16, tr.env.obs_dim)
    assert (obs[:, 0] == 1.0).sum() == 4 and (obs[:, 0] == -1.0).sum() == 12


def test_a_dwa_rlpd_run_keeps_the_demonstrators_data_apart_and_resumes(tmp_path):
    """The real trainer, DWA driving env 0 of 3 and a quarter of each batch, n = 2: both
    replays fill, both drivers' episodes are logged apart, the checkpoint keeps both."""
    cfg = TrainConfig(episodes=1000, envs=3, demo_envs=1, demo_until=1.0, demonstrator="dwa", demo_share=0.25,
                      warmup="policy", layouts=2, tasks_per_layout=2, learning_starts=30, max_updates=40,
                      max_steps=25, velocity_in_state=True, steer_in_state=True, fuzzy_in_state=True,
                      reward="arrival", sac=SACConfig(hidden=16, batch_size=8, n_step=2))
    tr = Trainer(cfg, tmp_path, progress=False)
    assert tr.run()["updates"] == 40
    assert len(tr.demo_buffer) > 0 and len(tr.buffer) >= 30
    rows = np.genfromtxt(tmp_path / "metrics.csv", delimiter=",", names=True)
    assert set(rows["demo"]) == {0.0, 1.0}  # both drivers finished episodes, logged apart
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert len(ck["demo_buffer"]["obs"]) == len(tr.demo_buffer)
    again = Trainer(replace(cfg, max_updates=45), tmp_path, resume=True, progress=False)
    assert len(again.demo_buffer) == len(tr.demo_buffer)
    assert again.run()["updates"] == 45


def test_the_demonstrators_transitions_are_its_own(tmp_path):
    """Which replay a transition enters follows who drove its episode (n = 1: one transition
    a step): the demo replay holds exactly the demo env's steps, and DWA's smooth actions."""
    cfg = TrainConfig(envs=2, demo_envs=1, demo_until=1.0, demonstrator="dwa", demo_share=0.5, warmup="random",
                      layouts=2, tasks_per_layout=2, learning_starts=10_000, max_updates=1, episodes=2, max_steps=15,
                      sac=SACConfig(hidden=16, batch_size=8))
    tr = Trainer(cfg, tmp_path, progress=False)
    tr.run()
    n = len(tr.demo_buffer)
    rows = np.genfromtxt(tmp_path / "metrics.csv", delimiter=",", names=True)
    demo_steps = rows["length"][rows["demo"] == 1].sum() + tr.env.steps[0]  # its finished episodes and the open one
    assert n == demo_steps > 0 and n + len(tr.buffer) == tr.env_steps
    acts = tr.demo_buffer.act[:n].numpy()
    assert np.abs(acts).max() <= 1.0 and len(np.unique(acts.round(4), axis=0)) > 1
    # the random warm-up's actions are held 10 steps at a time; DWA's follow its dynamic window
    own = tr.buffer.act[:len(tr.buffer)].numpy()
    assert np.abs(np.diff(acts, axis=0)).max() < np.abs(np.diff(own, axis=0)).max()


def test_in_mode_pure_dwa_demonstrates_the_wheel_commands_of_its_twists(tmp_path):
    """Pure DRL learns from the same DWA: each twist as the 8 wheel commands its mode gives."""
    cfg = TrainConfig(mode="pure", envs=2, demo_envs=1, demo_until=1.0, demonstrator="dwa", demo_share=0.5,
                      warmup="random", layouts=2, tasks_per_layout=2, learning_starts=10_000, episodes=2, max_steps=15,
                      sac=SACConfig(hidden=16, batch_size=8))
    tr = Trainer(cfg, tmp_path, progress=False)
    tr.run()
    acts = tr.demo_buffer.act[:len(tr.demo_buffer)].numpy()
    assert acts.shape[1] == 8 and len(acts) > 0 and np.abs(acts).max() <= 1.0
    speed = acts[:, 4:]
    assert np.abs(speed).max() > 0.05  # DWA drives


@pytest.mark.parametrize("values, message", [
    ({"demo_share": 0.5, "demo_envs": 0}, "demo_share needs demonstrator envs: demo_envs in [1, envs - 1], got 0 of 8"),
    ({"demo_share": 0.5, "demo_envs": 8}, "demo_share needs demonstrator envs"),
    ({"demo_share": 0.5, "warmup": "demo"}, "the warm-up must be the agent's own"),
    ({"demo_share": 1.0}, "demo_share must be a share in [0, 1), got 1.0"),
    ({"demonstrator": "astar"}, "demonstrator must be one of heuristic, dwa"),
])
def test_the_config_refuses_bad_demo_values(values, message):
    assert message in (TrainConfig().with_values(values).problem() or "")


def test_a_seeded_run_with_dwa_data_is_reproduced_exactly(tmp_path):
    """`make policy` rests on this: the same recipe and seed, stopped at the same update count,
    give the same actor bit for bit and the same episodes; another seed does not."""
    cfg = TrainConfig(episodes=1000, envs=3, demo_envs=1, demo_until=1.0, demonstrator="dwa", demo_share=0.5,
                      warmup="policy", layouts=2, tasks_per_layout=2, learning_starts=30, max_updates=30,
                      max_steps=20, sac=SACConfig(hidden=16, batch_size=8, n_step=3, critic_layernorm=True,
                                                  critic_dropout=0.01))

    def run(seed: int, name: str):
        Trainer(replace(cfg, seed=seed), tmp_path / name, progress=False).run()
        actor = torch.load(tmp_path / name / "policy.pt", weights_only=True)
        return actor, read_metrics(tmp_path / name / "metrics.csv")

    (a, ma), (b, mb), (c, _) = run(0, "a"), run(0, "b"), run(1, "c")
    assert all(torch.equal(a[k], b[k]) for k in a) and len(ma["episode"]) > 0
    assert all(np.array_equal(ma[k], mb[k], equal_nan=True) for k in ma if k != "wall_s")
    assert not all(torch.equal(a[k], c[k]) for k in a)
