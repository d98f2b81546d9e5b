"""The timed elastic band of the TEB planner: its parameters, its construction and its
least-squares optimisation (:mod:`services.planner.teb` plans with it).

A band is n poses s_i = [x_i(m), y_i(m), th_i(rad)] in the current body frame with time
intervals dt_i [s] between them; between two poses the body twist is

    v_i = R(-th_i) (p_i+1 - p_i) / dt_i = (vx, vy),   wz_i = (th_i+1 - th_i) / dt_i.

:func:`optimise` minimises the squared residuals of :class:`Problem` (time, obstacles
and movers, velocity, acceleration, smoothness, facing: listed in services/planner/teb.py)
by Levenberg-Marquardt on analytic Jacobians; :func:`resize_band` keeps dt_i near
``dt_ref``; :func:`shift_band` warm-starts the band in the next step's body frame.

Parameters: ``teb.yaml`` beside this file, loaded into :class:`TEBParams`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import linalg

from services.common.robot import RobotConfig
from services.planner.clearance import footprint_clearance
from services.planner.local import load_params

DEFAULT_PARAMS = Path(__file__).with_name("teb.yaml")


@dataclass(frozen=True)
class TEBParams:
    """TEB settings (units in the comments); defaults in ``teb.yaml``."""

    dt_ref: float = 0.3  # [s] desired time between poses
    dt_hysteresis: float = 0.1  # [s] resize when |dt_i - dt_ref| exceeds this
    dt_min: float = 0.02  # [s] shortest interval
    dt_max: float = 2.0  # [s] longest interval
    n_min: int = 3  # fewest poses
    n_max: int = 30  # most poses
    n_circles: int = 3  # footprint circles along the body length
    min_obstacle_dist: float = 0.1  # [m] hard clearance of the circles
    inflation_dist: float = 0.5  # [m] soft clearance of the circles
    w_time: float = 1.0  # [1/s^2]
    w_obstacle: float = 50.0  # [1/m]
    w_inflation: float = 2.0  # [1/m]
    w_velocity: float = 20.0  # [s/m]
    w_accel: float = 5.0  # [s^2/m]
    w_smooth: float = 1.0  # [1/m] position second difference
    w_smooth_theta: float = 0.5  # [1/rad] heading second difference
    w_backward: float = 2.0  # [s/m] reverse vx
    w_lateral: float = 1.0  # [s/m] sideways vy (TEB's weight_kinematics_nh)
    outer_iterations: int = 2  # resize + optimise rounds per control step
    inner_iterations: int = 4  # Levenberg-Marquardt steps per round
    explore_outer_iterations: int = 3  # rounds for each candidate band when re-planning
    explore_cooldown: int = 5  # control steps between re-plans while no collision-free band is found
    lm_lambda: float = 1e-2  # [-] initial Levenberg-Marquardt damping
    goal_reinit_dist: float = 1.0  # [m] re-initialise the band when the goal jumps farther
    stop_dist: float = 0.03  # [m] inside this goal distance the robot only brakes
    check_horizon: float = 1.5  # [s] band time checked exactly (rectangle) before moving
    grid_resolution: float = 0.15  # [m] cell of the local grid that routes a blocked band
    grid_margin: float = 4.5  # [m] the local grid spans the robot and the goal plus this
    voxel: float = 0.05  # [m] LiDAR points thinned to one per voxel
    point_range: float = 6.0  # [m] points farther from the robot are ignored
    realisable: bool = True  # send the executable twist that best tracks the band (else its first twist)
    track_time: float = 1.0  # [s] band time whose pose the sent twist is scored against
    track_heading: float = 1.4  # [m/rad] heading error against position error in that score
    n_track: int = 5  # twist samples per axis of the dynamic window that may be sent
    predict_movers: bool = True  # moving clusters are held where they will be (MoverTracker; needs ctx.pose)

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> "TEBParams":
        return load_params(cls, path or DEFAULT_PARAMS, overrides)


@dataclass
class Band:
    """Poses (n, 3) [x(m), y(m), th(rad)] in the body frame and intervals (n-1,) [s]."""

    poses: np.ndarray
    dts: np.ndarray

    @property
    def n(self) -> int:
        return len(self.poses)

    def copy(self) -> "Band":
        return Band(self.poses.copy(), self.dts.copy())


# ---- band construction -----------------------------------------------------------------
def init_band(robot: RobotConfig, p: TEBParams, goal: np.ndarray, route: np.ndarray | None = None) -> Band:
    """A band along ``route`` (K, 2) (default: straight) from the origin to ``goal``, at cruise speed."""
    inner = np.asarray(route, float).reshape(-1, 2)[1:-1] if route is not None else np.zeros((0, 2))
    corners = np.vstack([np.zeros(2), inner, np.asarray(goal, float)])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    length = float(seg.sum())
    cruise = 0.8 * robot.vx_max  # [m/s]
    total = max(length / cruise, p.dt_ref)  # [s]
    n = int(np.clip(math.ceil(total / p.dt_ref) + 1, p.n_min, p.n_max))
    s = np.linspace(0.0, length, n)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    xy = np.stack([np.interp(s, cum, corners[:, 0]), np.interp(s, cum, corners[:, 1])], axis=1)
    d = np.diff(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0])) if length > 1e-6 else np.zeros(n - 1)
    heading = heading - 2 * np.pi * np.round(heading[0] / (2 * np.pi))
    th = np.concatenate([[0.0], heading])
    th = th * np.minimum(1.0, np.arange(n) / max(2.0, (n - 1) / 2))  # turn in over the first half
    return Band(np.column_stack([xy, th]), np.full(n - 1, total / (n - 1)))


def resize_band(band: Band, p: TEBParams) -> Band:
    """Insert a pose where dt_i > dt_ref + hysteresis, merge where dt_i < dt_ref - hysteresis."""
    poses, dts = list(band.poses), list(band.dts)
    i = 0
    while i < len(dts):
        if dts[i] > p.dt_ref + p.dt_hysteresis and len(poses) < p.n_max:
            mid = (poses[i] + poses[i + 1]) / 2
            poses.insert(i + 1, mid)
            half = dts[i] / 2
            dts[i : i + 1] = [half, half]
            i += 2
        elif dts[i] < p.dt_ref - p.dt_hysteresis and len(poses) > p.n_min and i + 1 < len(dts):
            del poses[i + 1]  # never the goal: i + 1 < n - 1
            dts[i : i + 2] = [dts[i] + dts[i + 1]]
            i += 1
        else:
            i += 1
    return Band(np.asarray(poses), np.asarray(dts))


def shift_band(band: Band, motion: np.ndarray, elapsed: float, dt_min: float = 0.02) -> Band:
    """Advance the band by ``elapsed`` [s] after the robot moved by (dx, dy, dth) [m, m, rad].

    The poses go into the new body frame; the band's clock moves on by the elapsed time
    (intervals the robot finished are dropped, the current one is shortened), and the
    first pose becomes the robot itself, so the first interval keeps the speed the band
    planned for it.
    """
    dx, dy, dth = motion
    c, s = math.cos(dth), math.sin(dth)
    rel = band.poses[:, :2] - (dx, dy)
    xy = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
    poses = np.column_stack([xy, band.poses[:, 2] - dth])
    dts = band.dts.copy()
    k = 0
    while k < len(dts) - 1 and elapsed >= dts[k]:
        elapsed -= dts[k]
        k += 1
    poses, dts = poses[k:], dts[k:]
    dts[0] = max(dts[0] - elapsed, dt_min)
    poses[0] = 0.0
    return Band(poses, dts)


# ---- residuals and Jacobian ------------------------------------------------------------
class _Rows:
    """Residual rows with their Jacobian as blocks of sparse rows.

    In a block of R rows, row k has nonzeros vals[k, j] in columns cols[k, j] (R, K); a
    column may repeat in a row and then adds up. Inactive hinge rows (zero residual,
    zero gradient) add nothing to J^T J or J^T r and are left out.
    """

    def __init__(self, want_jac: bool):
        self.want_jac = want_jac
        self.res: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, r: np.ndarray, cols: np.ndarray | None = None, vals: np.ndarray | None = None) -> None:
        """Rows r (R,) with cols, vals (R, K)."""
        if len(r) == 0:
            return
        self.res.append(r)
        if self.want_jac:
            self.cols.append(cols)
            self.vals.append(vals)

    def hinge(self, q: np.ndarray, limit, weight: float, cols=None, vals=None) -> None:
        """weight * max(0, |q| - limit) for q (R,) with dq = vals (R, K) at cols (R, K)."""
        excess = np.abs(q) - limit
        k = np.flatnonzero(excess > 0)
        if len(k) == 0:
            return
        if self.want_jac:
            self.add(weight * excess[k], cols[k], (weight * np.sign(q[k]))[:, None] * vals[k])
        else:
            self.add(weight * excess[k])

    def result(self) -> tuple[np.ndarray, list | None]:
        """(r, blocks): residuals and, with want_jac, the (cols, vals) block of each add()."""
        r = np.concatenate(self.res) if self.res else np.zeros(0)
        if not self.want_jac:
            return r, None
        return r, list(zip(self.cols, self.vals))


class Problem:
    """The band's least-squares problem for fixed n, points and start twist."""

    def __init__(self, robot: RobotConfig, p: TEBParams, n: int, points: np.ndarray, twist: np.ndarray,
                 movers: np.ndarray | None = None, mover_vel: np.ndarray | None = None):
        self.robot, self.p, self.n = robot, p, n
        self.points = points
        self.movers = np.zeros((0, 2)) if movers is None else movers  # (M, 2) [m] now, body frame
        self.mover_vel = np.zeros((0, 2)) if mover_vel is None else mover_vel  # (M, 2) [m/s]
        self.twist = np.asarray(twist, dtype=float)
        L = n - 1
        self.v_lim = np.repeat(robot.limits, L)  # (3L,) vx, vy, wz limits per interval
        self.a_lim = np.repeat([robot.ax_max, robot.ay_max, robot.awz_max], n)  # (3n,)
        spacing = robot.footprint_length / p.n_circles
        self.offsets = -robot.footprint_length / 2 + spacing * (np.arange(p.n_circles) + 0.5)  # [m]
        self.radius = math.hypot(spacing / 2, robot.footprint_width / 2)  # [m] circles cover the body
        # columns: X(n), Y(n), TH(n), DT(n-1); free: X, Y of 1..n-2, TH of 1..n-1, every DT
        ix, iy, ith, idt = np.arange(n), n + np.arange(n), 2 * n + np.arange(n), 3 * n + np.arange(L)
        self.ix, self.iy, self.ith, self.idt = ix, iy, ith, idt
        self.free = np.concatenate([ix[1:-1], iy[1:-1], ith[1:], idt])
        self.n_full = 4 * n - 1
        # slots of a twist row: X_i+1, X_i, Y_i+1, Y_i, TH_i, TH_i+1, DT_i
        vc = np.stack([ix[1:], ix[:-1], iy[1:], iy[:-1], ith[:-1], ith[1:], idt], axis=1)  # (L, 7)
        self.v_cols = np.tile(vc, (3, 1))  # (3L, 7)
        # acceleration rows per component: start (twist 0), between twists i, i+1, goal (last twist)
        ac = np.zeros((n, 16), dtype=np.int64)
        ac[0, :7] = vc[0]
        if n > 2:
            ac[1:-1, :7], ac[1:-1, 7:14] = vc[1:], vc[:-1]
            ac[1:-1, 14], ac[1:-1, 15] = idt[:-1], idt[1:]
        ac[-1, :7] = vc[-1]
        self.a_cols = np.tile(ac, (3, 1))  # (3n, 16)
        if n > 2:
            self.s_cols = np.vstack([np.stack([c[2:], c[1:-1], c[:-2]], axis=1) for c in (ix, iy, ith)])
            self.s_vals = np.repeat([[p.w_smooth] * 3, [p.w_smooth] * 3, [p.w_smooth_theta] * 3], n - 2, axis=0) \
                * np.array([1.0, -2.0, 1.0])
        pose = np.repeat(np.arange(1, n), p.n_circles)
        self.o_cols = np.stack([ix[pose], iy[pose], ith[pose]], axis=1)
        self.o_off = np.tile(self.offsets, L)

    def pack(self, band: Band) -> np.ndarray:
        return np.concatenate([band.poses[:, 0], band.poses[:, 1], band.poses[:, 2], band.dts])

    def unpack(self, full: np.ndarray) -> Band:
        n = self.n
        return Band(np.column_stack([full[:n], full[n : 2 * n], full[2 * n : 3 * n]]), full[3 * n :].copy())

    def residuals(self, full: np.ndarray, want_jac: bool = True):
        """(r, blocks): residuals and their Jacobian blocks (None without want_jac)."""
        p, n = self.p, self.n
        L = n - 1
        X, Y, TH, DT = full[:n], full[n : 2 * n], full[2 * n : 3 * n], full[3 * n :]
        b = _Rows(want_jac)

        # time optimality
        sw = math.sqrt(p.w_time)
        b.add(sw * DT, self.idt[:, None], np.full((L, 1), sw))

        # body twists between consecutive poses, in the frame of the first of the two
        dx, dy, dth = np.diff(X), np.diff(Y), np.diff(TH)
        c, s = np.cos(TH[:-1]), np.sin(TH[:-1])
        inv = 1.0 / DT
        ux, uy = c * dx + s * dy, -s * dx + c * dy
        V = np.concatenate([ux * inv, uy * inv, dth * inv])  # (3L,): vx, vy, wz
        Vv = None
        if want_jac:  # (3L, 7) derivatives in the twist slots
            Vv = np.zeros((3 * L, 7))
            Vv[:L, 0], Vv[:L, 2], Vv[:L, 4] = c * inv, s * inv, uy * inv
            Vv[L : 2 * L, 0], Vv[L : 2 * L, 2], Vv[L : 2 * L, 4] = -s * inv, c * inv, -ux * inv
            Vv[:L, 1], Vv[:L, 3] = -Vv[:L, 0], -Vv[:L, 2]
            Vv[L : 2 * L, 1], Vv[L : 2 * L, 3] = -Vv[L : 2 * L, 0], -Vv[L : 2 * L, 2]
            Vv[2 * L :, 4], Vv[2 * L :, 5] = -inv, inv
            Vv[:, 6] = -V * np.tile(inv, 3)
        b.hinge(V, self.v_lim, p.w_velocity, self.v_cols, Vv)
        b.hinge(np.minimum(V[:L], 0.0), 0.0, p.w_backward, self.v_cols[:L], None if Vv is None else Vv[:L])
        if p.w_lateral > 0:  # TEB's soft non-holonomic term: face the way the band goes
            b.add(p.w_lateral * V[L : 2 * L], self.v_cols[L : 2 * L], None if Vv is None else p.w_lateral * Vv[L : 2 * L])

        # accelerations: start (from the measured twist), between twists, goal (to rest)
        V3 = V.reshape(3, L)
        A = np.zeros((3, n))
        A[:, 0] = (V3[:, 0] - self.twist) / DT[0]
        if n > 2:
            h = 0.5 * (DT[:-1] + DT[1:])
            A[:, 1:-1] = (V3[:, 1:] - V3[:, :-1]) / h
        A[:, -1] = -V3[:, -1] / DT[-1]
        Av = None
        if want_jac:
            W = Vv.reshape(3, L, 7)
            Av = np.zeros((3, n, 16))
            Av[:, 0, :7] = W[:, 0] / DT[0]
            Av[:, 0, 6] -= A[:, 0] / DT[0]
            if n > 2:
                Av[:, 1:-1, :7] = W[:, 1:] / h[:, None]
                Av[:, 1:-1, 7:14] = -W[:, :-1] / h[:, None]
                Av[:, 1:-1, 14] = Av[:, 1:-1, 15] = -0.5 * A[:, 1:-1] / h
            Av[:, -1, :7] -= W[:, -1] / DT[-1]
            Av[:, -1, 6] -= A[:, -1] / DT[-1]
            Av = Av.reshape(3 * n, 16)
        b.hinge(A.ravel(), self.a_lim, p.w_accel, self.a_cols, Av)

        # smoothness: second differences of the poses
        if n > 2:
            sv = np.concatenate([p.w_smooth * (X[2:] - 2 * X[1:-1] + X[:-2]), p.w_smooth * (Y[2:] - 2 * Y[1:-1] + Y[:-2]),
                                 p.w_smooth_theta * (TH[2:] - 2 * TH[1:-1] + TH[:-2])])
            b.add(sv, self.s_cols, self.s_vals)

        # obstacles: circles of poses 1..n-1 against their nearest points (movers where they will be)
        if len(self.points) or len(self.movers):
            nc = len(self.offsets)
            ct, st = np.repeat(np.cos(TH[1:]), nc), np.repeat(np.sin(TH[1:]), nc)
            oo = self.o_off
            qx, qy = np.repeat(X[1:], nc) + ct * oo, np.repeat(Y[1:], nc) + st * oo
            d2 = (qx[:, None] - self.points[None, :, 0]) ** 2 + (qy[:, None] - self.points[None, :, 1]) ** 2
            moving = len(self.movers) > 0
            if moving:  # the movers where they will be at each circle's pose time, after the static points
                t = np.repeat(np.cumsum(DT), nc)  # (C,) time of each circle's pose
                ahead = self.movers[None] + t[:, None, None] * self.mover_vel[None]  # (C, M, 2)
                d2 = np.hstack([d2, (qx[:, None] - ahead[..., 0]) ** 2 + (qy[:, None] - ahead[..., 1]) ** 2])
            j = np.argmin(d2, axis=1)
            rows = np.arange(len(j))
            d = np.sqrt(d2[rows, j])
            if moving:  # each circle's nearest point, its velocity (zero if static), the dt_k its pose's time sums
                mover = j >= len(self.points)
                m = j[mover] - len(self.points)
                near = np.empty((len(j), 2))
                near[~mover] = self.points[j[~mover]]
                near[mover] = ahead[rows[mover], m]
                u = np.zeros((len(j), 2))
                u[mover] = self.mover_vel[m]
                before = np.arange(L)[None, :] < np.repeat(np.arange(1, n), nc)[:, None]  # (C, L): k < i
            else:
                near = self.points[j]
            for w, dist in ((p.w_obstacle, p.min_obstacle_dist), (p.w_inflation, p.inflation_dist)):
                short = self.radius + dist - d
                k = np.flatnonzero(short > 0)
                if len(k) == 0:
                    continue
                if not want_jac:
                    b.add(w * short[k])
                    continue
                dinv = 1.0 / np.maximum(d[k], 1e-9)
                ux_ = (qx[k] - near[k, 0]) * dinv
                uy_ = (qy[k] - near[k, 1]) * dinv
                grad = np.stack([ux_, uy_, (-ux_ * st[k] + uy_ * ct[k]) * oo[k]], axis=1)  # d|q - p*|/d(x, y, th)
                if not moving:
                    b.add(w * short[k], self.o_cols[k], -w * grad)
                    continue
                # p* = m + u t_i moves with every dt_k, k < i: d|q - p*|/d dt_k = -n . u
                g_dt = -(ux_ * u[k, 0] + uy_ * u[k, 1])[:, None] * before[k]
                cols = np.hstack([self.o_cols[k], np.broadcast_to(self.idt, (len(k), L))])
                b.add(w * short[k], cols, -w * np.hstack([grad, g_dt]))
        return b.result()


