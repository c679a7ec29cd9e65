"""Run the engine with evaluations in this process, one after another (tests, a quick look)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from coordinator.events import EvalRequest, Event
from coordinator.optimizer import AskTell, make_optimizer
from farm.config import FarmConfig
from farm.task import EvalResult, Task
from farm.wire import WireResult, WireTrajectory

WORKER = "inprocess"  # the worker name that in-process evaluations are recorded under


@dataclass(frozen=True)
class RunSummary:
    evaluations: int
    tournaments: int
    best_fitness: float
    terminated_fraction: float
    wall_time: float
    engine: AskTell


@dataclass
class _Stats:
    workers_alive: set[str] = field(default_factory=lambda: {WORKER})


@dataclass
class InProcessView:
    """What a periodic listener (the recorder's ``tick``) reads of a running farm, for this runner."""

    engine: AskTell
    stats: _Stats = field(default_factory=_Stats)
    in_flight: int = 0


def run_inprocess(
    cfg: FarmConfig,
    listener: Callable[[Event], None] | None = None,
    evaluate: Callable[[Task, EvalRequest], EvalResult] | None = None,
    farm_listener: Callable[[str, Any], None] | None = None,
    record: bool = False,
    on_tick: Callable[[InProcessView], None] | None = None,
    engine: AskTell | None = None,
    elapsed: float = 0.0,
    checkpoint: Callable[[AskTell, float], None] | None = None,
    checkpoint_seconds: float = 30.0,
) -> RunSummary:
    """Evolve until the engine is done; every evaluation runs here, sequentially, in ask order.

    ``farm_listener`` receives the same "dispatched" and "result" events as the farm's coordinator
    emits (so the MCAP recorder works unchanged); ``record`` keeps each evaluation's trajectory.
    ``checkpoint(engine, elapsed)`` is called between batches every ``checkpoint_seconds`` (0: every
    batch); ``engine`` and ``elapsed`` resume from one: what it had asked is evaluated first, in order,
    so that a resumed run is the run left alone.
    """
    if evaluate is None:
        from sim import evaluate as simulate

        def evaluate(task: Task, req: EvalRequest) -> EvalResult:
            return simulate(task, req.genome, record=record, check=not req.complete, bound=req.bound)

    engine = make_optimizer(cfg) if engine is None else engine
    if listener is not None:
        engine.subscribe(listener)
    view = InProcessView(engine)
    t0 = time.perf_counter() - elapsed
    next_tick = t0
    last_checkpoint = time.perf_counter()
    carried = sorted(engine.outstanding(), key=lambda r: r.eval_id)  # asked before the checkpoint
    while not engine.done(time.perf_counter() - t0):
        if checkpoint is not None and time.perf_counter() - last_checkpoint >= checkpoint_seconds:
            checkpoint(engine, time.perf_counter() - t0)
            last_checkpoint = time.perf_counter()
        batch, carried = (carried, []) if carried else (engine.ask(16), [])
        if not batch and not engine.done():
            engine.stats.stalled = "nothing is left to evaluate"  # cannot happen: losses are replaced
        for req in batch:
            if engine.done():  # the rest of the batch is not needed (a stall, or a target reached)
                break
            if farm_listener is not None:
                farm_listener("dispatched", (WORKER, req, 0, time.time()))
            result = evaluate(cfg.task.with_channel_width(req.channel_width), req)
            if result.profile is None:  # refused (a diverged simulation): deterministic, so lost
                engine.abandon(req.eval_id)
                if farm_listener is not None:
                    reason = result.refused or "refused"
                    farm_listener("refused", (req.eval_id, WORKER, reason))
                    farm_listener("lost", (req.eval_id, WORKER, reason))
                continue
            told = engine.tell(req.eval_id, result.profile)
            if farm_listener is not None:
                traj = WireTrajectory.of(result.trajectory) if result.trajectory is not None else None
                wire = WireResult(req.eval_id, 0, result.profile, result.wall_time, None, traj)
                farm_listener("result", (WORKER, wire, told, time.time()))
        if on_tick is not None and time.perf_counter() >= next_tick:
            on_tick(view)
            next_tick = time.perf_counter() + 0.25
    if on_tick is not None:
        on_tick(view)
    st = engine.stats
    return RunSummary(
        evaluations=st.evaluations,
        tournaments=st.tournaments,
        best_fitness=st.best_fitness,
        terminated_fraction=st.terminated / max(1, st.results - st.reevaluations),
        wall_time=time.perf_counter() - t0,
        engine=engine,
    )
