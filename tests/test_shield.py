"""The safety shield between a learned policy and the fuzzy controller (services/planner/shield.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.common.robot import ConfigError, default_robot
from services.planner.clearance import footprint_clearance, predict_trajectories
from services.planner.local import LocalContext
from services.planner.shield import SafetyShield, ShieldParams
from test_dwa_teb import assert_no_contact, closed_loop, footprint_hits_segment, wall_points

ROBOT = default_robot()
HALF = (ROBOT.footprint_length / 2, ROBOT.footprint_width / 2)
LONG_WALL = [((4.0, -10.0), (4.0, 10.0))]  # across the way, no way around


class Straight:
    """A reckless local planner: full speed at the goal, whatever is in the way."""

    def reset(self) -> None:
        pass

    def act(self, ctx: LocalContext) -> np.ndarray:
        d = ctx.goal / max(np.linalg.norm(ctx.goal), 1e-9)
        return np.array([d[0] * ROBOT.vx_max, d[1] * ROBOT.vy_max, 0.0])


class Shielded:
    def __init__(self, planner, shield: SafetyShield):
        self.planner, self.shield = planner, shield

    def reset(self) -> None:
        self.planner.reset()

    def act(self, ctx: LocalContext) -> np.ndarray:
        return self.shield.filter(ctx, self.planner.act(ctx))


def test_a_safe_command_passes_unchanged():
    shield = SafetyShield(ROBOT)
    wall = wall_points([((-10.0, 3.0), (10.0, 3.0))])  # parallel, 3 m to the left
    for points in (np.zeros((0, 2)), wall):
        for cmd in ([0.75, 0.0, 0.0], [-0.2, 0.1, 0.05], [0.0, 0.0, 0.32]):
            ctx = LocalContext(np.array([5.0, 0.0]), np.array(cmd), points, None, 0.1)
            assert np.array_equal(shield.filter(ctx, np.array(cmd)), cmd)
    assert shield.interventions == 0 and shield.steps == 6


def test_a_command_into_a_wall_is_replaced_by_an_admissible_one():
    shield = SafetyShield(ROBOT)
    # 1.0 m ahead of the bumper: 0.75 m/s held for the 1.5 s horizon would go through it
    points = wall_points([((HALF[0] + 1.0, -10.0), (HALF[0] + 1.0, 10.0))])
    ctx = LocalContext(np.array([8.0, 0.0]), np.array([0.5, 0.0, 0.0]), points, None, 0.1)
    out = shield.filter(ctx, np.array([0.75, 0.0, 0.0]))
    assert shield.interventions == 1 and out[0] < 0.75
    clear = footprint_clearance(predict_trajectories(out[None], shield.times), points, *HALF).min()
    assert clear >= shield.params.safety_margin


def test_already_too_close_it_backs_out_rather_than_pushing_on():
    shield = SafetyShield(ROBOT)
    wall = [((HALF[0] + 0.05, -5.0), (HALF[0] + 0.05, 5.0))]  # 5 cm ahead of the bumper
    points = wall_points(wall)
    ctx = LocalContext(np.array([8.0, 0.0]), np.zeros(3), points, None, 0.1)
    out = shield.filter(ctx, np.array([0.75, 0.0, 0.0]))
    assert out[0] <= 1e-9  # no further forward motion
    clear = footprint_clearance(predict_trajectories(out[None], shield.times), points, *HALF).min()
    assert clear >= 0.9 * 0.05 - 1e-6


def test_closed_loop_the_reckless_planner_hits_the_wall_and_the_shielded_one_stops_short():
    poses, _ = closed_loop(Straight(), (8.0, 0.0), LONG_WALL, t_max=15.0)
    assert any(footprint_hits_segment(p, *LONG_WALL[0]) for p in poses)  # the harness sees contact
    poses, cmds = closed_loop(Shielded(Straight(), SafetyShield(ROBOT)), (8.0, 0.0), LONG_WALL, t_max=15.0)
    assert_no_contact(poses, LONG_WALL)
    gap = 4.0 - poses[-1, 0] - HALF[0]
    assert 0.0 < gap < 0.6, gap  # it drove up to the wall, then held
    assert np.abs(cmds[-10:, 0]).max() < 0.05


def test_closed_loop_it_slides_along_a_wall_towards_a_goal_beyond_its_end():
    """The goal is behind a wall's end: the straight request would hit the wall; the nearest
    admissible commands keep the sideways part, so the robot works its way to the end."""
    wall = [((4.0, -10.0), (4.0, 3.0))]
    poses, _ = closed_loop(Shielded(Straight(), SafetyShield(ROBOT)), (8.0, 4.5), wall, t_max=40.0)
    assert_no_contact(poses, wall)
    assert math.dist(poses[-1, :2], (8.0, 4.5)) < 0.5


def test_closed_loop_dwa_as_the_fallback_drives_round_where_the_nearest_command_holds_still():
    """The goal is straight ahead past a wall's end: the reckless planner asks for straight
    ahead, the nearest admissible command is to stop at the wall, and DWA, on the same local
    goal, goes round the end; once past it the planner's own commands drive again."""
    wall = [((4.0, -3.0), (4.0, 0.0))]
    nearest = SafetyShield(ROBOT)
    poses, _ = closed_loop(Shielded(Straight(), nearest), (8.0, 0.0), wall, t_max=40.0)
    assert_no_contact(poses, wall)
    assert math.dist(poses[-1, :2], (8.0, 0.0)) > 4.0 and poses[-1, 0] < 4.0 - HALF[0]  # held at the wall
    dwa = SafetyShield(ROBOT, fallback="dwa")
    poses, cmds = closed_loop(Shielded(Straight(), dwa), (8.0, 0.0), wall, t_max=40.0)
    assert_no_contact(poses, wall)
    assert math.dist(poses[-1, :2], (8.0, 0.0)) < 0.2
    assert 0 < dwa.interventions < dwa.steps  # DWA drove part of the way, not all of it
    vx, vy, wz = cmds[-1]  # the last command was the planner's own: full speed, no turn
    assert wz == 0.0 and math.hypot(vx / ROBOT.vx_max, vy / ROBOT.vy_max) == pytest.approx(1.0)


