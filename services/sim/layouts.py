"""Industrial layouts: the shipped S1, S2, S3 and a seeded random generator for training.

- S1: warehouse, shelving rows with 2.6 m aisles and cross aisles (30 tasks).
- S2: open factory floor with machines and a grid of pillars (33 tasks).
- S3: narrow passages (2.3 m doors and corridors) with walking workers and carts (27 tasks).
- :func:`random_layout`: domain-randomised floors (obstacle count, sizes, gaps, dynamic
  obstacles) for training; training never sees S1-S3 (different generator, and
  :func:`random_layout` rejects nothing from them - they are simply not used).

Tasks are sampled where the robot fits at any heading (start clearance above the
footprint's circumscribed radius) and checked reachable by a flood fill on the grid
inflated by half the footprint width plus a margin. ``python -m services.sim.layouts``
rewrites the shipped YAML files (and their ROS maps) from this code.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from services.common.robot import RobotConfig, default_robot
from services.sim.occupancy import distance_field, rasterise, reachable
from services.sim.scenario import SCENARIO_DIR, Box, Cylinder, Dynamic, Scenario, Task, Wall

N_TASKS = {"S1": 30, "S2": 33, "S3": 27}


def start_clearance(robot: RobotConfig) -> float:
    """Obstacle distance [m] a start needs so the robot fits at any heading."""
    return math.hypot(robot.footprint_length / 2, robot.footprint_width / 2) + 0.15


def plan_inflation(robot: RobotConfig, margin: float = 0.1) -> float:
    """Inflation [m] of the planning grid: half the footprint width plus a margin."""
    return robot.footprint_width / 2 + margin


def sample_tasks(scn: Scenario, n: int, rng: np.random.Generator, robot: RobotConfig,
                 dist_range: tuple[float, float], max_tries: int = 20000) -> list[Task]:
    """n solvable tasks: free start (any heading), free goal, flood-fill reachable."""
    grid = rasterise(scn, 0.2, plan_inflation(robot))
    x0, y0, x1, y1 = scn.bounds
    clear = start_clearance(robot)
    tasks: list[Task] = []
    for _ in range(max_tries):
        if len(tasks) == n:
            break
        p = rng.uniform([x0 + 1, y0 + 1], [x1 - 1, y1 - 1], size=(2, 2))
        d = float(np.linalg.norm(p[1] - p[0]))
        if not dist_range[0] <= d <= dist_range[1]:
            continue
        dist = distance_field(scn, p)
        if dist[0] < clear or dist[1] < clear - 0.3:
            continue
        if scn.dynamic and _near_dynamic(scn, p, 1.5):
            continue
        region = reachable(grid, p[0])
        r, c = grid.to_cell(p[1])
        if not region[r, c]:
            continue
        tasks.append(Task((float(p[0, 0]), float(p[0, 1]), float(rng.uniform(-math.pi, math.pi))),
                          (float(p[1, 0]), float(p[1, 1]))))
    if len(tasks) < n:
        raise RuntimeError(f"{scn.name}: only {len(tasks)} of {n} tasks found")
    return tasks


def _near_dynamic(scn: Scenario, pts: np.ndarray, margin: float) -> bool:
    """True if a point lies within ``margin`` of any dynamic obstacle's loop."""
    for d in scn.dynamic:
        loop = np.asarray(d.waypoints + d.waypoints[:1])
        for a, b in zip(loop[:-1], loop[1:]):
            ab = b - a
            t = np.clip(((pts - a) @ ab) / max(ab @ ab, 1e-9), 0, 1)
            if np.min(np.linalg.norm(a + t[:, None] * ab - pts, axis=1)) < margin + max(d.radius, max(d.size) / 2):
                return True
    return False


def s1_warehouse() -> Scenario:
    """30 x 20 m warehouse: 3 blocks of shelving rows (1.0 m deep), 2.6 m aisles."""
    static: list = []
    row_len, depth, aisle = 7.0, 1.0, 2.6
    for bx, x_c in enumerate((6.0, 15.0, 24.0)):
        for k in range(4):
            y = 3.6 + k * (depth + aisle)
            static.append(Box((x_c, y), (row_len, depth), 0.0, 2.5, f"shelf_{bx}_{k}"))
    static.append(Cylinder((10.5, 17.0), 0.3, 3.0, "pillar_0"))
    static.append(Cylinder((19.5, 17.0), 0.3, 3.0, "pillar_1"))
    return Scenario("S1", (0.0, 0.0, 30.0, 20.0), static, [], [], "warehouse with shelving aisles")


