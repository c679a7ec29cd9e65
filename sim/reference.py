"""The floor: the best this leg can do on a task, with the morphology knowledge the evolution never gets.

The paper's GP knows nothing of the leg (section 1). To tell a good evolved movement from a poor one
we need the limit the leg allows, so this module builds it from what the GP is denied:

1. closed-form inverse kinematics of the 3-joint leg turns x_s(t) into joint angles q_s(t);
2. a discrete computed-torque controller runs the leg closed loop in PyBullet: each step it asks
   PyBullet's inverse dynamics for the torque that brings the joints, at the end of the step, onto
   q_s(t_{k+1}) plus ``shrink`` times the current error (0 is deadbeat, errors halve each step at 0.5).
   PyBullet integrates semi-implicitly (``v += a dt; q += v dt``), so the acceleration that lands on a
   target position is exact, with no lag from discretisation;
3. the torques it applied are replayed open loop as an instruction genome, one instruction per joint
   per step, which :func:`sim.evaluate` scores like any evolved genome (the replay is bit for bit the
   closed-loop run: the simulation is deterministic and each instruction covers exactly its step).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from farm.genome import Genome, instruction_genome
from farm.geometry import rest_tcp
from farm.task import EvalResult, EvalTask, FloatArray, LegSpec, PhysicsEngine
from farm.trajectory import ideal_path
from sim._pybullet import pb
from sim.engines import mujoco_module
from sim.evaluate import evaluate, ideal_for, mujoco_world_for, world_for
from sim.leg import LegWorld

DEFAULT_SHRINK = 0.5


class ReferenceError(ValueError):
    """The ideal path cannot be followed by this leg (it leaves the leg's reach)."""


def leg_ik(leg: LegSpec, points: FloatArray) -> FloatArray:
    """Joint angles (hip yaw, hip pitch, knee), shape (n, 3), that put the TCP at ``points`` (n, 3).

    The geometry of sim/urdf.py: hip yaw about z at the mount, the coxa along the yawed x axis, hip
    pitch about -y and the knee about +y at the femur's end. In the leg's plane, with rho the distance
    out from the hip-pitch axis and h the height below it, ``rho = L1 sin b + L2 sin(b - c)`` and
    ``h = -L1 cos b - L2 cos(b - c)``; the knee branch with ``c >= 0`` is the one its limits allow,
    and the foot is taken to stay outward of the yaw axis (as every path from the hanging leg does).
    Raises :class:`ReferenceError` for a point out of reach.
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    yaw = np.arctan2(y, x)
    rho = np.hypot(x, y) - leg.coxa_length
    h = z - leg.mount_height
    l1, l2 = leg.femur_length, leg.tibia_length
    cos_knee = (rho**2 + h**2 - l1**2 - l2**2) / (2 * l1 * l2)
    out = np.flatnonzero(np.abs(cos_knee) > 1 + 1e-9)
    if out.size:
        raise ReferenceError(
            f"x_s leaves the leg's reach at point {int(out[0])}: {points[out[0]].round(4).tolist()} m"
        )
    knee = np.arccos(np.clip(cos_knee, -1.0, 1.0))
    pitch = np.arctan2(rho, -h) + np.arctan2(l2 * np.sin(knee), l1 + l2 * np.cos(knee))
    return np.column_stack([yaw, pitch, knee])


@dataclass(frozen=True)
class Reference:
    """The reference controller on one task and how well it does (lengths in mm, torques in N m)."""

    genome: Genome  # the applied torques, one instruction per joint and step
    torques: FloatArray  # (n_steps, n_joints)
    closed_loop_tcp: FloatArray  # (n_steps, 3), the TCP after each step of the closed-loop run
    result: EvalResult  # the replayed genome, evaluated completely
    n_steps: int
    rms_mm: float
    max_deviation_mm: float
    peak_torque: float
    peak_torque_after_first_step: float
    saturated_steps: int  # steps where some joint's torque hit its limit
    outside_joint_limits: bool  # q_s(t) needs angles beyond the joint limits somewhere

    @property
    def fitness(self) -> float:
        return self.result.fitness

    def inside(self, width: float) -> bool:
        return self.max_deviation_mm <= width * 1e3

    def summary(self, task: EvalTask) -> dict[str, object]:
        """What ``farm evaluate --reference`` prints (lengths in mm, torques in N m)."""
        ch = task.channel
        return {
            "fitness": self.fitness,
            "rms_mm": self.rms_mm,
            "max_deviation_mm": self.max_deviation_mm,
            "steps": self.n_steps,
            "genes": len(self.genome),
            "channel_width_mm": ch.width * 1e3,
            "inside_channel": self.inside(ch.width),
            "peak_torque": self.peak_torque,
            "peak_torque_after_first_step": self.peak_torque_after_first_step,
            "saturated_steps": self.saturated_steps,
            "outside_joint_limits": self.outside_joint_limits,
        }


def _computed_torque_pybullet(
    world: LegWorld, targets: FloatArray, shrink: float, limit: FloatArray, dt: float
) -> tuple[FloatArray, FloatArray]:
    """The closed loop in PyBullet: its inverse dynamics, its torque motors; the torques applied and
    the TCP after each step."""
    n, leg = len(targets) - 1, world.spec
    cid, body, joints = world.client, world.body, world.joints
    pb.restoreState(world.state, physicsClientId=cid)
    torques = np.empty((n, leg.n_joints))
    tcp = np.empty((n, 3))
    for k in range(n):
        states = pb.getJointStates(body, joints, physicsClientId=cid)
        q = np.array([s[0] for s in states])
        v = np.array([s[1] for s in states])
        land = targets[k + 1] + shrink * (q - targets[k])
        accel = (land - q - dt * v) / dt**2
        tau = pb.calculateInverseDynamics(body, q.tolist(), v.tolist(), accel.tolist(), physicsClientId=cid)
        # PyBullet's inverse dynamics leaves out the joint damping that its forward dynamics applies
        torques[k] = np.clip(np.asarray(tau) + leg.joint_damping * v, -limit, limit)
        pb.setJointMotorControlArray(
            body, joints, pb.TORQUE_CONTROL, forces=torques[k].tolist(), physicsClientId=cid
        )
        pb.stepSimulation(physicsClientId=cid)
        tcp[k] = pb.getLinkState(body, world.tcp_link, 0, 1, physicsClientId=cid)[4]
    pb.restoreState(world.state, physicsClientId=cid)
    return torques, tcp


def reference(task: EvalTask, shrink: float = DEFAULT_SHRINK) -> Reference:
    """Run the closed-loop reference on ``task``'s leg and path, and score its open-loop replay."""
    if not 0.0 <= shrink < 1.0:
        raise ValueError(f"shrink = {shrink!r} must lie in [0, 1)")
    leg, dt, n = task.leg, task.sim.dt, task.sim.n_steps
    world = mujoco_world_for(task) if task.sim.engine is PhysicsEngine.MUJOCO else world_for(task)
    _, ideal, _ = ideal_for(world, task)
    # the path in the geometry's own frame: PyBullet's rest TCP is rounded to float32, and near the
    # straight knee arccos turns that rounding into a visible angle
    offset = rest_tcp(leg) - world.rest_tcp
    start = ideal_path(task.trajectory, world.rest_tcp, np.zeros(1))
    targets = leg_ik(leg, np.vstack([start, ideal]) + offset)  # q_s at t_0 .. t_N
    lower, upper = np.asarray(leg.joint_lower), np.asarray(leg.joint_upper)
    outside = bool(np.any(targets < lower - 1e-9) or np.any(targets > upper + 1e-9))
    limit = np.asarray(leg.max_force)
    if isinstance(world, LegWorld):
        torques, tcp = _computed_torque_pybullet(world, targets, shrink, limit, dt)
    else:
        torques, tcp = mujoco_module().computed_torque(world, targets, shrink, limit)
    genome = instruction_genome(
        (j, k * dt, dt, float(torques[k, j])) for k in range(n) for j in range(leg.n_joints) if torques[k, j]
    )
    complete = dataclasses.replace(
        task,
        channel=dataclasses.replace(task.channel, enabled=False),
        sim=dataclasses.replace(task.sim, record_every=1),
    )
    result = evaluate(complete, genome)
    assert result.trajectory is not None
    deviation = np.linalg.norm(result.trajectory.tcp - ideal, axis=1)
    peak = np.abs(torques).max(axis=1)
    return Reference(
        genome=genome,
        torques=torques,
        closed_loop_tcp=tcp,
        result=result,
        n_steps=n,
        rms_mm=task.rms_mm(result.fitness),
        max_deviation_mm=float(deviation.max() * 1e3),
        peak_torque=float(peak.max()),
        peak_torque_after_first_step=float(peak[1:].max()) if n > 1 else 0.0,
        saturated_steps=int(np.sum(np.any(np.abs(torques) >= limit - 1e-12, axis=1))),
        outside_joint_limits=outside,
    )
