"""The farm over real Zenoh sessions on loopback: a coordinator (router) and worker processes."""

import contextlib
import dataclasses
import logging
import math
import signal
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey
from farmkit import (
    TEST_RUN_KEY,
    RunningCoordinator,
    ScriptedWorker,
    WorkerProcess,
    free_port,
    say_hello,
    small_config,
    wait_until,
)

from farm.auth import Session, answer_hello, new_identity
from farm.bus import Keys, ask_sealed, session_config
from farm.genome import instruction_genome
from farm.termination import complete_profile
from farm.wire import (
    MAX_REPLY_BYTES,
    PROTOCOL_VERSION,
    TOKEN_BYTES,
    WireResult,
    WireTask,
    WorkReply,
    WorkRequest,
    encode_work_reply,
    encode_work_request,
    result_to_list,
)

N = small_config().task.sim.n_steps  # steps of the task in configs/smoke.toml


@pytest.fixture
def workers(tmp_path):
    started = []

    def start(endpoint, *extra):
        w = WorkerProcess(endpoint, tmp_path / f"worker{len(started)}.log", *extra)
        started.append(w)
        return w

    yield start
    for w in started:
        if w.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                w.signal(signal.SIGCONT)
        w.stop()


def check_complete(run, summary, cfg):
    st = summary.engine.stats
    assert st.tournaments == cfg.engine.max_tournaments
    assert summary.evaluations == st.evaluations > 2 * cfg.engine.max_tournaments
    assert summary.best_fitness < float("inf")


class KeyedFake:
    """A coordinator of a run of its own that holds the run key (a buggy one, not a stranger): it
    answers hellos, then each work query with ``body(count)`` sealed, and task queries with ``task``."""

    def __init__(self, session, run, body, task=None):
        self.run, self.body, self.task = run, body, task
        self.own = X25519PrivateKey.generate()
        self.sessions = {}
        self.asked = 0
        keys = Keys()
        self.decls = [
            session.declare_queryable(keys.hellos(run), self._hello, complete=True),
            session.declare_queryable(keys.works(run), self._work, complete=True),
            session.liveliness().declare_token(keys.coordinator(run)),
        ]
        if task is not None:
            self.decls.append(session.declare_queryable(keys.task(run), self._task, complete=True))

    def _hello(self, q):
        with q:
            session, answer = answer_hello(self.run, q.payload.to_bytes(), self.own, TEST_RUN_KEY)
            self.sessions[session.member] = session
            q.reply(q.key_expr, answer)

    def _work(self, q):
        self.asked += 1
        session = self.sessions[Keys().member_of(str(q.key_expr))]
        seq, _ = session.open("work", q.payload.to_bytes())
        with q:
            q.reply(q.key_expr, session.seal("work-reply", self.body(self.asked), seq))

    def _task(self, q):
        with q:
            q.reply(q.key_expr, self.task(self.asked))

    def close(self):
        for d in self.decls:
            d.undeclare()


def test_two_workers_complete_a_run_sharing_the_work(workers):
    # the dispatch accounting below is one dispatch per evaluation: no checks (tests/test_verify.py)
    cfg = small_config(250, verify_bests=False, verify_fraction=0.0)
    run = RunningCoordinator(cfg).start()
    try:
        a, b = workers(run.endpoint), workers(run.endpoint)
        summary = run.finish()
        check_complete(run, summary, cfg)
        fs = summary.stats
        assert len(fs.workers_seen) == 2
        assert all(n > 50 for n in fs.per_worker.values()), fs.per_worker
        assert fs.duplicates == fs.redispatched == fs.bad_messages == 0
        # each genome went to exactly one worker: nothing was sent twice, some were still out at the end
        assert fs.dispatched == summary.evaluations + run.coordinator.in_flight
    finally:
        run.close()
    for w in (a, b):
        assert "Traceback" not in w.stop()


def test_sigkill_of_a_worker_mid_run_redispatches_its_evaluations(workers):
    # no checks: a checker's lost dispatch goes back to its check, not out again (tests/test_verify.py);
    # on a loaded machine the slower worker once held nothing but checks when it was killed
    cfg = small_config(300, verify_bests=False, verify_fraction=0.0)
    run = RunningCoordinator(cfg)
    run.end_when(lambda: run.coordinator.stats.lost_workers >= 1).start()
    try:
        victim = workers(run.endpoint)
        workers(run.endpoint)
        told = run.coordinator.stats.per_worker
        wait_until(lambda: len(told) == 2 and min(told.values()) >= 10, what="both workers at work")
        victim.signal(signal.SIGKILL)
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert summary.stats.lost_workers == 1
        assert summary.stats.redispatched >= 1
        assert summary.engine.stats.lost == 0  # re-dispatched, not lost
    finally:
        run.close()


