"""The Markov state (``fuzzy_in_state``, ``TaskConfig.markov()``): each of the fuzzy layer's
eight values against the controller it mirrors, in the vector env, the single env, the
rollout and on the bus (the fuzzy node's ``mode`` message read by the policy node)."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.msgs import CmdVel, ModeMsg, decode, encode
from services.common.robot import default_robot
from services.fuzzy.controller import BatchFuzzyController, ControllerSettings, FuzzyController
from services.fuzzy.node import FuzzyNode
from services.planner.follower import WaypointFollower
from services.policy.service import PolicyNode
from services.rollout import Rollout
from services.sim.fast import FastSingle
from services.sim.lidar import LidarConfig
from services.sim.scenario import Scenario, Task
from services.task.env import NavEnv
from services.task.observation import (FUZZY_DIM, OBS_DIM, FuzzyState, TaskConfig, make_obs, obs_bounds, obs_dim,
                                       policy_state)
from services.task.vector import FastVecNav, PoolConfig, layout_pool

ROBOT = default_robot()
DT = 0.1  # [s] the control period
ACCEL = np.array([ROBOT.ax_max, ROBOT.ay_max, ROBOT.awz_max])  # [m/s^2, m/s^2, rad/s^2] the acceleration limit
FUZZY = slice(48, 56)  # the fuzzy layer's values in the 56-value state


def schedule(k: int, n: int = 1) -> np.ndarray:
    """Actions (n, 3) over the limits at step k: ahead, sideways, on the spot, ahead again,
    each for 8 steps (env i shifted by 3 i steps), so the modes change and the dwell holds
    some of the changes back."""
    phases = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.6, -0.4, 0.2]])
    return np.stack([phases[((k + 3 * i) // 8) % 4] for i in range(n)])


def expected_values(mode: np.ndarray, dwell: np.ndarray, min_dwell: float, u: np.ndarray) -> np.ndarray:
    """(N, 8) the fuzzy values from the test's own bookkeeping: one-hot, dwell left, command."""
    out = np.zeros((len(mode), FUZZY_DIM))
    out[np.arange(len(mode)), mode] = 1.0
    with np.errstate(invalid="ignore"):  # inf dwell after a reset
        out[:, 4] = np.nan_to_num(np.clip((min_dwell - dwell) / min_dwell, 0.0, 1.0)) if min_dwell > 0 else 0.0
    out[:, 5:] = np.clip(u / ROBOT.limits, -1.0, 1.0)
    return out


class Bookkeeping:
    """The fuzzy layer's state as the test tracks it from outside: the time in the driven
    mode (inf after a reset) and the rate-limited command, u <- u + clip(a - u, -A dt, A dt)."""

    def __init__(self, n: int):
        self.mode = np.zeros(n, dtype=int)
        self.dwell = np.full(n, np.inf)
        self.u = np.zeros((n, 3))

    def step(self, action: np.ndarray, driven: np.ndarray) -> None:
        self.u = self.u + np.clip(np.clip(action, -1, 1) * ROBOT.limits - self.u, -ACCEL * DT, ACCEL * DT)
        self.dwell = np.where(driven != self.mode, 0.0, self.dwell + DT)
        self.mode = np.asarray(driven, dtype=int).copy()

    def reset(self, rows: np.ndarray) -> None:
        self.mode[rows], self.dwell[rows], self.u[rows] = 0, np.inf, 0.0


# ---- the layout ----------------------------------------------------------------------
def test_the_markov_preset_is_56_values_and_the_default_is_unchanged():
    assert TaskConfig().fuzzy_in_state is False and obs_dim(TaskConfig()) == OBS_DIM == 41
    markov = TaskConfig.markov()
    assert (markov.velocity_in_state, markov.steer_in_state, markov.fuzzy_in_state) == (True, True, True)
    assert obs_dim(markov) == 56 and obs_dim(TaskConfig(fuzzy_in_state=True)) == 49
    assert TaskConfig.markov(max_steps=7).max_steps == 7
    low, high = obs_bounds(markov)
    assert low.shape == high.shape == (56,) and np.all(high == 1.0)
    assert np.all(low[:37] == 0) and np.all(low[37:48] == -1)
    assert np.all(low[48:53] == 0) and np.all(low[53:] == -1)  # one-hot and dwell in [0, 1], command in [-1, 1]
    meta = {"velocity_in_state": True, "steer_in_state": True, "fuzzy_in_state": True}
    assert policy_state(meta) == markov and policy_state({}) == TaskConfig()


