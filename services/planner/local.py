"""The interface every local planner implements: DWA, TEB, and the SAC policy.

Once per control period a local planner gets a :class:`LocalContext` (the local goal,
the current twist and the LiDAR hit points, all in the body frame: x forward, y left)
and returns a body twist (vx [m/s], vy [m/s], wz [rad/s]) within the robot's limits;
the fuzzy controller turns it into the 8 wheel commands.

Pose equations used to move between frames (world pose (x, y, th)):
xdot = vx cos th - vy sin th,  ydot = vx sin th + vy cos th,  thdot = wz.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable, Protocol, TypeVar, runtime_checkable

import numpy as np
from services.common.recipe import read_yaml
from services.common.robot import ConfigError, RobotConfig
from services.sim.lidar import N_SECTORS, LidarConfig, denormalise, sector_points

T = TypeVar("T")


@dataclass
class LocalContext:
    """What a local planner sees at one control step."""

    goal: np.ndarray  # (2,) local goal in the BODY frame [m]
    twist: np.ndarray  # (3,) current body twist (vx [m/s], vy [m/s], wz [rad/s])
    points: np.ndarray  # (N, 2) LiDAR hit points in the body frame [m] (may be empty)
    obs: np.ndarray | None = None  # the 41-value policy state (unused by DWA/TEB)
    dt: float = 0.1  # control period [s]
    pose: np.ndarray | None = None  # (3,) odometry pose (x [m], y [m], th [rad]) in the world (DWA's mover tracker)
    movers: tuple[np.ndarray, np.ndarray] | None = None  # (mask (N,), velocities (N, 2)) of moving points, if tracked
    stamp: float | None = None  # [s] when the points were taken (the mover tracker's clock; None: dt per step)


@runtime_checkable
class LocalPlanner(Protocol):
    def reset(self) -> None: ...

    def act(self, ctx: LocalContext) -> np.ndarray: ...  # (vx, vy, wz) within the robot limits


class SectorView:
    """A local planner that sees only what the policy sees: the 36 sector clearances.

    Each step it replaces the LiDAR points with :func:`services.sim.lidar.sector_points`
    of the state's sectors (``ctx.obs[:36]``, denormalised with ``lidar``, the config the
    state was normalised with), so its obstacles are a function of the policy's state
    alone. The inner planner still takes the goal and the twist from the context: with a
    state that holds the measured twist too (the 48-value one, ``velocity_in_state``) its
    command is a function of that state, the imitation target a policy can fit exactly
    (``imitate --expert-view sectors``; ``eval --dwa-view sectors`` drives it). The pose
    is withheld as well, so an inner mover tracker has nothing to track: one state holds
    no motion.
    """

    def __init__(self, inner: LocalPlanner, robot: RobotConfig, per_sector: int = 1, lidar=None) -> None:
        if int(per_sector) != per_sector or per_sector < 1:
            raise ValueError(f"per_sector must be an integer >= 1, got {per_sector!r}")
        self.inner, self.robot, self.per_sector = inner, robot, int(per_sector)
        self.lidar = lidar if lidar is not None else LidarConfig()

    def reset(self) -> None:
        self.inner.reset()

    def act(self, ctx: LocalContext) -> np.ndarray:
        if ctx.obs is None:
            raise ValueError("SectorView needs the policy state in ctx.obs")
        clear = denormalise(np.asarray(ctx.obs[:N_SECTORS], dtype=float), self.lidar)
        pts = sector_points(self.robot, self.lidar, clear, self.per_sector)
        return self.inner.act(replace(ctx, points=pts, movers=None, pose=None))


# ---- frames ----------------------------------------------------------------------------
def to_body(pose, points_world) -> np.ndarray:
    """World points (N, 2) -> body frame of ``pose`` (x, y, th) [m]."""
    x, y, th = (float(v) for v in pose[:3])
    c, s = math.cos(th), math.sin(th)
    d = np.asarray(points_world, dtype=float).reshape(-1, 2) - (x, y)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def to_world(pose, points_body) -> np.ndarray:
    """Body-frame points (N, 2) of ``pose`` (x, y, th) -> world [m]."""
    x, y, th = (float(v) for v in pose[:3])
    c, s = math.cos(th), math.sin(th)
    p = np.asarray(points_body, dtype=float).reshape(-1, 2)
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], axis=1)


def integrate_twist(pose, twist, dt: float) -> np.ndarray:
    """World pose after holding a body twist for ``dt`` [s] (exact for a constant twist)."""
    x, y, th = (float(v) for v in pose[:3])
    vx, vy, wz = (float(v) for v in twist[:3])
    dx, dy = body_displacement(vx, vy, wz, dt)
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, th + wz * dt])


def body_displacement(vx: float, vy: float, wz: float, t: float) -> tuple[float, float]:
    """Displacement (dx, dy) [m] in the start body frame after a constant twist for t [s]."""
    a = wz * t
    if abs(a) < 1e-6:
        sa, ca1 = t * (1 - a * a / 6), t * (a / 2)  # sin(a)/wz, (1 - cos a)/wz
    else:
        sa, ca1 = math.sin(a) / wz, (1 - math.cos(a)) / wz
    return vx * sa - vy * ca1, vx * ca1 + vy * sa


def clip_twist(robot: RobotConfig, twist, previous=None, dt: float | None = None) -> np.ndarray:
    """Clip a twist to the robot's limits and, given ``previous`` and ``dt``, its accelerations."""
    v = np.clip(np.asarray(twist, dtype=float)[:3], -robot.limits, robot.limits)
    if previous is not None and dt is not None:
        step = np.array([robot.ax_max, robot.ay_max, robot.awz_max]) * dt
        prev = np.asarray(previous, dtype=float)[:3]
        v = np.clip(v, prev - step, prev + step)
        v = np.clip(v, -robot.limits, robot.limits)
    return v


