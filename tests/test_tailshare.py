"""A generation's last tasks shared out so that the workers finish together (coordinator/tailshare.py)."""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path

import pytest
import zenoh

from coordinator.tailshare import MAX_TRACKED, PACE_WEIGHT, WATER_FILL_WORKERS, TailShare
from farm.bus import session_config
from farm.config import load_config
from farm.termination import complete_profile
from farm.wire import WireResult
from tests.farmkit import ROOT, TEST_RUN_KEY

MS = 1e-3
# s a task of the real workers, one eight times slower than the other; long enough that a loaded
# machine's wake-up latency (a few ms) does not make the fast one much slower than it says
FAST_TASK = "0.005"
SLOW_TASK = "0.040"


def test_all_it_wants_while_there_is_enough_for_every_ask():
    t = TailShare()
    assert t.share("a", 13, 26, {"a", "b"}, 0.0, MS) == 13
    assert t.share("a", 13, 100, {"a"}, 0.0, MS) == 13  # alone: nobody to wait for it


def test_the_first_to_ask_does_not_take_the_last_batch_alone():
    """The demo's case: b got 15 tasks at 0 and has simulated 13 of them (its results come with its
    next query); a asks at 16.6 ms with 2 left in hand. A count of tasks held would give a all 13 it
    wants; in time, a gets what brings it to the mean finish, and b the rest."""
    t, wall = TailShare(), 1.25 * MS  # the workers' mean simulation time: their pace is a little more
    for w in "ab":
        t.queried(w, 0.0, 0, 0, wall)
        t.given(w, 15, 0.0, wall)
    t.queried("a", 16.6 * MS, 2, 13, wall)  # its pace: 16.6 ms for 13 results
    n_a = t.share("a", 13, 22, {"a", "b"}, 16.6 * MS, wall)
    t.given("a", n_a, 16.6 * MS, wall)
    t.queried("b", 17.0 * MS, 2, 13, wall)
    n_b = t.share("b", 13, 22 - n_a, {"a", "b"}, 17.0 * MS, wall)
    assert n_a < 13 and 21 <= n_a + n_b <= 22  # one may be left, for whoever asks next
    finish_a = 16.6 * MS + (2 + n_a) * t.per_task("a", wall)
    finish_b = 17.0 * MS + (2 + n_b) * t.per_task("b", wall)
    assert abs(finish_a - finish_b) <= 1.5 * max(t.per_task("a", wall), t.per_task("b", wall))


def test_a_slow_worker_gets_a_smaller_share():
    t = TailShare()
    for w, pace in (("fast", 1 * MS), ("slow", 4 * MS)):
        t.queried(w, 0.0, 0, 0, MS)
        t.given(w, 11, 0.0, MS)
        t.queried(w, 10 * pace, 1, 10, MS)  # 10 results in 10 paces, one still in hand
    assert t.per_task("slow", MS) == pytest.approx(4 * t.per_task("fast", MS))
    fast = t.share("fast", 20, 20, {"fast", "slow"}, 40 * MS, MS)
    slow = t.share("slow", 20, 20, {"fast", "slow"}, 40 * MS, MS)
    assert slow < fast


def test_a_worker_that_ran_dry_is_not_measured_as_slow():
    """Between two queries a worker that ran out of tasks also waited: no pace from that interval."""
    t = TailShare()
    t.queried("a", 0.0, 0, 0, 2 * MS)
    t.given("a", 12, 0.0, 2 * MS)
    t.queried("a", 10 * MS, 2, 10, 2 * MS)  # busy all along: 1 ms a task
    t.queried("a", 50 * MS, 0, 2, 2 * MS)  # dry: 2 results in 40 ms is no pace
    assert t.per_task("a", 2 * MS) == pytest.approx(1 * MS)
    t.queried("a", 60 * MS, 0, 0, 2 * MS)  # dry, and its query held until there is work
    t.given("a", 10, 90 * MS, 2 * MS)
    t.queried("a", 100 * MS, 2, 8, 2 * MS)  # 8 in the 10 ms since the work came, not the 40 since it asked
    assert t.per_task("a", 2 * MS) == pytest.approx(1 * MS + (1.25 * MS - 1 * MS) * PACE_WEIGHT)


