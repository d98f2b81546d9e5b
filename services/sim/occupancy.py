"""Occupancy grids of a scenario, exact distance fields, and ROS map_server files.

A cell is occupied when its centre lies within ``inflate`` [m] of an obstacle. The
distance of a point p to a box of half extents (hx, hy) is, in the box frame,

    d = hypot(max(|px| - hx, 0), max(|py| - hy, 0))

and to a cylinder |p - c| - r; the field is the minimum over obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from services.sim.scenario import Scenario


def distance_field(scenario: Scenario, points: np.ndarray, with_boundary: bool = True) -> np.ndarray:
    """Distance [m] from each point (N, 2) to the nearest static obstacle (<0 inside)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(len(pts), np.inf)
    for b in scenario.boxes(with_boundary):
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        d = pts - np.asarray(b.center)
        lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        ox, oy = np.abs(lx) - b.size[0] / 2, np.abs(ly) - b.size[1] / 2
        outside = np.hypot(np.maximum(ox, 0), np.maximum(oy, 0))
        inside = np.minimum(np.maximum(ox, oy), 0.0)
        best = np.minimum(best, outside + inside)
    for cyl in scenario.cylinders():
        best = np.minimum(best, np.linalg.norm(pts - np.asarray(cyl.center), axis=1) - cyl.radius)
    return best


@dataclass
class Grid:
    """Boolean occupancy grid; cell (i, j) covers x0 + j res .. , y0 + i res .. ."""

    occupied: np.ndarray  # (H, W) bool, row i = y
    origin: tuple[float, float]  # world (x, y) of cell (0, 0)'s lower-left corner [m]
    resolution: float  # [m / cell]

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> integer cells (..., 2) as (row, col)."""
        xy = np.asarray(xy, dtype=float)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(int)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(int)
        return np.stack([row, col], axis=-1)

    def to_world(self, cells: np.ndarray) -> np.ndarray:
        """Cells (..., 2) (row, col) -> world centres (..., 2)."""
        cells = np.asarray(cells)
        x = self.origin[0] + (cells[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (cells[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def inside(self, cells: np.ndarray) -> np.ndarray:
        cells = np.asarray(cells)
        return (cells[..., 0] >= 0) & (cells[..., 0] < self.shape[0]) & (cells[..., 1] >= 0) & (cells[..., 1] < self.shape[1])

    def save_ros(self, yaml_path: str | Path) -> None:
        """Write a ROS map_server map: ``<name>.yaml`` + ``<name>.pgm`` (0 = occupied)."""
        yaml_path = Path(yaml_path)
        pgm = yaml_path.with_suffix(".pgm")
        img = np.where(self.occupied, 0, 254).astype(np.uint8)[::-1]  # PGM rows go top down
        h, w = img.shape
        pgm.write_bytes(f"P5\n{w} {h}\n255\n".encode() + img.tobytes())
        meta = {"image": pgm.name, "resolution": self.resolution, "origin": [*self.origin, 0.0],
                "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196}
        yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))

    @classmethod
    def load_ros(cls, yaml_path: str | Path) -> "Grid":
        yaml_path = Path(yaml_path)
        meta = yaml.safe_load(yaml_path.read_text())
        data = (yaml_path.parent / meta["image"]).read_bytes()
        parts = data.split(b"\n", 3)
        w, h = map(int, parts[1].split())
        img = np.frombuffer(parts[3][: w * h], dtype=np.uint8).reshape(h, w)[::-1]
        occ = (255 - img) / 255.0 > meta.get("occupied_thresh", 0.65)
        return cls(occ, tuple(meta["origin"][:2]), float(meta["resolution"]))


def rasterise(scenario: Scenario, resolution: float = 0.1, inflate: float = 0.0) -> Grid:
    """Grid over the scenario bounds, cells within ``inflate`` of an obstacle occupied."""
    x0, y0, x1, y1 = scenario.bounds
    w = int(np.ceil((x1 - x0) / resolution))
    h = int(np.ceil((y1 - y0) / resolution))
    xs = x0 + (np.arange(w) + 0.5) * resolution
    ys = y0 + (np.arange(h) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys)
    d = distance_field(scenario, np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(h, w)
    return Grid(d <= inflate, (x0, y0), resolution)


def reachable(grid: Grid, start_xy: np.ndarray) -> np.ndarray:
    """Flood fill (8-connected) of free cells from a start point: bool (H, W)."""
    from scipy import ndimage

    free = ~grid.occupied
    labels, _ = ndimage.label(free, structure=np.ones((3, 3)))
    r, c = grid.to_cell(start_xy)
    if not grid.inside(np.array([r, c])) or not free[r, c]:
        return np.zeros_like(free)
    return labels == labels[r, c]
