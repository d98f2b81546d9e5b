"""Scenario files: an industrial floor, its obstacles, moving workers and carts, tasks.

A scenario is a YAML file (see ``scenarios/S1.yaml``)::

    name: S1
    description: warehouse with shelving aisles
    bounds: [xmin, ymin, xmax, ymax]            # [m], the floor; walls enclose it
    static:                                     # fixed obstacles
      - {type: box, center: [x, y], size: [sx, sy], yaw: 0.0, height: 2.0, name: shelf_1}
      - {type: cylinder, center: [x, y], radius: 0.3, height: 3.0, name: pillar_1}
      - {type: wall, start: [x, y], end: [x, y], thickness: 0.2, height: 2.0}
    dynamic:                                    # kinematic bodies looping over waypoints
      - {type: worker, radius: 0.3, waypoints: [[x, y], ...], speed: 0.8}   # cylinder
      - {type: cart, size: [1.2, 0.8], waypoints: [[x, y], ...], speed: 0.5} # box
    movers: reactive                            # or blind, or {mode: reactive, worker: {...}, cart: {...}}
    tasks:                                      # start pose [x, y, yaw(rad)], goal [x, y]
      - {start: [x, y, yaw], goal: [x, y]}
    map: S1_map.yaml                            # optional ROS map_server map (YAML + PGM)

``movers`` says how workers and carts move (:mod:`services.sim.movers`): ``reactive``
(default) workers keep their distance from the robot and carts stop for it; ``blind``
ones follow their loops whatever stands in the way (a stress setting).

Every geometric primitive becomes, for ray casting and collision checks, a set of
segments (box and wall outlines) or circles; :meth:`Scenario.geometry` returns them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from services.common.recipe import read_yaml
from services.common.robot import ConfigError
from services.sim.movers import MODES as MOVER_MODES
from services.sim.movers import MoverSettings

SCENARIO_DIR = Path(__file__).with_name("scenarios")
MAX_SIDE = 500.0  # [m] longest floor side accepted: far above S1-S3 (<= 30 m) and any one factory hall;
#                  the planner's 0.1 m grid is already 25 M cells there (1e12 at 1e5 m: a MemoryError)
SHIPPED = ("S1", "S2", "S3")


@dataclass(frozen=True)
class Box:
    center: tuple[float, float]
    size: tuple[float, float]  # full extents along its own x, y [m]
    yaw: float = 0.0  # [rad]
    height: float = 2.0  # [m]
    name: str = ""

    def corners(self) -> np.ndarray:
        """(4, 2) corners counter-clockwise."""
        hx, hy = self.size[0] / 2, self.size[1] / 2
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)


@dataclass(frozen=True)
class Cylinder:
    center: tuple[float, float]
    radius: float
    height: float = 2.0
    name: str = ""


@dataclass(frozen=True)
class Wall:
    start: tuple[float, float]
    end: tuple[float, float]
    thickness: float = 0.2
    height: float = 2.0
    name: str = ""

    def as_box(self) -> Box:
        (x0, y0), (x1, y1) = self.start, self.end
        length = math.hypot(x1 - x0, y1 - y0)
        return Box(((x0 + x1) / 2, (y0 + y1) / 2), (length + self.thickness, self.thickness),
                   math.atan2(y1 - y0, x1 - x0), self.height, self.name)


@dataclass(frozen=True)
class Dynamic:
    """A worker (cylinder of ``radius``) or cart (box of ``size``) looping over waypoints."""

    type: str  # "worker" | "cart"
    waypoints: tuple[tuple[float, float], ...]
    speed: float  # [m/s]
    radius: float = 0.3
    size: tuple[float, float] = (1.2, 0.8)
    name: str = ""

    def loop_length(self) -> float:
        pts = np.asarray(self.waypoints + self.waypoints[:1])
        return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """(x, y, heading) at time t [s] along the closed waypoint loop."""
        pts = np.asarray(self.waypoints + self.waypoints[:1], dtype=float)
        seg = np.diff(pts, axis=0)
        lens = np.linalg.norm(seg, axis=1)
        total = lens.sum()
        if total <= 0 or self.speed <= 0:
            return float(pts[0, 0]), float(pts[0, 1]), 0.0
        s = (self.speed * t) % total
        i = int(np.searchsorted(np.cumsum(lens), s, side="right"))
        i = min(i, len(lens) - 1)
        s0 = s - (np.cumsum(lens)[i] - lens[i])
        p = pts[i] + seg[i] * (s0 / max(lens[i], 1e-9))
        return float(p[0]), float(p[1]), math.atan2(seg[i, 1], seg[i, 0])


@dataclass(frozen=True)
class Task:
    start: tuple[float, float, float]  # x [m], y [m], yaw [rad]
    goal: tuple[float, float]  # x [m], y [m]


@dataclass
class Scenario:
    name: str
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax [m]
    static: list[Box | Cylinder | Wall] = field(default_factory=list)
    dynamic: list[Dynamic] = field(default_factory=list)
    tasks: list[Task] = field(default_factory=list)
    description: str = ""
    map: str | None = None
    source: str = "<memory>"
    movers: MoverSettings = field(default_factory=MoverSettings)

    def with_movers(self, mode: str) -> "Scenario":
        """This scenario with its movers ``reactive`` or ``blind`` (their parameters kept)."""
        return replace(self, movers=replace(self.movers, mode=mode))

    # ---- geometry ------------------------------------------------------------------
    def boxes(self, with_boundary: bool = True) -> list[Box]:
        out = [o.as_box() if isinstance(o, Wall) else o for o in self.static if not isinstance(o, Cylinder)]
        if with_boundary:
            out += self.boundary_walls()
        return out

    def cylinders(self) -> list[Cylinder]:
        return [o for o in self.static if isinstance(o, Cylinder)]

    def boundary_walls(self, thickness: float = 0.2) -> list[Box]:
        x0, y0, x1, y1 = self.bounds
        t = thickness
        w, h = x1 - x0, y1 - y0
        return [
            Box(((x0 + x1) / 2, y0 - t / 2), (w + 2 * t, t), 0.0, 2.0, "wall_south"),
            Box(((x0 + x1) / 2, y1 + t / 2), (w + 2 * t, t), 0.0, 2.0, "wall_north"),
            Box((x0 - t / 2, (y0 + y1) / 2), (t, h), 0.0, 2.0, "wall_west"),
            Box((x1 + t / 2, (y0 + y1) / 2), (t, h), 0.0, 2.0, "wall_east"),
        ]

    def segments(self) -> np.ndarray:
        """Static outline segments (S, 4) as x0, y0, x1, y1 (boxes, walls, boundary)."""
        segs = []
        for b in self.boxes():
            c = b.corners()
            segs.append(np.hstack([c, np.roll(c, -1, axis=0)]))
        return np.vstack(segs) if segs else np.zeros((0, 4))

    def circles(self) -> np.ndarray:
        """Static circles (C, 3) as x, y, r."""
        return np.array([[*c.center, c.radius] for c in self.cylinders()]).reshape(-1, 3)

    def dynamic_state(self, t: float) -> list[tuple[Dynamic, float, float, float]]:
        return [(d, *d.pose_at(t)) for d in self.dynamic]

    def to_dict(self) -> dict[str, Any]:
        def prim(o):
            kind = {Box: "box", Cylinder: "cylinder", Wall: "wall"}[type(o)]
            return {"type": kind, **asdict(o)}

        return {
            "name": self.name,
            "description": self.description,
            "bounds": list(self.bounds),
            "static": [prim(o) for o in self.static],
            "dynamic": [asdict(d) for d in self.dynamic],
            **({"movers": self.movers.to_dict()} if self.movers != MoverSettings() else {}),
            "tasks": [{"start": list(t.start), "goal": list(t.goal)} for t in self.tasks],
            **({"map": self.map} if self.map else {}),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(_plain(self.to_dict()), sort_keys=False, default_flow_style=None, width=120))


def _plain(x: Any) -> Any:
    """Tuples -> lists, numpy scalars -> floats, for YAML/JSON dumps."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