def test_a_stopped_worker_misses_its_deadline_and_its_late_results_are_dropped(workers):
    cfg = small_config(300, min_deadline=0.5, deadline_factor=1.0)
    run = RunningCoordinator(cfg)
    # on a fast day the 300 tournaments were over before the stopped worker woke up
    run.end_when(lambda: run.coordinator.stats.duplicates >= 1).start()
    try:
        # a long lease, so that only the deadline can notice the stopped worker
        sleeper = workers(run.endpoint, "--lease-ms", "20000")
        wait_until(lambda: run.evaluations > 40, what="evaluations")
        # stopped before the second starts: alone, a fast day's worker could spend the budget in the
        # second or so a new worker takes to join, and then hold nothing to miss
        sleeper.signal(signal.SIGSTOP)
        workers(run.endpoint)
        wait_until(lambda: run.coordinator.stats.deadline_misses >= 1, what="a missed deadline")
        time.sleep(0.5)
        sleeper.signal(signal.SIGCONT)
        wait_until(
            lambda: run.coordinator.stats.duplicates >= 1 or not run.thread.is_alive(), what="late results"
        )
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert summary.stats.duplicates >= 1
        assert summary.stats.redispatched >= 1
    finally:
        run.close()


def test_a_worker_started_mid_run_gets_work(workers):
    cfg = small_config(300)
    run = RunningCoordinator(cfg)
    per_worker = run.coordinator.stats.per_worker
    run.end_when(lambda: len(per_worker) == 2 and min(per_worker.values()) > 10).start()
    try:
        first = workers(run.endpoint)
        wait_until(lambda: run.evaluations > 80, what="evaluations by the first worker")
        # held while the second starts: alone, a fast day's first worker spent the budget in the second
        # or so a new worker takes to join (a CI run saw the newcomer get 3 results)
        first.signal(signal.SIGSTOP)
        try:
            workers(run.endpoint)
            wait_until(lambda: len(per_worker) == 2, what="results from the second worker")
        finally:
            first.signal(signal.SIGCONT)
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert len(summary.stats.per_worker) == 2 and min(summary.stats.per_worker.values()) > 10
    finally:
        run.close()
    assert first.proc.poll() is None  # still serving, ready for the next run


def test_a_worker_started_before_the_coordinator_picks_the_run_up(workers):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    early = workers(endpoint)
    time.sleep(1.5)  # it is waiting for a router that is not there yet
    cfg = small_config(150)
    run = RunningCoordinator(cfg, listen=endpoint).start()
    try:
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert summary.stats.workers_seen and sum(summary.stats.per_worker.values()) == summary.evaluations
    finally:
        run.close()
    assert "no coordinator reachable yet" in early.stop()


BAD_REQUESTS = [
    b"\xc1 not msgpack",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 99, "run": "x"}),
    msgpack.packb(
        {"v": PROTOCOL_VERSION, "run": "another-run", "worker": "w", "want": 1, "buffered": 0, "results": []}
    ),
    msgpack.packb({"v": PROTOCOL_VERSION, "worker": "w", "want": 1, "buffered": 0, "results": []}),
    msgpack.packb(
        {"v": PROTOCOL_VERSION, "run": None, "worker": "w", "want": "many", "buffered": 0, "results": []}
    ),
]


