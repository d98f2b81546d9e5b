"""Fast vectorised 2-D backend: many robots/worlds at once in numpy, for training.

The same world as :mod:`services.sim.world` (pybullet) without rigid-body dynamics:

- **Wheels**: steering angles slew towards their targets at the steering rate,
  rim speeds towards theirs at ``wheel_accel`` [m/s^2] (a motor torque limit;
  default the robot's ax_max).
- **Body**: the least-squares rigid twist of the actual wheel state,
  t = J(d) s (:func:`services.common.kinematics.forward`); any part no rigid twist
  explains is drag (wheels scrubbing), reported per wheel, averaged over the substeps.
- **Pose**: xdot = vx cos th - vy sin th, ydot = vx sin th + vy cos th, thdot = wz,
  integrated with ``substeps`` midpoint steps per control step.
- **IMU**: body-frame acceleration a = dv/dt + w x v, i.e.
  ax = dvx/dt - wz vy, ay = dvy/dt + wz vx; yaw rate wz.
- **LiDAR**: the same beams as the pybullet backend (:mod:`services.sim.lidar`),
  cast analytically against segments (box and wall outlines) and circles:
  for a ray o + t d and segment a + u e, t = ((a - o) x e) / (d x e),
  u = ((a - o) x d) / (d x e), hit when t > 0 and 0 <= u <= 1.
- **Collision**: the footprint rectangle against boxes (separating axis test)
  and circles (distance from the circle centre to the rectangle)
  (:mod:`services.sim.geometry`); each says whether it was the robot's doing or the
  other body's (:func:`services.sim.movers.struck`).

World i may each have its own scenario (padded arrays); workers and carts
(:mod:`services.sim.movers`) see the robot at the start of each step, move, and are
cast and collided like the static ones.
"""

from __future__ import annotations

import math

import numpy as np

from services.common import kinematics as kin
from services.common.robot import RobotConfig
from services.sim import geometry as geo
from services.sim.lidar import LidarConfig, beams_body
from services.sim.movers import Movers, struck
from services.sim.scenario import Box, Scenario
from services.sim.state import RobotState

_FAR = 1e6


def _box_row(b: Box) -> list[float]:
    return [b.center[0], b.center[1], b.size[0] / 2, b.size[1] / 2, b.yaw]


def _box_segments(boxes: np.ndarray) -> np.ndarray:
    """Boxes (..., 5: cx, cy, hx, hy, yaw) -> outline segments (..., 4, 4: x0, y0, x1, y1)."""
    cx, cy, hx, hy, yaw = np.moveaxis(boxes, -1, 0)
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.stack([hx, -hx, -hx, hx], axis=-1)
    ly = np.stack([hy, hy, -hy, -hy], axis=-1)
    px = cx[..., None] + lx * c[..., None] - ly * s[..., None]
    py = cy[..., None] + lx * s[..., None] + ly * c[..., None]
    p = np.stack([px, py], axis=-1)
    return np.concatenate([p, np.roll(p, -1, axis=-2)], axis=-1)


def _pad(rows: list[list[list[float]]], width: int, fill: list[float]) -> np.ndarray:
    n = max(1, max((len(r) for r in rows), default=1))
    out = np.tile(np.asarray(fill, dtype=float), (len(rows), n, 1))
    for i, r in enumerate(rows):
        if r:
            out[i, : len(r)] = r
    return out


