"""The split drivers of experiments/imitation/diagnose.py and the soft targets they share with relabel."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from experiments.imitation.__main__ import main  # `swervenav eval` with the drivers registered
from experiments.imitation.diagnose import SplitDriver
from experiments.imitation.relabel import expert, mode_targets, state_context
from experiments.imitation.variants import VariantActor, head_of
from services.common.robot import default_robot
from services.evaluate import EvalConfig, run_trial
from services.fuzzy.controller import ModeSelector
from services.policy.networks import MODE_MASKS, Actor, Policy, PolicyError
from services.sim.lidar import LidarConfig, normalise
from services.sim.scenario import load_scenario
from services.task.observation import TaskConfig, make_obs


N_OBS = 48  # the sector clone's state: 41 + twist + wheel angles


def _policy(tmp_path, mode: int | None = 1, modes: int = 4):
    """A small random mode-head policy on the 48-value state that always commits to ``mode``."""
    torch.manual_seed(3)
    actor = (VariantActor if modes == 8 else Actor)(N_OBS, 3, 32, modes=modes)
    if modes and mode is not None:
        with torch.no_grad():
            actor.mode.weight.zero_()
            actor.mode.bias.copy_(torch.zeros(modes).index_fill_(0, torch.tensor(mode), 5.0))
    meta = {"obs_dim": N_OBS, "act_dim": 3, "hidden": 32, "modes": modes,
            "velocity_in_state": True, "steer_in_state": True}
    Policy(actor, meta).save(tmp_path)
    return tmp_path


def _state(goal=(4.0, 1.0), clearance: float = 3.0, twist=(0.3, 0.0, 0.0)):
    """A 48-value state (open floor at ``clearance`` all round, a wall 0.4 m off the left side)."""
    robot, task = default_robot(), TaskConfig(velocity_in_state=True, steer_in_state=True)
    sectors = np.full(36, clearance)
    sectors[24:30] = 0.4  # sectors 24-29: +60..+120 deg, the left side
    d, b = math.hypot(*goal), math.atan2(goal[1], goal[0])
    obs = make_obs(robot, LidarConfig(), task, sectors[None], np.array([d]), np.array([b]), np.zeros((1, 3)),
                   np.asarray(twist)[None], np.zeros((1, 4)))[0]
    assert np.all(np.abs(normalise(sectors, LidarConfig()) - obs[:36]) < 1e-6)
    return obs


def _ctx(obs):
    return state_context(obs, default_robot(), TaskConfig())


def test_mode_targets_weigh_each_modes_samples_by_cost():
    """Hand case: two SM samples 0.03 apart in cost at T = 0.03 weigh 1 and 1/e; one OM
    sample; the LM sample is inadmissible; no RM sample."""
    robot = default_robot()
    samples = np.array([[0.5, 0.0, 0.05], [0.3, 0.0, 0.05], [0.4, 0.2, 0.0], [0.0, 0.3, 0.0]])
    sel = ModeSelector(robot)
    assert list(sel.select_batch(samples)[0]) == [0, 0, 1, 2]  # SM, SM, OM, LM
    last = {"samples": samples, "cost": np.array([1.0, 1.03, 1.06, 0.5]),
            "admissible": np.array([True, True, True, False])}
    best, probs, means = mode_targets(last, sel, robot.limits, 0.03)
    assert best[0] == 1.0 and best[1] == 1.06 and np.isinf(best[2:]).all()
    w = np.array([1.0, math.exp(-1.0)])
    sm = (w[:, None] * samples[:2]).sum(0) / w.sum() / robot.limits * MODE_MASKS[0]
    np.testing.assert_allclose(means[0], sm, rtol=1e-6)
    np.testing.assert_allclose(means[1], samples[2] / robot.limits * MODE_MASKS[1], rtol=1e-6)
    assert np.all(means[2:] == 0)
    e = np.array([1.0, math.exp(-2.0)])
    np.testing.assert_allclose(probs, np.r_[e / e.sum(), 0, 0], rtol=1e-6)


def test_each_driver_takes_its_half_from_where_it_says(tmp_path):
    robot, sel = default_robot(), ModeSelector(default_robot())
    path = _policy(tmp_path, mode=1)  # the policy always commits to OM
    obs = _state()
    pol = Policy.load(path)
    ref = expert(0.1)
    hard = np.asarray(ref.act(_ctx(obs))) / robot.limits
    last = ref.inner.last
    best, _, targets = mode_targets(last, sel, robot.limits, 0.03)
    with torch.no_grad():
        twists = np.tanh(pol.actor.heads(torch.as_tensor(obs)[None])[0][0].numpy())
    k_expert = int(sel.select_batch((hard * robot.limits)[None])[0][0])

    def drive(name):
        d = SplitDriver(path, name, robot)
        d.reset()
        return np.asarray(d.act(_ctx(obs)))

    np.testing.assert_allclose(drive("policy"), pol.act(obs), atol=1e-6)
    np.testing.assert_allclose(drive("expert"), hard, atol=1e-9)
    np.testing.assert_allclose(drive("expert-mode"), twists[k_expert], atol=1e-6)
    np.testing.assert_allclose(drive("clone-mode-soft"), targets[1], atol=1e-6)
    np.testing.assert_allclose(drive("soft-expert"), targets[int(np.argmin(best))], atol=1e-6)
    got = drive("clone-mode-best")  # the cheapest admissible OM sample
    om = last["admissible"] & (sel.select_batch(last["samples"])[0] == 1)
    assert om.any() and not om.all()
    j = int(np.argmin(np.where(om, last["cost"], np.inf)))
    np.testing.assert_allclose(got, last["samples"][j] / robot.limits, atol=1e-9)
    assert sel.select_batch((got * robot.limits)[None])[0][0] == 1


def test_a_signed_head_policy_takes_its_side_from_its_head(tmp_path):
    """8 heads: the policy commits to head 2, OM sliding right (vy < 0); the split drivers
    take the expert's best sample and soft target on that side."""
    robot, sel = default_robot(), ModeSelector(default_robot())
    path = _policy(tmp_path, mode=2, modes=8)
    obs = _state()
    ref = expert(0.1)
    ref.act(_ctx(obs))
    last = ref.inner.last
    _, _, targets = mode_targets(last, sel, robot.limits, 0.03, heads=8)

    def drive(name):
        d = SplitDriver(path, name, robot)
        d.reset()
        return np.asarray(d.act(_ctx(obs)))

    np.testing.assert_allclose(drive("clone-mode-soft"), targets[2], atol=1e-6)
    got = drive("clone-mode-best")
    heads = head_of(last["samples"], sel.select_batch(last["samples"])[0], 8)
    right = last["admissible"] & (heads == 2)
    assert right.any() and (last["admissible"] & (heads == 3)).any()  # both sides open: the head chose
    j = int(np.argmin(np.where(right, last["cost"], np.inf)))
    np.testing.assert_allclose(got, last["samples"][j] / robot.limits, atol=1e-9)
    assert got[1] < 0


