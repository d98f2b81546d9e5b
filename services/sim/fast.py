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
  and circles (distance from the circle centre to the rectangle).

World i may each have its own scenario (padded arrays); dynamic obstacles move along
their loops and are cast and collided like the static ones.
"""

from __future__ import annotations

import math

import numpy as np

from services.common import kinematics as kin
from services.common.robot import RobotConfig
from services.sim.lidar import LidarConfig, beams_body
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
        self.rejected_commands = 0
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
        self._update_dynamic()

    def set_scenario(self, i: int, scenario: Scenario) -> None:
        """Replace world i's scenario (e.g. a new random layout per episode)."""
        self.scenarios[i] = scenario
        self._build()

    def set_scenarios(self, scenarios: list[Scenario]) -> None:
        self.scenarios = list(scenarios)
        self._build()

    def _update_dynamic(self) -> None:
        """Dynamic obstacles at the current time: workers as circles, carts as boxes."""
        if not self._has_dynamic:
            self._dyn_circ = np.tile([_FAR, _FAR, 0.0], (self.n, 1, 1))
            self._dyn_box = np.tile([_FAR, _FAR, 0.0, 0.0, 0.0], (self.n, 1, 1))
            self._dyn_names: list[tuple[list[str], list[str]]] = [([], [])] * self.n
            return
        circ, box, names = [], [], []
        for i, s in enumerate(self.scenarios):
            c, b, nc, nb = [], [], [], []
            for d in s.dynamic:
                x, y, h = d.pose_at(float(self.time[i]))
                if d.type == "worker":
                    c.append([x, y, d.radius])
                    nc.append(d.name)
                else:
                    b.append([x, y, d.size[0] / 2, d.size[1] / 2, h])
                    nb.append(d.name)
            circ.append(c)
            box.append(b)
            names.append((nc, nb))
        self._dyn_circ = _pad(circ, 3, [_FAR, _FAR, 0.0])
        self._dyn_box = _pad(box, 5, [_FAR, _FAR, 0.0, 0.0, 0.0])
        self._dyn_names = names

    def dynamic_poses(self, i: int = 0) -> list[tuple[str, float, float, float]]:
        return [(d.name, *d.pose_at(float(self.time[i]))) for d in self.scenarios[i].dynamic]

    # ---- episodes ------------------------------------------------------------------
    def reset(self, idx: np.ndarray | list[int], starts: np.ndarray) -> None:
        """Put robots ``idx`` at ``starts`` (k, 3), at rest, wheels straight, time 0."""
        idx = np.asarray(idx, dtype=int)
        self.pose[idx] = np.asarray(starts, dtype=float).reshape(len(idx), 3)
        for arr in (self.twist, self.accel, self.steer, self.speed, self.drag):
            arr[idx] = 0.0
        self.time[idx] = 0.0
        self.collided[idx] = False
        if self._has_dynamic:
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
        if self._has_dynamic:
            self._update_dynamic()
        self.collided = self.collisions()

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
        a, b = self.robot.footprint_length / 2, self.robot.footprint_width / 2
        boxes = np.concatenate([self._boxes, self._dyn_box], axis=1)
        hit = _rect_boxes(self.pose, a, b, boxes).any(axis=1)
        circ = np.concatenate([self._circ, self._dyn_circ], axis=1)
        return hit | _rect_circles(self.pose, a, b, circ).any(axis=1)

    def collision_name(self, i: int) -> str | None:
        """Name of an obstacle robot i touches, or None."""
        a, b = self.robot.footprint_length / 2, self.robot.footprint_width / 2
        p = self.pose[i : i + 1]
        nb = len(self._box_names[i])
        hb = _rect_boxes(p, a, b, self._boxes[i : i + 1, :nb])[0]
        if hb.any():
            return self._box_names[i][int(np.argmax(hb))]
        nc = len(self._circ_names[i])
        hc = _rect_circles(p, a, b, self._circ[i : i + 1, :nc])[0]
        if hc.any():
            return self._circ_names[i][int(np.argmax(hc))]
        dyn_c, dyn_b = self._dyn_names[i]
        if dyn_c:
            hc = _rect_circles(p, a, b, self._dyn_circ[i : i + 1, : len(dyn_c)])[0]
            if hc.any():
                return dyn_c[int(np.argmax(hc))]
        if dyn_b:
            hb = _rect_boxes(p, a, b, self._dyn_box[i : i + 1, : len(dyn_b)])[0]
            if hb.any():
                return dyn_b[int(np.argmax(hb))]
        return None

    def state(self, i: int = 0) -> RobotState:
        x, y, yaw = self.pose[i]
        vx, vy, wz = self.twist[i]
        return RobotState(float(x), float(y), float(yaw), float(vx), float(vy), float(wz),
                          float(self.accel[i, 0]), float(self.accel[i, 1]), self.steer[i].copy(),
                          self.speed[i].copy(), self.drag[i].copy(),
                          self.collision_name(i) if self.collided[i] else None)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def _ray_segments(o: np.ndarray, d: np.ndarray, seg: np.ndarray, rmax: float) -> np.ndarray:
    """Nearest hit distance of rays (N, R) against segments (N, S) -> (N, R).

    Rays come from only two origins per robot (the LiDARs), so the terms that depend on
    the origin and the segment, w = a - o and (a - o) x e, are computed once per
    (robot, LiDAR, segment); only d x e and w x d are per beam. float32 throughout.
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
    tn = (wx * ey - wy * ex)[:, :, None, :]  # (N, L, 1, S)
    dx, dy = dd[..., 0:1], dd[..., 1:2]  # (N, L, B, 1)
    den = dx * ey[:, :, None, :] - dy * ex[:, :, None, :]  # (N, L, B, S)
    un = wx[:, :, None, :] * dy - wy[:, :, None, :] * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = tn / den
        u = un / den
    ok = (t > 0) & (u >= 0) & (u <= 1)
    hit = np.where(ok, t, np.float32(rmax)).min(axis=3)
    return hit.reshape(n, r).astype(float)


def _ray_circles(o: np.ndarray, d: np.ndarray, circ: np.ndarray, rmax: float) -> np.ndarray:
    """Nearest hit of rays (N, R) against circles (N, C: x, y, r): t = p - sqrt(r^2 - q^2)."""
    cx, cy, r = circ[:, None, :, 0], circ[:, None, :, 1], circ[:, None, :, 2]
    wx, wy = cx - o[..., 0][:, :, None], cy - o[..., 1][:, :, None]
    dx, dy = d[..., 0][:, :, None], d[..., 1][:, :, None]
    p = wx * dx + wy * dy
    q2 = wx * wx + wy * wy - p * p
    disc = r * r - q2
    with np.errstate(invalid="ignore"):
        t = p - np.sqrt(disc)
    ok = (disc >= 0) & (t > 0) & (r > 0)
    return np.where(ok, t, rmax).min(axis=2)


def _rect_boxes(pose: np.ndarray, a: float, b: float, boxes: np.ndarray) -> np.ndarray:
    """Separating-axis overlap of the robot rectangle with boxes (N, K, 5) -> (N, K)."""
    th = pose[:, 2][:, None]
    r1 = np.stack([np.cos(th), np.sin(th)], axis=-1)  # robot x axis (N, 1, 2)
    r2 = np.stack([-np.sin(th), np.cos(th)], axis=-1)
    phi = boxes[..., 4]
    b1 = np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (N, K, 2)
    b2 = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    hx, hy = boxes[..., 2], boxes[..., 3]
    dist = boxes[..., :2] - pose[:, None, :2]
    sep = np.zeros(boxes.shape[:2], dtype=bool)
    for u in (np.broadcast_to(r1, b1.shape), np.broadcast_to(r2, b1.shape), b1, b2):
        dot = lambda v: np.abs(np.sum(u * v, axis=-1))  # noqa: E731
        proj_robot = a * dot(np.broadcast_to(r1, b1.shape)) + b * dot(np.broadcast_to(r2, b1.shape))
        proj_box = hx * dot(b1) + hy * dot(b2)
        sep |= dot(dist) > proj_robot + proj_box
    return ~sep & (hx > 0)


def _rect_circles(pose: np.ndarray, a: float, b: float, circ: np.ndarray) -> np.ndarray:
    """Overlap of the robot rectangle with circles (N, K, 3) -> (N, K)."""
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    dx, dy = circ[..., 0] - pose[:, 0:1], circ[..., 1] - pose[:, 1:2]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    gap = np.hypot(np.maximum(np.abs(lx) - a, 0), np.maximum(np.abs(ly) - b, 0))
    return (gap < circ[..., 2]) & (circ[..., 2] > 0)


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