def test_make_obs_puts_each_variant_after_the_previous_one():
    lidar, n = LidarConfig(), 2
    args = (np.full((n, 36), 3.0), np.ones(n), np.zeros(n), np.zeros((n, 3)))
    twist, steer = np.array([[0.1, 0.0, 0.0]] * n), np.array([[0.5, 0.5, -0.5, -0.5]] * n)
    fuzzy = FuzzyState(np.array([2, 3]), np.array([0.25, 0.0]), 0.5, np.array([[0.1, 0.2, 0.0], [0.0, 0.0, -9.0]]))
    want = fuzzy.values(ROBOT)
    assert want[0] == pytest.approx([0, 0, 1, 0, 0.5, *(np.array([0.1, 0.2, 0.0]) / ROBOT.limits)])
    assert want[1] == pytest.approx([0, 0, 0, 1, 0.0, 0.0, 0.0, -1.0])  # the command clipped to the range
    only = make_obs(ROBOT, lidar, TaskConfig(fuzzy_in_state=True), *args, fuzzy=fuzzy)
    assert only.shape == (n, 49) and only[:, 41:] == pytest.approx(want)
    steer_fuzzy = make_obs(ROBOT, lidar, TaskConfig(steer_in_state=True, fuzzy_in_state=True), *args, None, steer,
                           fuzzy)
    assert steer_fuzzy[:, 41:45] == pytest.approx(steer / ROBOT.steer_range)
    assert steer_fuzzy[:, 45:] == pytest.approx(want)
    full = make_obs(ROBOT, lidar, TaskConfig.markov(), *args, twist, steer, fuzzy)
    assert full[:, 41:44] == pytest.approx(twist / ROBOT.limits) and full[:, FUZZY] == pytest.approx(want)
    assert FuzzyState(np.array([1]), np.array([0.3]), 0.0, np.zeros((1, 3))).values(ROBOT)[0, 4] == 0.0  # no dwell
    with pytest.raises(ValueError, match="fuzzy_in_state"):
        make_obs(ROBOT, lidar, TaskConfig.markov(), *args, twist, steer)


# ---- the controllers -----------------------------------------------------------------
@pytest.mark.parametrize("min_dwell", [0.5, 2.0, 0.0])
def test_the_controllers_dwell_left_and_command_are_what_the_dwell_and_the_ramp_give(min_dwell):
    """Both controllers, fed the same commands: the same mode, dwell left = max(min_dwell -
    dwell, 0) with the dwell the time since the last switch (inf after a reset), and the
    command the acceleration limit's ramp; a switch waits while more than a step is left."""
    settings = ControllerSettings.with_dwell(min_dwell)
    one, batch, book = FuzzyController(ROBOT, settings), BatchFuzzyController(ROBOT, 1, settings), Bookkeeping(1)
    assert one.dwell_left == 0.0 and batch.dwell_left.tolist() == [0.0]  # after a reset: free to switch
    held = 0
    for k in range(64):
        a = schedule(k)
        left = batch.dwell_left.copy()
        mode, deg, _, _ = batch.step(a * ROBOT.limits, DT)
        one.step(*(a[0] * ROBOT.limits), dt=DT)
        book.step(a, mode)
        assert int(one.mode) == int(batch.mode[0]) == int(mode[0])
        assert one.dwell_left == pytest.approx(batch.dwell_left[0], abs=1e-12)
        assert batch.dwell_left[0] == pytest.approx(max(min_dwell - book.dwell[0], 0.0), abs=1e-9)
        assert one.twist == pytest.approx(tuple(book.u[0]), abs=1e-12) and batch.twist == pytest.approx(book.u)
        values = FuzzyState.of(batch).values(ROBOT)
        assert values == pytest.approx(FuzzyState.of(one).values(ROBOT), abs=1e-12)
        assert values == pytest.approx(expected_values(book.mode, book.dwell, min_dwell, book.u), abs=1e-9)
        if left[0] > DT + 1e-9:  # the dwell still holds it: no switch this step, whatever is preferred
            assert mode[0] == book.mode[0] and book.dwell[0] > 0
            held += int(np.argmax(deg[0]) != mode[0])
    assert one.switches >= 3
    assert (held > 0) == (min_dwell > 0)  # the dwell did hold a preferred mode back