def test_a_worker_told_to_gather_is_measured_up_to_its_dry_request():
    """Told to gather, a worker asks the moment it runs dry: that interval is all simulation. Not told
    to, a dry request may have waited on a reply, and gives no pace."""
    t = TailShare()
    t.queried("a", 0.0, 0, 0, 2 * MS)
    t.given("a", 26, 0.0, 2 * MS)
    t.replied("a", True)
    t.queried("a", 26 * MS, 0, 26, 2 * MS)
    assert t.per_task("a", 2 * MS) == pytest.approx(1 * MS)
    t.given("a", 2, 26 * MS, 2 * MS)
    t.queried("a", 32 * MS, 0, 2, 2 * MS)  # a few results: the round trip in it would count as work
    assert t.per_task("a", 2 * MS) == pytest.approx(1 * MS)
    t.given("a", 10, 32 * MS, 2 * MS)
    t.replied("a", False)
    t.queried("a", 72 * MS, 0, 10, 2 * MS)  # 4 ms a task, or a wait: not measured
    assert t.per_task("a", 2 * MS) == pytest.approx(1 * MS)
    slow = TailShare()  # a few long tasks measure it well: the round trip is little beside them
    slow.queried("s", 0.0, 0, 0, 2 * MS)
    slow.given("s", 3, 0.0, 2 * MS)
    slow.replied("s", True)
    slow.queried("s", 120 * MS, 0, 3, 2 * MS)
    assert slow.per_task("s", 2 * MS) == pytest.approx(40 * MS)


def test_a_first_pace_that_held_the_start_up_is_put_right_by_the_few_tasks_it_leaves_the_worker():
    """A worker's first batch holds its start-up (MuJoCo builds its model): 8 tasks in 1.9 s, 240 ms
    a task where it simulates one in 1.4 ms. Held by that pace to a task or two a generation, it never
    gathers enough for a measurement; but a worker dry at its last query and given tasks since
    simulated all it returns after that reply left, so the interval holds a round trip besides and
    is never below the true pace: one below the estimate is taken, halving it at most."""
    t = TailShare()
    t.queried("late", 0.0, 0, 0, 2 * MS)
    t.given("late", 8, 0.0, 2 * MS)
    t.queried("late", 1.9, 1, 7, 2 * MS)  # one still in hand: the start-up counted as simulation
    assert t.per_task("late", 2 * MS) > 200 * MS
    now = 1.9 + 1.4 * MS
    t.queried("late", now, 0, 1, 2 * MS)  # dry: busy at its last query, so this interval proves nothing
    assert t.per_task("late", 2 * MS) > 200 * MS
    paces = []
    for _ in range(10):  # a generation's share each time, gathered, a round trip of 1.5 ms beside it
        t.given("late", 2, now, 2 * MS)
        t.replied("late", True)
        now += 2 * 1.4 * MS + 1.5 * MS
        t.queried("late", now, 0, 2, 2 * MS)
        paces.append(t.per_task("late", 2 * MS))
    assert paces[0] >= paces[-1] / 2 and paces[0] >= 100 * MS  # halved at most by one request
    assert 1.4 * MS < paces[-1] <= 2.2 * MS
    # results carried over from before (more than it was given since) bound nothing
    t.given("late", 1, now, 2 * MS)
    t.queried("late", now + 0.5 * MS, 0, 3, 2 * MS)
    assert t.per_task("late", 2 * MS) == paces[-1]