def test_a_split_needs_a_mode_head_and_a_known_driver(tmp_path):
    robot = default_robot()
    plain = _policy(tmp_path / "plain", modes=0)
    with pytest.raises(PolicyError, match="mode-head"):
        SplitDriver(plain, "expert-mode", robot)
    with pytest.raises(ValueError, match="unknown driver"):
        SplitDriver(_policy(tmp_path / "mh"), "oracle", robot)
    with pytest.raises(ValueError, match="temperature"):
        SplitDriver(tmp_path / "mh", "clone-mode-soft", robot, temperature=0.0)


def test_the_expert_driver_drives_a_task_as_the_sector_dwa_does(tmp_path):
    """``proposed[expert]`` is the state-only DWA through the proposed method's loop: the
    same trial as ``--method dwa --dwa-view sectors`` at the same dwell and margin."""
    scn = load_scenario("S2")
    cfg = EvalConfig(backend="fast", policy=str(_policy(tmp_path)), min_dwell=2.0, dwa_margin=0.1)
    a = run_trial(scn, 5, "proposed", EvalConfig(**{**cfg.__dict__, "driver": "expert"}), seed=5)
    b = run_trial(scn, 5, "dwa", EvalConfig(**{**cfg.__dict__, "dwa_view": "sectors"}), seed=5)
    assert EvalConfig(driver="expert").label("proposed") == "proposed[expert]"
    assert a.success and (a.time, a.travelled, a.final_error) == (b.time, b.travelled, b.final_error)
    c = run_trial(scn, 5, "proposed", cfg, seed=5)  # the random policy itself does not get there
    assert not c.success


def test_eval_refuses_a_driver_outside_the_plain_proposed_method(capsys):
    assert main(["eval", "--method", "dwa", "--driver", "expert", "--backend", "fast", "--trials", "1"]) == 2
    assert main(["eval", "--driver", "expert", "--shield", "--backend", "fast", "--trials", "1"]) == 2
    assert "--driver applies" in capsys.readouterr().err



def test_the_experiments_eval_offers_the_drivers(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert all(d in out for d in ("expert", "soft-expert", "expert-mode", "clone-mode-best", "clone-mode-soft", "variant"))