def _normal_equations(blocks: list, r: np.ndarray, colmap: np.ndarray, scale: np.ndarray,
                      m: int) -> tuple[np.ndarray, np.ndarray]:
    """H = J^T J and g = J^T r over the free columns, block by block (no BLAS)."""
    H = np.zeros(m * m)
    g = np.zeros(m)
    row = 0
    for cols, vals in blocks:
        R = len(cols)
        fc = colmap[cols]  # (R, K) free index or -1
        v = np.where(fc >= 0, vals * scale[np.maximum(fc, 0)], 0.0)
        fc = np.maximum(fc, 0)
        g += np.bincount(fc.ravel(), weights=(v * r[row : row + R, None]).ravel(), minlength=m)
        pair = (fc[:, :, None] * m + fc[:, None, :]).ravel()
        H += np.bincount(pair, weights=(v[:, :, None] * v[:, None, :]).ravel(), minlength=m * m)
        row += R
    return H.reshape(m, m), g


def optimise(problem: Problem, band: Band, iterations: int, lam: float) -> tuple[Band, float, float]:
    """Levenberg-Marquardt on the free variables, the intervals as log(dt_i).

    1/dt makes the residuals stiff in dt; in tau = log dt a step scales an interval by
    exp(delta) instead of shifting it, which keeps it positive and the steps well
    conditioned. Intervals stay in [dt_min, dt_max]. Returns (band, cost, damping).
    """
    p = problem.p
    full = problem.pack(band)
    free = problem.free
    m = len(free)
    colmap = np.full(problem.n_full, -1)
    colmap[free] = np.arange(m)
    is_dt = free >= 3 * problem.n
    dt_cols = free[is_dt]
    r, _ = problem.residuals(full, want_jac=False)
    cost = 0.5 * float(r @ r)
    for _ in range(iterations):
        r, blocks = problem.residuals(full)
        scale = np.ones(m)
        scale[is_dt] = full[dt_cols]  # d/dtau = dt d/ddt
        H, g = _normal_equations(blocks, r, colmap, scale, m)
        diag = np.diag(H) + 1e-9
        step_ok = False
        for _try in range(8):
            A = H + np.diag(lam * diag)
            try:
                delta = -linalg.cho_solve(linalg.cho_factor(A, check_finite=False), g, check_finite=False)
            except linalg.LinAlgError:
                lam *= 10
                continue
            trial = full.copy()
            trial[free[~is_dt]] += delta[~is_dt]
            trial[dt_cols] = np.clip(full[dt_cols] * np.exp(np.clip(delta[is_dt], -0.7, 0.7)), p.dt_min, p.dt_max)
            r_new, _ = problem.residuals(trial, want_jac=False)
            c_new = 0.5 * float(r_new @ r_new)
            if c_new < cost:
                full, cost = trial, c_new
                lam = max(lam / 5, 1e-6)
                step_ok = True
                break
            lam *= 10
        if not step_ok:
            break
    return problem.unpack(full), cost, lam


