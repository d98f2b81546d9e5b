"""PyBullet world: the robot's URDF on a floor with a scenario's obstacles, LiDAR and IMU.

One :class:`PybulletWorld` owns its own physics clients (DIRECT unless ``gui``), so
several worlds coexist in one process. Contents of the physics client:

- a floor plane (``floor``), static boxes and walls (``scenario.boxes()``, boundary
  walls included) and cylinders, each a mass-0 multibody with a name;
- dynamic obstacles (workers: cylinders 1.7 m high; carts: boxes 1.0 m high) moved
  kinematically every physics substep with ``resetBasePositionAndOrientation``: blind
  ones along :meth:`Dynamic.pose_at`, reactive ones (:mod:`services.sim.movers`) stepped
  once per control step with the robots' poses in view and placed in between;
- the robot (or ``robots`` of them, one body each, chassis colliding with each other)
  from :func:`services.sim.urdf.robot_urdf`. Its wheels (sphere contacts)
  touch only the floor; obstacles touch the chassis, whose footprint holds the wheels
  (the shipped wheels stick out 1.5 cm fore and aft at axle height, which is ignored).

Control (one :meth:`step`, ``n = round(dt f)`` substeps of h = 1 / f; the world
advances n h, which equals dt when dt f is an integer):

- steering: the position target d* moves towards the command d_cmd at the steering
  rate, d*_{k+1} = d*_k + clip(d_cmd - d*_k, -rate h, rate h), and the joint's
  ``POSITION_CONTROL`` tracks it with the ramp (d*_{k+1} - d*_k) / h as velocity
  feed-forward and its own velocity capped at 1.5 rate;
- driving: ``VELOCITY_CONTROL`` at s_i / r_w [rad/s] with the drive torque limit
  T = 2 M a_max r_w / 4 (:func:`services.sim.urdf.wheel_torque`); wheels and floor
  have lateral friction mu = 0.9, so a misaligned wheel really scrubs and drags the body;
  the tyre patch's scrub torque is spinning friction, T = mu_spin N, mu_spin = 0.02 m.
- commands are clipped to the steering range and the rim-speed limit; NaN / inf
  never reach pybullet (the angle keeps its current target, the speed becomes 0)
  and each step that held one counts in ``rejected_commands``.

Reported state (:class:`RobotState`): the true pose; the body twist
v_b = R(th)^T v_w, wz; the body acceleration a_b = R(th)^T (v_w(t) - v_w(t - dt)) / dt,
which is what a chassis-mounted accelerometer reads without gravity (differencing
world velocities and then rotating includes the rotating-frame term w x v_b that
d v_b / dt alone would miss); measured steering angles and rim speeds
s_i = r_w q_dot_i; drag = :func:`kinematics.drag` of the *measured* wheels; the first
non-floor body touching the robot during the step, and whether that was the other
body's doing (:func:`services.sim.movers.struck`, judged at the substep of contact).

LiDAR: the beams of :func:`lidar.beams_body` are cast from 0.3 m above the floor in
one ``rayTestBatch`` in a second, sensor-only client that holds the obstacles (and,
with several robots, every robot's footprint box, the scanning one's moved away) as
triangle meshes (cylinders as 32-sided prisms, at most 0.5 % of the radius inside
the true circle) and no robot. Bullet's ray tests against its convex primitives
(GJK casts) cost about 1 ms per 180 beams on the shipped scenarios, and the robot's
own shapes, which every beam starts on, another 1 ms even when masked out; meshes
without the robot take about 0.2 ms. The range is r = f_hit R_max (R_max where
nothing is hit), plus N(0, sigma^2) noise, clipped to [0, R_max].

Physics rate trade-off (2-core dev machine, CPU time, scan and IMU included): one
substep costs about 0.1 ms with the robot on its four wheel contacts and 20 solver
iterations (0.17 ms with the default 50, which tracks no better). Steady twists are
realised within 2 mm/s at any rate from 60 Hz up (motors are constraints); what the
rate buys is accuracy through transients. Over 18 s of random mode switches (a new
mode and twist every 0.3 s) the pose drifts from a 480 Hz reference by

    f [Hz]        60      120     240
    drift [m]     0.063   0.033   0.010
    steps/s       ~530    ~400    ~220

so 120 Hz (12 substeps per 10 Hz step) is the default: the most accurate rate that
still runs well above 300 control steps/s; pass 240 for reference runs.
"""

