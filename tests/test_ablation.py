"""`swervenav ablation`: both variants on one recipe, the same update budget, a refusal up front."""

from __future__ import annotations

import json

from services.cli import main

TINY = """
envs: 2
layouts: 2
tasks_per_layout: 2
learning_starts: 20
max_steps: 12
warmup: random
sac:
  hidden: 16
  batch_size: 8
"""


def test_the_ablation_trains_both_variants_on_the_recipe_to_the_same_update_count(tmp_path, capsys):
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(TINY + "demonstrator: dwa\ndemo_envs: 1\ndemo_until: 1.0\ndemo_share: 0.25\n")
    out = tmp_path / "abl"
    assert main(["ablation", "--config", str(recipe), "--episodes", "1000", "--max-updates", "6", "--seeds", "0",
                 "--out", str(out), "--no-progress"]) == 0
    for variant in ("hierarchical", "pure"):
        cfg = json.loads((out / f"{variant}_seed0" / "config.json").read_text())
        summary = json.loads((out / f"{variant}_seed0" / "summary.json").read_text())
        assert (cfg["mode"], cfg["demonstrator"], cfg["demo_share"], cfg["max_updates"]) == (variant, "dwa", 0.25, 6)
        assert summary["updates"] == 6
    assert "| hierarchical |" in (out / "ablation.md").read_text() and "| pure |" in capsys.readouterr().out


def test_a_recipe_either_variant_refuses_stops_before_any_training(tmp_path, capsys):
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(TINY.replace("warmup: random", "warmup: demo") + "demo_envs: 1\ndemo_share: 0.5\n")
    out = tmp_path / "abl"
    assert main(["ablation", "--config", str(recipe), "--seeds", "0", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: hierarchical: ") and "the warm-up must be the agent's own" in err
    assert not out.exists()
    assert main(["ablation", "--max-updates", "-1", "--out", str(out)]) == 2
    assert main(["ablation", "--config", str(tmp_path / "none.yaml"), "--out", str(out)]) == 2