def s2_factory() -> Scenario:
    """30 x 24 m open factory floor: machines (boxes) and a 6 m grid of pillars."""
    static: list = []
    machines = [((6, 6), (3.0, 2.0), 0.0), ((15, 5), (2.5, 2.5), 0.3), ((24, 7), (3.5, 1.8), 0.0),
                ((7, 15), (2.0, 3.0), -0.4), ((16, 13), (3.0, 2.2), 0.0), ((24, 17), (2.4, 2.4), 0.6),
                ((11, 20), (3.0, 1.5), 0.0), ((20, 21), (2.0, 1.2), 0.0)]
    for i, (c, s, yaw) in enumerate(machines):
        static.append(Box(c, s, yaw, 2.0, f"machine_{i}"))
    for i, x in enumerate((3.0, 10.5, 19.5, 27.0)):
        for j, y in enumerate((3.0, 11.0, 19.0)):
            if any(np.hypot(x - c[0], y - c[1]) < 3.0 for c, _, _ in machines):
                continue
            static.append(Cylinder((x, y), 0.35, 4.0, f"pillar_{i}_{j}"))
    return Scenario("S2", (0.0, 0.0, 30.0, 24.0), static, [], [], "open factory floor with machines and pillars")


def s3_narrow() -> Scenario:
    """28 x 16 m: three halls joined by 2.4 m doors and a corridor, with workers and carts."""
    static: list = [
        Wall((9.0, 0.0), (9.0, 6.8)), Wall((9.0, 9.2), (9.0, 16.0)),        # door at y 6.8..9.2
        Wall((19.0, 0.0), (19.0, 3.0)), Wall((19.0, 5.4), (19.0, 16.0)),    # door at y 3.0..5.4
        Wall((19.0, 10.5), (24.0, 10.5)),                                   # corridor wall
        Box((4.5, 3.0), (3.0, 1.2), 0.0, 1.5, "bench_0"),
        Box((4.5, 12.5), (2.0, 2.0), 0.0, 1.5, "bench_1"),
        Box((14.0, 12.0), (4.0, 1.0), 0.0, 2.0, "rack_0"),
        Cylinder((14.0, 4.0), 0.4, 3.0, "pillar_0"),
        Box((23.5, 6.5), (2.0, 1.5), 0.0, 1.5, "bench_2"),
    ]
    dynamic = [
        Dynamic("worker", ((11.0, 2.0), (11.0, 14.0)), 0.6, 0.3, name="worker_0"),
        Dynamic("worker", ((21.0, 14.5), (26.5, 14.5)), 0.5, 0.3, name="worker_1"),
        Dynamic("cart", ((16.5, 6.5), (16.5, 9.5)), 0.3, size=(1.0, 0.7), name="cart_0"),
        Dynamic("worker", ((2.0, 8.0), (6.5, 8.0)), 0.5, 0.3, name="worker_2"),
    ]
    return Scenario("S3", (0.0, 0.0, 28.0, 16.0), static, dynamic, [], "narrow passages with workers and carts")


BUILDERS = {"S1": s1_warehouse, "S2": s2_factory, "S3": s3_narrow}
DIST_RANGE = {"S1": (5.0, 20.0), "S2": (5.0, 20.0), "S3": (5.0, 18.0)}


def build_shipped(name: str, robot: RobotConfig | None = None, seed: int = 7) -> Scenario:
    robot = robot or default_robot()
    scn = BUILDERS[name]()
    scn.tasks = sample_tasks(scn, N_TASKS[name], np.random.default_rng(seed), robot, DIST_RANGE[name])
    scn.map = f"{name}_map.yaml"
    return scn


def industrial_feature(rng: np.random.Generator, bounds: tuple[float, float, float, float]) -> list:
    """One randomised industrial structure spanning the floor (domain randomisation).

    - rows: 2-4 parallel shelving rows (depth 0.6-1.2 m, 4 m up to the floor) with
      aisles of 2.2-3.4 m between them;
    - doors: a wall across the floor with 1-2 doors of 2.0-3.0 m;
    - grid: pillars (radius 0.2-0.4 m) on a 3-5 m grid, each left out with p = 0.2.

    Drawn from ranges, never from S1-S3's own geometry; rows and walls run along x or y.
    """
    _, _, w, h = bounds
    along_y = bool(rng.random() < 0.5)  # build in a frame where the structure runs along x, then swap

    def xy(a: float, b: float) -> tuple[float, float]:
        return (b, a) if along_y else (a, b)

    lx, ly = (h, w) if along_y else (w, h)
    kind = str(rng.choice(["rows", "doors", "grid"]))
    out: list = []
    if kind == "rows":
        aisle, depth = float(rng.uniform(2.2, 3.4)), float(rng.uniform(0.6, 1.2))
        n = int(rng.integers(2, 5))
        length = float(rng.uniform(4.0, max(lx - 3.0, 4.0)))
        span = n * depth + (n - 1) * aisle
        cx = float(rng.uniform(1.5 + length / 2, max(lx - 1.5 - length / 2, 1.5 + length / 2)))
        y0 = float(rng.uniform(1.0, max(ly - 1.0 - span, 1.0)))
        for k in range(n):
            cy = y0 + depth / 2 + k * (depth + aisle)
            size = (length, depth) if not along_y else (depth, length)
            out.append(Box(xy(cx, cy), size, 0.0, 2.0, f"row_{k}"))
    elif kind == "doors":
        x = float(rng.uniform(0.35 * lx, 0.65 * lx))
        doors = sorted(float(v) for v in rng.uniform(2.0, ly - 2.0, int(rng.integers(1, 3))))
        edges, y = [], 0.0
        for c in doors:
            half = float(rng.uniform(1.0, 1.5))
            if c - half > y + 0.3:
                edges.append((y, c - half))
            y = max(y, c + half)
        if ly - y > 0.3:
            edges.append((y, ly))
        for k, (a, b) in enumerate(edges):
            out.append(Wall(xy(x, a), xy(x, b), 0.2, 2.0, f"door_wall_{k}"))
    else:
        pitch, r = float(rng.uniform(3.0, 5.0)), float(rng.uniform(0.2, 0.4))
        ox, oy = rng.uniform(1.0, 1.0 + pitch, 2)
        for i, px in enumerate(np.arange(ox, lx - 0.5, pitch)):
            for j, py in enumerate(np.arange(oy, ly - 0.5, pitch)):
                if rng.random() >= 0.2:
                    out.append(Cylinder(xy(float(px), float(py)), r, 2.0, f"grid_{i}_{j}"))
    return out


