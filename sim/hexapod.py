"""The 18-DOF hexapod on a ground plane: six fuzzy copies of the leg (seed paper, section 2.1)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from farm.geometry import MOUNTS_Y, fuzzy_legs, standing_height
from farm.task import HexapodSpec, SimSettings
from sim._pybullet import connect_direct, disconnect, pb
from sim.leg import disable_velocity_motors, load_urdf_text
from sim.urdf import leg_links

FloatArray = npt.NDArray[np.float64]


def hexapod_urdf(spec: HexapodSpec) -> str:
    bx, by, bz = spec.body_size
    ixx = spec.body_mass * (by**2 + bz**2) / 12
    iyy = spec.body_mass * (bx**2 + bz**2) / 12
    izz = spec.body_mass * (bx**2 + by**2) / 12
    geom = f'<geometry><box size="{bx!r} {by!r} {bz!r}"/></geometry>'
    body = (
        f'<link name="body"><inertial><origin xyz="0 0 0"/><mass value="{spec.body_mass!r}"/>'
        f'<inertia ixx="{ixx!r}" iyy="{iyy!r}" izz="{izz!r}" ixy="0" ixz="0" iyz="0"/></inertial>'
        f"<visual>{geom}</visual><collision>{geom}</collision></link>"
    )
    legs = []
    for i, geometry in enumerate(fuzzy_legs(spec)):
        side = 1.0 if i < 3 else -1.0
        mount = f"{side * bx / 2!r} {MOUNTS_Y[i % 3]!r} 0"
        yaw = 0.0 if side > 0 else float(np.pi)
        legs.append(leg_links(f"leg{i}_", "body", mount, yaw, geometry, spec.leg))
    text = f'<?xml version="1.0"?><robot name="hexapod">{body}{"".join(legs)}</robot>'
    # one element a line: PyBullet's URDF reader misparses some one-line texts this long (about a
    # quarter of the manufacturing seeds failed to load as one 17 KB line)
    return text.replace("><", ">\n<")


class HexapodWorld:
    """The hexapod standing on a plane in its own PyBullet DIRECT client."""

    def __init__(self, spec: HexapodSpec, sim: SimSettings) -> None:
        self.spec = spec
        self.client = connect_direct()
        try:
            self._build(spec, sim)
        except Exception:
            disconnect(self.client)  # a robot that cannot be built must not leak its client
            raise

    def _build(self, spec: HexapodSpec, sim: SimSettings) -> None:
        pb.setGravity(0, 0, sim.gravity, physicsClientId=self.client)
        pb.setTimeStep(sim.dt, physicsClientId=self.client)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=self.client)
        self.ground = pb.createMultiBody(0, plane, physicsClientId=self.client)
        self.body = load_urdf_text(
            self.client, hexapod_urdf(spec), basePosition=[0, 0, standing_height(spec)]
        )
        infos = [
            pb.getJointInfo(self.body, j, physicsClientId=self.client)
            for j in range(pb.getNumJoints(self.body, physicsClientId=self.client))
        ]
        self.joints = [int(info[0]) for info in infos if info[2] == pb.JOINT_REVOLUTE]
        self.feet = [int(info[0]) for info in infos if info[1].decode().endswith("tcp_fixed")]
        disable_velocity_motors(self.client, self.body, self.joints)
        self.state = pb.saveState(physicsClientId=self.client)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def close(self) -> None:
        disconnect(self.client)

    def reset(self) -> None:
        pb.restoreState(self.state, physicsClientId=self.client)

    def joint_angles(self) -> FloatArray:
        states = pb.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> FloatArray:
        states = pb.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def step(self, torques: npt.ArrayLike) -> None:
        pb.setJointMotorControlArray(
            self.body,
            self.joints,
            pb.TORQUE_CONTROL,
            forces=list(map(float, np.asarray(torques))),
            physicsClientId=self.client,
        )
        pb.stepSimulation(physicsClientId=self.client)

    def body_position(self) -> FloatArray:
        return np.array(pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)[0])

    def foot_positions(self) -> FloatArray:
        states = pb.getLinkStates(
            self.body, self.feet, computeForwardKinematics=1, physicsClientId=self.client
        )
        return np.array([s[4] for s in states])
