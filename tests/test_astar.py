"""A* global planner and waypoint follower: optimality, inflation, smoothing, errors, replanning."""

from __future__ import annotations

import math
import time

import networkx as nx
import numpy as np
import pytest

from services.common.robot import default_robot
from services.planner.astar import (
    MOVES,
    GlobalPlanner,
    Path,
    PlanningError,
    astar_cells,
    clearance_penalty,
    line_free,
    plan,
    polyline_length,
    resample,
    supercover,
)
from services.planner.follower import WaypointFollower
from services.sim.layouts import plan_inflation
from services.sim.occupancy import Grid, distance_field
from services.sim.scenario import Box, Cylinder, Scenario, Wall, load_scenario

ROBOT = default_robot()


# ---- helpers ---------------------------------------------------------------------------
def dijkstra_length(occ: np.ndarray, start, goal, penalty: np.ndarray | None = None) -> float | None:
    """Shortest 8-connected path [cells] over free cells (no corner cutting), brute force;
    entering cell c costs (1 + penalty[c]) times the move with a ``penalty``."""
    g = nx.DiGraph()  # a penalty makes A -> B and B -> A cost differently
    h, w = occ.shape
    for r in range(h):
        for c in range(w):
            if occ[r, c]:
                continue
            for dr, dc, cost in MOVES:
                rr, cc = r + dr, c + dc
                if not (0 <= rr < h and 0 <= cc < w) or occ[rr, cc]:
                    continue
                if dr and dc and (occ[r + dr, c] or occ[r, c + dc]):
                    continue
                w_in = cost * (1.0 + (penalty[rr, cc] if penalty is not None else 0.0))
                g.add_edge((r, c), (rr, cc), weight=w_in)
    g.add_node(tuple(start))
    g.add_node(tuple(goal))
    try:
        return nx.dijkstra_path_length(g, tuple(start), tuple(goal))
    except nx.NetworkXNoPath:
        return None


def open_scenario(static=(), size=(12.0, 8.0)) -> Scenario:
    return Scenario("test", (0.0, 0.0, *size), list(static))


def assert_collision_free(grid: Grid, occupied: np.ndarray, path: Path) -> None:
    """Every segment is a line of sight on the inflated grid (after a snapped start)."""
    pts = path.points if path.snapped_start is None else path.points[1:]
    for a, b in zip(pts[:-1], pts[1:]):
        assert line_free(grid, occupied, a, b), (a, b)
    dense = resample(pts, grid.resolution / 4)
    cells = grid.to_cell(dense)
    assert not occupied[cells[:, 0], cells[:, 1]].any()


# ---- A* on raw grids -------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(12))
def test_astar_is_optimal_against_dijkstra(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(8, 22, size=2)
    occ = rng.random((h, w)) < rng.uniform(0.1, 0.35)
    free = np.argwhere(~occ)
    start, goal = free[rng.choice(len(free), 2, replace=False)]
    ref = dijkstra_length(occ, start, goal)
    if ref is None:
        with pytest.raises(PlanningError):
            astar_cells(occ, tuple(start), tuple(goal))
        return
    cells, cost, _ = astar_cells(occ, tuple(start), tuple(goal))
    assert cost == pytest.approx(ref, abs=1e-9)
    cells = np.asarray(cells)
    assert tuple(cells[0]) == tuple(start) and tuple(cells[-1]) == tuple(goal)
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1)  # 8-connected moves
    assert not occ[cells[:, 0], cells[:, 1]].any()
    for (r, c), (dr, dc) in zip(cells[:-1], steps):  # no cut corners
        if dr and dc:
            assert not occ[r + dr, c] and not occ[r, c + dc]
    assert np.sum(np.hypot(steps[:, 0], steps[:, 1])) == pytest.approx(cost)


