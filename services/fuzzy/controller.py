"""Fuzzy motion-mode controller: (vx, vy, wz) -> mode, memberships, 8 wheel commands.

Pure core of ``services/fuzzy``. Three layers:

1. :class:`ModeSelector` - the method's two-level Mamdani system, stateless, with a
   scalar path (pure ``math``, a few microseconds) and a vectorised numpy path for
   batches (training); a test keeps both identical.
2. Mode equations - the chosen mode's feasible projection of the command and its
   rigid-body wheel commands (:func:`services.common.kinematics.mode_wheels`).
3. :class:`FuzzyController` - adds what the paper leaves as future work: hysteresis
   and a minimum dwell against mode chatter, and a :class:`TransitionSupervisor`
   that holds wheel speeds back while the wheels steer into place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common import kinematics as kin
from services.common.kinematics import MODE_NAMES, Mode
from services.common.robot import RobotConfig
from services.fuzzy.membership import (
    FuzzySettings,
    MembershipSets,
    fuzzy_inputs,
    fuzzy_inputs_batch,
)
from services.fuzzy.rules import A_SETS, E_SETS, FIRST_LEVEL, R_SETS, SECOND_LEVEL

_N_MODES = len(Mode)


class ModeSelector:
    """Two-level Mamdani mode selection (min/max inference, mean of maximum)."""

    def __init__(self, robot: RobotConfig, settings: FuzzySettings = FuzzySettings()):
        self.robot = robot
        self.sets = MembershipSets.from_robot(robot, settings)
        self._r = [self.sets.R[n] for n in R_SETS]
        self._a = [self.sets.A[n] for n in A_SETS]
        self._e = [self.sets.E[n] for n in E_SETS]
        # Rule tables as index lists: first[i_r][i_a] -> m1, second[i_e][m1] -> m.
        self._first = [[int(FIRST_LEVEL[r][a]) for a in A_SETS] for r in R_SETS]
        self._second = [[int(SECOND_LEVEL[e][Mode(m)]) for m in range(_N_MODES)] for e in E_SETS]

    def degrees(self, vx: float, vy: float, wz: float) -> list[float]:
        """Membership degree of each output mode (SM, OM, LM, RM) for one command."""
        r, a, e = fuzzy_inputs(vx, vy, wz)
        mr = [f(r) for f in self._r]
        ma = [f(a) for f in self._a]
        me = [f(e) for f in self._e]
        m1 = [0.0] * _N_MODES
        for i, row in enumerate(self._first):
            ri = mr[i]
            if ri == 0.0:  # most rows do not fire; skip them
                continue
            for j, m in enumerate(row):
                w = ri if ri < ma[j] else ma[j]
                if w > m1[m]:
                    m1[m] = w
        out = [0.0] * _N_MODES
        for i, row in enumerate(self._second):
            ei = me[i]
            if ei == 0.0:
                continue
            for k, m in enumerate(row):
                w = ei if ei < m1[k] else m1[k]
                if w > out[m]:
                    out[m] = w
        return out

    def select(self, vx: float, vy: float, wz: float) -> tuple[Mode, list[float]]:
        """(mode of largest degree, all degrees) for one command."""
        deg = self.degrees(vx, vy, wz)
        return Mode(max(range(_N_MODES), key=deg.__getitem__)), deg

    def degrees_batch(self, cmd: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`degrees`: commands (N, 3) -> degrees (N, 4)."""
        cmd = np.atleast_2d(np.asarray(cmd, dtype=float))
        r, a, e = fuzzy_inputs_batch(cmd)
        mr = np.stack([f.batch(r) for f in self._r], axis=1)  # (N, 3)
        ma = np.stack([f.batch(a) for f in self._a], axis=1)  # (N, 4)
        me = np.stack([f.batch(e) for f in self._e], axis=1)  # (N, 2)
        fire1 = np.minimum(mr[:, :, None], ma[:, None, :])  # (N, 3, 4)
        first = np.array(self._first)
        m1 = np.stack([np.where(first == m, fire1, 0.0).max(axis=(1, 2)) for m in range(_N_MODES)], 1)
        fire2 = np.minimum(me[:, :, None], m1[:, None, :])  # (N, 2, 4)
        second = np.array(self._second)
        return np.stack([np.where(second == m, fire2, 0.0).max(axis=(1, 2)) for m in range(_N_MODES)], 1)

    def select_batch(self, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(modes (N,), degrees (N, 4)); argmax ties go to the first mode, as in :meth:`select`."""
        deg = self.degrees_batch(cmd)
        return np.argmax(deg, axis=1), deg


def mode_wheels_one(robot: RobotConfig, mode: Mode, vx: float, vy: float, wz: float) -> tuple[list[float], list[float], tuple[float, float, float]]:
    """Scalar twin of :func:`kinematics.mode_wheels` for one command (pure ``math``).

    Same equations: limit scaling, projection on the mode's feasible cone, the mode's
    wheel angles, rigid-body speeds s_i = u(d_i) . (A_i t), folded to +-90 deg.
    """
    g = _geometry(robot)
    ratio = max(abs(vx) / g.vx_max, abs(vy) / g.vy_max, abs(wz) / g.wz_max, 1.0)
    vx, vy, wz = vx / ratio, vy / ratio, wz / ratio
    if mode == Mode.SM:
        r = g.r_min
        a, b = _cone_one(vx, r * wz, 1.0)
        vx, vy, wz = a, 0.0, b / r
    elif mode == Mode.OM:
        vx, vy = _cone_one(vx, vy, g.tan_limit)
        wz = 0.0
    elif mode == Mode.LM:
        vx, wz = 0.0, 0.0
    else:
        vx, vy = 0.0, 0.0
    steer, speed = [], []
    for x, y in g.wheels:
        wx, wy = vx - wz * y, vy + wz * x
        if mode == Mode.SM:
            d = math.atan2(x * wz, vx - y * wz)
        elif mode == Mode.OM:
            d = math.atan2(vy, vx)
        elif mode == Mode.LM:
            d = math.pi / 2
        else:
            d = math.atan2(x, -y)
        d = (d + math.pi) % (2 * math.pi) - math.pi
        if abs(d) > math.pi / 2 + 1e-12:
            d -= math.copysign(math.pi, d)
        steer.append(d)
        speed.append(wx * math.cos(d) + wy * math.sin(d))
    return steer, speed, (vx, vy, wz)


@dataclass(frozen=True)
class _Geometry:
    """Plain-float copy of the robot facts the scalar path needs (no numpy per call)."""

    vx_max: float
    vy_max: float
    wz_max: float
    r_min: float
    tan_limit: float
    wheels: tuple[tuple[float, float], ...]


_GEOMETRY: dict[int, tuple[RobotConfig, _Geometry]] = {}


def _geometry(robot: RobotConfig) -> _Geometry:
    hit = _GEOMETRY.get(id(robot))
    if hit is not None and hit[0] is robot:
        return hit[1]
    g = _Geometry(
        robot.vx_max, robot.vy_max, robot.wz_max, robot.r_min, math.tan(robot.steer_limit),
        tuple((float(x), float(y)) for x, y in robot.wheel_xy),
    )
    _GEOMETRY[id(robot)] = (robot, g)
    return g


def _cone_one(a: float, b: float, k: float) -> tuple[float, float]:
    """Scalar :func:`kinematics._project_cone`."""
    if abs(b) <= k * abs(a):
        return a, b
    if a != 0 and b != 0:  # not sign(a * b): the product underflows to 0 for tiny a, b
        sigma = math.copysign(1.0, a) * math.copysign(1.0, b)
    else:
        sigma = 1.0 if b >= 0 else -1.0
    t = (a + sigma * k * b) / (1.0 + k * k)
    return t, sigma * k * t


@dataclass
class WheelCommand:
    """Output of the controller for one command (angles [rad], speeds [m/s])."""

    mode: Mode
    memberships: dict[str, float]
    steer: list[float]
    speed: list[float]
    twist: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {
            "mode": self.mode.name,
            "memberships": self.memberships,
            "steer": list(self.steer),
            "speed": list(self.speed),
            "twist": list(self.twist),
        }


def check_command(vx: float, vy: float, wz: float) -> None:
    """Raise ValueError unless all three components are finite real numbers."""
    try:
        if math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz):
            return
    except TypeError:
        pass
    for name, v in (("vx", vx), ("vy", vy), ("wz", wz)):
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")


def target_wheels(selector: ModeSelector, vx: float, vy: float, wz: float, mode: Mode | None = None) -> WheelCommand:
    """Steady-state wheel command of one body command (no transition state)."""
    check_command(vx, vy, wz)
    chosen, deg = selector.select(vx, vy, wz)
    mode = chosen if mode is None else mode
    steer, speed, twist = mode_wheels_one(selector.robot, mode, vx, vy, wz)
    return WheelCommand(mode, dict(zip(MODE_NAMES, deg)), steer, speed, twist)


def target_wheels_batch(selector: ModeSelector, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`target_wheels`: (modes, degrees, steer, speed, twist) for (N, 3)."""
    cmd = np.atleast_2d(np.asarray(cmd, dtype=float))
    modes, deg = selector.select_batch(cmd)
    steer, speed, twist = kin.mode_wheels(selector.robot, modes, cmd)
    return modes, deg, steer, speed, twist


@dataclass
class SupervisorSettings:
    """Transition supervisor: a misaligned wheel is only driven as fast as it may scrub."""

    slip_tol: float = 0.02  # [m/s] largest sideways scrub speed allowed on any wheel
    over_step: bool = True  # bound the scrub averaged over the control step (False: at its start, stricter)


class TransitionSupervisor:
    """Rate-limits steering and holds wheel speeds back until the wheels are in place.

    It keeps an estimate d of the real steering angles (advanced at the steering rate,
    or replaced by measurements). A wheel rolling at s while pointing e_i off its
    target scrubs sideways at about |s_i| sin(e_i); for a target (d*, s*) it commands

        scale = min(1, slip_tol / max_i |s*_i| sin(e_i))
        s_cmd = scale * s*

    with e_i the misalignment averaged over the control step: the wheel closes a gap
    D_i = |d*_i - d_i| at the steering rate, r = steer_rate dt per step, so

        e_i = D_i^2 / (2 r)   if D_i <= r   (aligned within the step)
        e_i = D_i - r / 2     otherwise,        capped at pi/2.

    (sin is concave, so the step-mean scrub |s| mean sin e(t) <= |s| sin(mean e).)
    During a mode change the wheels are held (almost) still until they have steered
    into place, the step-mean drag of every wheel stays below ``slip_tol``, and a
    command that moves the steering by a few degrees is driven at full speed while the
    wheels follow. ``over_step=False`` bounds the scrub at the step's start instead,
    e_i = D_i: stricter, it slows every small re-steer (the behaviour before 2026-12).
    """

    def __init__(self, robot: RobotConfig, settings: SupervisorSettings = SupervisorSettings(), n: int | None = None):
        self.robot = robot
        self.settings = settings
        self.shape = (4,) if n is None else (n, 4)  # one robot, or a batch of n
        self.steer = np.zeros(self.shape)

    def reset(self, steer: np.ndarray | None = None) -> None:
        self.steer = np.zeros(self.shape) if steer is None else np.array(steer, dtype=float)

    def step(self, target_steer: np.ndarray, target_speed: np.ndarray, dt: float,
             measured_steer: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One control step -> (steering command, speed command) for the wheels.

        Works on one robot (4,) or a batch (N, 4); the scale is per robot.
        """
        if measured_steer is not None:
            self.steer = np.array(measured_steer, dtype=float)
        d_t, s_t = kin.optimise_steering(target_steer, target_speed, self.steer, self.robot.steer_range)
        gap = np.abs(d_t - self.steer)
        step = self.robot.steer_rate * dt
        if self.settings.over_step and step > 0:
            err = np.where(gap <= step, gap * gap / (2.0 * step), gap - 0.5 * step)
        else:
            err = gap
        err = np.minimum(err, np.pi / 2)
        slip = np.max(np.abs(s_t) * np.sin(err), axis=-1, keepdims=True)
        scale = np.where(slip > self.settings.slip_tol, self.settings.slip_tol / np.maximum(slip, 1e-12), 1.0)
        speed = scale * s_t
        # The wheels move towards the target at the steering rate during this step.
        self.steer = self.steer + np.clip(d_t - self.steer, -step, step)
        return d_t, speed


@dataclass
class ControllerSettings:
    """Stateful behaviour beyond the paper (``paper_exact`` turns it all off)."""

    accel_limit: bool = True  # rate-limit the commanded twist to the robot's ax/ay/awz_max
    hysteresis: float = 0.15  # degree margin a new mode needs over the current one
    min_dwell: float = 0.5  # [s] minimum time in a mode before switching
    supervisor: SupervisorSettings = field(default_factory=SupervisorSettings)
    paper_exact: bool = False  # no accel limit, no hysteresis, no dwell, no supervisor


    @classmethod
    def with_dwell(cls, min_dwell: float | None, **kw) -> "ControllerSettings":
        """Settings with ``min_dwell`` [s] if given (a policy's, a command line's), else the default."""
        return cls(**kw) if min_dwell is None else cls(min_dwell=float(min_dwell), **kw)


class FuzzyController:
    """Mode selection + hysteresis/dwell + transition supervisor, one command per step."""

    def __init__(self, robot: RobotConfig, settings: ControllerSettings = ControllerSettings(),
                 fuzzy: FuzzySettings = FuzzySettings()):
        self.robot = robot
        self.settings = settings
        self.selector = ModeSelector(robot, fuzzy)
        self.supervisor = TransitionSupervisor(robot, settings.supervisor)
        self.mode = Mode.SM
        self._dwell = math.inf
        self.switches = 0
        self.twist = (0.0, 0.0, 0.0)  # last rate-limited command [m/s, m/s, rad/s] (0 without the accel limit)
        self._dv = (robot.ax_max, robot.ay_max, robot.awz_max)

    @property
    def dwell_left(self) -> float:
        """[s] time before the dwell lets the controller leave its mode: max(min_dwell - dwell, 0).

        0 once free to switch: after a reset (dwell = inf), with ``min_dwell`` 0, or
        ``paper_exact`` (no dwell). The next :meth:`step` adds its dt first, so it may
        switch when this is at most that dt (and the hysteresis margin is met).
        """
        if self.settings.paper_exact:
            return 0.0
        return max(self.settings.min_dwell - self._dwell, 0.0)

    def reset(self, steer: np.ndarray | None = None) -> None:
        self.mode, self._dwell, self.switches = Mode.SM, math.inf, 0
        self.twist = (0.0, 0.0, 0.0)
        self.supervisor.reset(steer)

    def limit_accel(self, vx: float, vy: float, wz: float, dt: float) -> tuple[float, float, float]:
        """v <- v_prev + clip(v - v_prev, -a_max dt, a_max dt), per component.

        Random or jumpy commands (SAC exploration, a teleop stick) then become smooth
        velocity profiles the wheels can follow without being held back.
        """
        out = []
        for v, p, a in zip((vx, vy, wz), self.twist, self._dv):
            step = a * dt
            out.append(p + min(max(v - p, -step), step))
        self.twist = (out[0], out[1], out[2])
        return self.twist

    def _choose(self, deg: list[float], dt: float) -> Mode:
        best = Mode(max(range(_N_MODES), key=deg.__getitem__))
        s = self.settings
        self._dwell += dt
        if s.paper_exact or best == self.mode:
            return best
        if self._dwell < s.min_dwell or deg[best] < deg[self.mode] + s.hysteresis:
            return self.mode
        return best

    def step(self, vx: float, vy: float, wz: float, dt: float = 0.1,
             measured_steer: np.ndarray | None = None, accel_dt: float | None = None) -> WheelCommand:
        """One control step: the wheel command to send now.

        ``accel_dt`` [s] is the time the acceleration limit advances by (default ``dt``):
        the fuzzy service ticks at 50 Hz but advances it once per new command (see
        :meth:`services.fuzzy.node.FuzzyNode.tick`), as training and evaluation do at 10 Hz.
        """
        check_command(vx, vy, wz)
        if self.settings.accel_limit and not self.settings.paper_exact:
            vx, vy, wz = self.limit_accel(vx, vy, wz, dt if accel_dt is None else accel_dt)
        deg = self.selector.degrees(vx, vy, wz)
        mode = self._choose(deg, dt)
        if mode != self.mode:
            self.mode, self._dwell = mode, 0.0
            self.switches += 1
        steer, speed, twist = mode_wheels_one(self.robot, mode, vx, vy, wz)
        if not self.settings.paper_exact:
            d, s = self.supervisor.step(np.array(steer), np.array(speed), dt, measured_steer)
            steer, speed = d.tolist(), s.tolist()
        return WheelCommand(mode, dict(zip(MODE_NAMES, deg)), steer, speed, twist)

    def stop(self) -> WheelCommand:
        """Protective stop: keep the wheel angles, zero every speed."""
        steer = self.supervisor.steer.tolist()
        self.twist = (0.0, 0.0, 0.0)
        return WheelCommand(self.mode, dict.fromkeys(MODE_NAMES, 0.0), steer, [0.0] * 4, (0.0, 0.0, 0.0))


class BatchFuzzyController:
    """:class:`FuzzyController` for N robots at once (training), same rules and settings."""

    def __init__(self, robot: RobotConfig, n: int, settings: ControllerSettings = ControllerSettings(),
                 fuzzy: FuzzySettings = FuzzySettings()):
        self.robot, self.n, self.settings = robot, n, settings
        self.selector = ModeSelector(robot, fuzzy)
        self.supervisor = TransitionSupervisor(robot, settings.supervisor, n)
        self.mode = np.zeros(n, dtype=int)  # each robot's mode (a Mode value)
        self._dwell = np.full(n, np.inf)
        self.twist = np.zeros((n, 3))  # as FuzzyController.twist, per robot
        self._dv = np.array([robot.ax_max, robot.ay_max, robot.awz_max])

    @property
    def dwell_left(self) -> np.ndarray:
        """(N,) [s] :attr:`FuzzyController.dwell_left` of every robot (a copy)."""
        if self.settings.paper_exact:
            return np.zeros(self.n)
        return np.maximum(self.settings.min_dwell - self._dwell, 0.0)

    def reset(self, idx: np.ndarray) -> None:
        self.mode[idx] = int(Mode.SM)
        self._dwell[idx] = np.inf
        self.twist[idx] = 0.0
        self.supervisor.steer[idx] = 0.0

    def step(self, cmd: np.ndarray, dt: float, measured_steer: np.ndarray | None = None):
        """Commands (N, 3) -> (modes (N,), degrees (N, 4), steer (N, 4), speed (N, 4))."""
        if self.settings.accel_limit and not self.settings.paper_exact:
            step = self._dv * dt
            self.twist = self.twist + np.clip(np.asarray(cmd, dtype=float) - self.twist, -step, step)
            cmd = self.twist
        deg = self.selector.degrees_batch(cmd)
        best = np.argmax(deg, axis=1)
        s = self.settings
        self._dwell += dt
        if s.paper_exact:
            mode = best
        else:
            rows = np.arange(self.n)
            switch = (self._dwell >= s.min_dwell) & (deg[rows, best] >= deg[rows, self.mode] + s.hysteresis)
            mode = np.where(switch | (best == self.mode), best, self.mode)
        self._dwell = np.where(mode != self.mode, 0.0, self._dwell)
        self.mode = mode
        steer, speed, _ = kin.mode_wheels(self.robot, mode, cmd)
        if not s.paper_exact:
            steer, speed = self.supervisor.step(steer, speed, dt, measured_steer)
        return mode, deg, steer, speed
