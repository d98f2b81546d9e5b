"""n-step returns (NStep, the discount column, the critic target) and the critics' DroQ options."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from services.policy import sac
from services.policy.networks import Actor, Critic, Policy, SparseDropout
from services.policy.sac import SAC, NStep, ReplayBuffer, SACConfig, critic_loss
from services.policy.train import TrainConfig, Trainer

NO = np.zeros(1, dtype=bool)
YES = np.ones(1, dtype=bool)


def one_env_step(acc: NStep, t: int, r: float, term=NO, trunc=NO, final: float | None = None):
    """Env 0 (obs_dim 1, act_dim 1) steps from s_t = t with a_t = -t to s_{t+1} = t + 1 (or ``final``)."""
    nxt = np.array([[t + 1.0 if final is None else final]])
    return acc.step(np.array([[float(t)]]), np.array([[-float(t)]]), np.array([r]), nxt, term, trunc)


def rows(out) -> list[tuple]:
    """(s, a, R, s', done, discount) per emitted transition, as plain floats."""
    obs, act, ret, nxt, done, disc = out
    return [(float(obs[i, 0]), float(act[i, 0]), float(ret[i]), float(nxt[i, 0]), float(done[i]), float(disc[i]))
            for i in range(len(ret))]


def test_nstep_returns_by_hand_with_a_termination():
    """Rewards 1, 2, 3, 4 with gamma 0.5 and n = 2; the 4th step terminates (final obs 99)."""
    acc = NStep(1, 1, 1, n=2, gamma=0.5)
    assert rows(one_env_step(acc, 0, 1.0)) == []  # the window waits for n steps
    assert rows(one_env_step(acc, 1, 2.0)) == [(0, 0, 1 + 0.5 * 2, 2, 0, 0.25)]
    assert rows(one_env_step(acc, 2, 3.0)) == [(1, -1, 2 + 0.5 * 3, 3, 0, 0.25)]
    # termination: both pending steps leave, with no bootstrap (done 1) whatever their discount
    assert rows(one_env_step(acc, 3, 4.0, term=YES, final=99.0)) == [(2, -2, 3 + 0.5 * 4, 99, 1, 0.25),
                                                                    (3, -3, 4, 99, 1, 0.5)]
    assert acc.count.tolist() == [0]  # the next episode starts with an empty window


def test_a_truncation_inside_the_window_bootstraps_from_the_final_obs():
    """n = 3, truncated at the 2nd step: R and gamma^m of the m steps there were, done 0."""
    acc = NStep(1, 1, 1, n=3, gamma=0.5)
    assert rows(one_env_step(acc, 0, 1.0)) == []
    assert rows(one_env_step(acc, 1, 2.0, trunc=YES, final=99.0)) == [(0, 0, 1 + 0.5 * 2, 99, 0, 0.25),
                                                                     (1, -1, 2, 99, 0, 0.5)]
    assert rows(one_env_step(acc, 0, 7.0, term=YES, final=42.0)) == [(0, 0, 7, 42, 1, 0.5)]  # a 1-step episode


def test_two_envs_interleaved():
    """n = 2, gamma 0.5: env 1 is truncated at its 2nd step and starts over; env 0 runs on."""
    acc = NStep(2, 1, 1, n=2, gamma=0.5)

    def step(t, r, trunc, nxt):
        obs = np.array([[t], [10.0 + t]])
        return rows(acc.step(obs, -obs, np.array(r), np.array(nxt)[:, None], np.zeros(2, bool), np.array(trunc)))

    assert step(0, [1.0, 10.0], [False, False], [1.0, 11.0]) == []
    # by env, then by time: env 0's oldest step, then env 1's two flushed ones
    assert step(1, [2.0, 20.0], [False, True], [2.0, 99.0]) == [(0, 0, 2, 2, 0, 0.25), (10, -10, 20, 99, 0, 0.25),
                                                                (11, -11, 20, 99, 0, 0.5)]
    assert step(2, [3.0, 30.0], [False, False], [3.0, 13.0]) == [(1, -1, 3.5, 3, 0, 0.25)]
    assert step(3, [4.0, 40.0], [False, False], [4.0, 14.0]) == [(2, -2, 5, 4, 0, 0.25), (12, -12, 50, 14, 0, 0.25)]


def random_rollout(steps: int, envs: int, seed: int):
    """A stream of vectorised steps with random terminations and truncations (obs_dim 2, act_dim 1)."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        end = rng.uniform(size=envs)
        yield (rng.normal(size=(envs, 2)).astype(np.float32), rng.uniform(-1, 1, (envs, 1)).astype(np.float32),
               rng.normal(size=envs), rng.normal(size=(envs, 2)).astype(np.float32), end < 0.1, (end >= 0.1) & (end < 0.2))


def test_one_step_windows_are_the_one_step_transitions():
    acc = NStep(3, 2, 1, n=1, gamma=0.99)
    for obs, act, rew, nxt, term, trunc in random_rollout(50, 3, seed=0):
        out = acc.step(obs, act, rew, nxt, term, trunc)
        for got, want in zip(out, (obs, act, rew, nxt, term.astype(np.float32), np.full(3, 0.99))):
            np.testing.assert_array_equal(got, want)


def test_nstep_matches_a_brute_force_reference():
    """Every emitted transition against sums over each env's recorded episodes (n = 3)."""
    n, gamma, envs = 3, 0.9, 4
    acc = NStep(envs, 2, 1, n, gamma)
    got, hist = [], [[] for _ in range(envs)]  # hist[i]: env i's (obs, r, next, term, ended) so far
    for obs, act, rew, nxt, term, trunc in random_rollout(200, envs, seed=1):
        got += [(tuple(o), float(r), tuple(s), float(d), float(g)) for o, _, r, s, d, g in zip(*acc.step(
            obs, act, rew, nxt, term, trunc))]
        for i in range(envs):
            hist[i].append((obs[i], rew[i], nxt[i], term[i], term[i] or trunc[i]))
    want = []
    for steps in hist:
        for t, (o, *_) in enumerate(steps):
            m = next((k + 1 for k in range(n) if t + k < len(steps) and steps[t + k][4]), n)
            if t + m > len(steps):
                continue  # still in a window when the stream stopped
            _, _, s, term, _ = steps[t + m - 1]
            ret = sum(gamma ** k * steps[t + k][1] for k in range(m))
            want.append((tuple(o), ret, tuple(s), float(term), gamma ** m))
    got, want = sorted(got), sorted(want)  # (by obs, each drawn at random)
    assert len(got) == len(want) > 500
    for g, w in zip(got, want):
        assert g[0] == w[0] and g[2] == w[2] and g[3] == w[3]
        assert g[1] == pytest.approx(w[1], rel=1e-12) and g[4] == pytest.approx(w[4], rel=1e-12)


def test_nstep_refuses_n_below_one():
    with pytest.raises(ValueError, match="n >= 1"):
        NStep(1, 1, 1, n=0, gamma=0.99)


class Const(nn.Module):
    """A fixed critic: Q(s, a) = value."""

    def __init__(self, value: float):
        super().__init__()
        self.value = value

    def forward(self, obs, act):
        return torch.full((obs.shape[0],), self.value)


class ZeroActor(Actor):
    """A fixed actor: a' = 0, log pi(a'|s') = logp."""

    def __init__(self, logp: float):
        super().__init__(2, 1, 4)
        self.logp = logp

    def sample(self, obs):
        return torch.zeros(obs.shape[0], 1), torch.full((obs.shape[0],), self.logp)


def test_the_critic_target_uses_each_transitions_discount():
    """y = R + discount (1 - done) (min(Q1', Q2') - alpha log pi) with min = 2, alpha log pi = 0.5 (-1)."""
    obs, act = torch.zeros(3, 2), torch.zeros(3, 1)
    rew, done, discount = torch.tensor([1.0, 1.0, 1.0]), torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.25, 0.5, 0.9])
    loss, _ = critic_loss(Const(3.0), Const(5.0), Const(2.0), Const(4.0), ZeroActor(-1.0), torch.tensor(0.5),
                          obs, act, rew, obs, done, discount)
    y = torch.tensor([1 + 0.25 * 2.5, 1 + 0.5 * 2.5, 1.0])  # the terminal one: R alone
    assert loss.item() == pytest.approx(float(((3.0 - y) ** 2).mean() + ((5.0 - y) ** 2).mean()))


