"""Verification's judgement (pure logic), the engine taking a result back, and a lying worker caught
on a real farm: real Zenoh on loopback, real PyBullet workers, the record read back."""

import dataclasses
import json

import numpy as np
import pytest
from farmkit import ROOT, RunningCoordinator, ScriptedWorker, WorkerProcess, small_config, wait_until

from coordinator.events import Retracted
from coordinator.verify import Answer, Check, Outcome, Verifier, agree
from farm.config import load_config
from farm.termination import Cut, complete_profile

N = small_config().task.sim.n_steps  # steps of the task in configs/smoke.toml
HERE = "Linux-x86_64 python 3.11 pybullet 3.2.7 numpy 2"


def ans(worker, error, platform=HERE, steps=N):
    p = complete_profile(error, N)
    if steps != N:
        p = type(p)(N, steps, error, Cut.BOUND, np.inf, error / 2, (), (), ())
    return Answer(worker, platform, p, None)


def judge(*answers, timed_out=False, alone=False, tolerance=1e-9):
    check = Check(7, "best", 0.0, list(answers))
    return Verifier(0.0, True, tolerance, 1).judge(check, timed_out, alone)


def test_two_runs_agree_only_with_the_same_cut_steps_and_error_within_the_tolerance():
    a = complete_profile(1.0, N)
    assert agree(a, complete_profile(1.0 + 1e-12, N), 1e-9)
    assert not agree(a, complete_profile(1.0 + 1e-6, N), 1e-9)
    assert agree(a, complete_profile(1.0 + 1e-6, N), 1e-5)
    assert not agree(ans("a", 1.0).profile, ans("b", 1.0, steps=100).profile, 1.0)


def test_a_first_answer_waits_and_two_agreeing_answers_settle_it():
    assert judge(ans("a", 1.0)).outcome is Outcome.WAIT
    j = judge(ans("a", 1.0), ans("b", 1.0))
    assert j.outcome is Outcome.AGREED and j.accepted.worker == "a" and not j.convicted


def test_a_disagreement_asks_a_third_worker_who_decides_so_a_lying_checker_cannot_frame_anyone():
    assert judge(ans("honest", 1.0), ans("liar", 0.0)).outcome is Outcome.WAIT
    j = judge(ans("honest", 1.0), ans("liar", 0.0), ans("third", 1.0))
    assert j.outcome is Outcome.AGREED and j.accepted.worker == "honest"
    assert [a.worker for a in j.convicted] == ["liar"]
    j = judge(ans("liar", 0.0), ans("honest", 1.0), ans("third", 1.0))  # the liar answered first
    assert j.accepted.worker == "honest" and [a.worker for a in j.convicted] == ["liar"]


def test_a_disagreement_from_another_platform_is_counted_not_punished():
    j = judge(ans("a", 1.0), ans("mac", 1.001, platform="Darwin-arm64"), ans("b", 1.0))
    assert j.outcome is Outcome.AGREED and not j.convicted
    assert [a.worker for a in j.platform_differences] == ["mac"]


def test_no_agreement_among_three_fails_and_flags_the_first_on_a_shared_platform():
    j = judge(ans("a", 1.0), ans("b", 2.0), ans("c", 3.0))
    assert j.outcome is Outcome.FAILED and j.accepted is None
    assert [a.worker for a in j.convicted] == ["a"]


def test_a_check_nobody_else_takes_in_time_is_settled_without_them():
    j = judge(ans("a", 1.0), timed_out=True, alone=True)  # nobody else to ask: taken as it is
    assert j.outcome is Outcome.UNVERIFIED and j.accepted.worker == "a"
    j = judge(ans("a", 1.0), timed_out=True)  # others there, and none checked it yet: it waits
    assert j.outcome is Outcome.WAIT
    j = judge(ans("a", 1.0), ans("b", 2.0), timed_out=True)  # two that disagree: the first is flagged
    assert j.outcome is Outcome.FAILED and [a.worker for a in j.convicted] == ["a"]
    j = judge(ans("a", 1.0), ans("b", 2.0, platform="other"), timed_out=True)
    assert j.outcome is Outcome.FAILED and not j.convicted and len(j.platform_differences) == 1


def test_every_new_best_and_a_sample_of_the_rest_are_checked():
    v = Verifier(0.02, True, 1e-9, seed=3)
    assert v.wants(complete_profile(0.5, N), best_so_far=1.0) == "best"
    picks = [v.wants(complete_profile(2.0, N), best_so_far=1.0) for _ in range(20_000)]
    share = picks.count("sample") / len(picks)
    assert 0.015 < share < 0.025 and set(picks) <= {"sample", None}
    off = Verifier(0.0, False, 1e-9, seed=3)
    assert not off.enabled and off.wants(complete_profile(0.5, N), 1.0) is None