def test_bad_messages_to_a_running_coordinator_are_dropped_and_counted(workers):
    cfg = small_config(250)
    run = RunningCoordinator(cfg)
    sent = threading.Event()  # the run goes on until every bad message has been asked
    run.end_when(sent.is_set).start()
    rogue = zenoh.open(session_config("client", connect=[run.endpoint]))
    try:
        workers(run.endpoint)
        wait_until(lambda: run.evaluations > 20, what="evaluations")
        run_id = run.coordinator.run_id
        # a member (it said hello with the run key) whose requests are malformed
        me = new_identity("rogue")
        sealed = say_hello(rogue, run_id, me)
        work = Keys().work(run_id, me.id)

        def ask(body):
            return ask_sealed(rogue, work, sealed, "work", body, 5.0, MAX_REPLY_BYTES)

        errors = [ask(payload).error for payload in BAD_REQUESTS]
        # results for evaluations nobody asked for, with the right run id: counted as unknown
        token = bytes(TOKEN_BYTES)
        unknown = {
            "v": PROTOCOL_VERSION,
            "run": run_id,
            "worker": me.id,
            "platform": "",
            "want": 0,
            "buffered": 1,
            "results": [result_to_list(WireResult(10**9, 0, complete_profile(1.0, N), 0.1, token=token))],
        }
        ask(msgpack.packb(unknown))
        # a NaN result beside a good one: only the bad result is dropped, the request is answered
        nan = result_to_list(WireResult(10**9 + 1, 0, complete_profile(float("nan"), N), 0.1, token=token))
        answered = ask(msgpack.packb({**unknown, "results": [nan]}))
        # another member's id in the request: refused, its session is its own
        impostor = ask(msgpack.packb({**unknown, "worker": "someone-else-0123456789abcdef"}))
        # no session at all: the one unsealed answer is "hello first"
        stranger = [
            r.err is not None for r in rogue.get(Keys().work(run_id, "x-0"), payload=b"hi", timeout=5)
        ]
        sent.set()
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert all(errors), errors  # each got a sealed refusal naming the problem
        assert "protocol version 99" in errors[2] and "not valid msgpack" in errors[0]
        assert answered.body is not None and answered.error is None
        assert impostor.error is not None and "someone-else" in impostor.error
        assert stranger == [True] and summary.stats.unauthenticated >= 1
        assert summary.stats.bad_messages == len(BAD_REQUESTS) + 2
        assert summary.stats.unknown_results == 1
    finally:
        rogue.close()
        run.close()


def test_a_worker_survives_a_coordinator_that_sends_garbage(workers, tmp_path):
    """A newer run whose coordinator answers with garbage, then with a genome that fails validation:
    the worker drops what it cannot use, counts it, and goes on serving the real run."""
    cfg = small_config(200)
    run = RunningCoordinator(cfg).start()
    fake = zenoh.open(session_config("client", connect=[run.endpoint]))
    fake_run = "29991231T000000-bogus"  # sorts after every real run: the worker tries it first
    bad_genome = instruction_genome([(7, 0.0, 1.0, 1.0)])  # joint 7 does not exist
    good_task_hash = cfg.task.content_hash()
    bad_task = WireTask(1, 0, 0.1, False, 0, bad_genome, token=bytes(TOKEN_BYTES))
    answers = [
        b"\xc1 garbage",
        msgpack.packb({"v": 99}),
        encode_work_reply(WorkReply(fake_run, "broken-task", (), False)),  # its description is malformed
        encode_work_reply(WorkReply(fake_run, good_task_hash, (bad_task,), False)),
    ]

    def task(asked):
        from farm.wire import encode_task_reply

        if asked <= 3:
            broken = {**cfg.task.to_dict(), "leg": [1, 2]}
            return encode_task_reply(fake_run, "broken-task", broken)
        return encode_task_reply(fake_run, good_task_hash, cfg.task.to_dict())

    bogus = KeyedFake(fake, fake_run, lambda asked: answers[min(asked, len(answers)) - 1], task)
    try:
        w = workers(run.endpoint)
        summary = run.finish()
        check_complete(run, summary, cfg)
        # it comes back to the fake run after each back-off, and survives every answer
        wait_until(lambda: bogus.asked >= 4, timeout=60, what="four tries of the fake run")
        time.sleep(0.5)
        log = w.stop()
        assert "dropped a bad work reply" in log and "refused evaluation 1" in log
        assert "refused a task description: run 29991231T000000-bogus's task description: [leg]" in log
        assert "Traceback" not in log
    finally:
        bogus.close()
        fake.close()
        run.close()


