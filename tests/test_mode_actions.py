"""Mode actions (hybrid SAC): feasible twists by construction, the losses by hand, learning, the trainer."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from services.common import kinematics as kin
from services.common.robot import default_robot
from services.policy.networks import (MODE_DIMS, MODE_MASKS, MODES, Actor, Policy, mode_clip_np, mode_cones,
                                      mode_twist, mode_twist_np)
from services.policy.sac import SAC, ReplayBuffer, SACConfig, mode_actor_loss, mode_critic_loss
from services.policy.train import TrainConfig, Trainer, read_metrics

ROBOT = default_robot()
CONES = mode_cones(ROBOT)


def test_every_decoded_twist_is_one_its_mode_drives_unchanged():
    """kin.project (the fuzzy layer's projection onto mode k) leaves a_k as it is."""
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.uniform(-1, 1, (400, 3)).astype(np.float32))
    for k in range(MODES):
        twist = mode_twist(a, torch.full((400,), k), torch.tensor(CONES)).numpy().astype(float) * ROBOT.limits
        np.testing.assert_allclose(kin.project(ROBOT, k, twist), twist, atol=1e-6)
        assert np.all(twist[:, MODE_MASKS[k] == 0] == 0)


def test_the_fuzzy_rules_select_the_mode_a_decoded_twist_belongs_to():
    """The fuzzy layer still picks the mode from the twist: for a feasible twist of mode k
    its Mamdani rules pick k, so the actor's choice and the method's selection agree."""
    from services.fuzzy.controller import ModeSelector

    selector = ModeSelector(ROBOT)
    a = torch.from_numpy(np.random.default_rng(5).uniform(-1, 1, (2000, 3)).astype(np.float32))
    for k in range(MODES):
        twist = mode_twist(a, torch.full((2000,), k), torch.tensor(CONES)).numpy().astype(float) * ROBOT.limits
        chosen, _ = selector.select_batch(twist)
        assert np.all(chosen == k), (k, np.bincount(chosen, minlength=MODES))


def test_mode_cones_are_the_robots_r_min_and_steering_limit():
    k_sm, k_om = CONES
    assert k_sm == pytest.approx(ROBOT.vx_max / (ROBOT.r_min * ROBOT.wz_max))
    assert k_om == pytest.approx(ROBOT.vx_max * math.tan(ROBOT.steer_limit) / ROBOT.vy_max)


def test_clipping_a_warmup_twist_gives_a_feasible_one_and_keeps_feasible_ones():
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    k = rng.integers(0, MODES, 300)
    clipped = mode_clip_np(a, k, CONES)
    np.testing.assert_allclose(kin.project(ROBOT, k, clipped * ROBOT.limits), clipped * ROBOT.limits, atol=1e-6)
    feasible = mode_twist(torch.from_numpy(a), torch.from_numpy(k), torch.tensor(CONES)).numpy()
    np.testing.assert_allclose(mode_clip_np(feasible, k, CONES), feasible, atol=1e-7)


def test_the_numpy_decode_is_the_torch_one_batched_and_single():
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, 1, (200, 3)).astype(np.float32)
    k = rng.integers(0, MODES, 200)
    ref = mode_twist(torch.from_numpy(a), torch.from_numpy(k), torch.tensor(CONES)).numpy()
    np.testing.assert_allclose(mode_twist_np(a.copy(), k, CONES), ref, atol=1e-7)
    single = np.stack([mode_twist_np(a[i].copy(), int(k[i]), CONES) for i in range(200)])
    np.testing.assert_allclose(single, ref, atol=1e-7)


