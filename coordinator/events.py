"""What the optimisers and their users exchange: requests, tell verdicts, statistics, and the events
listeners receive (docs/algorithm.md). Both optimisers (coordinator/engine.py, coordinator/cmaes.py)
speak it; the coordinator, the in-process runner and the record's listener read it. Values only: no
I/O, no optimiser.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum

from farm.config import EngineConfig
from farm.frozen import direct_init
from farm.genome import Genome
from farm.termination import Cut, ErrorProfile


@direct_init
@dataclass(frozen=True)
class EvalRequest:
    """One evaluation to run: the genome, the channel width and the bound in force, and whether to
    ignore both (a complete evaluation of a best candidate)."""

    eval_id: int
    individual: int
    genome: Genome
    channel_width: float
    complete: bool
    seed: int
    bound: float = math.inf


class RunStalled(RuntimeError):
    """Raised by the runners when the engine stalled (``Stats.stalled`` says why)."""


class Told(Enum):
    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"  # told before, or abandoned: a late copy of a re-dispatched or lost evaluation
    UNKNOWN = "unknown"  # never asked


# Events for listeners (recorders, progress displays). The engine only emits them.
@direct_init
@dataclass(frozen=True)
class Evaluated:
    request: EvalRequest
    profile: ErrorProfile
    fitness: float  # the score under the channel the run had (none for a complete one): what it reported
    cached_from: int | None = None  # the evaluation whose result was reused, for a cache hit

    @property
    def terminated(self) -> bool:
        return self.profile.cut is not Cut.COMPLETE


@direct_init
@dataclass(frozen=True)
class TournamentDone:
    number: int
    participants: tuple[int, ...]
    parents: tuple[int, int]
    replaced: tuple[int, int]
    offspring: tuple[int, int]


@dataclass(frozen=True)
class NewBest:
    eval_id: int  # the (complete) evaluation that gave this fitness
    individual: int
    genome: Genome
    fitness: float  # from a complete evaluation
    evaluations: int  # simulated so far
    steps: int = 0  # integration steps simulated so far (the cost)
    source: int | None = None  # a cached result's original run (None: this evaluation's own)


@dataclass(frozen=True)
class ChannelAdapted:
    width: float
    terminated_fraction: float


@dataclass(frozen=True)
class RatesAdapted:
    rates: dict[str, float]


@dataclass(frozen=True)
class SigmaAdapted:
    sigma: float  # micro-mutation's step now
    success_rate: float  # of the micro-mutated offspring of the window that ended


@dataclass(frozen=True)
class LostReplaced:
    lost: int  # the individual whose evaluation was given up
    replacement: int  # the new individual in its place
    parents: tuple[int, ...]  # its tournament's parents; () for a random genome


@dataclass(frozen=True)
class Asked:
    """One call of ``ask``: how many requests were wanted and which went out (a record of these,
    the tells and the abandons in their order is enough to drive an engine through a run again)."""

    wanted: int
    eval_ids: tuple[int, ...]


@dataclass(frozen=True)
class Abandoned:
    eval_id: int


@dataclass(frozen=True)
class Retracted:
    """A result proved false after it was told (coordinator/verify.py): taken back."""

    eval_id: int
    individuals: tuple[int, ...]  # the queue members it scored, now evaluated again
    best: Best | None = None  # the run's best once it is gone, if it was the best (else None)
    best_fitness: float | None = None  # that best's fitness (inf: none is left)


@dataclass(frozen=True)
class Best:
    """One of the run's bests, kept so that a best proved false gives way to the best still true."""

    eval_id: int  # the run whose result it is (a cached result's original run): what a retraction names
    individual: int
    genome: Genome
    fitness: float


def retract_best(stats: Stats, bests: list[Best], eval_id: int, others: Iterable[Best] = ()) -> Best | None:
    """Forget the bests whose result is ``eval_id``. If the run's best was one, the best becomes the
    lowest of the earlier bests and ``others`` (results told while the false one stood, which were no
    best then); returns it (fitness inf: none is left). Else None: the run's best is unchanged."""
    if not any(b.eval_id == eval_id for b in bests):
        return None
    current = bests[-1]
    bests[:] = [b for b in bests if b.eval_id != eval_id]
    if current.eval_id != eval_id:
        return None
    candidates = [b for b in (*bests, *others) if b.eval_id != eval_id]
    new = min(candidates, key=lambda b: b.fitness, default=None)
    if new is None:
        stats.best_fitness, stats.best_individual, stats.best_genome = math.inf, None, None
        return Best(-1, -1, current.genome, math.inf)
    bests.append(new)  # the latest best again: a retraction of its result moves the best on from here
    stats.best_fitness, stats.best_individual, stats.best_genome = new.fitness, new.individual, new.genome
    stats.history.append((stats.evaluations, new.fitness))
    return new


Event = (
    Evaluated
    | TournamentDone
    | NewBest
    | ChannelAdapted
    | RatesAdapted
    | SigmaAdapted
    | LostReplaced
    | Asked
    | Abandoned
    | Retracted
)


@dataclass
class Stats:
    evaluations: int = 0  # simulated results accepted (a budget counts these)
    cache_hits: int = 0  # results reused from the cache instead of simulated
    steps: int = 0  # integration steps simulated by the accepted evaluations
    tournaments: int = 0
    duplicates: int = 0
    unknown: int = 0
    lost: int = 0
    replaced: int = 0  # lost individuals replaced by a new one
    terminated: int = 0  # requests cut by the channel
    bound_cuts: int = 0  # requests cut by the bound
    ended_early: int = 0  # complete runs that stopped before the last step with a final score (falls)
    bound_cut_parents: int = 0  # tournament parents known only by a lower bound
    reevaluations: int = 0  # complete runs of evaluated genomes (honest best, rank-width refreshes)
    refreshes: int = 0  # of those, asked so that the rank width can follow a widened channel
    retracted: int = 0  # told results taken back (a verification proved their worker wrong)
    immigrants: int = 0  # offspring places taken by genomes from other islands
    best_fitness: float = float("inf")
    best_individual: int | None = None
    best_genome: Genome | None = None
    history: list[tuple[int, float]] = field(default_factory=list)  # (evaluations, best) at each new best
    stalled: str | None = None  # why the run cannot go on, once it cannot

    @property
    def results(self) -> int:
        """Every accepted result, simulated or from the cache."""
        return self.evaluations + self.cache_hits


def budget_spent(limits: EngineConfig, stats: Stats, elapsed: float | None = None) -> bool:
    """Whether a run is over: its tournaments, evaluations or wall time used up, its target fitness
    reached, or the run stalled. What ``done`` means for every optimiser."""
    return (
        stats.tournaments >= limits.max_tournaments
        or (limits.max_evaluations > 0 and stats.evaluations >= limits.max_evaluations)
        or (limits.target_fitness >= 0 and stats.best_fitness <= limits.target_fitness)
        or (limits.max_wall_time > 0 and elapsed is not None and elapsed >= limits.max_wall_time)
        or stats.stalled is not None
    )


class EventSource:
    """What both optimisers have of their listeners: subscribing, emitting, and leaving them out of a
    checkpoint, since listeners belong to the process (a recorder, a display) and subscribe again on
    resume (coordinator/checkpoint.py)."""

    _listeners: list[Callable[[Event], None]]

    def subscribe(self, listener: Callable[[Event], None]) -> None:
        self._listeners.append(listener)

    def _emit(self, event: Event) -> None:
        for listener in self._listeners:
            listener(event)

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state["_listeners"] = []
        return state
