"""The steady-state GP engine of seed paper sections 3 and 4, as an ask/tell object with no I/O.

``ask(n)`` hands out up to ``n`` evaluation requests, each with its own id; ``tell(id, profile)`` takes
results by id in any order, with any number in flight. The engine never sees the network, the clock
or files: the farm passes elapsed time in, and recorders listen to its events. See docs/algorithm.md.

Selection ranks every queue member by its score at one common channel width, the *rank width*: the
narrowest width any member was cut at (farm/termination.py), so that scores made under an adaptive
channel are never compared as if alike.
"""

from __future__ import annotations

import bisect
import hashlib
import math
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from coordinator.events import (
    Abandoned,
    Asked,
    Best,
    ChannelAdapted,
    EvalRequest,
    Evaluated,
    Event,
    EventSource,
    LostReplaced,
    NewBest,
    RatesAdapted,
    Retracted,
    SigmaAdapted,
    Stats,
    Told,
    TournamentDone,
    budget_spent,
    retract_best,
)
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
from farm.task import ChannelSpec
from farm.termination import Cut, ErrorProfile, ExitPenalty

OPERATORS = ("micro_mutation", "macro_mutation", "micro_crossover", "macro_crossover", "homologous_crossover")
SELF_ADAPTATION_TAU = 0.3  # the learning rate of a self-adapted step: exp(tau N(0, 1)) per generation


@dataclass
class Individual:
    ident: int
    genome: Genome
    parents: tuple[int, ...] = ()
    operators: tuple[str, ...] = ()
    parent_score: float = math.inf  # the better parent's score when this one was made
    profile: ErrorProfile | None = None  # what its evaluation told (None: not evaluated yet)
    source: int = -1  # the eval id whose run that profile is (a cached one's original run)
    score: float = math.inf  # at the engine's rank width, while in the queue
    sigma: float = 0.0  # its own micro-mutation step ([engine] sigma_adaptation "self"); 0: the engine's


def _records_span(profile: ErrorProfile | None) -> tuple[float, float]:
    """The squared distances of a profile's nearest and farthest records (they increase); with none,
    (inf, 0): no width changes its score."""
    if profile is None or not profile.record_d2:
        return math.inf, 0.0
    return profile.record_d2[0], profile.record_d2[-1]


def _answers_more(new: ErrorProfile, old: ErrorProfile) -> bool:
    """Whether ``new`` answers every request ``old`` answers (a cache keeps the one that does)."""
    if old.complete or new.complete:
        return new.complete and not old.complete
    if new.cut is Cut.CHANNEL and old.cut is Cut.CHANNEL:
        return new.width > old.width
    if new.cut is Cut.BOUND and old.cut is Cut.BOUND:
        return new.bound > old.bound
    return True  # a channel cut and a bound cut: neither answers all the other does; keep the newer


