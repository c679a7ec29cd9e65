"""Who holds which evaluation (docs/protocol.md): every dispatch of an outstanding evaluation with its
token, the attempts each has used, the evaluations waiting to go out again, the deadline, and how many
tasks a worker is asked to take at a time. The coordinator decides what goes where; this keeps the
books, so that a result is accepted only from a worker it was dispatched to, with that dispatch's token.
"""

from __future__ import annotations

import hmac
import logging
import math
import os
from collections import Counter, deque
from collections.abc import Callable, Container
from dataclasses import dataclass

from coordinator.events import EvalRequest
from coordinator.optimizer import AskTell
from coordinator.quota import WorkerQuota
from coordinator.stats import CoordinatorStats
from farm.config import FarmConfig
from farm.wire import MAX_BATCH_HINT, TOKEN_BYTES, WireResult, WireTask

log = logging.getLogger("farm.coordinator")


@dataclass
class Dispatch:
    eval_id: int
    attempt: int
    worker: str
    sent: float
    expired: bool = False  # already put back for re-dispatch


class Dispatcher:
    def __init__(
        self,
        cfg: FarmConfig,
        engine: AskTell,
        quota: WorkerQuota,
        stats: CoordinatorStats,
        emit: Callable[[str, object], None],
    ) -> None:
        self.cfg = cfg
        self.engine = engine
        self.quota = quota
        self.stats = stats
        self._emit = emit
        self.inflight: dict[int, Dispatch] = {}  # each outstanding evaluation's current dispatch
        self.attempts: Counter[int] = Counter()
        # every dispatch of an outstanding evaluation: attempt -> (worker, token). Older attempts stay
        # valid, so a slow worker's late answer still counts once its task was sent elsewhere too.
        self.issued: dict[int, dict[int, tuple[str, bytes]]] = {}
        self.redispatch: deque[int] = deque()  # eval ids to send again, first in line
        self.check_dispatches: Counter[int] = Counter()  # checkers' tasks: they use up no attempt
        # Many workers with slow evaluations each ask once per evaluation; past [farm] query_rate results
        # a second they are asked to take tasks in batches, so that queries cost less per evaluation
        self.batch = 1
        self._rate_mark = (0.0, 0)  # (time, results told) at the last estimate
        self._tokens = b""  # unguessable bytes, handed out from _token_at on (see _token)
        self._token_at = 0

    def _token(self) -> bytes:
        """A fresh dispatch token: the OS's random bytes (as ``secrets.token_bytes``), drawn 256 tokens
        at a time. A getrandom call is a system call, and releases the GIL to Zenoh's waiting threads;
        with the wire's cheaper joint check this gave the no-op farm 7 to 10 % (docs/benchmarks.md)."""
        at = self._token_at
        if at >= len(self._tokens):
            self._tokens, at = os.urandom(TOKEN_BYTES * 256), 0
        self._token_at = at + TOKEN_BYTES
        return self._tokens[at : at + TOKEN_BYTES]

    def issue(self, reqs: list[EvalRequest], worker: str, now: float) -> tuple[WireTask, ...]:
        """Dispatch ``reqs`` to ``worker``: each a new attempt with a token of its own."""
        tasks = []
        for req in reqs:
            attempt = self.attempts[req.eval_id]
            self.attempts[req.eval_id] += 1
            token = self._token()
            self.inflight[req.eval_id] = Dispatch(req.eval_id, attempt, worker, now)
            self.issued.setdefault(req.eval_id, {})[attempt] = (worker, token)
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

    def take_redispatched(self, n: int, held: Container[int]) -> list[EvalRequest]:
        """Up to ``n`` of the evaluations waiting to go out again; those answered meanwhile, or
        ``held`` for a check, are passed over."""
        out: list[EvalRequest] = []
        while self.redispatch and len(out) < n:
            eval_id = self.redispatch.popleft()
            req = self.engine.request(eval_id)
            if req is not None and eval_id not in held:
                out.append(req)
        return out

    def dispatched_to(self, worker: str, r: WireResult) -> bool:
        """Whether this result answers a dispatch of its evaluation to ``worker``, with its token."""
        issued = self.issued.get(r.eval_id, {}).get(r.attempt)
        return issued is not None and issued[0] == worker and hmac.compare_digest(issued[1], r.token)

    def release(self, d: Dispatch | None) -> None:
        """Whoever holds the dispatch ``d`` holds it no more (nothing if it was put back already)."""
        if d is not None and not d.expired:
            self.quota.released(d.worker)

    def forget(self, eval_id: int) -> None:
        """An evaluation told or given up: none of its dispatches counts any more."""
        self.inflight.pop(eval_id, None)
        self.attempts.pop(eval_id, None)
        self.check_dispatches.pop(eval_id, None)
        self.issued.pop(eval_id, None)

    def expire(self, d: Dispatch, reason: str) -> None:
        """``d`` is given up on (its worker left, refused it, missed the deadline): it goes out again."""
        d.expired = True
        if reason != "deadline":  # a deadline's expiries go to the quota by worker (the coordinator's sweep)
            self.quota.released(d.worker)

    def retry_or_give_up(self, eval_id: int, worker: str, reason: str) -> None:
        """Dispatch the evaluation again, or give it up as lost once its attempts (checks aside) are
        used up; the engine then replaces its individual."""
        attempts = self.attempts[eval_id] - self.check_dispatches[eval_id]
        if attempts >= self.cfg.farm.max_attempts:
            log.warning("evaluation %d given up after %d attempts (%s)", eval_id, attempts, reason)
            self.engine.abandon(eval_id)
            self.forget(eval_id)
            self._emit("lost", (eval_id, worker, reason))
            return
        self.stats.redispatched += 1
        self.redispatch.append(eval_id)
        self._emit("redispatched", (eval_id, worker, reason))

    def of_worker(self, worker: str) -> list[Dispatch]:
        """The dispatches ``worker`` holds now."""
        return [d for d in self.inflight.values() if d.worker == worker and not d.expired]

    def late(self, now: float) -> list[Dispatch]:
        """The dispatches held longer than the deadline."""
        limit = now - self.deadline()
        return [d for d in self.inflight.values() if d.sent < limit and not d.expired]

    def deadline(self) -> float:
        return max(self.cfg.farm.min_deadline, self.cfg.farm.deadline_factor * self.stats.eval_wall)

    def adapt_batch(self, now: float) -> None:
        """Every second: the batch that keeps queries near ``[farm] query_rate`` a second, at most the
        in-flight capacity's share of each live worker (a batch beyond it would idle other workers).
        A generational optimiser's (CMA-ES) is its whole generation, whatever the rate: nothing new
        comes before all of it is told, so a query within it would only carry results early, and
        each worker gets its part of it, by its pace, from the tail share (coordinator/tailshare.py:
        a faster worker's part is more than an even one), never more than it simulates in half a
        deadline (Coordinator._take)."""
        t0, n0 = self._rate_mark
        if now - t0 < 1.0:
            return
        told = self.engine.stats.evaluations  # simulated: cache hits need no query
        rate = (told - n0) / (now - t0)
        self._rate_mark = (now, told)
        cap = self.engine.in_flight_capacity  # the optimiser's, not the GP's settings: CMA-ES has its own
        if self.engine.generation_left is not None:
            batch = max(1, min(MAX_BATCH_HINT, cap))
            why = f"a generation of {cap}"
        else:
            share = max(1, cap // (2 * max(1, len(self.stats.workers_alive))))
            batch = max(1, min(MAX_BATCH_HINT, share, math.ceil(rate / self.cfg.farm.query_rate)))
            why = f"{rate:.0f} results a second"
        if batch != self.batch:
            log.info("%s: workers now ask for %d tasks at a time", why, batch)
            self.batch = batch

    @property
    def in_flight(self) -> int:
        return sum(1 for d in self.inflight.values() if not d.expired)

    def in_flight_by_worker(self) -> Counter[str]:
        return Counter(d.worker for d in self.inflight.values() if not d.expired)