def test_the_replay_buffer_keeps_the_discount_and_loads_old_checkpoints():
    buf = ReplayBuffer(2, 1, capacity=8, gamma=0.9)
    buf.add(np.zeros((2, 2)), np.zeros((2, 1)), np.ones(2), np.zeros((2, 2)), np.zeros(2), np.array([0.81, 0.9]))
    buf.add(np.zeros((1, 2)), np.zeros((1, 1)), np.ones(1), np.zeros((1, 2)), np.zeros(1))  # no discount: gamma
    assert buf.discount[:3].tolist() == pytest.approx([0.81, 0.9, 0.9])
    assert buf.sample(4, torch.Generator().manual_seed(0))[5].shape == (4,)
    again = ReplayBuffer(2, 1, capacity=8, gamma=0.5)
    again.load_state_dict(buf.state_dict())
    assert torch.equal(again.discount, buf.discount)
    old = {k: v for k, v in buf.state_dict().items() if k != "discount"}  # a checkpoint from before the column
    again.load_state_dict(old)
    assert again.discount[:3].tolist() == [0.5, 0.5, 0.5] and len(again) == 3


def test_the_default_critics_are_todays():
    """No LayerNorm or Dropout, the actor's width, the same tensors from the same seed."""
    torch.manual_seed(0)
    agent = SAC(5, 2, SACConfig(hidden=16))
    torch.manual_seed(0)
    actor, q1, q2 = Actor(5, 2, 16), Critic(5, 2, 16), Critic(5, 2, 16)
    for net, ref in ((agent.actor, actor), (agent.q1, q1), (agent.q2, q2), (agent.q1_t, q1)):
        a, b = net.state_dict(), ref.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    kinds = {type(m) for net in (agent.q1, agent.q2, agent.q1_t, agent.q2_t) for m in net.modules()}
    assert not kinds & {nn.LayerNorm, SparseDropout}


