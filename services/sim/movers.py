"""Workers and carts that see the robot: a social-force walker and an AGV with protective fields.

A scenario's movers follow closed waypoint loops (:class:`~services.sim.scenario.Dynamic`).
``blind`` movers are where the loop says at time t (:meth:`Dynamic.pose_at`), whatever
stands there: the stress setting. ``reactive`` movers (the default) behave as people and
AGVs in a factory do:

**Workers**: the social force model (D. Helbing and P. Molnar, "Social force model for
pedestrian dynamics", Phys. Rev. E 51, 1995). A worker at p with velocity v heads for its
next waypoint along e at its desired speed v0:

    dv/dt = (v0 e' - v) / tau + sum_robots f_r + sum_walls f_w
    f_r = A exp((d_p - g_r) / B) w(phi) n_r,       w(phi) = lambda + (1 - lambda) (1 + cos phi) / 2
    f_w = A_w exp((d_w - g_w) / B_w) n_w
    e' ~ e + k_side sum_robots max(cos phi, 0) exp((d_p - g_r) / B_d) s e_perp,   cos phi = -n_r . e

g_r is the gap from the worker's body to the robot's footprint, n_r the unit normal from
the footprint to the worker, d_p the personal distance it keeps; w weighs a robot ahead
over one behind (lambda < 1). A robot ahead also turns the desired direction e' aside,
along e_perp, e turned to the side s away from the robot's centre (to the right when
head-on): it walks around a robot standing in its way, or waits where there is no
room (the forces balance about d_p + B ln(A / (v0 / tau)) from the robot). Two hard rules keep the model honest: a
worker never moves closer than ``min_gap`` to a robot (the part of its step towards one
is dropped), and never into a static obstacle (the step stops at ``min_gap``).

**Carts**: an AGV on its loop with a safety laser scanner's protective fields (ISO
3691-4): ahead of its front face, as wide as the cart plus ``side_margin``, a stop field
of the length it needs to stop from its speed v (at least the creep speed
v_c = creep v0),

    L_stop(v) = v t_r + v^2 / (2 a_b) + margin,   v = max(v, v_c)

and a warning field ``warning`` metres longer. A robot in the stop field brakes the cart
at a_b to rest; in the warning field it slows to v_c; clear, it accelerates back at a_a.
The cart never leaves its path: arc length s advances by v dt.

Both are deterministic: the same scenario and robot motion give the same paths, step
for step, in either backend. The state layout, per mover m of world i:
p [x(m), y(m)], v [vx(m/s), vy(m/s)], heading (rad); workers a target waypoint k,
carts an arc length s (m) and a speed (m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from services.sim import geometry as geo

MODES = ("reactive", "blind")
_FAR = 1e6


@dataclass(frozen=True)
class WorkerParams:
    personal: float = 0.6  # [m] d_p, the gap a worker keeps from a robot's footprint
    tau: float = 0.5  # [s] relaxation time towards the desired velocity
    strength: float = 2.0  # [m/s^2] A, the robot's repulsion at the personal distance
    range: float = 0.3  # [m] B, how fast the repulsion falls off
    anisotropy: float = 0.3  # [-] lambda: weight of a robot behind the worker (1 ahead)
    sidestep: float = 1.5  # [-] k_side, how far a robot ahead turns the desired direction aside
    detour_range: float = 1.0  # [m] B_d, how early (beyond d_p) a worker starts its detour
    wall_strength: float = 3.0  # [m/s^2] A_w
    wall_range: float = 0.1  # [m] B_w
    wall_distance: float = 0.15  # [m] d_w
    min_gap: float = 0.1  # [m] never closer to a robot or a wall than this
    max_speed: float = 1.3  # [-] |v| at most this many times v0
    reach: float = 0.4  # [m] a waypoint this close is reached
    substeps: int = 2  # [-] integration steps per period


@dataclass(frozen=True)
class CartParams:
    brake: float = 0.8  # [m/s^2] a_b, protective stop deceleration
    accel: float = 0.4  # [m/s^2] a_a, back to speed once clear
    reaction: float = 0.3  # [s] t_r, scanner + controller delay (above one 0.1 s period)
    margin: float = 0.3  # [m] the stop field beyond the braking distance
    warning: float = 1.5  # [m] the warning field beyond the stop field
    side_margin: float = 0.15  # [m] each field this much wider than the cart on each side
    creep: float = 0.3  # [-] v_c / v0, the speed in the warning field


@dataclass(frozen=True)
class MoverSettings:
    """``movers:`` of a scenario: ``reactive`` (default) or ``blind``, or a mapping
    ``{mode: reactive, worker: {personal: 0.8}, cart: {brake: 1.0}}``."""

    mode: str = "reactive"
    worker: WorkerParams = field(default_factory=WorkerParams)
    cart: CartParams = field(default_factory=CartParams)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"movers mode must be one of {', '.join(MODES)}, got {self.mode!r}")

    @classmethod
    def parse(cls, raw: object, where: str = "movers") -> "MoverSettings":
        """From the scenario's ``movers:`` value; ValueError names the bad field."""
        if raw is None:
            return cls()
        if isinstance(raw, str):
            return cls(raw)
        if not isinstance(raw, dict):
            raise ValueError(f"{where}: must be reactive, blind or a mapping, got {raw!r}")
        unknown = set(raw) - {"mode", "worker", "cart"}
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {', '.join(sorted(unknown))} (mode, worker, cart)")
        return cls(str(raw.get("mode", "reactive")), _params(WorkerParams, raw.get("worker"), f"{where}.worker"),
                   _params(CartParams, raw.get("cart"), f"{where}.cart"))

    def to_dict(self) -> dict:
        out: dict = {"mode": self.mode}
        for name, default in (("worker", WorkerParams()), ("cart", CartParams())):
            diff = {f.name: getattr(getattr(self, name), f.name) for f in fields(default)
                    if getattr(getattr(self, name), f.name) != getattr(default, f.name)}
            if diff:
                out[name] = diff
        return out