@pytest.mark.parametrize("seed", range(8))
def test_astar_with_a_cell_penalty_is_optimal_against_dijkstra(seed):
    rng = np.random.default_rng(100 + seed)
    h, w = rng.integers(8, 20, size=2)
    occ = rng.random((h, w)) < 0.2
    pen = rng.uniform(0.0, 3.0, (h, w))
    free = np.argwhere(~occ)
    start, goal = free[rng.choice(len(free), 2, replace=False)]
    ref = dijkstra_length(occ, start, goal, pen)
    if ref is None:
        return
    cells, cost, _ = astar_cells(occ, tuple(start), tuple(goal), penalty=pen)
    assert cost == pytest.approx(ref, abs=1e-9)
    assert cost >= dijkstra_length(occ, start, goal) - 1e-9  # a penalty never makes a path cheaper


def test_clearance_penalty_by_hand():
    occ = np.zeros((1, 12), dtype=bool)
    occ[0, 0] = True  # one occupied cell; cell k is k cells = 0.1 k m from it
    p = clearance_penalty(occ, 0.1, band=0.5, weight=4.0)
    assert p[0, 0] == pytest.approx(4.0)  # occupied cells: distance 0 (never entered anyway)
    assert p[0, 1] == pytest.approx(4.0 * (0.5 - 0.1) / 0.5)
    assert p[0, 3] == pytest.approx(4.0 * (0.5 - 0.3) / 0.5)
    assert np.all(p[0, 5:] == 0.0)  # beyond the band: the plain length
    assert not clearance_penalty(occ, 0.1, band=0.5, weight=0.0).any()


def test_the_planner_keeps_clear_of_a_pillar_when_it_can():
    """A pillar 1.8 m above a shelf, 2.7 m below the wall: the shortest path squeezes through
    the 1.8 m gap (0.25 m to spare each side for the 1.3 m wide robot), the clearance-aware
    one takes the wide gap; the shortest length stays the efficiency reference."""
    shelf = Box((6.0, 1.5), (12.0, 1.0), name="shelf")
    pillar = Cylinder((6.0, 4.1), 0.3, name="pillar")
    scn = open_scenario([shelf, pillar], (12.0, 7.1))
    start, goal = (1.0, 3.0), (11.0, 3.0)
    short = GlobalPlanner(scn, ROBOT, clearance_weight=0.0).plan(start, goal)
    clear = GlobalPlanner(scn, ROBOT).plan(start, goal)
    def min_clearance(path):  # [m] from the pillar
        return (np.linalg.norm(resample(path.points, 0.05) - pillar.center, axis=1) - pillar.radius).min()
    assert short.points[:, 1].max() < 3.8  # under the pillar
    assert clear.points[:, 1].max() > 4.4  # over it
    assert min_clearance(clear) > min_clearance(short) + 0.3
    assert short.shortest is None and short.reference_length == pytest.approx(short.length)
    assert clear.length > short.length
    assert clear.reference_length == pytest.approx(short.length, abs=1e-9)
    gp = GlobalPlanner(scn, ROBOT)
    assert_collision_free(gp.grid, gp.occupied, clear)  # the clearance-aware smoothing stays on free cells


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_bad_clearance_setting_is_refused(bad):
    with pytest.raises(ValueError, match="clearance_weight"):
        GlobalPlanner(open_scenario(), ROBOT, clearance_weight=bad)


def test_a_blocker_moves_the_clearance_aware_path_and_clearing_it_restores_it():
    """The static map's penalty is reused; a blocker gets its own, and clear_blocked brings the first back."""
    scn = open_scenario([Box((6.0, 1.0), (1.0, 2.0), name="stub")], (12.0, 8.0))
    gp = GlobalPlanner(scn, ROBOT)
    first = gp.plan((1.0, 4.0), (11.0, 4.0))
    blocked = gp.replan((1.0, 4.0), (11.0, 4.0), [(6.0, 4.0)], radius=0.5)
    assert not np.allclose(np.interp(6.0, blocked.points[:, 0], blocked.points[:, 1]), 4.0, atol=0.5)
    gp.clear_blocked()
    again = gp.plan((1.0, 4.0), (11.0, 4.0))
    assert np.allclose(again.points, first.points)