def random_layout(rng: np.random.Generator, robot: RobotConfig | None = None, size: float | None = None,
                  n_tasks: int = 1, dist_range: tuple[float, float] = (1.5, 6.0),
                  difficulty: float = 1.0, structure: float = 0.0) -> Scenario:
    """A domain-randomised floor: boxes (shelves, machines), pillars, wall stubs, movers.

    ``difficulty`` in [0, 1] scales the obstacle count (a curriculum knob). With
    probability ``structure`` the floor also gets one :func:`industrial_feature` (shelf
    rows with aisles, a wall with doors, a pillar grid) and half the scattered obstacles;
    ``structure = 0`` draws exactly the floors of before (no extra random numbers).
    """
    robot = robot or default_robot()
    size = size or float(rng.uniform(10.0, 16.0))
    bounds = (0.0, 0.0, size, float(rng.uniform(10.0, 16.0)))
    static: list = []
    structured = structure > 0 and rng.random() < structure
    if structured:
        static += industrial_feature(rng, bounds)
    n_obs = int(round(difficulty * rng.integers(3, 11) * (0.5 if structured else 1.0)))
    for i in range(n_obs):
        kind = rng.choice(["box", "cylinder", "wall"], p=[0.5, 0.3, 0.2])
        c = (float(rng.uniform(1, bounds[2] - 1)), float(rng.uniform(1, bounds[3] - 1)))
        if kind == "box":
            static.append(Box(c, (float(rng.uniform(0.5, 4.0)), float(rng.uniform(0.5, 2.0))),
                              float(rng.uniform(-math.pi, math.pi)), 2.0, f"box_{i}"))
        elif kind == "cylinder":
            static.append(Cylinder(c, float(rng.uniform(0.15, 0.6)), 2.0, f"pillar_{i}"))
        else:
            a = float(rng.uniform(-math.pi, math.pi))
            ln = float(rng.uniform(1.5, 5.0))
            end = (c[0] + ln * math.cos(a), c[1] + ln * math.sin(a))
            static.append(Wall(c, end, float(rng.uniform(0.1, 0.3)), 2.0, f"wall_{i}"))
    dynamic = []
    for i in range(int(rng.integers(0, 3)) if difficulty > 0.5 else 0):
        p0 = rng.uniform([1, 1], [bounds[2] - 1, bounds[3] - 1])
        p1 = np.clip(p0 + rng.uniform(-4, 4, 2), 1, [bounds[2] - 1, bounds[3] - 1])
        kind = "worker" if rng.random() < 0.6 else "cart"
        dynamic.append(Dynamic(kind, (tuple(map(float, p0)), tuple(map(float, p1))),
                               float(rng.uniform(0.2, 0.8)), 0.3, (1.0, 0.7), f"{kind}_{i}"))
    scn = Scenario("random", bounds, static, dynamic, [], "procedural training layout")
    for _ in range(20):
        try:
            scn.tasks = sample_tasks(scn, n_tasks, rng, robot, dist_range, max_tries=400)
            return scn
        except RuntimeError:
            if scn.static:
                scn.static.pop(int(rng.integers(len(scn.static))))
            scn.dynamic = []
    raise RuntimeError("random_layout: could not place a task")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Rewrite the shipped scenario files S1-S3 from code.")
    ap.add_argument("--out", default=str(SCENARIO_DIR))
    args = ap.parse_args(argv)
    from pathlib import Path

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = default_robot()
    for name in BUILDERS:
        scn = build_shipped(name, robot)
        scn.save(out / f"{name}.yaml")
        rasterise(scn, 0.1, 0.0).save_ros(out / f"{name}_map.yaml")
        print(f"wrote {out / name}.yaml ({len(scn.tasks)} tasks, {len(scn.static)} static, {len(scn.dynamic)} dynamic)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