def _params(cls, raw: object, where: str):
    if raw is None:
        return cls()
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: must be a mapping, got {raw!r}")
    known = {f.name: f for f in fields(cls)}
    out = {}
    for k, v in raw.items():
        if k not in known:
            raise ValueError(f"{where}.{k}: unknown (known: {', '.join(known)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{where}.{k}: must be a finite number >= 0, got {v!r}")
        out[k] = int(v) if known[k].type in (int, "int") else float(v)
    p = cls(**out)
    if isinstance(p, WorkerParams) and (p.tau <= 0 or p.range <= 0 or p.wall_range <= 0 or p.substeps < 1):
        raise ValueError(f"{where}: tau, range, wall_range must be > 0 and substeps >= 1")
    if isinstance(p, CartParams) and (p.brake <= 0 or p.accel <= 0):
        raise ValueError(f"{where}: brake and accel must be > 0")
    return p


# ---- the worlds' movers, padded --------------------------------------------------------
def _pad(rows: list[list], shape: tuple[int, ...], fill: float, dtype=float) -> np.ndarray:
    """Rows of per-world lists -> (N, max length, *shape) filled with ``fill``."""
    m = max((len(r) for r in rows), default=0)
    out = np.full((len(rows), m, *shape), fill, dtype=dtype)
    for i, r in enumerate(rows):
        if r:
            out[i, : len(r)] = r
    return out


