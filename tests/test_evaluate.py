"""Evaluation metrics on hand-made trials, and the eval CLI's JSON schema."""

import json
import math
import subprocess
import sys

import pytest

from services.cli import main
from services.common.robot import default_robot
from services.evaluate import (EvalConfig, PolicyPlanner, Trial, aggregate, compare_table, controller_for, format_table,
                               make_method, run_trial)
from services.fuzzy.controller import ControllerSettings
from services.policy.networks import Actor, Policy
from services.sim.scenario import Dynamic, Scenario, Task, load_scenario


def trial(success, err, t, travelled, planned, collision=None, modes=None):
    return Trial("S1", 0, "dwa", success, collision, not success and collision is None, err, t, travelled, planned,
                 0.01, 1.0, modes or {"SM": 1.0, "OM": 0.0, "LM": 0.0, "RM": 0.0})


def test_metrics_by_hand():
    trials = [trial(True, 0.1, 20.0, 10.0, 9.0), trial(True, 0.2, 10.0, 8.0, 8.0),
              trial(False, 3.0, 60.0, 5.0, 12.0, collision="shelf_0"), trial(False, 1.0, 70.0, 9.0, 10.0)]
    r = aggregate(trials, "dwa")
    assert r["PP"] == pytest.approx(0.15)  # successful trials only
    assert r["AS"] == pytest.approx((10 / 20 + 8 / 10) / 2)
    assert r["PE"] == pytest.approx(100 * (9 / 10 + 8 / 8) / 2)
    assert r["SR"] == pytest.approx(50.0) and (r["successes"], r["trials"]) == (2, 4)
    assert r["collisions"] == 1 and r["timeouts"] == 1
    assert set(r["modes"]) == {"SM", "OM", "LM", "RM"}
    assert r["struck"] == 0
    assert "| 50.0 (2/4) | 1 / 0 / 1 |" in format_table({"S1": r})  # the failures, by kind
    assert math.isnan(r["realised"])  # hand-made trials carry no commands


def _corridor(movers: str) -> Scenario:
    """A cart at 3 m/s drives down a corridor at a robot that is asked to go aside, away from it."""
    cart = Dynamic("cart", ((1.0, 3.0), (19.0, 3.0)), speed=3.0, size=(1.0, 0.7), name="cart_x")
    scn = Scenario("corridor", (0.0, 0.0, 20.0, 8.0), [], [cart], [Task((10.0, 3.0, 0.0), (13.0, 6.5))], "test")
    return scn.with_movers(movers)


@pytest.mark.parametrize("backend", ["fast", "pybullet"])
def test_a_blind_cart_running_into_the_robot_counts_as_struck(backend):
    t = run_trial(_corridor("blind"), 0, "dwa", EvalConfig(backend=backend), seed=0)
    assert t.collision == "cart_x" and t.struck and not t.success
    r = aggregate([t], "dwa")
    assert r["struck"] == 1 and "| 0 / 1 / 0 |" in format_table({"corridor": r})


def test_a_reactive_cart_stops_for_the_robot_it_would_have_hit():
    t = run_trial(_corridor("reactive"), 0, "dwa", EvalConfig(backend="fast"), seed=0)
    assert t.collision is None and t.success


def test_realised_share_of_the_command_from_a_real_trial():
    """DWA on the fast backend: the robot executes a real, partial share of what DWA commands."""
    t = run_trial(load_scenario("S2"), 29, "dwa", EvalConfig(backend="fast"), seed=0)
    assert 0.3 < t.realised < 1.05
    assert aggregate([t], "dwa")["realised"] == pytest.approx(t.realised)


def test_no_success_gives_nan_metrics_not_a_crash():
    r = aggregate([trial(False, 2.0, 10.0, 1.0, 5.0)], "teb")
    assert r["SR"] == 0.0 and math.isnan(r["PP"]) and math.isnan(r["PE"])
    assert "teb" in format_table({"S1": r})


def test_compare_table_puts_the_paper_beside_ours():
    r = aggregate([trial(True, 0.1, 20.0, 10.0, 9.0)], "dwa")
    text = compare_table({"dwa": {"S1": r}})
    assert "0.184" in text and "90.0" in text  # the paper's S1 DWA figures


