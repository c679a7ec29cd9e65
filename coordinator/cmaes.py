"""A modern baseline behind the engine's seam: CMA-ES over fixed-time B-spline force curves.

Each joint's force curve is a B-spline (farm/forces.py) through ``control_points`` values at evenly
spaced fixed times, plus the paper's fixed zeros at 0 and t_end; CMA-ES (the ``cma`` package) searches
those values, each scaled to its joint's max force and bounded to it. A candidate travels to the
workers as a spline genome, so workers cannot tell which optimiser asked. Evaluations are complete
(the config refuses a channel with this optimiser and never bounds it): CMA-ES ranks a generation by fitness.

The farm is asynchronous and CMA-ES is generational: a generation's candidates are handed out as
they are asked for, and the next generation is sampled once all of them are told. A lost candidate
is replaced by a fresh sample of the same distribution.
"""

from __future__ import annotations

import hashlib
import math
import sys
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from coordinator.events import (
    Abandoned,
    Asked,
    Best,
    EvalRequest,
    Evaluated,
    Event,
    EventSource,
    NewBest,
    Retracted,
    Stats,
    Told,
    budget_spent,
    retract_best,
)
from coordinator.leancma import LeanCma
from farm.config import CmaesConfig, EngineConfig
from farm.genome import GeneBounds, Genome, GenomeKind
from farm.task import ChannelSpec
from farm.termination import Cut, ErrorProfile

LOWEST_KEPT = 256
MAXSTD_BOUNDRANGE = 1 / 3  # cma's default: a coordinate's std at most a third of its bounds' range