# ---- parameter files ------------------------------------------------------------------
def load_params(cls: type[T], path: str | Path, overrides: dict[str, Any] | None = None) -> T:
    """A parameter dataclass from a YAML mapping, then ``overrides``; unknown keys fail."""
    raw = read_yaml(path, "parameter file not found") or {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of {cls.__name__} fields")
    raw.update(overrides or {})
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(f"{path}: unknown {cls.__name__} field(s) {', '.join(unknown)}")
    values = {}
    for name, v in raw.items():
        default = getattr(cls, name, None)
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"{path}: field '{name}' must be true or false, got {v!r}")
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ConfigError(f"{path}: field '{name}' must be a positive integer, got {v!r}")
        elif isinstance(default, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{path}: field '{name}' must be a finite number, got {v!r}")
            v = float(v)
        values[name] = v
    return cls(**values)


# ---- registry --------------------------------------------------------------------------
_FACTORIES: dict[str, Callable[..., LocalPlanner]] = {}


def register_local_planner(name: str, factory: Callable[..., LocalPlanner]) -> None:
    """Make ``make_local_planner(name, robot, **kw)`` call ``factory(robot, **kw)``."""
    _FACTORIES[name] = factory


def _lazy(path: str) -> Callable[..., LocalPlanner]:
    """A factory that imports ``module:Class`` on first use: the base imports no planner
    (no cycle), and TEB's scipy loads only for a TEB."""
    def factory(robot: RobotConfig, **kw: Any) -> LocalPlanner:
        module, cls = path.split(":")
        return getattr(importlib.import_module(module), cls)(robot, **kw)
    return factory


register_local_planner("dwa", _lazy("services.planner.dwa:DWAPlanner"))
register_local_planner("teb", _lazy("services.planner.teb:TEBPlanner"))


def local_planner_names() -> list[str]:
    return sorted(_FACTORIES)


def make_local_planner(name: str, robot: RobotConfig, **kw: Any) -> LocalPlanner:
    """A local planner by name ("dwa", "teb", and whatever else was registered)."""
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown local planner {name!r} (known: {', '.join(local_planner_names())})") from None
    return factory(robot, **kw)
