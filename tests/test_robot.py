"""RobotConfig: the shipped robot, YAML/TOML copies, overrides, derived geometry, errors."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.common.robot import DEFAULT_ROBOT_FILE, WHEELS, ConfigError, RobotConfig, default_robot

DEFAULT = default_robot()


def _toml(values: dict) -> str:
    """A flat TOML document (no tomli_w needed: strings, numbers and bools only)."""
    lines = []
    for k, v in values.items():
        if isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v, bool):
            lines.append(f"{k} = {'true' if v else 'false'}")
        else:
            lines.append(f"{k} = {v!r}")
    return "\n".join(lines) + "\n"


def _write(path: Path, values: dict) -> Path:
    if path.suffix == ".toml":
        path.write_text(_toml(values))
    else:
        path.write_text(yaml.safe_dump(values, sort_keys=False))
    return path


# ---- the shipped robot ------------------------------------------------------------------
def test_default_matches_the_method():
    r = RobotConfig.load()
    assert r == DEFAULT
    assert r.name == "4wisd-agv"
    assert r.wheelbase == pytest.approx(2.03)
    assert r.track == pytest.approx(1.02)
    np.testing.assert_allclose(r.limits, [0.75, 0.35, 0.32])
    assert r.steer_limit_deg == 45.0
    assert r.steer_range_deg >= 90.0


def test_default_file_is_every_field():
    raw = yaml.safe_load(DEFAULT_ROBOT_FILE.read_text())
    assert set(raw) == {f.name for f in dataclasses.fields(RobotConfig)}
    assert RobotConfig.from_dict(raw) == DEFAULT


def test_derived_geometry():
    r = DEFAULT
    L, W = r.wheelbase, r.track
    assert r.spin_radius == pytest.approx(math.sqrt((L / 2) ** 2 + (W / 2) ** 2))
    assert r.inertia == pytest.approx(r.mass * (L**2 + W**2) / 12)
    # lateral and rotational kinetic energy are equal at |vy / wz| = energy_radius
    vy, wz = r.energy_radius * 0.3, 0.3
    assert r.mass * vy**2 / 2 == pytest.approx(r.inertia * wz**2 / 2)
    assert r.steer_limit == pytest.approx(math.pi / 4)
    assert r.steer_range == pytest.approx(math.pi / 2)
    assert r.steer_rate == pytest.approx(math.radians(r.steer_rate_deg))
    # the method's group uses R_min of about 1.55 m for this geometry
    assert 1.4 < r.r_min < 1.6
    assert r.r_min == pytest.approx(W / 2 + (L / 2) / math.tan(math.radians(45)))
    assert r.wheel_xy.shape == (4, 2)
    assert len(WHEELS) == 4
    fl, fr, rl, rr = r.wheel_xy
    assert fl[0] > 0 and fl[1] > 0 and fr[0] > 0 and fr[1] < 0
    assert rl[0] < 0 and rl[1] > 0 and rr[0] < 0 and rr[1] < 0
    np.testing.assert_allclose(np.hypot(*r.wheel_xy.T), r.spin_radius)
    np.testing.assert_allclose(fl - rl, [L, 0])
    np.testing.assert_allclose(fl - fr, [0, W])


def test_frozen_and_round_trip():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT.wheelbase = 3.0  # type: ignore[misc]
    assert RobotConfig.from_dict(DEFAULT.to_dict()) == DEFAULT


# ---- copies and overrides ---------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".toml"])
def test_load_copy(tmp_path, suffix):
    path = _write(tmp_path / f"robot{suffix}", DEFAULT.to_dict())
    assert RobotConfig.load(path) == DEFAULT
    assert RobotConfig.load(str(path)) == DEFAULT


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
def test_load_other_robot(tmp_path, suffix):
    values = DEFAULT.to_dict() | {"name": "small", "wheelbase": 1.0, "track": 0.6, "steer_limit_deg": 30}
    r = RobotConfig.load(_write(tmp_path / f"small{suffix}", values))
    assert r.name == "small"
    assert r.wheelbase == 1.0 and r.track == 0.6
    assert isinstance(r.steer_limit_deg, float)
    assert r.r_min == pytest.approx(0.3 + 0.5 / math.tan(math.radians(30)))


def test_overrides():
    r = RobotConfig.load(steer_limit_deg=30.0, vx_max=1.5)
    assert r.steer_limit_deg == 30.0 and r.vx_max == 1.5
    assert r.wheelbase == DEFAULT.wheelbase
    assert r.r_min > DEFAULT.r_min  # less steering, wider turns
    assert DEFAULT.steer_limit_deg == 45.0  # the default is untouched


def test_overrides_on_a_copy(tmp_path):
    path = _write(tmp_path / "robot.toml", DEFAULT.to_dict())
    r = RobotConfig.load(path, name="renamed", mass=150)
    assert r.name == "renamed" and r.mass == 150.0
    assert r.inertia == pytest.approx(DEFAULT.inertia / 2)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"mass": -1.0}, "mass"),
        ({"track": 0}, "track"),
        ({"vx_max": "fast"}, "vx_max"),
        ({"colour": "red"}, "colour"),
        ({"steer_limit_deg": 90.0}, "steer_limit_deg"),
    ],
)
def test_bad_overrides(override, field):
    with pytest.raises(ConfigError, match=field) as exc:
        RobotConfig.load(**override)
    assert str(DEFAULT_ROBOT_FILE) in str(exc.value)


# ---- malformed files --------------------------------------------------------------------
def _drop(key):
    def edit(d):
        del d[key]
        return d

    return edit


def _set(**kv):
    return lambda d: d | kv


BAD_FIELDS = {
    "missing field": (_drop("mass"), "mass"),
    "missing name": (_drop("name"), "name"),
    "unknown field": (_set(colour=3), "colour"),
    "negative number": (_set(wheelbase=-2.03), "wheelbase"),
    "zero": (_set(wheel_radius=0.0), "wheel_radius"),
    "string number": (_set(vx_max="0.75"), "vx_max"),
    "word": (_set(track="wide"), "track"),
    "bool": (_set(mass=True), "mass"),
    "list": (_set(vy_max=[0.35]), "vy_max"),
    "steer limit 90": (_set(steer_limit_deg=90.0), "steer_limit_deg"),
    "steer limit 120": (_set(steer_limit_deg=120.0, steer_range_deg=130.0), "steer_limit_deg"),
    "steer limit above range": (_set(steer_limit_deg=80.0, steer_range_deg=75.0), "steer_limit_deg"),
    "range below 90": (_set(steer_limit_deg=45.0, steer_range_deg=80.0), "steer_range_deg"),
}


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
@pytest.mark.parametrize("case", sorted(BAD_FIELDS))
def test_bad_field(tmp_path, suffix, case):
    edit, field = BAD_FIELDS[case]
    path = _write(tmp_path / f"bad{suffix}", edit(DEFAULT.to_dict()))
    with pytest.raises(ConfigError) as exc:
        RobotConfig.load(path)
    msg = str(exc.value)
    assert str(path) in msg
    assert field in msg


@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_non_finite_yaml(tmp_path, value):
    text = DEFAULT_ROBOT_FILE.read_text().replace("mass: 300.0", f"mass: {value}")
    assert f"mass: {value}" in text
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mass") as exc:
        RobotConfig.load(path)
    assert str(path) in str(exc.value)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="not found") as exc:
        RobotConfig.load(path)
    assert str(path) in str(exc.value)


def test_directory_is_not_a_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        RobotConfig.load(tmp_path)


@pytest.mark.parametrize(
    "name, text",
    [
        ("robot.yaml", "wheelbase: [2.03\ntrack: 1.02\n"),
        ("robot.yaml", "wheelbase: 2.03\n  track: : 1.02\n"),
        ("robot.toml", "wheelbase = \n"),
        ("robot.toml", "[robot\nwheelbase = 2.03\n"),
    ],
)
def test_unparsable(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match="cannot parse") as exc:
        RobotConfig.load(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("text", ["", "- 1\n- 2\n", "just a string\n", "42\n"])
def test_not_a_mapping(tmp_path, text):
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mapping") as exc:
        RobotConfig.load(path)
    assert str(path) in str(exc.value)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)