def test_a_narrow_passage_is_still_planned_when_it_is_the_only_way():
    """The penalty is finite: a corridor 1.7 m wide (0.2 m to spare each side) still plans."""
    walls = [Box((6.0, 0.5), (12.0, 1.0), name="low"), Box((6.0, 3.2), (12.0, 1.0), name="high")]
    scn = open_scenario(walls, (12.0, 3.7))
    path = GlobalPlanner(scn, ROBOT).plan((1.0, 1.85), (11.0, 1.85))
    assert path.length == pytest.approx(10.0, abs=0.2)


def test_plan_on_grid_reports_the_graph_length_and_smooths():
    rng = np.random.default_rng(3)
    occ = rng.random((40, 60)) < 0.2
    occ[18:22, :] = False
    occ[:, 28:32] = False
    grid = Grid(occ, (0.0, 0.0), 0.1)
    start, goal = np.array([0.55, 1.95]), np.array([5.85, 2.05])
    path = plan(grid, start, goal)
    s, g = grid.to_cell(start), grid.to_cell(goal)
    assert path.cell_length == pytest.approx(0.1 * dijkstra_length(occ, s, g))
    assert np.allclose(path.points[0], start) and np.allclose(path.points[-1], goal)
    assert path.length <= path.raw_length + 1e-9
    assert path.length >= np.linalg.norm(goal - start) - 1e-9
    assert_collision_free(grid, occ, path)


def test_supercover_touches_all_four_cells_at_a_corner():
    grid = Grid(np.zeros((4, 4), dtype=bool), (0.0, 0.0), 1.0)
    cells = {tuple(c) for c in supercover(grid, np.array([0.5, 0.5]), np.array([2.5, 2.5]))}
    assert {(0, 0), (1, 1), (2, 2), (0, 1), (1, 0), (1, 2), (2, 1)} <= cells
    occ = np.zeros((4, 4), dtype=bool)
    occ[0, 1] = True  # a diagonal past an occupied corner cell is not a line of sight
    assert not line_free(grid, occ, np.array([0.5, 0.5]), np.array([1.5, 1.5]))
    assert line_free(grid, occ, np.array([0.5, 0.5]), np.array([0.5, 3.5]))


# ---- the scenario planner --------------------------------------------------------------
def test_inflation_radius_of_a_box():
    box = Box((6.0, 4.0), (2.0, 1.0), 0.3, 2.0, "crate")
    gp = GlobalPlanner(open_scenario([box], (12.0, 8.0)), ROBOT)
    infl = plan_inflation(ROBOT, 0.1)
    assert gp.inflation == pytest.approx(infl)
    h, w = gp.grid.shape
    centres = gp.grid.to_world(np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), axis=-1))
    only_box = open_scenario([box], (12.0, 8.0))
    d = distance_field(only_box, centres.reshape(-1, 2), with_boundary=False).reshape(h, w)
    assert gp.grid.occupied[d < infl - 1e-6].all()
    far_from_walls = distance_field(open_scenario([], (12.0, 8.0)), centres.reshape(-1, 2)).reshape(h, w) > infl + 1e-6
    assert not gp.grid.occupied[(d > infl + 1e-6) & far_from_walls].any()
    # points 0.1 m (more than half a cell diagonal) inside / outside the radius, off a face
    c, s = math.cos(0.3), math.sin(0.3)
    for extra, occupied in ((infl - 0.1, True), (infl + 0.1, False)):
        p = np.array([6.0 + c * (1.0 + extra), 4.0 + s * (1.0 + extra)])
        assert distance_field(only_box, p[None], with_boundary=False)[0] == pytest.approx(extra)
        r, k = gp.grid.to_cell(p)
        assert gp.grid.occupied[r, k] == occupied, extra