def test_lost_individuals_are_replaced_and_the_run_completes(tmp_path):
    """A worker refuses a quarter of its tasks; with one attempt each, every refusal is a loss. Far
    more are lost than population - queue, which used to leave the queue unfillable for good."""
    cfg = small_config(150, max_attempts=1)
    run = RunningCoordinator(cfg).start()

    def answer(task):
        if task.eval_id % 4 == 0:
            return "refused on purpose"
        return complete_profile(float(len(task.genome)), N, np.inf if task.complete else task.channel_width)

    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, answer).start()
    try:
        summary = run.finish(timeout=60)
        st = summary.engine.stats
        assert st.tournaments == 150 and st.stalled is None
        assert st.lost == st.replaced > cfg.engine.population - cfg.engine.queue_capacity
        assert len(summary.engine.individuals) == cfg.engine.population
        assert summary.stats.rejected == st.lost
    finally:
        liar.close()
        run.close()


def test_a_run_whose_every_task_is_refused_stops_with_a_clear_reason():
    cfg = small_config(150, max_attempts=2)
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_consecutive_losses=40))
    run = RunningCoordinator(cfg).start()
    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, lambda task: "I refuse everything").start()
    try:
        summary = run.finish(timeout=60)  # it ends, it does not loop
        st = summary.engine.stats
        assert st.stalled is not None and "the last 40 evaluations were all lost" in st.stalled
        assert st.lost == 40 and st.evaluations == 0 and summary.stats.rejected == 80
    finally:
        liar.close()
        run.close()


def test_the_live_panel_on_a_terminal_screen(caplog):
    """The panel as a terminal shows it (rich writes to an emulated VT100 screen): log lines above
    it, once each, the panel's title once, the progress towards the run's limit, the workers."""
    import io
    import logging

    import pyte
    from rich.console import Console

    from app.progress import Progress

    cfg = small_config(40)
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_evaluations=60))
    session = zenoh.open(session_config("peer", ["tcp/127.0.0.1:0"]))
    try:
        from coordinator.coordinator import Coordinator

        c = Coordinator(cfg, session, "run-x", run_key=TEST_RUN_KEY)
        out = io.StringIO()
        console = Console(file=out, force_terminal=True, width=110, height=60, color_system=None)
        panel = Progress(console=console)
        log = logging.getLogger("farm.coordinator")
        c.stats.started = time.monotonic() - 30
        for i in range(3):
            for r in c.engine.ask(8):
                c.engine.tell(r.eval_id, complete_profile(1.0 + len(r.genome) / 100, N))
            c.stats.workers_seen.add(f"w{i}")
            c.stats.workers_alive.add(f"w{i}")
            c.stats.per_worker[f"w{i}"] += 8
            panel(c)
            log.warning("worker w%d joined", i)
        panel(c)
        panel.live.refresh()
        panel.stop()
    finally:
        session.close()
    screen = pyte.Screen(110, 60)
    pyte.Stream(screen).feed(out.getvalue().replace("\n", "\r\n"))
    text = "\n".join(line.rstrip() for line in screen.display)
    assert text.count("legfarm coordinator") == 1
    assert [text.count(f"worker w{i} joined") for i in range(3)] == [1, 1, 1]
    assert text.index("worker w2 joined") < text.index("legfarm coordinator")  # above the panel
    assert "40% of the evaluations" in text and "ETA 0:45" in text  # 24 of 60 in 30 s: 45 s to go
    assert "best fitness" in text and "mm RMS" in text and "channel          10.0 cm" in text
    assert "w2      alive        8" in text


def test_without_a_terminal_the_panel_is_a_status_line():
    from app.progress import Progress

    cfg = small_config(40)
    session = zenoh.open(session_config("peer", ["tcp/127.0.0.1:0"]))
    try:
        from coordinator.coordinator import Coordinator

        c = Coordinator(cfg, session, "run-x", run_key=TEST_RUN_KEY)
        eng = c.engine
        while not eng.done():
            for r in eng.ask(8):
                eng.tell(r.eval_id, complete_profile(1.0 + len(r.genome) / 100, N))
        lines = []
        Progress(echo=lines.append, line_every=0.0)(c)
        st = eng.stats
        assert len(lines) == 1 and st.cache_hits > 0 and f"cache hits {st.cache_hits}" in lines[0]
        rms = cfg.task.rms_mm(st.best_fitness)
        assert (
            f"({rms:.1f} mm RMS)" in lines[0]
            and "by the bound" in lines[0]
            and "100% of the tournaments" in lines[0]
        )
    finally:
        session.close()


