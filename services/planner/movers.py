"""Moving obstacles from consecutive LiDAR scans: small clusters tracked by their centroid.

A local planner that treats the scan as static lets a worker walk into the robot: the
check at t = 0 sees the worker where it is, not where it will be when the robot gets
there. Each control step, with the odometry pose (x, y, th):

1. the hit points go into the world frame, w = t + R(th) p;
2. they are clustered: two points closer than ``link`` belong to one cluster
   (connected components of the distance graph);
3. clusters whose extent (bounding-box diagonal) is at most ``max_extent`` - a person,
   a cart, a pillar, never a wall or a shelf row - are matched to the tracks of the step
   before, each to the nearest centroid within ``gate``; a track's world velocity is an
   exponential average of its centroid's displacement over the time between the scans,

       v <- (1 - alpha) v + alpha (c - c_prev) / dt

   (starting from 0, so a young track reads slow: 0.51 of its speed at the trusted age 2;
   ``debias`` divides by 1 - (1 - alpha)^age as Adam does, Kingma and Ba 2015, which
   measured TEB 75 -> 77 and DWA 82 -> 80 of the 90 S1-S3 tasks, so it is off);

4. a world grid of ``cell``-sized cells remembers when each was first hit in an unbroken
   run of hits (a gap longer than ``memory`` starts a new run); a point whose cell or a
   neighbour has been hit for ``settle`` seconds is static evidence - a wall, a pillar,
   a shelf corner - whatever its cluster's centroid does as the view changes;
5. a track older than ``min_age`` steps that moves faster than ``min_speed``, with less
   than ``static_share`` of its points static evidence, is a mover:
   its points and its velocity, rotated into the body frame, v_b = R(-th) v, are what
   :meth:`MoverTracker.update` returns, so a planner can hold each point at
   p + v_b t when it checks the footprint at time t of a roll-out (all in the body frame
   of now, which the roll-outs use too).

The centroid of the visible part of a static pillar drifts as the robot passes it (by
about 0.07 m/s at 1.5 m and 0.5 m/s), below ``min_speed``; the static evidence catches
the faster drift of a box corner coming into view. A mover touching a wall joins the
wall's cluster and is not seen as moving. ``min_speed``, ``min_age`` and
``static_share`` were set after trying others on S3 (README, "Moving obstacles").

Time: given the scans' stamps, dt is the time between them, so a skipped scan does not
double a speed; the same scan again returns the answer it got, not a standstill; after a
gap longer than ``max_gap`` the tracks start over. Without stamps each call is ``dt`` on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MoverParams:
    link: float = 0.35  # [m] points closer than this are one cluster
    reach: float = 5.0  # [m] only points this close to the body centre (beams 3 deg apart: 0.26 m at 5 m)
    min_points: int = 4  # [-] smaller clusters (sparse hits far along a wall) are never movers
    max_extent: float = 1.6  # [m] bounding-box diagonal of a cluster that may move
    gate: float = 0.5  # [m] a cluster continues the nearest track within this distance
    alpha: float = 0.3  # [-] velocity averaging weight of the newest displacement
    min_speed: float = 0.1  # [m/s] slower tracks are taken as static
    min_age: int = 2  # [steps] a track is trusted after this many matches
    cell: float = 0.1  # [m] static-evidence grid cell
    settle: float = 1.0  # [s] a cell hit this long without a break is static
    memory: float = 2.0  # [s] a cell not hit for this long forgets its run
    static_share: float = 0.8  # [-] a cluster with at least this share of static evidence is not a mover
    max_gap: float = 1.0  # [s] scans further apart than this: the tracks start over
    debias: bool = False  # divide the young average by 1 - (1 - alpha)^age (full speed from the first match)


def clusters(points: np.ndarray, link: float) -> np.ndarray:
    """(N,) cluster label of every point (N, 2): connected components at distance < ``link``."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=int)
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    adj = d2 < link * link
    labels = np.arange(n)
    while True:  # min-label propagation with pointer jumping: each label is a point of its component
        new = np.where(adj, labels[None, :], n).min(axis=1)
        new = new[new]
        if np.array_equal(new, labels):
            return labels
        labels = new


