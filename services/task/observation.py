"""The policy's 41-value state and the method's reward, vectorised over robots.

State layout (float32), the one definition every user (env, policy service) shares::

    [0:36]  LiDAR sectors, normalised clearance n(c) in [0, 1]   (services.sim.lidar)
    [36]    goal distance  min(d_goal, D) / D in [0, 1], D = ``goal_scale`` [m]
    [37]    goal bearing   (atan2(yg - y, xg - x) - th) / pi in [-1, 1]
    [38:40] IMU ax, ay     a / A clipped to [-1, 1], A = ``accel_scale`` [m/s^2]
    [40]    IMU yaw rate   wz / wz_max clipped to [-1, 1]

Variants (not the method's state) append, in this order, each only when its flag is on:

    +3  ``velocity_in_state``  measured body twist     clip(v / v_max, -1, 1)
    +4  ``steer_in_state``     measured wheel angles   clip(d / d_range, -1, 1)    (fl, fr, rl, rr)
    +8  ``fuzzy_in_state``     the fuzzy layer's state (:class:`FuzzyState`):
        +4  current motion mode, one-hot in the order of ``MODE_NAMES`` (SM, OM, LM, RM)
        +1  dwell left         clip((min_dwell - dwell) / min_dwell, 0, 1)   (0: free to switch)
        +3  internal command   clip(u / v_max, -1, 1), u the rate-limited twist it drives

All three (:meth:`TaskConfig.markov`, 56 values) hold what the low level carries from one
command to the next, but for the wheels' rim speeds: where the wheels point, the mode the
fuzzy controller is held in and for how long, and how far its acceleration limit lags the
command, so the same state and action move the robot alike whichever mode it is held in
(what that buys a one-step model: experiments/state/LOG.md).

Reward (Wang et al.), per step:

    R_progress  =  l_p (d_prev - d)                     l_p  = 0.5
    R_safety    = -l_s (r_safe - r_obs) if r_obs < r_safe   l_s  = 0.3
    R_stability = -l_st (ax^2 + ay^2 + |wz|)               l_st = 0.5

with r_obs the smallest LiDAR clearance from the footprint. *Our reading*:

- terminal terms: +``r_goal`` when the goal is reached (within ``goal_tol``),
  ``r_collision`` on a collision; a timeout adds nothing (it is a truncation);
- ax, ay enter R_stability in the units the policy sees them, a / A with
  A = ``accel_scale`` (the state's [38:40]); wz in rad/s. In raw m/s^2 a single
  1 m/s^2 start costs more than 15 steps of full-speed progress, and SAC learns to
  stand still (measured: 0 successes in 400 open-floor episodes);
- the stability term uses the true (noise-free) accelerations, so that sensor noise
  is not punished.

Shaping beyond the method (the paper names reward shaping as future work), off by
default and recorded in a run's config when used:

    R_time      = -w_time                                (a cost per step)
    R_stability = -l_st (ax^2 + ay^2) - w_yaw |wz|       (w_yaw = l_st by default)
    R_realise   = -w_realise sum_k |a_k - P(a)_k|         (P: the mode's projection, in action units)

At l_st = 0.5 a full-rate turn (0.32 rad/s) costs 0.16 per step, four times the best
progress per step (0.5 * 0.075 m): SAC learns never to rotate, so a 2.4 m long robot
that starts across a 2.3 m door can never pass it; and a timeout costing nothing makes
stopping short of the goal a safe local optimum (measured: 52 % timeouts, median stop
0.75 m short, at 2.5 m goals). R_realise (computed by the env, which knows the fuzzy
layer) prices what the low level will drop: SM drops vy, OM drops wz, LM keeps vy, RM
keeps wz; DWA samples only such realisable twists, and the robot executes 79 % of its
commands against 37 % of the SAC policy's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from services.common.kinematics import MODE_NAMES, wrap_angle
from services.common.robot import RobotConfig
from services.fuzzy.controller import BatchFuzzyController, FuzzyController
from services.sim.lidar import N_SECTORS, LidarConfig, normalise

OBS_DIM = N_SECTORS + 5
ROUTE_BASE_TIME = 20.0  # [s] a route's time limit T = ROUTE_BASE_TIME + ROUTE_TIME_PER_M L* (the evaluation's too)
ROUTE_TIME_PER_M = 4.0  # [s/m], L* the shortest path's length


def route_time_limit(length: float) -> float:
    """[s] the time a route of shortest-path length ``length`` [m] may take:
    T = 20 s + 4 s/m L* (the evaluation's limit, and the training routes')."""
    return ROUTE_BASE_TIME + ROUTE_TIME_PER_M * float(length)
FUZZY_DIM = len(MODE_NAMES) + 1 + 3  # mode one-hot, dwell left, internal command


@dataclass(frozen=True)
class TaskConfig:
    """Episode, observation scaling and reward settings (the method's weights)."""

    dt: float = 0.1  # [s] control period (10 Hz)
    max_steps: int = 100  # episode length [steps]
    goal_tol: float = 0.2  # [m] success radius
    goal_scale: float = 10.0  # [m] distance normalisation D
    accel_scale: float = 3.0  # [m/s^2] IMU normalisation A
    w_progress: float = 0.5  # l_p
    w_safety: float = 0.3  # l_s
    w_stability: float = 0.5  # l_st
    r_safe: float = 0.5  # [m] clearance below which R_safety applies
    r_goal: float = 15.0  # terminal bonus on success (our reading)
    r_collision: float = -15.0  # terminal penalty on collision (our reading)
    velocity_in_state: bool = False  # variant: append the measured body twist (44 values, not the method's 41)
    steer_in_state: bool = False  # variant: append the measured wheel steering angles (4 more values)
    fuzzy_in_state: bool = False  # variant: append the fuzzy layer's mode, dwell left and internal command (8 more)
    w_time: float = 0.0  # shaping (not the method's): cost per step, against dawdling (0 = off)
    w_yaw: float | None = None  # shaping: weight of |wz| in R_stability (None = l_st, the method's)
    w_realise: float = 0.0  # shaping: cost of the part of a command the chosen motion mode cannot drive (0 = off)

    def with_reward(self, name: str) -> "TaskConfig":
        """These settings with reward ``name``: ``paper`` (the method's weights) or ``arrival``."""
        if name not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {name!r}")
        return replace(self, **REWARDS[name])

    @classmethod
    def markov(cls, **kw) -> "TaskConfig":
        """The Markov state: twist, wheel angles and the fuzzy layer's state, 41 + 3 + 4 + 8 = 56 values."""
        return cls(**{"velocity_in_state": True, "steer_in_state": True, "fuzzy_in_state": True, **kw})


# The rewards a run may train on. ``arrival`` keeps the method's terms and reweighs them so
# that arriving is the best return (measured: experiments/reward/LOG.md): a metre of route
# progress is worth 1, a full-rate turn (0.32 rad/s) costs 0.0064 a step against up to
# 0.075 of progress, each step costs 0.01 (a timeout pays for all its steps), arrival +10,
# a collision -10.
REWARDS: dict[str, dict[str, float]] = {
    "paper": {"w_progress": 0.5, "w_safety": 0.3, "w_stability": 0.5, "w_yaw": None, "w_time": 0.0,
              "r_goal": 15.0, "r_collision": -15.0},
    "arrival": {"w_progress": 1.0, "w_safety": 0.1, "w_stability": 0.05, "w_yaw": 0.02, "w_time": 0.01,
                "r_goal": 10.0, "r_collision": -10.0},
}

STATE_FLAGS = ("velocity_in_state", "steer_in_state", "fuzzy_in_state")  # the variants a policy.json records


def policy_state(meta: dict, task: TaskConfig = TaskConfig()) -> TaskConfig:
    """``task`` with the state variant a trained policy's ``policy.json`` (``meta``) names."""
    return replace(task, **{flag: bool(meta.get(flag, False)) for flag in STATE_FLAGS})


@dataclass(frozen=True)
class FuzzyState:
    """What the fuzzy controller carries from one command to the next, for N robots.

    ``mode`` (N,) the current motion mode (a :class:`services.common.kinematics.Mode`
    value), ``dwell_left`` (N,) [s] the time before the minimum dwell lets it switch
    (0: free), ``min_dwell`` [s] that minimum, ``command`` (N, 3) [m/s, m/s, rad/s] the
    rate-limited twist it drives (the acceleration limit's state).
    """

    mode: np.ndarray
    dwell_left: np.ndarray
    min_dwell: float
    command: np.ndarray

    @classmethod
    def of(cls, controller: FuzzyController | BatchFuzzyController) -> "FuzzyState":
        """The state of a controller now (one robot's, or a batch's)."""
        return cls(np.atleast_1d(np.asarray(controller.mode, dtype=int)), np.atleast_1d(controller.dwell_left),
                   float(controller.settings.min_dwell), np.atleast_2d(np.asarray(controller.twist, dtype=float)))

    def values(self, robot: RobotConfig) -> np.ndarray:
        """(N, 8) the state's values: one-hot mode (4), dwell left over min_dwell (1), command over the limits (3)."""
        out = np.zeros((len(self.mode), FUZZY_DIM))
        out[np.arange(len(self.mode)), self.mode] = 1.0
        if self.min_dwell > 0:
            out[:, 4] = np.clip(np.asarray(self.dwell_left, dtype=float) / self.min_dwell, 0.0, 1.0)
        out[:, 5:] = np.clip(self.command / robot.limits, -1.0, 1.0)
        return out


def goal_polar(pose: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance [m], bearing [rad] in the body frame) of goals (N, 2) from poses (N, 3)."""
    d = goal - pose[..., :2]
    return np.hypot(d[..., 0], d[..., 1]), wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - pose[..., 2])


def make_obs(robot: RobotConfig, lidar: LidarConfig, task: TaskConfig, sectors: np.ndarray,
             dist: np.ndarray, bearing: np.ndarray, imu: np.ndarray, twist: np.ndarray | None = None,
             steer: np.ndarray | None = None, fuzzy: FuzzyState | None = None) -> np.ndarray:
    """Assemble the (N, 41) float32 state from sector clearances (N, 36) [m] and the rest.

    With ``task.velocity_in_state`` (a variant, not the method's state) three more values
    follow: the measured body twist over the limits, clip(v / v_max, -1, 1), from ``twist``
    (N, 3) [m/s, m/s, rad/s]. With ``task.steer_in_state`` four more follow: the measured
    wheel steering angles over the mechanical range, clip(d / d_range, -1, 1), from
    ``steer`` (N, 4) [rad] (fl, fr, rl, rr): where the wheels point is the low level's
    state, and a command they do not point along is held until they have re-steered.
    With ``task.fuzzy_in_state`` the eight values of :meth:`FuzzyState.values` from
    ``fuzzy`` end the state: the mode the next command starts in, whether the dwell
    still holds it there, and the twist the acceleration limit ramps from.
    """
    sectors = np.atleast_2d(sectors)
    n = sectors.shape[0]
    out = np.empty((n, obs_dim(task)), dtype=np.float32)
    out[:, :N_SECTORS] = normalise(sectors, lidar)
    out[:, 36] = np.clip(np.asarray(dist) / task.goal_scale, 0.0, 1.0)
    out[:, 37] = np.clip(np.asarray(bearing) / math.pi, -1.0, 1.0)
    imu = np.atleast_2d(imu)
    out[:, 38:40] = np.clip(imu[:, :2] / task.accel_scale, -1.0, 1.0)
    out[:, 40] = np.clip(imu[:, 2] / robot.wz_max, -1.0, 1.0)
    k = OBS_DIM  # where the next variant's values start
    if task.velocity_in_state:
        if twist is None:
            raise ValueError("this state holds the body twist (velocity_in_state): pass twist")
        out[:, k:k + 3] = np.clip(np.atleast_2d(twist) / robot.limits, -1.0, 1.0)
        k += 3
    if task.steer_in_state:
        if steer is None:
            raise ValueError("this state holds the wheel steering angles (steer_in_state): pass steer")
        out[:, k:k + 4] = np.clip(np.atleast_2d(steer) / robot.steer_range, -1.0, 1.0)
        k += 4
    if task.fuzzy_in_state:
        if fuzzy is None:
            raise ValueError("this state holds the fuzzy layer's state (fuzzy_in_state): pass fuzzy")
        out[:, k:k + FUZZY_DIM] = fuzzy.values(robot)
    return out


def obs_dim(task: TaskConfig) -> int:
    """Length of the state: 41 (the method's), +3 with ``velocity_in_state``, +4 with
    ``steer_in_state``, +8 with ``fuzzy_in_state``."""
    return (OBS_DIM + 3 * bool(task.velocity_in_state) + 4 * bool(task.steer_in_state)
            + FUZZY_DIM * bool(task.fuzzy_in_state))


def obs_bounds(task: TaskConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Documented bounds of the state (low, high): [0, 1] for the sectors, the goal
    distance, the mode one-hot and the dwell left, [-1, 1] for the rest."""
    n = obs_dim(task) if task is not None else OBS_DIM
    low = np.zeros(n, dtype=np.float32)
    low[37:] = -1.0
    if task is not None and task.fuzzy_in_state:
        low[n - FUZZY_DIM:n - 3] = 0.0  # one-hot mode and dwell left
    return low, np.ones(n, dtype=np.float32)


def reward_terms(task: TaskConfig, d_prev: np.ndarray, d: np.ndarray, r_obs: np.ndarray,
                 accel: np.ndarray, wz: np.ndarray, success: np.ndarray, collision: np.ndarray) -> dict[str, np.ndarray]:
    """Every reward term (N,) by name; their sum is the reward."""
    progress = task.w_progress * (d_prev - d)
    safety = -task.w_safety * np.maximum(task.r_safe - r_obs, 0.0)
    a = np.asarray(accel) / task.accel_scale
    w_yaw = task.w_stability if task.w_yaw is None else task.w_yaw
    stability = -task.w_stability * (a[..., 0] ** 2 + a[..., 1] ** 2) - w_yaw * np.abs(wz)
    terminal = np.where(success, task.r_goal, 0.0) + np.where(collision, task.r_collision, 0.0)
    time_cost = np.full(np.shape(progress), -task.w_time)
    return {"progress": progress, "safety": safety, "stability": stability, "terminal": terminal, "time": time_cost}