from __future__ import annotations

import bisect
import math
from types import TracebackType

import numpy as np
import pybullet as p

from services.common import kinematics
from services.common.robot import WHEELS, RobotConfig
from services.sim.lidar import LidarConfig, beams_body
from services.sim.movers import Movers, struck
from services.sim.scenario import Box, Cylinder, Dynamic, Scenario
from services.sim.state import RobotState
from services.sim.urdf import STEER_TORQUE, chassis_height, urdf_file, wheel_torque

FRICTION = 0.9  # lateral (Coulomb) friction of wheels and floor [-]
SPIN_FRICTION = 0.02  # [m] torsional friction of the tyre patch (torque / normal force)
SOLVER_ITERATIONS = 20
LIDAR_HEIGHT = 0.3  # [m] beam plane above the floor
WORKER_HEIGHT = 1.7  # [m]
CART_HEIGHT = 1.0  # [m]
PRISM_SIDES = 32  # polygon sides of a cylinder in the sensor scene
ROBOT_SENSOR_HEIGHT = 0.6  # [m] height of a robot's footprint box in the other robots' sensor scene
STEER_KP = 0.4  # POSITION_CONTROL position gain [-]
STEER_KD = 1.0  # POSITION_CONTROL velocity gain [-]
FLOOR = "floor"

# collision groups: wheels touch the floor only, the chassis the floor and obstacles
G_FLOOR, G_OBSTACLE, G_CHASSIS, G_WHEEL = 0x1, 0x2, 0x4, 0x8
MASKS = {G_FLOOR: G_CHASSIS | G_WHEEL, G_OBSTACLE: G_CHASSIS, G_CHASSIS: G_FLOOR | G_OBSTACLE, G_WHEEL: G_FLOOR}

Shape = Box | Cylinder


