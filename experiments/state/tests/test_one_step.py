"""The one-step measurement's parts: the ridge fit, the features, a small collection."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.state import one_step
from services.common.robot import default_robot

ROBOT = default_robot()


def test_ridge_recovers_a_linear_map_and_r2_is_one_minus_the_error_share():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5))
    w = rng.normal(size=(5, 2))
    y = x @ w + 0.5
    val = np.arange(400) >= 300
    fit = one_step.Ridge().fit(x, y, val)
    assert fit.lam == min(one_step.Ridge.LAMBDAS) and fit.predict(x) == pytest.approx(y, abs=1e-3)
    assert one_step.r2(y.mean(axis=0) + 0 * y, y) == pytest.approx([0.0, 0.0])  # the mean explains nothing
    assert one_step.r2(y, y, ref=2 * y) == pytest.approx([1.0, 1.0])


def test_bilinear_features_hold_every_state_action_product():
    s, a = np.arange(6.0).reshape(2, 3), np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]])
    f = one_step.features(s, a, bilinear=True)
    assert f.shape == (2, 3 + 3 + 9) and f[0, 6:] == pytest.approx(np.outer(s[0], a[0]).ravel())
    assert one_step.features(s, a, bilinear=False).shape == (2, 6)


def test_a_small_collection_and_its_evaluation():
    data = one_step.collect(steps=192, envs=4, layouts=2, dwell=2.0, noise=0.3, seed=0, random_share=1.0)
    assert data.obs.shape == data.next_obs.shape == (192, 56) and data.act.shape == (192, 3)
    assert set(data.env.tolist()) == {0, 1, 2, 3} and data.held.dtype == bool
    # The ramp the collection selects the preferred mode on is the fuzzy layer's: the next
    # state's command is this state's moved towards the action by at most a_max dt.
    u0, u1 = data.obs[:, one_step.COMMAND] * ROBOT.limits, data.next_obs[:, one_step.COMMAND] * ROBOT.limits
    step = np.array([ROBOT.ax_max, ROBOT.ay_max, ROBOT.awz_max]) * 0.1
    assert u1 == pytest.approx(u0 + np.clip(data.act * ROBOT.limits - u0, -step, step), abs=1e-5)
    rows = one_step.evaluate(data, mlp_epochs=1)
    assert len(rows) == 3 * (len(one_step.STATES) + 1)
    assert all(np.isfinite(list(r["rmse"].values())).all() for r in rows)
    assert one_step.table(rows).count("\n") == len(rows) + 1
