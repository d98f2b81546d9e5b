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