class FastWorld:
    """N independent 2-D worlds with one robot each, stepped together."""

    def __init__(self, robot: RobotConfig, scenarios: Scenario | list[Scenario], n: int | None = None,
                 lidar: LidarConfig = LidarConfig(), seed: int | None = None, imu_noise: float = 0.02,
                 wheel_accel: float | None = None, substeps: int = 2):
        self.robot = robot
        self.lidar = lidar
        if isinstance(scenarios, Scenario):
            scenarios = [scenarios] * (n or 1)
        self.scenarios = list(scenarios)
        self.n = len(self.scenarios)
        self.rng = np.random.default_rng(seed)
        self.imu_noise = imu_noise
        self.wheel_accel = robot.ax_max if wheel_accel is None else wheel_accel  # [m/s^2] rim
        self.substeps = substeps
        self._origins, self._dirs = beams_body(robot, lidar)
        self.pose = np.zeros((self.n, 3))
        self.twist = np.zeros((self.n, 3))
        self.accel = np.zeros((self.n, 2))
        self.steer = np.zeros((self.n, 4))
        self.speed = np.zeros((self.n, 4))
        self.drag = np.zeros((self.n, 4))
        self.time = np.zeros(self.n)
        self.collided = np.zeros(self.n, dtype=bool)
        self._seen = self.pose.copy()  # poses at the start of the last step
        self.struck = np.zeros(self.n, dtype=bool)  # ... by a mover (not the robot's doing)
        self.rejected_commands = 0
        self.movers: Movers | None = None
        self._build()

    # ---- geometry ------------------------------------------------------------------
    def _build(self) -> None:
        """Pad every world's static geometry into (N, K, .) arrays."""
        boxes = [[_box_row(b) for b in s.boxes()] for s in self.scenarios]
        self._boxes = _pad(boxes, 5, [_FAR, _FAR, 0.0, 0.0, 0.0])
        self._box_names = [[b.name for b in s.boxes()] for s in self.scenarios]
        self._seg = _box_segments(self._boxes).reshape(self.n, -1, 4)
        circ = [[[*c.center, c.radius] for c in s.cylinders()] for s in self.scenarios]
        self._circ = _pad(circ, 3, [_FAR, _FAR, 0.0])
        self._circ_names = [[c.name for c in s.cylinders()] for s in self.scenarios]
        self._has_dynamic = any(s.dynamic for s in self.scenarios)
        old, self.movers = self.movers, None
        if self._has_dynamic:
            self.movers = Movers([s.dynamic for s in self.scenarios], [s.movers for s in self.scenarios],
                                 self._half_footprint(), self._seg, self._circ)
            if old is not None:
                self.movers.keep_state(old, [i for i in range(self.n) if old.dynamic[i] == self.movers.dynamic[i]])
        self._update_dynamic()

    def set_scenario(self, i: int, scenario: Scenario) -> None:
        """Replace world i's scenario (e.g. a new random layout per episode); reset it after."""
        self.scenarios[i] = scenario
        self._build()

    def set_scenarios(self, scenarios: list[Scenario]) -> None:
        self.scenarios = list(scenarios)
        self._build()

    def _half_footprint(self) -> tuple[float, float]:
        return self.robot.footprint_length / 2, self.robot.footprint_width / 2

    def _update_dynamic(self) -> None:
        """The movers now: workers as circles (N, M, 3), carts as boxes (N, M, 5), far away
        where a world has fewer."""
        m = self.movers
        if m is None:
            self._dyn_circ = np.tile([_FAR, _FAR, 0.0], (self.n, 1, 1))
            self._dyn_box = np.tile([_FAR, _FAR, 0.0, 0.0, 0.0], (self.n, 1, 1))
            return
        circ = np.concatenate([m.pos, m.radius[..., None]], axis=-1)
        box = np.concatenate([m.pos, m.half, m.heading[..., None]], axis=-1)
        self._dyn_circ = np.where((m.valid & m.worker)[..., None], circ, [_FAR, _FAR, 0.0])
        self._dyn_box = np.where((m.valid & ~m.worker)[..., None], box, [_FAR, _FAR, 0.0, 0.0, 0.0])

    def movers_state(self, k: int = 4) -> np.ndarray:
        """The k nearest movers of each robot, (N, k, 5): position and velocity relative to the
        robot in its body frame, R(-th) (p_m - p), R(-th) (v_m - v), and 1 where a mover is
        (0 rows pad). What a driver needs to avoid them: privileged (no sensor gives it),
        for a critic that trains with it."""
        out = np.zeros((self.n, k, 5))
        m = self.movers
        if m is None:
            return out
        c, s = np.cos(self.pose[:, 2])[:, None], np.sin(self.pose[:, 2])[:, None]
        v_w = np.stack([self.twist[:, 0] * c[:, 0] - self.twist[:, 1] * s[:, 0],
                        self.twist[:, 0] * s[:, 0] + self.twist[:, 1] * c[:, 0]], axis=-1)
        d = m.pos - self.pose[:, None, :2]
        dv = m.vel - v_w[:, None, :]
        dist = np.where(m.valid, np.hypot(d[..., 0], d[..., 1]), np.inf)
        order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        take = lambda a: np.take_along_axis(a, order[..., None], axis=1)  # noqa: E731
        d, dv, present = take(d), take(dv), np.take_along_axis(m.valid, order, axis=1)
        rel = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                        c * dv[..., 0] + s * dv[..., 1], -s * dv[..., 0] + c * dv[..., 1]], axis=-1)
        j = order.shape[1]
        out[:, :j, :4] = np.where(present[..., None], rel, 0.0)
        out[:, :j, 4] = present
        return out

    def dynamic_poses(self, i: int = 0) -> list[tuple[str, float, float, float]]:
        """(name, x [m], y [m], heading [rad]) of world i's movers now."""
        if self.movers is None:
            return []
        return [(name, *map(float, p)) for name, p in zip(self.movers.names[i], self.movers.poses(i))]

    # ---- episodes ------------------------------------------------------------------
    def reset(self, idx: np.ndarray | list[int], starts: np.ndarray) -> None:
        """Put robots ``idx`` at ``starts`` (k, 3), at rest, wheels straight, time 0."""
        idx = np.asarray(idx, dtype=int)
        self.pose[idx] = np.asarray(starts, dtype=float).reshape(len(idx), 3)
        for arr in (self.twist, self.accel, self.steer, self.speed, self.drag):
            arr[idx] = 0.0
        self.time[idx] = 0.0
        self.collided[idx] = False
        self.struck[idx] = False
        if self.movers is not None:
            self.movers.reset(idx)
            self._update_dynamic()

    # ---- stepping ------------------------------------------------------------------
    def step(self, steer_cmd: np.ndarray, speed_cmd: np.ndarray, dt: float = 0.1) -> None:
        """Advance every world by one control period with wheel commands (N, 4)."""
        steer_cmd = np.asarray(steer_cmd, dtype=float).reshape(self.n, 4)
        speed_cmd = np.asarray(speed_cmd, dtype=float).reshape(self.n, 4)
        bad = ~(np.isfinite(steer_cmd).all(axis=1) & np.isfinite(speed_cmd).all(axis=1))
        if bad.any():  # never act on NaN/inf: keep angles, stop the wheels
            self.rejected_commands += int(bad.sum())
            steer_cmd = np.where(bad[:, None], self.steer, steer_cmd)
            speed_cmd = np.where(bad[:, None], 0.0, speed_cmd)
        lim = self.robot.steer_range
        steer_cmd = np.clip(steer_cmd, -lim, lim)
        speed_cmd = np.clip(speed_cmd, -self.robot.wheel_speed_max, self.robot.wheel_speed_max)
        h = dt / self.substeps
        v0 = self.twist.copy()
        seen = self._seen = self.pose.copy()  # what the movers see this step
        drag = np.zeros_like(self.drag)
        for _ in range(self.substeps):
            ds = self.robot.steer_rate * h
            self.steer += np.clip(steer_cmd - self.steer, -ds, ds)
            dv = self.wheel_accel * h
            self.speed += np.clip(speed_cmd - self.speed, -dv, dv)
            new = kin.forward(self.robot, self.steer, self.speed)
            mid = 0.5 * (self.twist + new)
            th = self.pose[:, 2] + 0.5 * h * mid[:, 2]
            c, s = np.cos(th), np.sin(th)
            self.pose[:, 0] += h * (mid[:, 0] * c - mid[:, 1] * s)
            self.pose[:, 1] += h * (mid[:, 0] * s + mid[:, 1] * c)
            self.pose[:, 2] = kin.wrap_angle(self.pose[:, 2] + h * mid[:, 2])
            self.twist = new
            drag += kin.drag(self.robot, self.steer, self.speed) / self.substeps
        dvx, dvy = (self.twist[:, 0] - v0[:, 0]) / dt, (self.twist[:, 1] - v0[:, 1]) / dt
        w = self.twist[:, 2]
        self.accel = np.stack([dvx - w * self.twist[:, 1], dvy + w * self.twist[:, 0]], axis=1)
        self.drag = drag  # averaged over the substeps: a wheel re-steering while it rolls scrubs mid-step
        self.time += dt
        if self.movers is not None:
            self.movers.step(dt, seen[:, None, :])
            self._update_dynamic()
        self.collided = self.collisions()
        self.struck[:] = False
        for i in np.flatnonzero(self.collided):
            self.struck[i] = self._struck(i)

    # ---- sensing -------------------------------------------------------------------
    def _world_beams(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.pose[:, 2])[:, None], np.sin(self.pose[:, 2])[:, None]
        ox, oy = self._origins[:, 0], self._origins[:, 1]
        dx, dy = self._dirs[:, 0], self._dirs[:, 1]
        o = np.stack([self.pose[:, 0:1] + c * ox - s * oy, self.pose[:, 1:2] + s * ox + c * oy], axis=-1)
        d = np.stack([c * dx - s * dy, s * dx + c * dy], axis=-1)
        return o, d  # (N, R, 2) each

    def scan_ranges(self, noise: bool = True) -> np.ndarray:
        """Range of every beam (N, 2B) [m]; ``max_range`` where nothing is hit."""
        o, d = self._world_beams()
        rmax = self.lidar.max_range
        best = np.full(o.shape[:2], rmax)
        seg = self._seg
        if self._has_dynamic:
            seg = np.concatenate([seg, _box_segments(self._dyn_box).reshape(self.n, -1, 4)], axis=1)
        best = np.minimum(best, _ray_segments(o, d, seg, rmax))
        circ = np.concatenate([self._circ, self._dyn_circ], axis=1)
        best = np.minimum(best, _ray_circles(o, d, circ, rmax))
        if noise and self.lidar.noise_std > 0:
            hit = best < rmax
            best = np.where(hit, best + self.rng.normal(0.0, self.lidar.noise_std, best.shape), best)
        return np.clip(best, 0.0, rmax)

    def imu(self) -> np.ndarray:
        """(N, 3) body ax, ay [m/s^2], yaw rate [rad/s], with Gaussian noise."""
        out = np.concatenate([self.accel, self.twist[:, 2:3]], axis=1)
        if self.imu_noise > 0:
            out = out + self.rng.normal(0.0, self.imu_noise, out.shape)
        return out

    def collisions(self) -> np.ndarray:
        """(N,) True where the footprint overlaps a box or a circle."""
        a, b = self._half_footprint()
        boxes = np.concatenate([self._boxes, self._dyn_box], axis=1)
        hit = geo.rects_overlap(geo.robot_boxes(self.pose, a, b)[:, None], boxes).any(axis=1)
        circ = np.concatenate([self._circ, self._dyn_circ], axis=1)
        return hit | geo.rect_circles_overlap(self.pose, a, b, circ).any(axis=1)

    def _touching(self, i: int) -> tuple[str, int | None] | None:
        """(name, mover index or None) of an obstacle robot i touches, or None."""
        a, b = self._half_footprint()
        p = self.pose[i : i + 1]
        nb = len(self._box_names[i])
        hb = geo.rects_overlap(geo.robot_boxes(p, a, b)[:, None], self._boxes[i : i + 1, :nb])[0]
        if hb.any():
            return self._box_names[i][int(np.argmax(hb))], None
        nc = len(self._circ_names[i])
        hc = geo.rect_circles_overlap(p, a, b, self._circ[i : i + 1, :nc])[0]
        if hc.any():
            return self._circ_names[i][int(np.argmax(hc))], None
        if self.movers is not None:
            hm = geo.rect_circles_overlap(p, a, b, self._dyn_circ[i : i + 1])[0] | \
                geo.rects_overlap(geo.robot_boxes(p, a, b)[:, None], self._dyn_box[i : i + 1])[0]
            if hm.any():
                j = int(np.argmax(hm))
                return self.movers.names[i][j], j
        return None

    def collision_name(self, i: int) -> str | None:
        """Name of an obstacle robot i touches, or None."""
        hit = self._touching(i)
        return hit[0] if hit else None

    def _struck(self, i: int) -> bool:
        """Whether robot i's collision was a mover closing on it (a static one: never).

        Judged where both were at the start of the step: a whole step's overlap (a cart at
        3 m/s goes 0.3 m) no longer says from which side it came."""
        hit = self._touching(i)
        if hit is None or hit[1] is None:
            return False
        j = hit[1]
        kind, shape = self.movers.shape(i, j)
        shape[:2] = self.movers.prev[i, j]
        yaw = self._seen[i, 2]
        vx, vy, wz = self.twist[i]
        c, s = math.cos(yaw), math.sin(yaw)
        return struck(self._seen[i], (vx * c - vy * s, vx * s + vy * c, wz), self._half_footprint(), kind, shape,
                      self.movers.vel[i, j])

    def state(self, i: int = 0) -> RobotState:
        x, y, yaw = self.pose[i]
        vx, vy, wz = self.twist[i]
        return RobotState(float(x), float(y), float(yaw), float(vx), float(vy), float(wz),
                          float(self.accel[i, 0]), float(self.accel[i, 1]), self.steer[i].copy(),
                          self.speed[i].copy(), self.drag[i].copy(),
                          self.collision_name(i) if self.collided[i] else None, bool(self.struck[i]))


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _ray_segments(o: np.ndarray, d: np.ndarray, seg: np.ndarray, rmax: float) -> np.ndarray:
    """Nearest hit distance of rays (N, R) against box outlines (N, S = 4 K) -> (N, R).

    Rays come from only two origins per robot (the LiDARs), so the terms that depend on
    the origin and the segment, w = a - o and (a - o) x e, are computed once per
    (robot, LiDAR, segment); only d x e and w x d are per beam. float32 throughout.

    Back faces are culled: the outlines run counter-clockwise, so an edge faces a LiDAR
    at o when (a - o) x e < 0, and a ray meets a box's front edge before its back one.
    Only where o is inside a box (every edge faces away) are its edges all kept. Each
    LiDAR then casts against its own facing edges (about half), the same hits.
    """
    n, r = o.shape[:2]
    n_l = 2
    b = r // n_l
    o2 = o.reshape(n, n_l, b, 2)[:, :, 0].astype(np.float32)  # (N, L, 2): one origin per LiDAR
    dd = d.reshape(n, n_l, b, 2).astype(np.float32)
    sg = seg.astype(np.float32)
    ax, ay = sg[:, None, :, 0], sg[:, None, :, 1]  # (N, 1, S)
    ex, ey = sg[:, None, :, 2] - ax, sg[:, None, :, 3] - ay
    wx, wy = ax - o2[..., 0:1], ay - o2[..., 1:2]  # (N, L, S)
    tn = wx * ey - wy * ex  # (N, L, S)
    inside = (tn > 0).reshape(n, n_l, -1, 4).all(axis=3)  # (N, L, K): the LiDAR is inside box k
    keep = (tn < 0) | np.repeat(inside, 4, axis=2)
    k = max(int(keep.sum(axis=2).max()), 1)
    idx = np.argsort(~keep, axis=2, kind="stable")[..., :k]  # each LiDAR's kept edges first
    pick = lambda v: np.take_along_axis(np.broadcast_to(v, tn.shape), idx, axis=2)  # noqa: E731
    tn, ex, ey, wx, wy, kept = pick(tn), pick(ex), pick(ey), pick(wx), pick(wy), pick(keep)
    dx, dy = dd[..., 0:1], dd[..., 1:2]  # (N, L, B, 1)
    den = dx * ey[:, :, None, :] - dy * ex[:, :, None, :]  # (N, L, B, K')
    un = wx[:, :, None, :] * dy - wy[:, :, None, :] * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = tn[:, :, None, :] / den
        u = un / den
    ok = (t > 0) & (u >= 0) & (u <= 1) & kept[:, :, None, :]
    hit = np.where(ok, t, np.float32(rmax)).min(axis=3)
    return hit.reshape(n, r).astype(float)


