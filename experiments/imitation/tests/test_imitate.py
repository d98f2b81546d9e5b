"""Behaviour cloning of DWA (experiments/imitation/imitate.py): real DWA routes, a fit that learns."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import experiments.imitation.imitate as imitate
from experiments.imitation.imitate import ImitateConfig, bc_loss, collect, fit, label_modes, main, run
from experiments.imitation.relabel import perturb, relabel
from experiments.imitation.variants import HEAD_SIGN, VariantActor, head_masks, load_policy
from services.policy.networks import MODE_MASKS, Actor, Policy, PolicyError
from services.task.observation import OBS_DIM, TaskConfig, obs_bounds


def test_dwa_routes_give_states_and_actions_in_range():
    obs, act, success = collect(ImitateConfig(), 2, np.random.default_rng(3))
    assert obs.shape[1] == OBS_DIM and act.shape == (len(obs), 3) and len(obs) > 50
    assert np.all(np.abs(act) <= 1.0) and act[:, 0].std() > 0.05  # DWA varies its twist
    assert 0.0 <= success <= 1.0


def test_teb_can_be_the_expert_that_drives_and_labels(tmp_path, capsys):
    """--expert teb: TEB drives the first route and labels the clone's states in DAgger;
    the DWA-only options are refused with it."""
    obs, act, _ = collect(ImitateConfig(expert="teb", dist_min=3.0, dist_max=4.0), 1, np.random.default_rng(3))
    assert obs.shape[1] == OBS_DIM and act.shape == (len(obs), 3) and len(obs) > 20
    assert np.all(np.abs(act) <= 1.0) and np.abs(act).max() > 0.1
    out = tmp_path / "teb"
    assert main(["--out", str(out), "--expert", "teb", "--episodes", "1", "--dagger", "1", "--dagger-episodes", "1",
                 "--steps", "20"]) == 0
    assert Policy.load(out).meta["expert"] == "teb" and "TEB" in Policy.load(out).meta["trained_by"]
    rounds = json.loads((out / "imitate.json").read_text())["rounds"]
    assert [r["driver"] for r in rounds] == ["teb", "clone"]
    for extra in (["--expert-view", "sectors"], ["--expert-margin", "0.2"]):
        with pytest.raises(SystemExit) as exc:
            main(["--out", str(tmp_path / "no"), "--expert", "teb", *extra])
        assert exc.value.code == 2 and "need --expert dwa" in capsys.readouterr().err


@pytest.mark.parametrize("bad, message", [
    ({"expert": "rrt"}, "--expert must be one of dwa, teb"),
    ({"expert_view": "grid"}, "--expert-view must be points or sectors"),
    ({"expert": "teb", "expert_margin": 0.2}, "need --expert dwa"),
    ({"soft": 0.03, "expert_view": "sectors", "velocity_in_state": True}, "needs --mode-head"),
    ({"soft": 0.03, "mode_head": True}, "need the state-only expert"),
    ({"workers": 0}, "--workers must be >= 1"),
    ({"expert_margin": float("nan")}, "--expert-margin must be a finite value"),
])
def test_a_config_built_in_code_is_checked_like_the_cli(bad, message):
    """ImitateConfig refuses what the CLI refuses, so code that builds one directly cannot
    start a run that fails an hour in (an unknown expert used to fail in make_method)."""
    with pytest.raises(ValueError, match=message):
        ImitateConfig(**bad)
    with pytest.raises(ValueError, match=message):  # replace() runs the same checks
        replace(ImitateConfig(), **bad)
    assert ImitateConfig(signed_head=True, soft=0.03, expert_view="sectors", velocity_in_state=True).heads == 8


def test_the_clone_fits_dwa_far_better_than_an_untrained_actor():
    obs, act, _ = collect(ImitateConfig(), 3, np.random.default_rng(4))
    torch.manual_seed(0)
    actor = Actor(OBS_DIM, 3, 64)

    def error() -> float:
        with torch.no_grad():
            return float(((torch.tanh(actor(torch.as_tensor(obs))[0]) - torch.as_tensor(act)) ** 2).mean())

    before = error()
    fit(actor, obs, act, ImitateConfig(steps=600, batch=128, lr=1e-3), torch.Generator().manual_seed(0))
    assert error() < 0.3 * before


def test_the_variant_states_are_recorded_for_a_variant_clone():
    cfg = ImitateConfig(velocity_in_state=True, steer_in_state=True)
    obs, act, _ = collect(cfg, 1, np.random.default_rng(5))
    assert obs.shape[1] == OBS_DIM + 7 and len(act) == len(obs)
    assert np.abs(obs[:, 44:]).max() > 0.05  # DWA steered the wheels, and the state saw it


def test_min_dwell_and_shield_options_reach_the_rollouts(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--out", "/nonexistent/never", "--min-dwell", "-1"])
    assert exc.value.code == 2 and "--min-dwell must be >= 0" in capsys.readouterr().err
    # seed 5: a route on which DWA switches modes (on seed 3's it now drives one mode throughout)
    held = collect(ImitateConfig(min_dwell=5.0), 1, np.random.default_rng(5))
    free = collect(ImitateConfig(min_dwell=0.0), 1, np.random.default_rng(5))
    assert len(held[0]) > 0 and len(free[0]) > 0
    assert not (len(held[0]) == len(free[0]) and np.array_equal(held[1], free[1]))  # another controller, other labels


def test_expert_margin_changes_the_dwa_labels(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--out", "/nonexistent/never", "--expert-margin", "-0.5"])
    assert exc.value.code == 2 and "--expert-margin must be a finite value >= 0" in capsys.readouterr().err
    # seed 4: a route that passes obstacles closer than 0.6 m (on seed 5's it never does)
    wide = collect(ImitateConfig(expert_margin=0.6), 1, np.random.default_rng(4))
    tight = collect(ImitateConfig(), 1, np.random.default_rng(4))
    assert len(wide[0]) > 0 and len(tight[0]) > 0
    assert not (len(wide[0]) == len(tight[0]) and np.array_equal(wide[1], tight[1]))  # another expert, other labels


def test_routes_in_two_or_three_processes_give_the_same_data():
    two = collect(replace(ImitateConfig(), workers=2), 3, np.random.default_rng(7))
    three = collect(replace(ImitateConfig(), workers=3), 3, np.random.default_rng(7))
    assert len(two[0]) > 50 and np.array_equal(two[0], three[0]) and np.array_equal(two[1], three[1])
    assert two[2] == three[2]
    one = collect(ImitateConfig(), 3, np.random.default_rng(7))  # one process: one stream, other routes
    assert len(one[0]) > 50 and not np.array_equal(one[1][:50], two[1][:50])


def _two_mode_data(n: int = 2000, seed: int = 0):
    """States x in [-1, 1]^4: DWA turns in SM for x0 < -0.2, slides in OM for x0 > 0.2, and
    in between (where both cost about the same) picks either at random."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    turn, slide = np.array([0.9, 0.0, 0.5], np.float32), np.array([0.5, -0.6, 0.0], np.float32)
    slides = np.where(np.abs(x[:, 0]) < 0.2, rng.random(n) < 0.5, x[:, 0] > 0)
    return x, np.where(slides[:, None], slide, turn).astype(np.float32)