def test_droq_critics_have_dropout_and_layernorm_in_every_hidden_layer():
    cfg = SACConfig(hidden=16, critic_hidden=32, critic_layers=3, critic_layernorm=True, critic_dropout=0.01)
    torch.manual_seed(0)
    agent = SAC(5, 2, cfg)
    for q in (agent.q1, agent.q2, agent.q1_t, agent.q2_t):
        kinds = [type(m) for m in q.body]
        assert kinds == [nn.Linear, SparseDropout, nn.LayerNorm, nn.ReLU] * 3
        assert [m.out_features for m in q.modules() if isinstance(m, nn.Linear)] == [32, 32, 32, 1]
        assert all(m.p == 0.01 for m in q.modules() if isinstance(m, SparseDropout))
    torch.manual_seed(0)
    plain = Actor(5, 2, 16)  # the deployed actor is the same network, from the same seed
    assert all(torch.equal(a, b) for a, b in zip(agent.actor.state_dict().values(), plain.state_dict().values()))
    assert not {type(m) for m in agent.actor.modules()} & {nn.LayerNorm, SparseDropout}
    only_ln = SAC(5, 2, SACConfig(hidden=16, critic_layernorm=True))
    assert [type(m) for m in only_ln.q1.body] == [nn.Linear, nn.LayerNorm, nn.ReLU] * 2


def one_step_critic_loss(q1, q2, q1_t, q2_t, actor, alpha, obs, act, rew, next_obs, done, _discount):
    """critic_loss as it was before n-step returns: the target with the scalar gamma."""
    with torch.no_grad():
        a2, logp2 = actor.sample(next_obs)
        y = rew + SACConfig.gamma * (1.0 - done) * (torch.min(q1_t(next_obs, a2), q2_t(next_obs, a2)) - alpha * logp2)
    p1 = q1(obs, act)
    return nn.functional.mse_loss(p1, y) + nn.functional.mse_loss(q2(obs, act), y), p1.detach().mean()


