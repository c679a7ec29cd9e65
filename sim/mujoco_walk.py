"""The fuzzy hexapod in MuJoCo: the same URDF as PyBullet's (sim/hexapod.py) on a ground plane, walked by
``mujoco.rollout`` in chunks that end at the first fall (sim/walk.py's rules, on the state arrays).

What PyBullet has by default is set here by hand: a free base, contacts between the robot and the
ground only (PyBullet's URDF default has no self-collision), and the ground's friction, which PyBullet
combines as the product of the two bodies' (0.5 each by default) and MuJoCo as their maximum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt
from mujoco import rollout

from farm.geometry import standing_height
from farm.task import HexapodSpec, SimSettings, Trajectory, WalkTask
from sim.hexapod import hexapod_urdf
from sim.mujoco_leg import (
    JOINT_NAMES,
    STATE_SPEC,
    add_motors,
    engine_options,
    initial_state,
    went_unstable,
)

FloatArray = npt.NDArray[np.float64]
FRICTION = 0.5 * 0.5  # PyBullet's default lateral friction of each body, combined as their product
FIRST_CHUNK = 240  # steps (1 s at 240 Hz); chunks double up to MAX_CHUNK
MAX_CHUNK = 1920
ROBOT, GROUND = 1, 2  # contact bits: the robot touches the ground, never itself
# PyBullet reports contact points a little before touch, and the record counts a leg down with one:
# here a leg is down when a link of it is this near the ground. 2 mm agrees best with PyBullet's flags
# on the same walks (89 % of the flags of 8 gaits' first 2 s; 74 % at 0, 87 % at 5 mm, 81 % at 1 cm)
NEAR = 0.002


def hexapod_model(spec: HexapodSpec, sim: SimSettings) -> mujoco.MjModel:
    s = mujoco.MjSpec.from_string(hexapod_urdf(spec))
    s.compiler.discardvisual = True  # the feet (joint-less TCP links) are compiled into the tibias
    body = s.body("body")
    body.pos = [0.0, 0.0, standing_height(spec)]
    body.add_freejoint()
    for geom in s.geoms:
        geom.contype, geom.conaffinity = ROBOT, GROUND
        geom.friction = [FRICTION, 0.0, 0.0]
    ground = s.worldbody.add_geom()
    ground.name = "ground"
    ground.type = mujoco.mjtGeom.mjGEOM_PLANE
    ground.size = [0.0, 0.0, 1.0]  # an infinite plane
    ground.contype, ground.conaffinity = GROUND, ROBOT
    ground.friction = [FRICTION, 0.0, 0.0]
    add_motors(s, spec.leg, [f"leg{i}_{name}" for i in range(6) for name in JOINT_NAMES])
    engine_options(s, sim, contacts=True)
    return s.compile()


@dataclass(frozen=True)
class MujocoWalk:
    """One robot's run, as sim/walk.py's ``Walk`` holds it."""

    steps: int
    fell: bool
    distance: float
    energy: float
    trajectory: Trajectory | None


class MujocoHexapodWorld:
    def __init__(self, spec: HexapodSpec, sim: SimSettings) -> None:
        self.spec = spec
        self.model = hexapod_model(spec, sim)
        self.data, self.initial = initial_state(self.model)
        nq = self.model.nq
        self._qpos = 1  # FULLPHYSICS: time, qpos, qvel, ...
        self._qvel = 1 + nq
        self._roll = rollout.Rollout(nthread=0)
        # geom -> leg (links of leg i are named leg{i}_...), for the contacts of a recorded sample
        self._leg_of_geom = np.full(self.model.ngeom, -1)
        for g in range(self.model.ngeom):
            name = self.model.body(self.model.geom_bodyid[g]).name
            if name.startswith("leg"):
                self._leg_of_geom[g] = int(name[3])

    def close(self) -> None:
        self._roll.close()

    def walk(self, task: WalkTask, torques: FloatArray, record: bool, meter_energy: bool) -> MujocoWalk:
        """sim/walk.py's ``walk_once`` on this robot: ``torques`` a row a step, stopped at a fall."""
        sim, spec = task.sim, task.walk
        n, dt = len(torques), sim.dt
        q0, v0 = self._qpos, self._qvel
        states = np.empty((1, n, self.initial.size))
        control = np.ascontiguousarray(torques, dtype=np.float64)[None]
        cos_tilt = math.cos(math.radians(spec.max_tilt))
        state = self.initial[None]
        done, chunk, fell_at = 0, FIRST_CHUNK, None
        unstable = False
        while done < n and fell_at is None:
            stop = min(n, done + chunk)
            self._roll.rollout(
                [self.model],
                [self.data],
                state,
                control[:, done:stop],
                nstep=stop - done,
                state=states[:, done:stop],
                sensordata=np.empty((1, stop - done, 0)),
                skip_checks=True,
            )
            unstable = unstable or went_unstable(self.data)  # each rollout call clears the counts
            qpos = states[0, done:stop, q0:]
            qx, qy = qpos[:, 4], qpos[:, 5]  # MuJoCo's quaternion is (w, x, y, z)
            fallen = (qpos[:, 2] < spec.min_height) | (1.0 - 2.0 * (qx * qx + qy * qy) < cos_tilt)
            if fallen.any():
                fell_at = done + int(np.argmax(fallen))
                stop = fell_at + 1
            state = states[:, stop - 1]
            done = stop
            chunk = min(MAX_CHUNK, 2 * chunk)
        steps = done
        run = states[0, :steps]
        start = self.initial[q0 : q0 + 2]
        heading = math.radians(spec.direction)
        end = run[-1, q0 : q0 + 2]
        distance = float((end[0] - start[0]) * math.cos(heading) + (end[1] - start[1]) * math.sin(heading))
        if unstable:  # MuJoCo held the state at a bad value on the way (sim/mujoco_leg.py)
            distance = math.nan
        metered = spec.energy_weight > 0 or meter_energy
        energy = math.nan
        if metered:
            velocities = run[:, v0 + 6 : v0 + 6 + self.model.nu]
            energy = float(np.sum(np.abs(torques[:steps] * velocities)) * dt)
        trajectory = None
        if record:
            every = sim.record_every
            idx = np.arange(every - 1, steps, every)
            if idx.size == 0 or idx[-1] != steps - 1:
                idx = np.append(idx, steps - 1)
            wxyz = run[idx, q0 + 3 : q0 + 7]
            trajectory = Trajectory(
                t=(idx + 1).astype(np.float64) * dt,
                tcp=run[idx, q0 : q0 + 3].copy(),
                joint_angles=run[idx, q0 + 7 : q0 + 7 + self.model.nu].copy(),
                torques=torques[idx],
                body_orientation=np.column_stack([wxyz[:, 1:], wxyz[:, 0]]),  # (x, y, z, w) as PyBullet's
                contacts=self._contacts(run[idx]),
            )
        return MujocoWalk(steps, fell_at is not None, distance, energy, trajectory)

    def _contacts(self, states: FloatArray) -> FloatArray:
        """For each state, 1 for each leg with a link within NEAR of the ground (the record's "down",
        as PyBullet reports contact points), else 0: a capsule's lowest point is its lower end's
        height less its radius."""
        m, d = self.model, mujoco.MjData(self.model)
        legs = np.flatnonzero(self._leg_of_geom >= 0)
        radius, half = m.geom_size[legs, 0], m.geom_size[legs, 1]
        out = np.zeros((len(states), 6))
        for i, st in enumerate(states):
            mujoco.mj_setState(m, d, st, STATE_SPEC)
            mujoco.mj_kinematics(m, d)
            axis_z = d.geom_xmat[legs, 8]  # the z component of each capsule's own z axis
            lowest = d.geom_xpos[legs, 2] - np.abs(axis_z) * half - radius
            down = self._leg_of_geom[legs[lowest <= NEAR]]
            out[i, down] = 1.0
        return out
