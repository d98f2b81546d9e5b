"""Site training (`swervenav train --site MAP`): the deployment map with random start-goal pairs,
never the map's own (evaluation) tasks."""

from __future__ import annotations

import numpy as np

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
