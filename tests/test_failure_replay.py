"""The failure replay (``fail_share``): the steps before the agent's collisions, sampled more.

:class:`services.policy.sac.FailureTrace` keeps each env's last ``window`` transitions and
hands them over when that episode ends in a collision; the trainer puts them into a
replay of their own and draws ``fail_share`` of every batch from it. The tests check
which transitions a trace hands over (on a hand-made stream and on the real n-step
windows of a colliding robot), the batch's composition, a real run that fills and
checkpoints the replay, and the config's refusals.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from services.policy.sac import FailureTrace, NStep, SACConfig
from services.policy.train import TrainConfig, Trainer


def rows_of(values: list[float]) -> tuple[np.ndarray, ...]:
    """Transitions whose obs and reward are ``values`` (obs width 2, act width 1)."""
    v = np.asarray(values, dtype=np.float32)
    return (np.stack([v, v], axis=1), v[:, None], v, np.stack([v, v], axis=1), np.zeros_like(v), np.full_like(v, 0.99))


def test_a_trace_hands_over_the_last_window_of_a_collided_episode_only():
    trace = FailureTrace(envs=2, window=3)
    for t in range(5):  # env 0 emits 0..4, env 1 emits 10..14
        trace.add(np.array([0, 1]), rows_of([t, 10 + t]))
    out = trace.end(np.array([True, True]), np.array([True, False]))
    assert out is not None
    np.testing.assert_array_equal(out[2], [2, 3, 4])  # env 0's last three, in time order
    assert out[0].shape == (3, 2) and out[1].shape == (3, 1)
    trace.add(np.array([1]), rows_of([20]))  # env 1's trace was cleared by its (safe) end
    np.testing.assert_array_equal(trace.end(np.array([False, True]), np.array([False, True]))[2], [20])
    assert trace.end(np.array([True, True]), np.array([False, False])) is None
    with pytest.raises(ValueError, match="window >= 1"):
        FailureTrace(2, 0)


def test_with_n_step_windows_the_trace_holds_the_steps_before_the_collision():
    """n = 3: the episode's end flushes its open window into the trace, so a window of 4
    holds the 4 steps before the collision, each with its own n-step target."""
    n_env, gamma = 1, 0.5
    nstep, trace = NStep(n_env, 1, 1, 3, gamma), FailureTrace(n_env, 4)
    obs = lambda t: np.full((1, 1), t, np.float32)  # noqa: E731
    for t in range(7):  # rewards 1 each step; step 6 collides with -10
        term = np.array([t == 6])
        rew = np.array([-10.0 if t == 6 else 1.0])
        env, rows = nstep.step_by_env(obs(t), np.zeros((1, 1), np.float32), rew, obs(t + 1), term, np.array([False]))
        trace.add(env, rows)
        out = trace.end(term, term)
    np.testing.assert_array_equal(out[0][:, 0], [3, 4, 5, 6])
    np.testing.assert_allclose(out[2], [1 + 0.5 + 0.25, 1 + 0.5 - 2.5, 1 - 5.0, -10.0])
    np.testing.assert_array_equal(out[4], [0, 1, 1, 1])  # step 3's window ends at step 5: it bootstraps


def test_a_batch_holds_the_fail_share_once_the_failure_replay_holds_a_batch(tmp_path):
    cfg = TrainConfig(envs=4, demo_envs=1, demo_share=0.25, fail_share=0.125, warmup="random", layouts=2,
                      tasks_per_layout=2, sac=SACConfig(hidden=16, batch_size=16))
    tr = Trainer(cfg, tmp_path, progress=False)

    def fill(buf, value: float, k: int) -> None:
        for _ in range(k):
            buf.add(*(x[None] for x in (np.full(tr.env.obs_dim, value, np.float32), np.zeros(3, np.float32),
                                        np.float32(value), np.zeros(tr.env.obs_dim, np.float32), np.float32(0.0))))

    fill(tr.demo_buffer, 1.0, 50)
    fill(tr.buffer, -1.0, 50)
    fill(tr.fail_buffer, 2.0, 10)  # fewer than a batch: not drawn yet
    obs = tr._sample()[0][:, 0]
    assert ((obs == 1.0).sum(), (obs == -1.0).sum(), (obs == 2.0).sum()) == (4, 12, 0)
    fill(tr.fail_buffer, 2.0, 10)
    obs = tr._sample()[0][:, 0]
    assert obs.shape == (16,) and ((obs == 1.0).sum(), (obs == -1.0).sum(), (obs == 2.0).sum()) == (4, 10, 2)


def test_a_run_fills_the_failure_replay_with_its_collisions_and_resumes(tmp_path):
    """The real trainer with random held actions on dense floors: the robot collides, and
    the failure replay holds the last steps of exactly those episodes (at most the window
    each, the last one done); the checkpoint keeps it."""
    cfg = TrainConfig(episodes=1000, envs=4, warmup="random", warmup_hold=10, learning_starts=10_000,
                      max_steps=80, layouts=4, tasks_per_layout=2, difficulty=1.0, structure=1.0, curriculum=False,
                      fail_share=0.25, fail_window=5,
                      sac=SACConfig(hidden=16, batch_size=8, n_step=2))
    tr = Trainer(cfg, tmp_path, progress=False)
    tr.cfg = replace(cfg, episodes=60)
    tr.run()
    rows = np.genfromtxt(tmp_path / "metrics.csv", delimiter=",", names=True)
    collisions = int(rows["collision"].sum())
    assert collisions >= 3, "random driving on dense floors should collide"
    n = len(tr.fail_buffer)
    assert collisions <= n <= 5 * collisions
    done = tr.fail_buffer.done[:n].numpy()
    rew = tr.fail_buffer.rew[:n].numpy()
    assert done.sum() >= collisions and (rew[done > 0.5] < -5).sum() >= collisions  # each trace ends in its crash
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert len(ck["fail_buffer"]["obs"]) == n
    again = Trainer(replace(cfg, episodes=60), tmp_path, resume=True, progress=False)
    assert len(again.fail_buffer) == n


@pytest.mark.parametrize("values, message", [
    ({"fail_share": 1.0}, "fail_share must be a share in [0, 1), got 1.0"),
    ({"fail_share": -0.1}, "fail_share must be a share in [0, 1)"),
    ({"fail_window": 0}, "fail_window must be >= 1, got 0"),
    ({"demo_share": 0.5, "demo_envs": 2, "warmup": "policy", "fail_share": 0.5},
     "demo_share + fail_share must leave the agent's replay a share of every batch, got 0.5 + 0.5"),
])
def test_the_config_refuses_bad_failure_values(values, message):
    assert message in (TrainConfig().with_values(values).problem() or "")
