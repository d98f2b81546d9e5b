"""Foxglove's view of the bus: bus messages as Foxglove well-known messages.

One pure function, :func:`views_of`, used by the recorder (into the MCAP file, beside the
raw keys) and by the live bridge (``swervenav foxglove``):

=======================  ===========================  ===============================================
bus key                  Foxglove topic               schema
=======================  ===========================  ===============================================
swervenav/<r>/odom       /tf                          foxglove.FrameTransform  world -> robot_<r>
swervenav/<r>/points     /<r>/points                  foxglove.PointCloud      in robot_<r> (x, y, z=0)
swervenav/<r>/path       /<r>/path                    foxglove.PosesInFrame    in world
swervenav/<r>/goal       /<r>/goal                    foxglove.PoseInFrame     in world
swervenav/<r>/mode       /<r>/mode                    JSON: mode, index (SM=0 .. RM=3), memberships
swervenav/world/obst..   /world/obstacles             foxglove.SceneUpdate     boxes and cylinders
=======================  ===========================  ===============================================

The robot's pose is the transform world -> robot_<r>: translation (x, y, 0), rotation
the quaternion of a yaw about z, q = (0, 0, sin(yaw / 2), cos(yaw / 2)).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from foxglove.messages import (Color, CubePrimitive, CylinderPrimitive, FrameTransform, PackedElementField,
                               PackedElementFieldNumericType, PointCloud, Pose, PoseInFrame, PosesInFrame,
                               Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3)

from services.common import msgs
from services.common.msgs import MODE_NAMES

WORLD_FRAME = "world"
MODE_SCHEMA = {"title": "swervenav.ModeView", "type": "object",
               "properties": {"mode": {"type": "string", "enum": list(MODE_NAMES)},
                              "index": {"type": "integer", "minimum": 0, "maximum": len(MODE_NAMES) - 1},
                              "memberships": {"type": "object",
                                              "properties": {m: {"type": "number"} for m in MODE_NAMES}}}}


@dataclass(frozen=True)
class ViewSchema:
    name: str  # e.g. foxglove.FrameTransform
    encoding: str  # the channel's message encoding: protobuf | json
    encoding_name: str  # the schema's encoding: protobuf | jsonschema
    data: bytes  # a protobuf FileDescriptorSet, or the JSON Schema


@dataclass(frozen=True)
class View:
    topic: str
    schema: ViewSchema
    data: bytes


def robot_frame(robot: str) -> str:
    return f"robot_{robot}"


@lru_cache(maxsize=None)
def _proto_schema(cls: type) -> ViewSchema:
    s = cls.get_schema()
    return ViewSchema(s.name, "protobuf", s.encoding, bytes(s.data))


MODE_VIEW = ViewSchema("swervenav.ModeView", "json", "jsonschema", json.dumps(MODE_SCHEMA).encode())


STAMP_MAX = 2.0**32 - 1.0  # [s] Foxglove's Timestamp holds uint32 seconds
F32_MAX = 3.0e38  # float32 range (a valid message's float64 may exceed it)


def _stamp(t: float) -> Timestamp:
    t = min(max(t, 0.0), STAMP_MAX)
    sec = int(t)
    return Timestamp(sec, min(int((t - sec) * 1e9), 999_999_999))


def _yaw(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _pose(x: float, y: float, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=_yaw(yaw))


def _proto(topic: str, msg) -> View:
    return View(topic, _proto_schema(type(msg)), msg.encode())


_XYZ = [PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
        for i, n in enumerate("xyz")]


def _obstacles(msg: msgs.Obstacles) -> SceneUpdate:
    grey = Color(r=0.55, g=0.55, b=0.6, a=0.9)
    cubes = [CubePrimitive(pose=_pose(x, y, yaw), size=Vector3(x=l, y=w, z=1.0), color=grey)
             for x, y, l, w, yaw in msg.boxes]
    cylinders = [CylinderPrimitive(pose=_pose(x, y), size=Vector3(x=2 * r, y=2 * r, z=1.0), bottom_scale=1.0,
                                   top_scale=1.0, color=grey) for x, y, r in msg.circles]
    entity = SceneEntity(timestamp=_stamp(msg.stamp), frame_id=WORLD_FRAME, id="obstacles", cubes=cubes,
                         cylinders=cylinders)
    return SceneUpdate(entities=[entity])


def views_of(key_expr: str, msg: msgs.Message) -> list[View]:
    """The Foxglove messages that show bus message ``msg`` of key ``key_expr`` (maybe none)."""
    try:
        robot, topic = msgs.parse_key(key_expr)
    except ValueError:
        return []
    if robot == "world":
        return [_proto("/world/obstacles", _obstacles(msg))] if topic == "obstacles" else []  # type: ignore[arg-type]
    t = _stamp(msg.stamp)
    if isinstance(msg, msgs.Odom):
        tf = FrameTransform(timestamp=t, parent_frame_id=WORLD_FRAME, child_frame_id=robot_frame(robot),
                            translation=Vector3(x=msg.x, y=msg.y, z=0.0), rotation=_yaw(msg.yaw))
        return [_proto("/tf", tf)]
    if isinstance(msg, msgs.ScanPoints):
        xyz = np.zeros((len(msg.points), 3), dtype="<f4")
        if msg.points:
            xyz[:, :2] = np.clip(np.asarray(msg.points, dtype=float), -F32_MAX, F32_MAX)
        data = xyz.tobytes()
        cloud = PointCloud(timestamp=t, frame_id=robot_frame(robot), pose=_pose(0.0, 0.0), point_stride=12,
                           fields=_XYZ, data=data)
        return [_proto(f"/{robot}/points", cloud)]
    if isinstance(msg, msgs.Path):
        poses = [_pose(x, y) for x, y in msg.points]
        return [_proto(f"/{robot}/path", PosesInFrame(timestamp=t, frame_id=WORLD_FRAME, poses=poses))]
    if isinstance(msg, msgs.Goal):
        return [_proto(f"/{robot}/goal", PoseInFrame(timestamp=t, frame_id=WORLD_FRAME, pose=_pose(msg.x, msg.y)))]
    if isinstance(msg, msgs.ModeMsg):
        body = {"mode": msg.mode, "index": MODE_NAMES.index(msg.mode), "memberships": dict(msg.memberships)}
        return [View(f"/{robot}/mode", MODE_VIEW, json.dumps(body).encode())]
    return []
