"""Membership functions of the fuzzy mode selector, with breakpoints from the geometry.

Inputs (computed from the command (vx, vy, wz), all non-negative, inf allowed):

- R_turn   = |vx| / |wz|  [m]   (inf when wz = 0): RU < R_min <= RR < R_far <= RI
- A_offset = atan2(|vy|, |vx|) [rad] in [0, pi/2]: AZ ~ 0, AR <= d_max, AU, AL ~ pi/2
- E_ratio  = |vy| / |wz| [m]   (0 when vy = 0, inf when only wz = 0): it compares the
  lateral kinetic energy M vy^2 / 2 with the rotational one I wz^2 / 2; they are equal
  at E_ratio = sqrt(I / M) = r_eq. RL (rotation leading) below, TL above.

Breakpoints (every crossover where two sets are both 0.5 sits on a geometric fact):

- R: RU / RR cross at R_min (inner wheel exactly at the steering limit), RR / RI at
  R_far = (L/2) / tan(d_straight): beyond it the SM front wheels steer less than
  d_straight, i.e. nearly straight. Ramps are +-``ramp`` (relative) around each.
- A: AZ / AR at a_zero, AR / AU at the steering limit d_max, AU / AL at pi/2 - a_zero.
  Ramps are +-a_zero/2 at the ends and +-``angle_ramp`` around d_max.
- E: RL / TL at r_eq, ramp +-``ramp`` (relative).

Trapezoids are used throughout (wide flat tops give stable regions); a trapezoid with
b == c is a triangle, shoulders use a = b = -inf or c = d = inf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.robot import RobotConfig

INF = math.inf


@dataclass(frozen=True)
class Trapezoid:
    """mu(x) = 0 below a, rises to 1 on [a, b], 1 on [b, c], falls to 0 on [c, d]."""

    a: float
    b: float
    c: float
    d: float

    def __call__(self, x: float) -> float:
        if x < self.b:
            return 0.0 if x <= self.a else (x - self.a) / (self.b - self.a)
        if x <= self.c:
            return 1.0
        if x >= self.d:
            return 0.0
        return (self.d - x) / (self.d - self.c)

    def batch(self, x: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # unused branches
            rise = np.where(x <= self.a, 0.0, (x - self.a) / (self.b - self.a))
            fall = np.where(x >= self.d, 0.0, (self.d - x) / (self.d - self.c))
        return np.where(x < self.b, rise, np.where(x <= self.c, 1.0, fall))


@dataclass(frozen=True)
class FuzzySettings:
    """Tunable shape of the membership functions (breakpoints come from the robot)."""

    ramp: float = 0.2  # relative half-width of the R and E ramps around a crossover
    straight_deg: float = 4.0  # [deg] SM front steering below which motion is "straight"
    zero_deg: float = 3.0  # [deg] A_offset crossover AZ/AR and AU/AL (from 90 deg)
    angle_ramp_deg: float = 4.0  # [deg] half-width of the AR/AU ramp around d_max


@dataclass(frozen=True)
class MembershipSets:
    """The named fuzzy sets of the three inputs, in rule-table order."""

    R: dict[str, Trapezoid]  # RU, RR, RI
    A: dict[str, Trapezoid]  # AZ, AR, AU, AL
    E: dict[str, Trapezoid]  # RL, TL

    @classmethod
    def from_robot(cls, robot: RobotConfig, s: FuzzySettings = FuzzySettings()) -> "MembershipSets":
        k = s.ramp
        r_min = robot.r_min
        r_far = (robot.wheelbase / 2) / math.tan(math.radians(s.straight_deg))
        a0 = math.radians(s.zero_deg)
        dm = robot.steer_limit
        ar = math.radians(s.angle_ramp_deg)
        half = math.pi / 2
        r_eq = robot.energy_radius
        return cls(
            R={
                "RU": Trapezoid(-INF, -INF, r_min * (1 - k), r_min * (1 + k)),
                "RR": Trapezoid(r_min * (1 - k), r_min * (1 + k), r_far * (1 - k), r_far * (1 + k)),
                "RI": Trapezoid(r_far * (1 - k), r_far * (1 + k), INF, INF),
            },
            A={
                "AZ": Trapezoid(-INF, -INF, a0 / 2, 1.5 * a0),
                "AR": Trapezoid(a0 / 2, 1.5 * a0, dm - ar, dm + ar),
                "AU": Trapezoid(dm - ar, dm + ar, half - 1.5 * a0, half - a0 / 2),
                "AL": Trapezoid(half - 1.5 * a0, half - a0 / 2, INF, INF),
            },
            E={
                "RL": Trapezoid(-INF, -INF, r_eq * (1 - k), r_eq * (1 + k)),
                "TL": Trapezoid(r_eq * (1 - k), r_eq * (1 + k), INF, INF),
            },
        )


def fuzzy_inputs(vx: float, vy: float, wz: float) -> tuple[float, float, float]:
    """(R_turn, A_offset, E_ratio) of one command, no division errors at zeros."""
    ax, ay, aw = abs(vx), abs(vy), abs(wz)
    r = ax / aw if aw > 0.0 else INF
    a = math.atan2(ay, ax)
    e = 0.0 if ay == 0.0 else (ay / aw if aw > 0.0 else INF)
    return r, a, e


def fuzzy_inputs_batch(cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`fuzzy_inputs` over commands of shape (N, 3)."""
    ax, ay, aw = np.abs(cmd[:, 0]), np.abs(cmd[:, 1]), np.abs(cmd[:, 2])
    safe_w = np.where(aw > 0.0, aw, 1.0)
    with np.errstate(over="ignore"):  # a tiny wz gives inf, as in the scalar path
        r = np.where(aw > 0.0, ax / safe_w, INF)
        e = np.where(ay == 0.0, 0.0, np.where(aw > 0.0, ay / safe_w, INF))
    a = np.arctan2(ay, ax)
    return r, a, e


def plot_memberships(robot: RobotConfig, out: str, settings: FuzzySettings = FuzzySettings()) -> None:
    """Save a PNG with every membership function of the three inputs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = MembershipSets.from_robot(robot, settings)
    r_far = (robot.wheelbase / 2) / math.tan(math.radians(settings.straight_deg))
    axes_spec = [
        ("R_turn = |vx/wz| [m]", sets.R, np.linspace(0, 1.6 * r_far, 800), 1.0,
         {"R_min": robot.r_min, "R_far": r_far}),
        ("A_offset = atan|vy/vx| [deg]", sets.A, np.linspace(0, np.pi / 2, 800), 180 / np.pi,
         {"d_max": robot.steer_limit}),
        ("E_ratio = |vy/wz| [m]", sets.E, np.linspace(0, 4 * robot.energy_radius, 800), 1.0,
         {"r_eq": robot.energy_radius}),
    ]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8))
    for ax, (title, group, xs, scale, marks) in zip(axes, axes_spec):
        for name, mf in group.items():
            ax.plot(xs * scale, mf.batch(xs), label=name, lw=2)
        for label, x in marks.items():
            ax.axvline(x * scale, color="grey", ls="--", lw=1)
            ax.text(x * scale, 1.05, f"{label}={x * scale:.2f}", ha="center", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.set_ylim(-0.02, 1.15)
        ax.legend(loc="center right", fontsize=8)
    fig.suptitle(f"Fuzzy membership functions ({robot.name})")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
