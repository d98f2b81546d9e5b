"""URDF of a 4WISD robot, generated from its :class:`RobotConfig` (no hand-kept model).

Kinematic tree (body frame: x forward, y left, z up; wheel order fl, fr, rl, rr)::

    chassis (box L_f x W_f x H_b, origin at its centre, z_c = h_clear + H_b / 2 above floor)
     +- steer_<w>  revolute about z at (x_i, y_i, r_w - z_c), limits +-steer_range
         +- wheel_<w>  continuous about the wheel's lateral axis y (cylinder r_w x w_w)

The chassis carries 80 % of the robot mass M; each of the four steering units
carries M / 20 (a quarter of it in the steering housing, three quarters in the
wheel). Inertias are those of solid primitives:

    box       I_xx = m (b^2 + c^2) / 12, ...           (sides a, b, c)
    cylinder  I_axis = m r^2 / 2,  I_perp = m (3 r^2 + w^2) / 12

The chassis origin is the base link's centre of mass, so the base pose pybullet
reports is the geometric centre of the robot. A positive wheel joint velocity rolls
the wheel forward along its steering direction (omega about +y, contact at -z).

Wheel collision geometry: the visual is always the cylinder. Bullet's cylinder-plane
contact hops between one and two points, which shakes the body (about 0.1 m/s^2 of
spurious acceleration and 4 % spin-rate error on the shipped robot); a sphere of the
wheel radius touches the floor in one point and rolls exactly, so it is the default
(``wheel_collision="sphere"``). Its contact has the same radius, lateral friction
and rolling kinematics; the tyre patch's scrub torque is modelled as spinning
friction by the world. ``"cylinder"`` keeps the literal shape.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from services.common.robot import WHEELS, RobotConfig

CHASSIS_MASS_FRACTION = 0.8
STEER_UNIT_WHEEL_FRACTION = 0.75  # share of a steering unit's mass in the wheel
STEER_TORQUE = 200.0  # [N m] steering motor effort limit (URDF <limit effort>)
DRIVE_HEADROOM = 2.0  # drive force / the force of the rated acceleration [-]
WHEEL_COLLISIONS = ("sphere", "cylinder")


def chassis_height(robot: RobotConfig) -> float:
    """z_c [m]: chassis centre (the base link origin) above the floor."""
    return robot.body_clearance + robot.body_height / 2


def wheel_torque(robot: RobotConfig) -> float:
    """Drive motor torque limit per wheel [N m]: T = k M a_max r_w / 4, k = DRIVE_HEADROOM.

    The four motors together can accelerate the robot at k a_max, which leaves room to
    overcome a dragging wheel; the shipped robot gets 30 N m (150 N at the rim).
    """
    return DRIVE_HEADROOM * robot.mass * max(robot.ax_max, robot.ay_max) * robot.wheel_radius / 4


def _box_inertia(m: float, a: float, b: float, c: float) -> tuple[float, float, float]:
    """(I_xx, I_yy, I_zz) [kg m^2] of a solid box of sides a, b, c."""
    return m * (b * b + c * c) / 12, m * (a * a + c * c) / 12, m * (a * a + b * b) / 12


def _inertial(m: float, ixx: float, iyy: float, izz: float, rpy: str = "0 0 0") -> str:
    return (f'<inertial><origin xyz="0 0 0" rpy="{rpy}"/><mass value="{m:.6g}"/>'
            f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>')


def _visual(geometry: str, rpy: str, colour: str) -> str:
    return (f'<visual><origin xyz="0 0 0" rpy="{rpy}"/><geometry>{geometry}</geometry>'
            f'<material name="{colour}"/></visual>')


def _collision(geometry: str, rpy: str = "0 0 0") -> str:
    return f'<collision><origin xyz="0 0 0" rpy="{rpy}"/><geometry>{geometry}</geometry></collision>'


def _chassis_link(robot: RobotConfig) -> str:
    m = CHASSIS_MASS_FRACTION * robot.mass
    a, b, c = robot.footprint_length, robot.footprint_width, robot.body_height
    box = f'<box size="{a:.6g} {b:.6g} {c:.6g}"/>'
    return (f'<link name="chassis">{_inertial(m, *_box_inertia(m, a, b, c))}'
            f'{_visual(box, "0 0 0", "orange")}{_collision(box)}</link>')


def _steer_unit(robot: RobotConfig, wheel: str, x: float, y: float, wheel_collision: str) -> str:
    """Steering link + joint and wheel link + joint of one corner, as URDF text."""
    unit = (1.0 - CHASSIS_MASS_FRACTION) * robot.mass / 4
    m_steer, m_wheel = unit * (1 - STEER_UNIT_WHEEL_FRACTION), unit * STEER_UNIT_WHEEL_FRACTION
    r, w = robot.wheel_radius, robot.wheel_width
    z = r - chassis_height(robot)
    housing = 0.1  # [m] side of the (collision-free) steering housing cube
    i_axis, i_perp = m_wheel * r * r / 2, m_wheel * (3 * r * r + w * w) / 12
    cyl_rpy = f"{math.pi / 2:.9f} 0 0"  # cylinder axis z -> lateral axis y
    cylinder = f'<cylinder radius="{r:.6g}" length="{w:.6g}"/>'
    collide = _collision(f'<sphere radius="{r:.6g}"/>') if wheel_collision == "sphere" else _collision(cylinder, cyl_rpy)
    lim = robot.steer_range
    return (
        f'<link name="steer_{wheel}_link">{_inertial(m_steer, *_box_inertia(m_steer, housing, housing, housing))}</link>'
        f'<joint name="steer_{wheel}" type="revolute"><parent link="chassis"/><child link="steer_{wheel}_link"/>'
        f'<origin xyz="{x:.6g} {y:.6g} {z:.6g}" rpy="0 0 0"/><axis xyz="0 0 1"/>'
        f'<limit lower="{-lim:.9f}" upper="{lim:.9f}" effort="{STEER_TORQUE}" velocity="{robot.steer_rate:.6g}"/></joint>'
        f'<link name="wheel_{wheel}_link">{_inertial(m_wheel, i_perp, i_perp, i_axis, cyl_rpy)}'
        f'{_visual(cylinder, cyl_rpy, "black")}{collide}</link>'
        f'<joint name="wheel_{wheel}" type="continuous"><parent link="steer_{wheel}_link"/>'
        f'<child link="wheel_{wheel}_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>'
        f'<limit effort="{wheel_torque(robot):.6g}" velocity="{robot.wheel_speed_max / r:.6g}"/></joint>'
    )


def robot_urdf(robot: RobotConfig, wheel_collision: str = "sphere") -> str:
    """The URDF text of ``robot``: chassis, 4 steering joints, 4 wheel joints."""
    if wheel_collision not in WHEEL_COLLISIONS:
        raise ValueError(f"wheel_collision must be one of {WHEEL_COLLISIONS}, got {wheel_collision!r}")
    materials = ('<material name="orange"><color rgba="0.95 0.55 0.1 1"/></material>'
                 '<material name="black"><color rgba="0.1 0.1 0.1 1"/></material>')
    units = "".join(_steer_unit(robot, w, float(x), float(y), wheel_collision)
                    for w, (x, y) in zip(WHEELS, robot.wheel_xy))
    return (f'<?xml version="1.0"?>\n<robot name={quoteattr(robot.name)}>{materials}'
            f"{_chassis_link(robot)}{units}</robot>\n")


def urdf_file(robot: RobotConfig, directory: str | Path | None = None, wheel_collision: str = "sphere") -> Path:
    """Write the URDF to a file named by its content hash and return the path.

    Default directory: ``$TMPDIR/swervenav_urdf``. Concurrent writers are safe: each
    writes a unique temporary file and renames it into place atomically.
    """
    text = robot_urdf(robot, wheel_collision)
    folder = Path(directory) if directory is not None else Path(tempfile.gettempdir()) / "swervenav_urdf"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"robot_{hashlib.sha1(text.encode()).hexdigest()[:16]}.urdf"
    if not path.is_file() or path.read_text() != text:
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".urdf.tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path
