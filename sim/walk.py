"""``evaluate_walk(task, genome) -> EvalResult``: the hexapod walking under a gait genome (docs/tasks.md).

A pure function of its arguments, as :func:`sim.evaluate.evaluate` is for the leg: each fuzzy robot's
world is cached per process and restored to its saved state before every run.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from farm.gait import walk_torques
from farm.genome import Genome, validate
from farm.task import (
    EvalResult,
    FallRule,
    FloatArray,
    HexapodSpec,
    PhysicsEngine,
    SimSettings,
    Trajectory,
    WalkTask,
)
from farm.termination import complete_profile
from sim._pybullet import pb
from sim.engines import mujoco_walk_module
from sim.hexapod import HexapodWorld
from sim.leg import gc_paused
from sim.worlds import WorldCache

if TYPE_CHECKING:
    from sim.mujoco_walk import MujocoHexapodWorld

_WORLDS: WorldCache[tuple[HexapodSpec, float, float], HexapodWorld] = WorldCache(size=8)
_MUJOCO_WORLDS: WorldCache[tuple[HexapodSpec, float, float], MujocoHexapodWorld] = WorldCache(size=8)


def robot_specs(task: WalkTask) -> list[HexapodSpec]:
    """The fuzzy robots a genome walks on: manufacturing seeds robot_seed, robot_seed + 1, ..."""
    base = task.hexapod
    return [replace(base, robot_seed=base.robot_seed + r) for r in range(task.walk.robots)]


def world_for(spec: HexapodSpec, sim: SimSettings, robots: int = 1) -> HexapodWorld:
    return _WORLDS.get((spec, sim.dt, sim.gravity), lambda: HexapodWorld(spec, sim), keep=robots)


@dataclass(frozen=True)
class Walk:
    """One robot's run."""

    fitness: float
    distance: float  # metres along the task's direction, to the end or to the fall
    energy: float  # joules of mechanical work (NaN: not measured)
    fell_at: float | None  # seconds, or None if it stayed up
    steps: int
    trajectory: Trajectory | None


def walk_once(
    world: HexapodWorld, task: WalkTask, torques: FloatArray, record: bool, meter_energy: bool = False
) -> Walk:
    """Run ``torques`` (one row a step) on ``world`` from its saved state; stop at a fall. The
    energy is measured when the fitness charges it or ``meter_energy`` asks (else NaN)."""
    world.reset()
    sim, spec = task.sim, task.walk
    client, body, joints = world.client, world.body, world.joints
    heading = math.radians(spec.direction)
    ux, uy = math.cos(heading), math.sin(heading)
    start = pb.getBasePositionAndOrientation(body, physicsClientId=client)[0]
    n = sim.n_steps
    every = sim.record_every
    # a leg touches the ground with any of its links (a crouching gait kneels on its femurs):
    # link index -> leg, the three revolute joints' child links and the fixed tip of each leg
    leg_of = {link: leg for leg in range(6) for link in (*joints[3 * leg : 3 * leg + 3], world.feet[leg])}
    # a row a step from the array: under a microsecond, and no list of a million rows for a long walk
    samples: list[tuple[int, tuple, tuple, tuple, tuple[float, ...]]] = []
    metered = spec.energy_weight > 0 or meter_energy
    energy = 0.0 if metered else math.nan
    fell_at = None
    k = 0
    pos: tuple = start
    with gc_paused():
        for k in range(n):
            row = torques[k].tolist()
            pb.setJointMotorControlArray(body, joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=client)
            pb.stepSimulation(physicsClientId=client)
            pos, quat = pb.getBasePositionAndOrientation(body, physicsClientId=client)
            fallen = spec.fallen(pos[2], quat)
            sample = record and (k % every == every - 1 or fallen or k == n - 1)
            if metered or sample:  # joint states cost 5 % of a step: read only when needed
                states = pb.getJointStates(body, joints, physicsClientId=client)
                if metered:
                    energy += sum(abs(tau * s[1]) for tau, s in zip(row, states, strict=True)) * sim.dt
            if sample:
                down = {leg_of.get(c[3]) for c in pb.getContactPoints(bodyA=body, physicsClientId=client)}
                feet = tuple(1.0 if leg in down else 0.0 for leg in range(6))
                samples.append((k, pos, quat, tuple(s[0] for s in states), feet))
            if fallen:
                fell_at = (k + 1) * sim.dt
                break
    steps = k + 1
    distance = (pos[0] - start[0]) * ux + (pos[1] - start[1]) * uy
    fitness = walk_score(task, distance, energy, fell_at)
    trajectory = None
    if record and samples:
        idx = np.array([s[0] for s in samples])
        trajectory = Trajectory(
            t=(idx + 1) * sim.dt,
            tcp=np.array([s[1] for s in samples], dtype=np.float64),
            joint_angles=np.array([s[3] for s in samples], dtype=np.float64),
            torques=torques[idx],
            body_orientation=np.array([s[2] for s in samples], dtype=np.float64),
            contacts=np.array([s[4] for s in samples], dtype=np.float64),
        )
    return Walk(fitness, distance, energy, fell_at, steps, trajectory)


