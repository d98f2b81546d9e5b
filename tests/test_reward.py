"""The rewards a run trains on (services/task/observation.py REWARDS), the training log's table
of returns by outcome, and routes timed like the evaluation's."""

import math

import numpy as np
import pytest

from services.common.robot import default_robot
from services.policy.sac import SACConfig
from services.policy.train import TrainConfig, Trainer, return_table
from services.sim.lidar import LidarConfig
from services.task.observation import REWARDS, TaskConfig, reward_terms, route_time_limit
from services.task.vector import FastVecNav, PoolConfig, layout_pool

ROBOT = default_robot()


def _episode(task: TaskConfig, route: float, speed: float, end: str, wz: float = 0.0) -> float:
    """The return of a straight route of ``route`` m driven at ``speed`` m/s (yaw rate ``wz``),
    ending as ``end``: success at its end, collision halfway, timeout at the route's limit."""
    dt = task.dt
    limit = round(route_time_limit(route) / dt)
    stop = {"success": route / speed / dt, "collision": 0.5 * route / speed / dt, "timeout": limit}[end]
    steps = int(min(round(stop), limit))
    d = np.maximum(route - speed * dt * np.arange(steps + 1), 0.0)
    total = 0.0
    for k in range(steps):
        last = k == steps - 1
        terms = reward_terms(task, d[k : k + 1], d[k + 1 : k + 2], np.array([2.0]), np.zeros((1, 2)),
                             np.array([wz]), np.array([last and end == "success"]),
                             np.array([last and end == "collision"]))
        total += float(sum(v[0] for v in terms.values()))
    return total


def test_under_the_arrival_reward_arriving_is_by_far_the_best_return():
    task = TaskConfig().with_reward("arrival")
    for route in (4.0, 8.0, 15.0):
        success = _episode(task, route, 0.5, "success", wz=0.1)
        dawdle = _episode(task, route, 0.05, "timeout")  # never gets there
        crash = _episode(task, route, 0.5, "collision")
        assert success > dawdle + 8.0 and success > crash + 10.0, route


def test_the_papers_reward_pays_a_dawdler_more_than_an_arrival_that_turns():
    """The measured fault of the method's weights: |wz| costs more than progress earns."""
    task = TaskConfig().with_reward("paper")
    assert task == TaskConfig()
    assert _episode(task, 8.0, 0.5, "success", wz=0.3) < _episode(task, 8.0, 0.05, "timeout")


@pytest.mark.parametrize("name, cheaper", [("arrival", True), ("paper", False)])
def test_turning_is_priced_below_progress_only_by_arrival(name, cheaper):
    w = {**REWARDS["paper"], **REWARDS[name]}
    w_yaw = w["w_stability"] if w["w_yaw"] is None else w["w_yaw"]
    turn = w_yaw * ROBOT.wz_max  # a full-rate turn, per step
    progress = w["w_progress"] * ROBOT.vx_max * 0.1  # the best progress per step
    assert (turn < progress / 4) is cheaper


def test_an_unknown_reward_is_refused(tmp_path):
    with pytest.raises(ValueError, match="paper, arrival"):
        TaskConfig().with_reward("fast")
    assert "reward" in TrainConfig(reward="fast").problem()
    assert "time_penalty" in TrainConfig(reward="arrival", time_penalty=0.01).problem()


def test_the_return_table_groups_episodes_by_outcome():
    eps = [{"outcome": "success", "return": 12.0, "length": 100, "progress": 6.0, "terminal": 10.0},
           {"outcome": "success", "return": 14.0, "length": 120, "progress": 8.0, "terminal": 10.0},
           {"outcome": "collision", "return": -8.0, "length": 50, "progress": 2.0, "terminal": -10.0}]
    table = return_table(eps)
    assert "| success | 2 | 110 | 13.00 (1.00) | 7.00 | 10.00 |" in table
    assert "| timeout | 0 | - | - |" in table and "| collision | 1 | 50 | -8.00 (0.00) |" in table


def test_routes_last_the_evaluations_time_limit():
    pool = layout_pool(ROBOT, PoolConfig(layouts=2, tasks_per_layout=2, seed=1))
    routes = layout_pool(ROBOT, PoolConfig(layouts=3, tasks_per_layout=3, dist_range=(4.0, 9.0), seed=2))
    env = FastVecNav(3, pool=pool, route_pool=routes, route_frac=1.0, route_steps=None, seed=0, lidar=LidarConfig())
    env.reset()
    for i, f in enumerate(env.follower):
        assert f is not None
        assert env.limit[i] >= math.ceil(route_time_limit(0.9 * f.length) / 0.1) - 1  # L* <= the path's length
        assert env.limit[i] <= math.ceil(route_time_limit(f.length) / 0.1)


def test_a_run_on_the_arrival_reward_logs_its_return_table(tmp_path):
    cfg = TrainConfig(episodes=6, envs=2, layouts=2, tasks_per_layout=2, learning_starts=50, max_steps=20,
                      reward="arrival", checkpoint_every=3)
    tr = Trainer(cfg, tmp_path, progress=False)
    assert tr.task_cfg.w_progress == REWARDS["arrival"]["w_progress"] and tr.task_cfg.w_time == 0.01
    tr.run()
    table = (tmp_path / "returns.md").read_text()
    assert table.startswith("| outcome | episodes |") and "progress" in table and "time" in table
    rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    learned = sum(r.split(",")[5] == "0" for r in rows)  # the warm-up demonstrator's episodes are not counted
    assert learned >= 1 and sum(int(line.split("|")[2]) for line in table.splitlines()[2:]) == learned


def test_the_realise_cost_applies_under_the_arrival_reward_too(tmp_path):
    """realise_weight prices what the motion modes drop, in either reward; arrival's own weights stay."""
    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, reward="arrival", realise_weight=0.03,
                      sac=SACConfig(hidden=16))
    assert cfg.problem() is None
    tr = Trainer(cfg, tmp_path, progress=False)
    assert tr.env.cfg.w_realise == 0.03 and tr.env.cfg.w_time == REWARDS["arrival"]["w_time"]
    crab_and_turn = np.array([[0.0, 1.0, 1.0], [0.0, 1.0, 1.0]], dtype=np.float32)  # no single mode drives both
    _, _, _, _, info = tr.env.step(crab_and_turn)
    assert np.all(info["realise"] < 0.0)
