"""The 3-DOF leg in PyBullet and the evaluation loop (seed paper, sections 2.1, 3.1.3 and 4.1)."""

from __future__ import annotations

import contextlib
import gc
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import chain

import numpy as np
import numpy.typing as npt

from farm.task import LegSpec, SimSettings
from farm.termination import Cut
from sim._pybullet import connect_direct, disconnect, pb
from sim.urdf import leg_urdf

FloatArray = npt.NDArray[np.float64]


def load_urdf_text(client: int, urdf: str, **kwargs: object) -> int:
    fd, path = tempfile.mkstemp(suffix=".urdf", prefix="legfarm-")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(urdf)
        flags = pb.URDF_USE_INERTIA_FROM_FILE
        return int(pb.loadURDF(path, flags=flags, physicsClientId=client, **kwargs))
    finally:
        os.unlink(path)


def disable_velocity_motors(client: int, body: int, joints: list[int]) -> None:
    # PyBullet drives every revolute joint with a velocity motor by default; torque control needs it off.
    pb.setJointMotorControlArray(
        body, joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(joints), physicsClientId=client
    )


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """The loop keeps thousands of small tuples alive (link states, torque rows); the cyclic GC would
    rescan them again and again (they cannot form cycles), about 0.5 us a step. Callers delete them
    before the block ends: re-enabled while they live, the next allocation would scan them all."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


@dataclass
class RunOutcome:
    """Raw output of one simulated run, before scoring."""

    steps: int  # steps simulated
    cut: Cut  # why the run ended
    positions: FloatArray  # (steps, 3) TCP after each step
    orientations: FloatArray  # (steps, 4) TCP link quaternion (x, y, z, w) after each step


def _outcome(states: list[tuple], cut: Cut) -> RunOutcome:
    """Link-state tuples to arrays; called with the GC paused (the caller then frees ``states``)."""
    steps = len(states)
    # fromiter over a flat chain is twice as fast as np.array on a list of tuples
    positions = np.fromiter(chain.from_iterable([s[4] for s in states]), np.float64, 3 * steps)
    orientations = np.fromiter(chain.from_iterable([s[5] for s in states]), np.float64, 4 * steps)
    states.clear()
    return RunOutcome(steps, cut, positions.reshape(steps, 3), orientations.reshape(steps, 4))


class LegWorld:
    """One PyBullet DIRECT client holding the leg; reset to the same saved state before every run.

    Restoring a saved state (about 1 us) instead of rebuilding the world (about 1.6 ms) keeps the
    overhead per evaluation small; the determinism tests check that it leaves no trace between runs.
    """

    def __init__(self, spec: LegSpec, sim: SimSettings, client: int | None = None) -> None:
        self.spec = spec
        self.client = connect_direct() if client is None else client
        pb.setGravity(0, 0, sim.gravity, physicsClientId=self.client)
        pb.setTimeStep(sim.dt, physicsClientId=self.client)
        self.body = load_urdf_text(
            self.client, leg_urdf(spec), basePosition=[0, 0, spec.mount_height], useFixedBase=True
        )
        self.joints = [0, 1, 2]
        self.tcp_link = 3
        disable_velocity_motors(self.client, self.body, self.joints)
        self.state = pb.saveState(physicsClientId=self.client)
        # x_s(t) per (trajectory, steps), filled by sim.evaluate: it depends on this world's rest TCP.
        self.ideal_cache: dict[tuple[object, int], tuple[FloatArray, FloatArray, list[list[float]]]] = {}
        self.rest_tcp = np.array(
            pb.getLinkState(
                self.body, self.tcp_link, computeForwardKinematics=1, physicsClientId=self.client
            )[4]
        )

    def close(self) -> None:
        disconnect(self.client)

    def run(
        self,
        torques: list[list[float]],
        ideal: list[list[float]],
        check_every: int,
        width: float,
        bound: float = math.inf,
    ) -> RunOutcome:
        """Simulate ``len(torques)`` steps; stop after the first checked step whose TCP is farther than
        ``width`` from ``ideal`` (``check_every`` 0 disables the channel), or after the first step at
        which the squared error summed so far exceeds ``bound``."""
        if bound < math.inf:
            return self._run_bounded(torques, ideal, check_every, width, bound)
        pb.restoreState(self.state, physicsClientId=self.client)
        cid, body, joints, tcp = self.client, self.body, self.joints, self.tcp_link
        set_torques, step, link_state, torque_mode = (
            pb.setJointMotorControlArray,
            pb.stepSimulation,
            pb.getLinkState,
            pb.TORQUE_CONTROL,
        )
        n = len(torques)
        w2 = width * width
        next_check = check_every - 1 if check_every > 0 else n
        states: list[tuple] = []
        keep = states.append
        cut = Cut.COMPLETE
        ls: tuple = ()
        with gc_paused():
            for k in range(n):
                set_torques(body, joints, torque_mode, forces=torques[k], physicsClientId=cid)
                step(physicsClientId=cid)
                # computeForwardKinematics: without it the link state is the one from before this step.
                ls = link_state(body, tcp, 0, 1, physicsClientId=cid)
                keep(ls)
                if k == next_check:
                    next_check += check_every
                    x = ideal[k]
                    pos = ls[4]
                    # dx * dx, not dx ** 2: pow can differ from numpy's square in the last bit, and the
                    # profile's records (numpy) must agree with the loop on where the run left
                    dx, dy, dz = pos[0] - x[0], pos[1] - x[1], pos[2] - x[2]
                    if dx * dx + dy * dy + dz * dz > w2:
                        cut = Cut.CHANNEL
                        break
            del ls
            return _outcome(states, cut)

    def _run_bounded(
        self,
        torques: list[list[float]],
        ideal: list[list[float]],
        check_every: int,
        width: float,
        bound: float,
    ) -> RunOutcome:
        """:meth:`run` with the error summed every step (about 0.4 us a step more), in the order of
        :func:`farm.termination.profile_of`'s sum, so that both agree on where the bound was passed.

        The loop of :meth:`run` is copied here on purpose: it is the hot loop of every evaluation, and
        one loop with a branch for the sum would cost the unbounded runs that branch at every step."""
        pb.restoreState(self.state, physicsClientId=self.client)
        cid, body, joints, tcp = self.client, self.body, self.joints, self.tcp_link
        set_torques, step, link_state, torque_mode = (
            pb.setJointMotorControlArray,
            pb.stepSimulation,
            pb.getLinkState,
            pb.TORQUE_CONTROL,
        )
        w2 = width * width
        next_check = check_every - 1 if check_every > 0 else len(torques)
        states: list[tuple] = []
        keep = states.append
        cut = Cut.COMPLETE
        total = 0.0
        ls: tuple = ()
        with gc_paused():
            for k in range(len(torques)):
                set_torques(body, joints, torque_mode, forces=torques[k], physicsClientId=cid)
                step(physicsClientId=cid)
                ls = link_state(body, tcp, 0, 1, physicsClientId=cid)
                keep(ls)
                x = ideal[k]
                pos = ls[4]
                dx, dy, dz = pos[0] - x[0], pos[1] - x[1], pos[2] - x[2]
                d2 = dx * dx + dy * dy + dz * dz
                total += d2
                if k == next_check:
                    next_check += check_every
                    if d2 > w2:
                        cut = Cut.CHANNEL
                        break
                if total > bound:
                    cut = Cut.BOUND
                    break
            del ls
            return _outcome(states, cut)

    def joint_angles(self, positions: FloatArray, orientations: FloatArray) -> FloatArray:
        """Joint angles recovered from the TCP pose, shape (n, 3).

        Reading the joint states each step costs as much again as reading the TCP, so the angles are
        derived afterwards from the TCP link's pose, which the loop reads anyway: its orientation is
        Rz(yaw) Ry(knee - pitch), and the knee position (TCP minus the tibia) fixes the pitch.
        """
        g = self.spec
        x, y, z, w = orientations.T
        # Rotation matrix columns 1 and 2 of the unit quaternions.
        r01 = 2 * (x * y - z * w)
        r11 = 1 - 2 * (x * x + z * z)
        r02 = 2 * (x * z + y * w)
        r12 = 2 * (y * z - x * w)
        r22 = 1 - 2 * (x * x + y * y)
        yaw = np.arctan2(-r01, r11)
        c0, s0 = np.cos(yaw), np.sin(yaw)
        phi = np.arctan2(c0 * r02 + s0 * r12, r22)
        knee_pos = positions + g.tibia_length * np.column_stack([r02, r12, r22])
        hip = np.column_stack([g.coxa_length * c0, g.coxa_length * s0, np.full_like(c0, g.mount_height)])
        d = knee_pos - hip
        dx = c0 * d[:, 0] + s0 * d[:, 1]
        pitch = np.arctan2(dx, -d[:, 2])
        return np.column_stack([yaw, pitch, phi + pitch])
