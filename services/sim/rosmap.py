"""A ROS map_server map (YAML + PGM) as a scenario: the deployment map of site training.

The occupied cells (darker than ``occupied_thresh``) become boxes: each row's runs of
occupied cells, merged with the run of the same columns in the rows above, so a wall
of the map is one box, not hundreds:

    run (row i, cols a..b) continues the box of row i-1 with cols a..b, else opens one;
    box = centre (x0 + (a + b + 1) res / 2, y0 + (i0 + i1 + 1) res / 2),
          size ((b - a + 1) res, (i1 - i0 + 1) res)

The bounds are the image's extent. A map holds no tasks and no movers: site training
draws its own start-goal pairs (:func:`services.task.vector.site_pool`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.common.recipe import read_yaml
from services.common.robot import ConfigError
from services.sim.occupancy import Grid
from services.sim.scenario import Box, Scenario, load_scenario

MAX_BOXES = 20_000  # a map that needs more is too fine-grained for the fast backend's ray casts


def is_ros_map(raw: object) -> bool:
    """Whether a parsed YAML file is a map_server map (``image`` and ``resolution``)."""
    return isinstance(raw, dict) and "image" in raw and "resolution" in raw


def grid_boxes(grid: Grid) -> list[Box]:
    """The occupied cells of ``grid`` as axis-aligned boxes (row runs merged down the rows)."""
    occ, res = grid.occupied, grid.resolution
    x0, y0 = grid.origin
    open_: dict[tuple[int, int], int] = {}  # (a, b) column run -> first row of its box
    boxes: list[Box] = []

    def close(a: int, b: int, r0: int, r1: int) -> None:
        boxes.append(Box(((a + b + 1) * res / 2 + x0, (r0 + r1 + 1) * res / 2 + y0), ((b - a + 1) * res, (r1 - r0 + 1) * res)))

    for i in range(occ.shape[0] + 1):
        runs: set[tuple[int, int]] = set()
        if i < occ.shape[0]:
            row = np.concatenate([[False], occ[i], [False]])
            edges = np.flatnonzero(row[1:] != row[:-1])
            runs = {(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])}
        for run in list(open_):
            if run not in runs:
                close(run[0], run[1], open_.pop(run), i - 1)
        for run in runs:
            open_.setdefault(run, i)
        if len(boxes) > MAX_BOXES:
            raise ConfigError(f"the map needs more than {MAX_BOXES} boxes: use a coarser map or a scenario YAML")
    return boxes


def scenario_of_ros_map(yaml_path: str | Path) -> Scenario:
    """The scenario of a map_server map: its occupied cells as boxes, its extent as bounds."""
    path = Path(yaml_path)
    try:
        grid = Grid.load_ros(path)
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: not a readable ROS map ({type(exc).__name__}: {exc})") from None
    h, w = grid.shape
    x0, y0 = grid.origin
    bounds = (float(x0), float(y0), float(x0 + w * grid.resolution), float(y0 + h * grid.resolution))
    return Scenario(path.stem, bounds, static=grid_boxes(grid), map=path.name, source=str(path),
                    description=f"ROS map {path.name}, {w} x {h} cells of {grid.resolution:g} m")


def load_site(ref: str | Path) -> Scenario:
    """A deployment map: a shipped scenario name, a scenario YAML or a ROS map_server YAML."""
    p = Path(ref)
    if p.suffix in (".yaml", ".yml") and p.is_file() and is_ros_map(read_yaml(p)):
        return scenario_of_ros_map(p)
    return load_scenario(ref)