def test_a_result_for_another_channel_or_bound_than_its_request_is_dropped(workers):
    """A worker claims a run cut by a channel of 1e-9 m: consistent in itself, so the wire accepts
    it, but not the run its request asked for; told, it would drag the rank width to nothing."""
    from farm.termination import Cut, ErrorProfile

    cfg = small_config(120, max_attempts=2, min_deadline=0.5)
    run = RunningCoordinator(cfg).start()

    def answer(task):
        if task.eval_id % 3 == 0 and not task.complete:
            return ErrorProfile(N, 1, 1.0, Cut.CHANNEL, 1e-9, task.bound, (0,), (1.0,), (1.0,))
        return complete_profile(float(len(task.genome)), N, np.inf if task.complete else task.channel_width)

    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, answer).start()
    workers(run.endpoint)  # an honest one beside it: the liar's tasks expire, and it is quarantined
    try:
        summary = run.finish(timeout=90)
        assert summary.stats.bad_messages > 0 and summary.engine.stats.tournaments == 120
        assert summary.engine.rank_width >= cfg.engine.channel_min
    finally:
        liar.close()
        run.close()


def test_a_worker_refuses_a_task_description_out_of_range_and_serves_the_real_run(workers):
    """dt = 1e-12 asks for 3e12 steps a run: the worker would run out of memory. It applies the
    config loader's ranges, says what is wrong, and goes on with the real run."""
    from farm.wire import encode_task_reply

    cfg = small_config(150)
    run = RunningCoordinator(cfg).start()
    fake = zenoh.open(session_config("client", connect=[run.endpoint]))
    keys = Keys()
    fake_run = "29991231T000000-greedy"
    greedy = {**cfg.task.to_dict(), "sim": {**cfg.task.to_dict()["sim"], "dt": 1e-12}}

    bogus = KeyedFake(
        fake,
        fake_run,
        lambda asked: encode_work_reply(WorkReply(fake_run, "greedy", (), False)),
        lambda asked: encode_task_reply(fake_run, "greedy", greedy),
    )
    try:
        # the worker picks the newest run it knows when it starts, so it usually meets the greedy one
        # first; on a loaded machine it may see the real run first and meet the greedy one when the real
        # run ends. Either way it must refuse the description and serve the real run to the end.
        def greedy_known():
            got = run.session.liveliness().get(keys.coordinator(fake_run), timeout=1.0)
            return any(r.ok is not None for r in got)

        wait_until(greedy_known, what="the greedy run's token at the router")
        w = workers(run.endpoint)
        summary = run.finish()
        check_complete(run, summary, cfg)
        refusal = f"[sim] dt: t_end / dt = {round(cfg.task.sim.t_end / 1e-12)} steps, more than the 1,000,000"
        wait_until(lambda: refusal in w.log.read_text(), timeout=20, what="the worker's refusal")
        log = w.stop()
        assert "Traceback" not in log
    finally:
        bogus.close()
        fake.close()
        run.close()


def test_a_stranger_cannot_fake_results_or_speak_as_another_worker(workers):
    """The attack of the trust issue: a peer that was never given a task sends fitness 0 for the
    evaluations near the front, again and again, under its own id (it has a session: results without
    their tasks' tokens are forged) and under a real worker's (it has no session of that id: dropped
    unopened). None of it counts: the best is what the real worker simulated."""
    cfg = small_config(200)
    run = RunningCoordinator(cfg).start()
    stranger = zenoh.open(session_config("client", connect=[run.endpoint]))
    run_id = run.coordinator.run_id
    me = new_identity("stranger")
    sealed = say_hello(stranger, run_id, me)
    try:
        workers(run.endpoint)
        wait_until(lambda: run.coordinator.stats.workers_alive, what="a worker")
        victim = next(iter(run.coordinator.stats.workers_alive))
        forged_sent = unanswered = 0
        while run.thread.is_alive() and forged_sent < 2000:
            front = run.evaluations
            fake = tuple(
                WireResult(i, a, complete_profile(0.0, N), 0.001, token=bytes(TOKEN_BYTES))
                for i in range(max(0, front - 20), front + 30)
                for a in range(2)
            )[:64]
            forged_sent += len(fake)
            for worker in (me.id, victim):
                body = encode_work_request(WorkRequest(run_id, worker, 0, 1, fake))
                got = ask_sealed(
                    stranger, Keys().work(run_id, worker), sealed, "work", body, 5.0, MAX_REPLY_BYTES
                )
                unanswered += worker == victim and got.body is None and got.error is None
            time.sleep(0.05)
        summary = run.finish()
        check_complete(run, summary, cfg)
        assert summary.best_fitness > 0.0  # no forged zero got in
        assert summary.stats.forged > 0 and summary.stats.unauthenticated > 0 and unanswered > 0
        assert victim in summary.stats.per_worker and me.id not in summary.stats.per_worker
        assert sum(summary.stats.per_worker.values()) == summary.evaluations
    finally:
        stranger.close()
        run.close()


