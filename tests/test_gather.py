"""A generation's end (docs/protocol.md): once a CMA-ES generation is all given out, the coordinator
tells a worker to gather (WorkReply.gather), and the worker asks again only with its buffer simulated,
all its results in one request, instead of once a task."""

from __future__ import annotations

import dataclasses

import zenoh

from farm.bus import session_config
from farm.config import load_config
from farm.termination import complete_profile
from farm.wire import WireResult
from tests.farmkit import ROOT, TEST_RUN_KEY

MS = 1e-3


def _demo_config(**farm: float):
    cfg = load_config(ROOT / "configs" / "demo.toml")
    return dataclasses.replace(cfg, farm=dataclasses.replace(cfg.farm, **farm))


def _proven(c, workers: str) -> None:
    """Workers the quota trusts with more than half a generation each, given what they ask for (the
    generation's share-out is tests/test_tailshare.py's)."""
    if c.tail is not None:
        c.tail.share = lambda worker, want, *rest: want
    c.stats.workers_alive = set(workers)
    c.stats.eval_wall = MS
    for w in workers:
        for _ in range(20):
            c.quota.returned(w, 0.0)


def test_gather_once_the_generation_is_out_and_no_check_waits_for_the_worker():
    from coordinator.coordinator import Coordinator

    cfg = _demo_config(verify_fraction=1.0)  # every result is checked by the other worker
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        _proven(c, "ab")
        a = c._take("a", 20, 0.0)
        assert c.engine.generation_left > 0
        assert not c._work_reply(a, "a").gather  # more of the generation to give: ask as ever
        b = c._take("b", 64, 0.0)
        assert len(a) + len(b) == cfg.cmaes.popsize and c.engine.generation_left == 0
        assert c._work_reply((), "a").gather and c._work_reply(b, "b").gather
        t = a[0]
        result = WireResult(
            t.eval_id, t.attempt, complete_profile(1.0, cfg.task.sim.n_steps), MS, token=t.token
        )
        c._on_result("a", result, 1 * MS)
        assert t.eval_id in c.checks.held  # only b may check it: b must ask, a may gather
        assert not c._work_reply((), "b").gather
        assert c._work_reply((), "a").gather
        assert [x.eval_id for x in c._take("b", 13, 2 * MS)] == [t.eval_id]
        assert c._work_reply((), "b").gather  # the check is out: nothing waits for b now
    finally:
        session.close()


def test_gather_once_a_worker_has_its_part_of_the_generation():
    """The tail share holds a worker to its part of the common finish: the rest of the generation is
    the other's, so it gathers at once; one that asked for less than its part may come back for more."""
    from coordinator.coordinator import Coordinator

    cfg = _demo_config(verify_fraction=0.0, verify_bests=False)
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        c.stats.workers_alive = {"a", "b"}
        c.stats.eval_wall = MS
        for w in "ab":
            for _ in range(20):
                c.quota.returned(w, 0.0)
            c.tail.queried(w, 0.0, 0, 0, MS)
        a = c._take("a", 40, 0.0)
        assert len(a) == 26 and c.engine.generation_left == 26
        assert c._work_reply(a, "a").gather  # its half: the other half is b's
        b = c._take("b", 20, 0.0)
        assert len(b) == 20 and not c._work_reply(b, "b").gather  # less than its part: it asks again
        c.tail.queried("b", 15 * MS, 5, 15, MS)
        rest = c._take("b", 20, 15 * MS)
        assert len(rest) == 6 and c.engine.generation_left == 0 and c._work_reply(rest, "b").gather
    finally:
        session.close()


def test_a_lost_candidate_to_send_again_ends_the_gathering():
    from coordinator.coordinator import Coordinator

    cfg = _demo_config(verify_fraction=0.0, verify_bests=False)
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-run", run_key=TEST_RUN_KEY)
        _proven(c, "ab")
        c._take("a", 64, 0.0)
        c._take("b", 64, 0.0)
        assert c._work_reply((), "a").gather
        c.dispatch.redispatch.append(next(iter(c.dispatch.inflight)))
        assert not c._work_reply((), "a").gather
    finally:
        session.close()


def test_the_gp_never_gathers():
    """Steady state: every result the GP is told makes room for a new task, so results go at once."""
    from coordinator.coordinator import Coordinator

    cfg = _demo_config()
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, optimizer="gp"))
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        c = Coordinator(cfg, session, "unit-gp", run_key=TEST_RUN_KEY)
        _proven(c, "ab")
        for _ in range(5):
            c._take("a", 64, 0.0)
        assert not c._work_reply((), "a").gather
    finally:
        session.close()


def test_workers_told_to_gather_ask_again_only_with_their_buffer_simulated(tmp_path):
    """A real CMA-ES run over real Zenoh with two worker processes: every request a worker sends after
    a reply that told it to gather holds no task it has not simulated (it carries the results of all
    of them), and the run told them to gather at its generations' ends; a worker whose coordinator
    never says so (a build before) still asks at its low water, with tasks in hand. How many requests
    that saves depends on the machine's timing, so it is benchmarks/demo.py's (its requests row), not
    this test's."""
    import coordinator.coordinator as coordinator_module
    from tests.farmkit import RunningCoordinator, WorkerProcess

    def run(gather: bool) -> tuple[int, list[tuple[str, int, bool]]]:
        cfg = _demo_config(verify_fraction=0.0, verify_bests=False)
        cfg = dataclasses.replace(
            cfg, engine=dataclasses.replace(cfg.engine, max_tournaments=30, max_wall_time=120.0)
        )
        farm = RunningCoordinator(cfg)
        c = farm.coordinator
        told: dict[str, bool] = {}  # each worker's last reply: did it say gather?
        requests: list[tuple[str, int, bool]] = []  # (worker, tasks it held, told to gather before)
        decode, work_reply = coordinator_module.decode_work_request, c._work_reply

        def decode_and_note(*args, **kwargs):
            req, dropped = decode(*args, **kwargs)
            requests.append((req.worker, req.buffered, told.get(req.worker, False)))  # the loop's thread
            return req, dropped

        def reply_and_note(tasks, worker, held=False):
            reply = work_reply(tasks, worker, held)
            if not gather:
                reply = dataclasses.replace(reply, gather=False)
            told[worker] = reply.gather
            return reply

        coordinator_module.decode_work_request = decode_and_note
        c._work_reply = reply_and_note  # type: ignore[method-assign]
        farm.start()
        workers = [
            WorkerProcess(farm.endpoint, tmp_path / f"w{i}-{gather}.log", "--fake-eval-time", "0.002")
            for i in range(2)
        ]
        try:
            summary = farm.finish(timeout=120)
        finally:
            coordinator_module.decode_work_request = decode
            farm.close()
            for w in workers:
                w.stop()
        return summary.evaluations, requests

    evaluations, requests = run(gather=True)
    after_gather = [(w, held) for w, held, gathered in requests if gathered]
    assert len(after_gather) >= 30, "no generation's end told its workers to gather"
    assert all(held == 0 for _, held in after_gather), [x for x in after_gather if x[1]][:5]
    evaluations_before, requests_before = run(gather=False)
    assert evaluations == evaluations_before == 30 * _demo_config().cmaes.popsize
    assert not any(gathered for _, _, gathered in requests_before)
    assert any(held > 0 for _, held, _ in requests_before), "the workers never asked ahead"