class Movers:
    """The movers of N worlds, stepped together with the robots' footprints in view.

    World i has ``dynamic[i]`` (the scenario's :class:`~services.sim.scenario.Dynamic`
    entries) moving by ``settings[i]``, static outlines ``segments`` (N, S, 4) and circles
    ``circles`` (N, C, 3) (padded far away: what a worker keeps clear of); the robots have
    half length and half width ``footprint`` [m]. Arrays are (N, M, ...), M the most movers
    of any world; ``valid`` marks the real ones. Reactive worlds share one parameter set.
    """

    def __init__(self, dynamic: Sequence[Sequence], settings: Sequence[MoverSettings], footprint: tuple[float, float],
                 segments: np.ndarray, circles: np.ndarray):
        self.dynamic = [list(d) for d in dynamic]
        self.n = len(self.dynamic)
        reactive = {(s.worker, s.cart) for s in settings if s.mode == "reactive"}
        if len(reactive) > 1:
            raise ValueError("worlds stepped together must share their reactive movers' parameters")
        self.worker_params, self.cart_params = reactive.pop() if reactive else (WorkerParams(), CartParams())
        self.blind = np.array([s.mode == "blind" for s in settings], dtype=bool)
        self.a, self.b = footprint
        self.names = [[d.name for d in ds] for ds in self.dynamic]
        self.valid = _pad([[True] * len(ds) for ds in self.dynamic], (), False, bool)
        self.worker = _pad([[d.type == "worker" for d in ds] for ds in self.dynamic], (), False, bool)
        self.radius = _pad([[d.radius for d in ds] for ds in self.dynamic], (), 0.0)
        self.half = _pad([[(d.size[0] / 2, d.size[1] / 2) for d in ds] for ds in self.dynamic], (2,), 0.0)
        self.v0 = _pad([[d.speed for d in ds] for ds in self.dynamic], (), 0.0)
        w = max((len(d.waypoints) for ds in self.dynamic for d in ds), default=1)
        self.count = _pad([[len(d.waypoints) for d in ds] for ds in self.dynamic], (), 1, int)
        self.wp = _pad([[list(d.waypoints) + [d.waypoints[0]] * (w - len(d.waypoints)) for d in ds]
                        for ds in self.dynamic], (w, 2), 0.0)
        nxt = np.take_along_axis(self.wp, ((np.arange(w)[None, None] + 1) % self.count[..., None])[..., None], axis=2)
        self.seg = nxt - self.wp  # (N, M, W, 2): segment k from waypoint k to k + 1 (mod count)
        lens = np.where(np.arange(w)[None, None] < self.count[..., None], np.hypot(*np.moveaxis(self.seg, -1, 0)), 0)
        self.ends = np.where(np.arange(w)[None, None] < self.count[..., None], np.cumsum(lens, axis=2), np.inf)
        self.total = lens.sum(axis=2)
        self.segments = np.asarray(segments, dtype=float).reshape(self.n, -1, 4)
        self.circles = np.asarray(circles, dtype=float).reshape(self.n, -1, 3)
        m = self.valid.shape[1]
        self.time = np.zeros(self.n)
        self.s = np.zeros((self.n, m))  # [m] carts' arc length along the loop
        self.speed = self.v0.copy()  # [m/s] carts' speed along the path
        self.pos, self.heading = np.zeros((self.n, m, 2)), np.zeros((self.n, m))
        self.vel, self.prev = np.zeros((self.n, m, 2)), np.zeros((self.n, m, 2))
        self.target = np.zeros((self.n, m), dtype=int)  # workers' next waypoint
        self.cart_state = np.zeros((self.n, m), dtype=int)  # 0 clear, 1 warning field, 2 stop field
        self.reset(np.arange(self.n))

    def reset(self, idx: np.ndarray) -> None:
        """Worlds ``idx``: every mover at the start of its loop, at its speed, time 0."""
        idx = np.asarray(idx, dtype=int)
        self.time[idx] = 0.0
        self.s[idx] = 0.0
        self.speed[idx] = self.v0[idx]
        pos, heading = self._at(self.s[idx], idx)
        self.pos[idx], self.heading[idx], self.prev[idx] = pos, heading, pos
        self.vel[idx] = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * self.v0[idx][..., None]
        self.target[idx] = np.where(self.count[idx] > 1, 1, 0)
        self.cart_state[idx] = 0

    def keep_state(self, old: "Movers", worlds: list[int]) -> None:
        """Carry on worlds ``worlds`` from ``old`` (same movers there): a rebuild for another
        world's new scenario must not restart these."""
        for i in worlds:
            m = len(self.dynamic[i])
            self.time[i] = old.time[i]
            for name in ("s", "speed", "pos", "heading", "vel", "prev", "target", "cart_state"):
                getattr(self, name)[i, :m] = getattr(old, name)[i, :m]

    def _at(self, s: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, M, 2) positions and (K, M) headings of worlds ``idx`` at arc lengths s (K, M)."""
        i = np.minimum((self.ends[idx] <= s[..., None]).sum(axis=-1), self.count[idx] - 1)[..., None]
        seg = np.take_along_axis(self.seg[idx], i[..., None], axis=2)[:, :, 0]
        start = np.take_along_axis(self.wp[idx], i[..., None], axis=2)[:, :, 0]
        end = np.take_along_axis(self.ends[idx], i, axis=2)[..., 0]
        seg_len = np.hypot(seg[..., 0], seg[..., 1])
        f = (s - (end - seg_len)) / np.maximum(seg_len, 1e-9)
        return start + seg * f[..., None], np.arctan2(seg[..., 1], seg[..., 0])

    # ---- stepping ----------------------------------------------------------------------
    def step(self, dt: float, robots: np.ndarray) -> None:
        """Advance every world by ``dt`` [s] with its robots at poses ``robots`` (N, R, 3)."""
        self.prev = self.pos.copy()
        self.time += dt
        if not self.valid.any():
            return
        robots = np.asarray(robots, dtype=float).reshape(self.n, -1, 3)
        for i in np.flatnonzero(self.blind):  # exactly the loop pose, as the scenario file says
            for j, d in enumerate(self.dynamic[i]):
                x, y, h = d.pose_at(float(self.time[i]))
                self.pos[i, j], self.heading[i, j] = (x, y), h
        live = self.valid & ~self.blind[:, None]
        if (live & self.worker).any():
            self._step_workers(dt, robots, live & self.worker)
        if (live & ~self.worker).any():
            self._step_carts(dt, robots, live & ~self.worker)
        blind = self.blind[:, None] & self.valid
        self.vel = np.where(blind[..., None], (self.pos - self.prev) / dt, self.vel)

    def poses(self, i: int) -> np.ndarray:
        """(M_i, 3) x [m], y [m], heading [rad] of world i's movers now."""
        m = len(self.dynamic[i])
        return np.concatenate([self.pos[i, :m], self.heading[i, :m, None]], axis=1)

    def pose_between(self, i: int, f: float) -> np.ndarray:
        """(M_i, 3) poses of world i's movers a fraction f in [0, 1] of the last step on."""
        m = len(self.dynamic[i])
        p = self.prev[i, :m] + f * (self.pos[i, :m] - self.prev[i, :m])
        return np.concatenate([p, self.heading[i, :m, None]], axis=1)

    # ---- workers -----------------------------------------------------------------------
    def _robot_gap(self, p: np.ndarray, r: np.ndarray, robots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gaps (K, R) from K workers at p (K, 2) of radii r (K,) to their world's robot
        footprints robots (K, R, 3), and the unit normals (K, R, 2) from each towards the worker."""
        gap, n = geo.rect_point_gap(robots, self.a, self.b, p[:, None, :])
        return gap - r[:, None], n

    def _static_gap(self, p: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gaps (K, S + C) from K workers at p (K, 2) of radii r (K,) in worlds w (K,) to the
        static outlines and circles, and the unit normals (K, S + C, 2) towards the worker."""
        gs, vs = geo.segment_point_gap(self.segments[w], p[:, None, :])
        circ = self.circles[w]
        dc = p[:, None, :] - circ[..., :2]
        gc = np.hypot(dc[..., 0], dc[..., 1])
        n = np.concatenate([vs / np.maximum(gs, 1e-9)[..., None], dc / np.maximum(gc, 1e-9)[..., None]], axis=1)
        return np.concatenate([gs - r[:, None], gc - circ[..., 2] - r[:, None]], axis=1), n

    def _step_workers(self, dt: float, robots: np.ndarray, mask: np.ndarray) -> None:
        """The social force step of every live worker (the K of ``mask``), ``substeps`` of h.

        The static gaps are computed once per step and carried to the substeps linearly,
        g(p) = g(p_0) + (p - p_0) . n (exact along a wall's face): the walls are the costly
        part (S + C shapes per worker), the robots are few."""
        wp = self.worker_params
        w, j = np.nonzero(mask)
        p0, v, v0, r = self.pos[w, j], self.vel[w, j], self.v0[w, j], self.radius[w, j]
        bots = robots[w]  # (K, R, 3)
        target, count, wps = self.target[w, j], self.count[w, j], self.wp[w, j]
        g_s0, n_s = self._static_gap(p0, r, w)
        near = g_s0 < 1.0  # walls and pillars within a metre push
        g_s0, n_s = np.where(near, g_s0, np.inf), np.where(near[..., None], n_s, 0.0)
        p = p0.copy()
        h = dt / wp.substeps
        rows = np.arange(len(w))
        for _ in range(wp.substeps):
            close = np.hypot(*(wps[rows, target] - p).T) < wp.reach
            target = np.where(close, (target + 1) % count, target)
            to = wps[rows, target] - p
            e = to / np.maximum(np.hypot(to[:, 0], to[:, 1]), 1e-9)[:, None]
            g_r, n_r = self._robot_gap(p, r, bots)
            # the robots: a detour around one ahead, and repulsion weighted by where they are
            cos_phi = -np.einsum("krd,kd->kr", n_r, e)
            rel = bots[..., :2] - p[:, None, :]  # (K, R, 2) to each robot's centre
            left = e[:, None, 0] * rel[..., 1] - e[:, None, 1] * rel[..., 0] >= 0  # robot left of the way
            aside = np.where(left[..., None], 1.0, -1.0) * np.stack([e[:, 1], -e[:, 0]], axis=-1)[:, None]
            ahead = np.maximum(cos_phi, 0.0) * np.exp(np.minimum((wp.personal - g_r) / wp.detour_range, 50.0))
            e = e + wp.sidestep * np.einsum("kr,krd->kd", ahead, aside)
            e = e / np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-9)[:, None]
            force = (v0[:, None] * e - v) / wp.tau
            aniso = wp.anisotropy + (1 - wp.anisotropy) * (1 + cos_phi) / 2
            rep = wp.strength * np.exp(np.minimum((wp.personal - g_r) / wp.range, 50.0)) * aniso
            force += np.einsum("kr,krd->kd", rep, n_r)
            # walls and pillars
            g_s = g_s0 + np.einsum("ksd,kd->ks", n_s, p - p0)
            rep_w = wp.wall_strength * np.exp(np.minimum((wp.wall_distance - g_s) / wp.wall_range, 50.0))
            force += np.einsum("ks,ksd->kd", rep_w, n_s)
            v = v + h * force
            spd = np.hypot(v[:, 0], v[:, 1])
            v *= np.minimum(1.0, wp.max_speed * v0 / np.maximum(spd, 1e-9))[:, None]
            v = self._keep_clear(p, v, h, r, bots, g_r, g_s, n_s)
            p = p + h * v
        self.pos[w, j], self.vel[w, j], self.target[w, j] = p, v, target
        moving = np.hypot(v[:, 0], v[:, 1]) > 0.05
        self.heading[w, j] = np.where(moving, np.arctan2(v[:, 1], v[:, 0]), self.heading[w, j])

    def _keep_clear(self, p: np.ndarray, v: np.ndarray, h: float, r: np.ndarray, bots: np.ndarray,
                    g_r: np.ndarray, g_s: np.ndarray, n_s: np.ndarray) -> np.ndarray:
        """v with the part of the step towards any robot, wall or pillar closer than
        ``min_gap`` removed, v <- v - min(v . n, 0) n; zero where a gap still shrinks.
        (K workers; robot gaps g_r (K, R), static gaps g_s (K, S + C) with normals n_s.)"""
        g = self.worker_params.min_gap
        reach = g + h * np.hypot(v[:, 0], v[:, 1])[:, None]
        if not ((g_r < reach).any() or (g_s < reach).any()):  # nothing within a step of the limit (almost always)
            return v

        def after(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            gr, nr = self._robot_gap(p + h * v, r, bots)
            gs = g_s + h * np.einsum("ksd,kd->ks", n_s, v)
            return np.concatenate([gr, gs], axis=1), np.concatenate([nr, n_s], axis=1)

        now = np.concatenate([g_r, g_s], axis=1)
        for _ in range(2):  # a corner: two shapes at once
            gap, n = after(v)
            vn = np.einsum("kmd,kd->km", n, v)
            cut = np.where((gap < g) & (vn < 0), vn, 0.0)
            v = v - np.einsum("km,kmd->kd", cut, n)
        gap, _ = after(v)
        blocked = ((gap < g) & (gap < now - 1e-9)).any(axis=1)
        return np.where(blocked[:, None], 0.0, v)

    # ---- carts -------------------------------------------------------------------------
    def fields(self) -> tuple[np.ndarray, np.ndarray]:
        """Every mover's stop and warning field now as if it were a cart: (N, M, 5) each."""
        cp = self.cart_params
        v = np.maximum(self.speed, cp.creep * self.v0)
        stop = v * cp.reaction + v * v / (2 * cp.brake) + cp.margin
        warn = stop + cp.warning
        u = np.stack([np.cos(self.heading), np.sin(self.heading)], axis=-1)
        hx, hy = self.half[..., 0], self.half[..., 1] + cp.side_margin

        def box(length: np.ndarray) -> np.ndarray:
            c = self.pos + u * (hx + length / 2)[..., None]
            return np.concatenate([c, (length / 2)[..., None], hy[..., None], self.heading[..., None]], axis=-1)

        return box(stop), box(warn)

    def _step_carts(self, dt: float, robots: np.ndarray, mask: np.ndarray) -> None:
        cp = self.cart_params
        stop, warn = self.fields()
        feet = geo.robot_boxes(robots, self.a, self.b)[:, None]  # (N, 1, R, 5)
        warned = mask & geo.rects_overlap(warn[:, :, None], feet).any(axis=2)
        state = warned.astype(int)
        if warned.any():  # the stop field lies inside the warning field
            state = np.where(warned & geo.rects_overlap(stop[:, :, None], feet).any(axis=2), 2, state)
        target = np.choose(state, [self.v0, cp.creep * self.v0, np.zeros_like(self.v0)])
        v = self.speed
        v_new = v + np.clip(target - v, -cp.brake * dt, cp.accel * dt)
        s = (self.s + 0.5 * (v + v_new) * dt) % np.maximum(self.total, 1e-9)
        pos, heading = self._at(s, np.arange(self.n))
        vel = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * v_new[..., None]
        self.s, self.speed = np.where(mask, s, self.s), np.where(mask, v_new, self.speed)
        self.cart_state = np.where(mask, state, self.cart_state)
        self.pos = np.where(mask[..., None], pos, self.pos)
        self.vel = np.where(mask[..., None], vel, self.vel)
        self.heading = np.where(mask, heading, self.heading)

    # ---- what a collision says -----------------------------------------------------------
    def index(self, i: int, name: str) -> int | None:
        """Index of world i's mover ``name``, or None."""
        return self.names[i].index(name) if name in self.names[i] else None

    def shape(self, i: int, j: int) -> tuple[str, np.ndarray]:
        """("circle", (x, y, r)) or ("box", (x, y, hx, hy, yaw)) of world i's mover j now."""
        x, y = self.pos[i, j]
        if self.worker[i, j]:
            return "circle", np.array([x, y, self.radius[i, j]])
        return "box", np.array([x, y, self.half[i, j, 0], self.half[i, j, 1], self.heading[i, j]])


STRUCK_SPEED = 0.02  # [m/s] a robot approaching slower than this along the normal is at rest


def struck(robot_pose: np.ndarray, robot_twist_world: np.ndarray, footprint: tuple[float, float], kind: str,
           shape: np.ndarray, other_vel: np.ndarray) -> bool:
    """Whether a collision was the other body's doing: the robot at rest or moving away
    along the contact normal n (from the robot into the other body) while the other closed:

        u_r = v_c . n <= STRUCK_SPEED  and  u_o = -v_o . n > STRUCK_SPEED

    v_c is the robot's velocity at its contact point c, v + w x (c - p) (a turning robot
    sweeps its corners); the contact point and normal come from the footprint's point
    nearest the circle's centre, or the axis of least overlap of two rectangles.
    """
    a, b = footprint
    pose = np.asarray(robot_pose, dtype=float)
    vx, vy, wz = (float(x) for x in robot_twist_world)
    if kind == "circle":
        c = geo.nearest_rect_point(pose, a, b, shape[:2])
        _, n = geo.rect_point_gap(pose, a, b, shape[:2])
    else:
        n = geo.rect_contact_normal(geo.robot_boxes(pose, a, b), np.asarray(shape, dtype=float))
        c = geo.nearest_rect_point(pose, a, b, shape[:2])
    r = c - pose[:2]
    v_c = np.array([vx - wz * r[1], vy + wz * r[0]])
    return bool(v_c @ n <= STRUCK_SPEED and -(np.asarray(other_vel, dtype=float) @ n) > STRUCK_SPEED)
