"""A* global planner on an inflated occupancy grid, with line-of-sight smoothing.

A* (Hart, Nilsson, Raphael, "A Formal Basis for the Heuristic Determination of Minimum
Cost Paths", IEEE Trans. SSC 4(2), 1968) searches the 8-connected grid of free cells:

- step cost 1 (straight) or sqrt(2) (diagonal) [cells]; a diagonal move may not cut
  the corner of an occupied cell (both cells beside it must be free);
- octile heuristic h = (dx + dy) + (sqrt(2) - 2) min(dx, dy), admissible and
  consistent on this graph, so the first time the goal is popped its cost is optimal;
- the open list is a binary heap (``heapq``), each cell is closed at most once, so a
  search expands at most H x W cells and always terminates.

The raw cell path is then shortened by greedy line-of-sight shortcuts: from an anchor,
jump to the farthest later point whose straight segment crosses only free cells (the
*supercover* of the segment: every cell it touches, corners included). Every
shortcut replaces a sub-polyline by its chord, so smoothing never lengthens the path
(triangle inequality) and stays on free cells.

:class:`GlobalPlanner` rasterises a scenario inflated by half the footprint width plus
a margin (``services.sim.layouts.plan_inflation``), checks start and goal, snaps a start
that lies in the inflated zone (robot close to a wall) to the nearest reachable free
cell, and can add temporary blockers (LiDAR hits, a worker, a cart) to replan around.

A taut shortest path grazes every corner at exactly the inflation distance, which suits
a disc but not a 2.4 m long chassis that must turn. So the planner also prices
clearance: entering a free cell within ``clearance_band`` b of the inflated obstacles
costs (1 + w (b - d) / b) times the move (:func:`clearance_penalty`, w =
``clearance_weight``), and smoothing keeps a chord only if it is as clear as the stretch
it replaces. The *shortest* path's length (w = 0) stays the reference "planned optimal
path length" of path efficiency (:attr:`Path.reference_length`).
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from services.common.robot import ConfigError, RobotConfig
from services.sim.layouts import plan_inflation
from services.sim.occupancy import Grid, distance_field, rasterise
from services.sim.scenario import MAX_SIDE, Scenario

log = logging.getLogger(__name__)

SQRT2 = math.sqrt(2.0)
# (d_row, d_col, cost [cells]) of the 8 moves
MOVES = ((0, 1, 1.0), (1, 0, 1.0), (0, -1, 1.0), (-1, 0, 1.0),
         (1, 1, SQRT2), (1, -1, SQRT2), (-1, 1, SQRT2), (-1, -1, SQRT2))


class PlanningError(ValueError):
    """No path: start or goal outside the map, goal in an obstacle, or unreachable."""


# ---- the path --------------------------------------------------------------------------
def polyline_length(points: np.ndarray) -> float:
    """Length [m] of a polyline (N, 2)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points along a polyline every ``spacing`` [m] of arc length, the end exactly last."""
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return pts.copy()
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        return pts[:1].copy()
    n = int(math.floor(total / spacing + 1e-9))
    q = np.arange(n + 1) * spacing
    if total - q[-1] > 1e-9:
        q = np.append(q, total)
    out = np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)
    out[-1] = pts[-1]
    return out


@dataclass
class Path:
    """A planned path in world coordinates."""

    points: np.ndarray  # (N, 2) smoothed polyline [m], exact start first and exact goal last
    raw_points: np.ndarray  # (M, 2) the A* polyline before smoothing [m] (same end points)
    cells: np.ndarray  # (K, 2) A* cells (row, col), snapped start first, goal cell last
    cell_length: float  # [m] optimal 8-connected graph cost between the start and goal cells
    expansions: int = 0  # cells A* closed
    snapped_start: np.ndarray | None = None  # world centre of the free start cell, if snapped
    shortest: float | None = None  # [m] the shortest path's smoothed length, when this one keeps clear

    @property
    def length(self) -> float:
        """Smoothed length [m] of this path (the one the robot follows)."""
        return polyline_length(self.points)

    @property
    def reference_length(self) -> float:
        """The planned optimal (shortest) path length [m]: path efficiency's reference."""
        return self.length if self.shortest is None else min(self.shortest, self.length)

    @property
    def raw_length(self) -> float:
        """Length [m] of the unsmoothed polyline."""
        return polyline_length(self.raw_points)

    def waypoints(self, spacing: float = 0.5) -> np.ndarray:
        """(M, 2) points every ``spacing`` [m] along the path; the goal exactly last."""
        return resample(self.points, spacing)


