"""4WISD kinematics: modes, projection, forward/inverse, Jacobian, drag, flips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common import kinematics as kin
from services.common.kinematics import Mode
from services.common.robot import RobotConfig, default_robot

ROBOT = default_robot()
SETTINGS = settings(max_examples=200, deadline=None)
HALF_PI = math.pi / 2
TOL = 1e-9


def _component(limit: float) -> st.SearchStrategy[float]:
    """Within and beyond the limit (x3), with exact zeros and the limits themselves.

    No subnormals: below ~1e-308 a product loses its relative precision, so e.g. SM's
    projection of (0, 0, 5e-324) rounds vx to 0 and no longer meets |vx| >= R_min |wz|
    (meaningless speeds; tiny normal magnitudes are covered by the scale-free test).
    """
    return st.one_of(
        st.sampled_from([0.0, -0.0, limit, -limit]),
        st.floats(-3 * limit, 3 * limit, allow_nan=False, allow_subnormal=False),
    )


twists = st.tuples(_component(ROBOT.vx_max), _component(ROBOT.vy_max), _component(ROBOT.wz_max)).map(
    np.array
)
modes = st.sampled_from(list(Mode))
angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
speeds = st.floats(-2.0, 2.0, allow_nan=False)
wheel_states = st.tuples(
    st.lists(angles, min_size=4, max_size=4), st.lists(speeds, min_size=4, max_size=4)
).map(lambda p: (np.array(p[0]), np.array(p[1])))


def _vectors(steer, speed) -> np.ndarray:
    """Wheel velocity vectors s u(d), shape (..., 4, 2)."""
    steer, speed = np.asarray(steer), np.asarray(speed)
    return np.stack([speed * np.cos(steer), speed * np.sin(steer)], axis=-1)


def _a_matrix(robot: RobotConfig) -> np.ndarray:
    """Stacked A_i (8, 3): contact point velocity = A t."""
    rows = []
    for x, y in robot.wheel_xy:
        rows += [[1.0, 0.0, -y], [0.0, 1.0, x]]
    return np.array(rows)


# ---- the mode equations ------------------------------------------------------------------
@SETTINGS
@given(mode=modes, twist=twists)
def test_mode_wheels_properties(mode, twist):
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        steer, speed, t = kin.mode_wheels(ROBOT, mode, twist)
    assert steer.shape == speed.shape == (4,) and t.shape == (3,)
    assert np.all(np.isfinite(steer)) and np.all(np.isfinite(speed))
    # rigid-body consistent, and forward kinematics gives back the projected twist
    assert kin.total_drag(ROBOT, steer, speed) < 1e-9
    np.testing.assert_allclose(kin.forward(ROBOT, steer, speed), t, atol=TOL)
    # limits
    assert np.all(np.abs(t) <= ROBOT.limits * (1 + 1e-12))
    assert np.all(np.abs(steer) <= HALF_PI + 1e-12)
    vx, vy, wz = t
    if mode in (Mode.SM, Mode.OM):
        assert np.all(np.abs(steer) <= ROBOT.steer_limit + TOL)
    if mode == Mode.SM:
        assert vy == 0.0
        assert abs(vx) >= ROBOT.r_min * abs(wz) * (1 - 1e-12)
        # front and rear wheels steer symmetrically (ICR on the body y axis)
        np.testing.assert_allclose(steer[[0, 1]], -steer[[2, 3]], atol=TOL)
    elif mode == Mode.OM:
        assert wz == 0.0
        assert abs(vy) <= math.tan(ROBOT.steer_limit) * abs(vx) * (1 + 1e-12) + 1e-15
        assert np.ptp(steer) < TOL  # one common angle
    elif mode == Mode.LM:
        assert vx == 0.0 and wz == 0.0
        np.testing.assert_allclose(np.abs(steer), HALF_PI, atol=TOL)
    else:
        assert vx == 0.0 and vy == 0.0
        # each wheel tangent to the spin circle: u(d) perpendicular to the wheel position
        np.testing.assert_allclose(np.cos(steer) * ROBOT.wheel_xy[:, 0] + np.sin(steer) * ROBOT.wheel_xy[:, 1],
                                   0.0, atol=TOL)
        np.testing.assert_allclose(np.abs(speed), abs(wz) * ROBOT.spin_radius, atol=TOL)


@SETTINGS
@given(mode=modes, twist=twists)
def test_projection_idempotent(mode, twist):
    p = kin.project(ROBOT, mode, twist)
    np.testing.assert_allclose(kin.project(ROBOT, mode, p), p, atol=1e-12)
    # the wheels of a projected twist realise it exactly
    _, _, t = kin.mode_wheels(ROBOT, mode, p)
    np.testing.assert_allclose(t, p, atol=1e-12)


@SETTINGS
@given(mode=modes, twist=twists)
def test_projection_is_nearest_on_its_cone(mode, twist):
    """No feasible twist of the mode on a few probe directions is closer to the clipped one."""
    clipped = kin.clip_to_limits(ROBOT, twist)
    p = kin.project(ROBOT, mode, twist)
    scale = np.array([1.0, 1.0, ROBOT.r_min])  # SM's metric: wz as a wheel speed
    w = scale if mode == Mode.SM else np.ones(3)
    best = np.linalg.norm((p - clipped) * w)
    probes = np.random.default_rng(0).uniform(-1, 1, (256, 3)) * ROBOT.limits
    q = kin.project(ROBOT, np.full(256, int(mode)), probes)  # feasible twists of the mode
    assert np.all(np.linalg.norm((q - clipped) * w, axis=1) >= best - 1e-9)


@pytest.mark.parametrize("mode", list(Mode))
def test_feasible_twists_are_kept(mode):
    feasible = {
        Mode.SM: [0.6, 0.0, 0.3 * 0.6 / ROBOT.r_min],
        Mode.OM: [0.5, -0.3, 0.0],
        Mode.LM: [0.0, 0.2, 0.0],
        Mode.RM: [0.0, 0.0, -0.25],
    }[mode]
    np.testing.assert_allclose(kin.project(ROBOT, mode, feasible), feasible, atol=1e-12)


def test_projection_examples():
    # SM drops vy and clamps a too tight turn onto R_min
    t = kin.project(ROBOT, Mode.SM, [0.2, 0.3, 0.3])
    assert t[1] == 0.0 and abs(t[0] / t[2]) == pytest.approx(ROBOT.r_min)
    # OM clamps a steep crab angle onto the steering limit, drops wz
    t = kin.project(ROBOT, Mode.OM, [0.1, 0.3, 0.2])
    assert t[2] == 0.0 and math.atan2(t[1], t[0]) == pytest.approx(ROBOT.steer_limit)
    np.testing.assert_allclose(kin.project(ROBOT, Mode.LM, [0.4, -0.2, 0.1]), [0, -0.2, 0])
    np.testing.assert_allclose(kin.project(ROBOT, Mode.RM, [0.4, -0.2, 0.1]), [0, 0, 0.1])
    # beyond the limits: uniform scaling first
    np.testing.assert_allclose(kin.clip_to_limits(ROBOT, [1.5, 0.0, 0.0]), [0.75, 0, 0])
    np.testing.assert_allclose(kin.clip_to_limits(ROBOT, [1.5, 0.35, 0.0]), [0.75, 0.175, 0])


def test_mode_wheels_batch_matches_single():
    rng = np.random.default_rng(1)
    cmds = rng.uniform(-2, 2, (64, 3)) * ROBOT.limits
    cmds[::7, 2] = 0.0
    cmds[::5, 0] = 0.0
    ms = rng.integers(0, 4, 64)
    steer, speed, t = kin.mode_wheels(ROBOT, ms, cmds)
    assert steer.shape == speed.shape == (64, 4) and t.shape == (64, 3)
    for i in range(64):
        d1, s1, t1 = kin.mode_wheels(ROBOT, Mode(int(ms[i])), cmds[i])
        np.testing.assert_allclose(d1, steer[i], atol=1e-12)
        np.testing.assert_allclose(s1, speed[i], atol=1e-12)
        np.testing.assert_allclose(t1, t[i], atol=1e-12)
    assert np.all(kin.total_drag(ROBOT, steer, speed) < 1e-9)


@pytest.mark.parametrize("mode", list(Mode))
def test_zero_command(mode):
    with np.errstate(all="raise"):
        steer, speed, t = kin.mode_wheels(ROBOT, mode, np.zeros(3))
    np.testing.assert_array_equal(speed, 0.0)
    np.testing.assert_array_equal(t, 0.0)
    expected = {Mode.SM: 0.0, Mode.OM: 0.0, Mode.LM: HALF_PI}
    if mode in expected:
        np.testing.assert_allclose(steer, expected[mode])
    else:
        np.testing.assert_allclose(steer, kin.fold(np.arctan2(ROBOT.wheel_xy[:, 0], -ROBOT.wheel_xy[:, 1]),
                                                   np.ones(4))[0])


# ---- R_min -------------------------------------------------------------------------------
@pytest.mark.parametrize("limit_deg", [20.0, 30.0, 45.0, 60.0, 80.0])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_inner_wheels_at_limit_at_r_min(limit_deg, sign):
    robot = RobotConfig.load(steer_limit_deg=limit_deg)
    wz = sign * 0.2
    vx = abs(wz) * robot.r_min
    assert vx < robot.vx_max
    steer, speed, t = kin.mode_wheels(robot, Mode.SM, [vx, 0.0, wz])
    np.testing.assert_allclose(t, [vx, 0.0, wz], rtol=1e-12)
    inner = [0, 2] if sign > 0 else [1, 3]  # turning left: fl, rl are inner
    outer = [1, 3] if sign > 0 else [0, 2]
    np.testing.assert_allclose(np.abs(steer[inner]), robot.steer_limit, atol=1e-12)
    assert np.all(np.abs(steer[outer]) < robot.steer_limit - 1e-3)
    # inner wheels are slower than outer ones
    assert np.all(np.abs(speed[inner]) < np.abs(speed[outer]).min())
    # ... and the geometric formula: tan(d_inner) = (L/2) / (R - W/2)
    assert math.tan(robot.steer_limit) == pytest.approx((robot.wheelbase / 2) / (robot.r_min - robot.track / 2))


def test_tighter_turn_is_clamped_to_r_min():
    vx = 0.3
    steer, _, t = kin.mode_wheels(ROBOT, Mode.SM, [vx, 0.0, vx / (0.5 * ROBOT.r_min)])
    assert abs(t[0] / t[2]) == pytest.approx(ROBOT.r_min)
    assert np.max(np.abs(steer)) == pytest.approx(ROBOT.steer_limit)
    # a wider turn is not touched and stays under the limit
    steer, _, t = kin.mode_wheels(ROBOT, Mode.SM, [vx, 0.0, vx / (2 * ROBOT.r_min)])
    assert t[2] == pytest.approx(vx / (2 * ROBOT.r_min))
    assert np.max(np.abs(steer)) < ROBOT.steer_limit - 0.1


# ---- Jacobian, forward, inverse, drag --------------------------------------------------------
@SETTINGS
@given(state=wheel_states)
def test_jacobian_is_least_squares(state):
    steer, speed = state
    b = _vectors(steer, speed).reshape(8)
    expected, *_ = np.linalg.lstsq(_a_matrix(ROBOT), b, rcond=None)
    np.testing.assert_allclose(kin.forward(ROBOT, steer, speed), expected, atol=1e-10)
    np.testing.assert_allclose(kin.jacobian(ROBOT, steer) @ speed, expected, atol=1e-10)
    # drag is the least-squares residual
    resid = (b - _a_matrix(ROBOT) @ expected).reshape(4, 2)
    np.testing.assert_allclose(kin.drag(ROBOT, steer, speed), np.linalg.norm(resid, axis=1), atol=1e-10)
    assert kin.total_drag(ROBOT, steer, speed) == pytest.approx(np.linalg.norm(resid), abs=1e-10)


def test_jacobian_against_pseudo_inverse():
    steer = np.array([0.3, -1.1, 0.7, 1.5])
    u = np.zeros((8, 4))
    for i, d in enumerate(steer):
        u[2 * i : 2 * i + 2, i] = [math.cos(d), math.sin(d)]
    np.testing.assert_allclose(kin.jacobian(ROBOT, steer), np.linalg.pinv(_a_matrix(ROBOT)) @ u, atol=1e-12)
    assert kin.jacobian(ROBOT, np.zeros((5, 4))).shape == (5, 3, 4)


@SETTINGS
@given(twist=twists)
def test_inverse_is_consistent(twist):
    steer, speed = kin.inverse(ROBOT, twist)
    assert np.all(np.abs(steer) <= HALF_PI + 1e-12)
    assert kin.total_drag(ROBOT, steer, speed) < 1e-9
    np.testing.assert_allclose(kin.forward(ROBOT, steer, speed), twist, atol=1e-9)
    np.testing.assert_allclose(_vectors(steer, speed), kin.wheel_velocities(ROBOT, twist), atol=1e-10)


def test_inverse_at_rest_uses_fallback():
    fb = np.array([0.1, -0.2, 0.3, -0.4])
    steer, speed = kin.inverse(ROBOT, np.zeros(3), fallback_steer=fb)
    np.testing.assert_allclose(steer, fb)
    np.testing.assert_array_equal(speed, 0.0)


@pytest.mark.parametrize("wheel", range(4))
@pytest.mark.parametrize("off_deg", [30.0, -30.0, 90.0])
def test_drag_of_a_misaligned_wheel(wheel, off_deg):
    steer, speed, _ = kin.mode_wheels(ROBOT, Mode.SM, [0.5, 0.0, 0.0])
    assert kin.total_drag(ROBOT, steer, speed) < 1e-12
    steer = steer.copy()
    steer[wheel] += math.radians(off_deg)
    d = kin.drag(ROBOT, steer, speed)
    assert kin.total_drag(ROBOT, steer, speed) > 0.1
    assert d[wheel] == d.max() > 0.1


def test_drag_skid_pattern_is_large():
    """Wheels straight but driven as RM's speeds (what driving before steering does)."""
    _, speed, _ = kin.mode_wheels(ROBOT, Mode.RM, [0.0, 0.0, 0.3])
    assert kin.total_drag(ROBOT, np.zeros(4), speed) > 0.3


