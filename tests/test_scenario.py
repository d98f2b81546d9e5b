"""Scenarios: shipped S1-S3 are solvable, maps round-trip, bad files fail clearly, CLI."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from services.cli import main
from services.common.robot import ConfigError, default_robot
from services.sim.layouts import N_TASKS, plan_inflation, random_layout, start_clearance
from services.sim.occupancy import Grid, distance_field, rasterise, reachable
from services.sim.scenario import SCENARIO_DIR, SHIPPED, Scenario, load_scenario


@pytest.fixture(scope="module")
def robot():
    return default_robot()


@pytest.fixture(scope="module")
def shipped() -> dict[str, Scenario]:
    return {name: load_scenario(name) for name in SHIPPED}


def assert_solvable(scn: Scenario, robot) -> None:
    """Every start fits the robot at any heading; every goal is flood-fill reachable."""
    starts = np.array([t.start[:2] for t in scn.tasks])
    assert np.all(distance_field(scn, starts) >= start_clearance(robot))
    grid = rasterise(scn, 0.2, plan_inflation(robot))
    for t in scn.tasks:
        region = reachable(grid, np.array(t.start[:2]))
        r, c = grid.to_cell(np.array(t.goal))
        assert region[r, c], f"{scn.name}: goal {t.goal} unreachable from {t.start}"


# ---- shipped scenarios -----------------------------------------------------------------
@pytest.mark.parametrize("name, n", [("S1", 30), ("S2", 33), ("S3", 27)])
def test_shipped_task_counts(shipped, name, n):
    scn = shipped[name]
    assert scn.name == name and len(scn.tasks) == n == N_TASKS[name]
    assert scn.description and scn.map == f"{name}_map.yaml"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_tasks_are_solvable(shipped, robot, name):
    assert_solvable(shipped[name], robot)


def test_s3_has_movers_and_walls(shipped):
    assert {d.type for d in shipped["S3"].dynamic} == {"worker", "cart"}
    assert len(shipped["S3"].boxes()) > len(shipped["S3"].boxes(with_boundary=False))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_obstacle_has_a_name(shipped, name):
    """A collision reports what it hit: an obstacle saved with an empty name gets one."""
    scn = shipped[name]
    names = [o.name for o in scn.static] + [d.name for d in scn.dynamic]
    assert all(names) and len(set(names)) == len(names)


@pytest.mark.parametrize("name", SHIPPED)
def test_ros_maps_match_and_round_trip(shipped, tmp_path, name):
    scn = shipped[name]
    grid = Grid.load_ros(SCENARIO_DIR / scn.map)
    fresh = rasterise(scn, grid.resolution, 0.0)
    assert grid.origin == pytest.approx(scn.bounds[:2]) and grid.shape == fresh.shape
    assert np.mean(grid.occupied != fresh.occupied) < 1e-3
    grid.save_ros(tmp_path / "copy.yaml")
    again = Grid.load_ros(tmp_path / "copy.yaml")
    np.testing.assert_array_equal(again.occupied, grid.occupied)
    assert again.origin == pytest.approx(grid.origin) and again.resolution == grid.resolution


def test_scenario_file_round_trip(shipped, tmp_path):
    shipped["S3"].save(tmp_path / "s3.yaml")
    assert load_scenario(tmp_path / "s3.yaml").to_dict() == shipped["S3"].to_dict()


# ---- malformed files -----------------------------------------------------------------
BAD_FILES = {
    "missing_bounds": ("name: x\nstatic: []\n", "bounds"),
    "string_size": ("bounds: [0, 0, 10, 10]\nstatic:\n  - {type: box, center: [1, 1], size: big}\n",
                    "static[0].size"),
    "string_in_size": ("bounds: [0, 0, 10, 10]\nstatic:\n  - {type: box, center: [1, 1], size: [1, wide]}\n",
                       "static[0].size"),
    "unknown_type": ("bounds: [0, 0, 10, 10]\nstatic:\n  - {type: pyramid, center: [1, 1]}\n", "static[0].type"),
    "unknown_mover": ("bounds: [0, 0, 10, 10]\ndynamic:\n  - {type: robot, waypoints: [[1, 1], [2, 2]], speed: 1}\n",
                      "dynamic[0].type"),
    "start_outside": ("bounds: [0, 0, 10, 10]\ntasks:\n  - {start: [11, 5, 0], goal: [5, 5]}\n", "tasks[0].start"),
    "goal_outside": ("bounds: [0, 0, 10, 10]\ntasks:\n  - {start: [1, 5, 0], goal: [5, -1]}\n", "tasks[0].goal"),
    "bad_yaml": ("bounds: [0, 0, 10\nstatic: {\n", "YAML"),
    "not_mapping": ("- 1\n- 2\n", "mapping"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_malformed_scenario_names_file_and_field(tmp_path, case):
    text, field = BAD_FILES[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "nope.yaml")


# ---- CLI ---------------------------------------------------------------------------
def test_cli_list(capsys):
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name, n in N_TASKS.items():
        line = next(line for line in out.splitlines() if line.startswith(name))
        assert f" {n} " in line


def test_cli_show_png(tmp_path, capsys):
    out = tmp_path / "s3.png"
    assert main(["scenario", "show", "S3", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_cli_show_json_and_path(tmp_path, capsys, shipped):
    assert main(["scenario", "show", "S1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bounds"] == [0.0, 0.0, 30.0, 20.0] and len(data["tasks"]) == 30 and data["static"]
    path = tmp_path / "mine.yaml"
    path.write_text(textwrap.dedent("""\
        name: mine
        bounds: [0, 0, 8, 6]
        static: [{type: cylinder, center: [4, 3], radius: 0.5}]
        dynamic: [{type: cart, waypoints: [[1, 1], [6, 1]], speed: 0.5}]
        tasks: [{start: [1.5, 4.5, 0.0], goal: [6.5, 4.5]}]
    """))
    assert main(["scenario", "show", str(path), "--json", "--out", str(tmp_path / "mine.png")]) == 0
    printed = capsys.readouterr().out
    data = json.loads(printed[printed.index("{"):])
    assert data["name"] == "mine" and data["dynamic"][0]["type"] == "cart"
    assert (tmp_path / "mine.png").is_file()


@pytest.mark.parametrize("content", [None, "bounds: [0, 0]\n", "bounds: [0, 0, 10\nstatic: {\n"])
def test_cli_bad_name_or_file_exits_2(content, capsys, tmp_path):
    target = "S9"
    if content is not None:
        target = str(tmp_path / "bad.yaml")
        (tmp_path / "bad.yaml").write_text(content)
    assert main(["scenario", "show", target, "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1


# ---- random layouts ----------------------------------------------------------------
def test_random_layout_is_seeded(robot):
    a = random_layout(np.random.default_rng(5), robot).to_dict()
    b = random_layout(np.random.default_rng(5), robot).to_dict()
    c = random_layout(np.random.default_rng(6), robot).to_dict()
    assert a == b and a != c


@pytest.mark.parametrize("seed", range(8))
def test_random_layout_has_a_reachable_task(robot, seed):
    scn = random_layout(np.random.default_rng(seed), robot, n_tasks=2)
    assert len(scn.tasks) == 2
    assert_solvable(scn, robot)


def test_structure_zero_draws_the_floors_of_before(robot):
    """structure = 0 consumes no extra random numbers: the same pool as without the option."""
    a = [random_layout(np.random.default_rng(s), robot, n_tasks=2).to_dict() for s in range(4)]
    b = [random_layout(np.random.default_rng(s), robot, n_tasks=2, structure=0.0).to_dict() for s in range(4)]
    assert a == b


@pytest.mark.parametrize("seed", range(12))
def test_industrial_features_have_their_aisles_and_doors(robot, seed):
    from services.sim.layouts import industrial_feature

    rng = np.random.default_rng(seed)
    bounds = (0.0, 0.0, float(rng.uniform(10, 16)), float(rng.uniform(10, 16)))
    parts = industrial_feature(rng, bounds)
    assert parts
    kinds = {p.name.split("_")[0] for p in parts}
    assert len(kinds) == 1 and kinds <= {"row", "door", "grid"}
    for p in parts:  # inside the floor
        pts = p.corners() if hasattr(p, "corners") else np.array([getattr(p, "center", None) or p.start,
                                                                    getattr(p, "end", None) or p.center])
        assert np.all(pts >= -1e-9) and np.all(pts[:, 0] <= bounds[2] + 1e-9) and np.all(pts[:, 1] <= bounds[3] + 1e-9)
    if kinds == {"row"} and len(parts) > 1:  # aisles 2.2-3.4 m between neighbouring rows
        axis = 1 if parts[0].size[0] > parts[0].size[1] else 0
        c = sorted(p.center[axis] for p in parts)
        depth = min(parts[0].size)
        assert all(2.2 - 1e-9 <= b - a - depth <= 3.4 + 1e-9 for a, b in zip(c, c[1:]))
    if kinds == {"door"}:  # the wall leaves at least one door of 2-3 m
        axis = 1 if abs(parts[0].end[1] - parts[0].start[1]) > 1e-9 else 0
        spans = sorted((min(w.start[axis], w.end[axis]), max(w.start[axis], w.end[axis])) for w in parts)
        gaps = [b[0] - a[1] for a, b in zip(spans, spans[1:])]
        ends = [spans[0][0], bounds[2 + axis] - spans[-1][1]]
        assert max(gaps + ends) >= 2.0 - 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_structured_layouts_stay_solvable(robot, seed):
    scn = random_layout(np.random.default_rng(seed), robot, n_tasks=2, dist_range=(3.0, 12.0), structure=1.0)
    assert len(scn.tasks) == 2
    assert_solvable(scn, robot)
