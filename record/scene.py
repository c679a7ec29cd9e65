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


PATH_POINTS = 240  # points of a drawn path at most: a 720-sample path looks the same at a third


def _line(points: npt.ArrayLike, color: Color, thickness: float) -> LinePrimitive:
    line = LinePrimitive(
        type=LinePrimitive.LINE_STRIP, thickness=thickness, scale_invariant=True, color=color
    )
    line.pose.orientation.w = 1.0
    xyz = np.asarray(points, dtype=float)
    if len(xyz) > PATH_POINTS:  # every k-th point, and the last: where the path ends matters
        keep = np.unique(np.append(np.arange(0, len(xyz), -(-len(xyz) // PATH_POINTS)), len(xyz) - 1))
        xyz = xyz[keep]
    line.MergeFromString(_points_field(xyz))
    return line


_POINT = np.dtype(
    [
        ("key", "u1"),
        ("size", "u1"),
        ("kx", "u1"),
        ("x", "<f8"),
        ("ky", "u1"),
        ("y", "<f8"),
        ("kz", "u1"),
        ("z", "<f8"),
    ]
)
_POINTS_NUMBER = LinePrimitive.DESCRIPTOR.fields_by_name["points"].number


def _points_field(xyz: npt.NDArray[np.float64]) -> bytes:
    """LinePrimitive.points as protobuf bytes, encoded by numpy: appending Point3 messages one by one
    cost the recorder 1.8 ms a path, about a tenth of its CPU on a demo that finds six bests a second. The
    message serialises to the same bytes (proto3 leaves the zero coordinates out either way)."""
    out = np.empty(len(xyz), dtype=_POINT)
    out["key"], out["size"] = _POINTS_NUMBER << 3 | 2, _POINT.itemsize - 2
    out["kx"], out["ky"], out["kz"] = 1 << 3 | 1, 2 << 3 | 1, 3 << 3 | 1  # Point3's x, y, z: doubles
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return out.tobytes()


def _label(text: str, x: float, y: float, z: float) -> TextPrimitive:
    """A label above the robot, readable at the layout's default zoom (its label scale is 1)."""
    label = TextPrimitive(billboard=True, font_size=16, scale_invariant=True, color=Color(r=1, g=1, b=1, a=1))
    label.text = text
    label.pose.position.x, label.pose.position.y, label.pose.position.z = x, y, z
    label.pose.orientation.w = 1.0
    return label


def _leg_entities(leg: LegSpec, ns: int) -> list[SceneEntity]:
    """The leg's links, each locked to its frame so that it moves with the transforms."""
    grey = Color(r=0.6, g=0.65, b=0.7, a=1.0)
    entities = []
    for frame, cyl in _leg_cylinders(LegGeometry.nominal(leg), grey).items():
        e = SceneEntity(frame_id=frame, id=f"leg/{frame}", frame_locked=True)
        e.timestamp.FromNanoseconds(ns)
        e.cylinders.append(cyl)
        entities.append(e)
    return entities


def _leg_update(leg: LegSpec, ideal: npt.ArrayLike, tcp: npt.ArrayLike | None, text: str, t: float) -> bytes:
    ns = int(t * 1e9)
    update = SceneUpdate()
    update.entities.extend(_leg_entities(leg, ns))
    paths = SceneEntity(frame_id="world", id="paths", frame_locked=False)
    paths.timestamp.FromNanoseconds(ns)
    paths.lines.append(_line(ideal, Color(r=0.2, g=0.8, b=0.3, a=1.0), 3.0))
    if tcp is not None:
        paths.lines.append(_line(tcp, Color(r=1.0, g=0.55, b=0.1, a=1.0), 3.0))
    paths.texts.append(_label(text, 0.0, 0.0, leg.mount_height + 0.1))
    update.entities.append(paths)
    return update.SerializeToString()


def scene_update(
    leg: LegSpec, tr: WireTrajectory, ideal: npt.ArrayLike, eval_id: int, fitness: float, t: float
) -> bytes:
    """Link geometry locked to the link frames, the ideal path (green) and the TCP path (orange)."""
    return _leg_update(leg, ideal, tr.tcp, f"evaluation {eval_id}: fitness {fitness:.4f}", t)


def rest_scene(leg: LegSpec, ideal: npt.ArrayLike, t: float) -> bytes:
    """The leg at rest and the ideal path, before the run's first best."""
    return _leg_update(leg, ideal, None, "waiting for the first best", t)


def _leg_cylinders(g: LegGeometry, color: Color) -> dict[str, CylinderPrimitive]:
    r = g.radius
    return {
        "coxa": _cylinder(g.coxa_length, r, (g.coxa_length / 2, 0, 0), True, color),
        "femur": _cylinder(g.femur_length, r, (0, 0, -g.femur_length / 2), False, color),
        "tibia": _cylinder(g.tibia_length, 0.8 * r, (0, 0, -g.tibia_length / 2), False, color),
    }


def _walker_entities(spec: HexapodSpec, ns: int) -> list[SceneEntity]:
    """The body box and the six legs, each locked to its frame."""
    grey = Color(r=0.6, g=0.65, b=0.7, a=1.0)
    body = SceneEntity(frame_id="body", id="walker/body", frame_locked=True)
    body.timestamp.FromNanoseconds(ns)
    bx, by, bz = spec.body_size
    cube = CubePrimitive(size=Vector3(x=bx, y=by, z=bz), color=Color(r=0.3, g=0.45, b=0.8, a=1.0))
    cube.pose.orientation.w = 1.0
    body.cubes.append(cube)
    entities = [body]
    for i, g in enumerate(fuzzy_legs(spec)):
        for frame, cyl in _leg_cylinders(g, grey).items():
            e = SceneEntity(frame_id=f"leg{i}/{frame}", id=f"walker/leg{i}/{frame}", frame_locked=True)
            e.timestamp.FromNanoseconds(ns)
            e.cylinders.append(cyl)
            entities.append(e)
    return entities


def walker_scene(
    spec: HexapodSpec, tr: WireTrajectory, walked: float, eval_id: int, fitness: float, t: float
) -> bytes:
    """The body box and the six legs locked to their frames, the body's path (orange) and a label."""
    ns = int(t * 1e9)
    update = SceneUpdate()
    update.entities.extend(_walker_entities(spec, ns))
    paths = SceneEntity(frame_id="world", id="paths", frame_locked=False)
    paths.timestamp.FromNanoseconds(ns)
    ground = np.asarray(tr.tcp, dtype=float).copy()
    ground[:, 2] = 0.002  # the body's track on the ground
    paths.lines.append(_line(ground, Color(r=1.0, g=0.55, b=0.1, a=1.0), 3.0))
    update.entities.append(paths)
    # above the body and moving with it: at the walk's start it was out of the panel once the camera,
    # which follows the body, had walked half a metre on
    label = SceneEntity(frame_id="body", id="walker/label", frame_locked=True)
    label.timestamp.FromNanoseconds(ns)
    text = f"evaluation {eval_id}: fitness {fitness:.4f} ({walked:+.2f} m walked)"
    label.texts.append(_label(text, 0.0, 0.0, 0.45))
    update.entities.append(label)
    return update.SerializeToString()


def walker_rest_scene(spec: HexapodSpec, t: float) -> bytes:
    """The walker standing where every walk starts, before the run's first best."""
    ns = int(t * 1e9)
    update = SceneUpdate()
    update.entities.extend(_walker_entities(spec, ns))
    paths = SceneEntity(frame_id="world", id="paths", frame_locked=False)
    paths.timestamp.FromNanoseconds(ns)
    paths.texts.append(_label("waiting for the first best", 0.0, 0.0, 0.8))
    update.entities.append(paths)
    return update.SerializeToString()