class _Body:
    """One robot's pybullet body, joints and control state inside a :class:`PybulletWorld`."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.body = -1  # physics body id
        self.sensor_body = -1  # its footprint in the sensor scene (what the other robots see)
        self.steer_joints: list[int] = []
        self.wheel_joints: list[int] = []
        self.target = np.zeros(4)  # [rad] rate-limited steering targets
        self.sent_steering: tuple[list[float], list[float]] | None = None  # last sent to pybullet
        self.v_world = np.zeros(2)  # [m/s] world linear velocity at the last step
        self.state: RobotState | None = None
        self.pose = (0.0, 0.0, 0.0)  # (x, y, yaw) of the last reported state

    @property
    def all_joints(self) -> list[int]:
        return self.steer_joints + self.wheel_joints


class PybulletWorld:
    """A scenario in PyBullet with one or more 4WISD robots; the fast backend's interface.

    With ``robots`` > 1 every robot is a body of the same physics client: their chassis
    collide with each other (a contact is reported with the other's name ``robot_<i>``)
    and each robot's LiDAR sees the others' footprints (boxes of the chassis outline in
    the sensor scene, moved to the robots' poses before a scan; a robot's own box is
    lifted out of the beam plane while it scans). The single-robot methods
    (:meth:`reset`, :meth:`step`, :attr:`state`) need ``robots == 1``; the ``*_all``
    methods and the ``robot`` argument of the sensors serve several.
    """

    def __init__(
        self,
        robot: RobotConfig,
        scenario: Scenario,
        lidar: LidarConfig = LidarConfig(),
        physics_hz: float = 120.0,
        gui: bool = False,
        seed: int | None = None,
        imu_noise: float = 0.02,
        robots: int = 1,
    ) -> None:
        if not math.isfinite(physics_hz) or physics_hz <= 0:
            raise ValueError(f"physics_hz must be > 0, got {physics_hz}")
        if robots < 1:
            raise ValueError(f"robots must be >= 1, got {robots}")
        self.robot = robot
        self.scenario = scenario
        self.lidar = lidar
        self.physics_hz = float(physics_hz)
        self.gui = bool(gui)  # visual shapes are only built for the GUI
        self.imu_noise = float(imu_noise)  # [m/s^2] and [rad/s], std of each IMU channel
        self.rng = np.random.default_rng(seed)
        self.time = 0.0  # [s], ticks / physics_hz
        self._ticks = 0  # physics substeps since reset
        self.rejected_commands = 0  # steps whose command held NaN / inf
        self.names: dict[int, str] = {}  # physics body id -> obstacle name
        self.client = self.sensor_client = -1
        self.bodies = [_Body(i) for i in range(robots)]
        try:
            self.client = _connect(p.GUI if gui else p.DIRECT)
            self.sensor_client = _connect(p.DIRECT)
            self._setup_physics()
            self._add_floor()
            for shape, name in _static_shapes(scenario):
                self._add_obstacle(shape, name)
            self._loops = [_Loop(d) for d in scenario.dynamic]
            self._movers = [self._add_obstacle(shape, name) for shape, name in _dynamic_shapes(scenario)]
            self._field = None  # blind movers: the loops, exactly at each substep's time
            if scenario.dynamic and scenario.movers.mode == "reactive":
                self._field = Movers([scenario.dynamic], [scenario.movers],
                                     (robot.footprint_length / 2, robot.footprint_width / 2),
                                     scenario.segments()[None], scenario.circles()[None])
            for b in self.bodies:
                self._add_robot(b)
        except BaseException:
            self.close()
            raise
        self._beam_origins, self._beam_dirs = beams_body(robot, lidar)
        self._wheel_forces = [wheel_torque(self.robot)] * 4  # [N m]
        self._sensor_time = -1.0  # [s] time the sensor scene's movers were placed at
        spread = 3.0 * (robot.footprint_length + robot.footprint_width)  # [m] apart until reset_all places them
        self.reset_all([(spread * i, 0.0, 0.0) for i in range(robots)])

    @property
    def robots(self) -> int:
        return len(self.bodies)

    # ---- building the world -------------------------------------------------------
    def _setup_physics(self) -> None:
        c = self.client
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / self.physics_hz, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1,
                                    physicsClientId=c)

    def _add_floor(self) -> None:
        c = self.client
        self.floor = p.createMultiBody(0.0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
                                       physicsClientId=c)
        self.names[self.floor] = FLOOR
        p.setCollisionFilterGroupMask(self.floor, -1, G_FLOOR, MASKS[G_FLOOR], physicsClientId=c)
        p.changeDynamics(self.floor, -1, lateralFriction=FRICTION, physicsClientId=c)

    def _add_obstacle(self, shape: Shape, name: str) -> tuple[int, int]:
        """A mass-0 body in the physics client (primitive) and the sensor client (mesh)."""
        c, yaw = self.client, getattr(shape, "yaw", 0.0)
        pos = [shape.center[0], shape.center[1], shape.height / 2]
        orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        if isinstance(shape, Box):
            half = [shape.size[0] / 2, shape.size[1] / 2, shape.height / 2]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.6, 0.6, 0.65, 1],
                                      physicsClientId=c) if self.gui else -1
            verts, idx = _box_mesh(*half)
        else:
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=shape.radius, height=shape.height, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=shape.radius, length=shape.height,
                                      rgbaColor=[0.3, 0.45, 0.8, 1], physicsClientId=c) if self.gui else -1
            verts, idx = _prism_mesh(shape.radius, shape.height / 2, PRISM_SIDES)
        body = p.createMultiBody(0.0, col, vis, pos, orn, physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, G_OBSTACLE, MASKS[G_OBSTACLE], physicsClientId=c)
        self.names[body] = name
        s = self.sensor_client
        mesh = p.createCollisionShape(p.GEOM_MESH, vertices=verts, indices=idx,
                                      flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=s)
        return body, p.createMultiBody(0.0, mesh, -1, pos, orn, physicsClientId=s)

    def _add_robot(self, b: _Body) -> None:
        c = self.client
        b.body = p.loadURDF(str(urdf_file(self.robot)), [3.0 * b.index, 0.0, chassis_height(self.robot)],
                            physicsClientId=c)
        self.names[b.body] = f"robot_{b.index}"
        index = {p.getJointInfo(b.body, j, physicsClientId=c)[1].decode(): j
                 for j in range(p.getNumJoints(b.body, physicsClientId=c))}
        b.steer_joints = [index[f"steer_{w}"] for w in WHEELS]
        b.wheel_joints = [index[f"wheel_{w}"] for w in WHEELS]
        # Chassis touch the floor, obstacles and (with several robots) each other.
        mask = MASKS[G_CHASSIS] | (G_CHASSIS if len(self.bodies) > 1 else 0)
        for link in [-1, *b.steer_joints]:
            p.setCollisionFilterGroupMask(b.body, link, G_CHASSIS, mask, physicsClientId=c)
        for link in [-1, *b.all_joints]:
            p.changeDynamics(b.body, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        for j in b.wheel_joints:
            p.setCollisionFilterGroupMask(b.body, j, G_WHEEL, MASKS[G_WHEEL], physicsClientId=c)
            p.changeDynamics(b.body, j, lateralFriction=FRICTION, rollingFriction=0.0,
                             spinningFriction=SPIN_FRICTION, physicsClientId=c)
        if len(self.bodies) > 1:  # the footprint the other robots' LiDARs see
            half = (self.robot.footprint_length / 2, self.robot.footprint_width / 2, ROBOT_SENSOR_HEIGHT / 2)
            verts, idx = _box_mesh(*half)
            s = self.sensor_client
            mesh = p.createCollisionShape(p.GEOM_MESH, vertices=verts, indices=idx,
                                          flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=s)
            b.sensor_body = p.createMultiBody(0.0, mesh, -1, [0.0, 0.0, -10.0], physicsClientId=s)

    # ---- dynamic obstacles --------------------------------------------------------
    def _place_movers(self, t: float, client: int, which: int, f: float = 1.0) -> None:
        """Move every dynamic obstacle to its pose at time t [s] (blind), or a fraction f of
        the last control step on (reactive); which: 0 physics, 1 sensor."""
        poses = self._mover_poses(t, f)
        for (x, y, yaw), loop, ids in zip(poses, self._loops, self._movers):
            quat = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
            p.resetBasePositionAndOrientation(ids[which], [x, y, loop.z], quat, physicsClientId=client)

    def _mover_poses(self, t: float, f: float = 1.0) -> list[tuple[float, float, float]]:
        if self._field is None:
            return [loop.pose(t) for loop in self._loops]
        return [tuple(map(float, q)) for q in self._field.pose_between(0, f)]

    def dynamic_poses(self) -> list[tuple[str, float, float, float]]:
        """(name, x [m], y [m], yaw [rad]) of every dynamic obstacle now."""
        return [(self.names[ids[0]], *q) for q, ids in zip(self._mover_poses(self.time), self._movers)]

    # ---- episode ------------------------------------------------------------------
    def reset(self, start: tuple[float, float, float]) -> RobotState:
        """Place the robot at (x [m], y [m], yaw [rad]) at rest, wheels straight, time 0."""
        self._single("reset")
        return self.reset_all([start])[0]

    def reset_all(self, starts) -> list[RobotState]:
        """Place robot i at ``starts[i]`` (x [m], y [m], yaw [rad]) at rest, wheels straight, time 0."""
        starts = [tuple(float(v) for v in s) for s in starts]
        if len(starts) != len(self.bodies):
            raise ValueError(f"{len(self.bodies)} robot(s) need as many start poses, got {len(starts)}")
        for s in starts:
            if len(s) != 3 or not all(math.isfinite(v) for v in s):
                raise ValueError(f"start pose must be 3 finite numbers, got {s}")
        c = self.client
        for b, (x, y, yaw) in zip(self.bodies, starts):
            p.resetBasePositionAndOrientation(b.body, [x, y, chassis_height(self.robot)],
                                              p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
            p.resetBaseVelocity(b.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
            for j in b.all_joints:
                p.resetJointState(b.body, j, 0.0, 0.0, physicsClientId=c)
            b.target = np.zeros(4)
            b.sent_steering = None
            self._command_steering(b, b.target, np.zeros(4))
            self._command_wheels(b, np.zeros(4))
            b.v_world = np.zeros(2)
        self.time, self._ticks = 0.0, 0
        self._sensor_time = -1.0
        if self._field is not None:
            self._field.reset([0])
        self._place_movers(0.0, c, 0)
        for b in self.bodies:
            b.state = self._read_state(b, 0.0, np.zeros(2), None, False)
        return self.states

    def step(self, steer: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> RobotState:
        """Apply wheel commands (steer (4,) [rad], rim speed (4,) [m/s]) for dt [s]."""
        self._single("step")
        return self.step_all(np.asarray(steer, dtype=float)[None], np.asarray(speed, dtype=float)[None], dt)[0]

    def step_all(self, steer: np.ndarray, speed: np.ndarray, dt: float = 0.1) -> list[RobotState]:
        """Apply every robot's wheel commands (steer, speed: (N, 4)) for dt [s], together."""
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        steer, speed = np.asarray(steer, dtype=float), np.asarray(speed, dtype=float)
        if steer.shape != (len(self.bodies), 4) or speed.shape != (len(self.bodies), 4):
            raise ValueError(f"steer and speed must be ({len(self.bodies)}, 4), got {steer.shape} and {speed.shape}")
        cmds = [self._sanitise(b, d, s) for b, d, s in zip(self.bodies, steer, speed)]
        n = max(1, int(round(dt * self.physics_hz)))
        h = 1.0 / self.physics_hz
        max_delta = self.robot.steer_rate * h  # [rad] per substep
        v_before = [b.v_world.copy() for b in self.bodies]
        collision: list[str | None] = [None] * len(self.bodies)
        hit_by = [False] * len(self.bodies)
        if self._field is not None:  # the movers see the robots where they are now
            self._field.step(n * h, np.array([[b.pose for b in self.bodies]]))
        for b, (_, speed_cmd) in zip(self.bodies, cmds):
            self._command_wheels(b, speed_cmd)
        for k in range(n):
            for b, (steer_cmd, _) in zip(self.bodies, cmds):
                delta = np.clip(steer_cmd - b.target, -max_delta, max_delta)
                b.target = b.target + delta
                self._command_steering(b, b.target, delta / h)
            self._ticks += 1
            self.time = self._ticks / self.physics_hz
            self._place_movers(self.time, self.client, 0, (k + 1) / n)
            p.stepSimulation(physicsClientId=self.client)
            for i, b in enumerate(self.bodies):
                if collision[i] is None:
                    collision[i] = self._contact_name(b)
                    hit_by[i] = collision[i] is not None and self._struck(b, collision[i], (k + 1) / n)
        for b, v0, hit, by in zip(self.bodies, v_before, collision, hit_by):
            b.state = self._read_state(b, n * h, v0, hit, by)
        return self.states

    def _single(self, what: str) -> None:
        if len(self.bodies) != 1:
            raise ValueError(f"{what}() drives a one-robot world; this one has {len(self.bodies)}: "
                             f"use {what}_all()")

    def _sanitise(self, b: _Body, steer: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Commands reaching pybullet: non-finite angles keep the current target, speeds 0."""
        d = np.asarray(steer, dtype=float).reshape(-1)
        s = np.asarray(speed, dtype=float).reshape(-1)
        if d.shape != (4,) or s.shape != (4,):
            raise ValueError(f"steer and speed must have 4 entries each, got {d.shape} and {s.shape}")
        bad_d, bad_s = ~np.isfinite(d), ~np.isfinite(s)
        if bad_d.any() or bad_s.any():
            self.rejected_commands += 1
        d = np.where(bad_d, b.target, d)
        s = np.where(bad_s, 0.0, s)
        lim, vmax = self.robot.steer_range, self.robot.wheel_speed_max
        return np.clip(d, -lim, lim), np.clip(s, -vmax, vmax)

    def _command_steering(self, b: _Body, target: np.ndarray, rate: np.ndarray) -> None:
        """Steering position targets [rad] with feed-forward rates [rad/s] (sent when changed)."""
        key = (target.tolist(), rate.tolist())
        if key == b.sent_steering:
            return
        b.sent_steering = key
        c = self.client
        for j, d, w in zip(b.steer_joints, *key):
            p.setJointMotorControl2(b.body, j, p.POSITION_CONTROL, targetPosition=d, targetVelocity=w,
                                    force=STEER_TORQUE, positionGain=STEER_KP, velocityGain=STEER_KD,
                                    maxVelocity=1.5 * self.robot.steer_rate, physicsClientId=c)

    def _command_wheels(self, b: _Body, speed: np.ndarray) -> None:
        """Wheel rim speeds [m/s] -> joint velocity targets s / r_w [rad/s], torque-limited."""
        p.setJointMotorControlArray(b.body, b.wheel_joints, p.VELOCITY_CONTROL,
                                    targetVelocities=(speed / self.robot.wheel_radius).tolist(),
                                    forces=self._wheel_forces, physicsClientId=self.client)

    def _contact_name(self, b: _Body) -> str | None:
        """Name of the first non-floor body touching robot ``b``, if any."""
        for cp in p.getContactPoints(bodyA=b.body, physicsClientId=self.client):
            if cp[2] != self.floor and cp[2] != b.body:
                return self.names.get(cp[2], f"body_{cp[2]}")
        return None

    def _struck(self, b: _Body, name: str, f: float) -> bool:
        """Whether robot ``b`` touching ``name`` (at a fraction f of this step) was that body's
        doing: a mover or another robot closing on it (static obstacles never are)."""
        c = self.client
        pos, quat = p.getBasePositionAndOrientation(b.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(b.body, physicsClientId=c)
        pose = np.array([pos[0], pos[1], _yaw(quat)])
        foot = (self.robot.footprint_length / 2, self.robot.footprint_width / 2)
        names = [self.names[ids[0]] for ids in self._movers]
        if name in names:
            j = names.index(name)
            x, y, yaw = self._mover_poses(self.time, f)[j]
            d = self.scenario.dynamic[j]
            if d.type == "worker":
                kind, shape = "circle", np.array([x, y, d.radius])
            else:
                kind, shape = "box", np.array([x, y, d.size[0] / 2, d.size[1] / 2, yaw])
            if self._field is not None:
                vel = self._field.vel[0, j]
            else:  # blind: the loop's velocity over the last physics substep
                dt = 1.0 / self.physics_hz
                vel = (np.array([x, y]) - self._loops[j].pose(self.time - dt)[:2]) / dt
            return struck(pose, (lin[0], lin[1], ang[2]), foot, kind, shape, vel)
        other = next((o for o in self.bodies if self.names[o.body] == name), None)
        if other is None:
            return False
        opos, oquat = p.getBasePositionAndOrientation(other.body, physicsClientId=c)
        olin, _ = p.getBaseVelocity(other.body, physicsClientId=c)
        shape = np.array([opos[0], opos[1], foot[0], foot[1], _yaw(oquat)])
        return struck(pose, (lin[0], lin[1], ang[2]), foot, "box", shape, np.array(olin[:2]))

    def _read_state(self, b: _Body, dt: float, v_before: np.ndarray, collision: str | None,
                    hit_by: bool) -> RobotState:
        c = self.client
        pos, quat = p.getBasePositionAndOrientation(b.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(b.body, physicsClientId=c)
        yaw = _yaw(quat)
        v_w = np.array(lin[:2])
        a_w = (v_w - v_before) / dt if dt > 0 else np.zeros(2)
        vx, vy = _to_body(v_w, yaw)
        ax, ay = _to_body(a_w, yaw)
        joints = p.getJointStates(b.body, b.all_joints, physicsClientId=c)
        steer = np.array([js[0] for js in joints[:4]])
        speed = np.array([js[1] for js in joints[4:]]) * self.robot.wheel_radius
        b.v_world = v_w
        b.pose = (pos[0], pos[1], yaw)
        return RobotState(pos[0], pos[1], yaw, vx, vy, ang[2], ax, ay, steer, speed,
                          kinematics.drag(self.robot, steer, speed), collision, hit_by)

    # ---- sensors ------------------------------------------------------------------
    @property
    def state(self) -> RobotState:
        """The state of the one robot reported by the last :meth:`reset` or :meth:`step`."""
        self._single("state")
        return self.bodies[0].state

    @property
    def states(self) -> list[RobotState]:
        """Every robot's state from the last reset or step."""
        return [b.state for b in self.bodies]

    def _place_sensor_scene(self, scanning: _Body) -> None:
        """Movers at the current time; the other robots' footprints at their poses, ours out of the way."""
        if self._sensor_time != self.time:
            self._place_movers(self.time, self.sensor_client, 1)
            self._sensor_time = self.time
        if len(self.bodies) == 1:
            return
        for b in self.bodies:
            x, y, yaw = b.pose
            z = -10.0 if b is scanning else ROBOT_SENSOR_HEIGHT / 2
            p.resetBasePositionAndOrientation(b.sensor_body, [x, y, z], [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)],
                                              physicsClientId=self.sensor_client)

    def scan_ranges(self, robot: int = 0) -> np.ndarray:
        """Ranges [m] of all 2 B beams of robot ``robot``, in :func:`lidar.beams_body` order."""
        b = self.bodies[robot]
        self._place_sensor_scene(b)
        s = b.state
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        rot = np.array([[cy, -sy], [sy, cy]])
        n = len(self._beam_dirs)
        start = np.empty((n, 3))
        start[:, :2] = self._beam_origins @ rot.T + (s.x, s.y)
        start[:, 2] = LIDAR_HEIGHT
        end = start.copy()
        end[:, :2] += (self._beam_dirs @ rot.T) * self.lidar.max_range
        hits = p.rayTestBatch(start, end, physicsClientId=self.sensor_client)
        frac = np.fromiter((h[2] if h[0] >= 0 else 1.0 for h in hits), dtype=float, count=n)
        r = frac * self.lidar.max_range
        if self.lidar.noise_std > 0:
            r = r + self.rng.normal(0.0, self.lidar.noise_std, n)
        return np.clip(r, 0.0, self.lidar.max_range)

    def imu(self, robot: int = 0) -> np.ndarray:
        """(ax [m/s^2], ay [m/s^2], wz [rad/s]) of robot ``robot`` in its body frame, with Gaussian noise."""
        s = self.bodies[robot].state
        clean = np.array([s.ax, s.ay, s.wz])
        return clean + self.rng.normal(0.0, self.imu_noise, 3) if self.imu_noise > 0 else clean

    # ---- lifetime -----------------------------------------------------------------
    def close(self) -> None:
        """Disconnect both clients (idempotent)."""
        for attr in ("client", "sensor_client"):
            cid = getattr(self, attr, -1)
            if cid >= 0:
                try:
                    p.disconnect(physicsClientId=cid)
                except p.error:
                    pass
                setattr(self, attr, -1)

    def __enter__(self) -> "PybulletWorld":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass


# ---- helpers ---------------------------------------------------------------------------
def _connect(method: int) -> int:
    client = p.connect(method)
    if client < 0:
        raise RuntimeError("pybullet: cannot connect (GUI needs a display; use gui=False)")
    return client


class _Loop:
    """:meth:`Dynamic.pose_at` with the closed polyline precomputed (same result, ~20x faster)."""

    def __init__(self, d: Dynamic) -> None:
        pts = [tuple(map(float, w)) for w in (*d.waypoints, d.waypoints[0])]
        self.start = pts[0]
        self.segs = [(a[0], a[1], b[0] - a[0], b[1] - a[1]) for a, b in zip(pts[:-1], pts[1:])]
        self.lens = [math.hypot(dx, dy) for _, _, dx, dy in self.segs]
        self.ends = list(np.cumsum(self.lens))  # [m] arc length at each segment's end
        self.total = float(sum(self.lens))
        self.speed = float(d.speed)
        self.z = (WORKER_HEIGHT if d.type == "worker" else CART_HEIGHT) / 2

    def pose(self, t: float) -> tuple[float, float, float]:
        """(x [m], y [m], heading [rad]) at time t [s]."""
        if self.total <= 0 or self.speed <= 0:
            return self.start[0], self.start[1], 0.0
        s = (self.speed * t) % self.total
        i = min(bisect.bisect_right(self.ends, s), len(self.segs) - 1)
        x0, y0, dx, dy = self.segs[i]
        f = (s - (self.ends[i] - self.lens[i])) / max(self.lens[i], 1e-9)
        return x0 + dx * f, y0 + dy * f, math.atan2(dy, dx)


def _static_shapes(scn: Scenario) -> list[tuple[Shape, str]]:
    """Static primitives with unique fallback names (boxes and walls, then cylinders)."""
    out: list[tuple[Shape, str]] = [(b, b.name or f"box_{i}") for i, b in enumerate(scn.boxes())]
    return out + [(c, c.name or f"cylinder_{i}") for i, c in enumerate(scn.cylinders())]


def _dynamic_shapes(scn: Scenario) -> list[tuple[Shape, str]]:
    """Each mover's body at t = 0: a worker cylinder or a cart box."""
    out: list[tuple[Shape, str]] = []
    for i, d in enumerate(scn.dynamic):
        x, y, _ = d.pose_at(0.0)
        name = d.name or f"{d.type}_{i}"
        if d.type == "worker":
            out.append((Cylinder((x, y), d.radius, WORKER_HEIGHT, name), name))
        else:
            out.append((Box((x, y), tuple(d.size), 0.0, CART_HEIGHT, name), name))
    return out


def _box_mesh(hx: float, hy: float, hz: float) -> tuple[list[list[float]], list[int]]:
    """Vertices and outward-wound triangles of a box of half extents (hx, hy, hz)."""
    verts = [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    faces = [0, 1, 3, 0, 3, 2, 4, 6, 7, 4, 7, 5, 0, 4, 5, 0, 5, 1,
             2, 3, 7, 2, 7, 6, 0, 2, 6, 0, 6, 4, 1, 5, 7, 1, 7, 3]
    return verts, faces


def _prism_mesh(radius: float, hz: float, sides: int) -> tuple[list[list[float]], list[int]]:
    """A regular prism, vertices on the circle of ``radius`` (inside it by <= r (1 - cos(pi / n)))."""
    ang = [2 * math.pi * k / sides for k in range(sides)]
    verts = [[radius * math.cos(a), radius * math.sin(a), z] for z in (-hz, hz) for a in ang]
    faces: list[int] = []
    for i in range(sides):
        j = (i + 1) % sides
        faces += [i, j, sides + j, i, sides + j, sides + i]
    for i in range(1, sides - 1):
        faces += [0, i + 1, i, sides, sides + i, sides + i + 1]
    return verts, faces


def _to_body(v: np.ndarray, yaw: float) -> tuple[float, float]:
    """World vector (2,) -> body frame: R(yaw)^T v."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * v[0] + s * v[1], -s * v[0] + c * v[1]


def _yaw(q: tuple[float, float, float, float]) -> float:
    """Yaw [rad] of a quaternion (x, y, z, w): atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
