"""The steady-state GP engine of seed paper sections 3 and 4, as an ask/tell object with no I/O.

``ask(n)`` hands out up to ``n`` evaluation requests, each with its own id; ``tell(id, ...)`` takes
results by id in any order, with any number in flight. The engine never sees the network, the clock
or files: the farm passes elapsed time in, and recorders listen to its events. See docs/algorithm.md.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from coordinator.operators import (
    Ranges,
    homologous_crossover,
    macro_crossover,
    macro_mutation,
    micro_crossover,
    micro_mutation,
)
from farm.config import EngineConfig
from farm.genome import GeneBounds, Genome, GenomeKind, random_genome

OPERATORS = ("micro_mutation", "macro_mutation", "micro_crossover", "macro_crossover", "homologous_crossover")


@dataclass(frozen=True)
class EvalRequest:
    """One evaluation to run: the genome, the channel width in force, and whether to ignore the
    channel (a complete re-evaluation of a best candidate)."""

    eval_id: int
    individual: int
    genome: Genome
    channel_width: float
    complete: bool
    seed: int


@dataclass
class Individual:
    ident: int
    genome: Genome
    parents: tuple[int, ...] = ()
    operators: tuple[str, ...] = ()
    parent_fitness: float = float("inf")
    fitness: float | None = None
    terminated: bool = False


class Told(Enum):
    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"  # told before, or abandoned: a late copy of a re-dispatched or lost evaluation
    UNKNOWN = "unknown"  # never asked


# Events for listeners (recorders, progress displays). The engine only emits them.
@dataclass(frozen=True)
class Evaluated:
    request: EvalRequest
    fitness: float
    terminated: bool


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
    evaluations: int


@dataclass(frozen=True)
class ChannelAdapted:
    width: float
    terminated_fraction: float


@dataclass(frozen=True)
class RatesAdapted:
    rates: dict[str, float]


Event = Evaluated | TournamentDone | NewBest | ChannelAdapted | RatesAdapted


@dataclass
class Stats:
    evaluations: int = 0
    tournaments: int = 0
    duplicates: int = 0
    unknown: int = 0
    lost: int = 0
    terminated: int = 0
    reevaluations: int = 0
    best_fitness: float = float("inf")
    best_individual: int | None = None
    best_genome: Genome | None = None
    history: list[tuple[int, float]] = field(default_factory=list)  # (evaluations, best) at each new best


class Engine:
    """Steady-state tournaments over a result queue of ``queue_fraction`` of the population."""

    def __init__(
        self, cfg: EngineConfig, kind: GenomeKind, bounds: GeneBounds, channel_width: float, seed: int
    ) -> None:
        self.cfg = cfg
        self.kind = kind
        self.ranges = Ranges.of(kind, bounds)
        self.rng = np.random.default_rng(seed)
        self.channel_width = channel_width
        self._capacity = cfg.queue_capacity
        self.rates: dict[str, float] = {name: getattr(cfg, f"p_{name}") for name in OPERATORS}
        self._base_rates = dict(self.rates)
        self._success = dict.fromkeys(OPERATORS, 0.2)
        self.stats = Stats()
        self.individuals: dict[int, Individual] = {}
        self.queue: list[int] = []  # evaluated individuals eligible for tournaments
        self._queue_pos: dict[int, int] = {}
        self._pending: deque[EvalRequest] = deque()  # created, not yet asked
        self._outstanding: dict[int, EvalRequest] = {}  # asked, not yet told
        self._next_eval = 0
        self._next_individual = 0
        self._listeners: list[Callable[[Event], None]] = []
        self._window: list[bool] = []
        self._leader = float("inf")  # lowest fitness in the queue
        for _ in range(cfg.population):
            n = int(self.rng.integers(cfg.init_length_min, cfg.init_length_max + 1))
            self._spawn(random_genome(kind, bounds, n, self.rng))

    # -- listeners -----------------------------------------------------------------------------------
    def subscribe(self, listener: Callable[[Event], None]) -> None:
        self._listeners.append(listener)

    def _emit(self, event: Event) -> None:
        for listener in self._listeners:
            listener(event)

    # -- ask / tell ----------------------------------------------------------------------------------
    def ask(self, n: int = 1) -> list[EvalRequest]:
        """Up to ``n`` requests not handed out before (fewer when the tournament queue must fill first)."""
        out: list[EvalRequest] = []
        while self._pending and len(out) < n:
            # The channel in force when the request leaves travels with it (it adapts during the run).
            p = self._pending.popleft()
            req = EvalRequest(p.eval_id, p.individual, p.genome, self.channel_width, p.complete, p.seed)
            self._outstanding[req.eval_id] = req
            out.append(req)
        return out

    def tell(self, eval_id: int, fitness: float, terminated: bool = False) -> Told:
        """Take the result of an asked evaluation. A second result for the same id is refused."""
        req = self._outstanding.pop(eval_id, None)
        if req is None:
            # Ids are handed out in order, so "told before" needs no memory: asked and no longer out.
            asked = 0 <= eval_id < self._next_eval and not any(p.eval_id == eval_id for p in self._pending)
            if asked:
                self.stats.duplicates += 1
                return Told.DUPLICATE
            self.stats.unknown += 1
            return Told.UNKNOWN
        self.stats.evaluations += 1
        self._emit(Evaluated(req, fitness, terminated))
        if req.complete:
            self.stats.reevaluations += 1
            self._offer_best(req.eval_id, req.individual, req.genome, fitness)
            self._correct_estimate(req.individual, fitness)
            return Told.ACCEPTED
        # Only evaluated individuals are ever replaced, and a lost one takes its request with it.
        ind = self.individuals[req.individual]
        ind.fitness = fitness
        ind.terminated = terminated
        self.stats.terminated += terminated
        self._queue_add(ind.ident)
        self._learn_operators(ind)
        self._adapt_channel(terminated)
        if fitness < self._leader:
            self._leader = fitness
            if terminated:
                # Honest best: a terminated fitness is an estimate; a new leader of the queue is
                # confirmed by a complete run before it can be reported.
                self._request(ind.ident, ind.genome, complete=True, front=True)
        if not terminated:
            self._offer_best(req.eval_id, ind.ident, ind.genome, fitness)
        while len(self.queue) >= self._capacity and not self.done():
            self._tournament()
        return Told.ACCEPTED

    def abandon(self, eval_id: int) -> bool:
        """Give up an asked evaluation for good (its individual is lost, as in section 4)."""
        req = self._outstanding.pop(eval_id, None)
        if req is None:
            return False
        self.stats.lost += 1
        if not req.complete:
            self.individuals.pop(req.individual, None)
        return True

    def done(self, elapsed: float | None = None) -> bool:
        cfg, st = self.cfg, self.stats
        return (
            st.tournaments >= cfg.max_tournaments
            or (cfg.max_evaluations > 0 and st.evaluations >= cfg.max_evaluations)
            or (cfg.target_fitness >= 0 and st.best_fitness <= cfg.target_fitness)
            or (cfg.max_wall_time > 0 and elapsed is not None and elapsed >= cfg.max_wall_time)
        )

    @property
    def in_flight(self) -> int:
        return len(self._outstanding)

    @property
    def waiting(self) -> int:
        return len(self._pending)

    def outstanding(self) -> list[EvalRequest]:
        return list(self._outstanding.values())

    def request(self, eval_id: int) -> EvalRequest | None:
        """The asked request ``eval_id`` while it waits for its result, else None."""
        return self._outstanding.get(eval_id)

    # -- internals -----------------------------------------------------------------------------------
    def _spawn(
        self,
        genome: Genome,
        parents: tuple[int, ...] = (),
        ops: tuple[str, ...] = (),
        pf: float = float("inf"),
    ) -> int:
        ident = self._next_individual
        self._next_individual += 1
        self.individuals[ident] = Individual(ident, genome, parents, ops, pf)
        self._request(ident, genome, complete=False)
        return ident

    def _request(self, individual: int, genome: Genome, complete: bool, front: bool = False) -> None:
        req = EvalRequest(
            self._next_eval, individual, genome, self.channel_width, complete, int(self.rng.integers(2**63))
        )
        self._next_eval += 1
        if front:
            self._pending.appendleft(req)
        else:
            self._pending.append(req)

    def _fitness(self, ident: int) -> float:
        fitness = self.individuals[ident].fitness
        assert fitness is not None, "only evaluated individuals are in the queue"
        return fitness

    def _queue_add(self, ident: int) -> None:
        self._queue_pos[ident] = len(self.queue)
        self.queue.append(ident)

    def _queue_remove(self, ident: int) -> None:
        pos = self._queue_pos.pop(ident)
        last = self.queue.pop()
        if last != ident:
            self.queue[pos] = last
            self._queue_pos[last] = pos

    def _tournament(self) -> None:
        participants = [
            self.queue[i] for i in self._distinct_picks(len(self.queue), self.cfg.tournament_size)
        ]
        # Ties broken by individual id, so the order never depends on dict or queue layout.
        ranked = sorted(participants, key=lambda i: (self._fitness(i), i))
        mother, father = self.individuals[ranked[0]], self.individuals[ranked[1]]
        worst = (ranked[-1], ranked[-2])
        for ident in worst:
            self._queue_remove(ident)
            del self.individuals[ident]
        (a, b), (ops_a, ops_b) = self._vary(mother.genome, father.genome)
        pf = min(self._fitness(mother.ident), self._fitness(father.ident))
        parents = (mother.ident, father.ident)
        ca = self._spawn(a, parents, ops_a, pf)
        cb = self._spawn(b, parents, ops_b, pf)
        self.stats.tournaments += 1
        self._emit(TournamentDone(self.stats.tournaments, tuple(participants), parents, worst, (ca, cb)))

    def _distinct_picks(self, n: int, k: int) -> list[int]:
        """k distinct uniform indices below n. Rejection sampling: Generator.choice without replacement
        permutes all n, 20 us for a 480-entry queue; for k << n this is a few draws."""
        picks: list[int] = []
        while len(picks) < k:
            for i in self.rng.integers(0, n, size=k).tolist():
                if i not in picks and len(picks) < k:
                    picks.append(i)
        return picks

    def _vary(
        self, a: Genome, b: Genome
    ) -> tuple[tuple[Genome, Genome], tuple[tuple[str, ...], tuple[str, ...]]]:
        r, rng, rates = self.ranges, self.rng, self.rates
        ops_a: list[str] = []
        ops_b: list[str] = []
        for name, op in (
            ("micro_crossover", micro_crossover),
            ("macro_crossover", macro_crossover),
            ("homologous_crossover", homologous_crossover),
        ):
            if rng.random() < rates[name]:
                a, b = op(a, b, r, rng)
                ops_a.append(name)
                ops_b.append(name)
        children = []
        for child, ops in ((a, ops_a), (b, ops_b)):
            if rng.random() < rates["micro_mutation"]:
                child = micro_mutation(child, r, rng, self.cfg.mutation_sigma)
                ops.append("micro_mutation")
            if rng.random() < rates["macro_mutation"]:
                child = macro_mutation(child, r, rng)
                ops.append("macro_mutation")
            children.append(child)
        return (children[0], children[1]), (tuple(ops_a), tuple(ops_b))

    def _offer_best(self, eval_id: int, ident: int, genome: Genome, fitness: float) -> None:
        if fitness < self.stats.best_fitness:
            st = self.stats
            st.best_fitness, st.best_individual, st.best_genome = fitness, ident, genome
            st.history.append((st.evaluations, fitness))
            self._emit(NewBest(eval_id, ident, genome, fitness, st.evaluations))

    def _correct_estimate(self, ident: int, fitness: float) -> None:
        """A complete re-evaluation replaces the individual's estimate in the queue too: a leader that
        only looked good because it was cut short must not keep winning tournaments."""
        ind = self.individuals.get(ident)
        if ind is None or ident not in self._queue_pos or not ind.terminated:
            return
        was_leader = ind.fitness == self._leader
        ind.fitness, ind.terminated = fitness, False
        if was_leader:
            self._leader = min(self._fitness(i) for i in self.queue)

    def _learn_operators(self, ind: Individual) -> None:
        if not self.cfg.adaptive_rates or not ind.operators:
            return
        assert ind.fitness is not None
        success = 1.0 if ind.fitness < ind.parent_fitness else 0.0
        m = self.cfg.rate_memory
        for name in set(ind.operators):
            self._success[name] += m * (success - self._success[name])
        mean = sum(self._success.values()) / len(self._success)
        if mean <= 0:
            return
        lo, hi = self.cfg.rate_min, self.cfg.rate_max
        self.rates = {
            name: min(hi, max(lo, self._base_rates[name] * self._success[name] / mean)) for name in OPERATORS
        }
        if self.stats.evaluations % 100 == 0:
            self._emit(RatesAdapted(dict(self.rates)))

    def _adapt_channel(self, terminated: bool) -> None:
        if not self.cfg.adaptive_channel:
            return
        self._window.append(terminated)
        if len(self._window) < self.cfg.channel_window:
            return
        fraction = sum(self._window) / len(self._window)
        self._window.clear()
        step = self.cfg.channel_step
        if fraction > self.cfg.target_terminated:
            width = self.channel_width * (1 + step)
        elif fraction < self.cfg.target_terminated:
            width = self.channel_width * (1 - step)
        else:
            return
        self.channel_width = min(self.cfg.channel_max, max(self.cfg.channel_min, width))
        self._emit(ChannelAdapted(self.channel_width, fraction))