def test_invalid_goals_raise_planning_error_quickly():
    box = Box((6.0, 4.0), (2.0, 2.0), 0.0, 2.0, "crate")
    gp = GlobalPlanner(open_scenario([box]), ROBOT)
    with pytest.raises(PlanningError, match="outside"):
        gp.plan((1.5, 1.5), (13.0, 4.0))
    with pytest.raises(PlanningError, match="outside"):
        gp.plan((-1.0, 1.5), (3.0, 4.0))
    with pytest.raises(PlanningError, match="crate"):
        gp.plan((1.5, 1.5), (6.0, 4.0))  # inside the box
    with pytest.raises(PlanningError, match="crate"):
        gp.plan((1.5, 1.5), (7.4, 4.0))  # outside the box, inside its inflation
    assert issubclass(PlanningError, ValueError)


def test_unreachable_goal_raises_quickly():
    ring = [Wall((4.0, 2.0), (8.0, 2.0)), Wall((8.0, 2.0), (8.0, 6.5)),
            Wall((8.0, 6.5), (4.0, 6.5)), Wall((4.0, 6.5), (4.0, 2.0))]
    gp = GlobalPlanner(open_scenario(ring, (12.0, 8.5)), ROBOT)
    t0 = time.perf_counter()
    with pytest.raises(PlanningError, match="unreachable"):
        gp.plan((1.5, 1.5), (6.0, 4.25))
    assert time.perf_counter() - t0 < 1.0
    # a bounded search also stops (and says so) before reaching a far goal
    gp_small = GlobalPlanner(open_scenario([], (12.0, 8.0)), ROBOT, max_expansions=50)
    with pytest.raises(PlanningError, match="expansions"):
        gp_small.plan((1.0, 1.0), (11.0, 7.0))


def test_start_close_to_a_wall_snaps_to_free_space():
    box = Box((6.0, 4.0), (2.0, 2.0), 0.0, 2.0, "crate")
    gp = GlobalPlanner(open_scenario([box]), ROBOT)
    start = np.array([4.6, 4.0])  # 0.4 m from the box, inside the 0.75 m inflation
    path = gp.plan(start, (1.5, 1.5))
    assert path.snapped_start is not None
    assert np.allclose(path.points[0], start)
    assert np.linalg.norm(path.snapped_start - start) < gp.inflation
    assert_collision_free(gp.grid, gp.occupied, path)


def test_replanning_around_a_blocker():
    gp = GlobalPlanner(open_scenario([], (14.0, 8.0)), ROBOT)
    start, goal = np.array([1.5, 4.0]), np.array([12.5, 4.0])
    first = gp.plan(start, goal)
    assert first.length == pytest.approx(11.0, abs=1e-6)  # straight across the open floor
    blocker = np.array([[7.0, y] for y in np.linspace(3.0, 5.0, 9)])  # e.g. LiDAR hits on a cart
    second = gp.replan(start, goal, blocker, radius=0.3)
    assert second.length > first.length + 0.5
    pts = second.waypoints(0.05)
    clearance = np.min(np.linalg.norm(pts[:, None, :] - blocker[None], axis=2))
    assert clearance >= 0.3 + gp.inflation - gp.resolution
    assert_collision_free(gp.grid, gp.occupied, second)
    with pytest.raises(PlanningError, match="temporary"):
        gp.plan(start, (7.0, 4.0))
    gp.clear_blocked()
    assert gp.plan(start, goal).length == pytest.approx(first.length)


@pytest.mark.parametrize("name", ["S1", "S2", "S3"])
def test_every_shipped_task_plans(name):
    scn = load_scenario(name)
    gp = GlobalPlanner(scn, ROBOT)
    for task in scn.tasks:
        path = gp.plan(task.start, task.goal)
        straight = math.dist(task.start[:2], task.goal)
        assert path.length >= straight - 1e-9
        assert path.length <= path.raw_length + 1e-9
        if path.snapped_start is None:  # exact end points instead of cell centres
            assert path.raw_length <= path.cell_length + 2 * gp.resolution
        assert np.allclose(path.points[0], task.start[:2]) and np.allclose(path.points[-1], task.goal)
        assert_collision_free(gp.grid, gp.occupied, path)


