"""Foxglove 3D messages that show the leg moving: transforms of its links and their geometry.

The transform chain mirrors sim/urdf.py: world -> mount -> coxa (hip yaw about z) -> femur (hip pitch
about -y, after the coxa) -> tibia (knee about +y, after the femur) -> tcp (after the tibia).
The walker (sim/hexapod.py) is world -> body (its recorded pose) -> six such chains, ``leg{i}/mount``
on the body's sides, each drawn with that robot's own (fuzzy) link lengths.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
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

from farm.geometry import MOUNTS_Y, LegGeometry, fuzzy_legs
from farm.task import HexapodSpec, LegSpec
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


Link = tuple[str, str, tuple[float, float, float], Quaternion]


def walker_transforms(
    spec: HexapodSpec, position: npt.ArrayLike, orientation: npt.ArrayLike, q: npt.ArrayLike
) -> list[Link]:
    """world -> body at its recorded pose, then each leg's chain under ``leg{i}/``."""
    x, y, z = (float(v) for v in np.asarray(position)[:3])
    qx, qy, qz, qw = (float(v) for v in np.asarray(orientation)[:4])
    angles = np.asarray(q, dtype=float)
    out: list[Link] = [("world", "body", (x, y, z), Quaternion(x=qx, y=qy, z=qz, w=qw))]
    bx = spec.body_size[0]
    for i, g in enumerate(fuzzy_legs(spec)):
        side = 1.0 if i < 3 else -1.0
        yaw0 = 0.0 if side > 0 else math.pi
        yaw, pitch, knee = (float(a) for a in angles[3 * i : 3 * i + 3])
        p = f"leg{i}/"
        out += [
            ("body", p + "mount", (side * bx / 2, MOUNTS_Y[i % 3], 0.0), _quat((0, 0, 1), yaw0)),
            (p + "mount", p + "coxa", (0.0, 0.0, 0.0), _quat((0, 0, 1), yaw)),
            (p + "coxa", p + "femur", (g.coxa_length, 0.0, 0.0), _quat((0, -1, 0), pitch)),
            (p + "femur", p + "tibia", (0.0, 0.0, -g.femur_length), _quat((0, 1, 0), knee)),
            (p + "tibia", p + "tcp", (0.0, 0.0, -g.tibia_length), Quaternion(w=1.0)),
        ]
    return out


def walker_frame_transforms(
    spec: HexapodSpec, position: npt.ArrayLike, orientation: npt.ArrayLike, q: npt.ArrayLike, t: float
) -> bytes:
    return _transforms(walker_transforms(spec, position, orientation, q), t)


def frame_transforms(leg: LegSpec, q: npt.ArrayLike, t: float) -> bytes:
    return _transforms(link_transforms(leg, q), t)


def _transforms(links: list[Link], t: float) -> bytes:
    msg = FrameTransforms()
    for parent, child, xyz, rot in links:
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


def _leg_cylinders(g: LegGeometry, color: Color) -> dict[str, CylinderPrimitive]:
    r = g.radius
    return {
        "coxa": _cylinder(g.coxa_length, r, (g.coxa_length / 2, 0, 0), True, color),
        "femur": _cylinder(g.femur_length, r, (0, 0, -g.femur_length / 2), False, color),
        "tibia": _cylinder(g.tibia_length, 0.8 * r, (0, 0, -g.tibia_length / 2), False, color),
    }


def walker_scene(
    spec: HexapodSpec, tr: WireTrajectory, walked: float, eval_id: int, fitness: float, t: float
) -> bytes:
    """The body box and the six legs locked to their frames, the body's path (orange) and a label."""
    grey = Color(r=0.6, g=0.65, b=0.7, a=1.0)
    ns = int(t * 1e9)
    update = SceneUpdate()
    body = SceneEntity(frame_id="body", id="walker/body", frame_locked=True)
    body.timestamp.FromNanoseconds(ns)
    bx, by, bz = spec.body_size
    cube = CubePrimitive(size=Vector3(x=bx, y=by, z=bz), color=Color(r=0.3, g=0.45, b=0.8, a=1.0))
    cube.pose.orientation.w = 1.0
    body.cubes.append(cube)
    update.entities.append(body)
    for i, g in enumerate(fuzzy_legs(spec)):
        for frame, cyl in _leg_cylinders(g, grey).items():
            e = SceneEntity(frame_id=f"leg{i}/{frame}", id=f"walker/leg{i}/{frame}", frame_locked=True)
            e.timestamp.FromNanoseconds(ns)
            e.cylinders.append(cyl)
            update.entities.append(e)
    paths = SceneEntity(frame_id="world", id="paths", frame_locked=False)
    paths.timestamp.FromNanoseconds(ns)
    ground = np.asarray(tr.tcp, dtype=float).copy()
    ground[:, 2] = 0.002  # the body's track on the ground
    paths.lines.append(_line(ground, Color(r=1.0, g=0.55, b=0.1, a=1.0), 3.0))
    label = TextPrimitive(billboard=True, font_size=14, scale_invariant=True, color=Color(r=1, g=1, b=1, a=1))
    label.text = f"evaluation {eval_id}: fitness {fitness:.4f} ({walked:+.2f} m walked)"
    label.pose.position.x, label.pose.position.y = float(tr.tcp[0, 0]), float(tr.tcp[0, 1])
    label.pose.position.z = 0.8
    label.pose.orientation.w = 1.0
    paths.texts.append(label)
    update.entities.append(paths)
    return update.SerializeToString()
