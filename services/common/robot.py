"""Robot parameters: the one home of every geometric and dynamic fact of the robot.

The values live in ``robot.yaml`` beside this file; another robot is another YAML or
TOML file passed to :meth:`RobotConfig.load`. Everything else (kinematics, fuzzy
breakpoints, URDF, planners, limits) is derived from a :class:`RobotConfig`.

Body frame: x forward, y left, z up. Wheel order everywhere: fl, fr, rl, rr.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import yaml

DEFAULT_ROBOT_FILE = Path(__file__).with_name("robot.yaml")
WHEELS = ("fl", "fr", "rl", "rr")


class ConfigError(ValueError):
    """A configuration file is missing, malformed or has an invalid field."""


@dataclass(frozen=True)
class RobotConfig:
    """Geometry, mass and limits of a 4WISD robot (units in the field comments)."""

    name: str
    wheelbase: float  # L [m]
    track: float  # W [m]
    wheel_radius: float  # [m]
    wheel_width: float  # [m]
    mass: float  # M [kg]
    body_height: float  # [m]
    body_clearance: float  # [m]
    footprint_length: float  # [m]
    footprint_width: float  # [m]
    steer_limit_deg: float  # [deg] SM / OM steering limit
    steer_range_deg: float  # [deg] mechanical steering range
    steer_rate_deg: float  # [deg/s]
    vx_max: float  # [m/s]
    vy_max: float  # [m/s]
    wz_max: float  # [rad/s]
    ax_max: float  # [m/s^2]
    ay_max: float  # [m/s^2]
    awz_max: float  # [rad/s^2]
    wheel_speed_max: float  # [m/s]

    # ---- loading -----------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> "RobotConfig":
        """Load a robot from a YAML or TOML file (default: the shipped robot)."""
        path = Path(path) if path is not None else DEFAULT_ROBOT_FILE
        if not path.is_file():
            raise ConfigError(f"{path}: robot config file not found")
        try:
            text = path.read_text()
            raw = tomllib.loads(text) if path.suffix == ".toml" else yaml.safe_load(text)
        except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot parse: {exc}") from exc
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: expected a mapping of robot fields")
        raw.update(overrides)
        return cls.from_dict(raw, source=str(path))

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "<dict>") -> "RobotConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {', '.join(unknown)}")
        missing = sorted(names - set(raw))
        if missing:
            raise ConfigError(f"{source}: missing field(s) {', '.join(missing)}")
        values: dict[str, Any] = {}
        for f in fields(cls):
            v = raw[f.name]
            if f.name == "name":
                values[f.name] = str(v)
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{source}: field '{f.name}' must be a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v) or v <= 0.0:
                raise ConfigError(f"{source}: field '{f.name}' must be finite and > 0, got {v}")
            values[f.name] = v
        cfg = cls(**values)
        if cfg.steer_limit_deg >= 90.0 or cfg.steer_limit_deg > cfg.steer_range_deg:
            raise ConfigError(
                f"{source}: field 'steer_limit_deg' must be < 90 and <= steer_range_deg"
            )
        if cfg.steer_range_deg < 90.0:
            raise ConfigError(f"{source}: field 'steer_range_deg' must be >= 90 (lateral mode)")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ---- derived geometry --------------------------------------------------------
    @property
    def steer_limit(self) -> float:
        """SM / OM steering limit [rad]."""
        return math.radians(self.steer_limit_deg)

    @property
    def steer_range(self) -> float:
        """Mechanical steering range [rad], symmetric about 0."""
        return math.radians(self.steer_range_deg)

    @property
    def steer_rate(self) -> float:
        """Max steering rate [rad/s]."""
        return math.radians(self.steer_rate_deg)

    @property
    def spin_radius(self) -> float:
        """R_spin = sqrt((L/2)^2 + (W/2)^2) [m]: wheel distance from the centre."""
        return math.hypot(self.wheelbase / 2, self.track / 2)

    @property
    def r_min(self) -> float:
        """Minimum SM turning radius [m], the inner wheels exactly at the steering limit.

        The ICR sits on the body y axis at distance R; the inner front wheel at
        (L/2, W/2) points perpendicular to the ray from the ICR, so
        tan(d_inner) = (L/2) / (R - W/2)  =>  R_min = W/2 + (L/2) / tan(d_max).
        """
        return self.track / 2 + (self.wheelbase / 2) / math.tan(self.steer_limit)

    @property
    def inertia(self) -> float:
        """Yaw moment of inertia I = M (L^2 + W^2) / 12 [kg m^2] (the method's)."""
        return self.mass * (self.wheelbase**2 + self.track**2) / 12.0

    @property
    def energy_radius(self) -> float:
        """|vy / wz| at which lateral and rotational kinetic energy are equal [m].

        M vy^2 / 2 = I wz^2 / 2  =>  |vy / wz| = sqrt(I / M).
        """
        return math.sqrt(self.inertia / self.mass)

    @property
    def limits(self) -> np.ndarray:
        """Body twist limits (vx_max, vy_max, wz_max)."""
        return np.array([self.vx_max, self.vy_max, self.wz_max])

    @cached_property
    def wheel_xy(self) -> np.ndarray:
        """Wheel contact positions in the body frame, shape (4, 2), order fl fr rl rr."""
        a, b = self.wheelbase / 2, self.track / 2
        return np.array([[a, b], [a, -b], [-a, b], [-a, -b]], dtype=float)


def default_robot() -> RobotConfig:
    """The shipped robot (``robot.yaml``)."""
    return RobotConfig.load()
