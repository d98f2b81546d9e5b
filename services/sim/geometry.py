"""Planar geometry of rectangles and circles, batched in numpy (both backends, the movers).

A rectangle is (cx, cy, hx, hy, yaw): centre [m], half extents along its own axes [m],
heading [rad]; a circle is (cx, cy, r). Shapes broadcast over leading axes.

- **Rectangle-rectangle overlap**: the separating axis theorem. Along each of the four
  edge normals u, the two project to intervals of half widths
  h_1 = hx_1 |u . x_1| + hy_1 |u . y_1| (and h_2 alike); they are apart when
  |u . (c_2 - c_1)| > h_1 + h_2 along some u. The axis of least overlap
  h_1 + h_2 - |u . d| is the contact normal.
- **Point-rectangle distance**: in the rectangle's frame, q = clip(p, -h, h) is the
  nearest point; the gap is |p - q|.
"""

from __future__ import annotations

import numpy as np


def rect_axes(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit x and y axes (..., 2) of rectangles with heading ``yaw`` (...)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def rects_overlap(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Whether rectangles r1 (..., 5) and r2 (..., 5) overlap (broadcast) -> (...).

    A rectangle with hx = 0 (padding) overlaps nothing."""
    c1, s1, c2, s2 = np.cos(r1[..., 4]), np.sin(r1[..., 4]), np.cos(r2[..., 4]), np.sin(r2[..., 4])
    dx, dy = r2[..., 0] - r1[..., 0], r2[..., 1] - r1[..., 1]
    # |x1 . x2| = |y1 . y2| = |cos(yaw2 - yaw1)|, |x1 . y2| = |y1 . x2| = |sin(yaw2 - yaw1)|
    cc, ss = np.abs(c1 * c2 + s1 * s2), np.abs(c1 * s2 - s1 * c2)
    hx1, hy1, hx2, hy2 = r1[..., 2], r1[..., 3], r2[..., 2], r2[..., 3]
    sep = np.abs(c1 * dx + s1 * dy) > hx1 + hx2 * cc + hy2 * ss  # along x1
    sep |= np.abs(-s1 * dx + c1 * dy) > hy1 + hx2 * ss + hy2 * cc  # y1
    sep |= np.abs(c2 * dx + s2 * dy) > hx2 + hx1 * cc + hy1 * ss  # x2
    sep |= np.abs(-s2 * dx + c2 * dy) > hy2 + hx1 * ss + hy1 * cc  # y2
    return ~sep & (hx1 > 0) & (hx2 > 0)


def robot_boxes(pose: np.ndarray, a: float, b: float) -> np.ndarray:
    """Robot footprints (..., 5) from poses (..., 3) and half length ``a``, half width ``b`` [m]."""
    pose = np.asarray(pose, dtype=float)
    shape = pose.shape[:-1]
    return np.concatenate([pose[..., :2], np.full((*shape, 1), a), np.full((*shape, 1), b), pose[..., 2:3]], axis=-1)


def rect_circles_overlap(pose: np.ndarray, a: float, b: float, circ: np.ndarray) -> np.ndarray:
    """Overlap of robot rectangles (N, 3) with circles (N, K, 3) -> (N, K)."""
    gap, _ = rect_point_gap(pose[:, None, :], a, b, circ[..., :2])
    return (gap < circ[..., 2]) & (circ[..., 2] > 0)


def rect_point_gap(pose: np.ndarray, a: float, b: float, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (...) from points p (..., 2) to rectangles (pose (..., 3), half sizes a, b),
    and the unit normal (..., 2) from the rectangle towards the point (world frame).

    A point inside has distance 0 and the normal from the rectangle's centre."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx, dy = p[..., 0] - pose[..., 0], p[..., 1] - pose[..., 1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    ex, ey = lx - np.clip(lx, -a, a), ly - np.clip(ly, -b, b)
    gap = np.hypot(ex, ey)
    inside = gap < 1e-9
    ex, ey = np.where(inside, lx, ex), np.where(inside, ly, ey)
    norm = np.maximum(np.hypot(ex, ey), 1e-9)
    ex, ey = ex / norm, ey / norm
    return gap, np.stack([c * ex - s * ey, s * ex + c * ey], axis=-1)


def nearest_rect_point(pose: np.ndarray, a: float, b: float, p: np.ndarray) -> np.ndarray:
    """The point (..., 2) of rectangles (pose (..., 3)) nearest to points p (..., 2), world frame."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx, dy = p[..., 0] - pose[..., 0], p[..., 1] - pose[..., 1]
    qx, qy = np.clip(c * dx + s * dy, -a, a), np.clip(-s * dx + c * dy, -b, b)
    return np.stack([pose[..., 0] + c * qx - s * qy, pose[..., 1] + s * qx + c * qy], axis=-1)


def rect_contact_normal(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Unit normal (2,) from rectangle r1 (5,) towards an overlapping r2 (5,): the axis of
    least overlap, pointing from r1's centre to r2's."""
    x1, y1 = rect_axes(r1[4])
    x2, y2 = rect_axes(r2[4])
    d = r2[:2] - r1[:2]
    best, normal = np.inf, d / max(float(np.hypot(*d)), 1e-9)
    for u in (x1, y1, x2, y2):
        h1 = r1[2] * abs(u @ x1) + r1[3] * abs(u @ y1)
        h2 = r2[2] * abs(u @ x2) + r2[3] * abs(u @ y2)
        overlap = h1 + h2 - abs(u @ d)
        if overlap < best:
            best, normal = overlap, u if u @ d >= 0 else -u
    return normal


def segment_point_gap(seg: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points p (..., 2) to segments seg (..., 4: x0, y0, x1, y1) (broadcast),
    and the vector (..., 2) from the nearest point to p.

    q = a + clip((p - a) . e / |e|^2, 0, 1) e, e = b - a."""
    ax, ay = seg[..., 0], seg[..., 1]
    ex, ey = seg[..., 2] - ax, seg[..., 3] - ay
    px, py = p[..., 0], p[..., 1]
    u = np.clip(((px - ax) * ex + (py - ay) * ey) / np.maximum(ex * ex + ey * ey, 1e-12), 0.0, 1.0)
    vx, vy = px - (ax + u * ex), py - (ay + u * ey)
    return np.hypot(vx, vy), np.stack([vx, vy], axis=-1)
