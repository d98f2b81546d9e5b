"""What a world backend reports about one robot after a step (both backends)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RobotState:
    """True state of one robot; body-frame twist and accelerations, world-frame pose."""

    x: float = 0.0  # [m]
    y: float = 0.0  # [m]
    yaw: float = 0.0  # [rad]
    vx: float = 0.0  # [m/s] body frame
    vy: float = 0.0  # [m/s]
    wz: float = 0.0  # [rad/s]
    ax: float = 0.0  # [m/s^2] body-frame linear acceleration (what an IMU measures, no gravity)
    ay: float = 0.0  # [m/s^2]
    steer: np.ndarray = field(default_factory=lambda: np.zeros(4))  # [rad] measured, fl fr rl rr
    speed: np.ndarray = field(default_factory=lambda: np.zeros(4))  # [m/s] measured rim speeds
    drag: np.ndarray = field(default_factory=lambda: np.zeros(4))  # [m/s] kinematics.drag per wheel
    collision: str | None = None  # name of the obstacle touched this step, if any
    struck: bool = False  # ... and it was the other body's doing (services.sim.movers.struck)

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    @property
    def twist(self) -> np.ndarray:
        return np.array([self.vx, self.vy, self.wz])