class MoverTracker:
    """``update(pose, points, dt)`` -> (mask of moving points, their body-frame velocities)."""

    def __init__(self, params: MoverParams = MoverParams()):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.tracks: list[dict] = []  # centroid c (2,), averaged displacement rate m (2,), age
        self.cells: dict[tuple[int, int], list[float]] = {}  # cell -> [first hit of the run, last hit]
        self.time = 0.0
        self.stamp: float | None = None  # [s] of the last scan, when given
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # its answer

    def _static_evidence(self, world: np.ndarray) -> np.ndarray:
        """(N,) True where a point's cell or one of its 8 neighbours has been hit for ``settle`` s."""
        p, now = self.params, self.time
        keys = np.floor(world / p.cell).astype(np.int64)
        for key in map(tuple, keys):
            run = self.cells.get(key)
            if run is None or now - run[1] > p.memory:
                self.cells[key] = [now, now]
            else:
                run[1] = now
        if len(self.cells) > 20_000:  # forget what has not been seen for a while
            self.cells = {k: r for k, r in self.cells.items() if now - r[1] <= p.memory}
        old = np.zeros(len(world), dtype=bool)
        for i, (cx, cy) in enumerate(keys):
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    run = self.cells.get((cx + dx, cy + dy))
                    if run is not None and now - run[1] <= p.memory and now - run[0] >= p.settle:
                        old[i] = True
                        break
                if old[i]:
                    break
        return old

    def update(self, pose, points: np.ndarray, dt: float, stamp: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Boolean mask (N,) of the points of moving clusters and their velocities (N, 2) [m/s]
        in the body frame (zero for the other points). ``stamp`` [s]: when the points were
        taken; with it, dt is the time since the last scan (``dt`` only without one)."""
        p = self.params
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if stamp is not None:
            if self.stamp is not None and stamp <= self.stamp:  # this scan again (or an older one)
                if self._last is not None and len(self._last[0]) == len(pts):
                    return self._last[0].copy(), self._last[1].copy()
                return np.zeros(len(pts), dtype=bool), np.zeros((len(pts), 2))
            if self.stamp is not None:
                dt = stamp - self.stamp
                if dt > p.max_gap:  # the tracks' last positions are too old to match
                    self.tracks = []
            self.stamp = float(stamp)
        if not dt > 0.0:
            raise ValueError(f"MoverTracker.update: dt must be > 0, got {dt!r}")
        x, y, th = (float(v) for v in pose[:3])
        c, s = math.cos(th), math.sin(th)
        world = np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], axis=1)
        near = np.flatnonzero(np.einsum("ij,ij->i", pts, pts) <= p.reach**2)
        self.time += dt
        static = self._static_evidence(world[near])
        labels = clusters(world[near], p.link)
        moving = np.zeros(len(pts), dtype=bool)
        vel_body = np.zeros((len(pts), 2))
        tracks, taken = [], set()
        for lab in np.unique(labels):
            sel = labels == lab
            idx = near[sel]
            member = world[idx]
            if len(idx) < p.min_points or np.hypot(*(member.max(axis=0) - member.min(axis=0))) > p.max_extent:
                continue
            centre = member.mean(axis=0)
            best, best_d = None, p.gate
            for k, t in enumerate(self.tracks):
                dist = float(np.hypot(*(centre - t["c"])))
                if k not in taken and dist < best_d:
                    best, best_d = k, dist
            if best is None:
                tracks.append({"c": centre, "m": np.zeros(2), "age": 0})
                continue
            taken.add(best)
            old = self.tracks[best]
            m = (1 - p.alpha) * old["m"] + p.alpha * (centre - old["c"]) / dt
            track = {"c": centre, "m": m, "age": old["age"] + 1}
            v = m / (1.0 - (1.0 - p.alpha) ** track["age"]) if p.debias else m
            tracks.append(track)
            if track["age"] >= p.min_age and np.hypot(*v) >= p.min_speed and static[sel].mean() < p.static_share:
                moving[idx] = True
                vel_body[idx] = (c * v[0] + s * v[1], -s * v[0] + c * v[1])
        self.tracks = tracks
        self._last = (moving.copy(), vel_body.copy())
        return moving, vel_body