def walk_score(task: WalkTask, distance: float, energy: float, fell_at: float | None) -> float:
    """A robot's score: minus the distance walked, plus the energy's cost and the fall's penalty."""
    spec, sim = task.walk, task.sim
    fitness = -distance + (spec.energy_weight * energy if spec.energy_weight > 0 else 0.0)
    if fell_at is not None:
        fitness += spec.fall_penalty * (1.0 + (sim.t_end - fell_at) / sim.t_end)
    return fitness


def walk_mujoco(
    spec: HexapodSpec, task: WalkTask, torques: FloatArray, record: bool, meter_energy: bool = False
) -> Walk:
    """:func:`walk_once` on MuJoCo (sim/mujoco_walk.py)."""
    key = (spec, task.sim.dt, task.sim.gravity)
    build = mujoco_walk_module().MujocoHexapodWorld
    world = _MUJOCO_WORLDS.get(key, lambda: build(spec, task.sim), keep=task.walk.robots)
    w = world.walk(task, torques, record, meter_energy)
    fell_at = w.steps * task.sim.dt if w.fell else None
    return Walk(
        walk_score(task, w.distance, w.energy, fell_at), w.distance, w.energy, fell_at, w.steps, w.trajectory
    )


def evaluate_walk(task: WalkTask, genome: Genome, *, record: bool = True) -> EvalResult:
    """Walk ``genome`` on the task's fuzzy robots and score their worst (or mean) walk; lower is
    better. The recorded trajectory is the first robot's (seed ``robot_seed``). Raises
    :class:`~farm.genome.GenomeError` for a genome that does not fit the task."""
    t0 = time.perf_counter()
    validate(genome, task.bounds)
    torques = walk_torques(genome, task)
    walks = []
    on_mujoco = task.sim.engine is PhysicsEngine.MUJOCO
    for r, spec in enumerate(robot_specs(task)):
        if on_mujoco:
            walk = walk_mujoco(spec, task, torques, record and r == 0)
        else:
            walk = walk_once(world_for(spec, task.sim, task.walk.robots), task, torques, record and r == 0)
        if not math.isfinite(walk.fitness):
            # a diverged solver keeps state restoreState does not reset
            (_MUJOCO_WORLDS if on_mujoco else _WORLDS).discard((spec, task.sim.dt, task.sim.gravity))
        walks.append(walk)
    scores = [w.fitness for w in walks]
    fitness = max(scores) if task.walk.aggregate is FallRule.WORST else float(np.mean(scores))
    falls = [w.fell_at for w in walks if w.fell_at is not None]
    finite = math.isfinite(fitness)
    n = task.sim.n_steps
    return EvalResult(
        fitness=fitness,
        steps=sum(w.steps for w in walks),
        terminated=bool(falls),
        terminated_at=min(falls) if falls else None,
        wall_time=time.perf_counter() - t0,
        trajectory=walks[0].trajectory,
        error_so_far=fitness,
        # a final score; its steps are the shortest walk's, so a fall shows (farm/termination.py)
        profile=dataclasses.replace(complete_profile(fitness, n), steps=min(w.steps for w in walks))
        if finite
        else None,
        refused=None if finite else f"the simulation diverged: fitness {fitness!r}",
    )