class Engine(EventSource):
    """Steady-state tournaments over a result queue of ``queue_fraction`` of the population."""

    def __init__(
        self,
        cfg: EngineConfig,
        kind: GenomeKind,
        bounds: GeneBounds,
        channel: ChannelSpec,
        seed: int,
        initial_genes: tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]] | None = None,
    ) -> None:
        self.cfg = cfg
        self.kind = kind
        self.bounds = bounds
        # genes every random initial genome carries in place of its own genes of those ids (a walk's
        # phase offsets under [engine] init_gait); drawn after the random genome, so the stream is as before
        self.initial_genes = initial_genes
        self.ranges = Ranges.of(kind, bounds)
        self.rng = np.random.default_rng(seed)
        self.channel = channel
        self.channel_width = channel.width  # in force for new requests (it adapts)
        self._capacity = cfg.queue_capacity
        self.rates: dict[str, float] = {name: getattr(cfg, f"p_{name}") for name in OPERATORS}
        self._base_rates = dict(self.rates)
        self._success = dict.fromkeys(OPERATORS, 0.2)
        self.stats = Stats()
        self._bests: list[Best] = []  # every best in turn, the latest last
        self.individuals: dict[int, Individual] = {}
        self.queue: list[int] = []  # evaluated individuals eligible for tournaments
        self._queue_pos: dict[int, int] = {}
        self._scores = np.empty(cfg.population)  # queue members' scores, by queue position
        self._exact = np.empty(cfg.population, dtype=bool)  # their score is not a bound's lower bound
        # their farthest record (squared distance; 0 with none): a width at least that far out leaves
        # the score the run's error, so a change of the rank width above it changes nothing
        self._reach = np.zeros(cfg.population)
        self._first = np.full(cfg.population, np.inf)  # and their nearest record (inf with none)
        # the queue's channel-cut members by the width they ran at: the narrowest is the rank width,
        # and a refresh takes the members cut there
        self._cut_at: dict[float, set[int]] = {}
        self.rank_width = channel.width if channel.enabled else math.inf
        self._level: float | None = math.inf  # the bound level; None: to be computed
        self._leader: float | None = math.inf  # the queue's lowest score; None: to be computed
        self._pending: deque[EvalRequest] = deque()  # created, not yet asked
        self._outstanding: dict[int, EvalRequest] = {}  # asked, not yet told
        self._cache: OrderedDict[Genome, tuple[ErrorProfile, int]] = OrderedDict()
        self._next_eval = 0
        self._next_individual = 0
        self._listeners: list[Callable[[Event], None]] = []
        self._window: list[bool] = []
        self._losses_in_a_row = 0
        self._completing: set[int] = set()  # members with a complete run asked (honest best, refresh)
        self._immigrants: deque[Genome] = deque()  # from other islands: they take offspring's places
        self.sigma = cfg.mutation_sigma  # micro-mutation's step now (the 1/5 rule moves it)
        self._sigma_trials = 0
        self._sigma_successes = 0
        for _ in range(cfg.population):
            self._spawn(self._random_genome())

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_immigrants", deque())  # a checkpoint of a build without islands
        if "_bests" not in self.__dict__:  # a checkpoint of a build that could not take a best back
            st, self._bests = self.stats, []
            if st.best_genome is not None:
                ident = -1 if st.best_individual is None else st.best_individual
                self._bests.append(Best(-1, ident, st.best_genome, st.best_fitness))
        self.__dict__.setdefault("initial_genes", None)  # one of a build without [engine] init_gait
        if "_reach" not in self.__dict__:  # one of a build that rescored every member
            self._reach = np.zeros(len(self._scores))
            self._first = np.full(len(self._scores), np.inf)
            for pos, ident in enumerate(self.queue):
                self._first[pos], self._reach[pos] = _records_span(self.individuals[ident].profile)
        if "_cut_at" not in self.__dict__:  # one of a build that counted them and scanned the queue
            self.__dict__.pop("_cut_widths", None)
            self._cut_at = {}
            for ident in self.queue:
                p = self.individuals[ident].profile
                if p is not None and p.cut is Cut.CHANNEL:
                    self._cut_at.setdefault(p.width, set()).add(ident)
        for key, value in (("sigma", self.cfg.mutation_sigma), ("_sigma_trials", 0), ("_sigma_successes", 0)):
            self.__dict__.setdefault(key, value)  # one of a build without step-size adaptation

    # -- islands (docs/algorithm.md, "Islands") ------------------------------------------------------
    def immigrate(self, genomes: list[Genome]) -> None:
        """Genomes from another island: each takes the place of the next offspring a tournament makes,
        and is evaluated here like one, so its score means what every other score here means."""
        self._immigrants.extend(genomes)
        del_over = len(self._immigrants) - self.cfg.population // 4
        for _ in range(max(0, del_over)):  # a flood of migrants must not replace the whole population
            self._immigrants.popleft()

    def best_genomes(self, k: int) -> list[Genome]:
        """The ``k`` best evaluated genomes of the queue (emigrants), best first."""
        ranked = sorted(self.queue, key=lambda i: (self.individuals[i].score, i))
        return [self.individuals[i].genome for i in ranked[:k]]

    # -- ask / tell ----------------------------------------------------------------------------------
    def ask(self, n: int = 1) -> list[EvalRequest]:
        """Up to ``n`` requests not handed out before (fewer when the tournament queue must fill first).
        Requests whose genome's result is in the cache are answered here and never handed out (up to
        ten times ``max(n, 16)`` a call, so that one call cannot run away: the rest go out)."""
        out: list[EvalRequest] = []
        answered = 0
        while self._pending and len(out) < n and not self.done():
            # The channel and bound in force when the request leaves travel with it.
            p = self._pending.popleft()
            bound = math.inf if p.complete else self.bound_level()
            req = EvalRequest(
                p.eval_id, p.individual, p.genome, self.channel_width, p.complete, p.seed, bound
            )
            hit = self._cache_lookup(req) if answered < 10 * max(n, 16) else None
            if hit is not None:
                answered += 1
                self._accept(req, hit[0], cached_from=hit[1])
                continue
            self._outstanding[req.eval_id] = req
            out.append(req)
        self._emit(Asked(n, tuple(r.eval_id for r in out)))
        return out

    def tell(self, eval_id: int, profile: ErrorProfile) -> Told:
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
        self.stats.steps += profile.steps
        self._losses_in_a_row = 0  # only a simulated result shows that evaluations come back
        self._cache_store(req.genome, profile, req.eval_id)
        self._accept(req, profile, cached_from=None)
        return Told.ACCEPTED

    def abandon(self, eval_id: int) -> bool:
        """Give up an asked evaluation for good (lost, section 4). Its individual is replaced by a new
        one, so that losses never shrink the population; a run that loses ``stall_limit`` evaluations
        in a row is stalled (``stats.stalled``, and :meth:`done` is true)."""
        req = self._outstanding.pop(eval_id, None)
        if req is None:
            return False
        self._emit(Abandoned(eval_id))
        self.stats.lost += 1
        self._losses_in_a_row += 1
        self._completing.discard(req.individual)
        if self._losses_in_a_row >= self.cfg.stall_limit and self.stats.stalled is None:
            self.stats.stalled = (
                f"the last {self._losses_in_a_row} evaluations were all lost or refused, none came back"
            )
        if not req.complete and self.individuals.pop(req.individual, None) is not None:
            self._replace_lost(req.individual)
        return True

    def retract(self, eval_id: int) -> int:
        """Take back a told result (its worker was proved to lie): it leaves the cache, and the queue
        members it scored (itself, and any that reused it from the cache) leave the queue and are
        evaluated again, first in line; if it was the run's best, the best before it is the best again.
        What selection already did with it stays done. Returns how many members it still scored."""
        return self.retract_many([eval_id])

    def retract_many(self, eval_ids: Iterable[int]) -> int:
        """:meth:`retract` of each in turn (a repeated id counts once), with one pass over the cache
        and the queue to find what each one scored."""
        ids = list(dict.fromkeys(eval_ids))
        gone = set(ids)
        cached_by: dict[int, list[Genome]] = {}
        for genome, (_, source) in self._cache.items():
            if source in gone:
                cached_by.setdefault(source, []).append(genome)
        scored_by: dict[int, list[Individual]] = {}
        for i in self.queue:
            ind = self.individuals[i]
            if ind.source in gone:
                scored_by.setdefault(ind.source, []).append(ind)
        total = 0
        for eval_id in ids:  # as one retract after another: the later ones' results are still cached here
            for genome in cached_by.get(eval_id, []):
                del self._cache[genome]
            scored = sorted(scored_by.get(eval_id, []), key=lambda ind: self._queue_pos[ind.ident])
            self.stats.retracted += 1
            best = retract_best(self.stats, self._bests, eval_id, self._complete_cached())
            fitness = None if best is None else best.fitness
            self._emit(Retracted(eval_id, tuple(ind.ident for ind in scored), best, fitness))
            for ind in scored:
                self._queue_remove(ind.ident)
                ind.profile, ind.score, ind.source = None, math.inf, -1
                self._completing.discard(ind.ident)
                self._request(ind.ident, ind.genome, complete=False, front=True)
            total += len(scored)
        return total

    def _complete_cached(self) -> Iterator[Best]:
        """The cache's complete results, as bests-to-be: the results told while a false best stood."""
        member = {self.individuals[i].genome: i for i in self.queue}
        for genome, (profile, source) in self._cache.items():
            if profile.complete:
                yield Best(source, member.get(genome, -1), genome, profile.error)

    def best_result(self) -> int | None:
        """The eval id whose result is the run's best (a cached one's original run), or None."""
        return self._bests[-1].eval_id if self._bests and self._bests[-1].fitness < math.inf else None

    def sources_in_use(self) -> set[int]:
        """The told results the engine still uses: those its cache and queue hold, and its bests (what a
        conviction must take back; older results are gone from here already)."""
        used = {source for _, source in self._cache.values()}
        used.update(self.individuals[i].source for i in self.queue)
        used.update(b.eval_id for b in self._bests)
        return used

    def done(self, elapsed: float | None = None) -> bool:
        return budget_spent(self.cfg, self.stats, elapsed)

    @property
    def in_flight(self) -> int:
        return len(self._outstanding)

    @property
    def in_flight_capacity(self) -> int:
        return max(1, self.cfg.population - self.cfg.queue_capacity)

    @property
    def waiting(self) -> int:
        return len(self._pending)

    @property
    def generation_left(self) -> int | None:
        return None  # steady state: every tell makes room for more

    def outstanding(self) -> list[EvalRequest]:
        return list(self._outstanding.values())

    def request(self, eval_id: int) -> EvalRequest | None:
        """The asked request ``eval_id`` while it waits for its result, else None."""
        return self._outstanding.get(eval_id)

    def genome_lengths(self) -> list[int]:
        return [len(ind.genome) for ind in self.individuals.values()]

    def queue_makeup(self) -> tuple[float, float]:
        """(share of queue members whose run was cut early, mean steps of their runs): what
        asynchronous evaluation can bias towards (short runs come back first)."""
        profiles = [p for i in self.queue if (p := self.individuals[i].profile) is not None]
        if not profiles:
            return 0.0, 0.0
        cut = sum(p.cut is not Cut.COMPLETE for p in profiles)
        return cut / len(profiles), sum(p.steps for p in profiles) / len(profiles)

    def digest(self) -> str:
        """A hash of the population: every individual's id, genome and score, and where it is
        (queue, pending or out), with the best; two engines with equal digests are in one state."""
        h = hashlib.sha256()
        for ident in sorted(self.individuals):
            ind = self.individuals[ident]
            place = "q" if ident in self._queue_pos else "o"
            h.update(f"{ident}:{place}:{ind.score!r}:".encode() + ind.genome.content)
        h.update(repr((self.stats.best_fitness, self.stats.best_individual, self.channel_width)).encode())
        h.update(repr(self.rng.bit_generator.state).encode())
        return h.hexdigest()[:32]

    def queue_scores(self) -> np.ndarray:
        """The queue members' scores at the rank width (a copy, in queue order)."""
        return self._scores[: len(self.queue)].copy()

    def bound_level(self) -> float:
        """The bound sent with new requests: the configured quantile of the queue's exact scores (no
        lower bounds: they would ratchet the level up), once tournaments run; else inf."""
        if not self.cfg.bound or self.stats.tournaments == 0:
            return math.inf
        if self._level is None:
            exact = self._scores[: len(self.queue)][self._exact[: len(self.queue)]]
            if not len(exact):
                self._level = math.inf
            elif self.cfg.bound_quantile >= 1.0:
                self._level = float(exact.max())
            else:
                self._level = float(np.quantile(exact, self.cfg.bound_quantile))
        return self._level

    # -- results -------------------------------------------------------------------------------------
    def _accept(self, req: EvalRequest, profile: ErrorProfile, cached_from: int | None) -> None:
        if cached_from is not None:
            self.stats.cache_hits += 1
        self._emit(Evaluated(req, profile, profile.score(profile.width, self.channel.penalty), cached_from))
        if profile.complete:
            source = req.eval_id if cached_from is None else cached_from
            self._offer_best(req.eval_id, req.individual, req.genome, profile.error, source)
        if req.complete:
            self.stats.reevaluations += 1
            self._completing.discard(req.individual)
            ind = self.individuals.get(req.individual)
            if ind is not None and ind.ident in self._queue_pos:
                # the same simulation as its cut run, so it scores the same at the rank width; it
                # covers every width, which lets the rank width widen if it was the last cut there
                self._queue_remove(ind.ident)
                ind.profile = profile
                ind.source = req.eval_id if cached_from is None else cached_from
                self._queue_add(ind.ident)
            return
        ind = self.individuals[req.individual]  # a request's individual lives until it is evaluated
        ind.profile = profile
        ind.source = req.eval_id if cached_from is None else cached_from
        # from the profile, not its cut: a cached run may have gone further than this request's would
        left = self._would_leave(profile, req.channel_width)
        self.stats.terminated += left
        self.stats.bound_cuts += profile.cut is Cut.BOUND and not left
        self.stats.ended_early += profile.complete and profile.steps < profile.n_steps
        self._queue_add(ind.ident)
        self._learn_operators(ind)
        self._adapt_sigma(ind)
        self._adapt_channel(left)
        if profile.cut is Cut.CHANNEL and self._leads(ind):
            self._confirm(ind)
        while len(self.queue) >= self._capacity and not self.done():
            self._tournament()

    def _leads(self, ind: Individual) -> bool:
        """Whether ``ind`` alone has the queue's lowest score: a tie with a leader is not a new
        leader (on a plateau of equal estimates, confirming every tie cost a tenth of all runs)."""
        if ind.score > self._lowest_score():
            return False
        return int(np.count_nonzero(self._scores[: len(self.queue)] == ind.score)) == 1

    def _would_leave(self, profile: ErrorProfile, width: float) -> bool:
        """Whether a run of this profile's genome under a channel of ``width`` leaves it."""
        if not self.channel.enabled:
            return False
        return bisect.bisect_right(profile.record_d2, width * width) < len(profile.record_d2)

    def _confirm(self, ind: Individual) -> None:
        """Honest best: an estimate that leads the queue is confirmed by a complete run (first in
        line) before it can be reported; it keeps its queue score, the same simulation scored alike."""
        if ind.ident not in self._completing:
            self._completing.add(ind.ident)
            self._request(ind.ident, ind.genome, complete=True, front=True)

    def _offer_best(self, eval_id: int, ident: int, genome: Genome, fitness: float, source: int) -> None:
        if fitness < self.stats.best_fitness:
            st = self.stats
            st.best_fitness, st.best_individual, st.best_genome = fitness, ident, genome
            st.history.append((st.evaluations, fitness))
            self._bests.append(Best(source, ident, genome, fitness))
            cached = None if source == eval_id else source
            self._emit(NewBest(eval_id, ident, genome, fitness, st.evaluations, st.steps, cached))

    # -- the cache -----------------------------------------------------------------------------------
    def _cache_lookup(self, req: EvalRequest) -> tuple[ErrorProfile, int] | None:
        """A cached result that is this request's result: the simulation is deterministic, and a
        profile answers any request whose channel and bound it covers."""
        if not self.cfg.cache_size:
            return None
        hit = self._cache.get(req.genome)
        if hit is None:
            return None
        p = hit[0]
        if req.complete and not p.complete:
            return None
        if not p.covers(req.channel_width) or (p.cut is Cut.BOUND and req.bound > p.bound):
            return None  # this request's run would go further than the cached one did
        self._cache.move_to_end(req.genome)
        return hit

    def _cache_store(self, genome: Genome, profile: ErrorProfile, eval_id: int) -> None:
        if not self.cfg.cache_size:
            return
        old = self._cache.get(genome)
        if old is None or _answers_more(profile, old[0]):
            self._cache[genome] = (profile, eval_id)
        self._cache.move_to_end(genome)
        if len(self._cache) > self.cfg.cache_size:
            self._cache.popitem(last=False)

    # -- the queue, scored at the rank width ---------------------------------------------------------
    def _score(self, ind: Individual) -> float:
        assert ind.profile is not None, "only evaluated individuals are in the queue"
        if not self.channel.enabled:
            return ind.profile.score(math.inf, self.channel.penalty)
        return ind.profile.score(self.rank_width, self.channel.penalty)

    def _lowest_score(self) -> float:
        if self._leader is None:
            self._leader = float(self._scores[: len(self.queue)].min()) if self.queue else math.inf
        return self._leader

    def _queue_add(self, ident: int) -> None:
        ind = self.individuals[ident]
        assert ind.profile is not None
        if ind.profile.cut is Cut.CHANNEL:
            self._cut_at.setdefault(ind.profile.width, set()).add(ident)
            self._sync_rank_width()  # before scoring it: the rank width may have to narrow to it
        pos = len(self.queue)
        self._queue_pos[ident] = pos
        self.queue.append(ident)
        ind.score = self._score(ind)
        self._scores[pos] = ind.score
        self._exact[pos] = ind.profile.cut is not Cut.BOUND
        self._first[pos], self._reach[pos] = _records_span(ind.profile)
        self._level = None
        if self._leader is not None:
            self._leader = min(self._leader, ind.score)

    def _queue_remove(self, ident: int) -> None:
        pos = self._queue_pos.pop(ident)
        if self._scores[pos] == self._leader:
            self._leader = None
        last = self.queue.pop()
        end = len(self.queue)
        if last != ident:
            self.queue[pos] = last
            self._queue_pos[last] = pos
            self._scores[pos] = self._scores[end]
            self._exact[pos] = self._exact[end]
            self._reach[pos] = self._reach[end]
            self._first[pos] = self._first[end]
        self._level = None
        profile = self.individuals[ident].profile
        if profile is not None and profile.cut is Cut.CHANNEL:
            cut_there = self._cut_at[profile.width]
            cut_there.discard(ident)
            if not cut_there:
                del self._cut_at[profile.width]
                self._sync_rank_width()

    def _sync_rank_width(self) -> None:
        """Keep ``rank_width`` the narrowest width a channel-cut queue member ran at (the channel's
        width while none was cut), and every member scored there: each covers it."""
        if not self.channel.enabled:
            return
        width = min(self._cut_at) if self._cut_at else self.channel_width
        if width == self.rank_width:
            return
        # Only members with a record beyond the narrower width score differently (the rest stay inside
        # both channels), and under the hold penalty only those with one between the two widths (a
        # score moves only with its exit record). Rescoring every member was linear in the population.
        n, (narrow, wide) = len(self.queue), sorted((width, self.rank_width))
        moves = self._reach[:n] > narrow * narrow
        if self.channel.penalty is ExitPenalty.HOLD:
            moves &= self._first[:n] <= wide * wide
        self.rank_width = width
        for pos in np.flatnonzero(moves).tolist():
            ind = self.individuals[self.queue[pos]]
            ind.score = self._score(ind)
            self._scores[pos] = ind.score
        self._level = self._leader = None
        if self.queue:  # the scores moved: the leader may be another estimate now
            best = self.individuals[self.queue[int(np.argmin(self._scores[: len(self.queue)]))]]
            if best.profile is not None and best.profile.cut is Cut.CHANNEL and self._leads(best):
                self._confirm(best)

    # -- selection and variation ---------------------------------------------------------------------
    def _random_genome(self) -> Genome:
        n = int(self.rng.integers(self.cfg.init_length_min, self.cfg.init_length_max + 1))
        g = random_genome(self.kind, self.bounds, n, self.rng)
        if self.cfg.init_force != 1.0:
            values = g.values.copy()
            values[:, -1] *= self.cfg.init_force  # the force (instructions) or value (control points)
            g = Genome.from_arrays(self.kind, g.joints, values)
        if self.initial_genes is not None:
            ids, fixed = self.initial_genes
            keep = ~np.isin(g.joints, ids)
            joints = np.concatenate([g.joints[keep], ids])
            g = Genome.from_arrays(self.kind, joints, np.concatenate([g.values[keep], fixed]))
        return g

    def _spawn(
        self,
        genome: Genome,
        parents: tuple[int, ...] = (),
        ops: tuple[str, ...] = (),
        parent_score: float = math.inf,
        sigma: float = 0.0,
    ) -> int:
        ident = self._next_individual
        self._next_individual += 1
        self.individuals[ident] = Individual(ident, genome, parents, ops, parent_score, sigma=sigma)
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

    def _ranked_picks(self) -> list[int]:
        """``tournament_size`` distinct queue members, best first (ties broken by id, so the order
        never depends on dict or queue layout)."""
        picks = [self.queue[i] for i in self._distinct_picks(len(self.queue), self.cfg.tournament_size)]
        return sorted(picks, key=lambda i: (self.individuals[i].score, i))

    def _tournament(self) -> None:
        ranked = self._ranked_picks()
        mother, father = self.individuals[ranked[0]], self.individuals[ranked[1]]
        self.stats.bound_cut_parents += sum(
            p.profile is not None and p.profile.cut is Cut.BOUND for p in (mother, father)
        )
        worst = (ranked[-1], ranked[-2])
        for ident in worst:
            self._queue_remove(ident)
            del self.individuals[ident]
            self._completing.discard(ident)
        sigmas = (self._inherit(mother), self._inherit(father))
        (a, b), (ops_a, ops_b) = self._vary(mother.genome, father.genome, sigmas)
        score = min(mother.score, father.score)
        parents = (mother.ident, father.ident)
        parents_a: tuple[int, ...] = parents
        parents_b: tuple[int, ...] = parents
        if self._immigrants:  # varied all the same: the random stream does not depend on migration
            a, ops_a, parents_a = self._immigrants.popleft(), (), ()
            self.stats.immigrants += 1
        if self._immigrants:
            b, ops_b, parents_b = self._immigrants.popleft(), (), ()
            self.stats.immigrants += 1
        ca = self._spawn(a, parents_a, ops_a, score, sigmas[0] if parents_a else 0.0)
        cb = self._spawn(b, parents_b, ops_b, score, sigmas[1] if parents_b else 0.0)
        self.stats.tournaments += 1
        self._emit(TournamentDone(self.stats.tournaments, tuple(ranked), parents, worst, (ca, cb)))

    def _replace_lost(self, lost: int) -> None:
        """A new individual for a lost one: a tournament's offspring (nobody is culled: the lost one
        already left), or a random genome while the queue is too small for a tournament."""
        self.stats.replaced += 1
        if len(self.queue) >= self.cfg.tournament_size:
            ranked = self._ranked_picks()
            mother, father = self.individuals[ranked[0]], self.individuals[ranked[1]]
            sigmas = (self._inherit(mother), self._inherit(father))
            (child, _), (ops, _) = self._vary(mother.genome, father.genome, sigmas)
            parents: tuple[int, ...] = (mother.ident, father.ident)
            new = self._spawn(child, parents, ops, min(mother.score, father.score), sigmas[0])
        else:
            parents = ()
            new = self._spawn(self._random_genome())
        self._emit(LostReplaced(lost, new, parents))

    def _distinct_picks(self, n: int, k: int) -> list[int]:
        """k distinct uniform indices below n. Rejection sampling: Generator.choice without replacement
        permutes all n, 20 us for a 480-entry queue; for k << n this is a few draws."""
        picks: list[int] = []
        while len(picks) < k:
            for i in self.rng.integers(0, n, size=k).tolist():
                if i not in picks and len(picks) < k:
                    picks.append(i)
        return picks

    def _inherit(self, parent: Individual) -> float:
        """An offspring's own step under self-adaptation: its parent's, times exp(0.3 N(0, 1)) (the
        log-normal rule of evolution strategies; selection keeps the steps whose offspring do well).
        Otherwise 0: the engine's step. Draws from the stream only when self-adapting, so Table 1's
        runs stay what they were."""
        if self.cfg.sigma_adaptation != "self":
            return 0.0
        own = parent.sigma or self.cfg.mutation_sigma
        top = 1.0 if self.cfg.mutation_scale == "range" else math.inf
        return min(top, max(1e-6, own * math.exp(SELF_ADAPTATION_TAU * float(self.rng.normal()))))

    def _vary(
        self, a: Genome, b: Genome, sigmas: tuple[float, float] = (0.0, 0.0)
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
        for child, ops, sigma in ((a, ops_a, sigmas[0]), (b, ops_b, sigmas[1])):
            if rng.random() < rates["micro_mutation"]:
                step = sigma or self.sigma
                child = micro_mutation(child, r, rng, step, self.cfg.mutation_scale == "range")
                ops.append("micro_mutation")
            if rng.random() < rates["macro_mutation"]:
                child = macro_mutation(child, r, rng, self.cfg.insertion == "split", self.cfg.init_force)
                ops.append("macro_mutation")
            children.append(child)
        return (children[0], children[1]), (tuple(ops_a), tuple(ops_b))

    # -- adaptation ----------------------------------------------------------------------------------
    def _learn_operators(self, ind: Individual) -> None:
        if not self.cfg.adaptive_rates or not ind.operators:
            return
        # against the parents' scores now, at the same rank width, where they are still in the queue
        now = [self.individuals[p].score for p in ind.parents if p in self._queue_pos]
        success = 1.0 if ind.score < min(now, default=ind.parent_score) else 0.0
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
        if self.stats.results % 100 == 0:
            self._emit(RatesAdapted(dict(self.rates)))

    def mutation_step(self) -> float:
        """Micro-mutation's step now: the engine's, or under self-adaptation the median of the queue's."""
        if self.cfg.sigma_adaptation == "self" and self.queue:
            own = [self.individuals[i].sigma or self.cfg.mutation_sigma for i in self.queue]
            return float(np.median(own))
        return self.sigma

    def _adapt_sigma(self, ind: Individual) -> None:
        """Rechenberg's 1/5 rule on micro-mutation: of the last ``sigma_window`` offspring it made,
        more than a fifth better than their better parent means the steps are too short (grow them by
        1/0.82), fewer means too long (shrink by 0.82). Success is judged as for the adaptive rates:
        against the parents' scores now, at the rank width. Only the step of new variation changes;
        no score does."""
        if self.cfg.sigma_adaptation != "one_fifth" or "micro_mutation" not in ind.operators:
            return
        now = [self.individuals[p].score for p in ind.parents if p in self._queue_pos]
        self._sigma_trials += 1
        self._sigma_successes += ind.score < min(now, default=ind.parent_score)
        if self._sigma_trials < self.cfg.sigma_window:
            return
        rate = self._sigma_successes / self._sigma_trials
        self._sigma_trials = self._sigma_successes = 0
        top = 1.0 if self.cfg.mutation_scale == "range" else math.inf  # a step of the whole range at most
        self.sigma = min(top, max(1e-6, self.sigma / 0.82 if rate > 0.2 else self.sigma * 0.82))
        self._emit(SigmaAdapted(self.sigma, rate))

    def _adapt_channel(self, left_channel: bool) -> None:
        if not self.cfg.adaptive_channel or not self.channel.enabled:
            return
        self._window.append(left_channel)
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
        self._sync_rank_width()
        if self.channel_width > self.rank_width * (1 + step) ** 2 * (
            1 - 1e-9
        ):  # two steps, give or take rounding
            self._refresh_narrowest()
        self._emit(ChannelAdapted(self.channel_width, fraction))

    def _refresh_narrowest(self) -> None:
        """The rank width cannot pass the width of the narrowest channel-cut member, and a good one
        lives long; once the channel has widened two steps past it, each member cut at the rank width
        gets one complete run (its profile then covers every width), so the rank width can follow.
        Those members are kept by width: a scan of the whole queue made this the engine's largest cost
        per result at population 10,000. They go out in queue order, as the scan sent them."""
        pinning = sorted(self._cut_at.get(self.rank_width, ()), key=self._queue_pos.__getitem__)
        for ident in pinning:
            ind = self.individuals[ident]
            if ident not in self._completing:
                self._completing.add(ident)
                self.stats.refreshes += 1
                self._request(ident, ind.genome, complete=True)
