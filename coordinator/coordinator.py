"""The coordinator role: the optimiser served to workers over Zenoh (seed paper, section 4).

Zenoh callbacks only enqueue; one thread (the caller of :meth:`Coordinator.run`) owns the optimiser and
does everything else: it answers work queries, keeps idle workers' queries waiting (long poll) until
work appears, re-dispatches the evaluations of workers that left or missed their deadline, and keeps
the first result of every evaluation. The books are kept by its parts: who holds which evaluation
(coordinator/dispatch.py), the results held for verification (coordinator/checks.py), each worker's
quota (coordinator/quota.py) and an island's migration (coordinator/islands.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import statistics
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from coordinator.checkpoint import Checkpoint, CheckpointError, take
from coordinator.checks import Checks
from coordinator.dispatch import Dispatch, Dispatcher
from coordinator.events import EvalRequest, Told
from coordinator.islands import Migration
from coordinator.optimizer import AskTell, make_optimizer
from coordinator.quota import Standing, WorkerQuota
from coordinator.stats import CoordinatorStats, CoordinatorSummary
from coordinator.tailshare import TailShare
from farm.auth import NO_SESSION, AuthError, Session, Sessions, answer_hello, sealed_by
from farm.bus import Keys
from farm.collector import seldom_collected
from farm.config import FarmConfig
from farm.ratelimit import RateLimitedLog
from farm.termination import ProfileError, check_answers
from farm.wire import (
    ENGINE_REFUSAL,
    MAX_REPLY_BYTES,
    MAX_REQUEST_BYTES,
    WireError,
    WireResult,
    WireTask,
    WorkReply,
    decode_work_request,
    encode_error,
    encode_task_reply,
    encode_work_reply,
    trajectory_problem,
)

log = logging.getLogger("farm.coordinator")


@dataclass
class HeldQuery:
    query: zenoh.Query
    worker: str
    want: int
    until: float
    session: Session  # the worker's: the reply is sealed with it
    seq: int  # the request's number, which the reply names


HELLOS_PER_SECOND = 200  # handshakes taken a second (each costs an X25519 exchange); the rest dropped


class Coordinator:
    def __init__(
        self,
        cfg: FarmConfig,
        session: zenoh.Session,
        run_id: str,
        clock: Callable[[], float] = time.monotonic,
        resume: Checkpoint | None = None,
        island: int | None = None,
        *,
        run_key: bytes,
    ) -> None:
        self.cfg = cfg
        self.island = island  # its index in a run of several islands; its run id is island_run_id(base, i)
        self.session = session
        self.run_id = run_id
        self.keys = Keys(cfg.farm.prefix)
        self.clock = clock
        self.run_key = run_key  # farm/auth.OPEN_KEY for an --open run
        self.own_key = X25519PrivateKey.generate()  # this run's half of every handshake
        self.sessions = Sessions()
        self._hello_window = (0, 0)  # (second, handshakes in it)
        self._tokens: set[str] = set()  # worker ids with a liveliness token (alive once they have a session)
        self.engine: AskTell = make_optimizer(cfg) if resume is None else resume.engine
        self.task_dict = cfg.task.to_dict()
        self.task_hash = cfg.task.content_hash()
        self.stats = CoordinatorStats() if resume is None else _resumed_stats(resume)
        self.bad = RateLimitedLog(log)
        self._events: queue.SimpleQueue[tuple[str, object]] = queue.SimpleQueue()
        self._queries_lock = threading.Lock()
        self._queries_closed = False  # set by close(): a query that comes after ends at once
        self._held: deque[HeldQuery] = deque()
        # a generational optimiser's (CMA-ES's) generation shared out so that the workers end it
        # together; the GP is steady state, and its queries keep no such books
        self.tail = TailShare() if self.engine.generation_left is not None else None
        # newcomers share half of what the optimiser can have in flight
        in_flight_cap = self.engine.in_flight_capacity
        self.quota = WorkerQuota(cfg.farm.min_deadline, newcomer_pool=max(16, in_flight_cap // 2))
        self.dispatch = Dispatcher(cfg, self.engine, self.quota, self.stats, self._emit)
        self.checks = Checks(
            cfg, self.engine, self.dispatch, self.quota, self.stats, self._emit, self._tell, self._put_back
        )
        self.migration = Migration(
            cfg, session, self.keys, run_id, island, self.engine, self.stats, self._emit, self.bad, run_key
        )
        self._declared: list[object] = []
        self._listeners: list[Callable[[str, object], None]] = []
        # listener calls held back while a work request is answered (_handle_work), in their order
        self._deferred: list[tuple[Callable[..., None], tuple[Any, ...]]] | None = None
        self.want_trajectories = False  # ask workers to send trajectories back (a recorder listens)
        self.publish_trajectories = False  # ... straight to a recorder process, with a digest to us
        # new work goes out only while this says so (a recorder process that keeps up: back-pressure)
        self.dispatch_gate: Callable[[], bool] | None = None
        # the run ends only once this says so as well (a recorder process has come: a run whose budget
        # is spent at once, a resumed one near its end, would otherwise close before its record is taken)
        self.end_gate: Callable[[], bool] | None = None
        # and its clock (the wall-time budget) starts only once this says so (a recorder process has
        # come: a run waiting for a remote one must not spend its budget idle, then end with nothing)
        self.start_gate: Callable[[], bool] | None = None
        self._closing = False
        self._elapsed_before = 0.0  # run time of the segments before this one (a resumed run)
        self._started = False  # this segment's clock runs (run(), once the start gate opened)
        if resume is not None:
            self._resume(resume)

    # -- checkpoints (coordinator/checkpoint.py) ------------------------------------------------------
    def checkpoint(self, recorder: dict[str, int]) -> bytes:
        """The whole state, as of now: the optimiser and the counters. What is in flight is not
        kept: a resumed run dispatches every outstanding evaluation again."""
        farm = {"stats": self.stats}
        return take(self.run_id, self.cfg, self.engine, self.elapsed(), recorder, farm)

    def _resume(self, cp: Checkpoint) -> None:
        self._elapsed_before = cp.elapsed
        for req in sorted(self.engine.outstanding(), key=lambda r: r.eval_id):
            self.dispatch.redispatch.append(req.eval_id)  # in flight at the checkpoint: dispatched again
        log.info(
            "resumed run %s at %.1f s: %d evaluations done, %d to dispatch again",
            cp.run_id,
            cp.elapsed,
            self.engine.stats.evaluations,
            len(self.dispatch.redispatch),
        )

    def elapsed(self) -> float:
        """Run time so far, across every segment of a resumed run."""
        return self.clock() - self.stats.started if self._started else self._elapsed_before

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

        def deliver(event: Any) -> None:
            try:
                listener(event)
            except Exception:
                self.bad.exception("engine-listener", "an engine listener failed on %s", type(event).__name__)

        def guarded(event: Any) -> None:
            if self._deferred is not None:
                self._deferred.append((deliver, (event,)))
            else:
                deliver(event)

        return guarded

    def _emit(self, kind: str, payload: object) -> None:
        if self._deferred is not None:
            self._deferred.append((self._deliver, (kind, payload)))
        else:
            self._deliver(kind, payload)

    def _deliver(self, kind: str, payload: object) -> None:
        for listener in self._listeners:
            try:
                listener(kind, payload)
            except Exception:  # a listener's failure (the recorder's disk, say) must not stop the run
                self.bad.exception("listener", "a farm listener failed on a %s event", kind)

    def _handle_work(self, q: zenoh.Query) -> None:
        """A work request, with the listeners' part (the record, displays) after its replies: the
        request that ends a CMA-ES generation holds every worker idle until the next generation is
        out, and recording its results was a third of their cost (docs/benchmarks.md, "The turn, by
        part"). The events reach the listeners in the order they were emitted."""
        self._deferred = []
        try:
            self._on_work(q)
            if self._held:  # a generation these results made goes to the workers waiting for it now
                self._serve_held(self.clock())
        finally:
            deferred, self._deferred = self._deferred, None
            for deliver, args in deferred:
                deliver(*args)

    # -- Zenoh side: callbacks only enqueue -----------------------------------------------------------
    def _queue_query(self, kind: str) -> Callable[[zenoh.Query], None]:
        """The queryable's callback: the query waits in the loop's queue, or, once the coordinator has
        closed, ends at once (a query left in a queue nobody reads keeps its sender for its timeout)."""
        put, lock = self._events.put, self._queries_lock

        def queue_query(q: zenoh.Query) -> None:
            with lock:
                if not self._queries_closed:
                    put((kind, q))
                    return
            q.drop()

        return queue_query

    def open(self) -> None:
        put = self._events.put
        keys = self.keys
        self._declared = [
            self.session.declare_queryable(
                keys.hellos(self.run_id), self._queue_query("hello"), complete=True
            ),
            self.session.declare_queryable(keys.works(self.run_id), self._queue_query("work"), complete=True),
            self.session.declare_queryable(keys.task(self.run_id), self._queue_query("task"), complete=True),
            self.session.liveliness().declare_subscriber(
                keys.workers, lambda s: put(("worker", s)), history=True
            ),
            self.session.liveliness().declare_token(keys.coordinator(self.run_id)),
        ]
        for source in self.migration.sources():
            self._declared.append(
                self.session.declare_subscriber(keys.migrants(source), lambda s: put(("migrants", s)))
            )

    def trust(self, worker_ids: Iterable[str]) -> None:
        """Take these workers' results unchecked: the ids of local workers whose identities this
        process made (app/local_processes.py). An id is its key's fingerprint, so no other peer can
        speak as one of them (farm/auth.py)."""
        self.checks.trusted = self.checks.trusted | frozenset(worker_ids)

    def close(self) -> None:
        self._closing = True
        now = self.clock()
        self.checks.settle_all(now)
        for held in self._held:  # held=True: the wait was for work, not a round trip
            done = WorkReply(self.run_id, self.task_hash, (), True, held=True)
            self._reply(held.query, done, held.session, held.seq)
        self._held.clear()
        # Queries still queued would keep their workers waiting for their timeout: answer them too,
        # after taking the results they carry (a closing coordinator answers every work query "done").
        self._drain_events()
        with self._queries_lock:  # from here a query ends as it comes (_queue_query)
            self._queries_closed = True
        self._drain_events()  # those that came meanwhile
        for d in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                d.undeclare()  # type: ignore[attr-defined]
        self._declared = []

    def _drain_events(self) -> None:
        while True:
            try:
                self._handle(*self._events.get_nowait())
            except queue.Empty:
                break

    # -- the loop -----------------------------------------------------------------------------------
    def _start_clock(self, quiet: bool = False) -> None:
        """This segment's run time starts once the start gate is open (at once without one)."""
        if self.start_gate is None or self.start_gate():
            self.stats.started = self.clock() - self._elapsed_before
            self._started = True
            if not quiet:
                log.info("the run's clock starts: its recorder has come")

    def run(
        self, on_tick: Callable[[Coordinator], None] | None = None, tick: float = 0.25
    ) -> CoordinatorSummary:
        """Serve workers until the engine is done; ``on_tick`` is called every ``tick`` seconds."""
        self.open()
        next_tick = next_sweep = self.clock()
        self._start_clock(quiet=True)
        try:
            with seldom_collected():  # a large long-lived heap, many short-lived objects a result
                while True:
                    if not self._started:
                        self._start_clock()
                    if self.engine.done(self.elapsed()) and (self.end_gate is None or self.end_gate()):
                        break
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
                    self.migration.emigrate()
                    self._serve_held(now)
                    if now >= next_sweep:
                        self._sweep_deadlines(now)
                        self.dispatch.adapt_batch(now)
                        self.checks.check_late(now)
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
            self.elapsed(),  # run time: from the start gate on (nothing if it never opened)
            self.stats,
            self.engine,
        )

    def _handle(self, kind: str, item: object) -> None:
        if kind == "work":
            self._handle_work(item)  # type: ignore[arg-type]
        elif kind == "hello":
            self._on_hello(item)  # type: ignore[arg-type]
        elif kind == "task":
            q: zenoh.Query = item  # type: ignore[assignment]
            with q:
                q.reply(q.key_expr, encode_task_reply(self.run_id, self.task_hash, self.task_dict))
        elif kind == "worker":
            self._on_worker(item)  # type: ignore[arg-type]
        elif kind == "migrants":
            taking = not (self._closing or self.engine.done(self.elapsed()))
            self.migration.arrive(item, taking)  # type: ignore[arg-type]

    def _on_worker(self, sample: zenoh.Sample) -> None:
        worker = self.keys.worker_of(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            self._tokens.add(worker)
            self._maybe_joined(worker)
            return
        self._tokens.discard(worker)
        if worker not in self.stats.workers_alive:
            return  # a token nobody behind it ever proved: it never counted
        self.stats.workers_alive.discard(worker)
        # its waiting query leads nowhere now: tasks sent there would only come back by deadline
        self._held = deque(h for h in self._held if h.worker != worker)
        if self.tail is not None:
            self.tail.forget(worker)
        mine = self.dispatch.of_worker(worker)
        if mine:
            log.warning(
                "worker %s left with %d evaluations in flight; re-dispatching them", worker, len(mine)
            )
        else:
            log.info("worker %s left", worker)
        for d in mine:
            self._put_back(d, "worker left")
        if mine:  # counted once they are back in line: a run that ends on a loss finds them there
            self.stats.lost_workers += 1
        self._emit("worker", (worker, False))

    def _maybe_joined(self, worker: str) -> None:
        """A worker counts as alive once it has both a token and a session: a token alone proves
        nothing (anyone may declare one), and a checker that is not there would hold checks up."""
        session = self.sessions.get(worker)
        proved = worker in self._tokens and session is not None and session.role == "worker"
        if proved and worker not in self.stats.workers_alive:
            log.info("worker %s joined", worker)
            self.stats.workers_alive.add(worker)
            self.stats.workers_seen.add(worker)
            self._emit("worker", (worker, True))

    def _on_hello(self, q: zenoh.Query) -> None:
        """A member's handshake (farm/auth.py): its session, and an answer that proves the run key."""
        now = int(self.clock())
        second, count = self._hello_window
        count = count + 1 if second == now else 1
        self._hello_window = (now, count)
        with q:
            if count > HELLOS_PER_SECOND:
                self.stats.hellos_dropped += 1
                return
            payload = q.payload.to_bytes() if q.payload is not None else b""
            try:
                session, answer = answer_hello(self.run_id, payload, self.own_key, self.run_key)
            except AuthError as exc:
                self.stats.impostors += "is not the id of its public key" in str(exc)
                self.stats.bad_messages += 1
                self.bad.warning("bad-hello", "refused a handshake: %s", exc)
                return
            if self.keys.member_of(str(q.key_expr)) != session.member:
                self.stats.bad_messages += 1
                self.bad.warning("bad-hello", "refused a handshake for %s under another key", session.member)
                return
            self.sessions.add(session)  # pending: it counts once a message opens with it
            self.stats.sessions += 1
            with contextlib.suppress(zenoh.ZError):
                q.reply(q.key_expr, answer)

    def _opened(self, q: zenoh.Query, kind: str) -> tuple[Session, int, bytes] | None:
        """The session, number and body of a sealed query under a member's key; None (the query
        answered with an unsealed "hello first", counted) if it has no session here or does not open
        with one: a stranger's, a replay, or a member whose session this coordinator lost."""
        payload = q.payload.to_bytes() if q.payload is not None else b""
        member = self.keys.member_of(str(q.key_expr))
        try:
            if sealed_by(payload, MAX_REQUEST_BYTES) != member:
                raise AuthError("not sealed under the id of its key")
            session, seq, body, proved = self.sessions.open(member, kind, payload, MAX_REQUEST_BYTES)
        except AuthError as exc:
            self.stats.unauthenticated += 1
            self.bad.warning("unauthenticated", "dropped a %s query under %s's id: %s", kind, member, exc)
            with q:  # the one reply a member without a session can use: an unsealed "hello first"
                q.reply_err(encode_error(NO_SESSION))
            return None
        if proved and session.role == "worker":
            self._maybe_joined(member)
        return session, seq, body

    def _on_work(self, q: zenoh.Query) -> None:
        opened = self._opened(q, "work")
        if opened is None:
            return
        session, seq, body = opened
        try:
            task = self.cfg.task
            check_every = task.channel_check_steps if task.channel.enabled else 0
            req, dropped = decode_work_request(body, task.sim.n_steps, check_every, task.signed_fitness)
            if req.run != self.run_id or req.worker != session.member or session.role != "worker":
                raise WireError(
                    f"work request of {req.worker!r} for run {req.run!r} under the session of "
                    f"{session.member!r} ({session.role}); this coordinator serves {self.run_id!r}"
                )
        except WireError as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-work", "dropped a bad work request: %s", exc)
            with q, contextlib.suppress(zenoh.ZError):  # sealed: the worker knows it is ours
                q.reply(q.key_expr, session.seal("work-error", encode_error(str(exc)), seq))
            return
        now = self.clock()
        self.stats.queries += 1
        for reason in dropped:  # results that failed validation; their evaluations come back by deadline
            self.stats.bad_messages += 1
            self.bad.warning("bad-result", "dropped a bad result from %s: %s", req.worker, reason)
        answered = self._answering(req.worker, req.results) if self.tail is not None else 0
        for r in req.results:
            self._on_result(req.worker, r, now)
        if self._closing or self.engine.done(self.elapsed()):
            self._reply(q, WorkReply(self.run_id, self.task_hash, (), True), session, seq)
            return
        if self.tail is not None:
            self.tail.queried(req.worker, now, req.buffered, answered, self.stats.eval_wall)
        tasks = self._take(req.worker, req.want, now)
        if tasks or req.buffered > 0 or req.want == 0:
            self._reply(q, self._work_reply(tasks, req.worker), session, seq)
        else:
            until = now + self.cfg.farm.long_poll
            self._held.append(HeldQuery(q, req.worker, req.want, until, session, seq))

    def _answering(self, worker: str, results: Sequence[WireResult]) -> int:
        """How many of ``results`` are simulations of tasks given to ``worker``, with their tokens
        (asked before they settle their dispatches), each counted once: only they measure its pace,
        not a liar's made-up ones, copies of one, or refusals (no simulation)."""
        answered = {
            (r.eval_id, r.attempt)
            for r in results
            if r.error is None and self.dispatch.dispatched_to(worker, r)
        }
        return len(answered)

    def _on_result(self, worker: str, r: WireResult, now: float) -> None:
        outstanding = self.engine.request(r.eval_id)  # one lookup per result, used twice below
        waiting = outstanding is not None or r.eval_id in self.checks.held
        if waiting and not self.dispatch.dispatched_to(worker, r):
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
        d = self.dispatch.inflight.get(r.eval_id)
        if r.error is not None:
            self.stats.rejected += 1
            self.bad.warning("rejected", "worker %s refused evaluation %d: %s", worker, r.eval_id, r.error)
            self._emit("refused", (r.eval_id, worker, r.error))
            if r.error.startswith(ENGINE_REFUSAL):  # it leaves the run: checks must not wait for it
                self.stats.workers_unable.add(worker)
            check = self.checks.held.get(r.eval_id)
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
        asked = outstanding or self.checks.late_requests.get(r.eval_id)  # a late check's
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
            check = self.checks.held.get(r.eval_id)
            if check is not None:
                self.checks.answer(check, worker, r, d, now)
                return
            if self.checks.verifier.enabled and self.checks.open(worker, r, d, now):
                return
        self._tell(worker, r, d, now)

    def _tell(self, worker: str, r: WireResult, d: Dispatch | None, now: float) -> None:
        """Tell the engine; ``d`` is the evaluation's current dispatch (None: already released)."""
        assert r.profile is not None
        told = self.engine.tell(r.eval_id, r.profile)
        if told is Told.ACCEPTED:
            self.checks.told(r.eval_id, worker)
            self.dispatch.release(d)
            self.quota.returned(worker, now)
            self.stats.per_worker[worker] += 1
            self.dispatch.forget(r.eval_id)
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

    def _take(self, worker: str, want: int, now: float) -> tuple[WireTask, ...]:
        if self.dispatch_gate is not None and not self.dispatch_gate():
            return ()
        want = min(want, self.quota.allowance(worker, now))
        if want <= 0:
            return ()
        if self.tail is not None:
            # no more than it simulates in half a deadline at its own pace, so that the last of its
            # tasks is not sent elsewhere while it is still on the first (its batch is a generation)
            pace = self.tail.per_task(worker, self.stats.eval_wall)
            want = min(want, max(1, int(self.dispatch.deadline() / (2 * pace))))
        reqs: list[EvalRequest] = []
        if self.checks.queue and self.quota.standing(worker, now) is not Standing.PROBATION:
            # checks first (a held result holds up the engine), never to a worker on probation, and
            # never held back by the share below: only the workers that did not answer may check
            reqs = self.checks.requests_for(worker, want)
        left = self.engine.generation_left
        if self.tail is not None and left is not None and len(reqs) < want:
            left += len(self.dispatch.redispatch)
            share = self.tail.share(
                worker, want - len(reqs), left, self.stats.workers_alive, now, self.stats.eval_wall
            )
            want = len(reqs) + share
        reqs += self.dispatch.take_redispatched(want - len(reqs), self.checks.held)
        if len(reqs) < want:
            reqs.extend(self.engine.ask(want - len(reqs)))
        if reqs and self.tail is not None:
            self.tail.given(worker, len(reqs), now, self.stats.eval_wall)
        return self.dispatch.issue(reqs, worker, now)

    def _put_back(self, d: Dispatch, reason: str) -> None:
        """``d`` will not be answered (its worker left, refused, was convicted or missed the deadline):
        a checker's task goes back to its check, any other evaluation out again or, out of attempts,
        given up."""
        self.dispatch.expire(d, reason)
        if not self.checks.requeue(d):
            self.dispatch.retry_or_give_up(d.eval_id, d.worker, reason)

    def _sweep_deadlines(self, now: float) -> None:
        self.quota.window = self.dispatch.deadline()
        late = self.dispatch.late(now)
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
                "%d evaluations missed their deadline of %.1f s; re-dispatched",
                len(late),
                self.dispatch.deadline(),
            )
        self.checks.settle_expired(now)

    def _serve_held(self, now: float) -> None:
        """Answer the waiting queries that can have work now, and those whose wait is over. A query
        whose worker may take nothing (quarantined) must not keep the others behind it waiting."""
        waiting: list[HeldQuery] = []
        work_left = True
        while self._held:
            held = self._held[0]
            if not work_left and held.until > now:
                # held in arrival order, each for long_poll: none behind this one is due either (a
                # scan of them all, every turn of the loop, was a cost per worker with 500 waiting)
                break
            self._held.popleft()
            tasks: tuple[WireTask, ...] = ()
            if work_left:
                may_take = self.quota.allowance(held.worker, now) > 0
                tasks = self._take(held.worker, held.want, now)
                work_left = bool(tasks) or not may_take  # none for a worker that may take: none at all
            if tasks or held.until <= now:
                self._reply(
                    held.query, self._work_reply(tasks, held.worker, held=True), held.session, held.seq
                )
            else:
                waiting.append(held)
        self._held.extendleft(reversed(waiting))  # ahead of the rest, as they came

    def _work_reply(self, tasks: tuple[WireTask, ...], worker: str, held: bool = False) -> WorkReply:
        gather = self._gathering(worker)
        if self.tail is not None:
            self.tail.replied(worker, gather)
        return WorkReply(
            self.run_id, self.task_hash, tasks, False, self.want_trajectories, held,
            self.publish_trajectories, self.dispatch.batch, gather,
        )  # fmt: skip

    def _gathering(self, worker: str) -> bool:
        """Nothing more for ``worker`` until the results out are in: a generational optimiser's
        generation is all given out, or the rest of it is the other workers' part (the tail share held
        this one to its own), no evaluation waits to go again and no check waits for it. It then
        keeps its results until its buffer is simulated (WorkReply.gather): a result alone makes no
        work, and each request costs both sides a round trip (docs/protocol.md, "A generation's end")."""
        if self.tail is None:  # the GP: every result makes room for a task
            return False
        return (
            (self.engine.generation_left == 0 or self.tail.gave_part(worker))
            and not self.dispatch.redispatch
            and not self.checks.any_for(worker)
        )

    def _reply(self, q: zenoh.Query, reply: WorkReply, session: Session, seq: int) -> None:
        payload = encode_work_reply(reply)
        while len(payload) > MAX_REPLY_BYTES - 4096 and len(reply.tasks) > 1:  # huge genomes: fewer tasks
            keep = reply.tasks[: len(reply.tasks) // 2]
            for t in reply.tasks[len(keep) :]:
                d = self.dispatch.inflight.get(t.eval_id)
                if d is not None:
                    self._put_back(d, "its work reply would have been too large")
            reply = dataclasses.replace(reply, tasks=keep)
            payload = encode_work_reply(reply)
        try:
            with q:
                q.reply(q.key_expr, session.seal("work-reply", payload, seq))
        except zenoh.ZError as exc:  # defensive: a reply Zenoh refuses; its tasks come back by deadline
            log.debug("reply failed: %s", exc)

    # -- views for progress displays ------------------------------------------------------------------
    @property
    def in_flight(self) -> int:
        return self.dispatch.in_flight

    def in_flight_by_worker(self) -> Counter[str]:
        return self.dispatch.in_flight_by_worker()

    def median_fitness(self) -> float:
        scores = self.engine.queue_scores()
        return float(statistics.median(scores)) if len(scores) else float("nan")


def _resumed_stats(cp: Checkpoint) -> CoordinatorStats:
    """The coordinator's counters of a checkpoint; its workers announce themselves again."""
    stats = cp.farm["stats"]
    if not isinstance(stats, CoordinatorStats):
        raise CheckpointError(f"the checkpoint's farm statistics are a {type(stats).__name__}")
    stats.workers_alive = set()
    stats.started = 0.0  # the old process's clock: this one's starts in run()
    return stats
