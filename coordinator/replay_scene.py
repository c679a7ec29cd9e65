"""Foxglove 3D messages that show the leg moving: transforms of its links and their geometry.

The transform chain mirrors sim/urdf.py: world -> mount -> coxa (hip yaw about z) -> femur (hip pitch
about -y, after the coxa) -> tibia (knee about +y, after the femur) -> tcp (after the tibia).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from farm.task import LegSpec
from farm.wire import WireTrajectory

FRAMES = ("mount", "coxa", "femur", "tibia", "tcp")


def _quat(axis: tuple[float, float, float], angle: float) -> Quaternion:
    s = math.sin(angle / 2)
    return Quaternion(x=axis[0] * s, y=axis[1] * s, z=axis[2] * s, w=math.cos(angle / 2))


def link_transforms(
    leg: LegSpec, q: npt.ArrayLike
) -> list[tuple[str, str, tuple[float, float, float], Quaternion]]:
    yaw, pitch, knee = (float(a) for a in np.asarray(q)[:3])
    none = Quaternion(w=1.0)
    return [
        ("world", "mount", (0.0, 0.0, leg.mount_height), none),
        ("mount", "coxa", (0.0, 0.0, 0.0), _quat((0, 0, 1), yaw)),
        ("coxa", "femur", (leg.coxa_length, 0.0, 0.0), _quat((0, -1, 0), pitch)),
        ("femur", "tibia", (0.0, 0.0, -leg.femur_length), _quat((0, 1, 0), knee)),
        ("tibia", "tcp", (0.0, 0.0, -leg.tibia_length), none),
    ]


def frame_transforms(leg: LegSpec, q: npt.ArrayLike, t: float) -> bytes:
    msg = FrameTransforms()
    for parent, child, xyz, rot in link_transforms(leg, q):
        tf = FrameTransform(
            parent_frame_id=parent, child_frame_id=child, translation=Vector3(x=xyz[0], y=xyz[1], z=xyz[2])
        )
        tf.rotation.CopyFrom(rot)
        tf.timestamp.FromNanoseconds(int(t * 1e9))
        msg.transforms.append(tf)
    return msg.SerializeToString()


def _cylinder(
    length: float, radius: float, centre: tuple[float, float, float], along_x: bool, color: Color
) -> CylinderPrimitive:
    pose = Pose(position=Vector3(x=centre[0], y=centre[1], z=centre[2]))
    pose.orientation.CopyFrom(_quat((0, 1, 0), math.pi / 2) if along_x else Quaternion(w=1.0))
    return CylinderPrimitive(
        pose=pose,
        size=Vector3(x=2 * radius, y=2 * radius, z=length),
        bottom_scale=1,
        top_scale=1,
        color=color,
    )


def _line(points: npt.ArrayLike, color: Color, thickness: float) -> LinePrimitive:
    line = LinePrimitive(
        type=LinePrimitive.LINE_STRIP, thickness=thickness, scale_invariant=True, color=color
    )
    line.pose.orientation.w = 1.0
    for x, y, z in np.asarray(points, dtype=float):
        line.points.append(Point3(x=x, y=y, z=z))
    return line


def scene_update(
    leg: LegSpec, tr: WireTrajectory, ideal: npt.ArrayLike, eval_id: int, fitness: float, t: float
) -> bytes:
    """Link geometry locked to the link frames, the ideal path (green) and the TCP path (orange)."""
    grey = Color(r=0.6, g=0.65, b=0.7, a=1.0)
    r = leg.radius
    links = {
        "coxa": _cylinder(leg.coxa_length, r, (leg.coxa_length / 2, 0, 0), True, grey),
        "femur": _cylinder(leg.femur_length, r, (0, 0, -leg.femur_length / 2), False, grey),
        "tibia": _cylinder(leg.tibia_length, 0.8 * r, (0, 0, -leg.tibia_length / 2), False, grey),
    }
    ns = int(t * 1e9)
    update = SceneUpdate()
    for frame, cyl in links.items():
        e = SceneEntity(frame_id=frame, id=f"leg/{frame}", frame_locked=True)
        e.timestamp.FromNanoseconds(ns)
        e.cylinders.append(cyl)
        update.entities.append(e)
    paths = SceneEntity(frame_id="world", id="paths", frame_locked=False)
    paths.timestamp.FromNanoseconds(ns)
    paths.lines.append(_line(ideal, Color(r=0.2, g=0.8, b=0.3, a=1.0), 3.0))
    paths.lines.append(_line(tr.tcp, Color(r=1.0, g=0.55, b=0.1, a=1.0), 3.0))
    label = TextPrimitive(billboard=True, font_size=14, scale_invariant=True, color=Color(r=1, g=1, b=1, a=1))
    label.text = f"evaluation {eval_id}: fitness {fitness:.4f}"
    label.pose.position.z = leg.mount_height + 0.1
    label.pose.orientation.w = 1.0
    paths.texts.append(label)
    update.entities.append(paths)
    return update.SerializeToString()
