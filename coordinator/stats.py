"""What the coordinator counts (dispatch, workers, verification, islands), and its summary of a run.
The counters go into every checkpoint (coordinator/checkpoint.py) and into the record's summary."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from coordinator.optimizer import AskTell


@dataclass
class CoordinatorStats:
    started: float = 0.0
    dispatched: int = 0
    redispatched: int = 0
    duplicates: int = 0
    unknown_results: int = 0
    rejected: int = 0  # tasks a worker refused (their genome failed its validation)
    bad_messages: int = 0
    queries: int = 0  # work requests answered or held
    migrants_out: int = 0  # genomes this island sent to others (docs/algorithm.md, "Islands")
    migrants_in: int = 0  # genomes it took from others
    migrants_dropped: int = 0  # genomes that came faster than the migration interval lets an island send
    forged: int = 0  # results for an outstanding evaluation without the token its dispatch carried
    impostors: int = 0  # hellos whose member id is not made from the public key they carry
    # sessions (farm/auth.py)
    sessions: int = 0  # handshakes completed
    unauthenticated: int = 0  # messages without a session, or that did not open with theirs (dropped)
    hellos_dropped: int = 0  # handshakes past the rate a coordinator takes (a flood)
    quarantines: int = 0  # workers sent to quarantine (coordinator/quota.py), counted each time
    # verification (coordinator/verify.py)
    checks: int = 0  # results held until another worker evaluated them again
    verified: int = 0  # of those, agreed
    unverified: int = 0  # accepted unchecked: no other worker came in time
    trusted: int = 0  # results that would have been checked, of the coordinator's own local workers
    failed_checks: int = 0  # no two answers agreed: evaluated afresh
    late_checks: int = 0  # of the checks, of bests accepted unverified, once a checker came
    audits: int = 0  # of the checks, sampled results of a generational optimiser checked after use
    convictions: int = 0  # answers proved wrong on the platform of an agreeing worker
    platform_differences: int = 0  # disagreements between platforms: dropped, not punished
    lost_workers: int = 0
    deadline_misses: int = 0
    workers_seen: set[str] = field(default_factory=set)
    workers_alive: set[str] = field(default_factory=set)
    workers_unable: set[str] = field(default_factory=set)  # refused the task's engine: no checkers
    per_worker: Counter[str] = field(default_factory=Counter)  # accepted results by worker
    eval_wall: float = 0.0  # running mean of the workers' evaluation time, seconds

    def __setstate__(self, state: dict[str, object]) -> None:
        """A checkpoint of a build that counted less: the counters it did not have start at zero."""
        self.__dict__.update(CoordinatorStats().__dict__)
        self.__dict__.update(state)


@dataclass(frozen=True)
class CoordinatorSummary:
    run: str
    evaluations: int
    tournaments: int
    best_fitness: float
    wall_time: float
    stats: CoordinatorStats
    engine: AskTell