def test_a_worker_busy_at_its_last_query_is_not_taken_for_faster_than_it_is():
    """A worker still holding a task at its query goes on simulating while that query waits to be read:
    its next dry request's interval from the coordinator's clock may be shorter than the simulation
    (here 0.7 ms for a 1.4-ms task). That bounds nothing, and the pace stays."""
    t = TailShare()
    t.queried("a", 0.0, 0, 0, 2 * MS)
    t.given("a", 26, 0.0, 2 * MS)
    t.queried("a", 35.5 * MS, 1, 25, 2 * MS)  # busy all along: 1.42 ms a task
    known = t.per_task("a", 2 * MS)
    t.replied("a", True)  # nothing left in the generation: told to gather, given nothing
    t.queried("a", 36.2 * MS, 0, 1, 2 * MS)
    assert t.per_task("a", 2 * MS) == known == pytest.approx(1.42 * MS)


def test_what_rounding_leaves_over_goes_with_the_last_share_while_the_others_are_busy():
    """A leftover task that nobody could start before the finish would cost its taker a round trip
    after its own batch: the last to ask takes it. With the others free as soon, it stays for them."""
    t = TailShare()
    for w in "ab":
        t.queried(w, 0.0, 0, 0, MS)
    t.given("a", 26, 0.0, MS)
    assert t.share("b", 40, 27, {"a", "b"}, 0.0, MS) == 27  # 26.5 rounds to 26: the 27th too
    assert t.share("b", 20, 27, {"a", "b"}, 0.0, MS) == 20  # never more than it asked for
    assert TailShare().share("b", 40, 3, {"a", "b"}, 0.0, MS) == 2  # a is dry: one for a
    slow = TailShare()
    for w, pace in (("a", 1 * MS), ("b", 1.1 * MS)):
        slow.queried(w, 0.0, 0, 0, MS)
        slow.given(w, 20, 0.0, MS)
        slow.replied(w, True)
        slow.queried(w, 20 * pace, 0, 20, MS)
    slow.given("a", 26, 22 * MS, MS)
    assert slow.share("b", 40, 26, {"a", "b"}, 22 * MS, MS) == 26  # 25 by the finish alone
    assert slow.share("b", 40, 60, {"a", "b"}, 22 * MS, MS) < 50  # not a leftover: a's share


def test_a_worker_held_to_its_part_of_the_generation_is_told_so():
    t = TailShare()
    for w in "ab":
        t.queried(w, 0.0, 0, 0, MS)
    assert t.share("a", 40, 52, {"a", "b"}, 0.0, MS) == 26 and t.gave_part("a")
    t.given("a", 26, 0.0, MS)
    assert t.share("b", 20, 26, {"a", "b"}, 0.0, MS) == 20 and not t.gave_part("b")  # it may ask again
    t.queried("a", 5 * MS, 21, 5, MS)
    assert not t.gave_part("a")  # a new query: until its share says so
    assert not TailShare().gave_part("stranger")


def test_none_for_a_worker_busy_past_the_finish_one_at_least_for_a_dry_one():
    t = TailShare()
    t.queried("a", 0.0, 0, 0, MS)
    t.given("a", 10, 0.0, MS)  # 10 ms in hand: the 4 left end sooner on b
    assert t.share("a", 13, 4, {"a", "b"}, 0.0, MS) == 0  # it asks again before it runs dry
    assert t.share("b", 13, 4, {"a", "b"}, 0.0, MS) == 4
    assert t.share("b", 13, 3, {"a", "b", "c", "d"}, 0.0, MS) == 1  # fewer than workers: one each
    assert t.share("a", 13, 3, {"a", "b", "c", "d"}, 0.0, MS) == 0
    assert t.share("a", 13, 4, {"a", "b"}, 9.5 * MS, MS) >= 1  # under a task in hand: one at least


