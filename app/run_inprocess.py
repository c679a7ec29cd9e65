"""``farm coordinator --inprocess``: a whole run in this process, with a line at each new best."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from app.resume import Resumed, open_record, target
from coordinator.checkpoint import take
from coordinator.events import Event, NewBest, RunStalled
from coordinator.inprocess import RunSummary, run_inprocess
from coordinator.listener import record_log, run_summary
from coordinator.optimizer import AskTell
from farm.config import FarmConfig


def run(
    cfg: FarmConfig,
    echo: Callable[[str], None] = print,
    quiet: bool = False,
    output: Path | None = None,
    overwrite: bool = False,
    resumed: Resumed | None = None,
) -> RunSummary:
    cfg, run_id, path = target(cfg, output, resumed)
    listener = open_record(cfg, path, run_id, overwrite, resumed) if path is not None else None
    engine = resumed.checkpoint.engine if resumed is not None else None
    elapsed = resumed.checkpoint.elapsed if resumed is not None else 0.0
    e = cfg.engine
    echo(
        f"{cfg.run.name}: population {e.population}, queue {e.queue_capacity}, up to {e.max_tournaments} "
        f"tournaments, {cfg.run.genome.value} genome, seed {cfg.run.seed} ({cfg.source})"
    )

    def on_event(event: Event) -> None:
        if isinstance(event, NewBest) and not quiet:
            echo(
                f"  new best {event.fitness:12.6f} after {event.evaluations:6d} evaluations "
                f"({len(event.genome)} genes)"
            )

    if listener is None:
        summary = run_inprocess(cfg, listener=on_event, engine=engine, elapsed=elapsed)
    else:
        echo(f"recording to {path}")

        def both(event: Event) -> None:
            on_event(event)
            listener.on_engine(event)

        record_log(listener)
        finished = None

        def checkpoint(eng: AskTell, at: float) -> None:
            listener.checkpoint(lambda counters: take(run_id, cfg, eng, at, counters))

        try:
            finished = summary = run_inprocess(
                cfg, listener=both, farm_listener=listener.on_farm, record=cfg.record.trajectories,
                on_tick=listener.tick, engine=engine, elapsed=elapsed, checkpoint=checkpoint,
                checkpoint_seconds=cfg.record.checkpoint_seconds,
            )  # fmt: skip
        finally:
            logging.getLogger("farm").removeHandler(listener.log_handler)
            metadata = None
            try:
                if finished is not None:  # the state at the end (an interrupted run keeps its last)
                    checkpoint(finished.engine, finished.wall_time)
                metadata = run_summary(finished.engine, finished.wall_time, 1) if finished else None
            finally:  # the record is closed (and readable) even if the summary cannot be made
                listener.close(metadata)

    st = summary.engine.stats
    echo(
        f"done: {summary.evaluations} evaluations (and {st.cache_hits} answered from the cache; "
        f"{st.reevaluations} complete re-evaluations), {summary.tournaments} tournaments in "
        f"{summary.wall_time:.1f} s; cut by the channel {summary.terminated_fraction:.0%}, "
        f"by the bound {st.bound_cuts / max(1, st.results - st.reevaluations):.0%}; "
        f"channel now {summary.engine.channel_width:.3f} m"
    )
    echo(
        f"best fitness {summary.best_fitness:.6f} (complete evaluation; "
        f"{cfg.task.describe(summary.best_fitness)})"
    )
    if listener is not None:
        echo(f"recorded {listener.evaluations} evaluations, {listener.trajectories} trajectories to {path}")
    if st.stalled is not None:
        raise RunStalled(st.stalled)
    return summary
