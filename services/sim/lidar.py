"""Dual LiDAR model shared by both backends: beams, 36-sector reduction, normalisation.

Two 270-degree LiDARs sit at opposite corners of the footprint (front-left facing
+45 deg, rear-right facing -135 deg); together they see 360 degrees around the
body. A backend casts the beams (pybullet ``rayTestBatch`` or numpy) and returns the
range of each beam; this module turns them into the policy's 36 samples:

1. hit points in the body frame, p = mount + r (cos b, sin b);
2. 36 sectors of 10 degrees around the body centre, sector k covering
   [-180 + 10k, -170 + 10k) deg; a sector keeps its **smallest clearance**, the
   distance from the hit point to the footprint rectangle (0 on the body outline);
   sectors without a hit read the maximum range;
3. nonlinear normalisation n(c) = log(1 + c / c0) / log(1 + c_max / c0) in [0, 1].
   Its slope dn/dc = 1 / ((c0 + c) log(1 + c_max / c0)) is largest near the robot:
   with c0 = 0.5 m and c_max = 10 m, the first metre takes 36 % of the output range
   and the last five metres 21 %, so near obstacles are resolved finely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.robot import RobotConfig

N_SECTORS = 36


@dataclass(frozen=True)
class LidarConfig:
    max_range: float = 10.0  # [m]
    beams: int = 90  # beams per LiDAR over its field of view
    fov_deg: float = 270.0  # [deg] per LiDAR
    noise_std: float = 0.01  # [m] Gaussian range noise
    c0: float = 0.5  # [m] normalisation knee


def mounts(robot: RobotConfig) -> np.ndarray:
    """(2, 3) LiDAR mounts (x, y, facing yaw) in the body frame: front-left, rear-right."""
    a, b = robot.footprint_length / 2, robot.footprint_width / 2
    return np.array([[a, b, math.pi / 4], [-a, -b, -3 * math.pi / 4]])


def beam_angles(cfg: LidarConfig) -> np.ndarray:
    """(beams,) beam angles relative to the LiDAR's facing [rad]."""
    half = math.radians(cfg.fov_deg) / 2
    return np.linspace(-half, half, cfg.beams)


def beams_body(robot: RobotConfig, cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Origins (2B, 2) and unit directions (2B, 2) of every beam in the body frame."""
    m = mounts(robot)
    rel = beam_angles(cfg)
    origins = np.repeat(m[:, :2], len(rel), axis=0)
    ang = (m[:, 2:3] + rel[None, :]).ravel()
    return origins, np.stack([np.cos(ang), np.sin(ang)], axis=1)


def footprint_clearance(robot: RobotConfig, pts: np.ndarray) -> np.ndarray:
    """Distance [m] from body-frame points (..., 2) to the footprint rectangle (0 inside)."""
    a, b = robot.footprint_length / 2, robot.footprint_width / 2
    return np.hypot(np.maximum(np.abs(pts[..., 0]) - a, 0.0), np.maximum(np.abs(pts[..., 1]) - b, 0.0))


def normalise(clearance: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """n(c) = log(1 + c / c0) / log(1 + c_max / c0), clipped to [0, 1]."""
    c = np.clip(clearance, 0.0, cfg.max_range)
    return np.log1p(c / cfg.c0) / math.log1p(cfg.max_range / cfg.c0)


def denormalise(n: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """Inverse of :func:`normalise` [m]."""
    return cfg.c0 * np.expm1(np.asarray(n) * math.log1p(cfg.max_range / cfg.c0))


def reduce_scan(robot: RobotConfig, cfg: LidarConfig, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam ranges (..., 2B) -> (36 sector clearances [m], min clearance [m]).

    A beam that hit nothing carries ``max_range``; such beams leave their sector at
    ``max_range`` clearance.
    """
    origins, dirs = beams_body(robot, cfg)
    r = np.asarray(ranges, dtype=float)
    pts = origins + r[..., None] * dirs  # (..., 2B, 2)
    hit = r < cfg.max_range - 1e-6
    clear = np.where(hit, footprint_clearance(robot, pts), cfg.max_range)
    ang = np.arctan2(pts[..., 1], pts[..., 0])
    sector = np.clip(((ang + math.pi) / (2 * math.pi) * N_SECTORS).astype(int), 0, N_SECTORS - 1)
    flat_clear = clear.reshape(-1, clear.shape[-1])
    flat_sector = sector.reshape(-1, sector.shape[-1])
    out = np.full((flat_clear.shape[0], N_SECTORS), cfg.max_range)
    rows = np.repeat(np.arange(flat_clear.shape[0]), flat_clear.shape[1])
    np.minimum.at(out, (rows, flat_sector.ravel()), flat_clear.ravel())
    out = out.reshape(*clear.shape[:-1], N_SECTORS)
    return out, out.min(axis=-1)


def sector_centres() -> np.ndarray:
    """(36,) body-frame angle of each sector's centre [rad]."""
    return -math.pi + (np.arange(N_SECTORS) + 0.5) * (2 * math.pi / N_SECTORS)


def sector_points(robot: RobotConfig, cfg: LidarConfig, clearance: np.ndarray, per_sector: int = 1) -> np.ndarray:
    """The 36 sector clearances [m] -> body-frame points (N, 2) that reproduce them.

    Sector k's point lies on a ray from the body centre at angle theta (its centre, or
    ``per_sector`` angles spread evenly over it), at the range r where the footprint
    clearance is the sector's,

        hypot(max(r |cos theta| - a, 0), max(r |sin theta| - b, 0)) = c_k,

    found by bisection from the ray's exit through the outline, r0 = min(a / |cos theta|,
    b / |sin theta|), where the left side is 0 and beyond which it grows with r (so a
    touching sector, c_k = 0, keeps its direction on the outline); sectors at
    ``max_range`` give none.
    What a planner that sees only the policy's state would see (the DWA expert of
    ``imitate --expert-view sectors``).
    """
    if int(per_sector) != per_sector or per_sector < 1:  # none would rebuild every sector as free space
        raise ValueError(f"per_sector must be an integer >= 1, got {per_sector!r}")
    c = np.asarray(clearance, dtype=float).reshape(N_SECTORS)
    if not np.isfinite(c).all():  # a NaN sector would rebuild as no point: free space that is not known free
        raise ValueError(f"sector clearances must be finite, got {c[~np.isfinite(c)][:3]}")
    width = 2 * math.pi / N_SECTORS
    offs = (np.arange(per_sector) + 0.5) / per_sector - 0.5  # fractions of a sector around its centre
    ang = (sector_centres()[:, None] + offs[None, :] * width).ravel()
    cc = np.repeat(c, per_sector)
    keep = cc < cfg.max_range - 1e-6
    ang, cc = ang[keep], cc[keep]
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    with np.errstate(divide="ignore"):
        lo = np.minimum(robot.footprint_length / 2 / np.abs(u[:, 0]), robot.footprint_width / 2 / np.abs(u[:, 1]))
    hi = np.full(len(cc), robot.footprint_length + robot.footprint_width + cfg.max_range)
    for _ in range(40):  # 2^-40 of ~20 m: far below a millimetre
        mid = 0.5 * (lo + hi)
        inside = footprint_clearance(robot, mid[:, None] * u) < cc
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return 0.5 * (lo + hi)[:, None] * u