# ---- grid search -----------------------------------------------------------------------
def octile(dr: int, dc: int) -> float:
    """Octile distance [cells] for a row / column offset."""
    dr, dc = abs(dr), abs(dc)
    return dr + dc + (SQRT2 - 2.0) * min(dr, dc)


def astar_cells(occupied: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
                max_expansions: int | None = None,
                penalty: np.ndarray | None = None) -> tuple[list[tuple[int, int]], float, int]:
    """A* over free cells of ``occupied`` (H, W) from ``start`` to ``goal`` (row, col).

    ``penalty`` (H, W) >= 0 makes entering a cell cost (1 + penalty) times the move's
    length; the octile heuristic stays admissible, so the result is still optimal.

    Returns (cells, cost [cells], expansions); raises :class:`PlanningError` when the goal
    is unreachable or ``max_expansions`` closed cells did not reach it.
    """
    h, w = occupied.shape
    wp = w + 2  # padded width: a border of occupied cells removes the bounds checks
    pad = np.ones((h + 2, wp), dtype=bool)
    pad[1:-1, 1:-1] = occupied
    occ = pad.ravel().tolist()
    pen_pad = np.zeros((h + 2, wp))
    if penalty is not None:
        pen_pad[1:-1, 1:-1] = penalty
    factor = (1.0 + pen_pad.ravel()).tolist()
    s_idx = (start[0] + 1) * wp + start[1] + 1
    g_idx = (goal[0] + 1) * wp + goal[1] + 1
    if occ[s_idx] or occ[g_idx]:
        raise PlanningError("A*: start or goal cell is occupied")
    gr, gc = goal[0] + 1, goal[1] + 1
    limit = max_expansions if max_expansions is not None else h * w
    moves = [(dr * wp + dc, dr * wp, dc, cost, dr != 0 and dc != 0) for dr, dc, cost in MOVES]

    g_cost = {s_idx: 0.0}
    parent = {s_idx: -1}
    closed = bytearray(len(occ))
    sr, sc = divmod(s_idx, wp)
    open_heap = [(octile(sr - gr, sc - gc), 0.0, s_idx)]
    expansions = 0
    while open_heap:
        f, g, idx = heapq.heappop(open_heap)
        if closed[idx]:
            continue
        closed[idx] = 1
        expansions += 1
        if idx == g_idx:
            return _trace(parent, idx, wp), g, expansions
        if expansions >= limit:
            break
        for off, off_r, off_c, cost, diagonal in moves:
            nb = idx + off
            if occ[nb] or closed[nb]:
                continue
            if diagonal and (occ[idx + off_r] or occ[idx + off_c]):
                continue  # no cutting an occupied corner
            ng = g + cost * factor[nb]
            if ng < g_cost.get(nb, math.inf):
                g_cost[nb] = ng
                parent[nb] = idx
                r, c = divmod(nb, wp)
                dr, dc = abs(r - gr), abs(c - gc)
                hh = dr + dc + (SQRT2 - 2.0) * (dr if dr < dc else dc)
                heapq.heappush(open_heap, (ng + hh, ng, nb))
    raise PlanningError(f"A*: goal cell {goal} not reached from {start} after {expansions} expansions")