def test_a_retracted_result_leaves_the_queue_and_the_cache_and_its_member_is_evaluated_again():
    from test_engine import SMALL, fake, make

    eng = make()
    seen = []
    eng.subscribe(lambda e: seen.append(e) if isinstance(e, Retracted) else None)
    reqs = eng.ask(5)
    for r in reqs:
        eng.tell(r.eval_id, fake(r.genome))
    liar = reqs[2]
    assert liar.individual in eng.queue and liar.genome in eng._cache
    assert eng.retract(liar.eval_id) == 1
    assert liar.individual not in eng.queue and liar.genome not in eng._cache
    assert eng.stats.retracted == 1 and [(e.eval_id, e.individuals) for e in seen] == [
        (liar.eval_id, (liar.individual,))
    ]
    again = eng.ask(1)[0]  # first in line, the same individual and genome
    assert again.individual == liar.individual and again.genome == liar.genome
    assert again.eval_id != liar.eval_id
    eng.tell(again.eval_id, fake(again.genome))
    assert liar.individual in eng.queue
    assert eng.retract(10_000) == 0  # a result that scores nothing any more is only counted
    assert SMALL.queue_capacity > len(eng.queue)


def test_a_retracted_best_gives_way_to_the_best_before_it_in_both_optimisers():
    from test_cmaes import CMA
    from test_engine import fake, make

    from coordinator.cmaes import CmaEs
    from farm.config import config_from_dict

    eng = make()
    seen = []
    eng.subscribe(lambda e: seen.append(e) if isinstance(e, Retracted) else None)
    reqs = eng.ask(4)
    errors = [5.0, 3.0, 1e-9, 4.0]  # the third is a liar's best
    for r, e in zip(reqs, errors, strict=True):
        eng.tell(r.eval_id, complete_profile(e, N))
    assert eng.stats.best_fitness == 1e-9
    eng.retract(reqs[3].eval_id)  # not a best: the best stays
    assert eng.stats.best_fitness == 1e-9 and seen[-1].best_fitness is None
    eng.retract(reqs[2].eval_id)
    assert eng.stats.best_fitness == 3.0 and eng.stats.best_genome == reqs[1].genome
    assert seen[-1].best_fitness == 3.0 and eng.stats.history[-1][1] == 3.0
    assert eng.stats.best_individual == reqs[1].individual
    later = eng.ask(1)[0]
    eng.tell(later.eval_id, fake(later.genome))
    assert eng.stats.best_fitness == min(3.0, fake(later.genome).error)

    cfg = config_from_dict(CMA)
    es = CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=1)
    reqs = es.ask(3)
    for r, e in zip(reqs, (2.0, 1e-9, 3.0), strict=True):
        es.tell(r.eval_id, complete_profile(e, N))
    es.retract(reqs[1].eval_id)
    assert es.stats.best_fitness == 2.0 and es.stats.best_genome == reqs[0].genome


def lying_answer(task):
    """A fake best, consistent with the request it answers (so that only a second run can tell):
    a complete run of error 1e-9 inside the channel and under the bound, whatever the genome."""
    width = np.inf if task.complete else task.channel_width
    return complete_profile(1e-9, N, width, np.inf if task.complete else task.bound)


@pytest.mark.parametrize("same_platform", [True, False])
def test_a_worker_that_fakes_bests_is_caught_by_the_honest_workers_and_its_results_never_count(
    tmp_path, same_platform
):
    from worker.worker import platform_description

    cfg = small_config(150, verify_fraction=1.0)  # every result is checked
    run = RunningCoordinator(cfg)
    vouched: list[str] = []  # the workers named as having agreed with an accepted result
    run.coordinator.subscribe(lambda kind, p: vouched.extend(p[2]) if kind == "verified" else None)
    run.start()
    honest = [WorkerProcess(run.endpoint, tmp_path / f"w{i}.log") for i in range(2)]
    alive = run.coordinator.stats.workers_alive
    wait_until(lambda: len(alive) >= 2, what="the honest workers")
    platform = platform_description() if same_platform else "Plan9-vax python 0.1"
    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, lying_answer, "liar", platform).start()
    try:
        summary = run.finish(timeout=240)
        fs = summary.stats
        assert liar.tasks > 0  # it was given work: the check must have caught it, not the quota
        assert summary.best_fitness > 1e-6  # no fake best was ever accepted
        assert fs.per_worker[liar.name] == 0
        assert fs.verified > 0 and fs.checks >= fs.verified
        assert vouched and liar.name not in vouched  # it answered checks, and never vouched for one
        c = run.coordinator
        if same_platform:
            assert fs.convictions >= 1
            assert c.quota.standing(liar.name, c.clock()).value in ("quarantined", "probation")
        else:  # its platform differs from everyone else's: dropped, counted, not punished
            assert fs.convictions == 0 and fs.platform_differences >= 1
    finally:
        liar.close()
        for w in honest:
            w.stop()
        run.close()


def test_each_recorded_result_names_its_platform_and_who_verified_it(tmp_path):
    from farmkit import record_farm_run

    from record.reader import iter_messages
    from worker.worker import platform_description

    cfg = small_config(60, verify_fraction=0.5)
    path = tmp_path / "run.mcap"
    record_farm_run(cfg, path, n_workers=2)
    records = [json.loads(d) for topic, _, d in iter_messages(path, ["/evaluation"])]
    simulated = [r for r in records if not r["cached"]]
    assert simulated and all(r["platform"] == platform_description() for r in simulated)
    checked = [r for r in simulated if "checked" in r]
    assert checked and {r["checked"] for r in checked} <= {"best", "sample"}
    agreed = [r for r in checked if r["verified_by"]]
    assert agreed and all(r["verified_by"] != r["worker"] for r in agreed)