def test_a_late_answer_to_an_earlier_dispatch_still_counts_and_a_swapped_token_does_not():
    """Tokens of earlier attempts stay valid, so a slow worker's answer is not taken for a forgery
    once its task was sent elsewhere too; a token only answers the dispatch to the worker it went to."""
    from coordinator.coordinator import Coordinator
    from coordinator.events import Told

    cfg = small_config(50, verify_bests=False, verify_fraction=0.0)  # no result held for a check here
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        told = []
        c.subscribe(lambda kind, payload: told.append(payload[2]) if kind == "result" else None)
        (first,) = c._take("slow-worker", 1, 0.0)
        c._put_back(c.dispatch.inflight[first.eval_id], "deadline")
        (again,) = c._take("fast-worker", 1, 1.0)
        assert (again.eval_id, again.attempt) == (first.eval_id, 1) and again.token != first.token

        def answer(task, token):
            width = np.inf if task.complete else task.channel_width
            return WireResult(task.eval_id, task.attempt, complete_profile(1.0, N, width), 0.01, token=token)

        c._on_result("fast-worker", answer(first, first.token), 2.0)  # the slow worker's token
        c._on_result("slow-worker", answer(first, again.token), 2.0)  # the fast worker's token
        assert c.stats.forged == 2 and told == []
        c._on_result("slow-worker", answer(first, first.token), 2.0)  # the late, honest answer
        c._on_result("fast-worker", answer(again, again.token), 2.0)  # the second, now a duplicate
        assert c.stats.forged == 2 and told == [Told.ACCEPTED, Told.DUPLICATE]
        assert c.stats.per_worker == {"slow-worker": 1}
    finally:
        session.close()


def test_a_worker_that_takes_tasks_and_never_answers_is_quarantined_and_the_run_goes_on(workers):
    from coordinator.quota import START_ALLOWANCE, STRIKES

    cfg = small_config(1200, min_deadline=0.3, deadline_factor=1.0)  # long enough for 8 strikes
    run = RunningCoordinator(cfg).start()
    hole = ScriptedWorker(run.endpoint, run.coordinator.run_id, lambda task: None, name="hole").start()
    try:
        workers(run.endpoint)
        summary = run.finish()
        assert summary.engine.stats.tournaments == 1200 and summary.best_fitness < float("inf")
        assert summary.stats.quarantines >= 1
        # it asked for 8 tasks a query, all run long: without the quota it would have held hundreds.
        # With it: 8, 4, 2, then one a sweep until quarantine, then one per probation
        assert hole.tasks <= 2 * START_ALLOWANCE + STRIKES + summary.stats.quarantines
        assert summary.stats.per_worker[hole.name] == 0
        assert run.coordinator.quota.standing(hole.name, run.coordinator.clock()).value in (
            "quarantined",
            "probation",
        )
    finally:
        hole.close()
        run.close()


class FakeQuery:
    """What Coordinator._reply uses of a zenoh.Query: the replies it got."""

    key_expr = "k"

    def __init__(self):
        self.replies = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def reply(self, key, payload):
        self.replies.append(payload)


def test_a_quarantined_workers_waiting_query_does_not_hold_up_the_others():
    """Held queries are served in order; one whose worker may take nothing is passed over."""
    from coordinator.coordinator import Coordinator, HeldQuery
    from coordinator.quota import STRIKES

    cfg = small_config(50)
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        for k in range(STRIKES):  # the hole takes tasks and lets every one expire
            c.quota.dispatched("hole", 1)
            c.quota.expired("hole", 0.1 * k)
        assert c.quota.allowance("hole", 1.0) == 0
        hole, honest = FakeQuery(), FakeQuery()
        sealed = Session(bytes(32), "any", "worker")
        c._held.extend(
            [HeldQuery(hole, "hole", 8, 10.0, sealed, 1), HeldQuery(honest, "honest", 8, 10.0, sealed, 2)]
        )
        c._serve_held(1.0)
        assert hole.replies == [] and len(honest.replies) == 1  # honest got its tasks at once
        assert [h.worker for h in c._held] == ["hole"]
        c._serve_held(10.0)  # the hole's wait ends with an empty answer
        assert len(hole.replies) == 1 and not c._held
    finally:
        session.close()


