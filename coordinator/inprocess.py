"""Run the engine with evaluations in this process, one after another (tests, a quick look)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from coordinator.engine import Engine, EvalRequest, Event
from farm.config import FarmConfig
from farm.task import EvalResult, EvalTask


@dataclass(frozen=True)
class RunSummary:
    evaluations: int
    tournaments: int
    best_fitness: float
    terminated_fraction: float
    wall_time: float
    engine: Engine


def run_inprocess(
    cfg: FarmConfig,
    listener: Callable[[Event], None] | None = None,
    evaluate: Callable[[EvalTask, EvalRequest], EvalResult] | None = None,
) -> RunSummary:
    """Evolve until the engine is done; every evaluation runs here, sequentially, in ask order."""
    if evaluate is None:
        from sim import evaluate as simulate

        def evaluate(task: EvalTask, req: EvalRequest) -> EvalResult:
            return simulate(task, req.genome, record=False, check=not req.complete)

    engine = Engine(cfg.engine, cfg.run.genome, cfg.task.bounds, cfg.task.channel.width, cfg.run.seed)
    if listener is not None:
        engine.subscribe(listener)
    t0 = time.perf_counter()
    while not engine.done(time.perf_counter() - t0):
        batch = engine.ask(16)
        if not batch:
            break  # nothing left to evaluate: every individual was lost
        for req in batch:
            result = evaluate(cfg.task.with_channel_width(req.channel_width), req)
            engine.tell(req.eval_id, result.fitness, result.terminated)
    st = engine.stats
    return RunSummary(
        evaluations=st.evaluations,
        tournaments=st.tournaments,
        best_fitness=st.best_fitness,
        terminated_fraction=st.terminated / max(1, st.evaluations - st.reevaluations),
        wall_time=time.perf_counter() - t0,
        engine=engine,
    )