@pytest.mark.long
def test_a_liar_on_another_platform_beside_one_honest_worker_cannot_hold_an_evaluation_forever(tmp_path):
    """Two workers on different platforms that disagree cannot be told apart, so their check fails and
    the evaluation goes out again, and the eager liar takes it again. Each failed check is an attempt:
    after ``max_attempts`` the evaluation is given up (lost, replaced), not re-dispatched for ever."""
    from collections import Counter

    cfg = small_config(30, verify_fraction=0.0, max_attempts=2, min_deadline=0.3, deadline_factor=1.0)
    run = RunningCoordinator(cfg)
    failed: Counter[int] = Counter()  # failed checks per evaluation
    lost: list[int] = []

    def on_event(kind, p):
        if kind == "redispatched" and "no answers agreed" in p[2]:
            failed[p[0]] += 1
        elif kind == "lost":
            lost.append(p[0])

    run.coordinator.subscribe(on_event)
    run.start()
    honest = WorkerProcess(run.endpoint, tmp_path / "w.log")
    alive = run.coordinator.stats.workers_alive
    wait_until(lambda: len(alive) >= 1, what="the honest worker")
    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, lying_answer, "liar", "Plan9-vax python 0.1")
    liar.start()
    try:
        summary = run.finish(timeout=240)
        assert summary.best_fitness > 1e-6  # no fake best was accepted
        assert failed, "the liar's bests were checked and failed (else this test tests nothing)"
        assert max(failed.values()) <= cfg.farm.max_attempts
        assert set(failed) & set(lost)  # given up, not sent out again for ever
        assert summary.stats.platform_differences >= 1 and summary.stats.convictions == 0
    finally:
        liar.close()
        honest.stop()
        run.close()


def test_a_liar_alone_on_the_bus_first_has_its_fake_best_checked_late_and_taken_back(tmp_path):
    """A liar that is on the bus before anyone else looks like a one-worker farm: its would-be best is
    accepted unverified. Once honest workers come, that best is checked late; two agree against it,
    so it is taken back, the liar convicted, and the run's best (and the record's) is an honest one."""
    from app.run_bus import attach, summary_metadata
    from coordinator.listener import RecordListener
    from record.reader import load_run
    from worker.worker import platform_description

    cfg = small_config(1000)  # the defaults: every would-be best and 2 % of the rest checked
    run = RunningCoordinator(cfg)
    path = tmp_path / "run.mcap"
    recorder = RecordListener(path, cfg, run.coordinator.run_id)
    attach(recorder, run.coordinator, cfg)
    run.start()

    answered = [0]

    def lie(task):  # its first batch; then it keeps what it takes, so only the late check can catch it
        answered[0] += 1
        return lying_answer(task) if answered[0] <= 8 else None

    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, lie, "liar", platform_description())
    liar.start()
    engine = run.coordinator.engine
    wait_until(lambda: engine.stats.best_fitness <= 1e-9, what="the liar's unverified best")
    assert run.coordinator.stats.unverified >= 1
    honest = [WorkerProcess(run.endpoint, tmp_path / f"w{i}.log") for i in range(2)]
    summary = None
    try:
        summary = run.finish(timeout=240)
        assert summary.best_fitness > 1e-6  # the fake best was taken back
        assert summary.stats.convictions >= 1 and summary.stats.per_worker[liar.name] > 0
        assert engine.stats.retracted >= 1
    finally:
        liar.close()
        for w in honest:
            w.stop()
        run.close()
        recorder.close(summary_metadata(summary) if summary is not None else None)
    log = load_run(path)
    assert log.events["late_check"] >= 1 and log.events["retracted"] >= 1
    assert log.best is not None and log.best["fitness"] == summary.best_fitness > 1e-6


def test_taking_back_many_results_at_once_is_taking_them_back_one_by_one():
    """A conviction takes back all of a worker's results in one pass; `farm rerun` replays the record's
    retractions one by one (op 4), so the two must leave the engine in the same state."""
    from collections import Counter

    from test_engine import fake, make

    def engine_after_tells():
        eng = make()
        for _ in range(30):
            for r in eng.ask(8):
                eng.tell(r.eval_id, fake(r.genome))
        return eng

    batch, single = engine_after_tells(), engine_after_tells()
    assert batch.digest() == single.digest()
    members = Counter(batch.individuals[i].source for i in batch.queue)
    shared = [e for e, n in members.items() if n >= 2]  # results that score several members (the cache)
    assert shared, "no result scores two queue members: the order of their re-evaluation is untested"
    liar = [*shared, *[e for e, n in members.items() if n == 1][:5], 10**6]  # 10**6: never used
    batch.retract_many(liar)
    for e in liar:
        single.retract(e)
    assert batch.digest() == single.digest() and batch.stats.retracted == single.stats.retracted
    assert not set(liar) & batch.sources_in_use()
    for _ in range(5):  # the queue's order and the re-evaluations' order show in what follows
        a, b = batch.ask(8), single.ask(8)
        assert [(r.eval_id, r.individual, r.genome) for r in a] == [
            (r.eval_id, r.individual, r.genome) for r in b
        ]
        for ra, rb in zip(a, b, strict=True):
            batch.tell(ra.eval_id, fake(ra.genome))
            single.tell(rb.eval_id, fake(rb.genome))
    assert batch.digest() == single.digest()