def test_waypoints_are_evenly_spaced_and_end_at_the_goal():
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.5]])
    path = Path(pts, pts, np.zeros((0, 2), int), 5.5)
    wp = path.waypoints(0.5)
    gaps = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert np.all(gaps <= 0.5 + 1e-9)
    assert np.allclose(wp[0], pts[0]) and np.array_equal(wp[-1], pts[-1])
    assert polyline_length(wp) == pytest.approx(5.5)
    assert len(wp) == 12


# ---- follower --------------------------------------------------------------------------
def test_follower_lookahead_advances_monotonically_and_ends_at_the_goal():
    scn = load_scenario("S1")
    gp = GlobalPlanner(scn, ROBOT)
    task = max(scn.tasks, key=lambda t: math.dist(t.start[:2], t.goal))
    path = gp.plan(task.start, task.goal)
    fol = WaypointFollower(path, lookahead=3.0)
    rng = np.random.default_rng(0)
    pos = np.asarray(task.start[:2], dtype=float)
    arc, progress, goals = [], [], []
    for _ in range(2000):
        g = fol.local_goal(*pos)
        goals.append(g)
        arc.append(fol.s)
        progress.append(fol.progress)
        if fol.done(*pos):
            break
        step = g - pos
        pos = pos + step / max(np.linalg.norm(step), 1e-9) * min(0.08, np.linalg.norm(step))
        pos = pos + rng.normal(0, 0.02, 2)  # the robot never tracks perfectly
    assert fol.done(*pos, tol=0.2)
    assert np.all(np.diff(arc) >= 0)
    assert np.all(np.diff(progress) >= 0) and 0.0 <= progress[0] and progress[-1] <= 1.0
    # the carrot's own arc length along the path never decreases either
    carrot = [min(s + 3.0, fol.length) for s in arc]
    assert np.all(np.diff(carrot) >= 0)
    assert np.array_equal(goals[-1], path.points[-1])  # exactly the goal at the end
    # while far away, the carrot sits 3 m of arc ahead of the projection
    fol2 = WaypointFollower(path, lookahead=3.0)
    g0 = fol2.local_goal(*task.start[:2])
    assert np.allclose(g0, fol2.point_at(fol2.s + 3.0))


def test_follower_does_not_jump_to_a_later_part_of_a_hairpin():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 1.0], [0.0, 1.0]])  # U-turn, legs 1 m apart
    fol = WaypointFollower(pts, lookahead=1.0)
    g = fol.local_goal(2.0, 0.6)  # nearer to the return leg, but that is 18 m of arc ahead
    assert fol.s == pytest.approx(2.0)
    assert np.allclose(g, [3.0, 0.0])
    assert not fol.done(2.0, 0.6)
    assert fol.progress == pytest.approx(2.0 / 21.0)


def test_the_batch_follower_gives_each_routes_carrot_as_the_follower_does():
    """BatchFollower (the training env's) against WaypointFollower on random paths with
    repeated points, robots wandering about them: the same carrots, progress and length left."""
    from services.planner.follower import BatchFollower

    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        batch, single = BatchFollower(5), []
        for i in range(5):
            pts = np.cumsum(rng.normal(0.0, 1.5, (int(rng.integers(1, 12)), 2)), axis=0)
            if len(pts) > 2 and rng.random() < 0.3:
                pts[2] = pts[1]  # a zero-length segment
            single.append(WaypointFollower(pts))
            batch.set(i, pts)
        for step in range(30):
            xy = np.array([f.points[min(step // 4, len(f.points) - 1)] + rng.normal(0.0, 0.5, 2) for f in single])
            goals, left = batch.local_goals(xy)
            for i, f in enumerate(single):
                g = f.local_goal(*xy[i])
                worst = max(worst, float(np.abs(g - goals[i]).max()), abs(f.s - batch.s[i]),
                            abs(f.length - min(f.s + f.lookahead, f.length) - left[i]))
    assert worst < 1e-12
    batch.clear(0)
    assert batch.local_goals(np.zeros((5, 2)))[1][0] == 0.0  # an inactive row has no route left
