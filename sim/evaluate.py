"""``evaluate(task, genome) -> EvalResult``: the fitness of eq. (2) with premature termination (4.1).

A pure function of its arguments. The PyBullet client it uses is cached per process and reset to the
same saved state before each run, which changes the speed, never the result.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from farm.forces import force_table
from farm.genome import Genome, validate
from farm.task import EvalResult, EvalTask, FloatArray, LegSpec, PhysicsEngine, Task, Trajectory, WalkTask
from farm.termination import Cut, profile_of
from farm.trajectory import ideal_path
from sim.engines import mujoco_module
from sim.leg import LegWorld, gc_paused
from sim.walk import evaluate_walk
from sim.worlds import WorldCache

if TYPE_CHECKING:
    from sim.mujoco_leg import MujocoLegWorld

_WORLDS: WorldCache[tuple[LegSpec, float, float], LegWorld] = WorldCache(size=4)
_MUJOCO_WORLDS: WorldCache[tuple[LegSpec, float, float], MujocoLegWorld] = WorldCache(size=4)


def world_for(task: EvalTask) -> LegWorld:
    return _WORLDS.get((task.leg, task.sim.dt, task.sim.gravity), lambda: LegWorld(task.leg, task.sim))


def mujoco_world_for(task: EvalTask) -> MujocoLegWorld:
    build = mujoco_module().MujocoLegWorld
    return _MUJOCO_WORLDS.get((task.leg, task.sim.dt, task.sim.gravity), lambda: build(task.leg, task.sim))


def discard_world(task: EvalTask) -> None:
    """Close the task's cached world (after a diverged run: sim/worlds.py)."""
    key = (task.leg, task.sim.dt, task.sim.gravity)
    (_MUJOCO_WORLDS if task.sim.engine is PhysicsEngine.MUJOCO else _WORLDS).discard(key)


def ideal_for(
    world: LegWorld | MujocoLegWorld, task: EvalTask
) -> tuple[FloatArray, FloatArray, list[list[float]]]:
    """Times after each step, x_s at those times, and x_s as Python rows for the loop (cached)."""
    key = (task.trajectory, task.sim.n_steps)
    if key not in world.ideal_cache:
        if len(world.ideal_cache) > 16:
            world.ideal_cache.clear()
        times_after = np.arange(1, task.sim.n_steps + 1, dtype=np.float64) * task.sim.dt
        ideal = ideal_path(task.trajectory, world.rest_tcp, times_after)
        world.ideal_cache[key] = (times_after, ideal, ideal.tolist())
    return world.ideal_cache[key]


def evaluate(
    task: Task, genome: Genome, *, record: bool = True, check: bool = True, bound: float = math.inf
) -> EvalResult:
    """Simulate ``genome`` on the task's leg for ``t_end`` seconds and score it (lower is better).

    ``check=False`` ignores the fitness channel (a complete evaluation, used for the honest best);
    ``bound`` stops the run once the squared error summed so far exceeds it (farm/termination.py);
    ``record=False`` skips building the trajectory. Raises :class:`~farm.genome.GenomeError` for an
    invalid genome; a run whose fitness is not finite (a diverged simulation) comes back ``refused``.
    """
    if isinstance(task, WalkTask):  # no channel and no bound: a walk's early stop is its fall
        return evaluate_walk(task, genome, record=record)
    t0 = time.perf_counter()
    validate(genome, task.bounds)
    sim = task.sim
    n = sim.n_steps
    torques = force_table(genome, sim.dt, n, sim.t_end, task.leg.max_force)
    channel_on = check and task.channel.enabled
    width = task.channel.width if channel_on else math.inf
    check_steps = task.channel_check_steps if channel_on else 0
    if sim.engine is PhysicsEngine.MUJOCO:
        mj_world = mujoco_world_for(task)
        times_after, ideal, _ = ideal_for(mj_world, task)
        mj_out = mj_world.run(torques, ideal, check_steps, width, bound)
        steps, cut, positions = mj_out.steps, mj_out.cut, mj_out.positions
        angles_at = lambda idx: mj_out.angles[idx]  # noqa: E731
    else:
        world = world_for(task)
        times_after, ideal, ideal_rows = ideal_for(world, task)
        with gc_paused():  # the torque rows are 720 small lists: created and freed with the GC off
            rows = torques.tolist()
            out = world.run(rows, ideal_rows, check_steps, width, bound)
            del rows
        steps, cut, positions = out.steps, out.cut, out.positions
        angles_at = lambda idx: world.joint_angles(out.positions[idx], out.orientations[idx])  # noqa: E731
    errors = np.sum((positions - ideal[:steps]) ** 2, axis=1)
    # records at the task's checked steps also for an unchecked run: the engine scores it at its width
    check_every = task.channel_check_steps if task.channel.enabled else 0
    profile = profile_of(errors, n, cut, width, bound, check_every)
    fitness = profile.score(width, task.channel.penalty)
    trajectory = None
    if record:
        idx = np.arange(sim.record_every - 1, steps, sim.record_every)
        if idx.size == 0 or idx[-1] != steps - 1:
            idx = np.append(idx, steps - 1)
        trajectory = Trajectory(
            t=times_after[idx], tcp=positions[idx], joint_angles=angles_at(idx), torques=torques[idx]
        )
    terminated = cut is not Cut.COMPLETE
    finite = math.isfinite(fitness)
    if not finite:
        discard_world(task)
    return EvalResult(
        fitness=fitness,
        steps=steps,
        terminated=terminated,
        terminated_at=float(times_after[steps - 1]) if terminated else None,
        wall_time=time.perf_counter() - t0,
        trajectory=trajectory,
        error_so_far=profile.error,
        profile=profile if finite else None,
        refused=None if finite else f"the simulation diverged: fitness {fitness!r}",
    )
