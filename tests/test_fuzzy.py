"""Fuzzy mode selection: memberships, both rule tables cell by cell, scalar vs batch,
zeros, scikit-fuzzy peer, and the stateful controller (hysteresis, dwell, supervisor)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common import kinematics as kin
from services.common.kinematics import MODE_NAMES, Mode
from services.common.robot import RobotConfig, default_robot
from services.fuzzy.controller import (
    ControllerSettings,
    FuzzyController,
    ModeSelector,
    SupervisorSettings,
    TransitionSupervisor,
    check_command,
    mode_wheels_one,
    target_wheels,
    target_wheels_batch,
)
from services.fuzzy.membership import (
    INF,
    FuzzySettings,
    MembershipSets,
    Trapezoid,
    fuzzy_inputs,
    fuzzy_inputs_batch,
)
from services.fuzzy.rules import (
    A_SETS,
    E_SETS,
    FIRST_LEVEL,
    R_SETS,
    SECOND_LEVEL,
    first_level_rules,
    flattened_rules,
    second_level_rules,
)

ROBOT = default_robot()
SELECTOR = ModeSelector(ROBOT)
SETS = SELECTOR.sets
SETTINGS = settings(max_examples=200, deadline=None)
NUMPY_WARNINGS = {"divide": "raise", "over": "raise", "invalid": "raise"}  # what numpy warns of
R_FAR = (ROBOT.wheelbase / 2) / math.tan(math.radians(FuzzySettings().straight_deg))


# ---- strategies ------------------------------------------------------------------------
def _component(limit: float) -> st.SearchStrategy[float]:
    return st.one_of(
        st.sampled_from([0.0, -0.0, limit, -limit]),
        st.floats(-3 * limit, 3 * limit, allow_nan=False),
    )


def _from_inputs(r: float, a_deg: float, w: float) -> tuple[float, float, float]:
    """A command with turning radius r and offset angle a_deg at yaw rate w."""
    vx = r * w
    return vx, vx * math.tan(math.radians(a_deg)), w


raw_commands = st.tuples(_component(ROBOT.vx_max), _component(ROBOT.vy_max), _component(ROBOT.wz_max))
# commands spread over the interesting (R, A) regions, near every breakpoint
shaped_commands = st.builds(
    _from_inputs,
    st.floats(0.0, 40.0),
    st.floats(0.0, 89.9),
    st.floats(0.01, 0.32) | st.sampled_from([0.05, 0.3]),
)
commands = st.one_of(raw_commands, shaped_commands)


def _strengths(cmd, sets: MembershipSets = SETS) -> dict[tuple[str, str, str], float]:
    """Firing strength min(mu_R, mu_A, mu_E) of each of the 24 flattened rules."""
    r, a, e = fuzzy_inputs(*cmd)
    return {
        (rs, as_, es): min(sets.R[rs](r), sets.A[as_](a), sets.E[es](e))
        for rs, as_, es, _ in flattened_rules()
    }


def _full_sets(cmd, sets: MembershipSets = SETS) -> tuple[str, str, str]:
    """The one fully active (degree 1) set of each input; every other set at 0."""
    r, a, e = fuzzy_inputs(*cmd)
    out = []
    for group, x in ((sets.R, r), (sets.A, a), (sets.E, e)):
        full = [n for n, f in group.items() if f(x) == 1.0]
        assert len(full) == 1, (cmd, group, x)
        assert all(f(x) == 0.0 for n, f in group.items() if n != full[0]), (cmd, x)
        out.append(full[0])
    return tuple(out)  # type: ignore[return-value]


# ---- membership functions --------------------------------------------------------------
def test_trapezoid_shapes():
    t = Trapezoid(1.0, 2.0, 3.0, 5.0)
    for x, mu in [(0.0, 0.0), (1.0, 0.0), (1.5, 0.5), (2.0, 1.0), (2.5, 1.0), (3.0, 1.0), (4.0, 0.5),
                  (5.0, 0.0), (9.0, 0.0), (INF, 0.0), (-INF, 0.0)]:
        assert t(x) == pytest.approx(mu)
        assert t.batch(np.array([x]))[0] == pytest.approx(mu)
    left, right = Trapezoid(-INF, -INF, 1.0, 2.0), Trapezoid(1.0, 2.0, INF, INF)
    for x, mu in [(-INF, 1.0), (0.0, 1.0), (1.5, 0.5), (2.0, 0.0), (INF, 0.0)]:
        assert left(x) == pytest.approx(mu) and right(x) == pytest.approx(1 - mu)
        assert left.batch(np.array([x]))[0] == pytest.approx(mu)
        assert right.batch(np.array([x]))[0] == pytest.approx(1 - mu)


@pytest.mark.parametrize(
    "group, left, right, x",
    [
        ("R", "RU", "RR", ROBOT.r_min),
        ("R", "RR", "RI", R_FAR),
        ("A", "AZ", "AR", math.radians(FuzzySettings().zero_deg)),
        ("A", "AR", "AU", ROBOT.steer_limit),
        ("A", "AU", "AL", math.pi / 2 - math.radians(FuzzySettings().zero_deg)),
        ("E", "RL", "TL", ROBOT.energy_radius),
    ],
)
def test_crossovers_sit_on_geometric_facts(group, left, right, x):
    sets = getattr(SETS, group)
    assert sets[left](x) == pytest.approx(0.5)
    assert sets[right](x) == pytest.approx(0.5)
    # and the left set leads just below, the right one just above
    assert sets[left](x * 0.97) > sets[right](x * 0.97)
    assert sets[left](x * 1.03) < sets[right](x * 1.03)


@SETTINGS
@given(r=st.floats(0, 1e3) | st.just(INF), a=st.floats(0, math.pi / 2), e=st.floats(0, 1e3) | st.just(INF))
def test_memberships_partition_unity(r, a, e):
    for group, x in ((SETS.R, r), (SETS.A, a), (SETS.E, e)):
        mus = [f(x) for f in group.values()]
        assert all(0.0 <= m <= 1.0 for m in mus)
        assert sum(mus) == pytest.approx(1.0, abs=1e-12)
        batch = [float(f.batch(np.array([x]))[0]) for f in group.values()]
        assert batch == pytest.approx(mus, abs=1e-15)


def test_membership_breakpoints_follow_the_robot():
    robot = RobotConfig.load(steer_limit_deg=30.0)
    sets = MembershipSets.from_robot(robot)
    assert sets.R["RU"](robot.r_min) == pytest.approx(0.5)
    assert sets.A["AR"](math.radians(30)) == pytest.approx(0.5)
    assert robot.r_min > ROBOT.r_min
    assert sets.R["RU"](ROBOT.r_min) == 1.0  # the default robot's R_min is too tight here


@pytest.mark.parametrize(
    "cmd, expected",
    [
        ((0.0, 0.0, 0.0), (INF, 0.0, 0.0)),
        ((0.5, 0.0, 0.0), (INF, 0.0, 0.0)),
        ((0.5, 0.2, 0.0), (INF, math.atan(0.4), INF)),
        ((0.0, 0.2, 0.0), (INF, math.pi / 2, INF)),
        ((0.0, 0.0, 0.2), (0.0, 0.0, 0.0)),
        ((0.0, 0.2, 0.1), (0.0, math.pi / 2, 2.0)),
        ((0.4, 0.0, -0.2), (2.0, 0.0, 0.0)),
        ((-0.4, -0.3, 0.2), (2.0, math.atan(0.75), 1.5)),
    ],
)
def test_fuzzy_inputs_zeros(cmd, expected):
    with np.errstate(all="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        got = fuzzy_inputs(*cmd)
        batch = fuzzy_inputs_batch(np.array([cmd]))
    assert got == pytest.approx(expected)
    assert [float(b[0]) for b in batch] == pytest.approx(expected)


# ---- rule tables ---------------------------------------------------------------------------
def test_rule_tables_are_the_methods():
    assert R_SETS == ("RU", "RR", "RI") and A_SETS == ("AZ", "AR", "AU", "AL") and E_SETS == ("RL", "TL")
    table1 = {"RI": "SM OM OM LM", "RU": "RM SM SM RM", "RR": "SM SM SM SM"}
    table2 = {"RL": "SM OM SM RM", "TL": "OM OM LM LM"}
    for r, row in table1.items():
        assert [FIRST_LEVEL[r][a].name for a in A_SETS] == row.split()
    for e, row in table2.items():
        assert [SECOND_LEVEL[e][m].name for m in Mode] == row.split()
    assert len(first_level_rules()) == 12 and len(second_level_rules()) == 8
    assert len(flattened_rules()) == 24
    for r, a, e, m in flattened_rules():
        assert m == SECOND_LEVEL[e][FIRST_LEVEL[r][a]]


# A concrete command for every first-level cell (R set, A set), paired with every
# second-level row E it can reach with all three sets fully active. Reasoning from the
# breakpoints (default robot: RU <= 1.22 m, RR 1.83-11.6 m, RI >= 17.4 m; AZ <= 1.5 deg,
# AR 4.5-41 deg, AU 49-85.5 deg, AL >= 88.5 deg; RL <= 0.52 m, TL >= 0.79 m) and
# E = R tan(A): RI with AR / AU / AL forces TL (E >= 17.4 m tan 4.5 deg = 1.4 m), RU with
# AZ forces RL (E <= 1.22 m tan 1.5 deg), RR with AU / AL forces TL (E >= 1.83 m tan 49 deg).
FULL_CELLS = {
    ("RI", "AZ", "RL"): (0.5, 0.0, 0.0),  # straight ahead
    ("RI", "AZ", "TL"): (0.5, 0.01, 0.0),  # straight with a trace of crab
    ("RI", "AR", "TL"): (0.5, 0.2, 0.0),  # crab within the steering limit
    ("RI", "AU", "TL"): (0.2, 0.35, 0.0),  # crab beyond it
    ("RI", "AL", "TL"): (0.0, 0.3, 0.0),  # sideways
    ("RU", "AZ", "RL"): (0.0, 0.0, 0.3),  # spin in place
    ("RU", "AR", "RL"): (0.1, 0.02, 0.3),
    ("RU", "AR", "TL"): (0.36, 0.3, 0.3),
    ("RU", "AU", "RL"): (0.05, 0.1, 0.3),
    ("RU", "AU", "TL"): (0.2, 0.35, 0.3),
    ("RU", "AL", "RL"): (0.0, 0.1, 0.3),  # spin with a little sideways
    ("RU", "AL", "TL"): (0.0, 0.3, 0.1),  # sideways with a little spin
    ("RR", "AZ", "RL"): (0.5, 0.0, 0.1),  # an ordinary turn
    ("RR", "AR", "RL"): (0.5, 0.05, 0.2),
    ("RR", "AR", "TL"): (0.5, 0.2, 0.1),
    ("RR", "AU", "TL"): (0.2, 0.3, 0.1),
    ("RR", "AL", "TL"): (0.005, 0.3, 0.001),
}


@pytest.mark.parametrize("cell", sorted(FULL_CELLS), ids="-".join)
def test_rule_cell_fully_active(cell):
    cmd = FULL_CELLS[cell]
    assert _full_sets(cmd) == cell
    r, a, e = cell
    expected = SECOND_LEVEL[e][FIRST_LEVEL[r][a]]
    mode, deg = SELECTOR.select(*cmd)
    assert mode == expected
    assert deg == [1.0 if m == expected else 0.0 for m in Mode]
    # mirrored commands land in the same cell (the inputs use magnitudes)
    for sx, sy, sw in [(-1, 1, 1), (1, -1, 1), (1, 1, -1), (-1, -1, -1)]:
        assert SELECTOR.select(sx * cmd[0], sy * cmd[1], sw * cmd[2])[0] == expected


# RR x AZ meets TL only partially (E = R tan A <= 11.6 m tan 1.5 deg = 0.30 m while both
# are full, below TL's ramp), so this pairing is tested as the dominant rule: its firing
# strength beats every other rule's by a margin and decides the mode.
DOMINANT_CELLS = {
    ("RR", "AZ", "TL"): (0.706, 0.0339, 0.05),
}


@pytest.mark.parametrize("cell", sorted(DOMINANT_CELLS), ids="-".join)
def test_rule_cell_dominant(cell):
    cmd = DOMINANT_CELLS[cell]
    strengths = _strengths(cmd)
    best = strengths.pop(cell)
    assert 0.0 < best < 1.0
    assert best > max(strengths.values()) + 0.1
    r, a, e = cell
    expected = SECOND_LEVEL[e][FIRST_LEVEL[r][a]]
    mode, deg = SELECTOR.select(*cmd)
    assert mode == expected
    assert deg[expected] == pytest.approx(best)


def test_every_cell_and_row_is_covered():
    cells = set(FULL_CELLS) | set(DOMINANT_CELLS)
    assert {(r, a) for r, a, _ in cells} == {(r, a) for r, a, _ in first_level_rules()}
    assert {r for r, _, _ in cells} == set(R_SETS)
    second = {(e, FIRST_LEVEL[r][a]) for r, a, e in cells}
    second |= {(e, m1) for e, m1, _ in SECOND_CASES}
    second |= {("RL", Mode.LM)}  # unreachable by any command: forced (test_rule_cell_forced)
    assert second == {(e, m1) for e, m1, _ in second_level_rules()}
    # every first-level cell whose M1 can meet both rows is tested with both
    both = {(r, a) for r, a, e in cells if (r, a, "RL") in cells and (r, a, "TL") in cells}
    assert both == {("RI", "AZ"), ("RU", "AR"), ("RU", "AU"), ("RU", "AL"), ("RR", "AZ"), ("RR", "AR")}


# Second-level cells no command of the default robot reaches as the dominant rule.
# (RL, OM): M1 = OM only comes from RI x AR / AU; for it to beat M1 = SM (RI > RR and
# AR > AZ: R > 14.5 m, A > 3 deg) E = R tan A > 0.76 m, where TL leads. It is reached,
# fully active, for a robot with an 80 deg steering limit and a short "straight" radius.
# (RL, LM): M1 = LM only comes from RI x AL (R > 11.6 m, A > 85.5 deg: E > 147 m, or
# vx = 0 / wz = 0, which makes R = 0 or E = inf), so RL is never active with it
# (test_rl_lm_never_fires_for_a_command); it is exercised by forcing the memberships
# (test_rule_cell_forced).
SECOND_CASES = [
    # (E row, M1, (robot overrides, fuzzy settings, command))
    ("RL", Mode.OM, ({"steer_limit_deg": 80.0}, FuzzySettings(straight_deg=45.0, zero_deg=1.0), (0.2, 0.0353, 0.1))),
]


@pytest.mark.parametrize("case", SECOND_CASES, ids=lambda c: f"{c[0]}-{c[1].name}")
def test_second_level_cell_other_robot(case):
    e, m1, (overrides, fs, cmd) = case
    sel = ModeSelector(RobotConfig.load(**overrides), fs)
    r, a, e_full = _full_sets(cmd, sel.sets)
    assert e_full == e and FIRST_LEVEL[r][a] == m1
    expected = SECOND_LEVEL[e][m1]
    mode, deg = sel.select(*cmd)
    assert mode == expected and deg[expected] == 1.0


def test_rl_lm_never_fires_for_a_command():
    """The reasoning above: mu_RL and mu_M1(LM) = min(mu_RI, mu_AL) are never both > 0."""
    rng = np.random.default_rng(0)
    cmds = rng.uniform(-1, 1, (4000, 3)) * ROBOT.limits
    cmds[::3, 0] *= 1e-3
    cmds[1::3, 2] *= 1e-3
    for cmd in cmds:
        r, a, e = fuzzy_inputs(*cmd)
        assert min(SETS.E["RL"](e), SETS.R["RI"](r), SETS.A["AL"](a)) == 0.0


_ONE = Trapezoid(-INF, -INF, INF, INF)
_ZERO = Trapezoid(-INF, -INF, -INF, -INF)


@pytest.mark.parametrize("cell", [(r, a, e) for r in R_SETS for a in A_SETS for e in E_SETS], ids="-".join)
def test_rule_cell_forced(cell, monkeypatch):
    """Every (R, A, E) combination through the real inference with forced memberships."""
    assert _ONE(0.0) == _ONE(INF) == 1.0 and _ZERO(0.0) == _ZERO(INF) == 0.0
    r, a, e = cell
    forced = MembershipSets(
        R={n: _ONE if n == r else _ZERO for n in R_SETS},
        A={n: _ONE if n == a else _ZERO for n in A_SETS},
        E={n: _ONE if n == e else _ZERO for n in E_SETS},
    )
    monkeypatch.setattr(MembershipSets, "from_robot", classmethod(lambda cls, robot, s=None: forced))
    sel = ModeSelector(ROBOT)
    expected = SECOND_LEVEL[e][FIRST_LEVEL[r][a]]
    one_hot = [1.0 if m == expected else 0.0 for m in Mode]
    for cmd in [(0.3, 0.1, 0.2), (0.0, 0.0, 0.0)]:
        assert sel.degrees(*cmd) == one_hot
        np.testing.assert_array_equal(sel.degrees_batch(np.array([cmd]))[0], one_hot)


def test_mamdani_min_max_on_partial_degrees():
    """R between RU and RR, straight: RM and SM share the degree by min/max."""
    cmd = (0.3 * ROBOT.r_min * 1.1, 0.0, 0.3)
    r, _, _ = fuzzy_inputs(*cmd)
    deg = SELECTOR.degrees(*cmd)
    assert deg[Mode.RM] == pytest.approx(SETS.R["RU"](r))
    assert deg[Mode.SM] == pytest.approx(SETS.R["RR"](r))
    assert deg[Mode.SM] > deg[Mode.RM] > 0
    assert deg[Mode.OM] == deg[Mode.LM] == 0.0


# ---- zeros and edge values ------------------------------------------------------------------
EDGE_COMMANDS = {
    (0.0, 0.0, 0.0): Mode.SM,
    (-0.0, -0.0, -0.0): Mode.SM,
    (0.5, 0.0, 0.0): Mode.SM,
    (-0.5, 0.0, 0.0): Mode.SM,
    (0.0, 0.3, 0.0): Mode.LM,
    (0.0, -0.3, 0.0): Mode.LM,
    (0.0, 0.0, 0.3): Mode.RM,
    (0.0, 0.0, -0.3): Mode.RM,
    (0.0, 0.3, 0.1): Mode.LM,
    (0.5, 0.0, 0.1): Mode.SM,
    (0.5, 0.2, 0.0): Mode.OM,
    (1e-300, 0.0, 1e-300): Mode.RM,
    (5.0, 3.0, 2.0): Mode.OM,  # far beyond the limits
}


# subnormal components: a ratio overflows to inf (fine), and numpy may flag underflow,
# which it ignores by default; every warning numpy does give is an error here
TINY_COMMANDS = {
    (0.5, 0.2, 5e-324): Mode.OM,
    (0.5, 0.0, 1e-310): Mode.SM,
    (1e-310, 0.3, 0.0): Mode.LM,
    (5e-324, 0.0, 0.3): Mode.RM,
    (0.0, 1.0, 1.1e-308): Mode.LM,  # E ~ 1e308: the unused ramp branches overflow
}


@pytest.mark.parametrize("cmd", list(EDGE_COMMANDS) + list(TINY_COMMANDS), ids=str)
def test_edge_commands_no_numpy_warnings(cmd):
    strict = {"all": "raise"} if cmd in EDGE_COMMANDS else NUMPY_WARNINGS
    with np.errstate(**strict), warnings.catch_warnings():
        warnings.simplefilter("error")
        mode, deg = SELECTOR.select(*cmd)
        modes, degb = SELECTOR.select_batch(np.array([cmd]))
        w = target_wheels(SELECTOR, *cmd)
        bm, _, bsteer, bspeed, btwist = target_wheels_batch(SELECTOR, np.array([cmd]))
        for m in Mode:
            mode_wheels_one(ROBOT, m, *cmd)
            kin.mode_wheels(ROBOT, m, np.array(cmd))
    assert mode == (EDGE_COMMANDS | TINY_COMMANDS)[cmd] == Mode(int(modes[0])) == w.mode
    assert all(0.0 <= d <= 1.0 for d in deg) and max(deg) == 1.0
    np.testing.assert_allclose(degb[0], deg)
    assert all(math.isfinite(v) for v in [*w.steer, *w.speed, *w.twist])
    assert all(abs(d) <= math.pi / 2 + 1e-12 for d in w.steer)
    np.testing.assert_allclose(bsteer[0], w.steer, atol=1e-12)
    np.testing.assert_allclose(bspeed[0], w.speed, atol=1e-12)
    np.testing.assert_allclose(btwist[0], w.twist, atol=1e-12)
    if cmd == (0.0, 0.0, 0.0):
        assert w.speed == [0.0] * 4 and w.twist == (0.0, 0.0, 0.0)


# ---- properties ------------------------------------------------------------------------------
@SETTINGS
@given(cmd=commands)
def test_degrees_properties(cmd):
    deg = SELECTOR.degrees(*cmd)
    assert len(deg) == 4 and all(0.0 <= d <= 1.0 for d in deg)
    # partition of unity on every input: the best rule always fires at >= 0.5
    assert max(deg) >= 0.5 - 1e-12
    mode, deg2 = SELECTOR.select(*cmd)
    assert deg2 == deg and deg[mode] == max(deg)
    # mirror symmetric and scale free (the inputs are ratios of magnitudes)
    vx, vy, wz = cmd
    assert SELECTOR.degrees(-vx, -vy, -wz) == deg
    assert SELECTOR.degrees(vx, -vy, wz) == deg
    np.testing.assert_allclose(SELECTOR.degrees(2 * vx, 2 * vy, 2 * wz), deg, atol=1e-9)


@SETTINGS
@given(cmds=st.lists(commands, min_size=1, max_size=16))
def test_degrees_batch_matches_scalar(cmds):
    arr = np.array(cmds, dtype=float)
    with np.errstate(**NUMPY_WARNINGS):
        batch = SELECTOR.degrees_batch(arr)
    assert batch.shape == (len(cmds), 4)
    for cmd, row in zip(cmds, batch):
        np.testing.assert_allclose(row, SELECTOR.degrees(*cmd), rtol=0, atol=1e-12)


@SETTINGS
@given(cmds=st.lists(commands, min_size=1, max_size=16))
def test_target_wheels_batch_matches_scalar(cmds):
    arr = np.array(cmds, dtype=float)
    with np.errstate(**NUMPY_WARNINGS):
        modes, deg, steer, speed, twist = target_wheels_batch(SELECTOR, arr)
    assert steer.shape == speed.shape == (len(cmds), 4) and twist.shape == (len(cmds), 3)
    for i, cmd in enumerate(cmds):
        w = target_wheels(SELECTOR, *cmd)
        assert int(modes[i]) == int(w.mode)
        np.testing.assert_allclose(deg[i], [w.memberships[n] for n in MODE_NAMES], atol=1e-12)
        np.testing.assert_allclose(steer[i], w.steer, atol=1e-9)
        np.testing.assert_allclose(speed[i], w.speed, atol=1e-9)
        np.testing.assert_allclose(twist[i], w.twist, atol=1e-12)
        assert kin.total_drag(ROBOT, np.array(w.steer), np.array(w.speed)) < 1e-9


@SETTINGS
@given(mode=st.sampled_from(list(Mode)), cmd=commands)
def test_mode_wheels_one_matches_kinematics(mode, cmd):
    steer, speed, twist = mode_wheels_one(ROBOT, mode, *cmd)
    k_steer, k_speed, k_twist = kin.mode_wheels(ROBOT, mode, np.array(cmd))
    np.testing.assert_allclose(steer, k_steer, atol=1e-9)
    np.testing.assert_allclose(speed, k_speed, atol=1e-9)
    np.testing.assert_allclose(twist, k_twist, atol=1e-12)


def test_target_wheels_forced_mode():
    w = target_wheels(SELECTOR, 0.5, 0.0, 0.0, mode=Mode.LM)
    assert w.mode == Mode.LM and w.twist == (0.0, 0.0, 0.0)
    assert w.memberships["SM"] == 1.0  # the memberships are still the selector's
    d = w.to_dict()
    assert set(d) == {"mode", "memberships", "steer", "speed", "twist"} and d["mode"] == "LM"


# ---- scikit-fuzzy peer ------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # inside scikit-fuzzy
def test_matches_scikit_fuzzy():
    pytest.importorskip("skfuzzy")
    from benchmarks.bench_fuzzy import skfuzzy_mode, skfuzzy_system

    sim, r_cap, e_cap = skfuzzy_system(SELECTOR)
    rng = np.random.default_rng(42)
    pool = rng.uniform(-1, 1, (400, 3)) * ROBOT.limits
    pool[0::4, 0] *= rng.uniform(0, 0.05, 100)  # nearly sideways / spinning
    pool[1::4, 2] *= rng.uniform(0, 0.05, 100)  # nearly straight
    pool[2::8, 1] = 0.0
    checked, seen = 0, set()
    for cmd in pool:
        mode, deg = SELECTOR.select(*cmd)
        top = sorted(deg)
        if top[-1] - top[-2] < 0.05:
            continue
        assert skfuzzy_mode(sim, r_cap, e_cap, cmd) == int(mode), (cmd, deg)
        checked += 1
        seen.add(mode)
        if checked == 50:
            break
    assert checked == 50
    assert seen == set(Mode)


# ---- check_command -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cmd",
    [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf), ("1", 0, 0), (0, None, 0), (0, 0, [1.0])],
    ids=str,
)
def test_check_command_rejects(cmd):
    with pytest.raises(ValueError):
        check_command(*cmd)
    with pytest.raises(ValueError):
        target_wheels(SELECTOR, *cmd)
    with pytest.raises(ValueError):
        FuzzyController(ROBOT).step(*cmd)


def test_check_command_accepts():
    check_command(0, 0.5, -1)
    check_command(np.float64(0.2), 0.0, 0.0)


# ---- controller: hysteresis and dwell -----------------------------------------------------------
def _crossover(kind: str, amp: float, k: int, noise: float) -> tuple[float, float, float]:
    """A command oscillating by +-amp (relative) around a mode crossover."""
    x = 1 + amp * (-1) ** k + noise
    if kind == "SM/RM":  # R = R_min, straight: RU/RR cross
        return 0.3 * ROBOT.r_min * x, 0.0, 0.3
    # A = 90 deg - zero_deg, no rotation: AU (OM) / AL (LM) cross
    a = math.pi / 2 - math.radians(FuzzySettings().zero_deg) * x
    return 0.3 / math.tan(a), 0.3, 0.0


def _switches(kind, amp, settings, n=100):
    rng = np.random.default_rng(3)
    ctrl = FuzzyController(ROBOT, settings)
    modes = set()
    for k in range(n):
        modes.add(ctrl.step(*_crossover(kind, amp, k, rng.uniform(-0.005, 0.005)), dt=0.1).mode)
    return ctrl.switches, modes


@pytest.mark.parametrize("kind", ["SM/RM", "OM/LM"])
@pytest.mark.parametrize("amp", [0.02, 0.15])
def test_hysteresis_and_dwell_prevent_chatter(kind, amp):
    paper, paper_modes = _switches(kind, amp, ControllerSettings(paper_exact=True))
    ours, _ = _switches(kind, amp, ControllerSettings())
    assert len(paper_modes) == 2 and paper >= 90  # the bare method flips nearly every step
    assert ours * 4 <= paper
    if amp < 0.05:  # inside the hysteresis band: no chatter at all
        assert ours <= 1


def test_dwell_delays_but_allows_a_real_switch():
    ctrl = FuzzyController(ROBOT)
    dwell_steps = round(ControllerSettings().min_dwell / 0.1)
    assert ctrl.step(0.0, 0.0, 0.3).mode == Mode.RM  # from reset: switch at once
    modes = [ctrl.step(0.5, 0.0, 0.0, dt=0.1).mode for _ in range(dwell_steps + 5)]
    assert modes[0] == Mode.RM  # dwell: still rotating
    assert modes[-1] == Mode.SM
    assert ctrl.switches == 2
    n_rm = modes.index(Mode.SM)
    assert dwell_steps - 2 <= n_rm <= dwell_steps + 1  # about min_dwell / dt steps
    ctrl.reset()
    assert ctrl.mode == Mode.SM and ctrl.switches == 0


# ---- controller: transition supervisor ----------------------------------------------------------
def _vectors(steer, speed) -> np.ndarray:
    steer, speed = np.asarray(steer), np.asarray(speed)
    return np.stack([speed * np.cos(steer), speed * np.sin(steer)], axis=-1)


def _step_drag(before: np.ndarray, target: np.ndarray, speed: np.ndarray, dt: float, k: int = 20) -> float:
    """Total drag averaged over one step while the wheels slew from ``before`` towards ``target``."""
    ts = (np.arange(k) + 0.5) / k * dt
    steer = before + np.clip(target - before, -ROBOT.steer_rate * ts[:, None], ROBOT.steer_rate * ts[:, None])
    return float(np.mean(kin.total_drag(ROBOT, steer, speed)))


def _drive(ctrl: FuzzyController, cmds, dt=0.05):
    """Run the controller; return per-step (drag, speeds, max misalignment, steer estimate).

    The wheels are modelled at the steering rate: with the supervisor, its own estimate;
    in paper_exact mode (no supervisor) a wheel model moved the same way. The drag is
    averaged over the step while the wheels slew (as the physics sees it).
    """
    actual = np.zeros(4)
    rate = ROBOT.steer_rate * dt
    log = []
    for cmd in cmds:
        before = ctrl.supervisor.steer.copy() if not ctrl.settings.paper_exact else actual.copy()
        w = ctrl.step(*cmd, dt=dt)
        steer, speed = np.array(w.steer), np.array(w.speed)
        if ctrl.settings.paper_exact:
            actual = actual + np.clip(steer - actual, -rate, rate)
            after = actual.copy()
        else:
            after = ctrl.supervisor.steer.copy()
        drag = _step_drag(before, steer, speed, dt)
        log.append((drag, speed, float(np.max(np.abs(steer - before))), after, w))
    return log


TRANSITIONS = {
    "SM forward -> LM": ((0.5, 0.0, 0.0), (0.0, 0.3, 0.0), Mode.LM),
    "SM forward -> RM": ((0.5, 0.0, 0.0), (0.0, 0.0, 0.3), Mode.RM),
    "SM turn -> LM": ((0.5, 0.0, 0.2), (0.0, -0.3, 0.0), Mode.LM),
    "SM turn -> OM": ((0.5, 0.0, 0.2), (0.5, 0.3, 0.0), Mode.OM),
}


@pytest.mark.parametrize("name", list(TRANSITIONS))
def test_supervisor_holds_speed_while_misaligned(name):
    first, second, new_mode = TRANSITIONS[name]
    # accel_limit off: the command jumps, so the supervisor alone must protect the wheels
    ctrl = FuzzyController(ROBOT, ControllerSettings(accel_limit=False))
    tol = ctrl.settings.supervisor.slip_tol
    log = _drive(ctrl, [first] * 20 + [second] * 40)
    target = target_wheels(ctrl.selector, *second)
    assert target.mode == new_mode
    # settled in the first mode at full speed
    drag, speed, err, _, w = log[19]
    assert w.mode == Mode.SM and err < 1e-9
    np.testing.assert_allclose(speed, target_wheels(ctrl.selector, *first).speed, atol=1e-12)
    after = log[20:]
    assert any(w.mode == new_mode for *_, w in after)
    held = [speed for _, speed, err, _, w in after if err >= math.radians(10)]
    assert len(held) >= 3  # it took several steps to steer into place ...
    for speed in held:  # ... with the wheels driven at a fraction of their target speed
        assert np.max(np.abs(speed)) <= 0.5 * np.max(np.abs(target.speed))
    assert max(d for d, *_ in log) < 0.05
    assert max(d for d, *_ in log) <= 2 * tol + 1e-9  # 4 wheels, each scrubbing at most tol
    # in the end: wheels at the targets and full speed again
    _, speed, err, estimate, w = log[-1]
    assert w.mode == new_mode and err < 1e-9
    np.testing.assert_allclose(estimate, w.steer, atol=1e-9)
    # the same wheel velocities as the steady-state target (possibly flipped by pi)
    np.testing.assert_allclose(_vectors(w.steer, w.speed), _vectors(target.steer, target.speed), atol=1e-9)
    np.testing.assert_allclose(np.abs(speed), np.abs(target.speed), atol=1e-9)
    assert np.max(np.abs(speed)) > 0.1


@pytest.mark.parametrize("name", ["SM forward -> RM", "SM turn -> LM", "SM turn -> OM"])
def test_driving_while_misaligned_drags(name):
    """Without the supervisor (paper_exact) the same transition scrubs the wheels."""
    first, second, _ = TRANSITIONS[name]
    ours = max(d for d, *_ in _drive(FuzzyController(ROBOT), [first] * 20 + [second] * 40))
    paper = max(d for d, *_ in _drive(FuzzyController(ROBOT, ControllerSettings(paper_exact=True)),
                                      [first] * 20 + [second] * 40))
    assert paper > 0.15
    assert ours < 0.05 and ours * 4 < paper


def test_supervisor_scale_and_measurements():
    sup = TransitionSupervisor(ROBOT, SupervisorSettings(slip_tol=0.02))
    target = np.zeros(4)
    speed = np.full(4, 0.5)
    for err_deg in (0.0, 2.0, 5.0, 8.0, 30.0, 89.0):
        sup.reset(np.full(4, math.radians(err_deg)))
        _, s = sup.step(target, speed, dt=0.0)
        slip = 0.5 * math.sin(math.radians(err_deg))
        scale = min(1.0, 0.02 / slip) if slip > 0 else 1.0
        np.testing.assert_allclose(s, scale * speed, atol=1e-12)
        assert np.max(np.abs(s)) * math.sin(math.radians(err_deg)) <= 0.02 + 1e-12
    # a measurement replaces the estimate; the worst wheel sets the scale of all four;
    # the gap of 40 deg closes by r = steer_rate dt in the step, so its mean is 40 deg - r / 2
    sup.reset()
    r = ROBOT.steer_rate * 0.01
    _, s = sup.step(target, speed, dt=0.01, measured_steer=np.array([0.0, 0.0, 0.0, math.radians(40)]))
    np.testing.assert_allclose(s, speed * 0.02 / (0.5 * math.sin(math.radians(40) - r / 2)), atol=1e-12)
    assert sup.steer[3] == pytest.approx(math.radians(40) - r)


@pytest.mark.parametrize("gap_deg", [2.0, 5.0, 10.0, 30.0])
def test_supervisor_bounds_the_step_mean_scrub(gap_deg):
    """A re-steer the wheels finish within the step is driven near full speed; a long one is held.

    Both keep the scrub averaged over the step (the wheels slewing at the steering
    rate) at or below slip_tol on every wheel; bounding it at the step's start instead
    (``over_step=False``) slows even a 2 deg re-steer.
    """
    dt, tol, speed = 0.1, 0.02, np.full(4, 0.8)
    gap = math.radians(gap_deg)
    out = {}
    for over in (True, False):
        sup = TransitionSupervisor(ROBOT, SupervisorSettings(slip_tol=tol, over_step=over))
        sup.reset(np.full(4, gap))
        _, s = sup.step(np.zeros(4), speed, dt)
        k = 200
        ts = (np.arange(k) + 0.5) / k * dt
        e = np.maximum(gap - ROBOT.steer_rate * ts, 0.0)  # each wheel's misalignment during the step
        assert float(np.mean(np.abs(s[0]) * np.sin(e))) <= tol + 1e-6
        out[over] = float(np.max(np.abs(s)))
    assert out[True] >= out[False]
    r = ROBOT.steer_rate * dt
    if gap <= r / 2:  # aligned in the first half of the step: full speed
        assert out[True] == pytest.approx(0.8)
    if gap_deg >= 2.0:
        assert out[False] < 0.8 * 0.75  # the start-of-step bound holds it back
    if gap > 2 * r:  # a mode change: held either way
        assert out[True] < 0.1


def test_accel_limit_smooths_a_step_command():
    ctrl = FuzzyController(ROBOT)
    dv = ROBOT.ax_max * 0.1
    out = [ctrl.step(0.75, 0.0, 0.0, dt=0.1).twist[0] for _ in range(12)]
    np.testing.assert_allclose(np.diff([0.0, *out])[:7], dv, atol=1e-12)  # ramps at ax_max
    assert out[-1] == pytest.approx(0.75)
    assert ctrl.stop().speed == [0.0] * 4 and ctrl.twist == (0.0, 0.0, 0.0)


def test_stop_zeroes_speeds():
    ctrl = FuzzyController(ROBOT)
    for _ in range(20):
        w = ctrl.step(0.5, 0.0, 0.1)
    assert max(abs(s) for s in w.speed) > 0.3
    stop = ctrl.stop()
    assert stop.speed == [0.0] * 4
    assert stop.steer == pytest.approx(ctrl.supervisor.steer.tolist())
    assert stop.steer == pytest.approx(w.steer)  # the wheels keep their angles
    assert stop.mode == ctrl.mode == Mode.SM
    assert stop.twist == (0.0, 0.0, 0.0)