def test_with_no_work_to_give_only_the_held_queries_that_are_due_are_looked_at():
    """Held queries are answered at their deadline, in order; with no work, those not due yet are
    not gone through one by one every turn of the loop (with 500 workers waiting, that was a cost
    per worker for each burst of results)."""
    from coordinator.coordinator import Coordinator, HeldQuery

    looked = [0]

    class Deadline(float):  # counts how often the loop compares it with the clock
        def __gt__(self, other):
            looked[0] += 1
            return float(self) > other

        def __le__(self, other):
            looked[0] += 1
            return float(self) <= other

    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(small_config(50), session, "unit-run", run_key=TEST_RUN_KEY)
        c._take = lambda worker, want, now: ()  # the engine has nothing to hand out
        sealed = Session(bytes(32), "any", "worker")
        queries = [FakeQuery() for _ in range(200)]
        c._held.extend(HeldQuery(q, f"w{i}", 1, Deadline(10.0 + i), sealed, i) for i, q in enumerate(queries))
        looked[0] = 0
        c._serve_held(5.0)  # none due
        assert looked[0] <= 3 and len(c._held) == 200
        c._serve_held(10.0 + 49.5)  # the first fifty are due
        assert [len(q.replies) for q in queries] == [1] * 50 + [0] * 150
        assert [h.worker for h in c._held] == [f"w{i}" for i in range(50, 200)]  # the rest, in order
        assert looked[0] <= 3 + 2 * 51
    finally:
        session.close()


def test_a_busy_coordinator_asks_workers_for_batches_and_queries_drop(workers):
    """Past [farm] query_rate results a second, workers are asked to take several tasks per query;
    the same run with no limit needs about a query per evaluation."""
    counts = {}
    for rate in (1e9, 20.0):
        # long enough that most of it runs past the first second, when the batch is first adapted
        cfg = small_config(900, query_rate=rate, verify_bests=False, verify_fraction=0.0)
        cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, population=200))
        run = RunningCoordinator(cfg).start()
        try:
            w = workers(run.endpoint, "--fake-eval-time", "0.01", "--slots", "4")
            summary = run.finish(timeout=120)
            counts[rate] = (summary.stats.queries, summary.evaluations, run.coordinator.dispatch.batch)
        finally:
            run.close()
        assert "Traceback" not in w.stop()
    # queries per evaluation: about 1 without a limit on an idle machine (0.96 here), less under load
    # (a longer round trip makes workers prefetch: 0.74 seen while the suite ran); about a third
    # with the limit on an idle machine (0.34), up to two thirds under load (0.66 against 0.93 in a
    # CI run); compared within the run, so that the machine's load cancels. The runs were of 300
    # tournaments, most of them before the batch's first adaptation a second in, and a loaded CI run
    # failed (0.63 against 0.58); of 900 they give 0.28 against 1.0 with a core kept busy beside them
    queries, evaluations, batch = counts[1e9]
    unlimited = queries / evaluations
    assert batch == 1 and unlimited > 0.5, counts
    queries, evaluations, batch = counts[20.0]
    assert batch > 1 and queries / evaluations < 0.8 * unlimited, counts


def test_a_worker_of_one_run_gives_up_on_a_router_that_never_answers_and_a_worker_of_any_run_waits():
    """A coordinator's local worker (--run, --exit-after-run) whose coordinator died before it could
    connect once waited for a router for ever; it now leaves after connect_limit. A worker for any run
    still waits until one comes (or it is stopped)."""
    from worker.main import WorkerOptions, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    one_run = WorkerOptions(connect=(endpoint,), run="20261224T000000-000000", exit_after_run=True)
    got: list[object] = []
    quick = dataclasses.replace(one_run, connect_limit=1.0)
    opening = threading.Thread(target=lambda: got.append(open_session(quick, threading.Event())), daemon=True)
    opening.start()
    opening.join(15)
    assert not opening.is_alive() and got == [None]  # it gave up, within the limit and a retry
    stop = threading.Event()
    threading.Timer(2.5, stop.set).start()
    t0 = time.monotonic()
    assert open_session(WorkerOptions(connect=(endpoint,)), stop) is None
    assert time.monotonic() - t0 >= 2.4  # it kept trying until told to stop