# -- the coordinator's late checks, driven by hand: no bus, a clock of our own ----------------------------
class HandDriven:
    """A coordinator with no session: work is taken and answered by calling it, as its loop would."""

    def __init__(self, cfg=None, **farm):
        from coordinator.coordinator import Coordinator

        self.now = 100.0
        cfg = cfg or small_config(10_000, **farm)
        self.c = Coordinator(cfg, None, "run-by-hand", clock=lambda: self.now, run_key=bytes(32))

    def join(self, *workers):
        self.c.stats.workers_alive.update(workers)

    def take(self, worker, want=1):
        return self.c._take(worker, want, self.now)

    def answer(self, worker, task, error, platform=HERE, token=None):
        from farm.wire import WireResult

        # a walk has no channel and no bound, and without a channel (CMA-ES) every run is complete
        whole = task.complete or self.c.cfg.task.signed_fitness or not self.c.cfg.task.channel.enabled
        width = np.inf if whole else task.channel_width  # else a complete run inside the channel
        n = self.c.cfg.task.sim.n_steps
        profile = complete_profile(error, n, width, np.inf if whole else task.bound)
        r = WireResult(task.eval_id, task.attempt, profile, 0.001, None, None,
                       task.token if token is None else token, platform)  # fmt: skip
        self.c._on_result(worker, r, self.now)

    def tick(self, seconds=0.0):
        self.now += seconds
        self.c._sweep_deadlines(self.now)
        self.c.checks.check_late(self.now)

    def fake_best_alone(self, *checkers):
        """A liar alone on the bus makes a fake best (accepted unverified); then ``checkers`` join
        and its late check opens. Returns the liar's task."""
        self.join("liar")
        fake = self.take("liar")[0]
        self.answer("liar", fake, 1e-9)
        self.join(*checkers)
        self.tick()
        return fake


def test_a_best_accepted_alone_is_checked_late_and_a_check_answer_counts_only_with_its_token():
    h = HandDriven()
    h.join("liar")
    fake = h.take("liar")[0]
    h.answer("liar", fake, 1e-9)  # nobody else there: accepted unverified
    assert h.c.engine.stats.best_fitness == 1e-9 and h.c.stats.unverified == 1
    h.join("a", "b")
    h.tick()
    assert h.c.stats.late_checks == 1
    # a second id of the liar's answers the held check, which nobody has been given yet: forged, no vote
    h.answer("liar-2", fake, 1e-9, token=b"\0" * 16)
    assert h.c.stats.forged == 1 and len(h.c.checks.held[fake.eval_id].answers) == 1
    check = h.take("a")[0]
    assert check.eval_id == fake.eval_id  # checks go first
    h.answer("a", check, 7.0)  # the honest answer disagrees: a third worker decides
    third = h.take("b")[0]
    assert third.eval_id == fake.eval_id
    h.answer("b", third, 7.0)
    assert h.c.engine.stats.best_fitness > 1e-6 and h.c.stats.convictions == 1  # taken back
    assert fake.eval_id not in h.c.checks.held and fake.eval_id not in h.c.checks.late_requests
    assert fake.eval_id not in h.c.dispatch.inflight and fake.eval_id not in h.c.dispatch.issued


def test_a_late_check_that_another_platform_disagrees_with_waits_for_a_worker_that_has_not_answered():
    h = HandDriven()
    fake = h.fake_best_alone("far")
    check = h.take("far")[0]
    h.answer("far", check, 7.0, platform="Plan9-vax python 0.1")  # disagrees, from another platform
    h.tick(60.0)  # nobody else comes: the check times out without a decision
    assert h.c.engine.stats.best_fitness == 1e-9 and h.c.stats.convictions == 0
    assert fake.eval_id not in h.c.checks.held and h.c.stats.late_checks == 1
    h.tick()
    assert h.c.stats.late_checks == 1  # "far" has answered it: it is not asked again
    h.join("near")
    h.tick()
    assert h.c.stats.late_checks == 2
    again = h.take("near")[0]
    assert again.eval_id == fake.eval_id
    h.answer("near", again, 7.0)  # agrees with "far", on the liar's platform: out-voted, convicted
    assert h.c.engine.stats.best_fitness > 1e-6 and h.c.stats.convictions == 1


def test_a_conviction_elsewhere_drops_the_late_check_of_the_liars_best_without_blaming_its_checker():
    from coordinator.quota import Standing

    h = HandDriven(verify_fraction=0.0)
    fake = h.fake_best_alone("a", "b")
    check = h.take("a")[0]  # "a" holds the late check when the liar is convicted of something else
    h.c.checks.convict("liar", 999, "a test's conviction", h.now)
    assert h.c.engine.stats.best_fitness > 1e-6  # taken back with all it told
    assert fake.eval_id not in h.c.checks.held and fake.eval_id not in h.c.dispatch.inflight
    assert fake.eval_id not in h.c.checks.late_requests and fake.eval_id not in h.c.dispatch.issued
    h.answer("a", check, 7.0)  # its late answer is a duplicate, not a fresh result nor a deadline miss
    h.tick(60.0)
    assert h.c.stats.deadline_misses == 0 and h.c.quota.standing("a", h.now) is Standing.GOOD


