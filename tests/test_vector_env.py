"""FastVecNav is a gymnasium VectorEnv: its API, its declared autoreset mode, gymnasium's own
checks where they apply to a vector env, and rollouts pinned to those of before it became one."""

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import (check_reset_options, check_reset_return_type, check_reset_seed_determinism,
                                         check_returned_data_not_reused, check_space_limit, data_equivalence)
from gymnasium.utils.passive_env_checker import (check_action_space, check_observation_space, data_shares_objects,
                                                 env_reset_passive_checker)
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from services.common.robot import default_robot
from services.task.observation import OBS_DIM, TaskConfig
from services.task.vector import FastVecNav, PoolConfig, layout_pool

ROBOT = default_robot()
REFERENCE = Path(__file__).parent / "data" / "fast_vec_rollout.json"


def _pool(seed: int = 3, layouts: int = 4, dist_range=(1.5, 6.0)):
    """Blind movers: the rollouts pinned here are those of before movers could react."""
    return layout_pool(ROBOT, PoolConfig(layouts=layouts, tasks_per_layout=3, dist_range=dist_range, seed=seed,
                                         movers="blind"))


# ---- pinned rollouts ------------------------------------------------------------------
def _seek(obs, rng):
    """Towards the goal's bearing at 0.8 of the limits, with noise: reaches near goals."""
    b = obs[:, 37] * np.pi
    a = 0.8 * np.stack([np.cos(b), np.sin(b), np.zeros_like(b)], axis=1) + rng.normal(0.0, 0.1, (len(obs), 3))
    return np.clip(a, -1, 1).astype(np.float32)


def _ram(obs, rng):
    """Even envs full speed ahead (they hit something), odd envs uniform actions."""
    a = rng.uniform(-1, 1, (len(obs), 3)).astype(np.float32)
    a[::2] = [1.0, 0.0, 0.0]
    return a


def _uniform8(obs, rng):
    return rng.uniform(-1, 1, (len(obs), 8)).astype(np.float32)


def _cases() -> dict:
    """name -> (env, curriculum goal range, action policy, what the rollout must contain)."""
    pool, routes = _pool(), _pool(seed=4, layouts=3, dist_range=(4.0, 9.0))
    return {
        "near point goals": (FastVecNav(4, pool=pool, task_config=TaskConfig(max_steps=12), seed=0),
                             (0.3, 1.5), _seek, ("is_success", "truncated")),
        "routes and collisions": (FastVecNav(4, pool=pool, seed=2, route_pool=routes, route_frac=0.5, route_steps=30,
                                             task_config=TaskConfig(max_steps=50, w_realise=0.1, w_time=0.01)),
                                  None, _ram, ("collision", "route", "truncated")),
        "pure, twist and steering in the state": (
            FastVecNav(3, "pure", pool=pool, seed=1,
                       task_config=TaskConfig(max_steps=9, velocity_in_state=True, steer_in_state=True)),
            None, _uniform8, ("truncated",)),
    }


def _rollout(env, goal_range, policy, steps: int = 60) -> dict[str, np.ndarray]:
    """reset() and ``steps`` steps: every returned array, stacked over time (info's masks left out)."""
    env.goal_range = goal_range
    obs, _ = env.reset()
    rng = np.random.default_rng(42)
    rec: dict[str, list] = {"obs0": [obs]}
    for _ in range(steps):
        obs, rew, term, trunc, info = env.step(policy(obs, rng))
        for k, v in {"obs": obs, "reward": rew, "terminated": term, "truncated": trunc, **info}.items():
            if not k.startswith("_"):
                rec.setdefault(k, []).append(np.asarray(v))
    rec["pose"] = [env.world.pose.copy()]
    return {k: np.stack(v) for k, v in rec.items()}


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + a.tobytes()).hexdigest()[:16]


def record() -> dict:
    return {name: {k: _digest(v) for k, v in sorted(_rollout(env, gr, pol).items())}
            for name, (env, gr, pol, _) in _cases().items()}


@pytest.mark.parametrize("name", list(_cases()))
def test_rollouts_are_bit_identical_to_those_before_the_vector_env(name):
    """Recorded (tests/data/fast_vec_rollout.json, SHA-256 of each array's bytes) with the
    FastVecNav of before it became a VectorEnv; numpy 2.4 on x86-64. The routes' reward and
    progress were recorded again with the batched follower (services/planner/follower.py
    BatchFollower), which differs from the per-route one by 4.4e-16 there and nowhere else."""
    env, goal_range, policy, events = _cases()[name]
    roll = _rollout(env, goal_range, policy)
    for k in events:  # the rollout holds what it is there to pin
        assert roll[k].any(), f"{name}: no {k} in the rollout"
    want = json.loads(REFERENCE.read_text())[name]
    got = {k: _digest(v) for k, v in roll.items()}
    assert want.keys() <= got.keys()  # entries added later (struck, movers) are not pinned
    assert [k for k in want if got[k] != want[k]] == []


# ---- the VectorEnv API ----------------------------------------------------------------
@pytest.fixture
def env():
    return FastVecNav(4, pool=_pool(), task_config=TaskConfig(max_steps=10), seed=0)