def test_paper_exact_has_no_dwell_and_a_reset_frees_the_mode():
    exact = BatchFuzzyController(ROBOT, 2, ControllerSettings(paper_exact=True))
    exact.step(np.array([[0.0, 0.3, 0.0], [0.0, 0.0, 0.3]]), DT)
    assert exact.dwell_left.tolist() == [0.0, 0.0]
    batch = BatchFuzzyController(ROBOT, 2, ControllerSettings.with_dwell(2.0))
    for _ in range(5):
        batch.step(np.array([[0.0, 0.3, 0.0], [0.0, 0.0, 0.3]]), DT)
    assert np.all(batch.dwell_left > 0) and np.all(batch.mode != 0)
    batch.reset(np.array([1]))
    values = FuzzyState.of(batch).values(ROBOT)
    assert values[1] == pytest.approx([1, 0, 0, 0, 0, 0, 0, 0]) and values[0, 4] > 0


# ---- the envs ------------------------------------------------------------------------
@pytest.mark.parametrize("min_dwell", [0.5, 2.0])
def test_the_vector_envs_state_mirrors_its_fuzzy_layer_across_resets(min_dwell):
    """FastVecNav's last 8 values against the test's own bookkeeping of the driven modes and
    the ramp, step by step, through same-step autoresets (the new episode starts free, at rest)."""
    n = 3
    pool = layout_pool(ROBOT, PoolConfig(layouts=3, tasks_per_layout=2, seed=5, movers="blind"))
    env = FastVecNav(n, pool=pool, task_config=TaskConfig.markov(max_steps=15), seed=1,
                     controller=ControllerSettings.with_dwell(min_dwell))
    assert env.obs_dim == 56 and env.single_observation_space.shape == (56,)
    obs, _ = env.reset(seed=3)
    book = Bookkeeping(n)
    assert obs[:, FUZZY] == pytest.approx(expected_values(book.mode, book.dwell, min_dwell, book.u))
    resets = 0
    for k in range(48):
        a = schedule(k, n).astype(np.float32)
        obs, _, term, trunc, info = env.step(a)
        book.step(a, info["mode"])
        assert info["final_obs"][:, FUZZY] == pytest.approx(expected_values(book.mode, book.dwell, min_dwell, book.u),
                                                            abs=1e-6)
        assert np.all(info["final_obs"][:, 48:52].argmax(axis=1) == info["mode"])
        done = np.flatnonzero(term | trunc)
        book.reset(done)
        resets += len(done)
        assert obs[:, FUZZY] == pytest.approx(FuzzyState.of(env.mapper.fuzzy).values(ROBOT), abs=1e-6)
        assert obs[:, FUZZY] == pytest.approx(expected_values(book.mode, book.dwell, min_dwell, book.u), abs=1e-6)
        assert all(env.single_observation_space.contains(o) for o in obs)
    assert resets >= n  # the autoreset was exercised


def test_the_single_env_holds_its_controllers_state():
    env = NavEnv("S1", task=0, task_config=TaskConfig.markov(), controller=ControllerSettings.with_dwell(1.0))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (56,) and obs[FUZZY] == pytest.approx([1, 0, 0, 0, 0, 0, 0, 0])
    for k in range(20):
        obs, *_ = env.step(schedule(k)[0])
        assert obs[FUZZY] == pytest.approx(FuzzyState.of(env.mapper.fuzzy).values(ROBOT)[0], abs=1e-6)
        assert env.observation_space.contains(obs)
    env.close()


class Replay:
    """A local layer that answers the k-th step with ``actions[k]`` (over the limits)."""

    def __init__(self, actions: np.ndarray):
        self.actions, self.k = actions, 0

    def reset(self) -> None:
        self.k = 0

    def act(self, ctx) -> np.ndarray:
        self.k += 1
        return self.actions[self.k - 1]


