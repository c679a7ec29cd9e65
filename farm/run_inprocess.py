"""``farm coordinator --inprocess``: a whole run in this process, with a line at each new best."""

from __future__ import annotations

from collections.abc import Callable

from coordinator.engine import Event, NewBest
from coordinator.inprocess import RunSummary, run_inprocess
from farm.config import FarmConfig


def run(cfg: FarmConfig, echo: Callable[[str], None] = print, quiet: bool = False) -> RunSummary:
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

    summary = run_inprocess(cfg, listener=on_event)
    st = summary.engine.stats
    echo(
        f"done: {summary.evaluations} evaluations ({st.reevaluations} complete re-evaluations), "
        f"{summary.tournaments} tournaments in {summary.wall_time:.1f} s; "
        f"terminated early {summary.terminated_fraction:.0%}; "
        f"channel now {summary.engine.channel_width:.3f} m"
    )
    echo(f"best fitness {summary.best_fitness:.6f} (complete evaluation)")
    return summary
