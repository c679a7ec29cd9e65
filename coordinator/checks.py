"""Verification in flight (coordinator/verify.py judges, this keeps the books; docs/protocol.md):

- results held until another worker, with its own task and token, agrees;
- a generational optimiser's sampled results audited after use: told at once, checked in the next
  generation's batches, their worker convicted and its results taken back if they were false;
- bests accepted with nobody else there to check them, checked late once a checker comes;
- who told each result the engine still uses, so that a convicted worker's results are taken back.

The coordinator hands results here and asks for checkers' tasks first; what is settled goes back to it
through ``tell`` (an agreed result for the engine) and ``put_back`` (a dispatch to send elsewhere).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from coordinator.dispatch import Dispatch, Dispatcher
from coordinator.events import EvalRequest
from coordinator.optimizer import AskTell
from coordinator.quota import Standing, WorkerQuota
from coordinator.stats import CoordinatorStats
from coordinator.verify import Answer, Check, Judgement, Outcome, Verifier
from farm.config import FarmConfig
from farm.wire import WireResult

log = logging.getLogger("farm.coordinator")
LATE = "late"  # a check's reason: a best accepted unverified, checked once another worker is there
AUDIT = "audit"  # a check's reason: a sampled result a generational optimiser was told, checked after
CHECK_DEADLINES = 3  # deadlines a held result waits for its checkers before it is settled without them
TELLERS_PRUNE = 10_000  # results told between two prunings of who told what
MAX_UNVERIFIED_BESTS = 1000  # bests accepted unverified that are remembered for a late check

Tell = Callable[[str, WireResult, Dispatch | None, float], None]


def _answers_text(check: Check) -> str:
    return ", ".join(f"{a.worker}: {a.profile.error:.6g} in {a.profile.steps} steps" for a in check.answers)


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


class Checks:
    def __init__(
        self,
        cfg: FarmConfig,
        engine: AskTell,
        dispatch: Dispatcher,
        quota: WorkerQuota,
        stats: CoordinatorStats,
        emit: Callable[[str, object], None],
        tell: Tell,
        put_back: Callable[[Dispatch, str], None],
    ) -> None:
        farm = cfg.farm
        self.verifier = Verifier(
            farm.verify_fraction, farm.verify_bests, farm.verify_tolerance, seed=cfg.run.seed ^ 0x5E_11F1
        )
        self.engine = engine
        self.dispatch = dispatch
        self.quota = quota
        self.stats = stats
        self._emit = emit
        self._tell = tell
        self._put_back = put_back
        self.held: dict[int, Check] = {}  # held results, by eval id, until another worker agrees
        self.queue: deque[int] = deque()  # checks waiting for a checker
        # bests accepted unverified (nobody else could check them), by eval id, with their requests:
        # the run's best among them is checked late once another worker is there, taken back if a lie
        self.unverified: dict[int, UnverifiedBest] = {}
        self.late_requests: dict[int, EvalRequest] = {}  # late checks' requests (no longer outstanding)
        # who told each result the engine may still use: a convicted worker's are taken back. Pruned to
        # what the engine uses (its cache, queue and bests) every TELLERS_PRUNE results
        self.tellers: dict[int, str] = {}
        self._tellers_pruned_at = 0
        # a held sample holds up a generational optimiser's whole generation (CMA-ES samples the next
        # only once all of it is told), and is known only at the generation's end, when its worker
        # gathers: its check ran after both workers' batches, a simulation and two round trips a
        # generation. A sample is a spot check for liars, not a filter (the unsampled results of a
        # liar go in unchecked either way), so there it is told at once and audited after
        self.audit_samples = engine.generation_left is not None
        # the coordinator's own local workers (app/local_processes.py made their identities): their
        # results are not checked, as checking them against each other, the same build on the same
        # host, shows nothing a liar could hide. They check the others' results as any worker does
        self.trusted: frozenset[str] = frozenset()

    # -- what the coordinator asks ----------------------------------------------------------------------
    def requests_for(self, worker: str, want: int) -> list[EvalRequest]:
        """Up to ``want`` checks for ``worker`` to answer: never its own answer's (a check must come
        from another worker), never one it refused."""
        reqs: list[EvalRequest] = []
        skipped: list[int] = []
        while self.queue and len(reqs) < want:
            eval_id = self.queue.popleft()
            check = self.held.get(eval_id)
            if check is None or not check.waiting:
                continue  # settled, or a checker has it
            if check.answered_by(worker):
                skipped.append(eval_id)
                continue
            req = self.engine.request(eval_id) or self.late_requests.get(eval_id)
            if req is not None:
                check.waiting = False
                self.dispatch.check_dispatches[eval_id] += 1
                reqs.append(req)
        self.queue.extendleft(reversed(skipped))
        return reqs

    def any_for(self, worker: str) -> bool:
        """Whether a waiting check may go to ``worker`` (requests_for would give it one)."""
        for eval_id in self.queue:
            check = self.held.get(eval_id)
            if check is not None and check.waiting and not check.answered_by(worker):
                return True
        return False

    def requeue(self, d: Dispatch) -> bool:
        """A checker's dispatch given up: its check waits for another checker (it times out if none
        comes). False if ``d`` was not a checker's."""
        check = self.held.get(d.eval_id)
        if check is None:
            return False
        self.dispatch.inflight.pop(d.eval_id, None)
        if not check.waiting:
            check.waiting = True
            self.queue.append(d.eval_id)
        return True

    def told(self, eval_id: int, worker: str) -> None:
        """``worker`` told this result to the engine: remembered while the engine may use it."""
        self.tellers[eval_id] = worker
        if len(self.tellers) - self._tellers_pruned_at >= TELLERS_PRUNE:
            used = self.engine.sources_in_use()
            self.tellers = {e: w for e, w in self.tellers.items() if e in used}
            self._tellers_pruned_at = len(self.tellers)

    def open(self, worker: str, r: WireResult, d: Dispatch | None, now: float) -> bool:
        """Hold this first answer until another worker agrees, if it is to be checked and anyone else
        could check it."""
        assert r.profile is not None
        reason = self.verifier.wants(r.profile, self.engine.stats.best_fitness)
        if reason is None:
            return False
        if worker in self.trusted:
            self.stats.trusted += 1
            return False
        if not self.can_check({worker}, now):
            self.stats.unverified += 1  # nobody else to ask: a one-worker farm cannot check itself
            if reason == "best":
                self._remember_unverified_best(r.eval_id, Answer(worker, r.platform, r.profile, r))
            return False
        self.stats.checks += 1
        if reason == "sample" and self.audit_samples:
            self._open_audit(worker, r, now)
            return False  # told now
        self.dispatch.release(d)
        self.dispatch.inflight.pop(r.eval_id, None)
        self.quota.returned(worker, now)
        check = Check(r.eval_id, reason, now, [Answer(worker, r.platform, r.profile, r)], waiting=True)
        self.held[r.eval_id] = check
        self.queue.append(r.eval_id)
        return True

    def _open_audit(self, worker: str, r: WireResult, now: float) -> None:
        """A sample to be told now and checked after, by another worker, with its own task and token."""
        req = self.engine.request(r.eval_id)
        assert r.profile is not None
        if req is None:  # not outstanding: nothing is told after this either (defensive)
            return
        self.stats.audits += 1
        self.late_requests[r.eval_id] = req
        answer = _bare(Answer(worker, r.platform, r.profile, r))
        self.held[r.eval_id] = Check(r.eval_id, AUDIT, now, [answer], waiting=True)
        self.queue.append(r.eval_id)

    def answer(self, check: Check, worker: str, r: WireResult, d: Dispatch | None, now: float) -> None:
        if d is not None and d.worker == worker and not d.expired:  # its current dispatch is answered
            self.quota.released(worker)
            self.dispatch.inflight.pop(r.eval_id, None)
        if check.answered_by(worker):
            self.stats.duplicates += 1
            return
        self.quota.returned(worker, now)
        assert r.profile is not None
        check.answers.append(Answer(worker, r.platform, r.profile, r))
        j = self.verifier.judge(check)
        answered = {a.worker for a in check.answers} | check.declined
        if j.outcome is Outcome.WAIT and not self.can_check(answered, now):
            # nobody else could break the tie: settled now as its deadlines would settle it. Waiting them
            # out held the run a second a check, each time a liar on another platform took a task back
            # (tests/test_verify.py: 30 tournaments in 22 s with one honest worker)
            self._settle_in_time(check, now)
            return
        self.settle(check, j, now)

    def settle_expired(self, now: float) -> None:
        """A check no second (or third) worker took in time is settled without it."""
        if self.held:
            expired = now - CHECK_DEADLINES * self.dispatch.deadline()
            for check in [c for c in self.held.values() if c.opened < expired]:
                self._settle_in_time(check, now)

    def settle_all(self, now: float) -> None:
        """At the end: every held check, trusted only as a check that timed out would be."""
        for check in list(self.held.values()):
            self._settle_in_time(check, now)

    def _settle_in_time(self, check: Check, now: float) -> None:
        if self.held.get(check.eval_id) is not check:  # dropped meanwhile: its worker was convicted
            return
        if check.reason == AUDIT:
            self._expire_audit(check)
        else:
            self.settle(check, self._judge_late(check, now), now)

    # -- settling -------------------------------------------------------------------------------------
    def settle(self, check: Check, j: Judgement, now: float) -> None:
        eval_id = check.eval_id
        if j.outcome is Outcome.WAIT:
            d = self.dispatch.inflight.get(eval_id)
            if not check.waiting and (d is None or d.expired):
                check.waiting = True
                self.queue.append(eval_id)
            return
        del self.held[eval_id]
        self.dispatch.release(self.dispatch.inflight.pop(eval_id, None))
        answers = _answers_text(check)
        if check.reason == LATE:
            self._settle_late(check, j, answers, now)
            return
        if check.reason == AUDIT:
            self._settle_audit(check, j, answers, now)
            return
        self._count_platform_differences(eval_id, j, answers)
        for a in j.convicted:
            self.convict(a.worker, eval_id, answers, now)
        if j.accepted is not None:
            self._accept(check, j, now)
            return
        self.stats.failed_checks += 1  # no agreement: none of these answers counts, evaluate afresh
        answered = {a.worker for a in check.answers}
        issued = self.dispatch.issued.get(eval_id, {})
        self.dispatch.issued[eval_id] = {k: v for k, v in issued.items() if v[0] not in answered}
        why = "no other worker checked it in time" if len(check.answers) == 1 else "no answers agreed"
        # a failed check uses up an attempt: two workers on different platforms that disagree cannot be
        # told apart, and an eager liar would take the evaluation again and again
        self.dispatch.retry_or_give_up(eval_id, check.answers[0].worker, f"{why}: {answers}")

    def _accept(self, check: Check, j: Judgement, now: float) -> None:
        """An answer accepted (agreed with, or unverified with nobody there): the engine is told."""
        assert j.accepted is not None
        eval_id = check.eval_id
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

    # -- late checks of bests accepted unverified ------------------------------------------------------
    def _remember_unverified_best(self, eval_id: int, answer: Answer) -> None:
        req = self.engine.request(eval_id)
        if req is None:  # it is told just after this, so still outstanding: defensive
            return
        self.unverified[eval_id] = UnverifiedBest(_bare(answer), req)
        while len(self.unverified) > MAX_UNVERIFIED_BESTS:
            del self.unverified[next(iter(self.unverified))]

    def check_late(self, now: float) -> None:
        """The run's best, if it was accepted unverified (no other worker was there: a liar first on
        the bus looks like a one-worker farm), is checked as soon as a worker that has not answered it
        can check it. After a retraction the best may be an earlier unverified one: it is next."""
        eval_id = self.engine.best_result()
        u = self.unverified.get(eval_id) if eval_id is not None else None
        if u is None or eval_id in self.held or not self.can_check({a.worker for a in u.answers}, now):
            return
        assert eval_id is not None
        self.stats.checks += 1
        self.stats.late_checks += 1
        self.late_requests[eval_id] = u.request
        # with the earlier checkers' answers: a newcomer that agrees with one of them decides
        self.held[eval_id] = Check(eval_id, LATE, now, list(u.answers), waiting=True)
        self.queue.append(eval_id)

    def _drop_late(self, eval_id: int) -> None:
        """Forget a late check or an audit and its dispatches (its evaluation is told; nothing goes out
        again; the record's listener forgets the checker's dispatch too)."""
        self.held.pop(eval_id, None)
        self.dispatch.release(self.dispatch.inflight.pop(eval_id, None))
        self.late_requests.pop(eval_id, None)
        self.dispatch.forget(eval_id)
        self._emit("check_dropped", eval_id)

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
            u = self.unverified.get(eval_id)
            if u is not None:
                u.answers = [_bare(a) for a in check.answers]
            self.stats.failed_checks += j.outcome is Outcome.FAILED
            why = "no agreement" if len(check.answers) > 1 else "nobody answered in time"
            self._emit("late_checked", (eval_id, first.worker, f"{why}, stands unverified: {answers}"))
            return
        self._count_platform_differences(eval_id, j, answers)
        if j.accepted.worker == first.worker:
            self.unverified.pop(eval_id, None)
            self.stats.verified += 1
            self._emit("late_checked", (eval_id, first.worker, f"verified late: {answers}"))
        else:
            self._take_back_from(first.worker, eval_id)
            self._emit("late_checked", (eval_id, first.worker, f"proved wrong late, taken back: {answers}"))
        for a in j.convicted:
            self.convict(a.worker, eval_id, answers, now)

    # -- audits of samples told at once ----------------------------------------------------------------
    def _settle_audit(self, check: Check, j: Judgement, answers: str, now: float) -> None:
        """A sample told at once, checked. Agreed with, it was true. Otherwise it is taken back (what
        the engine still uses of it: a best, or a result below one), and judged as a held sample is:
        a worker that disagrees on the platform of two that agree is convicted, and with two that
        disagree and nobody else to ask in time the first is, on a shared platform (verify.py). A
        lone answer with nobody else there stands unverified."""
        eval_id = check.eval_id
        first = check.answers[0]
        self._drop_late(eval_id)
        self._count_platform_differences(eval_id, j, answers)
        if j.outcome is Outcome.UNVERIFIED:
            self.stats.unverified += 1
            return
        if j.outcome is Outcome.AGREED and j.accepted is not None and j.accepted.worker == first.worker:
            self.stats.verified += 1
        else:
            self.stats.failed_checks += j.outcome is Outcome.FAILED
            self._take_back_audited(check, answers)
        if j.outcome is Outcome.AGREED:  # only two that agree convict: no first-answer rule (below)
            for a in j.convicted:
                self.convict(a.worker, eval_id, answers, now)

    def _expire_audit(self, check: Check) -> None:
        """An audit not settled in its time (3 deadlines) is dropped, and nobody is punished: it holds
        nothing up, and the first-answer rule of held checks would let two colluding ids frame an
        honest worker (one disagrees, the other takes the tie-break and lets it expire). Disputed, the
        result is taken back where the engine still uses it; unanswered, it stands unverified."""
        answers = _answers_text(check)
        self._drop_late(check.eval_id)
        if len(check.answers) > 1:
            self.stats.failed_checks += 1
            self._take_back_audited(check, f"no agreement in time: {answers}")
        else:
            self.stats.unverified += 1

    def _take_back_audited(self, check: Check, answers: str) -> None:
        used = check.eval_id in self.engine.sources_in_use()
        if used:
            self.engine.retract(check.eval_id)
        why = f"audited after use, {'taken back' if used else 'no longer in use'}: {answers}"
        self._emit("late_checked", (check.eval_id, check.answers[0].worker, why))

    # -- judging and convicting -------------------------------------------------------------------------
    def can_check(self, answered: set[str], now: float) -> bool:
        """Whether a worker other than these is there to check a result: alive, and neither in
        quarantine nor on probation (a worker that lets its tasks expire must not hold checks up)."""
        return any(
            w not in answered
            and w not in self.stats.workers_unable
            and self.quota.standing(w, now) in (Standing.GOOD, Standing.WARNED)
            for w in self.stats.workers_alive
        )

    def _judge_late(self, check: Check, now: float) -> Judgement:
        alone = not self.can_check({a.worker for a in check.answers} | check.declined, now)
        return self.verifier.judge(check, timed_out=True, alone=alone)

    def _take_back_from(self, worker: str, first: int | None = None) -> None:
        """Retract everything ``worker`` told that the engine still uses (``first`` before the rest),
        however old: cached, compared or a best."""
        told = [e for e, w in self.tellers.items() if w == worker]
        for e in told:
            del self.tellers[e]
        used = self.engine.sources_in_use()
        ids = [e for e in told if e in used and e != first]
        if first is not None:
            ids.insert(0, first)
        if ids:
            self.engine.retract_many(ids)
        for e in [e for e, u in self.unverified.items() if u.answer.worker == worker]:
            del self.unverified[e]

    def convict(self, worker: str, eval_id: int, answers: str, now: float) -> None:
        """``worker`` answered a check wrongly on the platform of a worker that agreed: quarantine it,
        take back its results the engine still uses, and give its work to others."""
        self.stats.convictions += 1
        self.stats.quarantines += 1
        length = self.quota.convicted(worker, now)
        why = f"its answer to evaluation {eval_id} was proved wrong ({answers})"
        log.warning("worker %s quarantined for %.0f s: %s", worker, length, why)
        self._emit("quarantined", (worker, length, why))
        if worker in self.trusted:  # a local worker proved wrong (a broken build?) is checked from now on
            self.trusted = self.trusted - {worker}
            log.warning("worker %s, a local worker of this coordinator, is checked from now on", worker)
        self._take_back_from(worker)
        for u in self.unverified.values():  # its answers to them count no more
            u.answers = [a for a in u.answers if a.worker != worker]
        for other in list(self.held.values()):  # its answers to other checks count no more
            if other.reason in (LATE, AUDIT) and other.answers[0].worker == worker:
                self._drop_late(other.eval_id)  # its told result was taken back with the rest
                continue
            if other.answered_by(worker):
                other.answers = [a for a in other.answers if a.worker != worker]
                if not other.answers:
                    del self.held[other.eval_id]
                    d = self.dispatch.inflight.get(other.eval_id)
                    if d is None or d.expired:  # nobody has it: evaluate it afresh
                        self.dispatch.redispatch.append(other.eval_id)
        for d in self.dispatch.of_worker(worker):
            self._put_back(d, "its worker was convicted")
