"""SAC: loss terms on hand-computable cases, target updates, scaling, checkpoints, learning."""

import copy
import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import services.policy.train as train
from services.cli import main
from services.fuzzy.controller import ControllerSettings
from services.policy import DEFAULT_POLICY
from services.policy.networks import Actor, Policy, PolicyError, squash
from services.policy.sac import SAC, ReplayBuffer, SACConfig, actor_loss, alpha_loss, critic_loss, prior_loss, soft_update
from services.policy.train import METRIC_FIELDS, TrainConfig, Trainer, _upgrade_csv, controller_settings, read_metrics


class ConstQ(nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value
        self.w = nn.Parameter(torch.zeros(()))

    def forward(self, obs, act):
        return torch.full((obs.shape[0],), float(self.value)) + 0.0 * self.w


class FixedActor(Actor):
    """An actor whose sample is fixed: a = 0, log pi = lp."""

    def __init__(self, lp):
        super().__init__(2, 1, 4)
        self.lp = lp

    def sample(self, obs):
        return torch.zeros(obs.shape[0], 1), torch.full((obs.shape[0],), float(self.lp))


def test_critic_target_by_hand():
    # y = r + gamma (1 - done) (min(Q1', Q2') - alpha log pi) = 1 + 0.9 * (2 - 0.5 * (-1)) = 3.25
    q1, q2, q1t, q2t = ConstQ(3.0), ConstQ(5.0), ConstQ(2.0), ConstQ(4.0)
    obs = torch.zeros(2, 2)
    act = torch.zeros(2, 1)
    loss, q_mean = critic_loss(q1, q2, q1t, q2t, FixedActor(-1.0), torch.tensor(0.5), obs, act,
                               torch.ones(2), obs, torch.tensor([0.0, 1.0]), torch.full((2,), 0.9))
    y = torch.tensor([3.25, 1.0])  # the second transition is terminal: y = r
    expected = ((3.0 - y) ** 2).mean() + ((5.0 - y) ** 2).mean()
    assert loss.item() == pytest.approx(float(expected))
    assert q_mean.item() == pytest.approx(3.0)


def test_actor_and_alpha_loss_by_hand():
    q1, q2 = ConstQ(3.0), ConstQ(1.0)
    loss, logp = actor_loss(q1, q2, FixedActor(-2.0), torch.tensor(0.1), torch.zeros(3, 2))
    assert float(loss.detach()) == pytest.approx(0.1 * -2.0 - 1.0)  # alpha log pi - min Q
    la = alpha_loss(torch.tensor(math.log(0.1)), logp, target_entropy=-1.0)
    assert float(la) == pytest.approx(-math.log(0.1) * (-2.0 - 1.0))


def test_squash_log_prob_matches_change_of_variables():
    mu, std = torch.tensor([[0.3, -0.5]]), torch.tensor([[0.7, 0.2]])
    u = torch.tensor([[0.1, -0.9]])
    a, logp = squash(u, mu, std)
    ref = torch.distributions.Normal(mu, std).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)
    assert torch.allclose(a, torch.tanh(u)) and float(logp) == pytest.approx(float(ref.sum()), rel=1e-5)


def test_soft_update():
    a, b = nn.Linear(2, 2), nn.Linear(2, 2)
    with torch.no_grad():
        a.weight.fill_(1.0)
        b.weight.fill_(0.0)
    soft_update(b, a, tau=0.005)
    assert torch.allclose(b.weight, torch.full((2, 2), 0.005))


def test_replay_buffer_is_a_preallocated_ring():
    buf = ReplayBuffer(3, 2, capacity=5)
    assert buf.obs.shape == (5, 3)
    for k in range(3):
        buf.add(np.full((2, 3), k), np.zeros((2, 2)), np.full(2, k), np.zeros((2, 3)), np.zeros(2))
    assert len(buf) == 5 and buf.full and buf.pos == 1
    assert buf.rew.tolist() == [2, 0, 1, 1, 2]  # the oldest (index 0) was overwritten


def test_deterministic_action_is_tanh_of_mean_and_in_bounds():
    actor = Actor(41, 3)
    obs = torch.randn(5, 41) * 10
    a = actor.deterministic(obs)
    assert torch.allclose(a, torch.tanh(actor(obs)[0])) and a.abs().max() <= 1