def test_a_retracted_best_gives_way_to_the_best_result_told_while_it_stood():
    from test_engine import make

    eng = make()
    reqs = eng.ask(3)
    for r, e in zip(reqs, (5.0, 1e-9, 3.0), strict=True):  # the 3.0 was no best when it came
        eng.tell(r.eval_id, complete_profile(e, N))
    eng.retract(reqs[1].eval_id)
    assert eng.stats.best_fitness == 3.0 and eng.stats.best_genome == reqs[2].genome
    assert eng.best_result() == reqs[2].eval_id
    eng.retract(reqs[2].eval_id)  # and a retraction of that one moves it on again
    assert eng.stats.best_fitness == 5.0 and eng.best_result() == reqs[0].eval_id


def test_an_engine_resumed_from_a_checkpoint_without_bests_keeps_its_best_when_a_later_one_is_false():
    import pickle

    from test_engine import make

    eng = make()
    reqs = eng.ask(2)
    eng.tell(reqs[0].eval_id, complete_profile(0.5, N))
    state = eng.__getstate__()
    del state["_bests"]  # as a checkpoint of the build before bests could be taken back
    old = type(eng).__new__(type(eng))
    old.__setstate__(pickle.loads(pickle.dumps(state)))
    liar = old.ask(1)[0]
    old.tell(liar.eval_id, complete_profile(1e-9, N))
    old.retract(liar.eval_id)
    assert old.stats.best_fitness == 0.5 and old.stats.best_genome == reqs[0].genome


def test_an_answer_sent_again_after_its_check_failed_is_forged_and_opens_no_new_check():
    h = HandDriven()
    h.join("liar", "far")
    task = h.take("liar")[0]
    h.answer("liar", task, 1e-9)  # a would-be best: held for a check
    check = h.take("far")[0]
    h.answer("far", check, 7.0, platform="Plan9-vax python 0.1")  # disagrees, from another platform
    h.tick(60.0)  # nobody else: the check fails and the evaluation waits to go out again
    assert h.c.stats.failed_checks == 1 and task.eval_id not in h.c.checks.held
    checks, forged = h.c.stats.checks, h.c.stats.forged
    h.answer("liar", task, 1e-9)  # its rejected answer once more, with its old token
    assert h.c.stats.forged == forged + 1 and h.c.stats.checks == checks
    assert h.c.engine.stats.best_fitness > 1e-6


def test_a_best_outvoted_late_takes_back_everything_its_worker_told_though_its_platform_differs():
    h = HandDriven(verify_fraction=0.0)
    h.join("liar")
    best, second = h.take("liar", 2)
    elsewhere = "Plan9-vax python 0.1"
    h.answer("liar", best, 1e-9, platform=elsewhere)  # a best, unverified
    h.answer("liar", second, 1e-6, platform=elsewhere)  # no best: never checked
    assert h.c.engine.stats.best_fitness == 1e-9
    h.join("a", "b")
    h.tick()
    h.answer("a", h.take("a")[0], 7.0)
    h.answer("b", h.take("b")[0], 7.0)  # two agree against it
    assert h.c.stats.convictions == 0  # another platform: nobody is punished...
    assert h.c.engine.stats.best_fitness > 1e-6  # ...but its 1e-6, never checked, is no best either
    assert not {best.eval_id, second.eval_id} & h.c.engine.sources_in_use()


def test_a_newcomer_claiming_a_lone_honest_workers_platform_cannot_frame_it_in_a_late_check():
    h = HandDriven(verify_fraction=0.0)
    h.join("honest")
    task = h.take("honest")[0]
    h.answer("honest", task, 3.0)  # alone: its best is accepted unverified
    h.join("liar")
    h.tick()
    h.answer("liar", h.take("liar")[0], 1e-9)  # disagrees, on the honest worker's platform
    h.tick(60.0)  # nobody else comes: undecided, and nobody is punished for it
    assert h.c.stats.convictions == 0 and h.c.engine.stats.best_fitness == 3.0
    h.join("third")
    h.tick()
    third = h.take("third")[0]
    assert third.eval_id == task.eval_id  # a worker that has not answered it decides
    h.answer("third", third, 3.0)
    assert h.c.engine.stats.best_fitness == 3.0 and h.c.stats.convictions == 1
    assert h.c.quota.standing("honest", h.now).value == "alive"


def test_a_worker_that_refuses_a_check_is_not_offered_it_again():
    h = HandDriven()
    fake = h.fake_best_alone("refuser")
    check = h.take("refuser")[0]
    assert check.eval_id == fake.eval_id
    from farm.wire import WireResult

    refusal = WireResult(check.eval_id, check.attempt, None, 0.0, "no", None, check.token, HERE)
    h.c._on_result("refuser", refusal, h.now)
    again = h.take("refuser")
    assert again and all(t.eval_id != fake.eval_id for t in again)


