"""Timed Elastic Band local planner for a holonomic (swerve) robot, on raw LiDAR points.

Roesmann, Feiten, Woesch, Hoffmann, Bertram, "Trajectory modification considering
dynamic constraints of autonomous robots", ROBOTIK 2012, and "Efficient trajectory
optimization using a sparse model", ECMR 2013 (the ROS ``teb_local_planner``).

The band is a sequence of n poses s_i = [x_i(m), y_i(m), th_i(rad)] in the current body
frame, from the robot (s_0 = 0, fixed) to the local goal (position fixed, heading free),
with time intervals dt_i [s] between s_i and s_i+1. Between two poses the body twist is

    v_i = R(-th_i) (p_i+1 - p_i) / dt_i = (vx, vy),   wz_i = (th_i+1 - th_i) / dt_i,

with vy free (holonomic). The band minimises, by Levenberg-Marquardt on analytic
Jacobians, the squared residuals

- time:         sqrt(w_time) dt_i                          (the fastest band);
- obstacles:    w_obstacle max(0, r_c + d_min - |c - p*|) for each of the footprint
  circles c of each pose against its nearest LiDAR point p*, and a softer
  w_inflation term with the larger ``inflation_dist``;
- velocity:     w_velocity max(0, |v| - v_max) per component (vx, vy, wz);
- acceleration: w_accel max(0, |a| - a_max), a_i = (v_i+1 - v_i) / ((dt_i + dt_i+1) / 2),
  plus the start (from the measured twist) and the goal (to rest);
- smoothness:   w_smooth (s_i+1 - 2 s_i + s_i-1), and w_backward max(0, -vx);
- facing:       w_lateral vy_i (TEB's soft non-holonomic term, weight_kinematics_nh):
  a long chassis drives best facing its way, so sideways motion costs a little.

Moving obstacles (``predict_movers``, :mod:`services.planner.movers`): a tracked mover
point m with body-frame velocity u is where it will be when the band gets there, at
m + u t_i for pose i at t_i = dt_0 + ... + dt_i-1 (as teb_local_planner's dynamic
obstacles); the circles of pose i see the static points and those. The residual's Jacobian
has the mover's time in it, d|c - p*|/d dt_k = -n . u for every k < i (n the unit
vector from p* to c), so the band can wait for a mover as well as swerve round it; the
exact checks (the band's first ``check_horizon`` seconds, the
tracking roll-outs) hold the movers at p + u t too. With movers in view a blocked band
may also restart from a slow copy of the straight band. A robot whose band collides brakes,
unless a mover would reach it while it brakes (the roll-out decelerating at the limits):
then it takes the driven twist of the dynamic window that keeps furthest from the movers
without coming closer to the static points than braking would (standing still is no
escape from a cart).

Between optimisation rounds the band is resized so that dt_i stays near ``dt_ref``
(insert a pose where dt_i is too long, merge where it is too short). Each control step
the previous band is warm-started: moved into the new body frame by the robot's motion,
its passed poses pruned, its end moved onto the new goal; it is re-initialised when the
goal jumps. Like TEB's homotopy-class planning (in a light form) a blocked band is
re-planned from several initial bands - straight, and along an A* route around the
LiDAR points on a small local grid - and the collision-free one of least cost wins
(when none is, the re-plan waits ``explore_cooldown`` steps). The command is the
twist from s_0 to s_1 clipped to the velocity limits and the dynamic window - or, with
``realisable`` (default), the twist the fuzzy low level drives that best tracks the band:
the low level drives one motion mode at a time, so a mixed twist such as (0, 0.1, 0.1)
is driven as something else, and a robot sent such twists re-steers instead of moving
(see :meth:`TEBPlanner._track`).

The band, its parameters (``teb.yaml``, :class:`~services.planner.band.TEBParams`) and its
optimiser: :mod:`services.planner.band`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict
from typing import Any

import numpy as np
from scipy import ndimage

from services.common.robot import RobotConfig
from services.fuzzy.controller import ModeSelector, target_wheels_batch
from services.planner.astar import PlanningError, plan
from services.planner.band import (Band, Problem, TEBParams, band_clearance, braking_poses, init_band, near_band,
                                   optimise, resize_band, shift_band)
from services.planner.clearance import predict_trajectories, rollout_clearance, split_movers, thin_points, track_movers
from services.planner.local import LocalContext, body_displacement, clip_twist
from services.planner.movers import MoverTracker
from services.sim.occupancy import Grid

log = logging.getLogger(__name__)


# ---- the planner -----------------------------------------------------------------------
class TEBPlanner:
    """TEB local planner (the :class:`services.planner.local.LocalPlanner` interface)."""

    def __init__(self, robot: RobotConfig, params: TEBParams | None = None, **overrides: Any):
        self.robot = robot
        self.params = params or TEBParams.load(**overrides)
        self.half = (robot.footprint_length / 2, robot.footprint_width / 2)  # [m]
        p = self.params
        circle = math.hypot(robot.footprint_length / (2 * p.n_circles), robot.footprint_width / 2)
        # points farther than this from every pose cannot reach a circle's inflation zone
        # while one optimisation round moves the band by less than a metre
        self.cull_dist = robot.footprint_length / 2 + circle + p.inflation_dist + 1.0  # [m]
        self.band: Band | None = None
        self.lam = self.params.lm_lambda  # Levenberg-Marquardt damping, kept between steps
        self.cooldown = 0  # control steps before a blocked band may be re-planned again
        self.selector = ModeSelector(robot)  # what the low level executes of a twist
        self.tracker = MoverTracker() if p.predict_movers else None
        self.movers = (np.zeros((0, 2)), np.zeros((0, 2)))  # this step's (points, velocities), body frame
        self.last: dict[str, Any] = {}

    def reset(self) -> None:
        self.band = None
        self.lam = self.params.lm_lambda
        self.cooldown = 0
        self.last = {}
        if self.tracker is not None:
            self.tracker.reset()

    # ---- one control step ------------------------------------------------------------
    def act(self, ctx: LocalContext) -> np.ndarray:
        p = self.params
        twist = np.asarray(ctx.twist, dtype=float)[:3]
        goal = np.asarray(ctx.goal, dtype=float)[:2]
        static, mover, vel = split_movers(track_movers(ctx, self.tracker))  # every scan, so no gap in the tracks
        if math.hypot(*goal) < p.stop_dist:
            self.band = None
            return self._send(np.zeros(3), twist, ctx.dt)
        near = np.einsum("ij,ij->i", mover, mover) <= p.point_range**2  # the static points' range
        self.movers = (mover[near], vel[near])
        points = thin_points(static, p.voxel, p.point_range)

        band = self._warm_start(goal, twist, ctx.dt)
        candidates = []
        if band is not None:
            candidates.append(self._optimise(band, points, twist, p.outer_iterations))
        self.cooldown = max(self.cooldown - 1, 0)
        explore = band is None or (not candidates[0][2] and self.cooldown == 0)
        if explore:
            for init in self._initial_bands(goal, points):
                candidates.append(self._optimise(init, points, twist, p.explore_outer_iterations))
        # a collision-free band first, then the least cost
        best_band, best_cost, free = min(candidates, key=lambda c: (not c[2], c[1]))
        self.band = best_band
        if explore and not free:  # nothing better found: keep the band a while before re-planning
            self.cooldown = p.explore_cooldown
        safe = band_clearance(best_band, points, self.half, p.check_horizon, movers=self.movers[0],
                              mover_vel=self.movers[1]) > 0.0
        if not safe:  # the near part of the band collides: brake (or dodge a mover), re-plan next step
            log.debug("TEB: band collides within %.1f s, braking", p.check_horizon)
            self.band = None
            cmd = self._brake(points, twist, ctx.dt)
        elif p.realisable:
            cmd = self._track(best_band, points, twist, ctx.dt)
        else:
            cmd = self._first_twist(best_band)
        self.last = {"band": best_band, "cost": best_cost, "free": free, "safe": safe,
                     "candidates": len(candidates), "points": len(points), "moving": len(self.movers[0])}
        return self._send(cmd, twist, ctx.dt)

    def _send(self, cmd: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
        """The command clipped to the velocity limits and the dynamic window."""
        return clip_twist(self.robot, cmd, twist, dt)

    @staticmethod
    def _first_twist(band: Band) -> np.ndarray:
        x, y, th = band.poses[1]
        return np.array([x, y, th]) / band.dts[0]  # pose 0 is the origin of the body frame

    def _track(self, band: Band, points: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
        """The executable twist whose constant-twist rollout ends nearest the band's pose at ``track_time``.

        The fuzzy low level drives one motion mode at a time (SM drops vy, OM drops wz, LM
        keeps only vy, RM only wz), and a band's first twist often mixes them: (0, 0.1,
        0.1) is driven as pure vy, (-0.01, 0.1, 0.11) as a 45 degree oblique, and a robot
        fed such twists re-steers its wheels every step instead of moving. So the
        candidates are the band's first twist and a grid over the dynamic window, each
        replaced by the twist the low level drives for it (which is then sent); a
        candidate's rollout over T = track_time must keep the footprint off the points
        (and ``min_obstacle_dist`` off the movers' predicted points), and the score is

            |p(T) - p_band(T)| + track_heading |th(T) - th_band(T)|.

        With no collision-free candidate it brakes (or dodges a mover, :meth:`_brake`).
        """
        p, robot = self.params, self.robot
        first = clip_twist(robot, self._first_twist(band), twist, dt)
        lo, hi, grid = self._window(twist, dt)
        cmds = np.vstack([first, grid, np.clip(np.zeros(3), lo, hi)])
        # Score and send what the low level drives: a clean mode twist. Sending the mixed
        # command instead reached as many tasks (72 of 90) with twice the wheel drag and
        # 10 points less of the command executed; sending the driven twist only where the
        # projection keeps it (it is not idempotent for about 1 % of twists: (0.1, 0,
        # -0.17), an SM twist, is driven as a pure rotation), else the command, reached 67.
        samples = target_wheels_batch(self.selector, cmds)[4]
        t_band = np.concatenate([[0.0], np.cumsum(band.dts)])
        T = min(p.track_time, float(t_band[-1]))
        ref = np.array([np.interp(T, t_band, band.poses[:, k]) for k in range(3)])
        times = np.linspace(T / 5, T, 5) if T > 0 else np.array([dt])
        poses = predict_trajectories(samples, times)  # (S, 5, 3)
        end = poses[:, -1]
        dth = (end[:, 2] - ref[2] + np.pi) % (2 * np.pi) - np.pi
        score = np.hypot(*(end[:, :2] - ref[:2]).T) + p.track_heading * np.abs(dth)
        ok = self._clearance(poses, times, points, movers=False) > 0.0
        if len(self.movers[0]):  # a mover's path is a guess: keep the band's hard clearance from it
            ok &= self._clearance(poses, times, points[:0]) >= p.min_obstacle_dist
        if not ok.any():
            return self._brake(points, twist, dt)
        return samples[int(np.argmin(np.where(ok, score, np.inf)))].copy()

    def _window(self, twist: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lo, hi, grid): the dynamic window's bounds and its n_track^3 twists."""
        robot = self.robot
        acc = np.array([robot.ax_max, robot.ay_max, robot.awz_max]) * dt
        lo, hi = np.maximum(twist - acc, -robot.limits), np.minimum(twist + acc, robot.limits)
        hi = np.maximum(hi, lo)
        axes = [np.linspace(lo[k], hi[k], self.params.n_track) for k in range(3)]
        return lo, hi, np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def _clearance(self, poses: np.ndarray, times: np.ndarray, points: np.ndarray,
                   movers: bool = True) -> np.ndarray:
        """(S,) least footprint clearance of roll-outs (S, K, 3) at ``times`` (K,) to the static
        ``points`` and (``movers``) the movers at p + u t."""
        mover, vel = self.movers if movers else (points[:0], points[:0])
        return rollout_clearance(poses, times, points, mover, vel, *self.half)

    def _brake(self, points: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
        """Brake as hard as the window allows, unless a mover would come within
        ``min_obstacle_dist`` of the robot while it brakes (over ``track_time``): then the
        driven twist of the window that keeps furthest from the movers, among those that
        come no closer to the static points than braking would (or than that distance)."""
        p = self.params
        lo, hi, grid = self._window(twist, dt)
        stop = np.clip(np.zeros(3), lo, hi)
        mover = self.movers[0]
        if len(mover) == 0:
            return stop
        none = points[:0]
        times = np.linspace(p.track_time / 5, p.track_time, 5)
        braking = braking_poses(self.robot, twist, times)[None]  # (1, K, 3)
        mover_brake = float(self._clearance(braking, times, none)[0])
        if mover_brake >= p.min_obstacle_dist:
            return stop
        samples = target_wheels_batch(self.selector, grid)[4]
        poses = predict_trajectories(samples, times)
        static = self._clearance(poses, times, points, movers=False)
        static_brake = float(self._clearance(braking, times, points, movers=False)[0])
        away = np.where(static >= min(static_brake, p.min_obstacle_dist), self._clearance(poses, times, none), -np.inf)
        best = int(np.argmax(away))
        return samples[best].copy() if away[best] > mover_brake else stop

    # ---- band management -------------------------------------------------------------
    def _warm_start(self, goal: np.ndarray, twist: np.ndarray, dt: float) -> Band | None:
        """The previous band in the new body frame with its end on the new goal, or None."""
        if self.band is None or self.band.n < 2:
            return None
        vx, vy, wz = twist
        dx, dy = body_displacement(vx, vy, wz, dt)
        band = shift_band(self.band, np.array([dx, dy, wz * dt]), dt, self.params.dt_min)
        if band.n < 2 or math.hypot(*(band.poses[-1, :2] - goal)) > self.params.goal_reinit_dist:
            return None
        band.poses[-1, :2] = goal
        return band

    def _optimise(self, band: Band, points: np.ndarray, twist: np.ndarray, rounds: int) -> tuple[Band, float, bool]:
        """Resize + optimise rounds; returns (band, cost, collision-free)."""
        p = self.params
        cost = math.inf
        for _ in range(rounds):
            band = resize_band(band, p)
            near = near_band(band, points, self.cull_dist)
            problem = Problem(self.robot, p, band.n, near, twist, *self.movers)
            band, cost, self.lam = optimise(problem, band, p.inner_iterations, self.lam)
            self.lam = min(max(self.lam, 1e-4), 1e3)
        free = band_clearance(band, points, self.half, movers=self.movers[0], mover_vel=self.movers[1]) > 0.0
        return band, cost, free

    def _initial_bands(self, goal: np.ndarray, points: np.ndarray) -> list[Band]:
        """The straight band (with movers in view, a slow copy of it too), and one along a
        grid path around the LiDAR points.

        TEB starts from the global plan; here the local plan is an A* path on a small
        grid of the LiDAR points inflated by half the footprint width and the hard
        clearance, which puts the band in a collision-free homotopy class when the
        straight band is blocked.
        """
        p, robot = self.params, self.robot
        bands = [init_band(robot, p, goal)]
        if len(self.movers[0]):  # the same way, slowly: a start from which the band can wait for a mover
            slow = bands[0].copy()
            slow.dts *= 3.0
            bands.append(slow)
        if len(points):
            route = local_route(points, goal, self.half[1] + p.min_obstacle_dist, p.grid_resolution, p.grid_margin)
            if route is not None and len(route) > 2:
                bands.append(init_band(robot, p, goal, route))
        return bands

    def describe(self) -> dict[str, Any]:
        return asdict(self.params)


def local_route(points: np.ndarray, goal: np.ndarray, inflation: float, resolution: float,
                margin: float) -> np.ndarray | None:
    """Smoothed A* route (K, 2) [m] from the origin to ``goal`` around ``points``, or None."""
    lo = np.minimum(0.0, goal) - margin
    hi = np.maximum(0.0, goal) + margin
    shape = np.ceil((hi - lo) / resolution).astype(int)  # (cols, rows)
    grid = Grid(np.zeros((shape[1], shape[0]), dtype=bool), (float(lo[0]), float(lo[1])), resolution)
    cells = grid.to_cell(points)
    inside = grid.inside(cells)
    if not inside.any():
        return None
    hit = np.zeros(grid.shape, dtype=bool)
    hit[cells[inside, 0], cells[inside, 1]] = True
    # cell centres within ``inflation`` of a hit cell (one cell of slack for the binning)
    dist = ndimage.distance_transform_edt(~hit) * resolution
    grid.occupied = dist <= inflation + 0.5 * resolution
    try:
        return plan(grid, np.zeros(2), goal, max_snap=inflation + resolution).points
    except PlanningError:
        return None
