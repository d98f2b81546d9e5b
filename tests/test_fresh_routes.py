"""In-distribution success (services.policy.fresh_routes, `swervenav eval --fresh-routes`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import numpy as np

from services.fuzzy.controller import ControllerSettings
from services.policy.fresh_routes import RouteResult, format_routes, fresh_routes, object_kind, paired, route_env
from services.policy.networks import Actor, Policy
from services.task.observation import TaskConfig, obs_dim

ROOT = Path(__file__).resolve().parents[1]


def still_policy(directory) -> str:
    """A policy whose every action is zero: it never leaves the start."""
    actor = Actor(obs_dim(TaskConfig()), 3, 8)
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
    Policy(actor, {"obs_dim": obs_dim(TaskConfig()), "act_dim": 3, "hidden": 8}).save(directory)
    return str(directory)


def test_a_policy_that_stands_still_times_out_on_every_route(tmp_path):
    r = fresh_routes("proposed", routes=5, envs=2, seed=3, policy=still_policy(tmp_path))
    assert (r.routes, r.success, r.timeout, r.collision) == (5, 0, 5, 0)
    assert r.rate == 0.0 and r.policy == str(tmp_path)


def full_ahead_policy(directory) -> str:
    """A policy that drives straight ahead at full speed, whatever it sees."""
    actor = Actor(obs_dim(TaskConfig()), 3, 8)
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        actor.mean.bias[0] = 5.0  # tanh(5) = 0.9999: vx at its limit
    Policy(actor, {"obs_dim": obs_dim(TaskConfig()), "act_dim": 3, "hidden": 8}).save(directory)
    return str(directory)


def test_collisions_are_counted_by_what_was_hit(tmp_path):
    r = fresh_routes("proposed", routes=6, envs=3, seed=3, policy=full_ahead_policy(tmp_path))
    assert r.collision >= 3 and sum(r.hits.values()) == r.collision
    assert all(k and not k[-1].isdigit() for k in r.hits)
    assert "collisions of proposed, by what was hit: " + ", ".join(f"{k} {v}" for k, v in r.hits.items()) \
        in format_routes([r, RouteResult("dwa", 6, 6, 0, 0, 20.0)])


def test_an_obstacles_kind_is_its_name_without_its_index():
    assert [object_kind(n) for n in ("pillar_12", "grid_3_4", "door_wall", "wall_west", "box7", "?")] == \
        ["pillar", "grid", "door_wall", "wall_west", "box", "?"]


def test_dwa_reaches_fresh_routes_and_the_tally_is_whole():
    r = fresh_routes("dwa", routes=4, envs=4, seed=3)
    assert r.success + r.timeout + r.collision == 4
    assert r.success >= 3 and 5.0 < r.success_time_s < 70.0  # routes of 3-12 m at up to 0.5 m/s


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="method must be proposed or dwa"):
        fresh_routes("teb", routes=2)
    with pytest.raises(ValueError, match="needs a policy directory"):
        fresh_routes("proposed", routes=2)
    with pytest.raises(ValueError, match="routes and envs must be >= 1"):
        fresh_routes("dwa", routes=0)


def test_the_table_gives_each_rate_over_dwas():
    rows = [RouteResult("proposed", 10, 6, 3, 1, 20.0, "p"), RouteResult("dwa", 10, 8, 2, 0, 18.0)]
    table = format_routes(rows)
    assert "| proposed (p) | 10 | 60.0 % | 30.0 % | 10.0 % | 20.0 s | 0.75x |" in table
    assert "| dwa | 10 | 80.0 % | 20.0 % | 0.0 % | 18.0 s | 1.00x |" in table
    assert "collisions of dwa, by what was hit: none" in table


def test_the_cli_prints_both_and_writes_json(tmp_path):
    out = tmp_path / "routes.json"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--fresh-routes", "2", "--seed", "3",
                           "--policy", still_policy(tmp_path / "still"), "--json", str(out), "--no-progress"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "| dwa | 2 |" in proc.stdout and "| 0.0 % | 100.0 % | 0.0 % | nan s | 0.00x |" in proc.stdout
    saved = json.loads(out.read_text())
    assert [r["method"] for r in saved] == ["proposed", "dwa"] and saved[0]["success_rate"] == 0.0
    bad = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--fresh-routes", "2",
                          "--policy", str(tmp_path / "none")], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ")


def route_goals(actions: float, steps: int) -> list[list[tuple[float, float]]]:
    """Each env's route goals, in order, while a constant action drives it ``steps`` steps."""
    env = route_env(3, 3, TaskConfig(), ControllerSettings())
    env.pair_draws(3)
    env.reset()
    goals = [[tuple(env.final_goal[i].round(6))] for i in range(3)]
    act = np.zeros((3, 3), np.float32)
    act[:, 0] = actions
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(act)
        for i in np.flatnonzero(term | trunc):
            goals[i].append(tuple(env.final_goal[i].round(6)))
    return goals


def test_with_paired_draws_every_driver_gets_the_same_routes():
    """Full ahead crashes and starts new routes early, standing still times out: env i's
    j-th route is the same either way, and the envs' streams differ."""
    crash, still = route_goals(1.0, 400), route_goals(0.0, 400)
    assert sum(map(len, crash)) > sum(map(len, still))  # the crashing driver got further down its streams
    for a, b in zip(crash, still):
        assert a[:len(b)] == b
    assert len({g[0] for g in crash}) == 3


def test_the_paired_count_is_route_by_route():
    a = RouteResult("proposed", 4, 2, 1, 1, 20.0, "p", outcomes=["success", "timeout", "success", "collision"])
    b = RouteResult("dwa", 4, 3, 1, 0, 18.0, outcomes=["success", "success", "timeout", "success"])
    assert paired(a, b) == {"both": 1, "only_first": 1, "only_peer": 2, "neither": 0}
    assert "route by route, proposed against dwa: both reach 1, only proposed 1, only dwa 2, neither 0" \
        in format_routes([a, b])
    assert paired(a, RouteResult("dwa", 3, 3, 0, 0, 18.0, outcomes=["success"] * 3)) is None


def test_fresh_routes_refuse_another_backend(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--fresh-routes", "2", "--backend", "pybullet"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--fresh-routes drives the fast backend" in bad.stderr
