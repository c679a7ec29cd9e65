"""The seam between the farm and an optimiser: one ask/tell contract, two implementations.

The coordinator, the in-process runner, the recorder and the panel use only what :class:`AskTell`
declares, so the seed paper's GP (:class:`coordinator.engine.Engine`) and the CMA-ES baseline
(:class:`coordinator.cmaes.CmaEs`) run through the same farm, and workers cannot tell them apart.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Protocol

import numpy as np

from coordinator.engine import Engine
from coordinator.events import EvalRequest, Event, Stats, Told
from farm.config import FarmConfig, Optimizer
from farm.gait import initial_offset_genes
from farm.task import WalkTask
from farm.termination import ErrorProfile


class AskTell(Protocol):
    stats: Stats
    channel_width: float  # in force for new requests
    rank_width: float  # the width scores are compared at (inf: complete evaluations)
    rates: dict[str, float]  # operator rates (empty without operators)

    def subscribe(self, listener: Callable[[Event], None]) -> None: ...

    def ask(self, n: int = 1) -> list[EvalRequest]:
        """Up to ``n`` new requests, each with its own eval id (fewer, or none, while waiting)."""
        ...

    def tell(self, eval_id: int, profile: ErrorProfile) -> Told:
        """The result of an asked request, in any order; a second one for an id is refused."""
        ...

    def abandon(self, eval_id: int) -> bool:
        """Give an asked request up for good (lost)."""
        ...

    def outstanding(self) -> list[EvalRequest]:
        """The asked requests still waiting for their result."""
        ...

    def retract(self, eval_id: int) -> int:
        """Take back a told result proved false; how many compared members it still scored."""
        ...

    def retract_many(self, eval_ids: Iterable[int]) -> int:
        """:meth:`retract` of each in turn."""
        ...

    def best_result(self) -> int | None:
        """The eval id whose result is the run's best, or None."""
        ...

    def sources_in_use(self) -> set[int]:
        """The eval ids of the told results it still uses (cached, compared, bests)."""
        ...

    def done(self, elapsed: float | None = None) -> bool: ...

    def request(self, eval_id: int) -> EvalRequest | None:
        """The asked request ``eval_id`` while it waits for its result."""
        ...

    @property
    def in_flight(self) -> int: ...

    @property
    def in_flight_capacity(self) -> int:
        """The requests it can have out at once: what the workers' batches share (the GP's population
        less its queue; a CMA-ES generation)."""
        ...

    @property
    def generation_left(self) -> int | None:
        """What is left to ask of the current generation, for an optimiser that samples the next only
        once all of it is told (CMA-ES), or None (the GP, steady state): the coordinator shares a
        generation out so that the workers end it together (coordinator/tailshare.py)."""
        ...

    def queue_scores(self) -> np.ndarray:
        """The scores selection compares now (for displays and the record)."""
        ...

    def bound_level(self) -> float: ...

    def genome_lengths(self) -> list[int]: ...

    def queue_makeup(self) -> tuple[float, float]:
        """(share of the compared members whose run was cut, mean steps of their runs)."""
        ...

    def digest(self) -> str:
        """A hash of the optimiser's state: equal digests, equal states (``farm rerun`` checks it)."""
        ...


def make_optimizer(cfg: FarmConfig) -> AskTell:
    """The optimiser ``[run] optimizer`` names, seeded from ``[run] seed``."""
    if cfg.run.optimizer is Optimizer.CMAES:
        from coordinator.cmaes import CmaEs  # here: importing cma takes 0.6 s, which a GP run need not pay

        return CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, cfg.run.seed)
    initial = None
    if isinstance(cfg.task, WalkTask):
        initial = initial_offset_genes(cfg.task, cfg.engine.init_gait)
    return Engine(cfg.engine, cfg.run.genome, cfg.task.bounds, cfg.task.channel, cfg.run.seed, initial)
