"""``farm evaluate``: random genomes on the configured leg, one line each."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from farm.config import FarmConfig
from farm.genome import random_genome


def run(cfg: FarmConfig, genomes: int, length: int, echo: Callable[[str], None] = print) -> list[float]:
    from sim import evaluate

    task = cfg.task
    rng = np.random.default_rng(cfg.run.seed)
    echo(f"{genomes} random {cfg.run.genome.value} genomes of {length} genes on the leg ({cfg.source})")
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