def _ray_circles(o: np.ndarray, d: np.ndarray, circ: np.ndarray, rmax: float) -> np.ndarray:
    """Nearest hit of rays (N, R) against circles (N, C: x, y, r): t = p - sqrt(r^2 - q^2),
    with w = c - o, p = w . d, q^2 = |w|^2 - p^2.

    Circle rows are padded (r = 0) to the busiest floor's count, and most floors hold none
    or a few: only the real (robot, circle) pairs are cast, each against its robot's R
    rays, and the per-robot minimum is one ``minimum.reduceat`` over pairs sorted by robot.
    """
    n, r = o.shape[:2]
    out = np.full((n, r), float(rmax))
    env, k = np.nonzero(circ[..., 2] > 0)  # row-major: sorted by robot
    if len(env) == 0:
        return out
    c = circ[env, k]  # (P, 3)
    oo, dd = o[env], d[env]  # (P, R, 2)
    wx, wy = c[:, 0:1] - oo[..., 0], c[:, 1:2] - oo[..., 1]
    p = wx * dd[..., 0] + wy * dd[..., 1]
    disc = c[:, 2:3] * c[:, 2:3] - (wx * wx + wy * wy - p * p)
    with np.errstate(invalid="ignore"):
        t = p - np.sqrt(disc)
    t = np.where((disc >= 0) & (t > 0), t, rmax)
    starts = np.flatnonzero(np.r_[True, env[1:] != env[:-1]])
    out[env[starts]] = np.minimum.reduceat(t, starts, axis=0)
    return out


