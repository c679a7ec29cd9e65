"""``farm evaluate``: random genomes on the configured leg, one line each; or the reference controller."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np

from farm.config import FarmConfig
from farm.genome import random_genome


def run(cfg: FarmConfig, genomes: int, length: int, echo: Callable[[str], None] = print) -> list[float]:
    from sim import evaluate

    task = cfg.task
    rng = np.random.default_rng(cfg.run.seed)
    echo(
        f"{genomes} random {cfg.run.genome.value} genomes of {length} genes, "
        f"{cfg.task.kind.value} task ({cfg.source})"
    )
    echo(f"{'#':>3} {'fitness':>14} {'steps':>6} {'terminated at':>14} {'ms':>7}")
    fitnesses = []
    for i in range(genomes):
        genome = random_genome(cfg.run.genome, task.bounds, length, rng)
        r = evaluate(task, genome, record=False)
        at = f"{r.terminated_at:.3f} s" if r.terminated_at is not None else "-"
        echo(f"{i:>3} {r.fitness:>14.6f} {r.steps:>6} {at:>14} {r.wall_time * 1e3:>7.2f}")
        fitnesses.append(r.fitness)
    echo(f"best fitness {min(fitnesses):.6f}")
    return fitnesses


def run_reference(cfg: FarmConfig, as_json: bool, echo: Callable[[str], None] = print) -> dict[str, object]:
    """The floor of the configured task (sim/reference.py) on its engine, and the floor on each engine
    this process has (the engines' dynamics differ a little: docs/tasks.md); raises ReferenceError if
    x_s is out of reach."""
    from farm.task import EvalTask, PhysicsEngine
    from sim.engines import missing_engine
    from sim.reference import ReferenceError, reference

    if not isinstance(cfg.task, EvalTask):
        raise ReferenceError(
            f"the floor is computed for the leg's trajectory task, not {cfg.task.kind.value}"
        )
    info = reference(cfg.task).summary(cfg.task)
    engine = cfg.task.sim.engine
    floors: dict[str, dict[str, float]] = {}
    for other in PhysicsEngine:
        if missing_engine(other) is None:
            task = cfg.task.with_engine(other)
            r = info if other is engine else reference(task).summary(task)
            floors[other.value] = {"fitness": float(r["fitness"]), "rms_mm": float(r["rms_mm"])}  # type: ignore[arg-type]
    info = {**info, "engine": engine.value, "floors": floors}
    if as_json:
        echo(json.dumps(info))
        return info
    inside = "inside" if info["inside_channel"] else "OUTSIDE"
    echo(
        f"reference controller on {cfg.source} ({engine.value}): closed-form IK, computed torque "
        "(the engine's own inverse dynamics), replayed open loop"
    )
    echo(f"  fitness            {info['fitness']:.6g}  (sum of squared m over {info['steps']} steps)")
    echo(f"  RMS deviation      {info['rms_mm']:.6f} mm")
    width = info["channel_width_mm"]
    echo(f"  largest deviation  {info['max_deviation_mm']:.6f} mm: {inside} the {width:g} mm channel")
    echo(
        f"  peak torque        {info['peak_torque']:.3f} N m (first step), "
        f"{info['peak_torque_after_first_step']:.3f} N m after; {info['saturated_steps']} steps saturated"
    )
    echo(f"  genome             {info['genes']} instructions (one per joint and step)")
    if info["outside_joint_limits"]:
        echo("  note: x_s needs joint angles beyond the limits somewhere; the leg cannot follow it there")
    for name, floor in floors.items():
        echo(f"  floor on {name:<9}  {floor['fitness']:.6g} ({floor['rms_mm']:.6f} mm RMS)")
    return info
