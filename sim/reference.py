"""A hand-made good controller: open-loop inverse-dynamics torques along x_s(t), as instructions.

Not part of the evolution (the paper uses no morphology knowledge); it shows that the default task can
be met, and gives benchmarks and tests a family of good genomes to compare with random ones.
"""

from __future__ import annotations

import numpy as np

from farm.genome import Genome, instruction_genome
from farm.task import EvalTask
from sim._pybullet import pb
from sim.evaluate import ideal_for, world_for


def inverse_dynamics_genome(task: EvalTask, interval: float = 0.05) -> Genome:
    """Constant-torque instructions of ``interval`` seconds per joint that replay the torques which
    inverse dynamics gives for following x_s(t) (damping included)."""
    world = world_for(task)
    cid, body = world.client, world.body
    dt = task.sim.dt
    _, ideal, _ = ideal_for(world, task)
    pb.restoreState(world.state, physicsClientId=cid)
    q = []
    lower, upper = list(task.leg.joint_lower), list(task.leg.joint_upper)
    ranges = [u - lo for lo, u in zip(lower, upper, strict=True)]
    rest = [0.0, 0.0, 0.0]
    for target in ideal:
        # Null-space IK within the joint limits, seeded with the previous solution: a continuous path.
        sol = pb.calculateInverseKinematics(
            body,
            world.tcp_link,
            target.tolist(),
            lowerLimits=lower,
            upperLimits=upper,
            jointRanges=ranges,
            restPoses=rest,
            maxNumIterations=200,
            residualThreshold=1e-10,
            physicsClientId=cid,
        )
        q.append(sol)
        for j, a in zip(world.joints, sol, strict=True):
            pb.resetJointState(body, j, a, physicsClientId=cid)
        rest = list(sol)
    pb.restoreState(world.state, physicsClientId=cid)
    angles = np.vstack([np.zeros(3), np.array(q)])
    qd = np.gradient(angles, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    torques = np.array(
        [
            pb.calculateInverseDynamics(body, a.tolist(), v.tolist(), acc.tolist(), physicsClientId=cid)
            for a, v, acc in zip(angles[:-1], qd[:-1], qdd[1:], strict=True)
        ]
    )
    torques += task.leg.joint_damping * qd[:-1]
    per = max(1, round(interval / dt))
    genes = []
    for k0 in range(0, len(torques), per):
        mean = torques[k0 : k0 + per].mean(axis=0)
        start = k0 * dt
        duration = min(per * dt, task.sim.t_end - start)
        for j in range(task.leg.n_joints):
            limit = task.leg.max_force[j]
            genes.append((j, start, duration, float(np.clip(mean[j], -limit, limit))))
    return instruction_genome(genes)