def _trace(parent: dict[int, int], idx: int, wp: int) -> list[tuple[int, int]]:
    out = []
    while idx != -1:
        r, c = divmod(idx, wp)
        out.append((r - 1, c - 1))
        idx = parent[idx]
    return out[::-1]


# ---- line of sight ---------------------------------------------------------------------
def supercover(grid: Grid, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(K, 2) cells (row, col) touched by the segment p0 -> p1 [m], corners included.

    The segment is cut where it crosses grid lines; each piece lies in one cell, and at
    every crossing the cells on both sides of each line (within 1e-6 cells) are added, so
    a segment through a cell corner touches all four cells.
    """
    a = (np.asarray(p0, float) - grid.origin) / grid.resolution  # (col, row) units
    b = (np.asarray(p1, float) - grid.origin) / grid.resolution
    d = b - a
    ts = [np.array([0.0, 1.0])]
    for k in range(2):
        if abs(d[k]) > 1e-12:
            lo, hi = sorted((a[k], b[k]))
            lines = np.arange(math.ceil(lo), math.floor(hi) + 1)
            ts.append((lines - a[k]) / d[k])
    t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
    mids = a + ((t[:-1] + t[1:]) / 2)[:, None] * d if len(t) > 1 else a[None, :]
    eps = 1e-6
    cross = a + t[:, None] * d
    around = (cross[:, None, :] + eps * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])[None]).reshape(-1, 2)
    xy = np.floor(np.vstack([mids, around])).astype(int)
    return xy[:, ::-1]  # (row, col), a cell may repeat


def line_free(grid: Grid, occupied: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> bool:
    """True if every cell the segment touches is inside the grid and free."""
    cells = supercover(grid, p0, p1)
    h, w = occupied.shape
    if cells.min() < 0 or cells[:, 0].max() >= h or cells[:, 1].max() >= w:
        return False
    return not bool(occupied[cells[:, 0], cells[:, 1]].any())


def turning_mask(points: np.ndarray) -> np.ndarray:
    """(N,) True at the points where a polyline turns (and at both ends)."""
    pts = np.asarray(points, dtype=float)
    if len(pts) <= 2:
        return np.ones(len(pts), dtype=bool)
    d = np.diff(pts, axis=0)
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    dot = np.sum(d[:-1] * d[1:], axis=1)
    return np.concatenate([[True], (np.abs(cross) > 1e-9) | (dot <= 0), [True]])


def turning_points(points: np.ndarray) -> np.ndarray:
    """Drop the points where a polyline goes straight on (the polyline is unchanged)."""
    pts = np.asarray(points, dtype=float)
    return pts[turning_mask(pts)].copy()


def cell_values(grid: Grid, values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``values`` (H, W) at the cells of world points (N, 2), clamped to the grid."""
    cells = grid.to_cell(np.asarray(points, dtype=float).reshape(-1, 2)).reshape(-1, 2)
    r = np.clip(cells[:, 0], 0, values.shape[0] - 1)
    c = np.clip(cells[:, 1], 0, values.shape[1] - 1)
    return values[r, c]


def shortcut(grid: Grid, occupied: np.ndarray, points: np.ndarray, penalty: np.ndarray | None = None) -> np.ndarray:
    """Greedy line-of-sight smoothing: keep a point only where the view is blocked.

    With a clearance ``penalty`` (H, W) a chord must also stay as clear as the stretch it
    replaces: max penalty on the chord's cells <= max penalty of that stretch's cells,
    so smoothing does not pull a path that kept off the obstacles back onto them.
    """
    pts = np.asarray(points, dtype=float)
    keep = turning_mask(pts)
    idx = np.flatnonzero(keep)
    raw_pen = cell_values(grid, penalty, pts) if penalty is not None else None
    pts = pts[keep]
    if len(pts) <= 2:
        return pts
    out = [pts[0]]
    anchor = 0
    while anchor < len(pts) - 1:
        nxt = anchor + 1
        for j in range(len(pts) - 1, anchor + 1, -1):  # farthest visible point first
            if not line_free(grid, occupied, pts[anchor], pts[j]):
                continue
            if raw_pen is not None:
                cells = supercover(grid, pts[anchor], pts[j])
                if penalty[cells[:, 0], cells[:, 1]].max() > raw_pen[idx[anchor]:idx[j] + 1].max() + 1e-9:
                    continue
            nxt = j
            break
        out.append(pts[nxt])
        anchor = nxt
    return np.asarray(out)


def clearance_penalty(occupied: np.ndarray, resolution: float, band: float, weight: float) -> np.ndarray:
    """(H, W) cost factor of cells within ``band`` [m] of the inflated obstacles.

        p(c) = weight * max(0, band - d(c)) / band

    with d(c) the distance [m] from free cell c to the nearest occupied (inflated) cell,
    so a path keeps to the middle of a passage when it can, and still goes through a
    narrow one when that is the only way (p is finite).
    """
    if weight <= 0 or band <= 0:
        return np.zeros(occupied.shape)
    d = ndimage.distance_transform_edt(~occupied) * resolution
    return weight * np.clip(band - d, 0.0, None) / band


# ---- planning on a grid ----------------------------------------------------------------
def plan(grid: Grid, start_xy, goal_xy, occupied: np.ndarray | None = None,
         max_expansions: int | None = None, max_snap: float = math.inf,
         penalty: np.ndarray | None = None) -> Path:
    """A* from ``start_xy`` to ``goal_xy`` [m] on ``grid`` (already inflated), smoothed.

    A start on an occupied cell is snapped to the nearest free cell
    (at most ``max_snap`` [m] away); the goal must be on a free cell. Unreachable goals
    are found by a connected-component labelling before any search.
    """
    occ = grid.occupied if occupied is None else occupied
    start = np.asarray(start_xy, dtype=float)[:2]
    goal = np.asarray(goal_xy, dtype=float)[:2]
    s_cell, g_cell = grid.to_cell(start), grid.to_cell(goal)
    for label, p, c in (("start", start, s_cell), ("goal", goal, g_cell)):
        if not np.all(np.isfinite(p)) or not grid.inside(c):
            raise PlanningError(f"{label} ({p[0]:.2f}, {p[1]:.2f}) is outside the map")
    if occ[g_cell[0], g_cell[1]]:
        raise PlanningError(f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is in an occupied (inflated) cell")

    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3), dtype=int))
    region = labels == labels[g_cell[0], g_cell[1]]
    snapped = None
    if occ[s_cell[0], s_cell[1]]:  # robot close to a wall: start from the nearest free cell
        s_cell, dist = _nearest_in(~occ, s_cell, grid.resolution)
        if dist > max_snap:
            raise PlanningError(f"start ({start[0]:.2f}, {start[1]:.2f}) lies {dist:.2f} m deep in an "
                                f"obstacle's inflated zone (more than {max_snap:.2f} m)")
        snapped = grid.to_world(s_cell)
        log.debug("start snapped %.2f m to free cell %s", dist, tuple(s_cell))
    if not region[s_cell[0], s_cell[1]]:
        raise PlanningError(f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is unreachable from start "
                            f"({start[0]:.2f}, {start[1]:.2f}): no free path in the inflated grid")

    cells, cost, expansions = astar_cells(occ, (int(s_cell[0]), int(s_cell[1])),
                                          (int(g_cell[0]), int(g_cell[1])), max_expansions, penalty)
    cells = np.asarray(cells, dtype=int)
    centres = grid.to_world(cells)
    raw = centres.copy()
    raw[-1] = goal
    if snapped is None:
        raw[0] = start
        smooth = shortcut(grid, occ, raw, penalty)
    else:  # the robot's own point is in the inflated zone: drive to the snapped cell first
        smooth = np.vstack([start, shortcut(grid, occ, raw, penalty)])
        raw = np.vstack([start, raw])
    if len(smooth) == 1:  # start and goal in one cell
        smooth = np.vstack([smooth, goal])
        raw = np.vstack([raw, goal])
    return Path(smooth, raw, cells, cost * grid.resolution, expansions, snapped)