def test_is_a_vector_env_with_batched_spaces_and_same_step_autoreset(env):
    assert isinstance(env, VectorEnv) and env.num_envs == 4
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    assert env.single_observation_space.shape == (OBS_DIM,) and env.single_observation_space.dtype == np.float32
    assert env.observation_space.shape == (4, OBS_DIM) and env.observation_space.dtype == np.float32
    assert env.single_action_space.shape == (3,) and env.action_space.shape == (4, 3)
    pure = FastVecNav(2, "pure", pool=_pool(), task_config=TaskConfig(velocity_in_state=True))
    assert pure.single_action_space.shape == (8,) and pure.observation_space.shape == (2, OBS_DIM + 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's checker warns where it does not fail
        for space in (env.single_action_space, env.action_space):
            check_action_space(space)
        for space in (env.single_observation_space, env.observation_space):
            check_observation_space(space)
        check_space_limit(env.single_action_space, "action")
        check_space_limit(env.single_observation_space, "observation")
        check_reset_return_type(env)
        check_reset_options(env)
        check_reset_seed_determinism(env)
        env_reset_passive_checker(env, seed=0)
    with pytest.raises(ValueError, match="no options"):
        env.reset(options={"goal": (1.0, 2.0)})
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert rew.shape == term.shape == trunc.shape == (4,) and term.dtype == trunc.dtype == bool
    assert all(np.shape(v)[0] == 4 for v in info.values())


def test_a_seeded_reset_fixes_the_episodes_and_their_steps(env):
    """gymnasium's check_step_determinism, for a batch (it expects one env's scalar flags)."""
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 4, 3)).astype(np.float32)

    def run(seed):
        out = [env.reset(seed=seed)]
        out += [env.step(a) for a in actions]
        return out

    first = run(123)
    assert data_equivalence(first, run(123), exact=True)
    assert not data_equivalence(first[0][0], run(456)[0][0])
    assert env.np_random_seed == 456


def test_returned_data_is_never_reused():
    check_returned_data_not_reused(FastVecNav(1, pool=_pool(), task_config=TaskConfig(max_steps=2)))
    env = FastVecNav(3, pool=_pool(), task_config=TaskConfig(max_steps=2))
    calls = [env.reset(seed=0)] + [env.step(env.action_space.sample())[::4] for _ in range(3)]  # (obs, info); resets
    for i in range(len(calls)):
        for j in range(i):
            assert not data_shares_objects(calls[i], calls[j]), (i, j)


def test_same_step_autoreset_returns_the_new_episode_and_the_final_obs(env):
    """The step that truncates returns the next episode's first state; final_obs the last one's."""
    env.reset(seed=1)
    zero = np.zeros((4, 3), dtype=np.float32)
    for _ in range(9):
        _, _, _, trunc, info = env.step(zero)
        assert not trunc.any() and not info["_final_obs"].any()
    pose_before = env.world.pose.copy()
    goal_before = env.goal.copy()
    obs, _, term, trunc, info = env.step(zero)
    assert trunc.all() and not term.any() and info["_final_obs"].all() and (env.steps == 0).all()
    scale = env.cfg.goal_scale
    d_new = np.clip(np.hypot(*(env.goal - env.world.pose[:, :2]).T) / scale, 0, 1)
    d_old = np.clip(np.hypot(*(goal_before - pose_before[:, :2]).T) / scale, 0, 1)
    assert obs[:, 36] == pytest.approx(d_new, abs=1e-6)  # the new episode's goal distance
    assert info["final_obs"][:, 36] == pytest.approx(d_old, abs=1e-6)  # the old one's (at rest: the same pose)
    assert not np.allclose(obs[:, 36], info["final_obs"][:, 36])


def test_gymnasiums_episode_statistics_count_every_step_under_the_declared_mode(env):
    """RecordEpisodeStatistics reads metadata["autoreset_mode"]: under SAME_STEP every step
    belongs to an episode (declared NEXT_STEP, it would drop the step after each reset: 9)."""
    wrapped = RecordEpisodeStatistics(env)
    wrapped.reset(seed=2)
    zero = np.zeros((4, 3), dtype=np.float32)
    returns, total = [], np.zeros(4)
    for t in range(30):
        _, rew, term, trunc, info = wrapped.step(zero)
        total += rew
        done = term | trunc
        if done.any():
            stats = info["episode"]
            assert (stats["l"][done] == 10).all()
            np.testing.assert_allclose(stats["r"][done], total[done])
            returns.append(stats["r"][done])
            total[done] = 0.0
    assert len(returns) == 3 and len(wrapped.length_queue) == 12


if __name__ == "__main__":  # re-record the reference (only after a deliberate change of the rollouts)
    REFERENCE.write_text(json.dumps(record(), indent=1) + "\n")


def test_route_envs_plan_each_pool_task_once_and_the_same_path():
    """A route's A* path is planned once per (floor, task) and reused: the same points a
    fresh planner gives, so caching changes no episode."""
    from services.planner.astar import GlobalPlanner

    robot = default_robot()
    pool = layout_pool(robot, PoolConfig(layouts=2, tasks_per_layout=2))
    routes = layout_pool(robot, PoolConfig(layouts=3, tasks_per_layout=2, dist_range=(3.0, 8.0), seed=1))
    env = FastVecNav(4, pool=pool, route_pool=routes, route_frac=1.0, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env._reset_idx(np.arange(4))
        env.step(rng.uniform(-1, 1, (4, 3)))
    assert 0 < len(env._paths) <= sum(len(s.tasks) for s in routes)
    for (k, t), path in env._paths.items():
        if path is not None:
            task = routes[k].tasks[t]
            fresh = GlobalPlanner(routes[k], robot).plan(task.start[:2], task.goal)
            np.testing.assert_array_equal(path.points, fresh.points)