def test_drag_is_zero_for_parallel_wheels_and_scale_free():
    for d in (0.0, 0.4, -1.2, HALF_PI):
        assert kin.total_drag(ROBOT, np.full(4, d), np.full(4, 0.7)) < 1e-12
    steer = np.array([0.1, 0.5, -0.3, 1.0])
    speed = np.array([0.2, -0.4, 0.3, 0.1])
    assert kin.total_drag(ROBOT, steer, 3 * speed) == pytest.approx(3 * kin.total_drag(ROBOT, steer, speed))


# ---- flips ---------------------------------------------------------------------------------
@SETTINGS
@given(state=wheel_states, limit=st.sampled_from([HALF_PI, ROBOT.steer_range]))
def test_fold_is_equivalent(state, limit):
    steer, speed = state
    d, s = kin.fold(steer, speed, limit)
    assert np.all(np.abs(d) <= limit + 1e-9)
    np.testing.assert_allclose(np.abs(s), np.abs(speed))
    np.testing.assert_allclose(_vectors(d, s), _vectors(steer, speed), atol=1e-12)


@SETTINGS
@given(state=wheel_states, current=st.lists(st.floats(-HALF_PI, HALF_PI), min_size=4, max_size=4))
def test_optimise_steering(state, current):
    steer, speed = state
    current = np.array(current)
    d, s = kin.optimise_steering(steer, speed, current, ROBOT.steer_range)
    assert np.all(np.abs(d) <= ROBOT.steer_range + 1e-9)
    np.testing.assert_allclose(_vectors(d, s), _vectors(steer, speed), atol=1e-12)
    plain, _ = kin.fold(steer, speed, ROBOT.steer_range)
    assert np.all(np.abs(d - current) <= np.abs(plain - current) + 1e-12)
    # it is the nearest equivalent angle within the range
    for alt in (plain - math.pi, plain + math.pi):
        ok = np.abs(alt) <= ROBOT.steer_range + 1e-9
        assert np.all(np.abs(d - current)[ok] <= np.abs(alt - current)[ok] + 1e-12)