def test_a_stopped_worker_does_not_sit_out_a_work_query_its_coordinator_never_answers():
    """A closing coordinator (or a hung one) holds a worker's work query unanswered: stopped (SIGTERM),
    the worker must leave at once, not after the query's timeout: a wait of 10 s, in 2 of 21 demos,
    held `make demo`'s end and the record's with it."""
    from farm.auth import new_identity
    from worker.worker import Worker

    cfg = small_config(10_000)
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_wall_time=30.0))
    run = RunningCoordinator(cfg)
    held: list[zenoh.Query] = []
    run.coordinator._on_work = held.append  # takes work queries, answers none
    run.start()
    session = zenoh.open(session_config("client", connect=[run.endpoint]))
    stop = threading.Event()
    worker = Worker(session, Keys(), new_identity("patient"), TEST_RUN_KEY, run.coordinator.run_id)
    serving = threading.Thread(target=worker.serve, args=(stop,), daemon=True)
    serving.start()
    try:
        wait_until(lambda: bool(held), timeout=30, what="the worker's first work query")
        stop.set()
        serving.join(5.0)  # against the query's 10 s: a worker still waiting fails here
        assert not serving.is_alive(), "the stopped worker still waits for its work query's answer"
        assert worker.stats.evaluations == 0
    finally:
        stop.set()
        engine = run.coordinator.engine
        engine.cfg = dataclasses.replace(engine.cfg, max_tournaments=0)  # type: ignore[union-attr]  # ends now
        run.finish(timeout=30)
        held.clear()
        session.close()
        run.close()


def test_a_query_that_reaches_a_closed_coordinator_ends_at_once():
    """Between the last look at its queue and the undeclare of its queryables, a query may still
    come: queued then, nobody would answer it. After close() the callback ends it instead."""
    run = RunningCoordinator(small_config(50))
    queued = run.coordinator._queue_query("work")
    run.coordinator.close()

    class Query:
        dropped = False

        def drop(self) -> None:
            self.dropped = True

    late = Query()
    queued(late)  # type: ignore[arg-type]
    assert late.dropped and run.coordinator._events.empty()
    run.close()


@pytest.mark.parametrize("publish", [True, False])
def test_a_trajectory_that_is_not_finite_is_never_sent_and_its_result_still_is(publish, caplog):
    """A simulation whose trajectory holds a NaN (a worker's bug, or an engine's): the result goes,
    the trajectory does not, whether it is packed for the recorder (whose packing refuses it) or
    sent with the result; the worker says why."""
    from farm.auth import Session as RunSession
    from farm.config import FarmConfig
    from farm.wire import WireResult, WireTask, WireTrajectory
    from worker.worker import Worker, _RunSession

    task = FarmConfig().task
    n = task.sim.n_steps
    tcp = np.zeros((n, 3), dtype=np.float32)
    tcp[n // 2, 1] = np.nan

    def nan_trajectory(task, t: WireTask, record: bool) -> WireResult:
        flat = np.zeros((n, 3), dtype=np.float32)
        traj = WireTrajectory(np.arange(n, dtype=np.float32), tcp, flat, flat)
        return WireResult(
            t.eval_id, t.attempt, complete_profile(1.0, n, math.inf, math.inf), 0.001, None, traj
        )

    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        worker = Worker(session, Keys(), new_identity("nan"), TEST_RUN_KEY, evaluator=nan_trajectory)
        s = _RunSession("run", [], [], RunSession.__new__(RunSession), record=True, publish=publish)
        genome = instruction_genome([(0, 0.1, 0.2, 1.0)])
        s.buffer.append(WireTask(7, 0, 0.1, True, 1, genome, math.inf, b"t" * 16))
        with caplog.at_level(logging.WARNING, logger="farm.worker"):
            worker._evaluate_buffered(s, task)
    finally:
        session.close()
    [result] = s.results
    assert result.eval_id == 7 and result.profile is not None and result.token == b"t" * 16
    assert result.trajectory is None and result.trajectory_digest == b"" and s.to_publish == []
    assert "evaluation 7: trajectory not" in caplog.text
