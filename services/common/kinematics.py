"""4WISD wheel kinematics: body twist <-> 8 wheel commands, Jacobian, drag, modes.

Wheel i sits at (x_i, y_i) in the body frame (fl, fr, rl, rr). A rigid twist
t = (vx, vy, wz) moves its contact point with velocity

    v_i = A_i t,   A_i = [[1, 0, -y_i],
                          [0, 1,  x_i]]

A wheel steered to d_i and rolling at signed rim speed s_i moves at s_i u(d_i),
u(d) = (cos d, sin d). The inverse (twist -> wheels) is d_i = atan2(v_iy, v_ix),
s_i = |v_i|, folded into the steering range (flip by pi, reverse the speed).

Forward kinematics is the least-squares twist of any wheel state,

    t* = argmin_t sum_i |A_i t - s_i u(d_i)|^2 = J(d) s,
    J(d) = (A^T A)^-1 A^T U(d)   (3x4),

and because the wheels sit symmetrically, A^T A = diag(4, 4, 4 R_spin^2), so

    J = 1/4 [ cos d_i ; sin d_i ; (x_i sin d_i - y_i cos d_i) / R_spin^2 ].

**Drag** is what no rigid twist explains: the residual r_i = s_i u(d_i) - A_i t* per
wheel [m/s]; it is zero exactly when the wheels are kinematically consistent, and a
wheel with |r_i| > 0 scrubs sideways over the floor.

Motion modes (Wang et al.) each have a feasible set of twists:

- SM (steering): ICR on the body y axis, vy = 0, |vx| >= R_min |wz|.
- OM (oblique / crab): wz = 0, |atan(vy / vx)| <= d_max.
- LM (lateral): vx = 0, wz = 0, all wheels at 90 deg.
- RM (rotation): vx = vy = 0, spin about the centre, wheels tangent to R_spin.

Everything is vectorised: twists have shape (..., 3), wheel angles and speeds (..., 4).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from services.common.robot import RobotConfig


class Mode(IntEnum):
    """Motion modes, in the order of the method's tables."""

    SM = 0
    OM = 1
    LM = 2
    RM = 3


MODE_NAMES = tuple(m.name for m in Mode)
_HALF_PI = np.pi / 2


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def wheel_velocities(robot: RobotConfig, twist: np.ndarray) -> np.ndarray:
    """Contact point velocities v_i = A_i t, shape (..., 4, 2)."""
    t = np.asarray(twist, dtype=float)
    x, y = robot.wheel_xy[:, 0], robot.wheel_xy[:, 1]
    vx = t[..., 0:1] - t[..., 2:3] * y
    vy = t[..., 1:2] + t[..., 2:3] * x
    return np.stack([vx, vy], axis=-1)


def fold(steer: np.ndarray, speed: np.ndarray, limit: float = _HALF_PI) -> tuple[np.ndarray, np.ndarray]:
    """Flip angles beyond +-limit by pi with the speed reversed (an equivalent command).

    d -> d - pi sign(d), s -> -s, applied where |d| > limit (d first wrapped to [-pi, pi)).
    """
    d = wrap_angle(steer)
    s = np.asarray(speed, dtype=float)
    flip = np.abs(d) > limit + 1e-12
    d = np.where(flip, d - np.pi * np.sign(d), d)
    return d, np.where(flip, -s, s)


def optimise_steering(
    steer: np.ndarray, speed: np.ndarray, current: np.ndarray, steer_range: float = _HALF_PI
) -> tuple[np.ndarray, np.ndarray]:
    """Pick, per wheel, the equivalent target (d, s) or (d +- pi, -s) nearest to ``current``.

    Candidates outside the mechanical range [-steer_range, steer_range] are excluded,
    so at exactly +-90 deg a wheel steering from -80 deg goes to -90, not +90.
    """
    d0, s0 = fold(steer, speed, steer_range)
    cur = np.asarray(current, dtype=float)
    best_d, best_s = d0, s0
    best_cost = np.abs(d0 - cur)
    for shift in (-np.pi, np.pi):
        d = d0 + shift
        ok = np.abs(d) <= steer_range + 1e-9
        cost = np.where(ok, np.abs(d - cur), np.inf)
        better = cost < best_cost - 1e-12
        best_d = np.where(better, d, best_d)
        best_s = np.where(better, -s0, best_s)
        best_cost = np.where(better, cost, best_cost)
    return best_d, best_s


