"""The reward experiment prices one episode by hand, under both rewards."""

import pytest

from experiments.reward.returns import returns, table
from services.task.observation import REWARDS

EPISODE = {"outcome": "success", "dd": 6.0, "deficit": 2.0, "acc2": 1.5, "wz": 10.0, "steps": 200.0}


def test_an_episode_priced_by_hand():
    a = returns(EPISODE, REWARDS["arrival"], gamma=0.99)
    assert a["return"] == pytest.approx(1.0 * 6 - 0.1 * 2 - 0.05 * 1.5 - 0.02 * 10 - 0.01 * 200 + 10)
    p = returns(EPISODE, REWARDS["paper"], gamma=0.99)
    assert p["return"] == pytest.approx(0.5 * 6 - 0.3 * 2 - 0.5 * 1.5 - 0.5 * 10 + 15)  # |wz| at l_st
    assert a["discounted"] < a["return"]


def test_the_table_has_a_row_per_outcome_seen():
    eps = [EPISODE, {**EPISODE, "outcome": "collision", "steps": 50.0}]
    out = table(eps, "arrival", 0.99)
    assert "| success | 1 | 200 |" in out and "| collision | 1 | 50 |" in out and "timeout" not in out