def near_band(band: Band, points: np.ndarray, dist: float) -> np.ndarray:
    """The points within ``dist`` [m] of some pose of the band."""
    if len(points) == 0:
        return points
    d2 = ((points[:, None, :] - band.poses[None, :, :2]) ** 2).sum(axis=-1).min(axis=1)
    return points[d2 <= dist**2]


def braking_poses(robot: RobotConfig, twist: np.ndarray, times: np.ndarray, step: float = 0.02) -> np.ndarray:
    """(K, 3) poses at ``times`` (K,) [s] of a robot that brakes from ``twist`` at the
    acceleration limits, v_k(t) = sign(v_k) max(|v_k| - a_k t, 0), integrated every
    ``step`` [s] (midpoint heading) in the body frame of now."""
    acc = np.array([robot.ax_max, robot.ay_max, robot.awz_max])
    v0 = np.asarray(twist, dtype=float)[:3]
    t_end = float(np.max(times)) if len(times) else 0.0
    grid = np.arange(0.0, t_end + step, step)
    v = np.sign(v0) * np.maximum(np.abs(v0)[None, :] - acc[None, :] * grid[:, None], 0.0)  # (G, 3)
    th = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:, 2] + v[:-1, 2]) * step)])
    mid = 0.5 * (th[1:] + th[:-1])
    vm = 0.5 * (v[1:] + v[:-1])
    dx = (vm[:, 0] * np.cos(mid) - vm[:, 1] * np.sin(mid)) * step
    dy = (vm[:, 0] * np.sin(mid) + vm[:, 1] * np.cos(mid)) * step
    pose = np.stack([np.concatenate([[0.0], np.cumsum(dx)]), np.concatenate([[0.0], np.cumsum(dy)]), th], axis=1)
    return np.stack([np.interp(times, grid, pose[:, k]) for k in range(3)], axis=1)


