"""The Gymnasium env: API, spaces, reward terms, modes, seeding, SB3 compatibility."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import services.task  # noqa: F401  (registers swervenav/Nav-v0)
from services.common.robot import default_robot
from services.task.env import NavEnv
from services.task.observation import OBS_DIM, TaskConfig, make_obs, reward_terms
from services.task.vector import FastVecNav, PoolConfig, layout_pool


@pytest.mark.parametrize("backend", ["fast", "pybullet"])
@pytest.mark.parametrize("action_mode", ["hierarchical", "pure"])
def test_check_env(backend, action_mode):
    env = gym.make("swervenav/Nav-v0", scenario="S1", backend=backend, action_mode=action_mode)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == ({"hierarchical": 3, "pure": 8}[action_mode],)
    env.close()


def test_step_info_and_bounds():
    env = NavEnv("S2", task=1)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    total = 0.0
    for _ in range(30):
        obs, r, term, trunc, info = env.step(np.array([0.8, 0.0, 0.0], dtype=np.float32))
        assert env.observation_space.contains(obs)
        assert r == pytest.approx(info["progress"] + info["safety"] + info["stability"] + info["terminal"] + info["time"]
                                  + info["realise"])
        assert info["time"] == 0.0  # the method's reward: no time cost
        assert info["mode"] in ("SM", "OM", "LM", "RM") and "is_success" in info and "drag" in info
        total += info["progress"]
        if term or trunc:
            break
    assert total != 0.0  # driving changes the goal distance


def test_timeout_is_truncation_not_termination():
    env = NavEnv("S2", task=0, max_steps=5)
    env.reset(seed=0)
    for k in range(5):
        _, _, term, trunc, _ = env.step(np.zeros(3, dtype=np.float32))
    assert trunc and not term


def test_seeding_is_reproducible():
    def rollout(seed):
        env = NavEnv("random")
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in np.random.default_rng(1).uniform(-1, 1, (20, 3)):
            out.append(env.step(a.astype(np.float32))[0])
        return np.array(out)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_collision_terminates_with_penalty():
    env = NavEnv("S1", task=0)
    env.reset(seed=0)
    cfg = env.cfg
    for _ in range(400):
        _, r, term, trunc, info = env.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))
        if term or trunc:
            break
    # Task 0's start heading meets the north wall: full speed straight on must hit it.
    assert info["collision"] is not None, "drove 400 steps straight on without hitting anything"
    assert term and info["terminal"] == cfg.r_collision and not info["is_success"]


def test_reward_terms_by_hand():
    cfg = TaskConfig()
    t = reward_terms(cfg, np.array([2.0]), np.array([1.9]), np.array([0.3]), np.array([[3.0, 0.0]]),
                     np.array([0.2]), np.array([False]), np.array([False]))
    assert t["progress"][0] == pytest.approx(0.5 * 0.1)
    assert t["safety"][0] == pytest.approx(-0.3 * (0.5 - 0.3))
    assert t["stability"][0] == pytest.approx(-0.5 * ((3.0 / cfg.accel_scale) ** 2 + 0.2))
    done = reward_terms(cfg, np.array([0.3]), np.array([0.1]), np.array([2.0]), np.zeros((1, 2)), np.zeros(1),
                        np.array([True]), np.array([False]))
    assert done["terminal"][0] == cfg.r_goal and done["safety"][0] == 0.0


def test_shaped_reward_by_hand():
    """Shaping (not the method's): a cost per step and a separate |wz| weight; ax, ay keep l_st."""
    cfg = TaskConfig(w_time=0.02, w_yaw=0.1)
    t = reward_terms(cfg, np.array([2.0, 2.0]), np.array([1.9, 2.0]), np.array([2.0, 2.0]),
                     np.array([[3.0, 0.0], [0.0, 0.0]]), np.array([0.2, -0.3]), np.array([False, False]),
                     np.array([False, False]))
    assert t["time"] == pytest.approx([-0.02, -0.02])
    assert t["stability"] == pytest.approx([-0.5 * (3.0 / cfg.accel_scale) ** 2 - 0.1 * 0.2, -0.1 * 0.3])
    assert sum(t.values()) == pytest.approx([0.05 - 0.5 - 0.02 - 0.02, -0.03 - 0.02])


def test_vector_env_resets_finished_episodes():
    from services.common.robot import default_robot

    pool = layout_pool(default_robot(), PoolConfig(layouts=4, tasks_per_layout=2))
    env = FastVecNav(4, pool=pool, task_config=TaskConfig(max_steps=10))
    obs, _ = env.reset()
    assert obs.shape == (4, OBS_DIM)
    for k in range(10):
        obs, r, term, trunc, info = env.step(np.zeros((4, 3)))
    assert trunc.all() and (env.steps == 0).all()  # all truncated at 10 and reset
    assert info["final_obs"].shape == (4, OBS_DIM)


def test_stable_baselines3_sac_trains_unchanged():
    sb3 = pytest.importorskip("stable_baselines3")
    env = NavEnv("random")
    model = sb3.SAC("MlpPolicy", env, learning_starts=100, batch_size=64, buffer_size=2000,
                    policy_kwargs={"net_arch": [64, 64]}, seed=0, device="cpu")
    model.learn(total_timesteps=300)
    a, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(a)


def test_the_velocity_variant_appends_the_measured_twist():
    """``velocity_in_state``: 44 values, the last three the body twist over the limits (not the method's 41)."""
    cfg = TaskConfig(velocity_in_state=True)
    env = FastVecNav(2, task_config=cfg, pool=layout_pool(None, PoolConfig(layouts=2, tasks_per_layout=2)))
    obs, _ = env.reset()
    assert env.obs_dim == 44 and obs.shape == (2, 44)
    for _ in range(5):
        obs, *_ = env.step(np.tile([1.0, 0.0, 0.0], (2, 1)).astype(np.float32))
    assert obs[:, 41:44] == pytest.approx(np.clip(env.world.twist / env.robot.limits, -1, 1), abs=1e-6)
    assert obs[:, 41].max() > 0.05  # driving forward shows up
    nav = NavEnv("random", task_config=cfg)
    o, _ = nav.reset(seed=0)
    assert o.shape == (44,) and nav.observation_space.shape == (44,) and nav.observation_space.contains(o)
    assert NavEnv("random").observation_space.shape == (OBS_DIM,)


def test_the_steer_variant_appends_the_measured_wheel_angles():
    """``steer_in_state``: + the four measured steering angles over the range, after the twist."""
    cfg = TaskConfig(velocity_in_state=True, steer_in_state=True)
    env = FastVecNav(2, task_config=cfg, pool=layout_pool(None, PoolConfig(layouts=2, tasks_per_layout=2)))
    obs, _ = env.reset()
    assert env.obs_dim == 48 and obs.shape == (2, 48)
    assert obs[:, 44:] == pytest.approx(0.0)  # the wheels start straight
    for _ in range(5):
        obs, *_ = env.step(np.tile([0.5, 0.8, 0.0], (2, 1)).astype(np.float32))  # a crab to the left
    assert obs[:, 44:] == pytest.approx(env.world.steer / env.robot.steer_range, abs=1e-6)
    assert obs[:, 44:].min() > 0.1  # the wheels turned towards +y, and the state shows it
    assert obs[:, 41:44] == pytest.approx(np.clip(env.world.twist / env.robot.limits, -1, 1), abs=1e-6)
    only = TaskConfig(steer_in_state=True)
    nav = NavEnv("random", task_config=only)
    o, _ = nav.reset(seed=0)
    assert o.shape == (45,) and nav.observation_space.contains(o)
    with pytest.raises(ValueError, match="steer_in_state"):
        make_obs(env.robot, env.lidar, only, np.ones((1, 36)), np.ones(1), np.zeros(1), np.zeros((1, 3)))


def test_route_episodes_chase_the_carrot_and_pay_progress_along_the_path():
    """Routes: the state's goal is the carrot 2 m ahead on the A* path, R_progress the path left."""
    from services.policy.train import demo_action

    routes = layout_pool(None, PoolConfig(layouts=3, tasks_per_layout=3, dist_range=(6.0, 12.0), seed=1))
    env = FastVecNav(4, pool=layout_pool(None, PoolConfig(layouts=2, tasks_per_layout=2)), route_pool=routes,
                     route_frac=1.0, route_steps=150, seed=0)
    for i in range(4):  # the world holds the route's own layout from the very first episode, reset() or not
        assert any(env.world.scenarios[i] is r for r in routes)
    obs, _ = env.reset()
    assert env.is_route.all()
    f = env.follower[0]
    assert f.length > 4.0  # a long route, not the carrot
    carrot = obs[0, 36] * env.cfg.goal_scale
    assert carrot == pytest.approx(np.hypot(*(f.point_at(f.s + 2.0) - env.world.pose[0, :2])), abs=1e-4)
    assert env.d[0] == pytest.approx(carrot + f.length - min(f.s + 2.0, f.length), abs=1e-4)
    rng = np.random.default_rng(0)
    for t in range(150):
        d_prev = env.d.copy()
        was_route = env.is_route.copy()
        obs, rew, term, trunc, info = env.step(demo_action(env, obs, rng, 0.0))
        live = ~(term | trunc)
        # progress pays the decrease of the distance left along the path
        assert info["progress"][live] == pytest.approx(env.cfg.w_progress * (d_prev - env.d)[live], abs=1e-9)
        assert np.all(info["route"] == was_route)
        assert not np.any(trunc & (t + 1 < 150))  # a route episode lasts route_steps, not max_steps (100)
    assert env.steps.max() <= 150


def test_routes_need_a_pool():
    with pytest.raises(ValueError, match="route_pool"):
        FastVecNav(2, pool=layout_pool(None, PoolConfig(layouts=2, tasks_per_layout=2)), route_frac=0.5)


def test_realise_cost_prices_what_the_motion_mode_drops():
    """R_realise: a pure translation or a pure spin is driven as asked (0); a crab with a turn loses the turn."""
    from services.task.env import WheelMapper, realise_cost

    robot = default_robot()
    wheels = WheelMapper(robot, "hierarchical", 3)
    a = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.8], [0.0, 0.0, 1.0]])
    cost = realise_cost(TaskConfig(w_realise=0.1), wheels, a)
    assert cost[0] == pytest.approx(0.0) and cost[2] == pytest.approx(0.0)
    assert cost[1] == pytest.approx(-0.1 * 0.8, abs=1e-6)  # OM drives (vx, vy) and drops wz = 0.8
    assert np.all(realise_cost(TaskConfig(), wheels, a) == 0.0)  # off by default: the method's reward
    env = NavEnv("S2", task=1, task_config=TaskConfig(w_realise=0.1))
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.array([0.5, 0.5, 0.8], dtype=np.float32))
    assert info["realise"] < 0.0
    assert r == pytest.approx(sum(info[k] for k in ("progress", "safety", "stability", "terminal", "time", "realise")))