class IntoBounds:
    """cma's bound handling (BoundTransform: its linear-quadratic box transformation, a candidate's
    genotype into the bounds) done for a whole generation at once. cma applies it candidate by
    candidate in Python, most of its ask (benchmarks/tailshare.py part 5: ask and tell of a
    generation of 52, 1.05-1.08 ms this way against 1.83-1.93 ms). These are the same elementwise
    operations in the same order on a (candidates, genes) array, so the phenotypes are the same to
    the bit (tests/test_cmaes.py against cma's own)."""

    def __init__(self, cma: Any, n: int, lower: float, upper: float) -> None:
        tf = cma.transformations.BoxConstraintsLinQuadTransformation([[lower, upper]])
        tf.initialize(n)
        constants = (tf._lb, tf._ub, tf._al, tf._au)  # its bounds and margins, as it computes them
        self.lb, self.ub, self.al, self.au = (np.asarray(a, dtype=float) for a in constants)

    def __call__(self, genotypes: np.ndarray) -> np.ndarray:
        y = np.array(genotypes, dtype=float, copy=True)
        lb, ub, al, au = (np.broadcast_to(a, y.shape) for a in (self.lb, self.ub, self.al, self.au))
        idx = (y < lb - 2 * al - (ub - lb) / 2.0) | (y > ub + 2 * au + (ub - lb) / 2.0)
        if idx.any():  # far out: shifted by whole periods into the invertible domain
            r = 2 * (ub[idx] - lb[idx] + al[idx] + au[idx])
            start = lb[idx] - 2 * al[idx] - (ub[idx] - lb[idx]) / 2.0
            y[idx] -= r * ((y[idx] - start) // r)
        idx = y > ub + au
        if idx.any():
            y[idx] -= 2 * (y[idx] - ub[idx] - au[idx])
        idx = y < lb - al
        if idx.any():
            y[idx] += 2 * (lb[idx] - al[idx] - y[idx])
        idx = y < lb + al
        if idx.any():
            y[idx] = lb[idx] + (y[idx] - (lb[idx] - al[idx])) ** 2 / 4 / al[idx]
        idx = y > ub - au
        if idx.any():
            y[idx] = ub[idx] - (y[idx] - (ub[idx] + au[idx])) ** 2 / 4 / au[idx]
        return y


def _import_cma() -> Any:
    """The cma package without matplotlib: its import pulls in pyplot for plots we never draw, a
    second of CPU (1.2 s against 0.1 s) in every CMA-ES coordinator, the demo's among them. Its
    fallback, taken when pyplot cannot be imported, is to go without."""
    if "cma" in sys.modules or "matplotlib" in sys.modules:
        import cma

        return cma
    sys.modules["matplotlib"] = None  # type: ignore[assignment]  # an import of it fails
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Could not import matplotlib.pyplot": as meant
            import cma
    finally:
        del sys.modules["matplotlib"]  # a later import (farm report) loads it as ever
    return cma


class CmaEs(EventSource):
    """The same ask/tell contract as :class:`coordinator.engine.Engine` (docs/algorithm.md)."""

    def __init__(
        self,
        cfg: CmaesConfig,
        limits: EngineConfig,
        bounds: GeneBounds,
        channel: ChannelSpec,
        seed: int,
    ) -> None:
        cma = _import_cma()
        self.cfg = cfg
        self.limits = limits  # the run's budget (max_evaluations, max_wall_time, ...), as for the GP
        self.bounds = bounds
        self.channel_width = channel.width
        self.rank_width = math.inf
        self.rates: dict[str, float] = {}
        self.stats = Stats()
        self._bests: list[Best] = []  # every best in turn, the latest last
        self._lowest: list[Best] = []  # the lowest results told (at most 2 x LOWEST_KEPT)
        k = cfg.control_points
        self._times = np.linspace(0.0, bounds.t_end, k + 2)[1:-1]
        self._joints = np.repeat(np.arange(bounds.n_joints), k)
        self._scale = np.repeat(np.asarray(bounds.max_force, dtype=float), k)
        self._fixed_columns: tuple[np.ndarray, np.ndarray] | None = None  # genome(): joints, times
        # its own generator: cma's "seed" option reseeds numpy's global one, shared by everything
        self._random = np.random.RandomState(seed % (2**32))
        # bounded to [-1, 1] as cma's "bounds" option would (its step-size cap, its transformation),
        # the transformation applied here to a whole generation at once (IntoBounds)
        n = len(self._scale)
        # cma's update, without cma's bookkeeping: the same numbers in a third of the time, the turn
        # at a generation's end where every worker waits (coordinator/leancma.py). A checkpoint of
        # the builds before holds cma's own object, and goes on with it.
        self.es: Any = LeanCma(self.new_cma())
        self._into_bounds: IntoBounds | None = IntoBounds(cma, n, -1.0, 1.0)
        self._listeners: list[Callable[[Event], None]] = []
        self._next_eval = 0
        self._generation: dict[int, np.ndarray] = {}  # eval id -> candidate of the current generation
        self._genotypes: dict[int, np.ndarray] = {}  # eval id -> its genotype, as cma asked it (tell)
        self._told: dict[int, float] = {}
        self._pending: list[int] = []  # of the current generation, not asked yet
        self._outstanding: dict[int, EvalRequest] = {}
        self._requests: dict[int, EvalRequest] = {}
        self._losses_in_a_row = 0
        self._last_fitness: list[float] = []

    def new_cma(self) -> Any:
        """cma itself, as this CmaEs starts it (nothing asked yet), on this CmaEs's random numbers."""
        cma = _import_cma()
        n = len(self._scale)
        options: dict[str, object] = {
            "randn": self._random.randn,
            "maxstd": np.full(n, 2.0 * MAXSTD_BOUNDRANGE),
            "verbose": -9,
        }
        if self.cfg.popsize:
            options["popsize"] = self.cfg.popsize
        es = cma.CMAEvolutionStrategy(np.zeros(n), self.cfg.sigma0, options)
        # cma files every candidate it hands out under its bytes, to find its genotype when it is
        # told: a third of its ask and tell. We keep the genotypes ourselves and tell them back
        # with check_points=False, which takes them as they are: what cma's lookup would have found
        # (and, asked without bounds, its genotype is the candidate itself).
        es.sent_solutions = cma.evolution_strategy.get_CMASolutionDict(False)()
        return es

    # -- the seam ------------------------------------------------------------------------------------
    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        if "_bests" not in self.__dict__:  # a checkpoint of a build that could not take a best back
            st = self.stats
            self._bests = (
                [Best(-1, -1, st.best_genome, st.best_fitness)] if st.best_genome is not None else []
            )
        self.__dict__.setdefault("_lowest", list(self._bests))
        if "_genotypes" not in self.__dict__:  # a checkpoint of a build whose cma bounded its asks itself
            self._into_bounds = None
            self._genotypes = dict(self._generation)

    def genome(self, x: np.ndarray) -> Genome:
        """A candidate as the spline genome the workers simulate."""
        return self._genomes(x[np.newaxis])[0]

    def _genomes(self, xs: np.ndarray) -> list[Genome]:
        """Candidates (rows) as spline genomes. Their joints and times are the same for every
        candidate: made once (a checkpoint of a build before this makes them here), shared by all
        (read-only); each one's values are its row of one read-only array, made in one step."""
        fixed = self.__dict__.get("_fixed_columns")
        if fixed is None:
            joints = self._joints.astype(np.int64)
            joints.flags.writeable = False
            fixed = self._fixed_columns = (joints, np.tile(self._times, self.bounds.n_joints))
        joints, times = fixed
        values = np.empty((len(xs), len(times), 2))
        values[:, :, 0] = times
        np.multiply(xs, self._scale, out=values[:, :, 1])
        values.flags.writeable = False
        return [Genome(GenomeKind.SPLINE, joints, v) for v in values]

    def _sample(self, n: int | None = None) -> None:
        """A generation (``n`` None) or ``n`` fresh candidates, asked of cma and bounded."""
        genotypes = self.es.ask(n)
        asked = np.asarray(genotypes)
        xs = np.clip(self._into_bounds(asked) if self._into_bounds is not None else asked, -1.0, 1.0)
        for geno, x, genome in zip(genotypes, xs, self._genomes(xs), strict=True):
            eval_id = self._next_eval
            self._next_eval += 1
            self._generation[eval_id] = x
            self._genotypes[eval_id] = geno
            self._requests[eval_id] = EvalRequest(
                eval_id, eval_id, genome, self.channel_width, False, eval_id, math.inf
            )
            self._pending.append(eval_id)

    def ask(self, n: int = 1) -> list[EvalRequest]:
        out: list[EvalRequest] = []
        if not self.done():  # once an ask: handing out candidates spends no budget
            if not self._generation:
                self._sample()
            take = self._pending[:n]
            del self._pending[:n]
            for eval_id in take:
                req = self._requests[eval_id]
                self._outstanding[req.eval_id] = req
                out.append(req)
        self._emit(Asked(n, tuple(r.eval_id for r in out)))
        return out

    def tell(self, eval_id: int, profile: ErrorProfile) -> Told:
        req = self._outstanding.pop(eval_id, None)
        if req is None:
            if 0 <= eval_id < self._next_eval and eval_id not in self._pending:
                self.stats.duplicates += 1
                return Told.DUPLICATE
            self.stats.unknown += 1
            return Told.UNKNOWN
        self._losses_in_a_row = 0
        st = self.stats
        st.evaluations += 1
        st.steps += profile.steps
        # complete by construction (no channel, no bound): the error is the fitness
        fitness = profile.error if profile.cut is Cut.COMPLETE else math.inf
        self._emit(Evaluated(req, profile, fitness))
        if fitness < st.best_fitness:
            st.best_fitness, st.best_individual, st.best_genome = fitness, eval_id, req.genome
            st.history.append((st.evaluations, fitness))
            self._bests.append(Best(eval_id, eval_id, req.genome, fitness))
            self._emit(NewBest(eval_id, eval_id, req.genome, fitness, st.evaluations, st.steps))
        if fitness < math.inf:  # the lowest results told: where the best goes if a better one was false
            self._lowest.append(Best(eval_id, eval_id, req.genome, fitness))
            if len(self._lowest) > 2 * LOWEST_KEPT:
                self._lowest = sorted(self._lowest, key=lambda b: b.fitness)[:LOWEST_KEPT]
        self._told[eval_id] = fitness
        self._requests.pop(eval_id, None)
        if len(self._told) == len(self._generation):
            ids = sorted(self._generation)
            told = [self._genotypes[i] for i in ids], [self._told[i] for i in ids]
            if self._into_bounds is None:  # a checkpoint of a build whose cma bounded its asks itself
                self.es.tell(*told)
            else:
                self.es.tell(*told, check_points=False)
            self._last_fitness = [self._told[i] for i in ids]
            self._generation.clear()
            self._genotypes.clear()
            self._told.clear()
            st.tournaments += 1  # a generation, the unit a budget of tournaments counts
        return Told.ACCEPTED

    def outstanding(self) -> list[EvalRequest]:
        return list(self._outstanding.values())

    def retract(self, eval_id: int) -> int:
        """A told result proved false: CMA-ES has folded its generation into the distribution, so
        nothing can be taken back but the best it may have been; it is counted and recorded (bests
        and sampled results are checked before they are told, coordinator/verify.py)."""
        self.stats.retracted += 1
        best = retract_best(self.stats, self._bests, eval_id, self._lowest)
        self._lowest = [b for b in self._lowest if b.eval_id != eval_id]
        self._emit(Retracted(eval_id, (), best, None if best is None else best.fitness))
        return 0

    def retract_many(self, eval_ids: Iterable[int]) -> int:
        for eval_id in dict.fromkeys(eval_ids):
            self.retract(eval_id)
        return 0

    def best_result(self) -> int | None:
        """The eval id whose result is the run's best, or None."""
        return self._bests[-1].eval_id if self._bests and self._bests[-1].fitness < math.inf else None

    def sources_in_use(self) -> set[int]:
        """The told results it still uses: its bests and the lowest results a retracted best would
        give way to (its generations are folded in)."""
        return {b.eval_id for b in self._bests} | {b.eval_id for b in self._lowest}

    def abandon(self, eval_id: int) -> bool:
        if self._outstanding.pop(eval_id, None) is None:
            return False
        self._emit(Abandoned(eval_id))
        st = self.stats
        st.lost += 1
        self._losses_in_a_row += 1
        if self._losses_in_a_row >= self.limits.stall_limit and st.stalled is None:
            st.stalled = (
                f"the last {self._losses_in_a_row} evaluations were all lost or refused, none came back"
            )
        self._generation.pop(eval_id, None)
        self._genotypes.pop(eval_id, None)
        self._requests.pop(eval_id, None)
        self._sample(1)  # a fresh sample in its place
        st.replaced += 1
        return True

    def done(self, elapsed: float | None = None) -> bool:
        return budget_spent(self.limits, self.stats, elapsed)

    @property
    def in_flight(self) -> int:
        return len(self._outstanding)

    @property
    def in_flight_capacity(self) -> int:
        return int(self.es.popsize)  # a generation; the next is sampled once all of it is told

    @property
    def generation_left(self) -> int | None:
        if self.done():
            return 0
        return len(self._pending) if self._generation else int(self.es.popsize)  # ask() samples one

    def request(self, eval_id: int) -> EvalRequest | None:
        return self._outstanding.get(eval_id)

    def queue_scores(self) -> np.ndarray:
        """The fitness of the last whole generation (CMA-ES has no result queue)."""
        return np.array(self._last_fitness)

    def bound_level(self) -> float:
        return math.inf

    def genome_lengths(self) -> list[int]:
        return [len(self._scale)] * len(self._generation)

    def queue_makeup(self) -> tuple[float, float]:
        return 0.0, float(self.stats.steps / max(1, self.stats.evaluations))

    def digest(self) -> str:
        """A hash of the search state: the distribution (mean, step size, covariance, evolution paths,
        iteration), the current generation's candidates, the random state and the best."""
        h = hashlib.sha256()
        # cma keeps the step-size path on its sigma adaptation object, not on the strategy.
        sigma_path = getattr(self.es, "ps", None)  # LeanCma's; cma's own is on its sigma adaptation
        if sigma_path is None:
            sigma_path = getattr(self.es.adapt_sigma, "ps", None)
        for part in (self.es.mean, self.es.C, self.es.pc, sigma_path if sigma_path is not None else []):
            h.update(np.asarray(part, dtype=float).tobytes())
        for eval_id in sorted(self._generation):
            h.update(f"{eval_id}:".encode() + self._generation[eval_id].tobytes())
        random = self._random.get_state(legacy=False)
        h.update(np.asarray(random["state"]["key"]).tobytes())
        h.update(repr((random["state"]["pos"], random["has_gauss"], random["gauss"])).encode())
        h.update(
            repr(
                (float(self.es.sigma), self.es.countiter, self.stats.best_fitness, self.stats.best_individual)
            ).encode()
        )
        return h.hexdigest()[:32]