def test_defaults_give_the_one_step_updates_bit_for_bit(monkeypatch):
    """NStep(n=1) -> ReplayBuffer -> SAC.update against direct one-step adds and the scalar-gamma target."""
    buf_new, buf_old = ReplayBuffer(2, 1, 500), ReplayBuffer(2, 1, 500)
    acc = NStep(4, 2, 1, SACConfig.n_step, SACConfig.gamma)
    for obs, act, rew, nxt, term, trunc in random_rollout(100, 4, seed=2):
        buf_new.add(*acc.step(obs, act, rew, nxt, term, trunc))
        buf_old.add(obs, act, rew, nxt, term.astype(np.float32))

    def train(buf: ReplayBuffer) -> dict:
        torch.manual_seed(0)
        agent = SAC(2, 1, SACConfig(hidden=16))
        gen = torch.Generator().manual_seed(0)
        for _ in range(10):
            agent.update(buf.sample(32, gen))
        return agent.state_dict()

    new = train(buf_new)
    monkeypatch.setattr(sac, "critic_loss", one_step_critic_loss)
    old = train(buf_old)
    for k in ("actor", "q1", "q2", "q1_t", "q2_t"):
        assert all(torch.equal(new[k][p], old[k][p]) for p in new[k]), k
    assert torch.equal(new["log_alpha"], old["log_alpha"])


def test_the_config_refuses_bad_nstep_and_critic_values():
    assert TrainConfig().problem() is None
    for bad, message in ((SACConfig(n_step=0), "sac.n_step must be >= 1, got 0"),
                         (SACConfig(critic_dropout=1.0), "sac.critic_dropout must be a probability in [0, 1)"),
                         (SACConfig(critic_layers=0), "sac.critic_layers must be >= 1"),
                         (SACConfig(critic_hidden=0), "sac.critic_hidden must be >= 1 (or null)")):
        assert message in (TrainConfig(sac=bad).problem() or "")


def test_a_droq_nstep_run_trains_end_to_end_and_resumes(tmp_path):
    """The real trainer on a tiny budget with n = 3 and DroQ critics: artefacts, discounts, resume."""
    droq = SACConfig(hidden=16, batch_size=8, n_step=3, critic_layernorm=True, critic_dropout=0.01)
    cfg = TrainConfig(episodes=1000, envs=2, layouts=2, tasks_per_layout=2, learning_starts=40, max_updates=25,
                      max_steps=20, sac=droq)
    summary = Trainer(cfg, tmp_path, progress=False).run()
    assert summary["updates"] == 25
    for f in ("policy.pt", "policy.json", "config.json", "curves.png", "checkpoint.pt", "metrics.csv", "summary.json"):
        assert (tmp_path / f).is_file()
    saved = json.loads((tmp_path / "config.json").read_text())["sac"]
    assert (saved["n_step"], saved["critic_layernorm"], saved["critic_dropout"]) == (3, True, 0.01)
    assert TrainConfig.load(tmp_path / "config.json") == cfg
    buf = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["buffer"]
    g = cfg.sac.gamma
    disc = buf["discount"]
    assert np.isclose(disc.numpy()[:, None], [g, g ** 2, g ** 3]).any(axis=1).all()  # gamma^m, m <= 3
    full = torch.isclose(disc, torch.tensor(g ** 3))
    assert full.float().mean() > 0.5 and (~full).any()  # mostly full windows, and episode ends (20 steps)
    pol = Policy.load(tmp_path)  # the deployable actor, without the critics' options
    assert pol.act(np.zeros(pol.obs_dim, dtype=np.float32)).shape == (3,)
    again = Trainer(replace(cfg, max_updates=30), tmp_path, resume=True, progress=False)
    assert torch.equal(again.buffer.discount[:len(disc)], disc)
    assert again.run()["updates"] == 30