def test_many_workers_take_their_even_part_without_a_sum_over_them():
    t = TailShare()
    workers = {f"w{i}" for i in range(WATER_FILL_WORKERS + 1)}
    assert t.share("w0", 13, 10 * len(workers), workers, 0.0, MS) == 10
    assert t.share("w0", 13, 100 * len(workers), workers, 0.0, MS) == 13


def test_strangers_ids_cannot_grow_it_without_bound():
    t = TailShare()
    for i in range(MAX_TRACKED + 50):
        t.queried(f"w{i}", 0.0, 0, 0, MS)
    assert len(t._workers) == MAX_TRACKED
    t.forget(f"w{MAX_TRACKED + 49}")
    assert len(t._workers) == MAX_TRACKED - 1


def _generation_tails(share: bool, paces: dict[str, float], generations: int = 12) -> list[float]:
    """Two workers, in virtual time, against a real coordinator and its real CMA-ES (the demo's
    config, checks off): each asks for a batch at a low water of 2 tasks, as farm workers do, and
    its results ride on its next query. Returns each generation's tail: from the first worker's
    running dry to the generation's last result."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    no_checks = dataclasses.replace(cfg.farm, verify_fraction=0.0, verify_bests=False)
    cfg = dataclasses.replace(cfg, farm=no_checks)
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        if not share:
            c.tail.share = lambda worker, want, *rest: want  # type: ignore[method-assign]
        c.stats.workers_alive = set(paces)
        c.stats.eval_wall = min(paces.values())
        steps = cfg.task.sim.n_steps
        buffer: dict[str, deque] = {w: deque() for w in paces}
        done: dict[str, list] = {w: [] for w in paces}
        clock = dict.fromkeys(paces, 0.0)  # when each worker next acts
        tails: list[float] = []
        first_dry: float | None = None
        generation = c.engine.stats.tournaments
        batch = 13
        while c.engine.stats.tournaments < generation + generations:
            w = min(clock, key=clock.__getitem__)
            now = clock[w]
            if len(buffer[w]) <= 2:  # low water: a query with the results so far
                results = done[w]
                done[w] = []
                c.tail.queried(w, now, len(buffer[w]), len(results), c.stats.eval_wall)
                before = c.engine.stats.tournaments
                for r in results:
                    c._on_result(w, r, now)
                if c.engine.stats.tournaments != before and first_dry is not None:
                    tails.append(now - first_dry)
                    first_dry = None
                buffer[w].extend(c._take(w, batch + 2 - len(buffer[w]), now))
            if buffer[w]:
                t = buffer[w].popleft()
                profile = complete_profile(1.0, steps)
                done[w].append(WireResult(t.eval_id, t.attempt, profile, 0.0, token=t.token))
                clock[w] = now + paces[w]
            else:  # dry: it asks again a little later (a held query, in a real farm)
                if first_dry is None:
                    first_dry = now
                clock[w] = now + 0.1 * min(paces.values())
        return tails[1:]  # the first generation starts with both dry
    finally:
        session.close()


@pytest.mark.parametrize("paces", [{"a": 1.3 * MS, "b": 1.3 * MS}, {"fast": 1.0 * MS, "slow": 3.0 * MS}])
def test_a_generations_tail_is_shorter_when_shared_out(paces):
    """With the share, the first worker to run dry waits at most about two of the slowest worker's
    tasks a generation; without it (the last batch to whoever asks) longer, in both farms."""
    shared = _generation_tails(True, paces)
    unshared = _generation_tails(False, paces)
    slowest = max(paces.values())
    mean_shared = sum(shared) / len(shared)
    assert mean_shared <= 2 * slowest, shared
    assert mean_shared < 0.7 * sum(unshared) / len(unshared), (shared, unshared)


def _run_with_workers(run, workers: list[tuple[Path, str]]) -> list[str]:  # type: ignore[no-untyped-def]
    """``run`` (a RunningCoordinator) served to its end by a `farm worker` process for each (log,
    stand-in evaluation seconds); their logs. The run starts once all are connected: on a loaded
    machine one process can start seconds after another, and 20 generations (about 6 s) were once
    half over before the second joined."""
    from tests.farmkit import WorkerProcess

    procs = [WorkerProcess(run.endpoint, log, "--fake-eval-time", seconds) for log, seconds in workers]
    ready_by = time.monotonic() + 60
    while time.monotonic() < ready_by and not all(" ready (" in p.log.read_text() for p in procs):
        time.sleep(0.05)
    run.start()
    try:
        run.finish(timeout=120)
    finally:
        run.close()
        logs = [p.stop() for p in procs]
    return logs


def _slow_workers_share(tmp_path, share: bool, generations: int = 20) -> tuple[float, float]:
    """A real CMA-ES run over real Zenoh with two worker processes, one eight times slower than the
    other (stand-in evaluations of 5 and 40 ms): the slow one's part of the evaluations, and the
    seconds the fast one waited for work (its last log line)."""
    import re

    from tests.farmkit import RunningCoordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_tournaments=generations, max_wall_time=120.0),
        farm=dataclasses.replace(cfg.farm, verify_fraction=0.0, verify_bests=False),
    )
    run = RunningCoordinator(cfg)
    if not share:
        run.coordinator.tail.share = lambda worker, want, *rest: want  # type: ignore[method-assign]
    logs = _run_with_workers(
        run,
        [
            (tmp_path / f"{name}-{share}.log", seconds)
            for name, seconds in (("fast", FAST_TASK), ("slow", SLOW_TASK))
        ],
    )
    done = [int(re.search(r"worker stopping: (\d+) evaluations", text).group(1)) for text in logs]
    waited = float(re.search(r"; ([\d.]+) s waited for work", logs[0]).group(1))
    return done[1] / sum(done), waited


@pytest.mark.long
def test_a_slow_worker_takes_less_of_each_generation_through_the_real_farm(tmp_path):
    """At an eighth of the other's speed the slow worker's fair part is a ninth (11 %). Taking the
    batches it asks for, it does 15-16 % and each generation waits for it; shared out, it takes what
    it can finish with the fast one (13 %), and the fast one waits less than half as long. Both runs
    under the same load, compared with each other. With the CPUs busy (as under pytest-xdist) the
    waits stay apart, at 0.32-0.42 of each other (`benchmarks/tailshare.py --hogs 2`, part 2);
    stand-in tasks of 2 and 16 ms brought the parts within 0.012 there, so the tasks are longer."""
    shared, fast_waited = _slow_workers_share(tmp_path, True)
    unshared, fast_waited_unshared = _slow_workers_share(tmp_path, False)
    assert shared < unshared, (shared, unshared)
    if fast_waited >= 0.7 * fast_waited_unshared:
        # the wait is the noisier measure: under a loaded suite a pair once came out 1.8 against 2.4 s
        # with the parts right (alone, or beside two CPU hogs, 0.03-0.08 of each other). A second
        # pair, and the two together must show it; a tail share that did nothing would fail both
        again = tmp_path / "again"
        again.mkdir()
        shared_again, waited_again = _slow_workers_share(again, True)
        unshared_again, waited_unshared_again = _slow_workers_share(again, False)
        assert shared_again < unshared_again, (shared_again, unshared_again)
        fast_waited += waited_again
        fast_waited_unshared += waited_unshared_again
    assert fast_waited < 0.7 * fast_waited_unshared, (fast_waited, fast_waited_unshared)


def test_the_workers_get_the_next_generation_before_the_listeners_hear_of_the_last_one(tmp_path):
    """The request that ends a CMA-ES generation holds every worker idle until the next one is out:
    its results reach the listeners (the record, displays) only after its replies, those of the
    workers waiting included, and every event still reaches them in the order it was emitted."""
    from tests.farmkit import RunningCoordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    popsize = cfg.cmaes.popsize
    cfg = dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_tournaments=8, max_wall_time=120.0),
        farm=dataclasses.replace(cfg.farm, verify_fraction=0.0, verify_bests=False),
    )
    run = RunningCoordinator(cfg)
    c = run.coordinator
    heard: list[tuple[str, object, object]] = []  # what the listeners heard and what went out, in order
    c.engine.subscribe(
        c.guard(lambda e: heard.append(("engine", type(e).__name__, getattr(e, "request", None))))
    )
    c.subscribe(lambda kind, p: heard.append((kind, p, None)))
    reply = c._reply

    def replying(q, r, session, seq):  # type: ignore[no-untyped-def]
        heard.append(("reply", tuple(t.eval_id for t in r.tasks), session.member))
        reply(q, r, session, seq)

    c._reply = replying  # type: ignore[method-assign]
    _run_with_workers(run, [(tmp_path / f"w{k}.log", FAST_TASK) for k in (0, 1)])
    results = {p[1].eval_id: k for k, (kind, p, _) in enumerate(heard) if kind == "result"}  # type: ignore[attr-defined]
    dispatched = {}
    for k, (kind, p, _) in enumerate(heard):
        if kind == "dispatched":
            dispatched.setdefault(p[1].eval_id, k)  # type: ignore[index]
    evaluated = {r.eval_id: k for k, (kind, name, r) in enumerate(heard) if name == "Evaluated"}  # type: ignore[union-attr]
    assert len(results) >= 7 * popsize
    for eval_id, k in results.items():  # each evaluation's events in the order they were emitted
        assert dispatched[eval_id] < evaluated[eval_id] < k, eval_id
    sent = [(k, ids, member) for k, (kind, ids, member) in enumerate(heard) if kind == "reply" and ids]
    both = 0
    for g in range(1, 8):  # generation g is asked once generation g - 1 is told in full
        last_told = max(results[i] for i in range(popsize * (g - 1), popsize * g))
        before = {member for k, ids, member in sent if k < last_told and min(ids) >= popsize * g}  # type: ignore[call-overload]
        assert before, g  # the worker whose request ended it has its new tasks first
        both += len(before) == 2
    assert both >= 1  # and so, in some generations at least, has the one that was waiting


def test_cmaes_says_what_is_left_of_its_generation_and_the_gp_has_none():
    from coordinator.optimizer import make_optimizer

    cfg = load_config(ROOT / "configs" / "demo.toml")
    es = make_optimizer(cfg)
    popsize = cfg.cmaes.popsize
    assert es.generation_left == popsize  # the first ask samples a generation
    first = es.ask(14)
    assert es.generation_left == popsize - 14
    rest = es.ask(popsize)
    assert len(rest) == popsize - 14 and es.generation_left == 0
    for r in first + rest[:-1]:
        es.tell(r.eval_id, complete_profile(1.0, cfg.task.sim.n_steps))
    assert es.generation_left == 0  # one still out: the next generation waits for it
    es.tell(rest[-1].eval_id, complete_profile(1.0, cfg.task.sim.n_steps))
    assert es.generation_left == popsize
    gp = make_optimizer(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, optimizer="gp")))
    assert gp.generation_left is None


def test_a_check_goes_out_at_once_however_busy_its_only_possible_checker():
    """A check can be answered only by a worker that did not give the result: the share must not
    keep it back from a busy one (with two workers, the other is the only checker there is)."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(cfg, farm=dataclasses.replace(cfg.farm, verify_fraction=1.0))
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        c.stats.workers_alive = {"a", "b"}
        c.stats.eval_wall = MS
        for w in "ab":  # proven workers, each allowed more than half a generation
            for _ in range(20):
                c.quota.returned(w, 0.0)
        a = c._take("a", 64, 0.0)
        b = c._take("b", 64, 0.0)
        assert len(a) + len(b) == cfg.cmaes.popsize and c.engine.generation_left == 0
        t = a[0]
        result = WireResult(
            t.eval_id, t.attempt, complete_profile(1.0, cfg.task.sim.n_steps), MS, token=t.token
        )
        c._on_result("a", result, 1 * MS)
        assert t.eval_id in c.checks.held  # b must check it; b holds 20 ms of work
        got = c._take("b", 13, 2 * MS)
        assert [x.eval_id for x in got] == [t.eval_id]
    finally:
        session.close()


