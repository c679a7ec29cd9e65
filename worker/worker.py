"""A stateless worker: finds a run on the bus, pulls tasks, simulates them, sends results back.

It needs nothing but what arrives on the bus: the run's task description (fetched once by content
hash and cached) and genomes. Results ride on the next work query, which also asks for more tasks, so
one round trip carries both; the query is sent while the previous task is still being simulated, so
the CPU does not wait for the network.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from farm.auth import NO_SESSION, AuthError, Identity, Session
from farm.bus import Keys, ask, handshake, island_base
from farm.compiled import twins as twins_in_use
from farm.config import ConfigError, task_from_dict
from farm.ratelimit import RateLimitedLog
from farm.task import PhysicsEngine, Task
from farm.termination import Cut, complete_profile
from farm.wire import (
    ENGINE_REFUSAL,
    MAX_REPLY_BYTES,
    MAX_REQUEST_RESULTS,
    RefusedTask,
    WireError,
    WireResult,
    WireTask,
    WireTrajectory,
    WorkReply,
    WorkRequest,
    decode_error,
    decode_task_reply,
    decode_work_reply,
    encode_work_request,
)
from record.feed import digest, encode_trajectories
from record.schemas import encode_wire_trajectory
from sim.engines import missing_engine

log = logging.getLogger("farm.worker")
ISLAND_DWELL = 2.0  # s a worker serves one island of a run of several before it moves to the next
# s without an answer to a work query before a worker asks whether the run's coordinator is still there
RUN_SILENT_LIMIT = 5.0
HELLO_TIMEOUT = 3.0  # s; a stranger that holds hellos costs a worker at most this, between runs
STOP_POLL = 0.1  # s between looks at the stop flag while a work query waits for its answer

Evaluator = Callable[[Task, WireTask, bool], WireResult]
_DecodedReply = tuple[WorkReply, list[RefusedTask]]


def simulate(task: Task, t: WireTask, record: bool) -> WireResult:
    """The real evaluation: PyBullet, with the channel width and the bound that travelled with the
    task; with ``record`` the trajectory comes back too."""
    from sim import evaluate

    r = evaluate(
        task.with_channel_width(t.channel_width), t.genome, record=record, check=not t.complete, bound=t.bound
    )
    traj = WireTrajectory.of(r.trajectory) if r.trajectory is not None else None
    return WireResult(t.eval_id, t.attempt, r.profile, r.wall_time, r.refused, traj)


def fixed_time(seconds: float) -> Evaluator:
    """A stand-in evaluation taking ``seconds`` (benchmarks of the farm itself, not of the physics);
    asked to record, it returns a synthetic trajectory of a complete run's length."""
    synthetic: dict[int, WireTrajectory] = {}

    def run(task: Task, t: WireTask, record: bool) -> WireResult:
        t0 = time.perf_counter()
        if seconds > 0:
            time.sleep(seconds)
        traj = None
        if record:
            n = task.sim.n_steps
            if n not in synthetic:
                rng = np.random.default_rng(n)
                f4 = np.float32
                synthetic[n] = WireTrajectory(
                    (np.arange(1, n + 1) * task.sim.dt).astype(f4),
                    rng.random((n, 3)).astype(f4),
                    rng.random((n, 3)).astype(f4),
                    rng.random((n, 3)).astype(f4),
                )
            traj = synthetic[n]
        # a stand-in that answers the request it was given: its channel and its bound
        width = math.inf if t.complete or not task.channel.enabled else t.channel_width
        bound = math.inf if t.complete else t.bound
        profile = complete_profile(float(len(t.genome)), task.sim.n_steps, width, bound)
        if profile.error > bound:
            profile = dataclasses.replace(profile, cut=Cut.BOUND)
        return WireResult(t.eval_id, t.attempt, profile, time.perf_counter() - t0, None, traj)

    return run