def inverse(robot: RobotConfig, twist: np.ndarray, fallback_steer: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Twist -> (steer (..., 4) [rad], speed (..., 4) [m/s]), angles folded to +-90 deg.

    A wheel at rest has no direction; it takes ``fallback_steer`` (default 0).
    """
    v = wheel_velocities(robot, twist)
    speed = np.hypot(v[..., 0], v[..., 1])
    steer = np.arctan2(v[..., 1], v[..., 0])
    if fallback_steer is None:
        fallback_steer = np.zeros_like(steer)
    steer = np.where(speed > 1e-12, steer, np.broadcast_to(fallback_steer, steer.shape))
    return fold(steer, speed)


def jacobian(robot: RobotConfig, steer: np.ndarray) -> np.ndarray:
    """J(d), shape (..., 3, 4): least-squares twist = J(d) @ speeds."""
    d = np.asarray(steer, dtype=float)
    x, y = robot.wheel_xy[:, 0], robot.wheel_xy[:, 1]
    c, s = np.cos(d), np.sin(d)
    rows = [c / 4.0, s / 4.0, (x * s - y * c) / (4.0 * robot.spin_radius**2)]
    return np.stack(rows, axis=-2)


def forward(robot: RobotConfig, steer: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Least-squares body twist (..., 3) of any wheel state."""
    return np.einsum("...ij,...j->...i", jacobian(robot, steer), np.asarray(speed, dtype=float))


def drag(robot: RobotConfig, steer: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Per-wheel drag |s_i u(d_i) - A_i t*| [m/s], shape (..., 4); zero iff consistent."""
    d = np.asarray(steer, dtype=float)
    s = np.asarray(speed, dtype=float)
    actual = np.stack([s * np.cos(d), s * np.sin(d)], axis=-1)
    rigid = wheel_velocities(robot, forward(robot, d, s))
    return np.linalg.norm(actual - rigid, axis=-1)


def total_drag(robot: RobotConfig, steer: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Drag of the whole robot: sqrt(sum_i |r_i|^2) [m/s], shape (...)."""
    return np.sqrt(np.sum(drag(robot, steer, speed) ** 2, axis=-1))


# ---- motion modes --------------------------------------------------------------------
def clip_to_limits(robot: RobotConfig, twist: np.ndarray) -> np.ndarray:
    """Scale a twist uniformly so that every component is within its limit.

    Uniform scaling keeps the twist inside every mode's feasible set (they are cones).
    """
    t = np.asarray(twist, dtype=float)
    ratio = np.max(np.abs(t) / robot.limits, axis=-1, keepdims=True)
    return t / np.maximum(ratio, 1.0)


def _project_cone(a: np.ndarray, b: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean projection of (a, b) onto the double cone |b| <= k |a|.

    Outside the cone the nearest point lies on the ray b = sigma k a,
    sigma = sign(a b) (sign(b) when a = 0): t = (a + sigma k b) / (1 + k^2).
    """
    inside = np.abs(b) <= k * np.abs(a)
    # sign(a) sign(b), not sign(a b): the product underflows to 0 for tiny a, b
    sigma = np.where((a != 0) & (b != 0), np.sign(a) * np.sign(b), np.where(b >= 0, 1.0, -1.0))
    t = (a + sigma * k * b) / (1.0 + k * k)
    return np.where(inside, a, t), np.where(inside, b, sigma * k * t)


def project(robot: RobotConfig, mode: Mode | np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Nearest twist in ``mode``'s feasible set (limits applied first), shape (..., 3).

    SM projects (vx, R_min wz) onto the cone |R_min wz| <= |vx| (both are wheel
    speeds in m/s, so the metric is fair); OM projects (vx, vy) onto
    |vy| <= tan(d_max) |vx|; LM keeps vy; RM keeps wz.
    """
    t = clip_to_limits(robot, twist)
    vx, vy, wz = t[..., 0], t[..., 1], t[..., 2]
    zero = np.zeros_like(vx)
    r = robot.r_min
    sm_vx, sm_w = _project_cone(vx, r * wz, 1.0)
    om_vx, om_vy = _project_cone(vx, vy, np.tan(robot.steer_limit))
    candidates = np.stack(
        [
            np.stack([sm_vx, zero, sm_w / r], axis=-1),
            np.stack([om_vx, om_vy, zero], axis=-1),
            np.stack([zero, vy, zero], axis=-1),
            np.stack([zero, zero, wz], axis=-1),
        ],
        axis=0,
    )
    m = np.asarray(mode, dtype=int)
    out = np.take_along_axis(
        np.moveaxis(candidates, 0, -1), np.broadcast_to(m, vx.shape)[..., None, None], axis=-1
    )[..., 0]
    return out


def mode_steer_shape(robot: RobotConfig, mode: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Each mode's wheel angles for a (projected) twist, also defined at zero speed.

    SM: d_i = atan2(x_i wz, vx - y_i wz) (0 when at rest); OM: d = atan(vy / vx) for
    all; LM: pi/2 for all; RM: tangent to the spin circle, atan2(x_i, -y_i).
    """
    t = np.asarray(twist, dtype=float)
    m = np.asarray(mode, dtype=int)[..., None]
    x, y = robot.wheel_xy[:, 0], robot.wheel_xy[:, 1]
    vx, vy, wz = t[..., 0:1], t[..., 1:2], t[..., 2:3]
    sm = np.arctan2(x * wz, vx - y * wz)
    om = np.arctan2(vy, vx) + 0.0 * x
    lm = np.full(sm.shape, _HALF_PI)
    rm = np.broadcast_to(np.arctan2(x, -y), sm.shape)
    shape = np.select([m == Mode.SM, m == Mode.OM, m == Mode.LM], [sm, om, lm], rm)
    return fold(shape, np.ones_like(shape))[0]


def mode_wheels(robot: RobotConfig, mode: np.ndarray, twist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project ``twist`` onto ``mode`` and return (steer, speed, projected twist).

    The wheel speeds are the rigid-body ones, s_i = u(d_i) . (A_i t), so the command is
    consistent (drag 0) by construction; angles follow the mode's shape at rest.
    """
    t = project(robot, mode, twist)
    steer = mode_steer_shape(robot, mode, t)
    v = wheel_velocities(robot, t)
    speed = v[..., 0] * np.cos(steer) + v[..., 1] * np.sin(steer)
    return steer, speed, t
