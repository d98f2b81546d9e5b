"""Waypoint follower: the local goal a fixed distance ahead along a global path.

The method's long routes: A* gives waypoints and the robot chases a point a fixed
lookahead distance ahead, waypoint after waypoint (the carrot of pure pursuit,
Coulter, "Implementation of the Pure Pursuit Path Tracking Algorithm", CMU-RI-TR-92-01).

Each call projects the robot onto the path (nearest point on a segment), but only
within a window ahead of the previous projection, so the arc-length progress ``s`` [m]
never goes back, and a path that passes near itself cannot make the carrot jump. The
local goal is the path point at arc length min(s + lookahead, L); once the remaining
path is shorter than the lookahead it is exactly the path's end.
"""

from __future__ import annotations

import math

import numpy as np

from services.planner.astar import Path


LOOKAHEAD = 2.0  # [m] the carrot's distance along the path: what the policies train on, eval and the stack use


class WaypointFollower:
    """Carrot ``lookahead`` [m] ahead of the robot's projection on a path."""

    def __init__(self, path: Path | np.ndarray, lookahead: float = LOOKAHEAD, window: float | None = None):
        pts = path.points if isinstance(path, Path) else np.asarray(path, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            raise ValueError("WaypointFollower: empty path")
        if lookahead <= 0:
            raise ValueError(f"lookahead must be > 0, got {lookahead}")
        if len(pts) == 1:
            pts = np.vstack([pts, pts])
        self.points = pts  # (N, 2) [m]
        self.lookahead = float(lookahead)  # [m]
        self.window = float(window) if window is not None else 2.0 * self.lookahead  # [m] projection search
        seg = np.diff(pts, axis=0)
        self._seg = seg
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._s0 = np.concatenate([[0.0], np.cumsum(self._seg_len)])  # arc length at each point
        self.length = float(self._s0[-1])  # [m]
        self.s = 0.0  # [m] arc length of the robot's projection, never decreases

    # ---- geometry ----------------------------------------------------------------------
    def point_at(self, s: float) -> np.ndarray:
        """Path point at arc length ``s`` [m] (clamped to the path)."""
        if s >= self.length:
            return self.points[-1].copy()
        s = max(s, 0.0)
        i = int(np.searchsorted(self._s0, s, side="right")) - 1
        i = min(max(i, 0), len(self._seg_len) - 1)
        t = (s - self._s0[i]) / self._seg_len[i] if self._seg_len[i] > 0 else 0.0
        return self.points[i] + t * self._seg[i]

    def project(self, x: float, y: float) -> float:
        """Arc length [m] of the nearest path point within [s, s + window]."""
        p = np.array([x, y], dtype=float)
        lo, hi = self.s, self.s + self.window
        d = p - self.points[:-1]
        l2 = np.maximum(self._seg_len**2, 1e-12)
        t = np.clip(np.sum(d * self._seg, axis=1) / l2, 0.0, 1.0)
        s = np.clip(self._s0[:-1] + t * self._seg_len, lo, hi)
        # re-evaluate the clamped points so the distance matches the admissible arc length
        q = np.stack([np.interp(s, self._s0, self.points[:, 0]), np.interp(s, self._s0, self.points[:, 1])], axis=1)
        dist = np.linalg.norm(q - p, axis=1)
        return float(s[int(np.argmin(dist))])

    # ---- the interface -----------------------------------------------------------------
    def update(self, x: float, y: float) -> float:
        """Advance the projection for a robot at (x, y) [m]; returns ``s`` [m]."""
        self.s = max(self.s, self.project(x, y))
        return self.s

    def local_goal(self, x: float, y: float) -> np.ndarray:
        """World point (2,) ``lookahead`` ahead of the robot's projection (the end at last)."""
        self.update(x, y)
        return self.point_at(self.s + self.lookahead)

    @property
    def progress(self) -> float:
        """Fraction of the path covered by the projection, in [0, 1]."""
        return 1.0 if self.length <= 0 else min(max(self.s / self.length, 0.0), 1.0)

    @property
    def goal(self) -> np.ndarray:
        """The final goal (2,) [m]."""
        return self.points[-1].copy()

    def done(self, x: float, y: float, tol: float = 0.2) -> bool:
        """True when the robot is within ``tol`` [m] of the final goal."""
        return math.hypot(x - self.points[-1, 0], y - self.points[-1, 1]) <= tol

    def reset(self) -> None:
        self.s = 0.0


class BatchFollower:
    """The carrots of N routes at once: :class:`WaypointFollower`'s projection and local goal,
    vectorised over routes (the training env steps 16-64 of them together).

    Paths are padded to the longest (a repeated end point adds zero-length segments, which
    neither projection nor interpolation can land inside). Route i is followed from
    :meth:`set` until :meth:`clear`; inactive rows return their last goal.
    """

    def __init__(self, n: int, lookahead: float = LOOKAHEAD, window: float | None = None):
        if lookahead <= 0:
            raise ValueError(f"lookahead must be > 0, got {lookahead}")
        self.n, self.lookahead = n, float(lookahead)
        self.window = float(window) if window is not None else 2.0 * self.lookahead  # [m]
        self.points = np.zeros((n, 2, 2))  # (N, P, 2) [m]
        self.s0 = np.zeros((n, 2))  # (N, P) arc length at each point [m]
        self.length = np.zeros(n)  # [m]
        self.s = np.zeros(n)  # [m] each route's projection, never decreasing
        self.active = np.zeros(n, dtype=bool)

    def set(self, i: int, path: np.ndarray) -> None:
        """Follow ``path`` (K, 2) [m] in row i from its start."""
        pts = np.asarray(path, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            raise ValueError("BatchFollower: empty path")
        if len(pts) > self.points.shape[1]:  # widen every row, padding with its own end point
            extra = len(pts) - self.points.shape[1]
            self.points = np.concatenate([self.points, np.repeat(self.points[:, -1:], extra, axis=1)], axis=1)
            self.s0 = np.concatenate([self.s0, np.repeat(self.s0[:, -1:], extra, axis=1)], axis=1)
        pad = np.vstack([pts, np.repeat(pts[-1:], self.points.shape[1] - len(pts), axis=0)])
        self.points[i] = pad
        self.s0[i] = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pad, axis=0), axis=1))])
        self.length[i], self.s[i], self.active[i] = self.s0[i, -1], 0.0, True

    def clear(self, i: int) -> None:
        self.active[i] = False

    def point_at(self, s: np.ndarray) -> np.ndarray:
        """Path points (N, M, 2) at arc lengths s (N, M) [m] of each row, clamped to the path."""
        s = np.clip(s, 0.0, self.length[:, None])
        k = self.s0.shape[1] - 1
        j = np.clip((self.s0[:, None, :] <= s[..., None]).sum(axis=-1) - 1, 0, max(k - 1, 0))
        take = lambda a, idx: np.take_along_axis(a, idx, axis=1)  # noqa: E731
        s_lo, s_hi = take(self.s0, j), take(self.s0, np.minimum(j + 1, k))
        p_lo = np.take_along_axis(self.points, j[..., None], axis=1)
        p_hi = np.take_along_axis(self.points, np.minimum(j + 1, k)[..., None], axis=1)
        f = np.where(s_hi > s_lo, (s - s_lo) / np.maximum(s_hi - s_lo, 1e-12), 0.0)
        return p_lo + f[..., None] * (p_hi - p_lo)

    def local_goals(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For robots at xy (N, 2) [m]: the carrots (N, 2) ``lookahead`` ahead of each
        route's projection (within [s, s + window], never back), and the path length left
        beyond each carrot, L - min(s + lookahead, L) [m] (0 in inactive rows)."""
        p = np.asarray(xy, dtype=float)[:, None, :]
        a, b = self.points[:, :-1], self.points[:, 1:]
        seg = b - a
        l2 = np.maximum(np.sum(seg * seg, axis=-1), 1e-12)
        t = np.clip(np.sum((p - a) * seg, axis=-1) / l2, 0.0, 1.0)
        lo, hi = self.s[:, None], self.s[:, None] + self.window
        cand = np.clip(self.s0[:, :-1] + t * np.sqrt(np.sum(seg * seg, axis=-1)), lo, hi)
        dist = np.linalg.norm(self.point_at(cand) - p, axis=-1)
        best = np.take_along_axis(cand, np.argmin(dist, axis=1)[:, None], axis=1)[:, 0]
        self.s = np.where(self.active, np.maximum(self.s, best), self.s)
        ahead = np.minimum(self.s + self.lookahead, self.length)
        return self.point_at(ahead[:, None])[:, 0], np.where(self.active, self.length - ahead, 0.0)
