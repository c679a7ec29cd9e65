"""``evaluate(task, genome) -> EvalResult``: the fitness of eq. (2) with premature termination (4.1).

A pure function of its arguments. The PyBullet client it uses is cached per process and reset to the
same saved state before each run, which changes the speed, never the result.
"""

from __future__ import annotations

import math
import time

import numpy as np

from farm.forces import force_table
from farm.genome import Genome, validate
from farm.task import EvalResult, EvalTask, FloatArray, LegSpec, Task, Trajectory, WalkTask
from farm.termination import Cut, profile_of
from farm.trajectory import ideal_path
from sim.leg import LegWorld, gc_paused
from sim.walk import evaluate_walk
from sim.worlds import WorldCache

_WORLDS: WorldCache[tuple[LegSpec, float, float], LegWorld] = WorldCache(size=4)


def world_for(task: EvalTask) -> LegWorld:
    return _WORLDS.get((task.leg, task.sim.dt, task.sim.gravity), lambda: LegWorld(task.leg, task.sim))


def discard_world(task: EvalTask) -> None:
    """Close the task's cached world (after a diverged run: sim/worlds.py)."""
    _WORLDS.discard((task.leg, task.sim.dt, task.sim.gravity))


def ideal_for(world: LegWorld, task: EvalTask) -> tuple[FloatArray, FloatArray, list[list[float]]]:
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
    world = world_for(task)
    torques = force_table(genome, sim.dt, n, sim.t_end, task.leg.max_force)
    times_after, ideal, ideal_rows = ideal_for(world, task)
    channel_on = check and task.channel.enabled
    width = task.channel.width if channel_on else math.inf
    with gc_paused():  # the torque rows are 720 small lists: created and freed with the GC off
        rows = torques.tolist()
        out = world.run(rows, ideal_rows, task.channel_check_steps if channel_on else 0, width, bound)
        del rows
    errors = np.sum((out.positions - ideal[: out.steps]) ** 2, axis=1)
    # records at the task's checked steps also for an unchecked run: the engine scores it at its width
    check_every = task.channel_check_steps if task.channel.enabled else 0
    profile = profile_of(errors, n, out.cut, width, bound, check_every)
    fitness = profile.score(width, task.channel.penalty)
    trajectory = None
    if record:
        idx = np.arange(sim.record_every - 1, out.steps, sim.record_every)
        if idx.size == 0 or idx[-1] != out.steps - 1:
            idx = np.append(idx, out.steps - 1)
        trajectory = Trajectory(
            t=times_after[idx],
            tcp=out.positions[idx],
            joint_angles=world.joint_angles(out.positions[idx], out.orientations[idx]),
            torques=torques[idx],
        )
    terminated = out.cut is not Cut.COMPLETE
    finite = math.isfinite(fitness)
    if not finite:
        discard_world(task)
    return EvalResult(
        fitness=fitness,
        steps=out.steps,
        terminated=terminated,
        terminated_at=float(times_after[out.steps - 1]) if terminated else None,
        wall_time=time.perf_counter() - t0,
        trajectory=trajectory,
        error_so_far=profile.error,
        profile=profile if finite else None,
        refused=None if finite else f"the simulation diverged: fitness {fitness!r}",
    )
