"""Site training (`swervenav train --site MAP`): the deployment map with random start-goal pairs,
never the map's own (evaluation) tasks."""

from __future__ import annotations

import numpy as np
import pytest

from services.cli import main
from services.common.robot import default_robot
from services.policy.sac import SACConfig
from services.policy.train import TrainConfig, Trainer
from services.sim.scenario import load_scenario
from services.task.vector import SITE_EXCLUSION, PoolConfig, site_pool


def test_a_site_pool_is_the_map_with_new_pairs_never_its_own_tasks():
    site = load_scenario("S2")
    pool = site_pool(site, default_robot(), PoolConfig(layouts=6, tasks_per_layout=8, dist_range=(3.0, 12.0), seed=4))
    assert len(pool) == 6 and all(len(s.tasks) == 8 for s in pool)
    for scn in pool:
        assert (scn.static, scn.dynamic, scn.bounds) == (site.static, site.dynamic, site.bounds)  # the map itself
        for t in scn.tasks:
            d = np.linalg.norm(np.subtract(t.goal, t.start[:2]))
            assert 3.0 <= d <= 12.0
            for e in site.tasks:  # no evaluation pair, either way round
                same = (np.linalg.norm(np.subtract(t.start[:2], e.start[:2])) < SITE_EXCLUSION
                        and np.linalg.norm(np.subtract(t.goal, e.goal)) < SITE_EXCLUSION)
                assert not same
    again = site_pool(site, default_robot(), PoolConfig(layouts=6, tasks_per_layout=8, dist_range=(3.0, 12.0), seed=4))
    assert [s.tasks for s in again] == [s.tasks for s in pool]  # seeded


def test_a_site_run_trains_on_the_map_and_says_so(tmp_path):
    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, site="S1", route_frac=0.5,
                      sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path, progress=False)
    assert {s.static == load_scenario("S1").static for s in tr.env.pool + tr.env.route_pool} == {True}
    assert tr.policy().meta["site"] == "S1"


def test_an_unknown_site_is_refused_before_anything_is_written(tmp_path, capsys):
    assert "site" in TrainConfig(site="S9").problem()
    assert main(["train", "--site", str(tmp_path / "nowhere.yaml"), "--out", str(tmp_path / "run"),
                 "--no-progress"]) == 2
    assert "scenario not found" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_a_ros_map_is_a_site_its_occupied_cells_exactly_as_boxes(tmp_path):
    from services.sim.occupancy import Grid
    from services.sim.rosmap import load_site

    occ = np.zeros((150, 200), dtype=bool)  # 20 m x 15 m at 0.1 m
    occ[20:100, 40:42] = True  # a wall
    occ[70:72, 40:150] = True  # an L with it
    occ[110:120, 160:175] = True  # a block
    Grid(occ, (-2.0, 1.0), 0.1).save_ros(tmp_path / "site.yaml")
    scn = load_site(tmp_path / "site.yaml")
    assert scn.bounds == pytest.approx((-2.0, 1.0, 18.0, 16.0)) and scn.tasks == [] and len(scn.static) <= 5
    ys, xs = np.mgrid[0:150, 0:200]
    centres = np.stack([-2.0 + (xs.ravel() + 0.5) * 0.1, 1.0 + (ys.ravel() + 0.5) * 0.1], axis=1)
    inside = np.zeros(len(centres), dtype=bool)
    for b in scn.static:
        half = np.asarray(b.size) / 2
        inside |= np.all(np.abs(centres - np.asarray(b.center)) < half, axis=1)
    assert np.array_equal(inside.reshape(150, 200), occ)  # every occupied cell, nothing else
    pool = site_pool(scn, default_robot(), PoolConfig(layouts=1, tasks_per_layout=3, dist_range=(3.0, 10.0)))
    assert len(pool[0].tasks) == 3
    (tmp_path / "bad.yaml").write_text("image: missing.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    assert "not a readable ROS map" in TrainConfig(site=str(tmp_path / "bad.yaml")).problem()


def test_a_site_trained_policy_is_labelled_apart_in_the_evaluation(tmp_path):
    import json
    import shutil

    from services.evaluate import DEFAULT_POLICY, EvalConfig

    assert EvalConfig().label("proposed") == "proposed"  # the shipped, generic policy
    shutil.copytree(DEFAULT_POLICY, tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "policy.json").read_text())
    (tmp_path / "p" / "policy.json").write_text(json.dumps({**meta, "site": "maps/hall_b.yaml"}))
    assert EvalConfig(policy=str(tmp_path / "p")).label("proposed") == "proposed-site-hall_b"
    assert EvalConfig(policy=str(tmp_path / "p")).label("dwa") == "dwa"