def _nearest_in(region: np.ndarray, cell: np.ndarray, resolution: float) -> tuple[np.ndarray, float]:
    """Nearest cell of ``region`` to ``cell`` and its distance [m]."""
    if not region.any():
        raise PlanningError("the grid has no free cell")
    rows, cols = np.nonzero(region)
    d2 = (rows - cell[0]) ** 2 + (cols - cell[1]) ** 2
    k = int(np.argmin(d2))
    return np.array([rows[k], cols[k]]), math.sqrt(float(d2[k])) * resolution


# ---- the planner of a scenario ---------------------------------------------------------
MAX_GRID_CELLS = int((MAX_SIDE / 0.1) ** 2)  # the largest floor at the default 0.1 m: 25 M cells


def grid_too_big(scenario: Scenario, resolution: float) -> str | None:
    """Why the planning grid of ``scenario`` at ``resolution`` would not fit (cells beyond
    MAX_GRID_CELLS: a fine --resolution or a floor built in code), or None."""
    x0, y0, x1, y1 = scenario.bounds
    cols, rows = math.ceil((x1 - x0) / resolution), math.ceil((y1 - y0) / resolution)
    if cols * rows > MAX_GRID_CELLS:
        return (f"{scenario.source}: a {x1 - x0:g} x {y1 - y0:g} m floor at {resolution:g} m per cell is "
                f"{cols} x {rows} cells, beyond the planner's limit of {MAX_GRID_CELLS:,} (MAX_GRID_CELLS)")
    return None


