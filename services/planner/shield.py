"""Safety shield: the admissible command nearest to what a learned policy asks for.

A learned local policy has no guarantee of clearance; the shield gives it one with the
same footprint check DWA uses, and changes nothing while the policy's command is safe:

1. the policy's command ``a`` and, as fall-backs, ``a`` scaled by 3/4, 1/2, 1/4 and a
   dynamic window around the current twist (``dynamic_window``), all projected onto
   what the fuzzy controller's motion mode will really drive (``target_wheels_batch``);
2. each held for ``horizon`` seconds (``predict_trajectories``); admissible when the
   footprint keeps ``safety_margin`` from every LiDAR point, or, already closer than
   that, does not get closer than 90 % of the clearance it has now (so it can back out);
3. the admissible command of least normalised distance to the request

       u* = argmin_{u admissible} sum_k ((u_k - a_k) / u_max,k)^2

   (``a`` itself when it is admissible); none admissible: the one with most clearance.

With ``fallback: dwa`` (``--shield dwa``) step 3 is DWA instead: a request that fails the
check hands the robot to :class:`~services.planner.dwa.DWAPlanner` for ``hold`` seconds
(renewed while the policy's requests keep failing), and the policy drives again after.
The nearest admissible command keeps the robot safe but often holds it still where the
policy keeps asking for the blocked direction; DWA, planning to the same local goal,
drives it round the obstacle.

``shield.yaml`` holds the parameters (:class:`ShieldParams`). The method's hierarchy
(SAC -> fuzzy) has no such layer; ``swervenav eval --shield [on|dwa]`` measures what it adds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.robot import ConfigError, RobotConfig
from services.fuzzy.controller import ModeSelector, target_wheels_batch
from services.planner.clearance import (footprint_clearance, predict_trajectories, rollout_clearance, split_movers,
                                        thin_points, track_movers)
from services.planner.dwa import DWAPlanner, dynamic_window  # the shield's fallback is DWA itself
from services.planner.local import LocalContext, load_params
from services.planner.movers import MoverTracker

DEFAULT_PARAMS = Path(__file__).with_name("shield.yaml")
SCALES = (1.0, 0.75, 0.5, 0.25)  # the request itself first, then slower along the same direction
FALLBACKS = ("nearest", "dwa")
SHIELD_MODES = ("off", "on", "dwa")  # on: shield.yaml's fallback; dwa: the DWA fallback


@dataclass(frozen=True)
class ShieldParams:
    """Shield settings (units in the comments); defaults in ``shield.yaml``."""

    horizon: float = 1.5  # [s] a command must stay clear if held this long
    sim_dt: float = 0.1  # [s] forward simulation step
    n_vx: int = 9  # fallback window samples of vx
    n_vy: int = 7  # ... of vy
    n_wz: int = 7  # ... of wz
    vx_min: float = -0.2  # [m/s] slowest (reverse) fallback vx
    safety_margin: float = 0.1  # [m] least footprint clearance of an admissible command
    voxel: float = 0.05  # [m] LiDAR points thinned to one per voxel
    fallback: str = "nearest"  # what replaces a failing request: "nearest" admissible command | "dwa"
    hold: float = 2.0  # [s] fallback "dwa": how long DWA drives after a failing request
    predict_movers: bool = True  # check moving clusters where they will be (MoverTracker; needs ctx.pose)

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> "ShieldParams":
        return load_params(cls, path or DEFAULT_PARAMS, overrides)


class SafetyShield:
    """``filter(ctx, a)``: ``a`` when it keeps clear, else the nearest command that does."""

    def __init__(self, robot: RobotConfig, params: ShieldParams | None = None, **overrides: Any):
        self.robot = robot
        self.params = p = params or ShieldParams.load(**overrides)
        if p.fallback not in FALLBACKS:
            raise ConfigError(f"shield fallback must be one of {', '.join(FALLBACKS)}, got {p.fallback!r}")
        if not p.hold >= 0.0:
            raise ConfigError(f"shield hold must be >= 0 s, got {p.hold!r}")
        self.times = np.arange(1, int(round(p.horizon / p.sim_dt)) + 1) * p.sim_dt  # (K,) [s]
        self.half = (robot.footprint_length / 2, robot.footprint_width / 2)  # [m]
        self.reach = max(robot.vx_max, robot.vy_max) * p.horizon + math.hypot(*self.half) + p.safety_margin
        self.scale = np.array([robot.vx_max, robot.vy_max, robot.wz_max])
        self.selector = ModeSelector(robot)
        self.tracker = MoverTracker() if p.predict_movers else None
        # the DWA fallback gets the shield's movers with the context: one tracker sees every step
        self.dwa = DWAPlanner(robot, predict_movers=False) if p.fallback == "dwa" else None
        self.interventions = 0  # steps whose command the shield changed
        self.steps = 0
        self.held = 0  # fallback "dwa": control steps DWA still drives

    def reset(self) -> None:
        """A new goal: the policy drives again."""
        self.held = 0
        if self.tracker is not None:
            self.tracker.reset()

    def filter(self, ctx: LocalContext, action: np.ndarray) -> np.ndarray:
        """The command to send instead of ``action`` (vx, vy, wz) at this step."""
        p = self.params
        a = np.asarray(action, dtype=float)[:3]
        self.steps += 1
        if not np.all(np.isfinite(a)):  # not the shield's to mend: the caller drops it (no command)
            return a.copy()
        ctx = track_movers(ctx, self.tracker)  # once per step, for the DWA fallback too
        static, mover, vel = split_movers(ctx)
        pts = thin_points(static, p.voxel, self.reach)
        if len(pts) or len(mover):
            now = float(footprint_clearance(np.zeros(3), np.vstack([pts, mover]), *self.half))
            floor = min(p.safety_margin, 0.9 * now)
            safe = self._clearance(a[None], pts, mover, vel)[0] >= floor  # the common case: one roll-out
        else:
            safe = True
        if self.dwa is not None:
            if not safe:
                self.held = max(1, math.ceil(p.hold / ctx.dt - 1e-9))
            if self.held == 0:
                return a.copy()
            self.held -= 1
            self.interventions += 1
            return self.dwa.act(ctx)
        if safe:
            return a.copy()
        self.interventions += 1
        window = dynamic_window(self.robot, p, np.asarray(ctx.twist, dtype=float)[:3], ctx.dt)
        requests = np.vstack([np.outer(SCALES[1:], a), window])
        clear = self._clearance(requests, pts, mover, vel)
        admissible = clear >= floor
        if not admissible.any():
            return requests[int(np.argmax(clear))].copy()
        gap = (((requests - a) / self.scale) ** 2).sum(axis=1)
        return requests[int(np.argmin(np.where(admissible, gap, np.inf)))].copy()

    def _clearance(self, requests: np.ndarray, pts: np.ndarray, mover: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """(S,) least footprint clearance [m] over the horizon of what each request really drives."""
        driven = target_wheels_batch(self.selector, requests)[4]
        return rollout_clearance(predict_trajectories(driven, self.times), self.times, pts, mover, vel, *self.half)

    def describe(self) -> dict[str, Any]:
        return asdict(self.params)


def shield_wanted(mode: bool | str | None) -> bool:
    """Whether a ``--shield`` value asks for a shield (None, False and "off" do not)."""
    return mode not in (None, False, "off")


def make_shield(robot: RobotConfig, mode: bool | str | None, **overrides: Any) -> SafetyShield | None:
    """The shield a ``--shield`` value asks for: off (None, False, "off"), shield.yaml's
    fallback (True, "on"), or DWA as the fallback ("dwa"); ``overrides`` go to its params."""
    if not shield_wanted(mode):
        return None
    if mode in (True, "on"):
        return SafetyShield(robot, **overrides)
    if mode == "dwa":
        return SafetyShield(robot, fallback="dwa", **overrides)
    raise ConfigError(f"--shield must be one of {', '.join(SHIELD_MODES)}, got {mode!r}")