def test_labels_get_the_fuzzy_selectors_mode():
    act = np.array([[0.9, 0.0, 0.5], [0.5, -0.6, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], np.float32)
    assert label_modes(act).tolist() == [0, 1, 2, 3]  # SM, OM, LM, RM


def test_the_mode_head_commits_where_a_plain_clone_blends():
    """Where both modes are DWA's choice a plain regression outputs their average, vy and wz
    together, which the fuzzy layer drives as one mode, dropping the other; the mode
    head outputs one mode's twist."""
    obs, act = _two_mode_data()
    cfg = ImitateConfig(steps=1500, batch=128, lr=3e-3)
    torch.manual_seed(0)
    plain, head = Actor(4, 3, 32), Actor(4, 3, 32, modes=4)
    fit(plain, obs, act, cfg, torch.Generator().manual_seed(0))
    fit(head, obs, act, cfg, torch.Generator().manual_seed(0))
    both = torch.tensor([[0.0, 0.3, -0.5, 0.1], [0.05, -0.6, 0.2, 0.8]])  # where DWA picks either
    out_plain, out_head = plain.deterministic(both).numpy(), head.deterministic(both).numpy()
    assert np.all((np.abs(out_plain[:, 1]) > 0.1) & (np.abs(out_plain[:, 2]) > 0.1))  # the average: vy and wz
    assert np.all((out_head[:, 1] == 0) | (out_head[:, 2] == 0))  # one mode's twist: never both
    clear = torch.tensor([[-0.6, 0.3, -0.5, 0.1], [0.6, 0.3, -0.5, 0.1]])  # one mode is DWA's
    assert label_modes(head.deterministic(clear).numpy()).tolist() == [0, 1]
    x, act = _two_mode_data(500, seed=1)
    sure = np.abs(x[:, 0]) > 0.25
    with torch.no_grad():
        k = head.heads(torch.as_tensor(x[sure]))[1].argmax(-1).numpy()
    assert (k == label_modes(act[sure])).mean() > 0.97


def test_a_mode_head_policy_round_trips_and_acts_as_its_torch_actor(tmp_path):
    torch.manual_seed(1)
    actor = Actor(OBS_DIM, 3, 16, modes=4)
    with torch.no_grad():
        actor.mode.weight.mul_(30.0)  # logits that vary enough for every mode to win somewhere
    Policy(actor, {"obs_dim": OBS_DIM, "act_dim": 3, "hidden": 16, "modes": 4}).save(tmp_path)
    pol = Policy.load(tmp_path)
    x = np.random.default_rng(2).normal(size=(200, OBS_DIM)).astype(np.float32)
    want = actor.deterministic(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(pol.act(x), want, atol=1e-5)
    means, logits = actor.heads(torch.as_tensor(x))
    k = logits.argmax(-1).numpy()
    assert set(k) == {0, 1, 2, 3}  # the one-observation path below meets every mode
    np.testing.assert_allclose(np.stack([pol.act(r) for r in x]), want, atol=1e-5)
    masks = np.array([[1, 0, 1], [1, 1, 0], [0, 1, 0], [0, 0, 1]])
    assert np.all(want[masks[k] == 0] == 0)  # what the chosen mode cannot drive is exactly zero
    with np.testing.assert_raises(ValueError):
        Actor(OBS_DIM, 2, 16, modes=4)  # the mode masks are for (vx, vy, wz)


def test_signed_heads_split_each_mode_by_the_sign_it_steers_with():
    act = np.array([[0.9, 0.0, 0.5], [0.9, 0.0, -0.5], [0.5, -0.6, 0.0], [0.5, 0.6, 0.0],
                    [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], np.float32)
    assert label_modes(act).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert label_modes(act, 8).tolist() == [1, 0, 2, 3, 5, 4, 6, 7]  # SM by wz, OM and LM by vy, RM by wz
    np.testing.assert_array_equal(head_masks(8)[label_modes(act, 8)], head_masks(4)[label_modes(act)])
    with pytest.raises(ValueError, match="4 or 8 heads"):
        head_masks(6)
    with pytest.raises(ValueError, match="modes=4"):
        VariantActor(OBS_DIM, 3, 16, modes=6)


def test_the_signed_head_picks_a_side_where_a_mode_head_averages_both():
    """States where DWA slides left or right round an obstacle in OM, at random: the mode
    head regresses their average (straight on, vy ~ 0), the signed head commits to a side."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (4000, 4)).astype(np.float32)
    side = np.where(rng.random(4000) < 0.5, -1.0, 1.0)
    act = np.stack([np.full(4000, 0.5), 0.6 * side, np.zeros(4000)], axis=1).astype(np.float32)
    cfg = ImitateConfig(steps=1500, batch=128, lr=3e-3)
    torch.manual_seed(0)
    four, eight = Actor(4, 3, 32, modes=4), VariantActor(4, 3, 32, modes=8)
    fit(four, obs, act, cfg, torch.Generator().manual_seed(0))
    fit(eight, obs, act, cfg, torch.Generator().manual_seed(0))
    x = torch.as_tensor(rng.uniform(-1, 1, (50, 4)).astype(np.float32))
    assert np.all(np.abs(four.deterministic(x).numpy()[:, 1]) < 0.2)
    assert np.all(np.abs(np.abs(eight.deterministic(x).numpy()[:, 1]) - 0.6) < 0.1)


def test_a_signed_head_policy_round_trips_and_acts_as_its_torch_actor(tmp_path):
    torch.manual_seed(5)  # a seed whose logits let every head win somewhere
    actor = VariantActor(OBS_DIM, 3, 16, modes=8)
    with torch.no_grad():
        actor.mode.weight.mul_(30.0)
    Policy(actor, {"obs_dim": OBS_DIM, "act_dim": 3, "hidden": 16, **actor.shape_meta()}).save(tmp_path)
    with pytest.raises(PolicyError, match="modes=4"):  # not a shape the product deploys
        Policy.load(tmp_path)
    pol = load_policy(tmp_path)
    assert pol.actor.modes == 8
    x = np.random.default_rng(2).normal(size=(2000, OBS_DIM)).astype(np.float32)
    want = actor.deterministic(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(pol.act(x), want, atol=1e-5)
    k = actor.heads(torch.as_tensor(x))[1].argmax(-1).numpy()
    assert set(k) == set(range(8))
    np.testing.assert_allclose(np.stack([pol.act(r) for r in x]), want, atol=1e-5)
    assert np.all(want[head_masks(8)[k] == 0] == 0)


def test_a_residual_actor_starts_from_the_measured_twist_and_round_trips(tmp_path):
    """m_k(s) = M_k (f_k(s) + atanh(clip(v, -0.99, 0.99))): with f = 0 it sends M_k v, and the
    numpy policy equals the torch actor, one observation and a batch, plain and mode head."""
    n = OBS_DIM + 3
    x = np.random.default_rng(3).uniform(-1, 1, (200, n)).astype(np.float32)
    v = np.clip(x[:, OBS_DIM:], -0.99, 0.99)
    masks = np.array([[1, 0, 1], [1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    for modes in (0, 4):
        torch.manual_seed(1)
        actor = VariantActor(n, 3, 16, modes=modes, residual=OBS_DIM)
        with torch.no_grad():
            actor.mean.weight.zero_()
            actor.mean.bias.zero_()
            if modes:
                actor.mode.weight.mul_(30.0)
        want = actor.deterministic(torch.as_tensor(x)).numpy()
        if modes:
            k = actor.heads(torch.as_tensor(x))[1].argmax(-1).numpy()
            assert set(k) == {0, 1, 2, 3}
            np.testing.assert_allclose(want, v * masks[k], atol=1e-5)  # keep what the mode drives of v
        else:
            np.testing.assert_allclose(want, v, atol=1e-5)
        with torch.no_grad():
            actor.mean.bias.add_(0.3)  # a learned change moves it off the copy, same in numpy
        meta = {"obs_dim": n, "act_dim": 3, "hidden": 16, "modes": modes, "residual": OBS_DIM}
        Policy(actor, meta).save(tmp_path / str(modes))
        with pytest.raises(PolicyError, match="residual: an experiment's actor shape"):
            Policy.load(tmp_path / str(modes))
        pol = load_policy(tmp_path / str(modes))
        assert pol.actor.residual == OBS_DIM
        want = actor.deterministic(torch.as_tensor(x)).numpy()
        np.testing.assert_allclose(pol.act(x), want, atol=1e-5)
        np.testing.assert_allclose(np.stack([pol.act(r) for r in x]), want, atol=1e-5)
    with pytest.raises(ValueError, match="residual"):
        VariantActor(n, 3, 16, residual=n - 2)  # the twist would run off the end of the state


def test_a_mode_body_actor_picks_its_modes_from_its_own_mlp_and_round_trips(tmp_path):
    """mode_hidden > 0: the logits depend on the mode body only (the means' body can change
    without moving them), and the numpy policy equals the torch actor."""
    torch.manual_seed(2)
    actor = VariantActor(OBS_DIM, 3, 16, modes=4, mode_hidden=32)
    x = torch.as_tensor(np.random.default_rng(4).normal(size=(300, OBS_DIM)).astype(np.float32))
    with torch.no_grad():
        actor.mode.weight.mul_(30.0)
        actor.mode.bias.zero_()
        logits = actor.heads(x)[1].clone()
        for m in actor.body.parameters():
            m.add_(1.0)
        torch.testing.assert_close(actor.heads(x)[1], logits)  # the shared body no longer moves the modes
    assert set(logits.argmax(-1).numpy()) == {0, 1, 2, 3}
    Policy(actor, {"obs_dim": OBS_DIM, "act_dim": 3, "hidden": 16, "modes": 4, "mode_hidden": 32}).save(tmp_path)
    pol = load_policy(tmp_path)
    want = actor.deterministic(x).numpy()
    np.testing.assert_allclose(pol.act(x.numpy()), want, atol=1e-5)
    np.testing.assert_allclose(np.stack([pol.act(r) for r in x.numpy()]), want, atol=1e-5)
    with pytest.raises(ValueError, match="mode head"):
        VariantActor(OBS_DIM, 3, 16, mode_hidden=8)
    meta = tmp_path / "policy.json"
    meta.write_text(meta.read_text().replace('"mode_hidden": 32', '"mode_hidden": -1'))
    with pytest.raises(PolicyError, match="bad policy metadata"):  # a corrupt shape is named, not a crash
        load_policy(tmp_path)


def test_select_keeps_the_candidate_that_reaches_most_validation_routes(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--out", "/nonexistent/never", "--select", "0"])
    assert exc.value.code == 2 and "--select and --val-routes must be >= 1" in capsys.readouterr().err
    cfg = ImitateConfig(episodes=2, dagger=0, steps=300, batch=64, lr=1e-3, hidden=32, mode_head=True,
                        select=3, val_routes=3)
    summary = run(cfg, tmp_path, progress=False)
    sel = summary["selection"]
    assert [c["candidate"] for c in sel["candidates"]] == ["chained", "fresh fit, seed 1", "fresh fit, seed 2"]
    rates = [c["validation_success"] for c in sel["candidates"]]
    assert all(0.0 <= r <= 1.0 for r in rates)
    chosen = next(c for c in sel["candidates"] if c["candidate"] == sel["chosen"])
    assert chosen["validation_success"] == max(rates)  # ties: the first of the best
    assert summary["final_loss"] == chosen["fit_loss"] and all(c["fit_loss"] > 0 for c in sel["candidates"])
    assert json.loads((tmp_path / "imitate.json").read_text())["selection"]["chosen"] == sel["chosen"]
    assert not (tmp_path / "candidate").exists() and Policy.load(tmp_path).actor.modes == 4


def test_an_annealed_fit_ends_on_the_ema_of_cosine_decayed_steps():
    """fit(anneal=True) by hand: lr_i = lr/2 (1 + cos(pi i / N)), theta_ema <- d theta_ema + (1 - d) theta."""
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(64, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, (64, 3)).astype(np.float32)
    cfg = ImitateConfig(batch=16, lr=1e-2, ema_decay=0.5)
    torch.manual_seed(0)
    start = Actor(OBS_DIM, 3, 8, modes=4)
    annealed = copy.deepcopy(start)
    fit(annealed, obs, act, cfg, torch.Generator().manual_seed(0), steps=4, anneal=True)

    ref, ema = copy.deepcopy(start), [p.detach().clone() for p in start.parameters()]
    opt = torch.optim.Adam(ref.parameters(), lr=cfg.lr)
    gen, k = torch.Generator().manual_seed(0), torch.as_tensor(label_modes(act))
    lrs = []
    for i in range(4):
        opt.param_groups[0]["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * i / 4))
        lrs.append(opt.param_groups[0]["lr"])
        idx = torch.randint(0, 64, (16,), generator=gen)
        opt.zero_grad()
        bc_loss(ref, torch.as_tensor(obs[idx]), torch.as_tensor(act[idx]), k[idx]).backward()
        opt.step()
        ema = [0.5 * e + 0.5 * p.detach() for e, p in zip(ema, ref.parameters())]
    assert lrs[0] == cfg.lr and lrs[2] == pytest.approx(cfg.lr / 2)  # the cosine: full, ..., half, ...
    for got, want in zip(annealed.parameters(), ema):
        torch.testing.assert_close(got.detach(), want)  # the averaged weights, not the last step's
    assert not all(torch.equal(g, p) for g, p in zip(annealed.parameters(), ref.parameters()))
    plain = copy.deepcopy(start)
    fit(plain, obs, act, cfg, torch.Generator().manual_seed(0), steps=4)
    assert not all(torch.equal(g, p) for g, p in zip(plain.parameters(), ref.parameters()))  # other steps


def test_select_steps_and_anneal_need_fresh_fits(capsys):
    for argv in (["--select-anneal"], ["--select", "1", "--select-steps", "100"], ["--select", "3", "--select-steps", "0"]):
        with pytest.raises(SystemExit) as exc:
            main(["--out", "/nonexistent/never", *argv])
        assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "K must be >= 2" in err and "--select-steps must be >= 1" in err


# ---- the state-only expert's offline labels (experiments/imitation/relabel.py) ----------
@pytest.fixture(scope="module")
def sector_route():
    """States and labels of one route driven by the state-only DWA (48-value state)."""
    cfg = ImitateConfig(velocity_in_state=True, steer_in_state=True, expert_view="sectors")
    obs, act, _ = collect(cfg, 1, np.random.default_rng(5))
    assert len(obs) > 50
    return obs, act


def test_the_state_only_expert_relabels_its_recorded_states(sector_route):
    """Its label is a function of the state: offline it gives back what the loop recorded."""
    obs, act = sector_route
    hard = relabel(obs[:120]).hard
    assert np.mean(np.abs(hard - act[:120]).max(axis=1) < 1e-4) >= 0.98
    with pytest.raises(ValueError, match="velocity_in_state"):  # the method's 41 values hold no twist
        relabel(obs[:5, :41])


def test_soft_labels_are_per_mode_and_sharpen_into_the_hard_label(sector_route):
    obs = sector_route[0][:60]
    warm = relabel(obs, temperature=0.03)
    assert np.allclose(warm.probs.sum(axis=1), 1.0, atol=1e-5) and (warm.probs >= 0).all()
    assert np.all(np.abs(warm.means) <= 1.0 + 1e-6)
    assert np.all(warm.means * (1 - MODE_MASKS)[None] == 0.0)  # each mode's target drives only that mode
    assert (warm.probs.max(axis=1) < 0.999).any()  # near-ties between modes share the mass
    cold = relabel(obs, temperature=1e-6)  # T -> 0: all mass on DWA's own choice, its twist exactly
    k = label_modes(cold.hard)
    rows = np.arange(len(obs))
    assert np.mean(cold.probs[rows, k] > 0.999) >= 0.95
    sharp = cold.probs[rows, k] > 0.999
    np.testing.assert_allclose(cold.means[rows, k][sharp], (cold.hard * MODE_MASKS[k])[sharp], atol=1e-4)
    with pytest.raises(ValueError, match="temperature"):
        relabel(obs, temperature=0.0)


def test_signed_soft_labels_split_each_modes_samples_by_side(sector_route):
    """8 heads: each mode's best cost is the better of its two sides' and its targets lie on
    their side; T -> 0 puts the mass on the head of DWA's own choice."""
    obs = sector_route[0][:60]
    four, eight = relabel(obs, temperature=0.03), relabel(obs, temperature=0.03, heads=8)
    assert eight.probs.shape == (60, 8) and eight.means.shape == (60, 8, 3)
    np.testing.assert_array_equal(eight.hard, four.hard)
    assert np.allclose(eight.probs.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(eight.means * (1 - head_masks(8))[None] == 0.0)
    lateral = eight.means[:, np.arange(8), np.repeat(HEAD_SIGN, 2)]  # (60, 8): each head's steering component
    live = eight.probs > 1e-6
    assert np.all(lateral[:, 0::2][live[:, 0::2]] <= 0) and np.all(lateral[:, 1::2][live[:, 1::2]] >= 0)
    cold = relabel(obs, temperature=1e-6, heads=8)
    rows = np.arange(len(obs))
    assert np.mean(cold.probs[rows, label_modes(cold.hard, 8)] > 0.999) >= 0.95


def test_perturbed_copies_stay_in_bounds_and_keep_the_imu_and_wheels(sector_route):
    obs = sector_route[0]
    copy = perturb(obs, np.random.default_rng(0))
    low, high = obs_bounds(TaskConfig(velocity_in_state=True, steer_in_state=True))
    assert copy.shape == obs.shape and copy.dtype == np.float32
    assert np.all(copy >= low - 1e-6) and np.all(copy <= high + 1e-6)
    assert np.array_equal(copy[:, 38:41], obs[:, 38:41]) and np.array_equal(copy[:, 44:], obs[:, 44:])
    moved = np.abs(copy - obs)
    assert 0.01 < moved[:, :36].mean() < 0.05 and moved[:, 41:44].mean() > 0.01


def test_imitate_relabels_saved_data_for_its_last_fit(sector_route, tmp_path, capsys):
    """--from-data, --augment and --soft end to end: the last fit learns from the original
    states and their copies, all labelled offline, and says so in imitate.json."""
    obs, act = sector_route
    data = tmp_path / "data.npz"
    np.savez_compressed(data, obs=obs[:80], act=act[:80])
    common = ["--velocity-in-state", "--steer-in-state", "--expert-view", "sectors", "--dagger", "0"]
    out = tmp_path / "soft"
    assert main(["--out", str(out), "--from-data", str(data), *common, "--mode-head", "--augment", "1",
                 "--soft", "0.03", "--steps", "20", "--final-steps", "30"]) == 0
    log = json.loads((out / "imitate.json").read_text())
    assert log["rounds"][0] == {"round": 0, "driver": "data", "data": str(data), "samples": 80}
    assert log["rounds"][-1]["round"] == "relabel" and log["rounds"][-1]["samples"] == 160
    policy = Policy.load(out)
    assert policy.meta["augment"] == 1 and policy.meta["soft"] == 0.03 and policy.meta["samples"] == 160
    assert np.all(np.abs(policy.act(obs[:5])) <= 1.0)
    assert main(["--out", str(tmp_path / "shaped"), "--from-data", str(data), *common, "--mode-head", "--soft", "0.03",
                 "--residual", "--mode-hidden", "16", "--steps", "20", "--final-steps", "30"]) == 0
    shaped = load_policy(tmp_path / "shaped")  # the actor's shape options reach the saved policy
    assert shaped.actor.residual == 41 and shaped.actor.mode_hidden == 16 and shaped.meta["mode_hidden"] == 16
    assert main(["--out", str(tmp_path / "signed"), "--from-data", str(data), *common, "--signed-head",
                 "--soft", "0.03", "--steps", "20", "--final-steps", "30"]) == 0
    assert load_policy(tmp_path / "signed").actor.modes == 8 and load_policy(tmp_path / "signed").meta["modes"] == 8
    # refused: offline labels without the state-only expert, soft labels without a mode head, bad files
    for argv, message in ((["--augment", "2"], "need the state-only expert"),
                          ([*common, "--soft", "0.03"], "needs --mode-head"),
                          ([*common, "--mode-hidden", "16"], "needs --mode-head"),
                          (["--residual"], "needs --velocity-in-state"),
                          ([*common, "--soft", "-1", "--mode-head"], "finite temperature"),
                          ([*common, "--final-steps", "10"], "with --augment or --soft"),
                          ([*common, "--from-data", str(tmp_path / "none.npz")], "no such file")):
        with pytest.raises(SystemExit) as exc:
            main(["--out", str(tmp_path / "never"), *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err, argv
    bad = tmp_path / "short.npz"
    np.savez(bad, obs=obs[:10, :41], act=act[:10])  # recorded without the twist: does not fit the state
    assert main(["--out", str(tmp_path / "never"), "--from-data", str(bad), *common]) == 2
    assert "do not fit a 48-value state" in capsys.readouterr().err


RECIPE = Path(__file__).resolve().parents[3] / "services" / "policy" / "recipes" / "clone.yaml"


def test_the_clone_recipe_is_the_shipped_clones_config_and_the_makefiles_old_flags(monkeypatch, tmp_path, capsys):
    """recipes/clone.yaml gives run() the config `make policy`'s ten options gave it, and every
    setting the shipped clone logged (services/policy/trained/clone.json); options override it,
    unknown keys are refused."""
    seen = []
    monkeypatch.setattr(imitate, "run", lambda cfg, out, progress=True, save_data=False: seen.append(cfg))
    assert main(["--config", str(RECIPE), "--out", str(tmp_path / "a")]) == 0
    assert main(["--out", str(tmp_path / "b"), "--velocity-in-state", "--steer-in-state", "--shield", "--dagger", "6",
                 "--steps", "8000", "--seed", "0", "--expert-margin", "0.25", "--mode-head", "--select", "3"]) == 0
    assert seen[0] == seen[1]
    logged = json.loads((RECIPE.parents[1] / "trained" / "clone.json").read_text())["config"]
    assert {k: getattr(seen[0], k) for k in logged} == logged
    assert main(["--config", str(RECIPE), "--out", str(tmp_path / "c"), "--dagger", "2"]) == 0
    assert seen[2] == replace(seen[0], dagger=2)
    bad = tmp_path / "bad.yaml"
    for text, message in (("dager: 2\n", "unknown key(s) dager"), ("steps: 1.5\n", "steps must be an integer"),
                          ("soft: 0.03\n", "need the state-only expert")):
        bad.write_text(text)
        with pytest.raises(SystemExit) as exc:
            main(["--config", str(bad), "--out", str(tmp_path / "d")])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert len(seen) == 3