@dataclass
class GlobalPlanner:
    """A* on a scenario's grid inflated by half the footprint width plus ``margin``."""

    scenario: Scenario
    robot: RobotConfig
    resolution: float = 0.1  # [m / cell]
    margin: float = 0.1  # [m] added to half the footprint width
    max_expansions: int | None = None  # default: every cell once
    max_snap: float | None = None  # [m] deepest start snap (default: inflation + 0.5 m)
    clearance_band: float = 1.0  # [m] beyond the inflation, cells this close cost more to cross
    clearance_weight: float = 4.0  # [-] extra cost factor at the inflation edge (0: the shortest path)
    inflation: float = field(init=False)  # [m]
    grid: Grid = field(init=False)
    blocked_mask: np.ndarray = field(init=False)  # (H, W) cells closed by temporary blockers

    def __post_init__(self):
        self.inflation = plan_inflation(self.robot, self.margin)
        too_big = grid_too_big(self.scenario, self.resolution)
        if too_big:
            raise ConfigError(too_big)
        self.grid = rasterise(self.scenario, self.resolution, self.inflation)
        self.blocked_mask = np.zeros_like(self.grid.occupied)
        self._static_penalty: np.ndarray | None = None
        for name in ("clearance_band", "clearance_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"GlobalPlanner.{name} must be a finite number >= 0, got {v}")
        if self.max_snap is None:
            self.max_snap = self.inflation + 0.5

    @property
    def occupied(self) -> np.ndarray:
        """Static inflated obstacles plus the temporary blockers."""
        return self.grid.occupied | self.blocked_mask

    def blocked(self, points, radius: float = 0.1) -> "GlobalPlanner":
        """Close the cells within ``radius`` + inflation [m] of each world point (N, 2)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        reach = radius + self.inflation
        res, (x0, y0) = self.grid.resolution, self.grid.origin
        h, w = self.grid.shape
        k = int(math.ceil(reach / res)) + 1
        for px, py in pts:
            r0, c0 = int((py - y0) // res), int((px - x0) // res)
            rs = np.arange(max(r0 - k, 0), min(r0 + k + 1, h))
            cs = np.arange(max(c0 - k, 0), min(c0 + k + 1, w))
            if len(rs) == 0 or len(cs) == 0:
                continue
            cy = y0 + (rs + 0.5) * res
            cx = x0 + (cs + 0.5) * res
            disk = (cy[:, None] - py) ** 2 + (cx[None, :] - px) ** 2 <= reach**2
            self.blocked_mask[rs[0]:rs[-1] + 1, cs[0]:cs[-1] + 1] |= disk
        return self

    def _penalty(self, occ: np.ndarray) -> np.ndarray:
        """The clearance penalty of ``occ``; the static map's is computed once."""
        if self.blocked_mask.any():  # temporary blockers: this grid only
            return clearance_penalty(occ, self.grid.resolution, self.clearance_band, self.clearance_weight)
        if self._static_penalty is None:
            self._static_penalty = clearance_penalty(occ, self.grid.resolution, self.clearance_band,
                                                     self.clearance_weight)
        return self._static_penalty

    def clear_blocked(self) -> None:
        """Forget every temporary blocker."""
        self.blocked_mask[:] = False

    def plan(self, start, goal) -> Path:
        """Smoothed A* path from ``start`` (x, y[, yaw]) to ``goal`` (x, y) [m]."""
        start = np.asarray(start, dtype=float).reshape(-1)[:2]
        goal = np.asarray(goal, dtype=float).reshape(-1)[:2]
        x0, y0, x1, y1 = self.scenario.bounds
        for label, p in (("start", start), ("goal", goal)):
            if not (np.all(np.isfinite(p)) and x0 <= p[0] <= x1 and y0 <= p[1] <= y1):
                raise PlanningError(f"{self.scenario.name}: {label} ({p[0]:.2f}, {p[1]:.2f}) is outside "
                                    f"the map bounds {list(self.scenario.bounds)}")
        g_cell = self.grid.to_cell(goal)
        if self.grid.inside(g_cell) and self.occupied[g_cell[0], g_cell[1]]:
            raise PlanningError(f"{self.scenario.name}: goal ({goal[0]:.2f}, {goal[1]:.2f}) "
                                f"{self._why_occupied(goal, g_cell)}")
        occ = self.occupied
        try:
            if self.clearance_weight <= 0:
                return plan(self.grid, start, goal, occ, self.max_expansions, self.max_snap)
            path = plan(self.grid, start, goal, occ, self.max_expansions, self.max_snap, self._penalty(occ))
            path.shortest = plan(self.grid, start, goal, occ, self.max_expansions, self.max_snap).length
            return path
        except PlanningError as exc:
            raise PlanningError(f"{self.scenario.name}: {exc}") from exc

    def replan(self, start, goal, points, radius: float = 0.1) -> Path:
        """Add blockers at ``points`` (N, 2) [m] and plan again."""
        self.blocked(points, radius)
        return self.plan(start, goal)

    def nearest_obstacle(self, xy) -> tuple[str, float]:
        """(name, distance [m]) of the static obstacle nearest to a world point."""
        p = np.asarray(xy, dtype=float).reshape(1, 2)
        best = ("", math.inf)
        for k, o in enumerate(self.scenario.boxes(True) + self.scenario.cylinders()):
            one = Scenario("one", self.scenario.bounds, [o])
            d = float(distance_field(one, p, with_boundary=False)[0])
            if d < best[1]:
                best = (o.name or f"obstacle_{k}", d)
        return best

    def _why_occupied(self, xy: np.ndarray, cell: np.ndarray) -> str:
        if self.grid.occupied[cell[0], cell[1]]:
            name, d = self.nearest_obstacle(xy)
            where = "inside" if d < 0 else f"{d:.2f} m from"
            return (f"is {where} obstacle '{name}', within the planning inflation "
                    f"{self.inflation:.2f} m (half footprint width + margin)")
        return "is blocked by a temporary obstacle (see blocked())"