def band_clearance(band: Band, points: np.ndarray, half: tuple[float, float], until: float | None = None,
                   step: float = 0.1, movers: np.ndarray | None = None, mover_vel: np.ndarray | None = None) -> float:
    """Least exact footprint clearance [m] along the band (poses interpolated every ``step`` m),
    against the static ``points`` and the ``movers`` at m + u t when the band passes."""
    moving = movers is not None and len(movers) > 0
    if moving and (mover_vel is None or np.shape(mover_vel) != np.shape(movers)):
        raise ValueError(f"band_clearance: mover_vel must match movers {np.shape(movers)}, got "
                         f"{None if mover_vel is None else np.shape(mover_vel)}")
    if (len(points) == 0 and not moving) or band.n < 2:
        return math.inf
    t = np.concatenate([[0.0], np.cumsum(band.dts)])
    last = band.n - 1 if until is None else int(np.searchsorted(t, until, side="left"))
    last = int(np.clip(last, 1, band.n - 1))
    samples, times = [], []
    for i in range(last):
        a, b = band.poses[i], band.poses[i + 1]
        k = max(1, int(math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / step)))
        f = (np.arange(1, k + 1) / k)[:, None]
        samples.append(a + f * (b - a))
        times.append(t[i] + f[:, 0] * (t[i + 1] - t[i]))
    poses = np.vstack(samples)
    clear = float(footprint_clearance(poses, points, *half).min()) if len(points) else math.inf
    if moving:
        when = np.concatenate(times)
        ahead = np.stack([footprint_clearance(q, movers + mover_vel * tk, *half) for q, tk in zip(poses, when)])
        clear = min(clear, float(ahead.min()))
    return clear