def test_cmaes_takes_back_a_liars_results_below_its_best_too():
    from test_cmaes import CMA

    from coordinator.cmaes import CmaEs
    from farm.config import config_from_dict

    cfg = config_from_dict(CMA)
    es = CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=1)
    honest, fake, other = es.ask(3)
    for r, e in ((honest, 5.0), (fake, 1e-9), (other, 1e-6)):
        es.tell(r.eval_id, complete_profile(e, N))
    used = es.sources_in_use()
    assert {fake.eval_id, other.eval_id} <= used  # what a conviction must take back
    es.retract_many([fake.eval_id, other.eval_id])
    assert es.stats.best_fitness == 5.0 and es.best_result() == honest.eval_id


def test_the_record_marks_a_restored_best_and_inspect_leaves_the_retracted_one_out(tmp_path):
    import jsonschema

    from coordinator.events import Best, NewBest
    from coordinator.listener import RecordListener
    from farm.genome import GenomeKind, random_genome
    from record.reader import iter_messages, load_run
    from record.schemas import JSON_SCHEMAS

    cfg = small_config(10)
    path = tmp_path / "run.mcap"
    rec = RecordListener(path, cfg, "run-x", overwrite=True)
    honest, fake = (
        random_genome(GenomeKind.INSTRUCTIONS, cfg.task.bounds, 5, np.random.default_rng(s)) for s in (1, 2)
    )
    rec.on_engine(NewBest(1, 1, honest, 0.5, 10, 100, source=0))  # a best answered from the cache of run 0
    rec.on_engine(NewBest(2, 2, fake, 1e-9, 11, 110))
    rec.on_engine(Retracted(2, (), Best(0, 1, honest, 0.5), 0.5))
    rec.close(None)
    bests = [json.loads(d) for _, _, d in iter_messages(path, ["/best"])]
    for b in bests:
        jsonschema.validate(b, JSON_SCHEMAS["legfarm.Best"])
    assert [b.get("restored", False) for b in bests] == [False, False, True] and bests[0]["source"] == 0
    run = load_run(path)
    assert run.best is not None and run.best["fitness"] == 0.5 and 2 not in {b["eval_id"] for b in run.bests}


# -- a generational optimiser's samples: told at once, audited after (coordinator/checks.py) --------------
def test_a_result_of_the_coordinators_own_worker_is_taken_unchecked_and_counted():
    """A local worker (its identity made by the coordinator, Coordinator.trust) is not checked: its
    would-be best is told at once; a stranger's best is still held until another worker agrees, and
    the trusted worker may be the one that checks it."""
    h = HandDriven()
    h.join("own", "stranger")
    h.c.trust(["own"])
    mine = h.take("own")[0]
    h.answer("own", mine, 5.0)  # the run's first best
    assert h.c.engine.stats.best_fitness == 5.0 and mine.eval_id not in h.c.checks.held
    assert h.c.stats.trusted == 1 and h.c.stats.checks == 0
    theirs = h.take("stranger")[0]
    h.answer("stranger", theirs, 1.0)  # a better one, from a worker the coordinator did not start
    assert h.c.engine.stats.best_fitness == 5.0 and theirs.eval_id in h.c.checks.held
    check = h.take("own")[0]
    assert check.eval_id == theirs.eval_id  # checks go first, to the trusted worker as to any
    h.answer("own", check, 1.0)
    assert h.c.engine.stats.best_fitness == 1.0 and h.c.stats.verified == 1
    assert h.c.stats.trusted == 1  # a check's answer is no result of its own


def test_a_local_worker_convicted_all_the_same_is_checked_from_then_on():
    """Two strangers that agree outvote a trusted worker's answer to a check (a broken local build, or
    two colluders): it is convicted like any worker, and trusted no more."""
    h = HandDriven()
    h.join("own", "s1", "s2")
    h.c.trust(["own"])
    theirs = h.take("s1")[0]
    h.answer("s1", theirs, 1.0)  # a would-be best of a stranger's: held
    check = h.take("own")[0]
    assert check.eval_id == theirs.eval_id
    h.answer("own", check, 9.0)  # disagrees: a third worker decides
    third = h.take("s2")[0]
    h.answer("s2", third, 1.0)
    assert h.c.stats.convictions == 1 and "own" not in h.c.checks.trusted


def test_a_cmaes_generation_is_not_held_up_by_its_own_workers_bests():
    """Every result a new best: a stranger's generation waits for their checks, the coordinator's own
    workers' generation is told whole and the next one sampled."""
    for trusted in (False, True):
        h = _cmaes_by_hand(verify_bests=True, verify_fraction=0.0)
        h.join("a", "b")
        if trusted:
            h.c.trust(["a", "b"])
        tasks = [(w, t) for w in ("a", "b") for t in h.take(w, 1000)]  # the whole generation
        for i, (worker, task) in enumerate(tasks):
            h.answer(worker, task, 10.0 - i * 0.1)
        held, told = len(h.c.checks.held), h.c.engine.stats.tournaments
        if trusted:
            assert held == 0 and told == 1 and h.c.stats.trusted == len(tasks) and h.c.stats.checks == 0
        else:
            assert held == len(tasks) and told == 0 and h.c.stats.trusted == 0