def test_the_rollout_and_the_vector_env_build_the_same_state():
    """One robot on an open floor, the same actions: the rollout's states equal the vector
    env's, the fuzzy layer's values included (the IMU's noise streams differ: left out)."""
    goal = (7.0, 0.0)
    scn = Scenario("open", (-10.0, -10.0, 10.0, 10.0), tasks=[Task((0.0, 0.0, 0.0), goal)])
    lidar, settings, steps = LidarConfig(noise_std=0.0), ControllerSettings.with_dwell(1.0), 40
    actions = np.concatenate([schedule(k) for k in range(steps)]).astype(np.float32)
    env = FastVecNav(1, pool=[scn], lidar=lidar, task_config=TaskConfig.markov(max_steps=100), controller=settings)
    vec = [env.reset(seed=0)[0][0]]
    for a in actions[:-1]:
        obs, _, term, trunc, _ = env.step(a[None])
        assert not (term | trunc).any()
        vec.append(obs[0])
    seen: list[np.ndarray] = []
    follower = WaypointFollower(np.array([[0.0, 0.0], goal]), lookahead=100.0)  # the carrot is the goal
    run = Rollout(FastSingle(ROBOT, scn, lidar, seed=0), ROBOT, lidar, scn, scn.tasks[0], follower, Replay(actions),
                  "hierarchical", TaskConfig.markov(), settings, over_limits=True,
                  recorder=lambda obs, action, ctx: seen.append(obs))
    for _ in range(steps):
        run.step("local")
    assert len(seen) == steps
    keep = np.r_[0:38, 41:56]
    assert np.array(seen)[:, keep] == pytest.approx(np.array(vec)[:, keep], abs=1e-5)
    assert len({tuple(s[48:52]) for s in seen}) >= 2 and max(s[52] for s in seen) > 0  # modes changed, dwell held


# ---- the bus -------------------------------------------------------------------------
def test_the_fuzzy_nodes_mode_message_carries_the_state_the_policy_node_reads():
    """FuzzyNode at 50 Hz: each mode message's dwell left, min_dwell and command are the
    controller's; through the wire, the policy node's values of it are the controller's."""
    node = FuzzyNode(ROBOT, 0.3, 50.0, ControllerSettings.with_dwell(1.0))
    stop = node.tick(0.0, 1.0).mode  # no command yet: the protective stop's
    assert (stop.dwell_left, stop.min_dwell, stop.command) == (0.0, 1.0, (0.0, 0.0, 0.0))
    seen_dwell = 0.0
    for i in range(150):  # 3 s: ahead, then sideways
        t = 0.02 * (i + 1)
        vx, vy = (0.5, 0.0) if i < 60 else (0.0, 0.3)
        node.handle("cmd_vel", encode(CmdVel(t, vx, vy, 0.0, "policy")), t)
        msg = decode(ModeMsg, encode(node.tick(t, t).mode))
        c = node.controller
        assert (msg.mode, msg.dwell_left, msg.min_dwell) == (c.mode.name, c.dwell_left, 1.0)
        assert msg.command == pytest.approx(c.twist)
        got = PolicyNode.fuzzy_state(msg).values(ROBOT)
        assert got == pytest.approx(FuzzyState.of(c).values(ROBOT))
        seen_dwell = max(seen_dwell, msg.dwell_left)
    assert c.switches >= 1 and 0.9 < seen_dwell <= 1.0
    assert msg.command == pytest.approx((0.0, 0.3, 0.0))  # the ramp has reached the sideways command


# ---- the trainer -----------------------------------------------------------------------
def test_the_trainer_builds_records_and_fixes_the_markov_state(tmp_path, capsys):
    from services.cli import main
    from services.policy.sac import SACConfig
    from services.policy.train import TrainConfig, Trainer

    cfg = TrainConfig(episodes=1, envs=2, layouts=2, tasks_per_layout=2, velocity_in_state=True, steer_in_state=True,
                      fuzzy_in_state=True, sac=SACConfig(hidden=16))
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    assert tr.env.obs_dim == 56 and tr.task_cfg == TaskConfig.markov(max_steps=cfg.max_steps)
    meta = tr.policy().meta
    assert meta["fuzzy_in_state"] is True and obs_dim(policy_state(meta)) == meta["obs_dim"] == 56
    assert main(["train", "--resume", str(tmp_path / "run"), "--fuzzy-in-state", "--no-progress"]) == 2
    assert "cannot change on --resume" in capsys.readouterr().err