def test_sample_modes_log_prob_counts_the_modes_own_dimensions_only():
    actor = Actor(5, 3, 16, MODES, CONES)
    obs = torch.randn(4, 5)
    torch.manual_seed(3)
    a, logp, logk = actor.sample_modes(obs)
    torch.manual_seed(3)
    means, logits = actor.heads(obs)
    std = (nn.functional.softplus(actor.std(actor.body(obs))) + 1e-4).unsqueeze(1).expand_as(means)
    u = means + std * torch.randn_like(means)
    per_dim = torch.distributions.Normal(means, std).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)
    ref = (per_dim * torch.from_numpy(MODE_MASKS)).sum(-1)
    torch.testing.assert_close(logp, ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(logk, torch.log_softmax(logits, -1))
    assert (a.abs() <= 1).all() and a.shape == (4, MODES, 3)


class ModeQ(nn.Module):
    """Q(s, (a, onehot k)) = values[k]: a critic that prices only the mode."""

    def __init__(self, values):
        super().__init__()
        self.values = torch.tensor(values)
        self.w = nn.Parameter(torch.zeros(()))

    def forward(self, obs, act):
        return act[:, -MODES:] @ self.values + 0.0 * self.w


class FixedModeActor(Actor):
    """sample_modes fixed: a_k = 0, log pi(a_k|s,k) = lp_k, pi(k|s) = p."""

    def __init__(self, lp, p):
        super().__init__(2, 3, 4, MODES, CONES)
        self.lp, self.logk = torch.tensor(lp), torch.log(torch.tensor(p))

    def sample_modes(self, obs):
        b = obs.shape[0]
        return torch.zeros(b, MODES, 3), self.lp.expand(b, MODES), self.logk.expand(b, MODES)


def test_mode_critic_target_by_hand():
    # y = r + d sum_k p_k (min_j Q'_j(k) - alpha lp_k - beta log p_k)
    p, lp = [0.5, 0.25, 0.125, 0.125], [-1.0, -2.0, 0.0, 0.5]
    q1t, q2t = ModeQ([1.0, 2.0, 3.0, 4.0]), ModeQ([2.0, 1.0, 3.0, 5.0])  # min: 1, 1, 3, 4
    alpha, beta = 0.5, 0.2
    v = sum(pk * (q - alpha * l - beta * math.log(pk)) for pk, q, l in zip(p, [1, 1, 3, 4], lp))
    obs = torch.zeros(2, 2)
    act = torch.cat([torch.zeros(2, 3), torch.eye(MODES)[[0, 3]]], dim=1)
    q1, q2 = ModeQ([0.0, 0.0, 0.0, 0.0]), ModeQ([1.0, 1.0, 1.0, 2.0])
    loss, q_mean = mode_critic_loss(q1, q2, q1t, q2t, FixedModeActor(lp, p), torch.tensor(alpha), torch.tensor(beta),
                                    obs, act, torch.ones(2), obs, torch.tensor([0.0, 1.0]), torch.full((2,), 0.9))
    y = torch.tensor([1.0 + 0.9 * v, 1.0])
    expected = ((0.0 - y) ** 2).mean() + ((torch.tensor([1.0, 2.0]) - y) ** 2).mean()
    assert loss.item() == pytest.approx(float(expected), rel=1e-6)
    assert q_mean.item() == 0.0


def test_mode_actor_loss_by_hand():
    p, lp = [0.5, 0.25, 0.125, 0.125], [-1.0, -2.0, 0.0, 0.5]
    q = [1.0, 1.0, 3.0, 4.0]
    alpha, beta = 0.1, 0.3
    loss, logp, neg_h, dims = mode_actor_loss(ModeQ(q), ModeQ([9.0] * 4), FixedModeActor(lp, p), torch.tensor(alpha),
                                              torch.tensor(beta), torch.zeros(3, 2))
    ref = sum(pk * (beta * math.log(pk) + alpha * l - qk) for pk, l, qk in zip(p, lp, q))
    assert float(loss.detach()) == pytest.approx(ref, rel=1e-6)
    assert float(logp[0]) == pytest.approx(sum(pk * l for pk, l in zip(p, lp)))
    assert float(neg_h[0]) == pytest.approx(sum(pk * math.log(pk) for pk in p))
    assert float(dims[0]) == pytest.approx(float(np.dot(p, MODE_DIMS)))


def test_hybrid_sac_learns_which_mode_pays_and_the_twist_inside_it():
    """A seeded one-step bandit: only rotation pays, most at wz = 0.5; SAC learns both."""
    torch.manual_seed(0)
    agent = SAC(1, 3, SACConfig(hidden=32, init_alpha=0.01, lr_actor=3e-3, lr_critic=3e-3, modes=MODES,
                                mode_actions=True, mode_entropy=0.1), CONES)
    buf = ReplayBuffer(1, 3 + MODES, 20000)
    gen = torch.Generator().manual_seed(0)
    obs = np.zeros((64, 1), dtype=np.float32)
    for _ in range(80):
        act = agent.explore(torch.from_numpy(obs)).numpy()
        k = act[:, 3:].argmax(1)
        rew = np.where(k == 3, 1.0 - (act[:, 2] - 0.5) ** 2, 0.0)
        buf.add(obs, act, rew, obs, np.ones(64))
        for _ in range(5):
            agent.update(buf.sample(128, gen))
    a = agent.actor.deterministic(torch.zeros(1, 1))[0]
    assert int(agent.actor.heads(torch.zeros(1, 1))[1].argmax()) == 3
    assert float(a[2]) == pytest.approx(0.5, abs=0.1) and float(a[0]) == 0.0 and float(a[1]) == 0.0


def test_a_mode_action_policy_round_trips_and_deploys_feasible_twists(tmp_path):
    actor = Actor(41, 3, 32, MODES, CONES)
    pol = Policy(actor, {"obs_dim": 41, "act_dim": 3, "hidden": 32, **actor.shape_meta()})
    pol.save(tmp_path)
    again = Policy.load(tmp_path)
    assert again.actor.cones == pytest.approx(CONES)
    obs = np.random.default_rng(2).uniform(-3, 3, (64, 41)).astype(np.float32)
    ref = actor.deterministic(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(again.act(obs), ref, atol=1e-6)
    np.testing.assert_allclose(again.act(obs[5]), ref[5], atol=1e-6)
    k = actor.heads(torch.from_numpy(obs))[1].argmax(-1).numpy()
    twist = again.act(obs).astype(float) * ROBOT.limits
    np.testing.assert_allclose(kin.project(ROBOT, k, twist), twist, atol=1e-6)


@pytest.mark.parametrize("values, message", [
    ({"sac.mode_actions": True}, "sac.modes must be 4"),
    ({"sac.mode_actions": True, "sac.modes": 4, "mode": "pure"}, "mode must be hierarchical"),
    ({"sac.mode_actions": True, "sac.modes": 4, "sac.mode_entropy": 2.0}, "sac.mode_entropy must be in"),
    ({"sac.mode_actions": True, "sac.modes": 4, "bc_steps": 10}, "learn from scratch"),
])
def test_bad_mode_action_configs_are_refused(values, message):
    assert message in TrainConfig().with_values(values).problem()


def test_the_trainer_stores_feasible_mode_actions_and_logs_the_agreement(tmp_path):
    cfg = TrainConfig(episodes=1000, envs=4, layouts=2, tasks_per_layout=2, learning_starts=200, max_updates=30,
                      fuzzy_in_state=True, velocity_in_state=True, steer_in_state=True,
                      sac=SACConfig(hidden=16, batch_size=16, modes=MODES, mode_actions=True))
    trainer = Trainer(cfg, tmp_path, progress=False)
    trainer.run()
    n = len(trainer.buffer)
    act = trainer.buffer.act[:n].numpy()
    onehot = act[:, 3:]
    assert np.all(onehot.sum(1) == 1) and set(np.unique(onehot)) <= {0.0, 1.0}
    k = onehot.argmax(1)
    np.testing.assert_allclose(kin.project(ROBOT, k, act[:, :3] * ROBOT.limits), act[:, :3] * ROBOT.limits, atol=1e-5)
    agree = read_metrics(tmp_path / "metrics.csv")["mode_agree"]
    assert len(agree) and np.all((agree >= 0) & (agree <= 1))
    pol = Policy.load(tmp_path)
    assert pol.meta["modes"] == MODES and pol.meta["mode_cones"] == pytest.approx(list(CONES))