def _cmaes_by_hand(**farm):
    from test_cmaes import CMA

    from farm.config import config_from_dict

    cfg = config_from_dict({**CMA, "farm": {"verify_bests": False, "verify_fraction": 1.0, **farm}})
    return HandDriven(cfg)


def test_a_cmaes_sample_is_told_at_once_and_checked_after_by_another_worker():
    """A held sample held up CMA-ES's whole generation; an audited one holds up nothing."""
    h = _cmaes_by_hand()
    h.join("a", "b")
    task = h.take("a")[0]
    h.answer("a", task, 3.0)
    c = h.c
    assert c.engine.stats.evaluations == 1 and c.engine.request(task.eval_id) is None  # told
    assert c.checks.held[task.eval_id].reason == "audit" and c.stats.audits == 1
    assert not c.checks.any_for("a")  # never its own worker's to check
    check = h.take("b")[0]  # checks first
    assert check.eval_id == task.eval_id and check.token != task.token
    h.answer("b", check, 3.0)
    assert task.eval_id not in c.checks.held and c.stats.verified == 1 and c.stats.convictions == 0
    assert c.engine.stats.evaluations == 1  # told once


def test_an_audit_outvoted_by_two_that_agree_convicts_its_worker_and_takes_its_results_back():
    h = _cmaes_by_hand()
    h.join("liar", "b", "c")
    events: list[tuple[str, object]] = []
    h.c.subscribe(lambda kind, p: events.append((kind, p)))
    fake = h.take("liar")[0]
    h.answer("liar", fake, 1e-6)  # a best: told, its worker remembered
    assert h.c.engine.best_result() == fake.eval_id
    first = h.take("b")[0]
    h.answer("b", first, 2.0)  # the true score
    assert h.c.stats.verified == 0 and fake.eval_id in h.c.checks.held  # one against one: a third
    second = h.take("c")[0]
    assert second.eval_id == fake.eval_id
    h.answer("c", second, 2.0)
    assert h.c.stats.convictions == 1 and h.c.engine.stats.retracted >= 1
    assert h.c.engine.best_result() != fake.eval_id  # its best is gone
    assert any(k == "late_checked" and "audited after use, taken back" in p[2] for k, p in events)


@pytest.mark.parametrize("third", [True, False])
def test_an_audit_two_workers_dispute_is_dropped_in_time_and_punishes_nobody(third):
    """Two answers that disagree: the first-answer rule of held checks would let two colluding ids
    frame an honest worker, so an audit, which holds nothing up, convicts nobody; the disputed result
    is taken back where it is used. With a third worker there the audits wait for it until their
    deadlines; with nobody else they settle at once, as their deadlines would settle them. Two audits
    of one worker expiring in one sweep (a gathering worker sends them in one request) settle without
    tripping over each other."""
    h = _cmaes_by_hand()
    h.join("a", "b", *(["c"] if third else []))
    t1, t2 = h.take("a", 2)
    h.answer("a", t1, 5.0)
    h.answer("a", t2, 6.0)
    assert h.c.engine.best_result() == t1.eval_id and h.c.stats.audits == 2
    c1, c2 = h.take("b", 2)
    h.answer("b", c1, 2.0)
    h.answer("b", c2, 2.0)
    assert len(h.c.checks.held) == (2 if third else 0) and h.c.stats.convictions == 0  # a third may come
    h.tick(10 * h.c.dispatch.deadline())  # past their time
    assert not h.c.checks.held and not h.c.checks.late_requests
    assert h.c.stats.convictions == 0 and h.c.stats.failed_checks == 2
    assert h.c.engine.best_result() != t1.eval_id  # the disputed best is taken back
    h.c.checks.settle_all(h.now)


def test_two_colluding_ids_cannot_frame_an_honest_worker_through_its_audit():
    """One disagrees with the honest answer, the other gives a third answer: three that disagree."""
    h = _cmaes_by_hand()
    h.join("honest", "l1", "l2")
    task = h.take("honest")[0]
    h.answer("honest", task, 3.0)
    h.answer("l1", h.take("l1")[0], 4.0)
    h.answer("l2", h.take("l2")[0], 5.0)
    assert task.eval_id not in h.c.checks.held and h.c.stats.failed_checks == 1
    assert h.c.stats.convictions == 0
    standing = h.c.quota.standing("honest", h.now).value
    assert standing not in ("quarantined", "probation"), standing


def test_a_settled_audit_leaves_no_books_behind_in_the_coordinator_or_the_record(tmp_path):
    from coordinator.listener import RecordListener

    h = _cmaes_by_hand()
    listener = RecordListener(tmp_path / "run.mcap", h.c.cfg, "run-by-hand", clock=lambda: h.now)
    h.c.subscribe(listener.on_farm)
    h.join("a", "b")
    for i in range(20):
        h.now += 1.0
        h.answer("a", h.take("a")[0], 3.0 + i)  # sampled (fraction 1.0): told, audited
        h.answer("b", h.take("b")[0], 3.0 + i)  # the audit agrees
    d = h.c.dispatch
    assert h.c.stats.verified == 20 and not h.c.checks.held and not h.c.checks.late_requests
    assert not d.inflight and not d.issued and not d.check_dispatches
    assert not listener._dispatched and not listener._verified
    listener.close()


