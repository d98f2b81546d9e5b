"""Behaviour cloning of DWA (services/policy/imitate.py): real DWA routes, a fit that learns."""

from __future__ import annotations

import numpy as np
import torch

from services.policy.imitate import ImitateConfig, collect, fit
from services.policy.networks import Actor
from services.sim.observation import OBS_DIM


def test_dwa_routes_give_states_and_actions_in_range():
    obs, act, success = collect(ImitateConfig(), 2, np.random.default_rng(3))
    assert obs.shape[1] == OBS_DIM and act.shape == (len(obs), 3) and len(obs) > 50
    assert np.all(np.abs(act) <= 1.0) and act[:, 0].std() > 0.05  # DWA varies its twist
    assert 0.0 <= success <= 1.0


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
    import pytest

    from services.policy.imitate import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", "/nonexistent/never", "--min-dwell", "-1"])
    assert exc.value.code == 2 and "--min-dwell must be >= 0" in capsys.readouterr().err
    # seed 5: a route on which DWA switches modes (on seed 3's it now drives one mode throughout)
    held = collect(ImitateConfig(min_dwell=5.0), 1, np.random.default_rng(5))
    free = collect(ImitateConfig(min_dwell=0.0), 1, np.random.default_rng(5))
    assert len(held[0]) > 0 and len(free[0]) > 0
    assert not (len(held[0]) == len(free[0]) and np.array_equal(held[1], free[1]))  # another controller, other labels


def test_expert_margin_changes_the_dwa_labels(capsys):
    import pytest

    from services.policy.imitate import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", "/nonexistent/never", "--expert-margin", "-0.5"])
    assert exc.value.code == 2 and "--expert-margin must be a finite value >= 0" in capsys.readouterr().err
    # seed 4: a route that passes obstacles closer than 0.6 m (on seed 5's it never does)
    wide = collect(ImitateConfig(expert_margin=0.6), 1, np.random.default_rng(4))
    tight = collect(ImitateConfig(), 1, np.random.default_rng(4))
    assert len(wide[0]) > 0 and len(tight[0]) > 0
    assert not (len(wide[0]) == len(tight[0]) and np.array_equal(wide[1], tight[1]))  # another expert, other labels


def test_routes_in_two_or_three_processes_give_the_same_data():
    from dataclasses import replace

    two = collect(replace(ImitateConfig(), workers=2), 3, np.random.default_rng(7))
    three = collect(replace(ImitateConfig(), workers=3), 3, np.random.default_rng(7))
    assert len(two[0]) > 50 and np.array_equal(two[0], three[0]) and np.array_equal(two[1], three[1])
    assert two[2] == three[2]
    one = collect(ImitateConfig(), 3, np.random.default_rng(7))  # one process: one stream, other routes
    assert len(one[0]) > 50 and not np.array_equal(one[1][:50], two[1][:50])