def test_optimise_steering_examples():
    # from -80 deg, a target of +90 deg is taken as -90 with the speed reversed
    d, s = kin.optimise_steering(np.full(4, HALF_PI), np.ones(4), np.full(4, math.radians(-80)))
    np.testing.assert_allclose(d, -HALF_PI)
    np.testing.assert_allclose(s, -1.0)
    # from +80 deg, +90 deg stays
    d, s = kin.optimise_steering(np.full(4, HALF_PI), np.ones(4), np.full(4, math.radians(80)))
    np.testing.assert_allclose(d, HALF_PI)
    np.testing.assert_allclose(s, 1.0)
    # 170 deg folds to -10 deg with the speed reversed
    d, s = kin.fold(np.array([math.radians(170)]), np.array([0.5]))
    assert d[0] == pytest.approx(math.radians(-10)) and s[0] == pytest.approx(-0.5)


def test_wrap_angle():
    a = np.linspace(-10, 10, 101)
    w = kin.wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("twist", [(-0.2, 0.3, -0.3), (0.2, -0.3, -0.3), (-0.1, -0.3, 0.3), (0.0, 0.3, -0.3)], ids=str)
@pytest.mark.parametrize("scale", [1e-3, 1e-170])
def test_projection_is_scale_free(mode, twist, scale):
    """The feasible sets are cones: projecting a scaled twist scales the projection, down
    to tiny magnitudes where a product of two components would underflow to zero."""
    big = kin.project(ROBOT, mode, np.array(twist))
    with np.errstate(all="raise"):
        small = kin.project(ROBOT, mode, scale * np.array(twist))
    np.testing.assert_allclose(small / scale, big, rtol=1e-12, atol=0)
