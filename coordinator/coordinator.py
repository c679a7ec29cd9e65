"""The coordinator side of the farm: the engine driven by workers over Zenoh (seed paper, section 4).

Zenoh callbacks only enqueue; one thread (the caller of :meth:`Coordinator.run`) owns the engine and
does everything else: it answers work queries, keeps idle workers' queries waiting (long poll) until
work appears, re-dispatches the evaluations of workers that left or missed their deadline, and keeps
the first result of every evaluation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hmac
import logging
import math
import queue
import secrets
import statistics
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from coordinator.checkpoint import Checkpoint, CheckpointError, take
from coordinator.events import EvalRequest, Told
from coordinator.optimizer import AskTell, make_optimizer
from coordinator.quota import Standing, WorkerQuota
from coordinator.stats import CoordinatorStats, CoordinatorSummary
from coordinator.verify import Answer, Check, Judgement, Outcome, Verifier
from farm.bus import Keys, island_base, island_run_id, owns
from farm.config import FarmConfig
from farm.ratelimit import RateLimitedLog
from farm.termination import ProfileError, check_answers
from farm.wire import (
    MAX_BATCH_HINT,
    TOKEN_BYTES,
    WireError,
    WireResult,
    WireTask,
    WorkReply,
    decode_migrants,
    decode_work_request,
    encode_error,
    encode_migrants,
    encode_task_reply,
    encode_work_reply,
    trajectory_problem,
)

log = logging.getLogger("farm.coordinator")
LATE = "late"  # a check's reason: a best accepted unverified, checked once another worker is there
CHECK_DEADLINES = 3  # deadlines a held result waits for its checkers before it is settled without them
TELLERS_PRUNE = 10_000  # results told between two prunings of who told what
MAX_UNVERIFIED_BESTS = 1000  # bests accepted unverified that are remembered for a late check


def _bare(a: Answer) -> Answer:
    """An answer without its wire result (its trajectory may be large): what a late check keeps."""
    return dataclasses.replace(a, payload=None)


@dataclass
class UnverifiedBest:
    """A best accepted with nobody else there to check it, kept for a late check."""

    answer: Answer
    request: EvalRequest
    answers: list[Answer] = field(default_factory=list)  # its own, then checkers' that did not decide

    def __post_init__(self) -> None:
        self.answers = self.answers or [self.answer]


@dataclass
class Dispatch:
    eval_id: int
    attempt: int
    worker: str
    sent: float
    expired: bool = False  # already put back for re-dispatch


@dataclass
class HeldQuery:
    query: zenoh.Query
    worker: str
    want: int
    until: float


class Coordinator:
    def __init__(
        self,
        cfg: FarmConfig,
        session: zenoh.Session,
        run_id: str,
        clock: Callable[[], float] = time.monotonic,
        resume: Checkpoint | None = None,
        island: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.island = island  # its index in a run of several islands; its run id is island_run_id(base, i)
        self.session = session
        self.run_id = run_id
        self.keys = Keys(cfg.farm.prefix)
        self.clock = clock
        self.engine: AskTell = make_optimizer(cfg)
        self.task_dict = cfg.task.to_dict()
        self.task_hash = cfg.task.content_hash()
        self.stats = CoordinatorStats()
        self.bad = RateLimitedLog(log)
        self._events: queue.SimpleQueue[tuple[str, object]] = queue.SimpleQueue()
        self._inflight: dict[int, Dispatch] = {}
        self._attempts: Counter[int] = Counter()
        # every dispatch of an outstanding evaluation: attempt -> (worker, token). Older attempts stay
        # valid, so a slow worker's late answer still counts once its task was sent elsewhere too.
        self._issued: dict[int, dict[int, tuple[str, bytes]]] = {}
        self._redispatch: deque[int] = deque()
        self._held: deque[HeldQuery] = deque()
        # the engine keeps at most population - queue in flight; newcomers share half of that
        in_flight_cap = max(1, cfg.engine.population - cfg.engine.queue_capacity)
        self.quota = WorkerQuota(cfg.farm.min_deadline, newcomer_pool=max(16, in_flight_cap // 2))
        farm = cfg.farm
        self.verifier = Verifier(
            farm.verify_fraction, farm.verify_bests, farm.verify_tolerance, seed=cfg.run.seed ^ 0x5E_11F1
        )
        self._checks: dict[int, Check] = {}  # held results, by eval id, until another worker agrees
        self._check_queue: deque[int] = deque()  # checks waiting for a checker
        self._check_dispatches: Counter[int] = Counter()  # not attempts: they do not use up max_attempts
        # bests accepted unverified (nobody else could check them), by eval id, with their requests:
        # the run's best among them is checked late once another worker is there, taken back if a lie
        self._unverified: dict[int, UnverifiedBest] = {}
        self._late_requests: dict[int, EvalRequest] = {}  # late checks' requests (no longer outstanding)
        # who told each result the engine may still use: a convicted worker's are taken back. Pruned to
        # what the engine uses (its cache, queue and bests) every TELLERS_PRUNE results
        self._tellers: dict[int, str] = {}
        self._tellers_pruned_at = 0
        self._declared: list[object] = []
        self._listeners: list[Callable[[str, object], None]] = []
        self.want_trajectories = False  # ask workers to send trajectories back (a recorder listens)
        self.publish_trajectories = False  # ... straight to a recorder process, with a digest to us
        # new work goes out only while this says so (a recorder process that keeps up: back-pressure)
        self.dispatch_gate: Callable[[], bool] | None = None
        # Many workers with slow evaluations each ask once per evaluation; past [farm] query_rate results
        # a second they are asked to take tasks in batches, so that queries cost less per evaluation
        self.batch = 1
        self._rate_mark = (0.0, 0)  # (time, results told) at the last estimate
        self._next_migration = cfg.islands.migration_interval
        self._closing = False
        self._elapsed_before = 0.0  # run time of the segments before this one (a resumed run)
        if resume is not None:
            self._resume(resume)

    # -- checkpoints (coordinator/checkpoint.py) ------------------------------------------------------
    def checkpoint(self, recorder: dict[str, int]) -> bytes:
        """The whole state, as of now: the optimiser and the counters. What is in flight is not
        kept: a resumed run dispatches every outstanding evaluation again."""
        farm = {"stats": self.stats}
        return take(self.run_id, self.cfg, self.engine, self.elapsed(), recorder, farm)

    def _resume(self, cp: Checkpoint) -> None:
        self.engine = cp.engine
        stats = cp.farm["stats"]
        if not isinstance(stats, CoordinatorStats):
            raise CheckpointError(f"the checkpoint's farm statistics are a {type(stats).__name__}")
        stats.workers_alive = set()  # they announce themselves again
        self.stats = stats
        self._elapsed_before = cp.elapsed
        for req in sorted(self.engine.outstanding(), key=lambda r: r.eval_id):
            self._redispatch.append(req.eval_id)  # in flight at the checkpoint: dispatched again
        log.info(
            "resumed run %s at %.1f s: %d evaluations done, %d to dispatch again",
            cp.run_id,
            cp.elapsed,
            self.engine.stats.evaluations,
            len(self._redispatch),
        )

    def elapsed(self) -> float:
        """Run time so far, across every segment of a resumed run."""
        return self.clock() - self.stats.started if self.stats.started else self._elapsed_before

    def subscribe(self, listener: Callable[[str, object], None]) -> None:
        """``listener(kind, payload)`` for farm events: dispatched, result, redispatched, worker."""
        self._listeners.append(listener)

    def call_guarded(self, fn: Callable[[Coordinator], None], what: str) -> None:
        try:
            fn(self)
        except Exception:  # a progress display or recorder failure must not stop the run
            self.bad.exception(what, "the %s listener failed", what)

    def guard(self, listener: Callable[[Any], None]) -> Callable[[Any], None]:
        """``listener`` with its exceptions logged instead of raised (for engine subscribers)."""

        def guarded(event: Any) -> None:
            try:
                listener(event)
            except Exception:
                self.bad.exception("engine-listener", "an engine listener failed on %s", type(event).__name__)

        return guarded

    def _emit(self, kind: str, payload: object) -> None:
        for listener in self._listeners:
            try:
                listener(kind, payload)
            except Exception:  # a listener's failure (the recorder's disk, say) must not stop the run
                self.bad.exception("listener", "a farm listener failed on a %s event", kind)

    # -- Zenoh side: callbacks only enqueue -----------------------------------------------------------
    def open(self) -> None:
        put = self._events.put
        keys = self.keys
        self._declared = [
            self.session.declare_queryable(keys.work(self.run_id), lambda q: put(("work", q)), complete=True),
            self.session.declare_queryable(keys.task(self.run_id), lambda q: put(("task", q)), complete=True),
            self.session.liveliness().declare_subscriber(
                keys.workers, lambda s: put(("worker", s)), history=True
            ),
            self.session.liveliness().declare_token(keys.coordinator(self.run_id)),
        ]
        for source in self._migrant_sources():
            self._declared.append(
                self.session.declare_subscriber(keys.migrants(source), lambda s: put(("migrants", s)))
            )

    def close(self) -> None:
        self._closing = True
        now = self.clock()
        for check in list(self._checks.values()):  # trusted only as a check that timed out would be
            self._settle(check, self._judge_late(check, now), now)
        for held in self._held:  # held=True: the wait was for work, not a round trip
            self._reply(held.query, WorkReply(self.run_id, self.task_hash, (), True, held=True))
        self._held.clear()
        # Queries still queued would keep their workers waiting for their timeout: answer them too,
        # after taking the results they carry (a closing coordinator answers every work query "done").
        while True:
            try:
                self._handle(*self._events.get_nowait())
            except queue.Empty:
                break
        for d in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                d.undeclare()  # type: ignore[attr-defined]
        self._declared = []

    # -- the loop -----------------------------------------------------------------------------------
    def run(
        self, on_tick: Callable[[Coordinator], None] | None = None, tick: float = 0.25
    ) -> CoordinatorSummary:
        """Serve workers until the engine is done; ``on_tick`` is called every ``tick`` seconds."""
        self.open()
        start = self.stats.started = self.clock() - self._elapsed_before
        next_tick = start
        next_sweep = start
        try:
            while not self.engine.done(self.clock() - start):
                wait = min(0.05, max(0.0, next_sweep - self.clock()))
                if self._held:
                    wait = min(wait, max(0.0, self._held[0].until - self.clock()))
                try:
                    self._handle(*self._events.get(timeout=wait))
                    for _ in range(256):  # drain a burst before the housekeeping below
                        self._handle(*self._events.get_nowait())
                except queue.Empty:
                    pass
                now = self.clock()
                self._emigrate()
                self._serve_held(now)
                if now >= next_sweep:
                    self._sweep_deadlines(now)
                    self._adapt_batch(now)
                    self._check_late(now)
                    next_sweep = now + 0.1
                if on_tick is not None and now >= next_tick:
                    self.call_guarded(on_tick, "tick")
                    next_tick = now + tick
        finally:
            self.close()
        if on_tick is not None:
            self.call_guarded(on_tick, "tick")
        st = self.engine.stats
        return CoordinatorSummary(
            self.run_id,
            st.evaluations,
            st.tournaments,
            st.best_fitness,
            self.clock() - start,
            self.stats,
            self.engine,
        )

    def _handle(self, kind: str, item: object) -> None:
        if kind == "work":
            self._on_work(item)  # type: ignore[arg-type]
        elif kind == "task":
            q: zenoh.Query = item  # type: ignore[assignment]
            with q:
                q.reply(q.key_expr, encode_task_reply(self.run_id, self.task_hash, self.task_dict))
        elif kind == "worker":
            self._on_worker(item)  # type: ignore[arg-type]
        elif kind == "migrants":
            self._on_migrants(item)  # type: ignore[arg-type]

    # -- islands (docs/algorithm.md, "Islands") ------------------------------------------------------
    def _migrant_sources(self) -> list[str]:
        """The islands whose emigrants come here: the one before in the ring, or every other."""
        n = self.cfg.islands.count
        if self.island is None or n < 2:
            return []
        base = island_base(self.run_id)
        if self.cfg.islands.topology == "ring":
            return [island_run_id(base, (self.island - 1) % n)]
        return [island_run_id(base, i) for i in range(n) if i != self.island]

    def _on_migrants(self, sample: zenoh.Sample) -> None:
        isl = self.cfg.islands
        try:
            run, genomes, refused = decode_migrants(
                sample.payload.to_bytes(), self.cfg.task.bounds, isl.migrants
            )
        except WireError as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-migrants", "dropped a migrants message: %s", exc)
            return
        kind = self.cfg.run.genome
        for g in [g for g in genomes if g.kind is not kind]:  # a variation operator would fail on it
            refused.append(f"a {g.kind.value} genome, this run evolves {kind.value} genomes")
        genomes = [g for g in genomes if g.kind is kind]
        for reason in refused:
            self.stats.bad_messages += 1
            self.bad.warning("bad-migrants", "dropped a migrant from %s: %s", run, reason)
        if genomes and not (self._closing or self.engine.done(self.clock() - self.stats.started)):
            self.engine.immigrate(genomes)  # type: ignore[attr-defined]
            self.stats.migrants_in += len(genomes)
            log.debug("took %d migrants from %s", len(genomes), run)
            self._emit("migrants", (run, len(genomes), False))

    def _emigrate(self) -> None:
        isl = self.cfg.islands
        tournaments = self.engine.stats.tournaments
        if self.island is None or isl.count < 2 or tournaments < self._next_migration:
            return
        self._next_migration = tournaments + isl.migration_interval
        genomes = self.engine.best_genomes(isl.migrants)  # type: ignore[attr-defined]
        if not genomes:
            return
        try:
            # under the island's own id, which a resumed segment (RUN-iI-r1) keeps
            own = island_run_id(island_base(self.run_id), self.island)
            self.session.put(self.keys.migrants(own), encode_migrants(self.run_id, genomes))
        except zenoh.ZError as exc:
            log.warning("could not send %d migrants: %s", len(genomes), exc)
            return
        self.stats.migrants_out += len(genomes)
        log.debug("sent %d migrants at tournament %d", len(genomes), tournaments)
        self._emit("migrants", (self.run_id, len(genomes), True))

    def _on_worker(self, sample: zenoh.Sample) -> None:
        worker = self.keys.worker_of(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            if worker not in self.stats.workers_alive:
                log.info("worker %s joined", worker)
            self.stats.workers_alive.add(worker)
            self.stats.workers_seen.add(worker)
            self._emit("worker", (worker, True))
            return
        self.stats.workers_alive.discard(worker)
        # its waiting query leads nowhere now: tasks sent there would only come back by deadline
        self._held = deque(h for h in self._held if h.worker != worker)
        mine = [d for d in self._inflight.values() if d.worker == worker and not d.expired]
        if mine:
            self.stats.lost_workers += 1
            log.warning(
                "worker %s left with %d evaluations in flight; re-dispatching them", worker, len(mine)
            )
        else:
            log.info("worker %s left", worker)
        for d in mine:
            self._put_back(d, "worker left")
        self._emit("worker", (worker, False))

    def _on_work(self, q: zenoh.Query) -> None:
        payload = q.payload.to_bytes() if q.payload is not None else b""
        try:
            task = self.cfg.task
            check_every = task.channel_check_steps if task.channel.enabled else 0
            req, dropped = decode_work_request(payload, task.sim.n_steps, check_every, task.signed_fitness)
            if req.run != self.run_id:
                raise WireError(
                    f"work request names run {req.run!r}; this coordinator serves {self.run_id!r}"
                )
        except WireError as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-work", "dropped a bad work request: %s", exc)
            with q:
                q.reply_err(encode_error(str(exc)))
            return
        if not owns(req.worker, req.key):  # the id is made from the key (farm/bus.py)
            self.stats.impostors += 1
            msg = f"worker id {req.worker!r} does not belong to the key sent with it (docs/protocol.md)"
            self.bad.warning("impostor", "refused a work request: %s", msg)
            with q:
                q.reply_err(encode_error(msg))
            return
        now = self.clock()
        self.stats.queries += 1
        for reason in dropped:  # results that failed validation; their evaluations come back by deadline
            self.stats.bad_messages += 1
            self.bad.warning("bad-result", "dropped a bad result from %s: %s", req.worker, reason)
        for r in req.results:
            self._on_result(req.worker, r, now)
        if self._closing or self.engine.done(now - self.stats.started):
            self._reply(q, WorkReply(self.run_id, self.task_hash, (), True))
            return
        tasks = self._take(req.worker, req.want, now)
        if tasks or req.buffered > 0 or req.want == 0:
            self._reply(q, self._work_reply(tasks))
        else:
            self._held.append(HeldQuery(q, req.worker, req.want, now + self.cfg.farm.long_poll))

    def _dispatched_to(self, worker: str, r: WireResult) -> bool:
        """Whether this result answers a dispatch of its evaluation to ``worker``, with its token."""
        issued = self._issued.get(r.eval_id, {}).get(r.attempt)
        return issued is not None and issued[0] == worker and hmac.compare_digest(issued[1], r.token)

    def _on_result(self, worker: str, r: WireResult, now: float) -> None:
        outstanding = self.engine.request(r.eval_id)  # one lookup per result, used twice below
        waiting = outstanding is not None or r.eval_id in self._checks
        if waiting and not self._dispatched_to(worker, r):
            # outstanding or held, but not given to this sender with this token: a stranger, or a liar (a
            # second id voting on a held check, a rejected answer sent again while it waits to go out)
            self.stats.forged += 1
            self.bad.warning(
                "forged",
                "dropped a result for evaluation %d from %s: not dispatched to it with that token",
                r.eval_id,
                worker,
            )
            self._emit("forged", (r.eval_id, worker))
            return
        d = self._inflight.get(r.eval_id)
        if r.error is not None:
            self.stats.rejected += 1
            self.bad.warning("rejected", "worker %s refused evaluation %d: %s", worker, r.eval_id, r.error)
            self._emit("refused", (r.eval_id, worker, r.error))
            check = self._checks.get(r.eval_id)
            if check is not None:  # not offered to it again: a refuser must not hold a check for ever
                check.declined.add(worker)
            if d is not None and d.attempt == r.attempt and not d.expired:
                self._put_back(d, "refused")
            return
        if r.trajectory is not None and (problem := trajectory_problem(r.trajectory, self.cfg.task)):
            self.stats.bad_messages += 1
            self.bad.warning(
                "bad-trajectory",
                "dropped the trajectory of evaluation %d from %s: %s",
                r.eval_id,
                worker,
                problem,
            )
            r = dataclasses.replace(r, trajectory=None)
        assert r.profile is not None  # decoded results carry a profile or an error
        asked = outstanding or self._late_requests.get(r.eval_id)  # a late check's
        if asked is not None:
            try:
                check_answers(
                    r.profile, asked.channel_width, asked.bound, asked.complete, self.cfg.task.channel.enabled
                )
            except ProfileError as exc:  # not the run this evaluation asked for: it comes back by deadline
                self.stats.bad_messages += 1
                self.bad.warning(
                    "bad-profile", "dropped the result of evaluation %d from %s: %s", r.eval_id, worker, exc
                )
                return
            if r.profile.error < self.cfg.task.min_fitness:  # a walk no robot of these legs can make
                self.stats.bad_messages += 1
                self.bad.warning(
                    "bad-profile", "dropped the result of evaluation %d from %s: score %g is below "
                    "the task's lowest possible, %g", r.eval_id, worker, r.profile.error,
                    self.cfg.task.min_fitness,
                )  # fmt: skip
                return
            check = self._checks.get(r.eval_id)
            if check is not None:
                self._check_answer(check, worker, r, d, now)
                return
            if self.verifier.enabled and self._open_check(worker, r, d, now):
                return
        self._tell(worker, r, d, now)

    def _tell(self, worker: str, r: WireResult, d: Dispatch | None, now: float) -> None:
        """Tell the engine; ``d`` is the evaluation's current dispatch (None: already released)."""
        assert r.profile is not None
        told = self.engine.tell(r.eval_id, r.profile)
        if told is Told.ACCEPTED:
            self._tellers[r.eval_id] = worker
            if len(self._tellers) - self._tellers_pruned_at >= TELLERS_PRUNE:
                used = self.engine.sources_in_use()
                self._tellers = {e: w for e, w in self._tellers.items() if e in used}
                self._tellers_pruned_at = len(self._tellers)
            if d is not None and not d.expired:
                self.quota.released(d.worker)  # whoever holds its current dispatch holds it no more
            self.quota.returned(worker, now)
            self.stats.per_worker[worker] += 1
            self._inflight.pop(r.eval_id, None)
            self._attempts.pop(r.eval_id, None)
            self._check_dispatches.pop(r.eval_id, None)
            self._issued.pop(r.eval_id, None)
            n = self.engine.stats.evaluations
            self.stats.eval_wall += (r.wall_time - self.stats.eval_wall) / min(n, 100)
        elif told is Told.DUPLICATE:
            self.stats.duplicates += 1
        else:
            self.stats.unknown_results += 1
            self.bad.warning(
                "unknown", "dropped a result for unknown evaluation %d from %s", r.eval_id, worker
            )
        self._emit("result", (worker, r, told, now))

    # -- verification (coordinator/verify.py) --------------------------------------------------------
    def _open_check(self, worker: str, r: WireResult, d: Dispatch | None, now: float) -> bool:
        """Hold this first answer until another worker agrees, if it is to be checked and anyone else
        could check it."""
        assert r.profile is not None
        reason = self.verifier.wants(r.profile, self.engine.stats.best_fitness)
        if reason is None:
            return False
        if not self._can_check({worker}, now):
            self.stats.unverified += 1  # nobody else to ask: a one-worker farm cannot check itself
            if reason == "best":
                self._remember_unverified_best(r.eval_id, Answer(worker, r.platform, r.profile, r))
            return False
        self.stats.checks += 1
        if d is not None and not d.expired:
            self.quota.released(d.worker)
        self._inflight.pop(r.eval_id, None)
        self.quota.returned(worker, now)
        check = Check(r.eval_id, reason, now, [Answer(worker, r.platform, r.profile, r)], waiting=True)
        self._checks[r.eval_id] = check
        self._check_queue.append(r.eval_id)
        return True

    def _check_answer(self, check: Check, worker: str, r: WireResult, d: Dispatch | None, now: float) -> None:
        if d is not None and d.worker == worker and not d.expired:  # its current dispatch is answered
            self.quota.released(worker)
            self._inflight.pop(r.eval_id, None)
        if check.answered_by(worker):
            self.stats.duplicates += 1
            return
        self.quota.returned(worker, now)
        assert r.profile is not None
        check.answers.append(Answer(worker, r.platform, r.profile, r))
        self._settle(check, self.verifier.judge(check), now)

    def _settle(self, check: Check, j: Judgement, now: float) -> None:
        eval_id = check.eval_id
        if j.outcome is Outcome.WAIT:
            d = self._inflight.get(eval_id)
            if not check.waiting and (d is None or d.expired):
                check.waiting = True
                self._check_queue.append(eval_id)
            return
        del self._checks[eval_id]
        d = self._inflight.pop(eval_id, None)
        if d is not None and not d.expired:
            self.quota.released(d.worker)
        answers = ", ".join(
            f"{a.worker}: {a.profile.error:.6g} in {a.profile.steps} steps" for a in check.answers
        )
        if check.reason == LATE:
            self._settle_late(check, j, answers, now)
            return
        self._count_platform_differences(eval_id, j, answers)
        for a in j.convicted:
            self._convict(a.worker, eval_id, answers, now)
        if j.accepted is not None:
            agreed = j.outcome is Outcome.AGREED
            if not agreed and check.reason == "best":
                self._remember_unverified_best(eval_id, j.accepted)
            self.stats.verified += agreed
            self.stats.unverified += not agreed
            disagreed = {a.worker for a in (*j.convicted, *j.platform_differences)}
            checkers = tuple(  # the workers that agreed: a liar out-voted by a third is not one
                a.worker for a in check.answers if a.worker != j.accepted.worker and a.worker not in disagreed
            )
            self._emit("verified", (eval_id, j.accepted.worker, checkers, check.reason, agreed))
            result = j.accepted.payload
            assert isinstance(result, WireResult)
            self._tell(j.accepted.worker, result, None, now)
            return
        self.stats.failed_checks += 1  # no agreement: none of these answers counts, evaluate afresh
        answered = {a.worker for a in check.answers}
        issued = self._issued.get(eval_id, {})
        self._issued[eval_id] = {k: v for k, v in issued.items() if v[0] not in answered}
        why = "no other worker checked it in time" if len(check.answers) == 1 else "no answers agreed"
        # a failed check uses up an attempt: two workers on different platforms that disagree cannot be
        # told apart, and an eager liar would take the evaluation again and again
        self._retry_or_give_up(eval_id, check.answers[0].worker, f"{why}: {answers}")

    def _count_platform_differences(self, eval_id: int, j: Judgement, answers: str) -> None:
        for a in j.platform_differences:
            self.stats.platform_differences += 1
            log.warning(
                "evaluation %d differs between platforms (%s); dropped %s's answer on %r, nobody punished",
                eval_id,
                answers,
                a.worker,
                a.platform,
            )
            self._emit("mismatch", (eval_id, a.worker, f"platform difference on {a.platform!r}: {answers}"))

    def _remember_unverified_best(self, eval_id: int, answer: Answer) -> None:
        req = self.engine.request(eval_id)
        if req is None:  # it is told just after this, so still outstanding: defensive
            return
        self._unverified[eval_id] = UnverifiedBest(_bare(answer), req)
        while len(self._unverified) > MAX_UNVERIFIED_BESTS:
            del self._unverified[next(iter(self._unverified))]

    def _check_late(self, now: float) -> None:
        """The run's best, if it was accepted unverified (no other worker was there: a liar first on
        the bus looks like a one-worker farm), is checked as soon as a worker that has not answered it
        can check it. After a retraction the best may be an earlier unverified one: it is next."""
        eval_id = self.engine.best_result()
        u = self._unverified.get(eval_id) if eval_id is not None else None
        if u is None or eval_id in self._checks or not self._can_check({a.worker for a in u.answers}, now):
            return
        assert eval_id is not None
        self.stats.checks += 1
        self.stats.late_checks += 1
        self._late_requests[eval_id] = u.request
        # with the earlier checkers' answers: a newcomer that agrees with one of them decides
        self._checks[eval_id] = Check(eval_id, LATE, now, list(u.answers), waiting=True)
        self._check_queue.append(eval_id)

    def _drop_late(self, eval_id: int) -> None:
        """Forget a late check and its dispatches (its evaluation is told; nothing goes out again)."""
        self._checks.pop(eval_id, None)
        d = self._inflight.pop(eval_id, None)
        if d is not None and not d.expired:
            self.quota.released(d.worker)
        for table in (self._late_requests, self._issued, self._attempts, self._check_dispatches):
            table.pop(eval_id, None)

    def _settle_late(self, check: Check, j: Judgement, answers: str, now: float) -> None:
        """A told best checked late. Agreed with, it stands, verified. Out-voted by two that agree, it
        is taken back, and with it everything its worker told that the engine still uses (its other
        results were never checked either); the run's best goes to the best result left. Undecided
        (two that disagree, or no answer in time), nobody is punished: a late check holds nothing up,
        so it waits for a worker that has not answered it (no first-answer rule, which would let one
        newcomer claiming the platform of a lone honest worker frame it)."""
        eval_id = check.eval_id
        first = check.answers[0]
        self._drop_late(eval_id)
        if j.outcome is not Outcome.AGREED or j.accepted is None:
            u = self._unverified.get(eval_id)
            if u is not None:
                u.answers = [_bare(a) for a in check.answers]
            self.stats.failed_checks += j.outcome is Outcome.FAILED
            why = "no agreement" if len(check.answers) > 1 else "nobody answered in time"
            self._emit("late_checked", (eval_id, first.worker, f"{why}, stands unverified: {answers}"))
            return
        self._count_platform_differences(eval_id, j, answers)
        if j.accepted.worker == first.worker:
            self._unverified.pop(eval_id, None)
            self.stats.verified += 1
            self._emit("late_checked", (eval_id, first.worker, f"verified late: {answers}"))
        else:
            self._take_back_from(first.worker, eval_id)
            self._emit("late_checked", (eval_id, first.worker, f"proved wrong late, taken back: {answers}"))
        for a in j.convicted:
            self._convict(a.worker, eval_id, answers, now)

    def _take_back_from(self, worker: str, first: int | None = None) -> None:
        """Retract everything ``worker`` told that the engine still uses (``first`` before the rest),
        however old: cached, compared or a best."""
        told = [e for e, w in self._tellers.items() if w == worker]
        for e in told:
            del self._tellers[e]
        used = self.engine.sources_in_use()
        ids = [e for e in told if e in used and e != first]
        if first is not None:
            ids.insert(0, first)
        if ids:
            self.engine.retract_many(ids)
        for e in [e for e, u in self._unverified.items() if u.answer.worker == worker]:
            del self._unverified[e]

    def _can_check(self, answered: set[str], now: float) -> bool:
        """Whether a worker other than these is there to check a result: alive, and neither in
        quarantine nor on probation (a worker that lets its tasks expire must not hold checks up)."""
        return any(
            w not in answered and self.quota.standing(w, now) in (Standing.GOOD, Standing.WARNED)
            for w in self.stats.workers_alive
        )

    def _judge_late(self, check: Check, now: float) -> Judgement:
        alone = not self._can_check({a.worker for a in check.answers} | check.declined, now)
        return self.verifier.judge(check, timed_out=True, alone=alone)

    def _convict(self, worker: str, eval_id: int, answers: str, now: float) -> None:
        """``worker`` answered a check wrongly on the platform of a worker that agreed: quarantine it,
        take back its results the engine still uses, and give its work to others."""
        self.stats.convictions += 1
        self.stats.quarantines += 1
        length = self.quota.convicted(worker, now)
        why = f"its answer to evaluation {eval_id} was proved wrong ({answers})"
        log.warning("worker %s quarantined for %.0f s: %s", worker, length, why)
        self._emit("quarantined", (worker, length, why))
        self._take_back_from(worker)
        for u in self._unverified.values():  # its answers to them count no more
            u.answers = [a for a in u.answers if a.worker != worker]
        for other in list(self._checks.values()):  # its answers to other checks count no more
            if other.reason == LATE and other.answers[0].worker == worker:
                self._drop_late(other.eval_id)  # its told best was taken back with the rest
                continue
            if other.answered_by(worker):
                other.answers = [a for a in other.answers if a.worker != worker]
                if not other.answers:
                    del self._checks[other.eval_id]
                    d = self._inflight.get(other.eval_id)
                    if d is None or d.expired:  # nobody has it: evaluate it afresh
                        self._redispatch.append(other.eval_id)
        for d in [d for d in self._inflight.values() if d.worker == worker and not d.expired]:
            self._put_back(d, "its worker was convicted")

    def _take(self, worker: str, want: int, now: float) -> tuple[WireTask, ...]:
        if self.dispatch_gate is not None and not self.dispatch_gate():
            return ()
        want = min(want, self.quota.allowance(worker, now))
        if want <= 0:
            return ()
        reqs: list[EvalRequest] = []
        if self._check_queue and self.quota.standing(worker, now) is not Standing.PROBATION:
            # checks first (a held result holds up the engine), never to a worker on probation
            skipped: list[int] = []
            while self._check_queue and len(reqs) < want:
                eval_id = self._check_queue.popleft()
                check = self._checks.get(eval_id)
                if check is None or not check.waiting:
                    continue  # settled, or a checker has it
                if check.answered_by(worker):
                    skipped.append(eval_id)  # a check must come from another worker
                    continue
                req = self.engine.request(eval_id) or self._late_requests.get(eval_id)
                if req is not None:
                    check.waiting = False
                    self._check_dispatches[eval_id] += 1
                    reqs.append(req)
            self._check_queue.extendleft(reversed(skipped))
        while self._redispatch and len(reqs) < want:
            eval_id = self._redispatch.popleft()
            req = self.engine.request(eval_id)
            if req is not None and eval_id not in self._checks:  # else answered, or held for a check
                reqs.append(req)
        if len(reqs) < want:
            reqs.extend(self.engine.ask(want - len(reqs)))
        tasks = []
        for req in reqs:
            attempt = self._attempts[req.eval_id]
            self._attempts[req.eval_id] += 1
            token = secrets.token_bytes(TOKEN_BYTES)
            self._inflight[req.eval_id] = Dispatch(req.eval_id, attempt, worker, now)
            self._issued.setdefault(req.eval_id, {})[attempt] = (worker, token)
            self.quota.dispatched(worker)
            self.stats.dispatched += 1
            tasks.append(
                WireTask(
                    req.eval_id,
                    attempt,
                    req.channel_width,
                    req.complete,
                    req.seed,
                    req.genome,
                    req.bound,
                    token,
                )
            )
            self._emit("dispatched", (worker, req, attempt, now))
        return tuple(tasks)

    def _put_back(self, d: Dispatch, reason: str) -> None:
        d.expired = True
        if reason != "deadline":  # a deadline's expiries go to the quota by worker, in _sweep_deadlines
            self.quota.released(d.worker)
        check = self._checks.get(d.eval_id)
        if check is not None:  # a checker's task: another checker is asked (the check times out)
            self._inflight.pop(d.eval_id, None)
            if not check.waiting:
                check.waiting = True
                self._check_queue.append(d.eval_id)
            return
        self._retry_or_give_up(d.eval_id, d.worker, reason)

    def _retry_or_give_up(self, eval_id: int, worker: str, reason: str) -> None:
        """Dispatch the evaluation again, or give it up as lost once its attempts (checks aside) are
        used up; the engine then replaces its individual."""
        attempts = self._attempts[eval_id] - self._check_dispatches[eval_id]
        if attempts >= self.cfg.farm.max_attempts:
            log.warning("evaluation %d given up after %d attempts (%s)", eval_id, attempts, reason)
            self.engine.abandon(eval_id)
            self._inflight.pop(eval_id, None)
            self._attempts.pop(eval_id, None)
            self._check_dispatches.pop(eval_id, None)
            self._issued.pop(eval_id, None)
            self._emit("lost", (eval_id, worker, reason))
            return
        self.stats.redispatched += 1
        self._redispatch.append(eval_id)
        self._emit("redispatched", (eval_id, worker, reason))

    def deadline(self) -> float:
        return max(self.cfg.farm.min_deadline, self.cfg.farm.deadline_factor * self.stats.eval_wall)

    def _adapt_batch(self, now: float) -> None:
        """Every second: the batch that keeps queries near ``[farm] query_rate`` a second, at most the
        in-flight capacity's share of each live worker (a batch beyond it would idle other workers)."""
        t0, n0 = self._rate_mark
        if now - t0 < 1.0:
            return
        told = self.engine.stats.evaluations  # simulated: cache hits need no query
        rate = (told - n0) / (now - t0)
        self._rate_mark = (now, told)
        cap = max(1, self.cfg.engine.population - self.cfg.engine.queue_capacity)
        share = max(1, cap // max(1, 2 * len(self.stats.workers_alive)))
        batch = max(1, min(MAX_BATCH_HINT, share, math.ceil(rate / self.cfg.farm.query_rate)))
        if batch != self.batch:
            log.info("%.0f results a second: workers now take %d tasks at a time", rate, batch)
            self.batch = batch

    def _sweep_deadlines(self, now: float) -> None:
        self.quota.window = self.deadline()
        limit = now - self.deadline()
        late = [d for d in self._inflight.values() if d.sent < limit and not d.expired]
        for d in late:
            self.stats.deadline_misses += 1
            self._put_back(d, "deadline")
        for worker, n in Counter(d.worker for d in late).items():
            length = self.quota.expired(worker, now, n)
            if length is not None:
                self.stats.quarantines += 1
                why = "its tasks keep missing their deadline"
                log.warning("worker %s quarantined for %.0f s: %s", worker, length, why)
                self._emit("quarantined", (worker, length, why))
        if late:
            log.warning(
                "%d evaluations missed their deadline of %.1f s; re-dispatched", len(late), self.deadline()
            )
        if self._checks:  # a check no second (or third) worker took in time is settled without it
            expired = now - CHECK_DEADLINES * self.deadline()
            for check in [c for c in self._checks.values() if c.opened < expired]:
                self._settle(check, self._judge_late(check, now), now)

    def _serve_held(self, now: float) -> None:
        """Answer the waiting queries that can have work now, and those whose wait is over. A query
        whose worker may take nothing (quarantined) must not keep the others behind it waiting."""
        waiting: deque[HeldQuery] = deque()
        work_left = True
        while self._held:
            held = self._held.popleft()
            tasks: tuple[WireTask, ...] = ()
            if work_left:
                may_take = self.quota.allowance(held.worker, now) > 0
                tasks = self._take(held.worker, held.want, now)
                work_left = bool(tasks) or not may_take  # none for a worker that may take: none at all
            if tasks or held.until <= now:
                self._reply(held.query, self._work_reply(tasks, held=True))
            else:
                waiting.append(held)
        self._held = waiting

    def _work_reply(self, tasks: tuple[WireTask, ...], held: bool = False) -> WorkReply:
        return WorkReply(
            self.run_id, self.task_hash, tasks, False, self.want_trajectories, held,
            self.publish_trajectories, self.batch,
        )  # fmt: skip

    def _reply(self, q: zenoh.Query, reply: WorkReply) -> None:
        try:
            with q:
                q.reply(q.key_expr, encode_work_reply(reply))
        except zenoh.ZError as exc:  # defensive: a reply Zenoh refuses; its tasks come back by deadline
            log.debug("reply failed: %s", exc)

    # -- views for progress displays ------------------------------------------------------------------
    @property
    def in_flight(self) -> int:
        return sum(1 for d in self._inflight.values() if not d.expired)

    def in_flight_by_worker(self) -> Counter[str]:
        return Counter(d.worker for d in self._inflight.values() if not d.expired)

    def median_fitness(self) -> float:
        scores = self.engine.queue_scores()
        return float(statistics.median(scores)) if len(scores) else float("nan")