def test_dwa_fallback_holds_for_its_time_and_reset_hands_back():
    shield = SafetyShield(ROBOT, fallback="dwa", hold=0.5)
    points = wall_points([((HALF[0] + 1.0, -10.0), (HALF[0] + 1.0, 10.0))])
    into = LocalContext(np.array([8.0, 0.0]), np.array([0.5, 0.0, 0.0]), points, None, 0.1)
    away = np.array([-0.1, 0.0, 0.0])  # safe on its own
    assert np.array_equal(shield.filter(into, away), away) and shield.interventions == 0
    shield.filter(into, np.array([0.75, 0.0, 0.0]))  # fails: DWA for 0.5 s = 5 steps, this one included
    assert [np.array_equal(shield.filter(into, away), away) for _ in range(5)] == [False] * 4 + [True]
    assert shield.interventions == 5
    shield.filter(into, np.array([0.75, 0.0, 0.0]))
    shield.reset()
    assert np.array_equal(shield.filter(into, away), away)
    with pytest.raises(ConfigError, match="fallback"):
        SafetyShield(ROBOT, fallback="stop")
    with pytest.raises(ConfigError, match="hold"):
        SafetyShield(ROBOT, fallback="dwa", hold=-1.0)


def test_a_non_finite_command_is_passed_on_for_the_caller_to_drop():
    """A NaN from the policy must end in no command at all, not in a window command the
    shield would pick for it."""
    shield = SafetyShield(ROBOT)
    points = wall_points([((HALF[0] + 1.0, -10.0), (HALF[0] + 1.0, 10.0))])
    ctx = LocalContext(np.array([8.0, 0.0]), np.zeros(3), points, None, 0.1)
    out = shield.filter(ctx, np.array([np.nan, 0.0, 0.0]))
    assert np.isnan(out[0]) and shield.interventions == 0


def test_parameters_load_and_reject_unknown_keys(tmp_path):
    assert ShieldParams.load().horizon == pytest.approx(1.5)
    bad = tmp_path / "shield.yaml"
    bad.write_text("horizon: 1.0\nmargin: 0.1\n")
    with pytest.raises(ConfigError, match="margin"):
        ShieldParams.load(bad)


def test_policy_service_shield_needs_points_and_only_fits_the_policy(tmp_path):
    from services.policy.service import PolicyNode, PolicyServiceConfig

    with pytest.raises(ConfigError, match="--shield"):
        PolicyNode(PolicyServiceConfig(method="dwa", shield=True), ROBOT)
    node = PolicyNode(PolicyServiceConfig(method="proposed", shield=True), ROBOT)
    assert "points" in node.needs and node.robots["0"].shield is not None
    assert node.robots["0"].shield.dwa is None
    from services.policy.service import build_parser, config_from_args

    for flag, mode in (([], False), (["--shield"], "on"), (["--shield", "dwa"], "dwa")):
        config = config_from_args(build_parser().parse_args(flag))
        assert config.shield == mode
    node = PolicyNode(config, ROBOT)
    assert "points" in node.needs and node.robots["0"].shield.dwa is not None


def test_eval_with_the_shield_labels_it_and_refuses_other_methods(tmp_path, capsys):
    from services.cli import main

    out = tmp_path / "eval.json"
    assert main(["eval", "--method", "proposed", "--shield", "--scenario", "S2", "--trials", "1", "--backend", "fast",
                 "--workers", "1", "--json", str(out), "--no-progress"]) == 0
    s2 = json.loads(out.read_text())["S2"]
    assert s2["method"] == "proposed+shield" and s2["trials"] == 1
    from services.evaluate import EvalConfig

    assert EvalConfig(shield="dwa").label("proposed") == "proposed+shield-dwa"
    assert EvalConfig(shield="dwa").label("dwa") == "dwa" and EvalConfig().label("proposed") == "proposed"
    assert main(["eval", "--method", "dwa", "--shield", "--trials", "1"]) == 2
    assert "--shield applies to --method proposed" in capsys.readouterr().err


def test_bench_policy_times_the_shield_beside_a_dwa_step():
    from benchmarks import bench_policy

    f = bench_policy._shield_latency(3)
    assert f["points"] > 61 and 0 < f["shield_pass_us"] < f["shield_replace_us"] and f["dwa_step_us"] > 0
    assert f["shield_dwa_us"] > f["dwa_step_us"] * 0.5 and f["shield_dwa_us"] > f["shield_pass_us"]
    assert f["dwa_movers_step_us"] > 0 and f["teb_movers_step_us"] > 0 and f["teb_step_us"] > 0