def test_a_gp_coordinator_keeps_no_pace_books():
    """The GP is steady state: its queries, on the hot path of the 500-worker farm, skip the share."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        gp = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, optimizer="gp"))
        assert Coordinator(gp, session, "unit-gp", run_key=TEST_RUN_KEY).tail is None
        assert Coordinator(cfg, session, "unit-cmaes", run_key=TEST_RUN_KEY).tail is not None
    finally:
        session.close()


def test_a_liars_results_measure_no_pace():
    """A worker's pace is measured by the simulations that answer its own tasks, with their tokens,
    each once: results for tasks never given to it, with a made-up token, copies of one result, or
    refusals (no simulation) would make it look fast."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        c.stats.workers_alive = {"a", "b"}
        a, b = c._take("a", 4, 0.0), c._take("b", 4, 0.0)
        profile = complete_profile(1.0, cfg.task.sim.n_steps)

        def result(t, token=None):
            return WireResult(t.eval_id, t.attempt, profile, MS, token=t.token if token is None else token)

        refusal = dataclasses.replace(result(a[3]), profile=None, error="cannot run this task")
        results = [
            result(a[0]), result(a[1]), result(a[2], token=bytes(len(a[2].token))), result(b[0]),
            result(a[0]), result(a[0]), refusal,
        ]  # fmt: skip
        assert c._answering("a", results) == 2  # not the made-up token, the copies, the refusal
        assert c._answering("b", results) == 1
    finally:
        session.close()


