"""Clearance along roll-outs, shared by the local planners (DWA, TEB) and the shield.

A roll-out holds a body twist (vx, vy, wz) constant over a horizon; its poses are in
closed form (a circular arc):

    x(t) = vx sin(wz t) / wz - vy (1 - cos(wz t)) / wz
    y(t) = vx (1 - cos(wz t)) / wz + vy sin(wz t) / wz,   th(t) = wz t

and its clearance is the least distance from the LiDAR points to the footprint
rectangle at each pose, with the points of moving clusters
(:class:`services.planner.movers.MoverTracker`) held at p + v t. Everything is in the
body frame of now.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from services.planner.local import LocalContext
from services.planner.movers import MoverTracker


def predict_trajectories(samples: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(S, K, 3) poses [x(m), y(m), th(rad)] at ``times`` (K,) [s] for constant twists."""
    vx, vy, wz = (samples[:, k : k + 1] for k in range(3))
    t = times[None, :]
    th = wz * t
    small = np.abs(wz) < 1e-6
    wz_safe = np.where(small, 1.0, wz)
    s_over = np.where(small, t * (1 - th**2 / 6), np.sin(th) / wz_safe)  # sin(wz t) / wz
    c_over = np.where(small, t * th / 2, (1 - np.cos(th)) / wz_safe)  # (1 - cos(wz t)) / wz
    x = vx * s_over - vy * c_over
    y = vx * c_over + vy * s_over
    return np.stack([x, y, th], axis=-1)


def footprint_clearance(poses: np.ndarray, points: np.ndarray, half_length: float, half_width: float) -> np.ndarray:
    """(...) least distance [m] from ``points`` (N, 2) to the footprint at each pose (...,3) (<0 inside).

    Each point goes into each pose's frame, q = R(-th) (p - t), as two matrix products
    [cos th, sin th, -(cos th x + sin th y)] [px, py, 1]^T (and the same for the lateral
    axis); with e = |q| - half extents the distance to the rectangle is |max(e, 0)| when
    the point is outside and max(ex, ey) < 0 inside. sqrt is monotonic, so the minimum
    over the points is taken on squared distances and one root is drawn per pose.
    """
    lead = poses.shape[:-1]
    if len(points) == 0:
        return np.full(lead, np.inf)
    pose = poses.reshape(-1, 3)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    x, y = pose[:, 0], pose[:, 1]
    ax = np.stack([c, s, -(c * x + s * y)], axis=1).astype(np.float32)  # (M, 3)
    ay = np.stack([-s, c, s * x - c * y], axis=1).astype(np.float32)
    ph = np.vstack([points[:, 0], points[:, 1], np.ones(len(points))]).astype(np.float32)  # (3, N)
    ex = np.einsum("mk,kn->mn", ax, ph)  # (M, N) along the body x axis (single-threaded)
    ey = np.einsum("mk,kn->mn", ay, ph)
    np.abs(ex, out=ex)
    ex -= half_length
    np.abs(ey, out=ey)
    ey -= half_width
    depth = np.maximum(ex, ey).min(axis=1)  # < 0: some point inside the footprint
    np.maximum(ex, 0, out=ex)
    np.maximum(ey, 0, out=ey)
    ex *= ex
    ey *= ey
    ex += ey
    d = np.sqrt(ex.min(axis=1).astype(float))
    return np.where(depth < 0, depth, d).reshape(lead)


def rollout_clearance(poses: np.ndarray, times: np.ndarray, static: np.ndarray, movers: np.ndarray,
                      velocity: np.ndarray, half_length: float, half_width: float) -> np.ndarray:
    """(S,) least footprint clearance [m] along roll-outs ``poses`` (S, K, 3) at ``times`` (K,):
    the ``static`` points (N, 2) where they are, the ``movers`` (M, 2) at p + v t_k with their
    ``velocity`` (M, 2) [m/s] (all in the body frame of now)."""
    clear = footprint_clearance(poses, static, half_length, half_width).min(axis=1)
    if len(movers):
        ahead = np.stack([footprint_clearance(poses[:, k], movers + velocity * t, half_length, half_width)
                          for k, t in enumerate(times)], axis=1)
        clear = np.minimum(clear, ahead.min(axis=1))
    return clear


def track_movers(ctx: LocalContext, tracker: MoverTracker | None) -> LocalContext:
    """``ctx`` with ``movers`` filled by ``tracker`` (given the odometry pose), unless an
    upstream tracker filled them already or there is nothing to track with."""
    if ctx.movers is not None or tracker is None or ctx.pose is None:
        return ctx
    points = np.asarray(ctx.points, dtype=float).reshape(-1, 2)
    return replace(ctx, movers=tracker.update(ctx.pose, points, ctx.dt, stamp=ctx.stamp))


def split_movers(ctx: LocalContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(static points, mover points, mover velocities) of ``ctx`` (none move without ``movers``)."""
    points = np.asarray(ctx.points, dtype=float).reshape(-1, 2)
    if ctx.movers is None:
        return points, points[:0], points[:0]
    moving, vel = ctx.movers
    return points[~moving], points[moving], vel[moving]


def thin_points(points: np.ndarray, voxel: float, reach: float) -> np.ndarray:
    """Points within ``reach`` [m] of the body centre, one per ``voxel`` [m] cell."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    pts = pts[np.einsum("ij,ij->i", pts, pts) <= reach**2]
    if voxel > 0 and len(pts) > 1:
        _, keep = np.unique(np.floor(pts / voxel).astype(np.int64), axis=0, return_index=True)
        pts = pts[np.sort(keep)]
    return pts