# ---- loading with errors that name the field ------------------------------------------
class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {where}: {msg}")

    def num(self, d: dict, key: str, where: str, default: float | None = None, positive: bool = False) -> float:
        if key not in d:
            if default is None:
                raise self.fail(where, f"missing field '{key}'")
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(f"{where}.{key}", f"must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(f"{where}.{key}", f"must be > 0, got {v}")
        return float(v)

    def vec(self, d: dict, key: str, where: str, n: int) -> tuple[float, ...]:
        if key not in d:
            raise self.fail(where, f"missing field '{key}'")
        v = d[key]
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.fail(f"{where}.{key}", f"must be a list of {n} numbers, got {v!r}")
        return tuple(self.num({f"{key}[{j}]": x}, f"{key}[{j}]", where) for j, x in enumerate(v))

    def mapping(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            raise self.fail(where, f"must be a mapping, got {type(v).__name__}")
        return v


def parse_scenario(raw: Any, source: str = "<dict>") -> Scenario:
    r = _Reader(source)
    raw = r.mapping(raw, "top level")
    bounds = r.vec(raw, "bounds", "scenario", 4)
    if bounds[2] <= bounds[0] or bounds[3] <= bounds[1]:
        raise r.fail("scenario.bounds", "xmax/ymax must exceed xmin/ymin")
    if max(bounds[2] - bounds[0], bounds[3] - bounds[1]) > MAX_SIDE:
        raise r.fail("scenario.bounds", f"the floor is {bounds[2] - bounds[0]:g} x {bounds[3] - bounds[1]:g} m, "
                                        f"beyond the limit of {MAX_SIDE:g} m a side (MAX_SIDE)")
    static: list[Box | Cylinder | Wall] = []
    for i, o in enumerate(raw.get("static") or []):
        w = f"static[{i}]"
        o = r.mapping(o, w)
        kind = o.get("type")
        name = str(o.get("name") or f"{kind}_{i}")  # an empty name too: a collision must say what it hit
        if kind == "box":
            static.append(Box(r.vec(o, "center", w, 2), tuple(max(x, 0) for x in r.vec(o, "size", w, 2)),
                              r.num(o, "yaw", w, 0.0), r.num(o, "height", w, 2.0, True), name))
            if min(static[-1].size) <= 0:
                raise r.fail(f"{w}.size", "must be > 0")
        elif kind == "cylinder":
            static.append(Cylinder(r.vec(o, "center", w, 2), r.num(o, "radius", w, positive=True),
                                   r.num(o, "height", w, 2.0, True), name))
        elif kind == "wall":
            static.append(Wall(r.vec(o, "start", w, 2), r.vec(o, "end", w, 2),
                               r.num(o, "thickness", w, 0.2, True), r.num(o, "height", w, 2.0, True), name))
        else:
            raise r.fail(f"{w}.type", f"must be box, cylinder or wall, got {kind!r}")
    dynamic = []
    for i, o in enumerate(raw.get("dynamic") or []):
        w = f"dynamic[{i}]"
        o = r.mapping(o, w)
        kind = o.get("type")
        if kind not in ("worker", "cart"):
            raise r.fail(f"{w}.type", f"must be worker or cart, got {kind!r}")
        wps = o.get("waypoints")
        if not isinstance(wps, list) or len(wps) < 2:
            raise r.fail(f"{w}.waypoints", "must be a list of at least 2 [x, y] points")
        pts = tuple(r.vec({f"waypoints[{j}]": p}, f"waypoints[{j}]", w, 2) for j, p in enumerate(wps))
        dynamic.append(Dynamic(kind, pts, r.num(o, "speed", w, positive=True),
                               r.num(o, "radius", w, 0.3, True),
                               r.vec(o, "size", w, 2) if "size" in o else (1.2, 0.8),
                               str(o.get("name") or f"{kind}_{i}")))
    tasks = []
    for i, t in enumerate(raw.get("tasks") or []):
        w = f"tasks[{i}]"
        t = r.mapping(t, w)
        start, goal = r.vec(t, "start", w, 3), r.vec(t, "goal", w, 2)
        for label, (x, y) in (("start", start[:2]), ("goal", goal)):
            if not (bounds[0] <= x <= bounds[2] and bounds[1] <= y <= bounds[3]):
                raise r.fail(f"{w}.{label}", f"({x}, {y}) is outside the bounds {list(bounds)}")
        tasks.append(Task(start, goal))
    mp = raw.get("map")
    if mp is not None and not isinstance(mp, str):
        raise r.fail("scenario.map", "must be a file name")
    try:
        movers = MoverSettings.parse(raw.get("movers"))
    except ValueError as e:
        raise r.fail("scenario", str(e)) from None
    return Scenario(str(raw.get("name", Path(source).stem)), bounds, static, dynamic, tasks,
                    str(raw.get("description", "")), mp, source, movers)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (S1, S2, S3) or any scenario YAML file; a suffix
    ``:blind`` or ``:reactive`` sets its movers (and names it so: ``S3:blind``)."""
    ref, mode = str(name_or_path), None
    base, sep, tail = ref.rpartition(":")
    if sep and tail in MOVER_MODES:
        ref, mode = base, tail
    p = Path(ref)
    if ref in SHIPPED:
        p = SCENARIO_DIR / f"{ref}.yaml"
    scn = parse_scenario(read_yaml(p, f"scenario not found (shipped: {', '.join(SHIPPED)}, or a YAML path)"), str(p))
    if mode is not None:
        scn = scn.with_movers(mode)
        scn.name = f"{scn.name}:{mode}"
    return scn


def base_name(ref: str) -> str:
    """``S3`` of ``S3:blind``: the scenario a reference names, without its movers' mode."""
    base, sep, tail = str(ref).rpartition(":")
    return base if sep and tail in MOVER_MODES else str(ref)