def test_a_worker_that_joins_a_running_cmaes_farm_gets_its_part_of_each_generation(tmp_path):
    """Real MuJoCo workers over real Zenoh: the second joins once the first has run a while. Its first
    batch holds its start-up (the model built), and that pace once held it to a task or two a
    generation for the rest of the run: 164 of 11,752 evaluations in a 25-s demo. Equal machines
    share a generation: from its first result on it does about half (at least a quarter here, with
    pytest's other processes on the same cores)."""
    import time

    from tests.farmkit import RunningCoordinator, WorkerProcess

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_wall_time=8.0),  # the late one's start-up in it
        farm=dataclasses.replace(cfg.farm, verify_fraction=0.0, verify_bests=False),
    )
    run = RunningCoordinator(cfg)
    done: dict[str, int] = {}
    joined: dict[str, float] = {}  # each worker's first result, and "at": the late one's
    first = WorkerProcess(run.endpoint, tmp_path / "first.log")
    late: list[WorkerProcess] = []

    def on_event(kind: str, payload: object) -> None:
        if kind != "result":
            return
        worker = payload[0]  # type: ignore[index]
        joined.setdefault(worker, time.monotonic())
        if len(joined) == 2 and "at" not in joined:  # the late one's first result: count from here on
            joined["at"] = time.monotonic()
            done.clear()
        done[worker] = done.get(worker, 0) + 1
        if len(late) == 0 and sum(done.values()) >= 200:  # its pace measured, the run under way
            late.append(WorkerProcess(run.endpoint, tmp_path / "late.log"))

    run.coordinator.subscribe(on_event)
    run.start()
    try:
        run.finish(timeout=120)
    finally:
        run.close()
        first.stop()
        for w in late:
            w.stop()
    assert late and len(done) == 2, f"the late worker never answered: {done}"
    assert time.monotonic() - joined["at"] > 1.0  # a second or more of both (generations of 60 ms)
    counts = sorted(done.values())
    assert counts[0] >= 0.25 * sum(counts), done