def platform_description() -> str:
    """What a deterministic simulation's result depends on besides its inputs: OS, CPU, Python and the
    numerical libraries. Sent with every work request; each recorded result keeps it, so that a
    verification mismatch between platforms can be told from a fake (coordinator/verify.py)."""
    import platform
    from importlib import metadata

    def version(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "none"

    # the compiled twins give the originals' results to the bit (tests/test_compiled.py); named all
    # the same, so that a difference nobody found yet reads as a platform's, not as a lie
    twins = "compiled" if set(twins_in_use().values()) == {"compiled"} else "pure"
    return (
        f"{platform.system()}-{platform.machine()} python {platform.python_version()} "
        f"pybullet {version('pybullet')} mujoco {version('mujoco')} numpy {np.__version__} twins {twins}"
    )


def _has_subscriber(publisher: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``publisher``: zenoh 1.x returns a MatchingStatus (its stub
    says a bool)."""
    status: object = publisher.matching_status
    return bool(getattr(status, "matching", status))


@dataclass
class WorkerStats:
    evaluations: int = 0
    refused: int = 0
    bad_messages: int = 0
    strangers: int = 0  # coordinator tokens whose run did not prove the run key: ignored
    unverified: int = 0  # replies that did not open with the run's session: dropped
    trajectories_direct: int = 0  # published on the recorder session, past the router
    trajectories_routed: int = 0  # published on the bus session, through the router
    waited: float = 0.0  # s spent with no task to simulate, waiting for a work query's answer
    runs: list[str] = field(default_factory=list)


class Worker:
    """One evaluation slot with its own worker id (and liveliness token) on a shared session."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        identity: Identity,
        run_key: bytes,
        run_filter: str | None = None,
        evaluator: Evaluator = simulate,
        request_timeout: float = 10.0,
        exit_after_run: bool = False,
        platform: str | None = None,
        engine_problem: Callable[[PhysicsEngine], str | None] = missing_engine,
        recorder_session: zenoh.Session | None = None,
    ) -> None:
        self.session = session
        # trajectories go here when a recorder subscribes through it (farm worker --recorder-connect)
        self.recorder_session = recorder_session
        self._direct: dict[str, zenoh.Publisher] = {}  # run -> publisher on recorder_session
        self.engine_problem = engine_problem  # why a task's engine cannot run here (None: it can)
        self.platform = platform_description() if platform is None else platform
        self.keys = keys
        self.identity = identity
        self.worker_id = identity.id
        self.run_key = run_key  # a run is followed only if its coordinator proves it holds this
        self.run_filter = run_filter
        self.evaluator = evaluator
        self.request_timeout = request_timeout
        self.exit_after_run = exit_after_run  # local workers of one coordinator end with its run
        self.stats = WorkerStats()
        self.bad = RateLimitedLog(log)
        self._runs: set[str] = set()
        self._finished: set[str] = set()
        self._unable: set[str] = set()  # runs whose task needs an engine this process lacks
        self._backoff: dict[str, float] = {}
        self._strikes: dict[str, int] = {}
        self._runs_changed = threading.Event()
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}  # run -> the session its coordinator proved itself in
        self._unproven: set[str] = set()  # runs whose last hello found no coordinator holding the key
        self._tasks: dict[str, Task] = {}  # task hash -> description
        self._unsent: dict[str, list[WireResult]] = {}  # results of a run left for a while
        self._eval_time = 0.005  # running mean, seconds; sizes the prefetch
        self._rtt = 0.001
        self._batch = 1  # tasks the coordinator wants us to ask for at a time (WorkReply.batch)
        self._spread = int(hashlib.sha256(self.worker_id.encode()).hexdigest()[:8], 16)  # which island
        self._rotation = 0  # islands moved on from: every worker serves every island in turn

    # -- discovery ----------------------------------------------------------------------------------
    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        run = self.keys.run_of(str(sample.key_expr))
        # --run ID serves that run and its resumed segments (ID-r1, ID-r2: app/resume.py)
        wanted = self.run_filter
        if run is None or (
            wanted is not None and wanted not in (run, island_base(run)) and not run.startswith(f"{wanted}-r")
        ):
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._runs.add(run)
            else:
                self._runs.discard(run)
        self._runs_changed.set()

    def _pick_run(self) -> str | None:
        """The newest run (run ids sort by start time); of a run of several islands, the next island
        in this worker's turn (they start at the one its id falls on and move on every ISLAND_DWELL
        seconds), so that every island still going gets an even share of every worker."""
        now = time.monotonic()
        with self._lock:
            live = [
                r
                for r in self._runs
                if r not in self._finished and r not in self._unable and self._backoff.get(r, 0.0) <= now
            ]
        if not live:
            return None
        newest = island_base(max(live, key=island_base))
        group = sorted(r for r in live if island_base(r) == newest)
        return group[(self._spread + self._rotation) % len(group)]

    def _refresh_runs(self) -> None:
        """Every live coordinator, asked at once (the subscriber may not have seen each token yet)."""
        with contextlib.suppress(zenoh.ZError):
            for reply in self.session.liveliness().get(self.keys.coordinators, timeout=1.0):
                if reply.ok is not None:
                    self._on_coordinator(reply.ok)

    def _group_alive(self, run: str) -> bool:
        """Another island of ``run``'s run is still going."""
        base = island_base(run)
        with self._lock:
            return any(
                island_base(r) == base and r not in self._finished and r not in self._unproven
                for r in self._runs
                if r != run
            )

    def _coordinator_there(self, run: str) -> bool:
        """Whether ``run``'s coordinator token answers a liveliness query now."""
        try:
            replies = self.session.liveliness().get(self.keys.coordinator(run), timeout=1.0)
            return any(r.ok is not None for r in replies)
        except zenoh.ZError:
            return False

    def _run_alive(self, run: str) -> bool:
        with self._lock:
            return run in self._runs and run not in self._finished

    def _penalise(self, run: str) -> None:
        """Leave a misbehaving run alone for a while (0.5 s, doubling up to 30 s), so that a coordinator
        sending garbage cannot capture the worker; other runs are served meanwhile."""
        with self._lock:
            strikes = self._strikes.get(run, 0)
            self._strikes[run] = strikes + 1
            self._backoff[run] = time.monotonic() + min(30.0, 0.5 * 2**strikes)

    # -- serving ------------------------------------------------------------------------------------
    def serve(self, stop: threading.Event) -> None:
        token = self.session.liveliness().declare_token(self.keys.worker(self.worker_id))
        sub = self.session.liveliness().declare_subscriber(
            self.keys.coordinators, self._on_coordinator, history=True
        )
        # The subscriber's history arrives one token at a time: ask for all live coordinators at once
        # first, so that the first pick sees every run there is and the newest wins.
        self._refresh_runs()
        refreshed = time.monotonic()
        try:
            while not stop.is_set():
                run = self._pick_run()
                if run is None:
                    self._runs_changed.wait(0.2)
                    self._runs_changed.clear()
                    if time.monotonic() - refreshed > 2.0:  # a token the subscriber missed
                        self._refresh_runs()
                        refreshed = time.monotonic()
                    continue
                log.info("worker %s serves run %s", self.worker_id, run)
                self.stats.runs.append(run)
                self._serve_run(run, stop)
                if self.exit_after_run and not self._run_alive(run) and not self._group_alive(run):
                    self._refresh_runs()  # islands whose tokens came by another router's link, late
                    if not self._group_alive(run):
                        return
        finally:
            sub.undeclare()
            token.undeclare()

    def _session_for(self, run: str) -> Session | None:
        """The run's session, after a hello if there is none yet; None (the run left alone for a
        while, counted) if no answer proves the coordinator holds the run key: a stranger's token."""
        sealed = self._sessions.get(run)
        if sealed is not None:
            return sealed
        sealed, strangers = handshake(
            self.session, self.keys, run, "worker", self.identity, self.run_key, HELLO_TIMEOUT
        )
        self.stats.unverified += strangers
        with self._lock:
            if sealed is None:
                self._unproven.add(run)
            else:
                self._unproven.discard(run)
        if sealed is None:
            self.stats.strangers += 1
            self.bad.warning(
                "stranger", "run %s: no coordinator there proved it holds the run key; ignored for now", run
            )
            self._penalise(run)
            return None
        self._sessions[run] = sealed
        return sealed

    def _task_for(self, run: str, task_hash: str) -> Task | None:
        """The task named ``task_hash`` by a verified reply: any answer whose description hashes to
        it will do (it is content-addressed), so this query needs no session."""
        if task_hash in self._tasks:
            return self._tasks[task_hash]
        for data, _ in ask(self.session, self.keys.task(run), b"", self.request_timeout):
            if data is None:
                continue
            try:
                _, got_hash, d = decode_task_reply(data)
                if got_hash != task_hash:
                    raise ConfigError(f"a description of task {got_hash[:12]}, not {task_hash[:12]}")
                # the config's own ranges: a description asking for 3e12 steps would exhaust memory
                task = task_from_dict(d, f"run {run}'s task description")
                actual_hash = task.content_hash()
            except ConfigError as exc:
                self.stats.bad_messages += 1
                self.bad.warning("bad-task", "refused a task description: %s", exc)
                continue
            except Exception as exc:  # anything from the bus: a malformed description must not kill us
                self.stats.bad_messages += 1
                self.bad.warning(
                    "bad-task", "run %s sent a task description that cannot be used: %r", run, exc
                )
                continue
            if actual_hash != got_hash:
                self.stats.bad_messages += 1
                self.bad.warning("bad-hash", "run %s: task description does not match its hash", run)
                continue
            self._tasks[got_hash] = task
            return task
        return None

    def _serve_run(self, run: str, stop: threading.Event) -> None:
        if self._session_for(run) is None:
            return
        results = self._unsent.pop(run, [])
        try:
            self._serve_run_loop(run, stop, results)
        finally:
            if results and self._run_alive(run):  # they go with the next request to this run
                self._unsent[run] = results

    def _serve_run_loop(self, run: str, stop: threading.Event, results: list[WireResult]) -> None:
        """``results`` holds the finished results not yet sent; it is changed in place."""
        to_publish: list[bytes] = []  # trajectories for the recorder, put before their results go
        # one island of several: serve it a while, then hand back what is done and move to the next
        move_at = time.monotonic() + ISLAND_DWELL
        try:
            self._serve_run_steps(run, stop, results, to_publish, move_at)
        finally:  # results left for later keep their trajectories' digests: the bytes must go now
            if to_publish:
                self._publish(run, to_publish)
            publisher = self._direct.pop(run, None)  # one per run served: not kept past it
            if publisher is not None:
                with contextlib.suppress(zenoh.ZError):
                    publisher.undeclare()

    def _serve_run_steps(
        self,
        run: str,
        stop: threading.Event,
        results: list[WireResult],
        to_publish: list[bytes],
        move_at: float,
    ) -> None:
        """Serves ``run`` until it is over for this worker: done, gone, misbehaving, or (``move_at``
        passed, another island still going) handed back to move on. Each pass sends the next work query
        if one is due, then simulates a buffered task while the query travels, then acts on its reply."""
        s = _RunSession(run, results, to_publish, self._sessions[run])
        while not stop.is_set() and self._run_alive(run):
            moving = s.leaving or (time.monotonic() >= move_at and self._group_alive(run))
            if moving and s.pending is None and not s.buffer and not s.results and not s.to_publish:
                self._rotation += 1
                return
            low_water = 0 if s.gather else self._low_water()  # gather: the buffer's results go together
            if s.pending is None and (len(s.buffer) <= low_water if not moving else not s.buffer):
                self._send_work_request(s, moving)
            if s.buffer and s.task is not None:
                self._evaluate_buffered(s, s.task)
                got = s.pending.poll() if s.pending is not None else None
            elif s.pending is not None:
                began = time.perf_counter()
                got = s.pending.wait(stop)
                self.stats.waited += time.perf_counter() - began
            else:
                got = None
            if got is None:
                continue
            s.pending = None
            if not self._take_reply(s, got):
                return

    def _send_work_request(self, s: _RunSession, moving: bool) -> None:
        """Sends the finished results with a request for more tasks (none when ``moving`` on); its
        reply is taken later (``s.pending``), so that the query travels while a task is simulated."""
        if s.to_publish:
            self._publish(s.run, s.to_publish)
        want = 0 if moving else max(1, self._prefetch() - len(s.buffer))
        s.in_transit = s.results[:MAX_REQUEST_RESULTS]  # the rest go with the next query
        del s.results[:MAX_REQUEST_RESULTS]
        msg = WorkRequest(s.run, self.worker_id, want, len(s.buffer), tuple(s.in_transit), self.platform)
        payload = s.session.seal("work", encode_work_request(msg))
        s.sent_at = time.perf_counter()
        pending = _PendingQuery(s.session, s.session.sent)
        s.pending = pending
        # every queryable on the key gets the query, a stranger's too: the first reply that opens
        # with the session is the answer, whoever else answers or holds the query (docs/protocol.md)
        self.session.get(
            self.keys.work(s.run, self.worker_id),
            zenoh.handlers.Callback(pending.on_reply, pending.on_drop, indirect=False),
            payload=payload,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.request_timeout,
        )

    def _evaluate_buffered(self, s: _RunSession, task: Task) -> None:
        """Simulates the next buffered task; a trajectory for the recorder waits in ``s.to_publish``
        and its result carries only the trajectory's digest."""
        t = s.buffer.popleft()
        r = self._evaluate(task, t, s.record, checked_when_packed=s.publish)
        tr = r.trajectory
        if s.publish and tr is not None:
            try:
                payload = encode_wire_trajectory(r.eval_id, tr)
            except ValueError as exc:  # not finite, or beyond its column's fixed point: the result goes alone
                self.bad.warning("bad-trajectory", "evaluation %d: trajectory not sent: %s", r.eval_id, exc)
                payload = b""
            r = dataclasses.replace(r, trajectory=None, trajectory_digest=digest(payload) if payload else b"")
            if payload:
                s.to_publish.append(payload)
        s.results.append(r)

    def _take_reply(self, s: _RunSession, answer: _Answer) -> bool:
        """Acts on the work query's answer (the one reply that opened with the session, or none);
        False when serving the run is over (done, gone, refused or misbehaving)."""
        self.stats.unverified += answer.strangers
        if answer.body is None:
            if answer.no_session:  # the coordinator lost our session, or never opened it: hello again
                self._sessions.pop(s.run, None)
                s.results[:0] = s.in_transit
                return False
            return self._unanswered(s)
        s.silent_since = None
        if answer.refused:
            message = decode_error(answer.body)
            self.stats.bad_messages += 1
            # the request as a whole was refused: sending its results again would be refused again
            self.bad.warning("refused", "run %s refused our request: %s", s.run, message)
            self._penalise(s.run)
            return False
        payload = answer.body
        arrived = answer.arrived
        decoded = self._decode_reply(s, payload)
        if decoded is None:
            return False
        work, refused = decoded
        if not work.held and not work.done:  # a held query measured the wait for work, not the network
            self._rtt += (arrived - s.sent_at - self._rtt) * 0.2
        if work.done:
            log.info("run %s is done", s.run)
            with self._lock:
                self._finished.add(s.run)
            return False
        if work.task_hash != s.task_hash:
            decoded = self._switch_task(s, work.task_hash, payload)
            if decoded is None:
                return False
            work, refused = decoded
            assert s.task is not None
            problem = self.engine_problem(s.task.sim.engine)
            if problem is not None:
                self._refuse_run(s, work, refused, problem)
                return True
        self._take_work(s, work, refused)
        return True

    def _refuse_run(self, s: _RunSession, work: WorkReply, refused: list[RefusedTask], problem: str) -> None:
        """The run's task needs an engine this process lacks: every task of the reply is refused with
        the reason (the coordinator sends them to others at once, and a refusal is no lie), the
        refusals go with one last query, and the run is left to the workers that have the engine."""
        log.error(
            "run %s simulates with %s, which this worker cannot: %s",
            s.run,
            s.task.sim.engine if s.task else "?",
            problem,
        )
        reason = ENGINE_REFUSAL + problem
        for t in work.tasks:
            s.results.append(WireResult(t.eval_id, t.attempt, None, 0.0, reason, token=t.token))
        for eval_id, attempt, _, token in refused:
            s.results.append(WireResult(eval_id, attempt, None, 0.0, reason, token=token))
        self.stats.refused += len(work.tasks) + len(refused)
        s.leaving = True
        with self._lock:
            self._unable.add(s.run)

    def _unanswered(self, s: _RunSession) -> bool:
        """The query's results go again with the next one; False when the run has been silent for
        RUN_SILENT_LIMIT and its coordinator's token no longer answers (the run is left)."""
        # no answer that opened (a timeout, or only strangers'): the coordinator is gone or slow; resend
        s.results[:0] = s.in_transit
        s.silent_since = s.silent_since or time.monotonic()
        if time.monotonic() - s.silent_since > RUN_SILENT_LIMIT and not self._coordinator_there(s.run):
            log.info("run %s is silent and its coordinator's token gone: leaving it", s.run)
            with self._lock:  # its token's deletion never reached us (a router that died)
                self._runs.discard(s.run)
            return False
        time.sleep(0.05)
        return True

    def _decode_reply(self, s: _RunSession, payload: bytes) -> _DecodedReply | None:
        """The reply, its genomes checked against the task known so far; None if it cannot be used
        (its query's results then go again, and the run is left alone for a while)."""
        try:
            work, refused = decode_work_reply(payload, s.task.bounds if s.task else None)
            if work.run != s.run:
                raise WireError(f"work reply names run {work.run!r}, we asked {s.run!r}")
        except WireError as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-reply", "dropped a bad work reply from run %s: %s", s.run, exc)
            s.results[:0] = s.in_transit
            self._penalise(s.run)
            return None
        return work, refused

    def _switch_task(self, s: _RunSession, task_hash: str, payload: bytes) -> _DecodedReply | None:
        """Takes the run's task named ``task_hash`` (fetched unless cached) and decodes the reply again
        against it; None, and the run left alone for a while, if the task cannot be had."""
        task = self._task_for(s.run, task_hash)
        if task is None:
            self._penalise(s.run)
            return None
        s.task = task
        s.task_hash = task_hash
        # genomes were validated against no bounds before the task was known: check them now
        return decode_work_reply(payload, task.bounds)

    def _take_work(self, s: _RunSession, work: WorkReply, refused: list[RefusedTask]) -> None:
        """Buffers the reply's tasks and answers its refused ones as refused results."""
        for eval_id, attempt, reason, token in refused:
            self.stats.refused += 1
            self.bad.warning("bad-genome", "refused evaluation %d: %s", eval_id, reason)
            s.results.append(WireResult(eval_id, attempt, None, 0.0, reason, token=token))
        s.record = work.trajectories
        s.publish = work.publish
        self._batch = work.batch
        s.gather = work.gather
        s.buffer.extend(work.tasks)

    def _publish(self, run: str, payloads: list[bytes]) -> None:
        """The trajectories to the run's recorder, in one put (BLOCK: a recorder that falls behind
        slows the workers down rather than losing them): straight to it on the recorder session when
        a subscriber is there, else through the router, so that none is put where nobody hears it."""
        key = self.keys.trajectory(run, self.worker_id)
        message = encode_trajectories(run, self.worker_id, payloads)
        try:
            direct = self._direct_publisher(run, key)
            if direct is not None and _has_subscriber(direct):
                direct.put(message)
                self.stats.trajectories_direct += len(payloads)
            else:
                self.session.put(key, message, congestion_control=zenoh.CongestionControl.BLOCK)
                self.stats.trajectories_routed += len(payloads)
        except zenoh.ZError as exc:  # the recorder counts them missing
            log.warning("could not publish %d trajectories: %s", len(payloads), exc)
        payloads.clear()

    def _direct_publisher(self, run: str, key: str) -> zenoh.Publisher | None:
        if self.recorder_session is None:
            return None
        publisher = self._direct.get(run)
        if publisher is None:
            publisher = self._direct[run] = self.recorder_session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return publisher

    def _evaluate(
        self, task: Task, t: WireTask, record: bool, checked_when_packed: bool = False
    ) -> WireResult:
        """The answer to ``t``, carrying its token (the coordinator takes no answer without it). A
        trajectory that is not finite is dropped here, unless it is to be packed for the recorder
        (``checked_when_packed``), whose packing refuses it anyway (6 us a trajectory saved)."""
        try:
            r = dataclasses.replace(self.evaluator(task, t, record), token=t.token)
        except Exception as exc:  # a crash of one simulation must not take the worker down
            log.exception("evaluation %d failed", t.eval_id)
            return WireResult(t.eval_id, t.attempt, None, 0.0, f"evaluation failed: {exc}", token=t.token)
        self.stats.evaluations += 1
        self._eval_time += (r.wall_time - self._eval_time) * 0.1
        if r.error is not None:  # a diverged simulation: reported as refused, never sent as a number
            return WireResult(r.eval_id, r.attempt, None, r.wall_time, r.error, token=r.token)
        if (
            r.trajectory is not None
            and not checked_when_packed
            and not all(np.isfinite(col).all() for col in r.trajectory.columns())
        ):
            self.bad.warning("bad-trajectory", "evaluation %d: trajectory not finite, not sent", t.eval_id)
            r = dataclasses.replace(r, trajectory=None)
        return r

    def _pipelined(self) -> bool:
        # Asking ahead hides the round trip but holds a task that another, idle worker could run:
        # worth it only while the round trip is a noticeable part of an evaluation.
        return self._rtt > 0.02 * self._eval_time

    def _cover(self) -> int:
        """Tasks that cover a round trip with local work (2 to 64), or just one."""
        if not self._pipelined():
            return 1
        return int(min(64, max(2, math.ceil(2 * self._rtt / max(self._eval_time, 1e-5)) + 1)))

    def _low_water(self) -> int:
        """Ask again when the buffer is down to this; 0 waits until the last task is done."""
        return max(1, self._cover() // 2) if self._pipelined() else 0

    def _prefetch(self) -> int:
        """Tasks to hold: the cover, or the low water plus the batch the coordinator asks for."""
        return max(self._cover(), self._low_water() + self._batch)


@dataclass
class _Answer:
    """What one work query got: the body of the reply that opened (``refused``: the coordinator's
    sealed refusal), or none; with its arrival time, the unsealed "hello first" and the strangers."""

    body: bytes | None
    arrived: float
    refused: bool = False
    no_session: bool = False
    strangers: int = 0


class _PendingQuery:
    """The answer to one work query, taken from Zenoh's thread with its arrival time (the loop may be
    busy simulating when it arrives, and the round-trip estimate must not include that). Replies are
    opened there: the first that opens with the session for this request is the answer, at once (a
    stranger holding the query delays nothing); the rest are counted and dropped."""

    def __init__(self, session: Session, seq: int) -> None:
        self.session = session
        self.seq = seq
        self._box: queue.SimpleQueue[_Answer] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._answered = False
        self._no_session = False
        self._strangers = 0

    def on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:  # an error: the coordinator's unsealed "hello first", Zenoh's or a stranger's
            err = reply.err.payload.to_bytes() if reply.err is not None else b""
            with self._lock:
                self._no_session |= decode_error(err) == NO_SESSION
            return
        data = reply.ok.payload.to_bytes()
        for kind, refused in (("work-reply", False), ("work-error", True)):
            try:
                _, body = self.session.open(kind, data, reply_to=self.seq, max_body=MAX_REPLY_BYTES)
            except AuthError:
                continue
            with self._lock:
                if self._answered:
                    return
                self._answered = True
                strangers = self._strangers
            self._box.put(_Answer(body, time.perf_counter(), refused, strangers=strangers))
            return
        with self._lock:
            self._strangers += 1

    def on_drop(self) -> None:  # the query is over; after an answer this marker is never read
        with self._lock:
            if self._answered:
                return
            answer = _Answer(
                None, time.perf_counter(), no_session=self._no_session, strangers=self._strangers
            )
        self._box.put(answer)

    def poll(self) -> _Answer | None:
        try:
            return self._box.get_nowait()
        except queue.Empty:
            return None

    def wait(self, stop: threading.Event) -> _Answer | None:
        """The answer, or None once ``stop`` is set: a stopped worker must not sit out the query's
        timeout (10 s) for a coordinator that will not answer, one that is closing, say."""
        while not stop.is_set():
            try:
                return self._box.get(timeout=STOP_POLL)
            except queue.Empty:
                continue
        return None


@dataclass
class _RunSession:
    """What serving one run holds from one work query to the next (Worker._serve_run_steps)."""

    run: str
    results: list[WireResult]  # finished and not yet sent: the caller's list, changed in place
    to_publish: list[bytes]  # trajectories for the recorder, put before their results go
    session: Session  # the run's: every query is sealed with it, every reply must open with it
    buffer: deque[WireTask] = field(default_factory=deque)  # tasks given and not yet simulated
    in_transit: list[WireResult] = field(default_factory=list)  # the results the pending query carries
    pending: _PendingQuery | None = None  # the outstanding work query's reply handler
    sent_at: float = 0.0  # when it was sent (perf_counter)
    task: Task | None = None  # the run's task, as last named by a reply
    task_hash: str | None = None
    record: bool = False  # trajectories wanted back (WorkReply.trajectories)
    publish: bool = False  # and put on the bus for the recorder (WorkReply.publish)
    silent_since: float | None = None  # since when no work query of this run was answered
    leaving: bool = False  # its task cannot run here: its refusals go with one last query
    gather: bool = False  # the last reply's WorkReply.gather: ask again only with the buffer simulated
