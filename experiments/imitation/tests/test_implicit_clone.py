"""The implicit-clone experiment (experiments/imitation/implicit_clone.py): its windows are DWA's own, the
driver ranks exactly the twists it was trained on, and a short fit learns DWA's choice."""

from __future__ import annotations

from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments.imitation import implicit_clone
from experiments.imitation.imitate import ImitateConfig, collect
from services.common.robot import default_robot
from services.fuzzy.controller import ModeSelector
from services.planner.dwa import DWAParams
from services.planner.local import LocalContext


@pytest.fixture(scope="module")
def ic():
    return implicit_clone


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """One route of the state-only DWA (48-value states), saved as `clone --save-data` does."""
    cfg = ImitateConfig(velocity_in_state=True, steer_in_state=True, expert_view="sectors", dist_min=3.0, dist_max=5.0)
    obs, act, _ = collect(cfg, 1, np.random.default_rng(5))
    path = tmp_path_factory.mktemp("ic") / "data.npz"
    np.savez(path, obs=obs[:80], act=act[:80])
    return path


def test_windows_are_dwas_and_the_driver_ranks_the_same_twists(ic, route, tmp_path):
    out = tmp_path / "win.npz"
    ic.windows(Namespace(data=str(route), out=str(out), workers=1))
    w, d = np.load(out), np.load(route)
    real = np.isfinite(w["cost"])
    assert w["samples"].shape == (len(d["obs"]), ic.WINDOW, 3) and real.sum(1).min() >= 1
    # the label recorded in the loop is the cheapest admissible twist of the window (relabelling
    # gives back 99.95 % of recorded labels: test_imitate)
    has = w["ok"].any(1)
    best = np.argmin(np.where(w["ok"], w["cost"], np.inf), axis=1)
    same = np.abs(w["samples"][np.arange(len(best)), best].astype(np.float32) - d["act"]).max(axis=1) < 2e-3
    assert has.mean() > 0.9 and same[has].mean() >= 0.95
    robot = default_robot()
    sel, params = ModeSelector(robot), DWAParams.load()
    for i in range(0, len(d["obs"]), 5):  # deploy-time candidates == the training window, twist for twist
        c = ic.candidates(d["obs"][i], robot, params, sel)
        s = w["samples"][i][real[i]].astype(np.float32)
        assert len(c) == len(s) and np.abs(np.sort(c, 0) - np.sort(s, 0)).max() < 2e-3


def test_a_short_fit_learns_dwas_choice_and_drives_within_the_window(ic, route, tmp_path):
    win, model = tmp_path / "win.npz", tmp_path / "ibc.pt"
    ic.windows(Namespace(data=str(route), out=str(win), workers=1))

    def hits(path: Path | None) -> float:
        torch.manual_seed(0)
        net = ic.Scorer()
        if path is not None:
            net.load_state_dict(torch.load(path))
        w, d = np.load(win), np.load(route)
        real = torch.as_tensor(np.isfinite(w["cost"]))
        with torch.no_grad():
            pick = ic.pick_batch(net(torch.as_tensor(d["obs"]), torch.as_tensor(w["samples"].astype(np.float32))), real)
        chosen = w["samples"][np.arange(len(pick)), pick.numpy()].astype(np.float32)
        return float(np.mean(np.abs(chosen - d["act"]).max(axis=1) < 2e-3))

    ic.fit(Namespace(data=str(route), windows=str(win), out=str(model), seed=0, steps=300, batch=32, lr=1e-3,
                     temperature=0.03, w_adm=1.0, threads=1))
    before, after = hits(None), hits(model)
    assert after >= 0.5 and after > before + 0.3, (before, after)  # it learns the states it saw

    driver = ic.ImplicitDriver(str(model))
    o = np.load(route)["obs"][10]
    twist = driver.act(LocalContext(np.array([2.0, 0.0]), o[41:44] * driver.robot.limits, np.zeros((0, 2)), o, 0.1))
    window = ic.candidates(o, driver.robot, driver.params, driver.selector) * driver.robot.limits
    assert np.abs(window - twist).max(axis=1).min() < 1e-9  # one of DWA's twists, in m/s and rad/s