def test_policy_checkpoint_round_trip_and_errors(tmp_path):
    pol = Policy(Actor(41, 3), {"obs_dim": 41, "act_dim": 3, "action_mode": "hierarchical"})
    pol.save(tmp_path)
    again = Policy.load(tmp_path)
    obs = np.random.default_rng(0).uniform(0, 1, 41).astype(np.float32)
    np.testing.assert_array_equal(pol.act(obs), again.act(obs))
    with pytest.raises(ValueError):
        again.act(np.full(41, np.nan, dtype=np.float32))
    with pytest.raises(PolicyError, match="not found"):
        Policy.load(tmp_path / "missing")
    (tmp_path / "policy.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PolicyError, match="corrupt"):
        Policy.load(tmp_path)


def test_shipped_policy_loads_and_is_small():
    if not (DEFAULT_POLICY / "policy.pt").is_file():
        pytest.skip("no shipped policy yet")
    pol = Policy.load(DEFAULT_POLICY)
    assert (DEFAULT_POLICY / "policy.pt").stat().st_size < 5 * 2**20
    assert pol.act(np.zeros(pol.meta["obs_dim"], dtype=np.float32)).shape == (3,)


def test_sac_learns_a_one_step_bandit():
    """A real learning signal, seeded: reward -(a - 0.5)^2, the policy mean moves to 0.5."""
    torch.manual_seed(0)
    agent = SAC(1, 1, SACConfig(hidden=32, init_alpha=0.01, lr_actor=3e-3, lr_critic=3e-3))
    buf = ReplayBuffer(1, 1, 5000)
    gen = torch.Generator().manual_seed(0)
    obs = np.zeros((64, 1), dtype=np.float32)
    for it in range(60):
        with torch.no_grad():
            a = agent.actor.sample(torch.from_numpy(obs))[0].numpy()
        buf.add(obs, a, -((a[:, 0] - 0.5) ** 2), obs, np.ones(64))
        for _ in range(5):
            agent.update(buf.sample(128, gen))
    mean = float(agent.actor.deterministic(torch.zeros(1, 1)))
    assert abs(mean - 0.5) < 0.1


@pytest.mark.slow
def test_short_training_run_improves_the_return(tmp_path):
    """The real trainer on near goals: the last episodes beat the first ones."""
    cfg = TrainConfig(episodes=260, envs=8, layouts=8, tasks_per_layout=4, learning_starts=2000, sac=SACConfig(hidden=64),
                      demo_envs=0, checkpoint_every=100)
    Trainer(cfg, tmp_path, progress=False).run()
    m = read_metrics(tmp_path / "metrics.csv")
    policy = m["demo"] == 0
    ret = m["return"][policy]
    assert len(ret) > 100
    assert ret[-60:].mean() > ret[:60].mean()
    for f in ("policy.pt", "policy.json", "config.json", "curves.png", "checkpoint.pt", "metrics.csv"):
        assert (tmp_path / f).is_file()


def test_deployed_numpy_forward_matches_torch():
    actor = Actor(41, 3)
    pol = Policy(actor, {"obs_dim": 41, "act_dim": 3})
    obs = np.random.default_rng(1).uniform(0, 1, (7, 41)).astype(np.float32)
    ref = actor.deterministic(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(pol.act(obs), ref, atol=1e-5)
    np.testing.assert_allclose(pol.act(obs[0]), ref[0], atol=1e-5)


@pytest.mark.parametrize("key", ["time_penalty", "yaw_weight", "realise_weight", "min_dwell"])
@pytest.mark.parametrize("value", ["-0.1", ".nan", ".inf"])
def test_train_rejects_bad_shaping_weights(tmp_path, capsys, key, value):
    """The shaping weights are recipe fields (no option): a bad value in the file is refused by name."""
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(f"{key}: {value}\n")
    assert main(["train", "--config", str(recipe), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert key in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before anything was written
    assert main(["train", "--min-dwell", value.lstrip("."), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert "--min-dwell" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # no option for the shaping terms
        main(["train", "--time-penalty", "0.1", "--out", str(tmp_path / "run")])


def test_shaping_reaches_the_env_and_the_saved_config(tmp_path):
    """The run's config records the shaping, and the trainer's env computes it."""
    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, time_penalty=0.02, yaw_weight=0.1,
                      sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path, progress=False)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["time_penalty"] == 0.02 and saved["yaw_weight"] == 0.1
    assert tr.env.cfg.w_time == 0.02 and tr.env.cfg.w_yaw == 0.1
    _, _, _, _, info = tr.env.step(np.zeros((2, 3), dtype=np.float32))
    assert info["time"] == pytest.approx([-0.02, -0.02])


def test_train_rejects_a_bad_route_share(tmp_path, capsys):
    for v in ("1.5", "-0.1", "nan"):
        assert main(["train", "--routes", v, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
        assert "--routes" in capsys.readouterr().err


def test_resume_upgrades_a_metrics_csv_from_before_the_route_column(tmp_path):
    old = [f for f in METRIC_FIELDS if f != "route"]
    path = tmp_path / "metrics.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=old)
        w.writeheader()
        w.writerow({k: 1 for k in old})
    _upgrade_csv(path)
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        assert tuple(r.fieldnames) == METRIC_FIELDS
        rows = list(r)
    assert rows[0]["route"] == "0" and rows[0]["success"] == "1"
    assert read_metrics(path)["route"].tolist() == [0.0]


def test_resume_drops_the_logged_episodes_past_the_checkpoint(tmp_path):
    """A run killed between checkpoints logged episodes 1-5 but saved only 3: they run again."""
    path = tmp_path / "metrics.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
        w.writeheader()
        w.writerows({**dict.fromkeys(METRIC_FIELDS, 0), "episode": e, "return": e} for e in range(1, 6))
    _upgrade_csv(path, 5)
    assert read_metrics(path)["episode"].tolist() == [1, 2, 3, 4, 5]
    _upgrade_csv(path, 3)
    assert read_metrics(path)["episode"].tolist() == [1, 2, 3] and read_metrics(path)["return"].tolist() == [1, 2, 3]


def test_resume_refuses_to_change_the_state_or_the_reward(tmp_path, capsys):
    for flags in (["--steer-in-state"], ["--min-dwell", "2"], ["--config", str(tmp_path / "recipe.yaml")]):
        assert main(["train", "--resume", str(tmp_path), *flags, "--no-progress"]) == 2
        assert "cannot change on --resume" in capsys.readouterr().err


def test_min_dwell_reaches_the_training_controller():
    assert controller_settings(TrainConfig()).min_dwell == ControllerSettings().min_dwell
    assert controller_settings(TrainConfig(min_dwell=2.0)).min_dwell == 2.0
    assert TrainConfig.from_dict(TrainConfig(min_dwell=2.0).to_dict()).min_dwell == 2.0


def test_prior_loss_by_hand_and_its_pull():
    """L_prior = mean_b sum_i (tanh m(s) - tanh m_prior(s))^2; SAC with a prior moves towards it."""
    actor, prior = Actor(2, 2, 8), Actor(2, 2, 8)
    obs = torch.randn(5, 2)
    with torch.no_grad():
        want = ((torch.tanh(actor(obs)[0]) - torch.tanh(prior(obs)[0])) ** 2).sum(-1).mean()
        assert float(prior_loss(actor, prior, obs)) == pytest.approx(float(want))
        assert float(prior_loss(prior, prior, obs)) == 0.0

    def gap_after(weight: float) -> float:
        torch.manual_seed(0)
        agent = SAC(2, 2, SACConfig(hidden=16, init_alpha=0.01))
        agent.prior, agent.prior_weight = copy.deepcopy(agent.actor).requires_grad_(False), weight
        with torch.no_grad():
            agent.prior.mean.bias.fill_(1.0)  # the prior says: a = tanh(m + 1)
        gen = torch.Generator().manual_seed(0)
        buf = ReplayBuffer(2, 2, 512)
        o = torch.randn(256, 2)
        buf.add(o, torch.zeros(256, 2), -torch.ones(256), o, torch.zeros(256))  # Q -> about -100: |Q| scales w
        for _ in range(150):
            agent.update(buf.sample(64, gen))
        with torch.no_grad():
            return float(prior_loss(agent.actor, agent.prior, o))

    assert gap_after(1.0) < 0.5 * gap_after(0.0)


def test_init_actor_starts_sac_from_a_clone(tmp_path, capsys):
    """--init-actor: the run's actor is the clone's (its mean), with the chosen sampling std."""
    clone = Policy(Actor(48, 3, 16), {"obs_dim": 48, "act_dim": 3, "hidden": 16, "action_mode": "hierarchical",
                                      "velocity_in_state": True, "steer_in_state": True})
    clone.save(tmp_path / "clone")
    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, velocity_in_state=True, steer_in_state=True,
                      init_actor=str(tmp_path / "clone"), init_std=0.05, prior_weight=0.5, sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    obs = torch.rand(4, 48)
    mu, std = tr.agent.actor(obs)
    torch.testing.assert_close(mu, clone.actor(obs)[0])
    torch.testing.assert_close(std, torch.full_like(std, 0.05))
    assert tr.agent.prior is not None and tr.agent.prior_weight == 0.5
    torch.testing.assert_close(tr.agent.prior(obs)[0], mu)
    # a state that does not fit: a clear error before training
    with pytest.raises(ValueError, match="obs, act, hidden"):
        Trainer(TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, init_actor=str(tmp_path / "clone"),
                            sac=SACConfig(hidden=16)), tmp_path / "run2", progress=False)
    # the CLI refuses a clone of another width before writing anything
    rc = main(["train", "--init-actor", str(tmp_path / "clone"), "--out", str(tmp_path / "cli"), "--no-progress"])
    assert rc == 2 and not (tmp_path / "cli").exists()
    assert "16 hidden units" in capsys.readouterr().err
    tr.save()  # --resume brings the prior back from the checkpoint, not from the clone's directory
    (tmp_path / "clone" / "policy.pt").unlink()
    again = Trainer(cfg, tmp_path / "run", resume=True, progress=False)
    torch.testing.assert_close(again.agent.prior(obs)[0], mu)
    assert again.agent.prior_weight == 0.5


def test_train_cli_init_actor_errors(tmp_path, capsys):
    assert main(["train", "--init-actor", str(tmp_path / "none"), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "--init-actor" in capsys.readouterr().err
    assert main(["train", "--prior-weight", "1", "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "need init_actor (--init-actor)" in capsys.readouterr().err
    for flag, v in (("--init-alpha", "0"), ("--init-std", "nan"), ("--learning-starts", "0"),
                    ("--critic-warmup", "-1")):
        assert main(["train", flag, v, "--out", str(tmp_path / "r"), "--no-progress"]) == 2
        assert flag in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--init-actor", str(tmp_path), "--no-progress"]) == 2
    assert "cannot change on --resume" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_structure_reaches_the_pools_and_is_checked(tmp_path, capsys):
    for v in ("1.5", "-0.1", "nan"):
        assert main(["train", "--structure", v, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
        assert "--structure" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--structure", "0.5", "--no-progress"]) == 2
    assert "cannot change on --resume" in capsys.readouterr().err
    cfg = TrainConfig(episodes=1, envs=2, layouts=6, tasks_per_layout=2, structure=1.0, sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path / "ok", progress=False)
    names = [{o.name.split("_")[0] for o in scn.static} for scn in tr.env.pool]
    assert all(n & {"row", "door", "grid"} for n in names)


def test_sac_fine_tunes_a_mode_head_clone_and_keeps_its_modes(tmp_path):
    """A clone with the mode head (the shipped recipe's): the run's actor gets it (config and
    policy.json say so), acts as the clone, and the prior's cross-entropy holds the mode choice."""
    heads = 4
    torch.manual_seed(0)
    clone = Policy(Actor(48, 3, 16, modes=heads),
                   {"obs_dim": 48, "act_dim": 3, "hidden": 16, "modes": heads,
                    "action_mode": "hierarchical", "velocity_in_state": True, "steer_in_state": True})
    clone.save(tmp_path / "clone")
    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, velocity_in_state=True, steer_in_state=True,
                      init_actor=str(tmp_path / "clone"), prior_weight=1.0, sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    sac_cfg = json.loads((tmp_path / "run" / "config.json").read_text())["sac"]
    assert tr.agent.actor.modes == heads and sac_cfg["modes"] == heads
    obs = torch.rand(64, 48)
    torch.testing.assert_close(tr.agent.actor(obs)[0], clone.actor(obs)[0])
    assert tr.policy().meta["modes"] == heads
    with torch.no_grad():
        logits = clone.actor.heads(obs)[1]  # at the start only the CE's own entropy term is left
        want = float(torch.nn.functional.cross_entropy(logits, logits.argmax(-1)))
        assert float(prior_loss(tr.agent.actor, tr.agent.prior, obs)) == pytest.approx(want, rel=1e-5)
        tr.agent.actor.mode.bias.copy_(torch.zeros(heads).index_fill_(0, torch.tensor(heads - 1), 50.0))  # always RM
        assert float(prior_loss(tr.agent.actor, tr.agent.prior, obs)) > 5.0  # the prior's modes pull back


def test_a_policy_of_an_experiments_actor_shape_is_refused(tmp_path, capsys):
    """A residual mean, a mode body or a signed (8) head is the imitation experiments' actor,
    not a deployable one: loading it (to deploy or to fine-tune) says so, nothing crashes."""
    meta = {"obs_dim": 48, "act_dim": 3, "hidden": 16, "modes": 4, "action_mode": "hierarchical"}
    Policy(Actor(48, 3, 16, modes=4), meta).save(tmp_path / "ok")
    assert Policy.load(tmp_path / "ok").actor.modes == 4
    for key, value, message in (("residual", 41, "residual: an experiment's actor shape"),
                                ("mode_hidden", 8, "mode_hidden: an experiment's actor shape"),
                                ("modes", 8, "modes=4")):
        bad = tmp_path / key
        Policy(Actor(48, 3, 16, modes=4), {**meta, key: value}).save(bad)
        with pytest.raises(PolicyError, match=message):
            Policy.load(bad)
        assert main(["train", "--init-actor", str(bad), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
        assert message in capsys.readouterr().err
    assert json.loads((tmp_path / "ok" / "policy.json").read_text())["modes"] == 4


def test_max_updates_stops_training_at_exactly_that_many_updates(tmp_path, capsys):
    """An exact stop point (a wall-clock limit stops wherever the clock says)."""
    cfg = TrainConfig(episodes=1000, envs=2, layouts=2, tasks_per_layout=2, learning_starts=40, max_updates=25,
                      sac=SACConfig(hidden=16, batch_size=8))
    summary = Trainer(cfg, tmp_path / "run", progress=False).run()
    # the step that fills the buffer to learning_starts (the 20th of 2 envs) makes the first update
    assert summary["updates"] == 25 and summary["env_steps"] == 2 * (40 // 2 + 25 - 1)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["max_updates"] == 25
    assert main(["train", "--max-updates", "0", "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "--max-updates must be >= 1" in capsys.readouterr().err


RECIPES = Path(__file__).resolve().parents[1] / "services" / "policy" / "recipes"


def test_the_shipped_recipe_is_the_shipped_policys_config():
    """recipes/shipped.yaml is the shipped run's config.json but for where the clone is, and
    the exact stop point in place of the 42-minute clock that stopped the first run there."""
    recipe = TrainConfig.load(RECIPES / "shipped.yaml")
    shipped = TrainConfig.load(DEFAULT_POLICY / "config.json")
    assert (shipped.init_actor, shipped.time_limit_min, shipped.max_updates) == ("runs/clonemh_sel", 42.0, 0)
    want = replace(shipped, init_actor="runs/clone", time_limit_min=0.0, max_updates=53186,
                   sac=replace(shipped.sac, modes=0))  # (the run takes the clone's mode head)
    assert recipe == want and recipe.problem() is None


def test_train_config_file_options_override_it_and_unknown_keys_are_refused(tmp_path, capsys, monkeypatch):
    """--config FILE: its values, the options given beside it win; a key that is no field (at
    any depth), or a value of the wrong type, is refused by name before anything is written."""
    seen = []
    monkeypatch.setattr(train, "Trainer", lambda cfg, out, **kw: seen.append(cfg) or pytest.fail("stop"))
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text("episodes: 3\nroute_frac: 0.5\nlayouts: 16\nsac:\n  init_alpha: 0.05\n")
    with pytest.raises(pytest.fail.Exception):
        main(["train", "--config", str(recipe), "--episodes", "7", "--init-alpha", "0.1", "--out", str(tmp_path / "a")])
    cfg = seen[-1]
    assert (cfg.episodes, cfg.route_frac, cfg.layouts, cfg.sac.init_alpha) == (7, 0.5, 16, 0.1)
    assert cfg.sac.hidden == train.SACConfig().hidden  # the rest: the defaults
    for text, message in (("epsiodes: 3\n", "unknown key(s) epsiodes"), ("sac:\n  alpha: 1\n", "unknown key(s) sac.alpha"),
                          ("episodes: 2.5\n", "episodes must be an integer"), ("curriculum: 1\n", "true or false"),
                          ("- 1\n", "expected a mapping"), ("episodes: [\n", "cannot parse YAML"),
                          ("route_frac: 2\n", "route_frac (--routes) must be a share")):
        recipe.write_text(text)
        assert main(["train", "--config", str(recipe), "--out", str(tmp_path / "b"), "--no-progress"]) == 2
        assert message in capsys.readouterr().err, text
    assert main(["train", "--config", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "b")]) == 2
    assert "config file not found" in capsys.readouterr().err
    assert not (tmp_path / "b").exists() and len(seen) == 1


def test_the_makefiles_old_flags_and_the_recipe_give_one_config(tmp_path, monkeypatch):
    """`make policy` ran the SAC stage as ten options; the recipe gives the Trainer the same config."""
    clone = tmp_path / "clone"
    Policy(Actor(48, 3, 512, modes=4), {"obs_dim": 48, "act_dim": 3, "hidden": 512, "modes": 4,
                                         "action_mode": "hierarchical", "velocity_in_state": True,
                                         "steer_in_state": True}).save(clone)
    seen = []
    monkeypatch.setattr(train, "Trainer", lambda cfg, out, **kw: seen.append(cfg) or pytest.fail("stop"))
    for argv in (["--config", str(RECIPES / "shipped.yaml"), "--init-actor", str(clone)],
                 ["--init-actor", str(clone), "--routes", "1", "--min-dwell", "2", "--learning-starts", "16000",
                  "--critic-warmup", "5000", "--init-alpha", "0.01", "--prior-weight", "5", "--episodes", "2459",
                  "--max-updates", "53186", "--seed", "0"]):
        with pytest.raises(pytest.fail.Exception):
            main(["train", *argv, "--out", str(tmp_path / "run"), "--force"])
    assert seen[0] == seen[1] and seen[0].velocity_in_state and seen[0].warmup == "policy"


def test_sparse_dropout_has_dropouts_law():
    """Each element dropped with probability p, independently; the kept ones scaled by 1/(1-p);
    identity in eval mode; seeded by torch."""
    from services.policy.networks import SparseDropout

    torch.manual_seed(0)
    d = SparseDropout(0.05)
    x = torch.ones(200, 100)
    outs = torch.stack([d(x) for _ in range(200)])
    dropped = (outs == 0).float()
    assert dropped.mean().item() == pytest.approx(0.05, abs=0.002)  # 4e6 draws: sd 1e-4
    per_elem = dropped.mean(0)  # each element's own rate: 200 draws, sd 0.015
    assert per_elem.std().item() == pytest.approx(math.sqrt(0.05 * 0.95 / 200), rel=0.1)
    counts = dropped.sum((1, 2))  # Binomial(20000, 0.05) per draw: sd 30.8
    assert counts.std().item() == pytest.approx(math.sqrt(20000 * 0.05 * 0.95), rel=0.25)
    assert torch.allclose(outs[outs != 0], torch.tensor(1 / 0.95))
    assert torch.equal(d.eval()(x), x)
    torch.manual_seed(7)
    a = SparseDropout(0.1)(x)
    torch.manual_seed(7)
    assert torch.equal(SparseDropout(0.1)(x), a)
    with pytest.raises(ValueError):
        SparseDropout(1.0)


def test_sigterm_stops_a_run_with_a_usable_checkpoint(tmp_path):
    """kill (or a container's stop) ends a run as Ctrl-C does: saved, summary says interrupted.
    Started as a background job would be, with SIGINT ignored."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--out", str(out), "--episodes", "100000",
                             "--envs", "2", "--learning-starts", "50", "--no-progress"],
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not (out / "metrics.csv").is_file() or (out / "metrics.csv").stat().st_size < 200:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read() if proc.poll() is not None else "slow"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130  # the CLI's exit status for an interrupted run
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True
    assert Policy.load(out).meta["episodes"] >= 1 and (out / "checkpoint.pt").is_file()