class FastSingle:
    """One fast world behind the single-robot interface of the pybullet backend."""

    def __init__(self, robot: RobotConfig, scenario: Scenario, lidar: LidarConfig = LidarConfig(),
                 seed: int | None = None, imu_noise: float = 0.02, **kw):
        self.world = FastWorld(robot, [scenario], lidar=lidar, seed=seed, imu_noise=imu_noise, **kw)
        self.robot, self.lidar, self.scenario = robot, lidar, scenario

    @property
    def time(self) -> float:
        return float(self.world.time[0])

    @property
    def rejected_commands(self) -> int:
        return self.world.rejected_commands

    def reset(self, start: tuple[float, float, float]) -> RobotState:
        self.world.reset([0], np.asarray(start, dtype=float)[None])
        return self.world.state(0)

    def step(self, steer: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> RobotState:
        self.world.step(np.asarray(steer)[None], np.asarray(speed)[None], dt)
        return self.world.state(0)

    def scan_ranges(self) -> np.ndarray:
        return self.world.scan_ranges()[0]

    def imu(self) -> np.ndarray:
        return self.world.imu()[0]

    def dynamic_poses(self) -> list[tuple[str, float, float, float]]:
        return self.world.dynamic_poses(0)

    def close(self) -> None:
        pass

    def __enter__(self) -> "FastSingle":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pose_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Planar distance between two poses [m] (for parity tests)."""
    return math.hypot(float(a[0] - b[0]), float(a[1] - b[1]))
