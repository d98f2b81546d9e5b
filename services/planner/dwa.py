"""Dynamic Window Approach for a holonomic (swerve) robot, on raw LiDAR points.

Fox, Burgard, Thrun, "The Dynamic Window Approach to Collision Avoidance", IEEE Robotics
& Automation Magazine 4(1), 1997; sampled in (vx, vy, wz) like nav2's DWB controller,
since a 4WISD robot can crab. One control step:

1. ``dynamic_window``: the twists reachable within one control period dt from the
   current twist under the acceleration limits (ax_max, ay_max, awz_max), intersected
   with the velocity limits; sampled on an n_vx x n_vy x n_wz lattice (plus the
   current twist and the stop);
2. ``predict_trajectories``: each sample held constant over the horizon; poses in
   closed form (constant twist = circular arc), state [x(m), y(m), th(rad)] in the
   current body frame;
3. ``footprint_clearance``: distance of every LiDAR point to the footprint rectangle
   (footprint_length x footprint_width) at every predicted pose, all samples x all
   steps x all points in one numpy expression; a sample whose minimum clearance
   falls below ``safety_margin`` is not admissible;
4. ``calc_costs``: weighted sum of goal distance at the end of the trajectory,
   heading error towards the goal there, clearance (saturating at
   ``clearance_saturation``), velocity (speed towards the goal against a braking
   profile sqrt(2 a d), so "prefer fast" still stops on the goal), and small
   penalties on |vy| and |wz| usage;
5. ``calc_final_input``: the admissible sample of least cost (if none is admissible,
   the one with the most clearance, to back out of a tight spot).

Moving obstacles (``predict_movers``, needs the odometry pose in the context): the
points of clusters that :class:`services.planner.movers.MoverTracker` sees moving are
checked at p + v t at each roll-out time t instead of where they are now.

Parameters: ``dwa.yaml`` beside this file, loaded into :class:`DWAParams`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.robot import RobotConfig
from services.fuzzy.controller import ModeSelector, target_wheels_batch
from services.planner.clearance import (footprint_clearance, predict_trajectories, rollout_clearance, split_movers,
                                        thin_points, track_movers)
from services.planner.local import LocalContext, load_params
from services.planner.movers import MoverTracker

log = logging.getLogger(__name__)

DEFAULT_PARAMS = Path(__file__).with_name("dwa.yaml")


@dataclass(frozen=True)
class DWAParams:
    """DWA settings (units in the comments); defaults in ``dwa.yaml``."""

    horizon: float = 2.5  # [s] forward simulation time
    sim_dt: float = 0.2  # [s] time step of the forward simulation
    n_vx: int = 7  # samples of vx in the window
    n_vy: int = 5  # samples of vy in the window
    n_wz: int = 5  # samples of wz in the window
    vx_min: float = -0.2  # [m/s] slowest (reverse) vx the planner may command
    safety_margin: float = 0.1  # [m] minimum footprint clearance of an admissible trajectory
    clearance_saturation: float = 1.0  # [m] clearance beyond which the clearance cost is 0
    voxel: float = 0.05  # [m] LiDAR points are thinned to one per voxel
    w_goal: float = 1.0  # [1/m] goal distance at the trajectory end
    w_heading: float = 0.8  # [1/rad] heading error towards the goal at the trajectory end
    heading_dist: float = 1.0  # [m] the heading term fades out inside this goal distance
    w_clearance: float = 0.4  # [-] (c_sat - c_min) / c_sat
    w_velocity: float = 0.6  # [s/m] |v_desired - v_towards_goal|
    w_vy: float = 0.1  # [s/m] |vy| usage
    w_wz: float = 0.05  # [s/rad] |wz| usage
    brake_gain: float = 0.8  # [-] v_desired = min(vx_max, gain sqrt(2 ax_max d_goal))
    stop_dist: float = 0.03  # [m] goal distance below which the robot only brakes
    realisable: bool = True  # roll out each sample as the fuzzy controller will execute it
    predict_movers: bool = True  # check moving clusters where they will be (MoverTracker; needs ctx.pose)

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> "DWAParams":
        return load_params(cls, path or DEFAULT_PARAMS, overrides)


# ---- motion model ----------------------------------------------------------------------
def dynamic_window(robot: RobotConfig, p: DWAParams, twist: np.ndarray, dt: float) -> np.ndarray:
    """(S, 3) twist samples reachable within ``dt`` [s] from ``twist``, within the limits."""
    acc = np.array([robot.ax_max, robot.ay_max, robot.awz_max])
    lo = np.maximum(twist - acc * dt, [p.vx_min, -robot.vy_max, -robot.wz_max])
    hi = np.minimum(twist + acc * dt, [robot.vx_max, robot.vy_max, robot.wz_max])
    hi = np.maximum(hi, lo)  # a twist outside the limits: the window collapses to the limit
    axes = [np.linspace(lo[k], hi[k], n) for k, n in enumerate((p.n_vx, p.n_vy, p.n_wz))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    stop = np.clip(np.zeros(3), lo, hi)
    current = np.clip(twist, lo, hi)
    return np.vstack([grid, current, stop])


# ---- the planner -----------------------------------------------------------------------
class DWAPlanner:
    """DWA local planner (the :class:`services.planner.local.LocalPlanner` interface)."""

    def __init__(self, robot: RobotConfig, params: DWAParams | None = None, **overrides: Any):
        self.robot = robot
        self.params = params or DWAParams.load(**overrides)
        p = self.params
        self.times = np.arange(1, int(round(p.horizon / p.sim_dt)) + 1) * p.sim_dt  # (K,) [s]
        self.half = (robot.footprint_length / 2, robot.footprint_width / 2)  # [m]
        circum = math.hypot(*self.half)
        self.reach = max(robot.vx_max, robot.vy_max) * p.horizon + circum + p.clearance_saturation  # [m]
        self.selector = ModeSelector(robot)
        self.tracker = MoverTracker() if p.predict_movers else None
        self.last: dict[str, Any] = {}

    def reset(self) -> None:
        self.last = {}
        if self.tracker is not None:
            self.tracker.reset()

    def act(self, ctx: LocalContext) -> np.ndarray:
        p, robot = self.params, self.robot
        twist = np.asarray(ctx.twist, dtype=float)[:3]
        goal = np.asarray(ctx.goal, dtype=float)[:2]
        samples = dynamic_window(robot, p, twist, ctx.dt)
        if p.realisable:
            # The low level projects every command onto one motion mode (SM drops vy, OM
            # drops wz, ...): score the twist that will really be driven, not the request.
            samples = np.unique(target_wheels_batch(self.selector, samples)[4].round(6), axis=0)
        if math.hypot(*goal) < p.stop_dist:
            samples = samples[np.argmin(np.abs(samples).sum(axis=1))][None]  # brake as hard as allowed
        poses = predict_trajectories(samples, self.times)
        static, mover, vel = split_movers(track_movers(ctx, self.tracker))
        pts = thin_points(static, p.voxel, self.reach)
        clear = rollout_clearance(poses, self.times, pts, mover, vel, *self.half)  # (S,) [m]
        pts = np.vstack([pts, mover])
        now = float(footprint_clearance(np.zeros(3), pts, *self.half))
        admissible = clear >= min(p.safety_margin, 0.9 * now)
        cost = self.calc_costs(samples, poses, clear, goal)
        best = self.calc_final_input(cost, clear, admissible)
        self.last = {"samples": samples, "poses": poses, "cost": cost, "admissible": admissible,
                     "best": best, "points": len(pts), "moving": len(mover)}
        return samples[best].copy()

    def calc_costs(self, samples: np.ndarray, poses: np.ndarray, clear: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(S,) weighted cost of every sample (lower is better)."""
        p, robot = self.params, self.robot
        end = poses[:, -1, :]
        to_goal = goal[None, :] - end[:, :2]
        d_end = np.hypot(to_goal[:, 0], to_goal[:, 1])
        # heading error: bearing of the goal in the end pose's frame
        bearing = np.arctan2(to_goal[:, 1], to_goal[:, 0]) - end[:, 2]
        heading = np.abs((bearing + np.pi) % (2 * np.pi) - np.pi) * np.minimum(1.0, d_end / p.heading_dist)
        clearance = np.clip(p.clearance_saturation - clear, 0.0, None) / p.clearance_saturation
        d_goal = math.hypot(*goal)
        u = goal / d_goal if d_goal > 1e-9 else np.zeros(2)
        v_goal = samples[:, :2] @ u
        v_des = min(robot.vx_max, p.brake_gain * math.sqrt(2 * robot.ax_max * d_goal))
        velocity = np.abs(v_des - v_goal)
        return (p.w_goal * d_end + p.w_heading * heading + p.w_clearance * clearance
                + p.w_velocity * velocity + p.w_vy * np.abs(samples[:, 1]) + p.w_wz * np.abs(samples[:, 2]))

    @staticmethod
    def calc_final_input(cost: np.ndarray, clear: np.ndarray, admissible: np.ndarray) -> int:
        if admissible.any():
            return int(np.argmin(np.where(admissible, cost, np.inf)))
        log.debug("DWA: no admissible trajectory, taking the one with the most clearance")
        return int(np.argmax(clear - 1e-3 * cost))

    def describe(self) -> dict[str, Any]:
        return asdict(self.params)