def test_eval_cli_json_schema(tmp_path):
    out = tmp_path / "eval.json"
    code = main(["eval", "--method", "dwa", "--scenario", "S2", "--trials", "1", "--backend", "fast", "--workers", "1",
                 "--json", str(out), "--no-progress", "--plots", str(tmp_path / "plots")])
    assert code == 0
    data = json.loads(out.read_text())
    s2 = data["S2"]
    assert set(s2) >= {"method", "PP", "AS", "PE", "SR", "successes", "trials", "drag", "jerk", "modes"}
    assert s2["method"] == "dwa" and s2["trials"] == 1 and 0.0 <= s2["SR"] <= 100.0
    assert (tmp_path / "plots" / "traj_S2_dwa.png").is_file()


def test_eval_cli_rejects_bad_arguments(capsys):
    assert main(["eval", "--trials", "0"]) == 2
    assert main(["eval", "--clearance-weight", "-1", "--method", "dwa"]) == 2
    assert main(["eval", "--scenario", "/no/such.yaml", "--method", "dwa"]) == 2
    assert "no/such.yaml" in capsys.readouterr().err


def test_min_dwell_reaches_the_fuzzy_controller_of_a_trial(capsys):
    scn = load_scenario("S2")

    def switches(dwell: float) -> int:
        t = run_trial(scn, 0, "dwa", EvalConfig(backend="fast", min_dwell=dwell))
        modes = [m for _, _, m in t.trajectory[1:]]
        return sum(a != b for a, b in zip(modes, modes[1:]))

    free, held = switches(0.0), switches(5.0)
    assert held < free, (held, free)
    assert main(["eval", "--method", "dwa", "--min-dwell", "-1", "--trials", "1"]) == 2
    assert "--min-dwell must be >= 0" in capsys.readouterr().err


def test_a_policy_is_evaluated_through_the_dwell_it_was_trained_with(tmp_path):
    meta = {"obs_dim": 41, "act_dim": 3, "hidden": 8, "action_mode": "hierarchical"}
    Policy(Actor(41, 3, 8), {**meta, "min_dwell": 2.0}).save(tmp_path / "d2")
    Policy(Actor(41, 3, 8), meta).save(tmp_path / "plain")
    assert controller_for(PolicyPlanner(tmp_path / "d2"), EvalConfig()).min_dwell == 2.0
    assert controller_for(PolicyPlanner(tmp_path / "d2"), EvalConfig(min_dwell=1.0)).min_dwell == 1.0  # --min-dwell wins
    assert controller_for(PolicyPlanner(tmp_path / "plain"), EvalConfig()).min_dwell == ControllerSettings().min_dwell
    assert controller_for(object(), EvalConfig()).min_dwell == ControllerSettings().min_dwell  # DWA / TEB


def test_dwa_margin_reaches_the_dwa_of_a_trial(capsys):
    robot = default_robot()
    assert make_method("dwa", robot, EvalConfig())[0].params.safety_margin == pytest.approx(0.1)  # dwa.yaml
    assert make_method("dwa", robot, EvalConfig(dwa_margin=0.25))[0].params.safety_margin == pytest.approx(0.25)
    assert not hasattr(make_method("teb", robot, EvalConfig(dwa_margin=0.25))[0].params, "safety_margin")
    for method in ("dwa", "teb"):  # EvalConfig.movers switches either planner's mover tracker
        assert make_method(method, robot, EvalConfig())[0].tracker is not None  # their yaml's: on
        assert make_method(method, robot, EvalConfig(movers=False))[0].tracker is None
    for bad in ("-0.1", "nan", "inf"):
        assert main(["eval", "--method", "dwa", "--dwa-margin", bad, "--trials", "1"]) == 2
        assert "--dwa-margin must be a finite value >= 0" in capsys.readouterr().err


def test_the_product_cli_offers_no_experiment_driver():
    """`swervenav eval` has no --driver: the product registers no driver (the experiments do,
    when imported: a fresh process, since this session may have imported them)."""
    out = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "--method" in out and "--driver" not in out