def test_a_slow_worker_takes_no_more_checks_than_half_a_deadline_holds():
    h = _cmaes_by_hand()
    h.join("a", "b")
    for t in h.take("a", 7):
        h.answer("a", t, 3.0)
    assert len(h.c.checks.queue) >= 5
    h.c.tail.queried("b", h.now, 0, 0, 0.001)
    h.c.tail._workers["b"].per_task = 1.0  # measured at a second a task: the deadline is 2 s
    assert len(h.take("b", 64)) == 1


def test_the_gp_still_holds_a_sample_until_another_worker_agrees():
    h = HandDriven(verify_bests=False, verify_fraction=1.0)
    h.join("a", "b")
    task = h.take("a")[0]
    h.answer("a", task, 3.0)
    assert h.c.engine.request(task.eval_id) is not None  # not told yet
    assert h.c.checks.held[task.eval_id].reason == "sample" and h.c.stats.audits == 0


@pytest.mark.long
def test_the_local_workers_go_unchecked_and_check_a_liar_that_joins_through_the_real_farm(tmp_path):
    """`farm coordinator --local-workers 2` on the demo's CMA-ES, and a peer with the run key that
    answers every task with a made-up score. The local workers' identities are the coordinator's own
    (LEGFARM_WORKER_IDENTITY), so none of their results is held or checked, bests included; the
    liar's are audited by them, and it is convicted. The record says both."""
    import re
    import subprocess
    import sys

    from farmkit import free_port

    from record.reader import iter_messages, load_run
    from worker.worker import platform_description

    text = (ROOT / "configs" / "demo.toml").read_text()
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        text.replace("max_wall_time = 60 ", "max_wall_time = 8 ") + "\n[farm]\nverify_fraction = 0.5\n"
    )
    n = load_config(cfg).task.sim.n_steps
    out, endpoint = tmp_path / "run.mcap", f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "coordinator.log"
    with log.open("w") as f:
        coordinator = subprocess.Popen(
            [sys.executable, "-m", "app", "coordinator", "-c", str(cfg), "--local-workers", "2",
             "--listen", endpoint, "-o", str(out)],
            stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    liar, given = None, set()  # the tasks the liar was given
    try:
        wait_until(lambda: re.search(r"^run (\S+):", log.read_text(), re.M), timeout=60, what="the run")
        run_id = re.search(r"^run (\S+):", log.read_text(), re.M).group(1)
        liar = ScriptedWorker(
            endpoint, run_id, lambda task: (given.add(task.eval_id), complete_profile(1e3, n))[1], "liar",
            platform_description(),
        ).start()  # fmt: skip
        code = coordinator.wait(timeout=120)
    finally:
        if coordinator.poll() is None:
            coordinator.kill()
        if liar is not None:
            liar.close()
    printed = log.read_text()
    assert code == 0 and "Traceback" not in printed, printed
    info = load_run(out).metadata["summary"]  # the run's counts
    assert liar.tasks > 0 and int(info["convictions"]) >= 1, info
    assert int(info["trusted"]) > 0 and int(info["checks"]) > 0, info
    assert f"{info['trusted']} results of its own local workers not checked" in printed
    # every result held for a check had the liar's hand in it (its first answer was the liar's; the
    # accepted one may be a local worker's): none of the local workers' own was checked
    checked, liar_results = set(), 0
    for _, _, data in iter_messages(out, topics={"/evaluation"}):
        m = json.loads(data)
        liar_results += m["worker"].startswith("liar")
        if "checked" in m:
            checked.add(m["eval_id"])
    assert liar_results > 0 and checked and checked <= given, (checked - given, info)


def test_a_cmaes_liar_is_caught_by_the_audits_of_its_results_through_the_real_farm(tmp_path):
    """Real CMA-ES over real Zenoh: two honest worker processes and a peer that answers every task with
    a poor, made-up score; bests go unchecked, so only the sampled audits can catch it. Its results
    are told at once and audited in later generations: it is convicted, and no made-up score stays
    the run's best."""
    from worker.worker import platform_description

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_tournaments=15, max_wall_time=120.0),
        farm=dataclasses.replace(cfg.farm, verify_fraction=0.5, verify_bests=False),
    )
    n = cfg.task.sim.n_steps
    run = RunningCoordinator(cfg)
    run.start()
    honest = [WorkerProcess(run.endpoint, tmp_path / f"w{i}.log") for i in range(2)]
    alive = run.coordinator.stats.workers_alive
    wait_until(lambda: len(alive) >= 2, what="the honest workers")
    made_up = 1e3
    liar = ScriptedWorker(
        run.endpoint, run.coordinator.run_id, lambda task: complete_profile(made_up, n), "liar",
        platform_description(),
    ).start()  # fmt: skip
    try:
        summary = run.finish(timeout=240)
        fs = summary.stats
        assert liar.tasks > 0
        assert fs.audits > 0 and fs.convictions >= 1, fs
        c = run.coordinator
        assert c.quota.standing(liar.name, c.clock()).value in ("quarantined", "probation")
        assert summary.best_fitness < made_up
    finally:
        liar.close()
        for w in honest:
            w.stop()
        run.close()
